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

:func:`with_fallback` wraps :meth:`HMCMethod.retarget <hmc_usd.methods.hmc.HMCMethod.retarget>`:
when the method's ``fallback`` is on and the source or the target is not humanoid, the output
is ``nn-transfer``'s, and its ``info`` records ``fallback: "nn-transfer"`` and both scores.
A model whose part tree is not the template's (a toy or differently trained checkpoint) is
not checked (``info["humanoidCheck"]`` says so).
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np

#: Part-tree joints scored: every part of the 31-joint tree except the two arms (9–15, 19–25).
BODY_JOINTS = tuple(j for j in range(31) if not (9 <= j <= 15 or 19 <= j <= 25))
#: Humanoid iff :func:`template_distance` ≤ this (unit heights); see the module docstring.
THRESHOLD = 0.16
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


def humanoid_score(method, rest, faces, template: dict | None = None) -> dict:
    """``{"score": distance, "threshold": t, "humanoid": bool}`` of one character."""
    template = template or load_template()
    s = template_distance(character_joints(method, rest, faces), template["joints"], template.get("used", BODY_JOINTS))
    t = float(template.get("threshold", THRESHOLD))
    return {"score": s, "threshold": t, "humanoid": bool(s <= t)}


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


def with_fallback(retarget):
    """Decorator of ``HMCMethod.retarget``: nn-transfer's output when the source or target is not humanoid."""

    @functools.wraps(retarget)
    def wrapped(self, source_rest, source_faces, source_frames, target_rest, target_faces, progress=None):
        if not getattr(self, "fallback", False):
            return retarget(self, source_rest, source_faces, source_frames, target_rest, target_faces, progress)
        template = getattr(self, "_humanoid_template", None)
        if template is None:
            template = self._humanoid_template = load_template()
        if [int(p) for p in self.model.config.part_parents] != list(template["part_parents"]):
            # a model with another part tree (or none): the template says nothing about its joints
            out = retarget(self, source_rest, source_faces, source_frames, target_rest, target_faces, progress)
            out.info.update(fallback="none", humanoidCheck="skipped: the model's part tree is not the template's")
            return out
        # The scoring's working meshes and hierarchies are the retarget's: build each once.
        prepared, prepare = {}, self._prepare

        def cached(rest, faces):
            key = (id(rest), id(faces))
            if key not in prepared:
                prepared[key] = prepare(rest, faces)
            return prepared[key]

        self._prepare = cached
        try:
            scores = {"source": humanoid_score(self, source_rest, source_faces, template),
                      "target": humanoid_score(self, target_rest, target_faces, template)}
            record = {"humanoidScore": {k: round(v["score"], 4) for k, v in scores.items()},
                      "humanoidThreshold": scores["source"]["threshold"]}
            if all(v["humanoid"] for v in scores.values()):
                out = retarget(self, source_rest, source_faces, source_frames, target_rest, target_faces, progress)
                out.info.update(record, fallback="none")
                return out
        finally:
            del self._prepare  # back to the class's method
        from .nn_transfer import NNTransfer

        out = NNTransfer().retarget(source_rest, source_faces, source_frames, target_rest, target_faces, progress)
        out.info.update(record, fallback="nn-transfer",
                        fallbackReason=", ".join(k for k, v in scores.items() if not v["humanoid"]) + " not humanoid")
        return out

    return wrapped
