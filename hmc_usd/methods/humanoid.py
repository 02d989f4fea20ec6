"""Is this character a humanoid?  The HMC model's own joint tree against a humanoid template, and the fallback.

The shipped HMC model is trained on humanoids only (Anny bodies, one 31-joint part tree,
``HMCConfig.part_parents``), and places parts by forward kinematics through its predicted
joint points.  On a quadruped, a snake or a bending cylinder those joints mean nothing and
the result can be far worse than the non-learned ``nn-transfer``.  This module decides, from
what the model computes for a character anyway (its encoding's rest joint points of the
part tree, in the unit-height normalised frame), whether the character is humanoid enough:

* **score** (:func:`template_distance`): the RMS distance, in unit heights, between the
  character's predicted joint points and the template's (each centred on its mean), over the joints whose rest position
  does not depend on the rest pose (pelvis, spine, neck and head, both legs: every part but
  the arms, :data:`BODY_JOINTS`).  The arms are left out because T-, A- and arms-forward
  rests put them anywhere; legs apart and bent knees move the leg joints by a few hundredths.
* **template** (``hmc_usd/model/weights/humanoid_template.json``): the mean predicted joint
  points of training-split characters (humans and stylized, :func:`build_template`), with the
  model checksum they were computed with.
* **threshold** (:data:`THRESHOLD`, also stored in the template): a character is humanoid when
  its score is at most the threshold.  Calibration (BENCHMARKS.md ``## Creatures``): every
  source and target of the human, stylized, rest-pose, rigid and remesh test sets and the real
  humanoids score far below it, the procedural creatures far above.
* **shape** (:func:`body_shape`): the network finds a humanoid joint tree in almost anything (a
  9.5 m cylinder scores 0.055, a horse 0.070), so the mesh itself must also stand like one, in the
  unit-height frame: **feet** — near the ground (2–12 % of the height) some horizontal
  cross-section falls into two pieces at least 0.05 apart, the smaller of the two largest with at
  least :attr:`~hmc_usd.methods.route.Thresholds.humanoid_feet` of the section's length (a
  cylinder, a box, a stinger has one; legs apart or a dress with feet below it keep two); and
  **stack** — the head above the feet: the area centroid of the top 15 % of the height at most
  :attr:`~hmc_usd.methods.route.Thresholds.humanoid_stack` from the bottom 25 %'s, horizontally
  (a quadruped's or a bird's head is ahead of its legs).  Both are measured on the 66 characters
  of the real-character library (``benchmarks/humanoid_scores.py``, BENCHMARKS.md ``## Humanoid
  check``).  Every threshold is in :data:`hmc_usd.methods.route.THRESHOLDS`.

:meth:`HMCMethod.route <hmc_usd.methods.hmc.HMCMethod.route>` uses the check: when the method's
``fallback`` is on and the source or the target is not humanoid, the output is ``nn-transfer``'s,
and its ``info`` records ``fallback: "nn-transfer"``, why, and both scores.  A model whose part
tree is not the template's (a toy or differently trained checkpoint) is not checked
(``info["humanoidCheck"]`` says so).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .route import THRESHOLDS

#: Part-tree joints scored: every part of the 31-joint tree except the two arms (9–15, 19–25).
BODY_JOINTS = tuple(j for j in range(31) if not (9 <= j <= 15 or 19 <= j <= 25))
#: Humanoid iff :func:`template_distance` ≤ this (unit heights); see the module docstring.
THRESHOLD = THRESHOLDS.humanoid_score
TEMPLATE_PATH = Path(__file__).resolve().parents[1] / "model" / "weights" / "humanoid_template.json"


def character_joints(method, rest, faces) -> np.ndarray:
    """(J, 3) float64: the model's rest joint points of ``rest``/``faces`` in its normalised frame.

    ``method`` is an :class:`~hmc_usd.methods.hmc.HMCMethod`; the finest level that has joints.
    """
    import torch

    def build():
        if hasattr(method, "_encoded"):
            enc = method._encoded(rest, faces)
        else:
            _, _, _, levels = method._prepare(rest, faces)
            with torch.no_grad():
                enc = method.model.encode(levels)
        if not enc.joints or all(j is None for j in enc.joints):
            raise ValueError("the model has no part tree (part_parents): no joint points to score")
        return next(j for j in enc.joints if j is not None)[0].double().numpy()

    cached = getattr(method, "_cached", None)
    return cached("joints", rest, faces, build) if cached is not None else build()


def load_template(path=None) -> dict:
    path = Path(path or TEMPLATE_PATH)
    t = json.loads(path.read_text())
    t["joints"] = np.asarray(t["joints"], np.float64)
    return t


def template_distance(joints, template_joints, used=BODY_JOINTS) -> float:
    """RMS distance (unit heights) between two (J, 3) joint sets over the ``used`` joints, each centred.

    Each set is translated to the mean of its ``used`` joints first: the normalised frame is
    centred on the bounding box, which a tail, a hat or a raised arm moves.
    """
    a = np.asarray(joints, np.float64)
    b = np.asarray(template_joints, np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or a.shape != b.shape:
        raise ValueError(f"joints must both be (J, 3), got {a.shape} and {b.shape}")
    used = list(used)
    if max(used) >= len(a):
        raise ValueError(f"used joints go up to {max(used)}, the joint sets have {len(a)}")
    a, b = a[used], b[used]
    d = (a - a.mean(axis=0)) - (b - b.mean(axis=0))
    if not np.all(np.isfinite(d)):
        raise ValueError("joint points are not finite")
    return float(np.sqrt((d ** 2).sum(axis=1).mean()))


def body_shape(rest, faces, thresholds=None) -> dict:
    """``{"feet": share, "stack": offset}`` of a rest mesh (Y up), in its unit-height frame.

    ``feet``: the largest, over the heights ``thresholds.feet_heights`` above the lowest point,
    of the share of a horizontal cross-section's length held by the smaller of its two largest
    pieces (segments closer than ``feet_gap`` join a piece), counted only where those two are at
    least ``feet_apart`` apart: 0.5 for two equal feet, about 0.25 for four, 0 for one.
    ``stack``: the horizontal distance between the area centroids of the top ``top_slab`` and the
    bottom ``bottom_slab`` of the height.
    """
    import scipy.sparse as sp
    import trimesh
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    thresholds = thresholds or THRESHOLDS
    v = np.asarray(rest, np.float64)
    f = np.asarray(faces, np.int64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    height = float(hi[1] - lo[1])
    if not height > 0:
        return {"feet": 0.0, "stack": float("inf")}
    x = (v - (lo + hi) / 2.0) / height
    tri = x[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    centre = tri.mean(axis=1)
    y = centre[:, 1] + 0.5

    def centroid(mask):
        w = area[mask]
        return (centre[mask][:, [0, 2]] * w[:, None]).sum(0) / w.sum() if w.sum() > 0 else None

    bottom, top = centroid(y <= thresholds.bottom_slab), centroid(y >= 1.0 - thresholds.top_slab)
    stack = float(np.linalg.norm(top - bottom)) if bottom is not None and top is not None else float("inf")
    mesh = trimesh.Trimesh(x, f, process=False)
    feet = 0.0
    for h in thresholds.feet_heights:
        segs = trimesh.intersections.mesh_plane(mesh, [0.0, 1.0, 0.0], [0.0, h - 0.5, 0.0])
        if len(segs) < 2:
            continue
        n = len(segs)
        length = np.linalg.norm(segs[:, 1] - segs[:, 0], axis=1)
        ends = np.concatenate([segs[:, 0, [0, 2]], segs[:, 1, [0, 2]]])  # segment k: ends k and n + k
        pairs = cKDTree(ends).query_pairs(thresholds.feet_gap, output_type="ndarray")
        rows = np.r_[pairs[:, 0], np.arange(n)]
        cols = np.r_[pairs[:, 1], np.arange(n) + n]
        graph = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(2 * n, 2 * n))
        label = connected_components(graph, directed=False)[1][:n]
        total = np.bincount(label, length)
        if len(total) < 2 or total.sum() <= 0:
            continue
        a, b = np.argsort(total)[::-1][:2]
        mid = segs.mean(axis=1)[:, [0, 2]]
        ca = (mid[label == a] * length[label == a, None]).sum(0) / total[a]
        cb = (mid[label == b] * length[label == b, None]).sum(0) / total[b]
        if np.linalg.norm(ca - cb) >= thresholds.feet_apart:
            feet = max(feet, float(total[b] / total.sum()))
    return {"feet": feet, "stack": stack}


def shape_verdict(shape: dict, thresholds=None) -> str:
    """"" when :func:`body_shape` stands like a humanoid, else why not."""
    thresholds = thresholds or THRESHOLDS
    why = []
    if shape["feet"] < thresholds.humanoid_feet:
        why.append("no two feet")
    if not shape["stack"] <= thresholds.humanoid_stack:
        why.append("head not above the feet")
    return ", ".join(why)


def humanoid_score(method, rest, faces, template: dict | None = None) -> dict:
    """``{"score", "threshold", "feet", "stack", "humanoid", "why"}`` of one character.

    Humanoid when the model's joint points are within ``threshold`` of the template
    (:func:`template_distance`) and the mesh stands like one (:func:`body_shape`); ``why`` says
    what failed ("" when humanoid).
    """
    template = template or load_template()
    s = template_distance(character_joints(method, rest, faces), template["joints"], template.get("used", BODY_JOINTS))
    t = float(THRESHOLDS.humanoid_score)  # the template records the same (tests/test_humanoid.py)
    cached = getattr(method, "_cached", None)
    shape = cached("shape", rest, faces, lambda: body_shape(rest, faces)) if cached else body_shape(rest, faces)
    why = ([] if s <= t else [f"joint tree off the template ({s:.3f} > {t})"]) + ([shape_verdict(shape)]
                                                                                   if shape_verdict(shape) else [])
    return {"score": s, "threshold": t, "feet": round(shape["feet"], 4), "stack": round(shape["stack"], 4),
            "humanoid": not why, "why": ", ".join(why)}


def build_template(method, characters, path=None, threshold: float = THRESHOLD) -> dict:
    """Mean joint points of ``characters`` (objects with ``name``, ``vertices``, ``faces``); written as JSON."""
    joints, names = [], []
    for ch in characters:
        joints.append(character_joints(method, np.asarray(ch.vertices, np.float64), np.asarray(ch.faces, np.int64)))
        names.append(ch.name)
    if not joints:
        raise ValueError("no characters to build the template from")
    used = list(BODY_JOINTS)
    mean = np.mean([j - j[used].mean(axis=0) for j in joints], axis=0)
    spread = [template_distance(j, mean) for j in joints]
    t = {"format": "hmc-usd-humanoid-template", "version": 1, "model_sha256": method.meta.get("sha256", ""),
         "part_parents": [int(p) for p in method.model.config.part_parents],
         "used": list(BODY_JOINTS), "threshold": float(threshold), "characters": names,
         "build_distance_max": float(max(spread)), "joints": np.round(mean, 5).tolist()}
    if path is not None:
        Path(path).write_text(json.dumps(t, indent=1) + "\n")
    t["joints"] = mean
    return t
