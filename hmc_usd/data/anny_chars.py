"""Anny bodies (MakeHuman-based parametric humans) as plain numpy rigs.

``anny`` (PyPI, code Apache-2.0, MakeHuman data CC0) is an optional
dependency (the ``train`` extra): nothing in ``retarget`` imports this module.

What we take from anny (0.6.2), found by reading its source:

* ``anny.Anny(rig="cmu_mb", skinning_method="lbs")`` builds the model
  (~90-110 s once per rig on 2 cores, then cached on disk under
  ``ANNY_CACHE_DIR``; ~4 s to load from the cache).  ``cmu_mb`` has 31 bones
  named like the classic CMU BVH skeleton.
* Phenotypes are floats in [0, 1] passed as ``phenotype_kwargs``:
  ``gender`` (0 male … 1 female), ``age`` (anchors −1/3 newborn, 0 baby,
  1/3 child, 2/3 young adult, 1 old), ``muscle``, ``weight``, ``height``,
  ``proportions`` (0 ideal … 1 uncommon); 0.5 is the default of each.
* ``model(phenotype_kwargs=...)`` returns ``rest_vertices`` (B, V, 3) and
  ``rest_bone_poses`` (B, J, 4, 4) — each bone's rest pose in world space,
  Blender convention (the bone's +Y axis points from head to tail; the root's
  rotation is identity).  Skinning: ``vertex_bone_indices`` /
  ``vertex_bone_weights`` (V, 7); ``faces`` (F, 3) are triangles already.
* Anny's frame is Z-up, metres, the body facing −Y with its left side on +X
  and the origin near the pelvis.  We convert to the canonical frame (Y-up,
  facing +Z, left on +X) and put the soles at y = 0.
* A body is a :class:`~hmc_usd.structures.SkinnedCharacter` with dense ``weights``,
  ``bone_tails`` and ``meta["phenotype"]`` (the phenotype dict, every key filled).
* Posing: we do not use anny's pose parameterisations; a pose here is world
  joint transforms ``W`` (T, J, 4, 4) and skinning is plain LBS with
  ``W @ inv(bind_world)`` (:func:`pose_world`, :func:`skin`), the same thing
  UsdSkel computes from the exported rig.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np

from hmc_usd.geometry.skinning import lbs
from hmc_usd.structures import SkinnedCharacter

RIG = "cmu_mb"

# Z-up/−Y-front (anny) → Y-up/+Z-front (canonical): rotate −90° about X,
# (x, y, z) ↦ (x, z, −y).
ANNY_TO_CANONICAL = np.array(
    [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)

# Named phenotypes used by the sample stages and tests.
PHENOTYPES = {
    # Heights (rest, soles to crown): ~1.78 m, ~2.15 m, ~1.47 m, ~1.22 m.
    "average_man": dict(gender=0.0, age=0.65, muscle=0.5, weight=0.5, height=0.4, proportions=0.5),
    "tall_thin": dict(gender=0.3, age=0.7, muscle=0.3, weight=0.05, height=0.75, proportions=0.3),
    "stocky": dict(gender=0.0, age=0.85, muscle=0.8, weight=1.0, height=0.0, proportions=0.8),
    "child": dict(gender=0.6, age=0.25, muscle=0.4, weight=0.5, height=0.5, proportions=0.5),
}


def joint_paths(names, parents) -> list:
    """Slash-joined ancestor paths of each joint (USD ``skel:joints`` order)."""
    paths: list = []
    for j, p in enumerate(parents):
        paths.append(names[j] if p < 0 else f"{paths[p]}/{names[j]}")
    return paths


def _default_cache_dir() -> Path | None:
    # In a source checkout keep anny's ~750 MB cache inside the (gitignored) repo .cache.
    repo = Path(__file__).resolve().parents[2]
    if (repo / "pyproject.toml").is_file():
        return repo / ".cache" / "anny"
    return None


@functools.lru_cache(maxsize=4)
def load_model(rig: str = RIG):
    """The anny model for ``rig`` (built once, ~90 s, then cached on disk).

    ``ANNY_CACHE_DIR`` picks the cache; unset, a source checkout uses
    ``<repo>/.cache/anny``.
    """
    if "ANNY_CACHE_DIR" not in os.environ:
        cache = _default_cache_dir()
        if cache is not None:
            os.environ["ANNY_CACHE_DIR"] = str(cache)
    try:
        import anny
        import anny.paths
    except ImportError as exc:  # optional dependency
        raise ImportError("Anny bodies need the 'anny' package: pip install 'hmc-usd[train]'") from exc
    if "ANNY_CACHE_DIR" in os.environ:
        # anny reads the variable at import: set it again in case it was imported earlier.
        anny.paths.set_anny_cache_path(os.environ["ANNY_CACHE_DIR"])
    # Plain LBS: skips the optional NVIDIA Warp kernels (and their import warnings).
    return anny.Anny(rig=rig, skinning_method="lbs")


def make_bodies(phenotypes: list, rig: str = RIG) -> list:
    """Build bodies for a list of phenotype dicts (one batched anny forward pass).

    Parameters
    ----------
    phenotypes : list[dict[str, float]]
        Keys among gender, age, muscle, weight, height, proportions; missing
        keys take 0.5.

    Returns
    -------
    list[SkinnedCharacter]
        Canonical frame, soles at y = 0; dense ``weights`` (V, J) float64 rows summing to 1,
        ``joint_names`` the anny bone labels (CMU names for cmu_mb), ``bind_world`` the bone
        rest poses (rigid), ``bone_tails`` (J, 3), ``meta = {"phenotype": {...}}``.
    """
    import torch

    model = load_model(rig)
    labels = list(model.phenotype_labels)
    for ph in phenotypes:
        unknown = set(ph) - set(labels)
        if unknown:
            raise ValueError(f"unknown phenotype keys {sorted(unknown)}; known: {labels}")
    params = torch.tensor([[float(ph.get(k, 0.5)) for k in labels] for ph in phenotypes], dtype=model.dtype)
    with torch.no_grad():
        blend = model._get_phenotype_blendshape_coefficients(
            params,
            torch.zeros((1, len(model.local_change_labels)), dtype=model.dtype),
            torch.zeros((1, len(model.facial_action_labels)), dtype=model.dtype),
        )
        rest = model.get_rest_model(blend)
    faces = model.faces.cpu().numpy().astype(np.int64)
    j_count = model.bone_count
    idx = model.vertex_bone_indices.cpu().numpy()
    wts = model.vertex_bone_weights.cpu().numpy().astype(np.float64)
    dense = np.zeros((idx.shape[0], j_count))
    np.add.at(dense, (np.arange(idx.shape[0])[:, None].repeat(idx.shape[1], 1), idx), wts)
    dense /= dense.sum(1, keepdims=True)
    parents = np.asarray(model.bone_parents, dtype=np.int64)
    c = ANNY_TO_CANONICAL
    bodies = []
    for b, ph in enumerate(phenotypes):
        v = rest["rest_vertices"][b].cpu().numpy() @ c[:3, :3].T
        bind = c @ rest["rest_bone_poses"][b].cpu().numpy()
        tails = rest["rest_bone_tails"][b].cpu().numpy() @ c[:3, :3].T
        lift = -v[:, 1].min()  # soles on the ground plane
        v[:, 1] += lift
        bind[:, 1, 3] += lift
        tails[:, 1] += lift
        bodies.append(
            SkinnedCharacter(
                rest_vertices=v,
                faces=faces,
                weights=dense,
                joint_names=list(model.bone_labels),
                parents=parents,
                bind_world=bind,
                bone_tails=tails,
                meta={"phenotype": {k: float(ph.get(k, 0.5)) for k in labels}},
            )
        )
    return bodies


def make_body(phenotype: dict | str | None = None, rig: str = RIG) -> SkinnedCharacter:
    """One body; ``phenotype`` is a dict or a key of :data:`PHENOTYPES`."""
    if isinstance(phenotype, str):
        phenotype = PHENOTYPES[phenotype]
    return make_bodies([phenotype or {}], rig)[0]


def sample_phenotypes(rng: np.random.Generator, n: int, child_fraction: float = 0.15) -> list:
    """Broad random phenotypes: uniform gender/muscle/weight/height/proportions,
    adult ages in [0.55, 1], and ``child_fraction`` of children (age 0.25-0.5)."""
    out = []
    for _ in range(n):
        child = rng.random() < child_fraction
        out.append(
            dict(
                gender=float(rng.random()),
                age=float(rng.uniform(0.25, 0.5) if child else rng.uniform(0.55, 1.0)),
                muscle=float(rng.random()),
                weight=float(rng.random()),
                height=float(rng.random()),
                proportions=float(rng.random()),
            )
        )
    return out


def pose_world(body: SkinnedCharacter, world_rotations: np.ndarray, root_positions: np.ndarray) -> np.ndarray:
    """World joint transforms from per-joint world rotations (heads follow parents).

    Each joint keeps its rest offset from its parent's head, carried by the
    parent's rest → posed transform: ``head_c = (W_p B_p⁻¹) h_c``.

    Parameters
    ----------
    world_rotations : (T, J, 3, 3) float, posed world orientation of each bone
    root_positions : (T, 3) float, posed head of the root, metres

    Returns
    -------
    (T, J, 4, 4) float64
    """
    rot = np.asarray(world_rotations, dtype=np.float64)
    t_count, j_count = rot.shape[:2]
    bind = body.bind_world
    inv_bind = np.linalg.inv(bind)
    w = np.zeros((t_count, j_count, 4, 4))
    w[..., :3, :3] = rot
    w[..., 3, 3] = 1.0
    for j, p in enumerate(body.parents):
        if p < 0:
            w[:, j, :3, 3] = root_positions
        else:
            m = w[:, p] @ inv_bind[p]
            w[:, j, :3, 3] = m[:, :3, :3] @ bind[j, :3, 3] + m[:, :3, 3]
    return w


def skin(body: SkinnedCharacter, world: np.ndarray) -> np.ndarray:
    """LBS of the body for world joint transforms (T, J, 4, 4) → (T, V, 3)."""
    return lbs(body.rest_vertices, body.weights, np.asarray(world) @ np.linalg.inv(body.bind_world)[None])
