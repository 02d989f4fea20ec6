"""Fit the joint refinement (:mod:`hmc_usd.model.joint_refinement`) of an ``hmc`` method.

Every training-split character, in its own tessellation and in ``variants`` others drawn from
the training recipes (:func:`hmc_usd.data.remesh.remesh`: low-poly, glTF facets, hard-edge
splits, slide-and-project; the test sets' ``dense`` is not among them), is encoded by the
method as ``retarget`` encodes a target (default heads; for the builds head's refinement, the
character and builds of pieces cut from it, encoded by the builds head); its descriptor and the error of each
level's joint points against its rig's joint heads (normalised frame) are collected for a ridge
regression (:func:`~hmc_usd.model.joint_refinement.fit_ridge`; ``scripts/fit_joint_refinement.py``).
Characters the method re-poses or does not trust to tell their rest are left out, as
:meth:`hmc_usd.methods.hmc.HMCMethod` leaves them unrefined.
"""

from __future__ import annotations

import numpy as np

from ..model.joint_refinement import JointRefinement, encoding_descriptor

#: The re-tessellations a character is also fitted in (the training recipes of :mod:`hmc_usd.data.remesh`).
RECIPES = ("lowpoly", "lowpoly_facets", "hard_edges", "slide")


def collect(method, characters, variants: int = 1, seed: int = 0, heads: str = "default", progress=None):
    """(descriptors (M, D), errors (M, L, J, 3), labels, rest degrees (M,)) over ``characters`` (Character objects)
    and ``variants`` other versions of each: re-tessellations (the recipes in turn) for the
    default heads, builds of pieces (:func:`hmc_usd.data.pieces.random_rigid`) for the builds
    head (``heads="builds"``: every version encoded by it, as a pair with a build is)."""
    from ..data.pieces import random_rigid
    from ..data.remesh import remesh

    if heads not in ("default", "builds"):
        raise ValueError(f"heads must be 'default' or 'builds', got {heads!r}")
    build = heads == "builds"
    parents = tuple(int(p) for p in method.model.config.part_parents)
    rng = np.random.default_rng(seed)
    xs, ys, labels, degrees = [], [], [], []
    for i, ch0 in enumerate(characters):
        versions = [("own", ch0)]
        for v in range(variants):
            if build:
                versions.append((f"rigid{v}", random_rigid(ch0, rng, hierarchy=False)))
            else:
                recipe = RECIPES[(i + v) % len(RECIPES)]
                versions.append((recipe, remesh(ch0, recipe, rng, hierarchy=False)))
        for tag, ch in versions:
            rest = ch.vertices.astype(np.float64)
            setup = method._target_setup(rest, ch.faces, build)
            norm, enc, g = setup[0], setup[-2], setup[-1]
            if g is not None or not enc.rest_reliable:  # as HMCMethod._refined: delivered, trusted rests only
                continue
            true = norm.apply(np.asarray(ch.bind_world, np.float64)[:len(parents), :3, 3])
            xs.append(encoding_descriptor(enc, parents))
            ys.append(np.stack([true - j[0].double().numpy() for j in enc.joints if j is not None]))
            labels.append(f"{ch0.name}:{tag}")
            degrees.append(method._rest_degrees(enc))
        method.__dict__.get("_setup_cache", {}).clear()
        if progress:
            progress(i + 1, len(characters))
    return np.stack(xs), np.stack(ys), labels, np.asarray(degrees)


def joint_errors(refinement: JointRefinement | None, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(M, J) distance of the coarsest level's joint points from the rig's after the refinement
    (None: as the heads give them), unit heights."""
    if refinement is None:
        return np.linalg.norm(y[:, -1], axis=2)
    c = np.stack([refinement.corrections(d)[-1] for d in x])
    return np.linalg.norm(y[:, -1] - c, axis=2)
