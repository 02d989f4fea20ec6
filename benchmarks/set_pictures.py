"""Pictures for BENCHMARKS.md: a few frames of source / ground truth / methods on one case of a test set.

Runs the case's task through the evaluation code (the same prediction and ground truth the
tables score) and draws each with the renderer ``hmc-usd preview`` uses
(:func:`hmc_usd.render.contact_sheet`), the methods coloured by their error.

    python benchmarks/set_pictures.py rest-pose 0 -o docs/img/set_rest_pose.png
    python benchmarks/set_pictures.py rigid 1 -o docs/img/set_rigid.png --methods hmc,hmc:rest_align=false:pieces=false,nn-transfer
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    from hmc_usd.eval.cases import case_tasks
    from hmc_usd.eval.suite import parse_method_spec
    from hmc_usd.render import contact_sheet
    from hmc_usd.usd.read_source import read_source

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("set")
    ap.add_argument("case", type=int, help="index of the ret. task in the set's manifest")
    ap.add_argument("-o", "--output", type=Path, required=True)
    ap.add_argument("--methods", default="hmc,nn-transfer")
    ap.add_argument("--frames", type=int, default=4, help="frames drawn, spread over the clip")
    ap.add_argument("--cases", type=Path, default=None, help="the set's folder (default .cache/testsets/SET)")
    args = ap.parse_args(argv)

    tasks = [t for t in case_tasks(args.cases or REPO / ".cache" / "testsets" / args.set) if t.kind == "ret"]
    task = tasks[args.case]
    stage = task.stage()
    src = read_source(stage, task.source, frames=task.frames)
    rows, errors = [], []
    pick = np.unique(np.linspace(0, len(src.times) - 1, args.frames).round().astype(int))
    gt = None
    for spec in args.methods.split(","):
        name, options = parse_method_spec(spec)
        rec = task.evaluate(name, options)
        if gt is None:
            gt = rec["_gt"]
            rows += [("source", src.frames[pick], src.faces), ("ground truth", gt[pick], rec["_faces"])]
            errors += [None, None]
        h = rec["height"]
        rows.append((f"{spec}: PMD {100 * rec['pmd']:.2f}", rec["_pred"][pick], rec["_faces"]))
        errors.append(100 * np.linalg.norm(rec["_pred"][pick] - gt[pick], axis=-1) / h)
    contact_sheet(rows, args.output, frame_labels=[f"t = {src.times[i]:g}" for i in pick], views=("front",),
                  errors=errors, error_label="error ×10⁻² height", error_max=10.0, panel_height=220,
                  title=f"{args.set}: {task.name}")
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
