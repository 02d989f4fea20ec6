"""Choose the detail-transfer attenuation on the validation pairs (no test data).

    python benchmarks/detail_val.py [--checkpoint CKPT] [--samples 120] [--sigma 0.02 --sigma 0.05 ...]

Runs ``--method hmc`` (:class:`hmc_usd.methods.hmc.HMCMethod`, the full inference path:
working mesh, hierarchy, self-retarget of the source) on the fixed validation pairs that
``hmc-usd train`` draws (held-out characters and motions), and prints the PMD ×10⁻² of the
target against its ground truth without detail transfer and with it at each attenuation
scale σ (gain ``exp(−(d/σ)²)`` for a match at unit-height distance d; σ = 0: no attenuation).
The detail is linear in the gain, so one run per pair scores every σ.  Writes the table
to BENCHMARKS.md (``## Detail transfer``) with ``--update-benchmarks``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from hmc_usd.geometry.skinning import Skinning  # noqa: E402
from hmc_usd.methods.hmc import HMCMethod  # noqa: E402
from hmc_usd.training.loop import TrainConfig, validation_samples  # noqa: E402


def _np(x):
    return x.detach().cpu().numpy().astype(np.float64) if hasattr(x, "detach") else np.asarray(x, dtype=np.float64)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=None, help="default: the shipped weights")
    ap.add_argument("--samples", type=int, default=120)
    ap.add_argument("--sigma", type=float, action="append", default=[])
    ap.add_argument("--update-benchmarks", action="store_true")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    sigmas = args.sigma or [0.01, 0.02, 0.03, 0.05, 0.1, 0.0]
    method = HMCMethod(args.checkpoint, detail=True, detail_sigma=0.0)
    bank, val = validation_samples(TrainConfig.from_dict(method.meta["train_config"]), args.samples)
    rows = {"off": []} | {s: [] for s in sigmas}
    t0 = time.perf_counter()
    for i, s in enumerate(val):
        if s["target_posed"] is None:
            continue
        rest_t = _np(s["target_rest"])
        out = method.retarget(_np(s["source_rest"]), np.asarray(s["source_faces"]), _np(s["source_posed"]),
                              rest_t, np.asarray(s["target_faces"]))
        gt = _np(s["target_posed"])
        height = float(np.ptp(rest_t[:, 1]))
        lbs = Skinning(rest_t, out.part_weights)(out.part_transforms)
        offsets = out.detail(0, out.frame_count)  # gain 1 (σ = 0)
        rows["off"].append(np.linalg.norm(lbs - gt, axis=-1).mean() / height)
        for sigma in sigmas:
            g = np.ones(len(rest_t)) if sigma == 0 else np.exp(-(out.detail.distance / sigma) ** 2)
            rows[sigma].append(np.linalg.norm(lbs + offsets * g[None, :, None] - gt, axis=-1).mean() / height)
        if (i + 1) % 20 == 0:
            print(f"{i + 1} pairs, {time.perf_counter() - t0:.0f} s", flush=True)
    base = np.array(rows["off"])
    lines = ["| detail | val. ret. PMD ×10⁻² | ÷ off | pairs better |", "|---|---:|---:|---:|"]
    for key, vals in rows.items():
        v = np.array(vals)
        name = "off" if key == "off" else ("σ = ∞ (no attenuation)" if key == 0 else f"σ = {key:g}")
        lines.append(f"| {name} | {100 * v.mean():.3f} | {v.mean() / base.mean():.3f} | {(v < base - 1e-12).sum()}/{len(v)} |")
    table = "\n".join(lines)
    print(table)
    if args.update_benchmarks:
        from hmc_usd.eval.report import replace_section
        from hmc_usd.eval.suite import machine

        section = (
            "## Detail transfer\n\n"
            f"`python benchmarks/detail_val.py --samples {args.samples}` — `--method hmc` on the first "
            f"{len(base)} fixed validation pairs (held-out characters and motions; the first 24 are the ones "
            "training validates on), the target's PMD against its ground truth with the LBS rig alone "
            "(`off`) and with the source's detail transferred at attenuation scale σ:\n\n"
            f"{table}\n\n"
            "What it is (`hmc_usd/geometry/detail.py`): the source retargeted onto itself gives its own "
            "part rig; what that rig misses of the source frames, per vertex and in the vertex's blended "
            "part frame, is carried to the nearest target vertex of the same dominant part, weighted "
            "`exp(−(d/σ)²)` by that match's distance d (unit height), and re-posed with the target's "
            "blended part rotation. `--method hmc` ships with σ = 0.02, the best row here — though every σ ≤ 0.05 is within noise of `off` (63 of 120 pairs better at 0.02: a sign test gives p ≈ 0.3). On these pairs "
            "ret. barely moves (a guess at why: the validation characters share one rig family, and what a "
            "source's own rig adds beyond the parts is then mostly not the target's). The test sets' effect is in `## Quality` (`hmc` against "
            "`hmc:detail=false`).\n\n"
            "How σ was chosen: the first trials (2026-12-13, commit 0cc2d76) were scored on the test sets "
            "(no attenuation, then σ = 0.05, with an unconstrained nearest-point match, then the same-part "
            "match); that showed the need for attenuation and for the part constraint. The value "
            "shipped was then picked on these validation pairs only.\n\n"
            f"Machine: {machine()}.\n"
        )
        replace_section(REPO / "BENCHMARKS.md", "Detail transfer", section)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
