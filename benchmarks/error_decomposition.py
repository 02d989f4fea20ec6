"""Where a model's error comes from: skinning, part rotations or part translations.

    python benchmarks/error_decomposition.py [CHECKPOINT | default ...] [--samples 24] [--write]

On the fixed validation pairs that ``hmc-usd train`` reports (the val split,
paired samples, seed 1234), each checkpoint's level-0 output is compared with
variants that swap in ground truth for one factor at a time.  Every variant
uses the model's own level-0 rig (its handle weights ``W`` and rest part
centroids ``c̄``); a handle's motion is ``v ↦ R (v − c̄) + c̄ + t``:

* ``model`` — the network as shipped (what validation PMD measures);
* ``fitted`` — R and t fitted to the ground truth by weighted Kabsch per
  handle: the floor set by the predicted skinning alone;
* ``model R, GT t`` — the network's rotations, ground-truth translations
  (``t`` = the handle's weighted-centroid displacement in the ground truth);
* ``GT R, model t`` — fitted rotations, the network's translations;
* ``model R, copied t`` — the network's rotations with every handle's
  translation copied from the source part (the decoder's translation residual
  switched off).

PMD ×10⁻² (unit height).  Two inputs of the FK translations are scored
beside them (models with a part tree): ``joint err`` — mean distance of the
target's rest joint points from the rig's bind joint heads (×10⁻² of the
height), and ``src R err`` — mean angle (degrees) between the source parts'
measured rotations and the rig joints' true rotations, both at the finest
level that has a retargeting layer.  ``--write`` replaces
BENCHMARKS.md's "## Error decomposition" section.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from hmc_usd.eval.report import replace_section  # noqa: E402
from hmc_usd.model.checkpoint import load_default, load_model  # noqa: E402
from hmc_usd.model.lbs import lbs  # noqa: E402
from hmc_usd.model.part_transforms import compose, weighted_kabsch  # noqa: E402
from hmc_usd.training.loop import TrainConfig, _levels, _rig_joints, validation_samples  # noqa: E402

VARIANTS = ("model", "fitted", "model R, GT t", "GT R, model t", "model R, copied t")
INPUTS = ("joint err", "src R err (°)")
#: Printed value = stored × scale: PMD and joint distances are fractions of the height (×10⁻²), angles degrees.
SCALE = {"src R err (°)": 1.0}


def _cell(name: str, value: float) -> str:
    return "–" if np.isnan(value) else f"{SCALE.get(name, 100.0) * value:.2f}"


def _angle_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Rotation angle of aᵀb in degrees, (…, 3, 3) → (…)."""
    d = a.transpose(-1, -2) @ b
    return torch.rad2deg(torch.acos(((d.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)))


def decompose(model, bank, samples) -> dict:
    """Mean of every variant (PMD, fraction of height) and input error over ``samples``."""
    errs = {v: [] for v in VARIANTS + INPUTS}
    K = model.config.levels
    J = len(model.config.part_parents)
    with torch.no_grad():
        for s in samples:
            sl, tl = _levels(model, bank, s["source"]), _levels(model, bank, s["target"])
            src, tgt = model.encode(sl), model.encode(tl)
            out = model.retarget(src, s["source_posed"], tgt)
            gt, lev, w = s["target_posed"], tl[0], tgt.handle_weights[0]
            r_gt, c_rest, c_gt = weighted_kabsch(lev.rest, gt, w, lev)
            m = out.levels[0].handle_transforms  # (B, 1, H, 4, 4)
            r_m = m[..., :3, :3]
            c = c_rest.expand_as(c_gt)
            t_m = (r_m @ c[..., None])[..., 0] + m[..., :3, 3] - c  # the model's handle-centroid displacement
            # Copied translations: each level's source part displacement, handles in the model's order.
            poses = model.pose_pyramid(sl, s["source_posed"])
            motions = {k: model.layer(k).source_motion(sl[k], poses[k], src.weights[k])
                       for k in range(K + 1) if model.layer(k) is not None}
            t_copy = torch.cat([motions[k][1] for k in sorted(motions)], dim=2)
            rigs = {
                "model": m,
                "fitted": compose(r_gt, c, c_gt - c_rest),
                "model R, GT t": compose(r_m, c, c_gt - c_rest),
                "GT R, model t": compose(r_gt, c, t_m),
                "model R, copied t": compose(r_m, c, t_copy),
            }
            for name, rig in rigs.items():
                v = lbs(lev.rest, w, rig, lev)
                errs[name].append(float((v - gt).norm(dim=-1).mean()))
            if J:
                k0 = min(motions)  # the finest level with a layer (the coarsest alone without HR)
                errs["joint err"].append(float((tgt.joints[k0] - _rig_joints(bank, s["target"], J)).norm(dim=-1).mean()))
                r_s = motions[k0][0]
                truth = s["source_transforms"][:, :J, :3, :3].to(r_s.dtype)
                errs["src R err (°)"].append(float(_angle_deg(r_s[:, 0, :J], truth).mean()))
    return {k: float(np.mean(v)) if v else float("nan") for k, v in errs.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoints", nargs="*", help="checkpoints; 'default' = the shipped model (the default)")
    ap.add_argument("--samples", type=int, default=24)
    ap.add_argument("--write", action="store_true", help="update BENCHMARKS.md")
    ap.add_argument("--note", action="append", default=[], help="a line under the table (repeatable)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    rows, val = [], None
    for path in args.checkpoints or [None]:
        shipped = path in (None, "default")
        model, meta = load_default() if shipped else load_model(path)
        model.eval()
        if val is None:
            val = validation_samples(TrainConfig.from_dict(meta["train_config"]), args.samples)
        res = decompose(model, *val)
        name = f"shipped ({meta.get('name', 'hmc_default')}, step {meta.get('step')})" if shipped else path
        rows.append((name, res))
        print(name, " ".join(f"{k}: {_cell(k, v)}" for k, v in res.items()))
    lines = ["## Error decomposition", "",
             f"`{' '.join(['python benchmarks/error_decomposition.py', *args.checkpoints])}` "
             f"— PMD ×10⁻² on the {args.samples} fixed validation pairs, level 0, each model's own rig; one",
             "factor at a time is replaced by the ground truth (see the script's docstring).", "",
             "| checkpoint | " + " | ".join(VARIANTS + INPUTS) + " |", "|---|" + "---:|" * len(VARIANTS + INPUTS)]
    lines += [f"| {n} | " + " | ".join(_cell(v, r[v]) for v in VARIANTS + INPUTS) + " |" for n, r in rows]
    text = "\n".join(lines) + "\n" + "".join(f"\n{n}\n" for n in args.note)
    if args.write:
        replace_section(REPO / "BENCHMARKS.md", "Error decomposition", text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
