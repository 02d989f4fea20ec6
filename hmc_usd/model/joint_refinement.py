"""Joint refinement: a ridge regression from a character's shape to corrections of its joint points.

The joint heads put each joint point where the skinning of a part and its parent overlap
(:func:`~hmc_usd.model.kinematics.joint_points`).  On characters they never saw that is about
2 ×10⁻² of the height from the rig's joints, mostly an error every character shares (which the
FK translations cancel between source and target), but per character still 0.7–0.9 on average
and about 2 at the knees, where it costs most.  The rig puts a knee where the body's proportions
and build say (an Anny joint is the centre of a helper cube that the body's shape targets move),
and those show in the whole body, not in the overlap band around the knee.

A :class:`JointRefinement` maps a **shape descriptor** of the character
(:func:`shape_descriptor`: the coarsest level's joint points, every tree part's thickness about
its bone, the body's width and depth; all in the normalised frame, unit height) linearly onto the
error of every level's joint points, ``q_true − q``; the map is a ridge regression fitted on the
training characters in their own and in other tessellations
(:mod:`hmc_usd.training.joint_refinement`, ``scripts/fit_joint_refinement.py``).  The descriptor
holds joint coordinates, so the map is fitted for, and used on, characters in the training rest
(the caller decides: :meth:`JointRefinement.fits`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

def load_default_refinement(parents: Sequence[int], heads: str = "default",
                            model_sha256: str | None = None) -> "JointRefinement | None":
    """The shipped refinement of ``heads`` ("default" or "builds"), its ``meta["sha256"]`` the
    file's; None when it is not installed, was fitted for another part tree, or (``model_sha256``
    given) on other weights than these: a refinement is fitted to one set of weights' joint points
    (``scripts/fit_joint_refinement.py`` re-fits it)."""
    from .records import refinement_path, refinement_sha256

    path = refinement_path(heads)
    if not path.is_file():
        return None
    ref = JointRefinement.load(path)
    if ref.parents != tuple(int(p) for p in parents):
        return None
    if model_sha256 is not None and ref.meta.get("model_sha256") != model_sha256:
        return None
    ref.meta["sha256"] = refinement_sha256(heads)
    return ref


def _bone_parts(parents: Sequence[int]) -> list:
    """(part, its children) for every tree part that has children, in part order."""
    parents = [int(p) for p in parents]
    out = []
    for p in range(len(parents)):
        kids = [c for c, q in enumerate(parents) if q == p]
        if kids:
            out.append((p, kids))
    return out


def part_thickness(rest: np.ndarray, faces: np.ndarray, labels: np.ndarray, joints: np.ndarray,
                   parents: Sequence[int]) -> np.ndarray:
    """Area-weighted RMS distance of each bone part's vertices from its bone line (unit heights).

    rest (N, 3), faces (F, 3), labels (N,) each vertex's part, joints (J, 3) the part tree's joint
    points, parents J entries.  A part's bone runs from its joint point to the mean of its
    children's; a vertex weighs a third of its faces' areas (so a tessellation's density does not
    count).  Returns one value per part with children (:func:`_bone_parts` order); 0 for a part
    with fewer than 3 vertices.
    """
    v = np.asarray(rest, np.float64)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"rest must be (N, 3), got {v.shape}")
    if len(labels) != len(v):
        raise ValueError(f"labels must have one entry per vertex ({len(v)}), got {len(labels)}")
    from ..geometry.mesh import TriMesh

    area = TriMesh(v, f).face_areas
    va = np.zeros(len(v))
    np.add.at(va, f.ravel(), np.repeat(area / 3.0, 3))
    out = []
    for p, kids in _bone_parts(parents):
        sel = labels == p
        if sel.sum() < 3 or va[sel].sum() <= 0:
            out.append(0.0)
            continue
        u = joints[kids].mean(0) - joints[p]
        u = u / max(float(np.linalg.norm(u)), 1e-9)
        d = v[sel] - joints[p]
        d = d - np.outer(d @ u, u)
        out.append(float(np.sqrt((va[sel] * (d * d).sum(1)).sum() / va[sel].sum())))
    return np.asarray(out)


def shape_descriptor(rest: np.ndarray, faces: np.ndarray, weights: np.ndarray, joints: np.ndarray,
                     parents: Sequence[int]) -> np.ndarray:
    """A character's shape as the refinement reads it: (D,) = (3J joint coordinates, thickness of
    each part with children, width and depth of the mesh).

    rest (N, 3) and faces (F, 3): the working mesh (level 0) in the normalised frame; weights
    (N, P) its predicted skinning (each vertex counts for its strongest part); joints (J, 3) the
    coarsest level's joint points.
    """
    v = np.asarray(rest, np.float64)
    w = np.asarray(weights)
    q = np.asarray(joints, np.float64)
    if w.ndim != 2 or len(w) != len(v):
        raise ValueError(f"weights must be (N, P) with N = {len(v)}, got {w.shape}")
    if q.shape != (len(parents), 3):
        raise ValueError(f"joints must be ({len(parents)}, 3), got {q.shape}")
    thick = part_thickness(v, faces, w.argmax(1), q, parents)
    extent = (v.max(0) - v.min(0))[[0, 2]]
    return np.concatenate([q.ravel(), thick, extent])


def encoding_descriptor(enc, parents) -> np.ndarray:
    """:func:`shape_descriptor` of a one-character :class:`~hmc_usd.model.hmc.CharacterEncoding`
    (its level-0 graph and skinning, its coarsest level's joint points)."""
    lev = enc.levels[0]
    joints = [j for j in enc.joints if j is not None]
    return shape_descriptor(lev.rest.double().numpy(), lev.faces.numpy(), enc.weights[0].double().numpy(),
                            joints[-1][0].double().numpy(), parents)


@dataclass
class JointRefinement:
    """``q_k + reshape(ã @ coef[k])`` per level k, with ``ã = [(d − mean) / scale, 1]``.

    mean, scale : (D,) the training descriptors' mean and standard deviation
    coef : (L, D + 1, 3J) one ridge map per level (finest first, the levels with joint points)
    parents : the part tree it was fitted for
    max_z : the largest |standardised descriptor| the map is used at (:meth:`fits`)
    max_rest_degrees : the largest angle between a part's rest and the rest template's among the
        training characters: the map is fitted for (and used on) characters in that rest only
    typical : (L, J, 3) the mean correction over the training characters
    reach : (L, J) the furthest any training character's correction was from ``typical``, per
        joint (unit heights): a character whose correction goes further is not trusted (:meth:`fits`)
    meta : what fitted it (the record ``scripts/fit_joint_refinement.py`` writes)
    """

    mean: np.ndarray
    scale: np.ndarray
    coef: np.ndarray
    parents: tuple
    max_z: float = 6.0
    max_rest_degrees: float = float("inf")
    typical: np.ndarray | None = None
    reach: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.mean = np.asarray(self.mean, np.float64)
        self.scale = np.asarray(self.scale, np.float64)
        self.coef = np.asarray(self.coef, np.float64)
        self.parents = tuple(int(p) for p in self.parents)
        d, j = len(self.mean), len(self.parents)
        if self.scale.shape != (d,) or np.any(self.scale <= 0):
            raise ValueError(f"scale must be ({d},) and positive")
        if self.coef.ndim != 3 or self.coef.shape[1:] != (d + 1, 3 * j):
            raise ValueError(f"coef must be (L, {d + 1}, {3 * j}), got {self.coef.shape}")
        levels = len(self.coef)
        self.typical = np.zeros((levels, j, 3)) if self.typical is None else np.asarray(self.typical, np.float64)
        self.reach = np.full((levels, j), np.inf) if self.reach is None else np.asarray(self.reach, np.float64)
        if self.typical.shape != (levels, j, 3) or self.reach.shape != (levels, j):
            raise ValueError(f"typical must be ({levels}, {j}, 3) and reach ({levels}, {j})")

    def standardise(self, descriptor: np.ndarray) -> np.ndarray:
        d = np.asarray(descriptor, np.float64)
        if d.shape != self.mean.shape:
            raise ValueError(f"descriptor must be {self.mean.shape}, got {d.shape}")
        return (d - self.mean) / self.scale

    def fits(self, descriptor: np.ndarray) -> bool:
        """Whether a character is within the fit's range: every standardised entry within ``max_z``,
        and no joint's correction further from the typical one than any training character's
        (``reach``).  A rest far from the training one, a creature, a character built unlike any
        fitted on (a rig whose proportions the map would extrapolate) is not."""
        if np.abs(self.standardise(descriptor)).max() > self.max_z:
            return False
        off = np.linalg.norm(self.corrections(descriptor) - self.typical, axis=2)
        return bool(np.all(off <= self.reach))

    def corrections(self, descriptor: np.ndarray) -> np.ndarray:
        """(L, J, 3) the joint corrections of every level, unit heights."""
        a = np.append(self.standardise(descriptor), 1.0)
        return np.einsum("d,ldc->lc", a, self.coef).reshape(len(self.coef), len(self.parents), 3)

    def save(self, path) -> None:
        path = Path(path)
        np.savez_compressed(path, mean=self.mean, scale=self.scale, coef=self.coef.astype(np.float32),
                            parents=np.asarray(self.parents, np.int64), max_z=np.float64(self.max_z),
                            max_rest_degrees=np.float64(self.max_rest_degrees), typical=self.typical, reach=self.reach,
                            meta=np.asarray(json.dumps(self.meta, sort_keys=True)))

    @classmethod
    def load(cls, path) -> "JointRefinement":
        path = Path(path)
        with np.load(path, allow_pickle=False) as z:
            return cls(z["mean"], z["scale"], z["coef"].astype(np.float64), tuple(z["parents"]), float(z["max_z"]),
                       float(z["max_rest_degrees"]), z["typical"], z["reach"], json.loads(str(z["meta"])))


def fit_ridge(descriptors: np.ndarray, errors: np.ndarray, parents: Sequence[int], lam: float = 1.0,
              max_z: float = 6.0, rest_degrees=None, meta: dict | None = None) -> JointRefinement:
    """Ridge regression of joint errors on shape descriptors.

    descriptors (M, D); errors (M, L, J, 3): ``q_true − q`` per character and level; ``lam`` the
    ridge weight on the standardised descriptors (the intercept is penalised alike: λ is small
    against M).  A descriptor entry constant over the characters gets scale 1.  ``rest_degrees``
    (M,): each character's largest part angle from the rest template (its maximum becomes
    ``max_rest_degrees``; None: no limit).
    """
    x = np.asarray(descriptors, np.float64)
    y = np.asarray(errors, np.float64)
    if x.ndim != 2 or y.ndim != 4 or len(x) != len(y) or y.shape[2:] != (len(parents), 3):
        raise ValueError(f"descriptors (M, D) and errors (M, L, {len(parents)}, 3) expected, got {x.shape}, {y.shape}")
    if not lam > 0:
        raise ValueError(f"lam must be > 0, got {lam}")
    mean = x.mean(0)
    scale = x.std(0)
    scale = np.where(scale > 1e-6, scale, 1.0)
    a = np.c_[(x - mean) / scale, np.ones(len(x))]
    gram = a.T @ a + lam * np.eye(a.shape[1])
    coef = np.stack([np.linalg.solve(gram, a.T @ y[:, k].reshape(len(y), -1)) for k in range(y.shape[1])])
    corr = np.einsum("md,ldc->mlc", a, coef).reshape(len(x), len(coef), len(parents), 3)
    typical = corr.mean(0)
    reach = np.linalg.norm(corr - typical, axis=3).max(0)
    top = float(np.max(rest_degrees)) if rest_degrees is not None and len(rest_degrees) else float("inf")
    return JointRefinement(mean, scale, coef, tuple(parents), max_z, top, typical, reach, dict(meta or {}))
