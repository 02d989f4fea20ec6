"""Write BENCHMARKS.md ``## Real-character test sets`` from ``hmc-usd eval --json`` records.

    python scripts/variant_sets_section.py runs/eval_final_new.json runs/eval_new_ret.json \\
        --methods hmc,hmc:rest_align=false:pieces=false,nn-transfer,rest-pose --commit fead74a

The first file's records win where two files score the same (method, set, task, case); the
tables are the evaluation's own (:func:`hmc_usd.eval.suite.markdown_table`, ``shape_table``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    from hmc_usd.eval.report import replace_section
    from hmc_usd.eval.suite import markdown_table, shape_table

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("json", nargs="+", type=Path)
    ap.add_argument("--methods", required=True)
    ap.add_argument("--commit", required=True)
    ap.add_argument("--date", default="2026-12-18")
    ap.add_argument("--note", action="append", default=[])
    ap.add_argument("--output", type=Path, default=REPO / "BENCHMARKS.md")
    args = ap.parse_args(argv)
    seen, records = set(), []
    for path in args.json:
        for r in json.loads(path.read_text())["records"]:
            key = (r["method"], r["set"], r["kind"], r["name"])
            if key not in seen:
                seen.add(key)
                records.append(r)
    methods = args.methods.split(",")
    body = [f"Measured {args.date} at commit {args.commit} (2-core CPU, shared): `hmc-usd eval --methods ... "
            "--sets rest-pose,rigid,remesh --tasks ret` on the sets `hmc-usd data export-testset --set rest-pose "
            "--set rigid --set remesh` writes (8 ret. cases of 30 frames each; exact ground truth, "
            "`hmc_usd/data/variant_sets.py`). PMD ×10⁻² of the target's height.", "",
            markdown_table(records, methods), "",
            "Piece strain (per welded piece, RMS relative change of its edge lengths against the rest, "
            "mean / p95 over pieces, %) and upper-arm direction error (shoulder → elbow through each "
            "character's own joints, median / p95 over frames and arms, °):", "",
            shape_table(records, methods), ""]
    body += args.note
    replace_section(args.output, "Real-character test sets", "\n".join(body) + "\n")
    print("\n".join(body))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
