"""Merge `hmc-usd eval -o` reports run in parallel (one method group per core) into one.

    python scripts/merge_eval.py runs/eval_A.json runs/eval_B.json --json benchmarks/quality.json \
        --methods "$EVAL_METHODS" --figure benchmarks/quality.png \
        --update-benchmarks BENCHMARKS.md --legend "..."

`make eval-parallel` runs both groups and this.  The records are scored task by task,
independently of which other methods ran, so the merged report is the one `make eval`
writes in a single process (same tables, same JSON records); only the figure comes from
the report that drew it.  ``--command`` records the
single-process command that reproduces the merge (default: ``make eval``'s).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from hmc_usd.eval import suite  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("reports", nargs="+", type=Path)
    ap.add_argument("--methods", required=True, help="comma-separated, in table order")
    ap.add_argument("--json", type=Path, required=True)
    ap.add_argument("--figure", default=None)
    ap.add_argument("--update-benchmarks", type=Path, default=None)
    ap.add_argument("--legend", action="append", default=[])
    ap.add_argument("--command", default=None)
    args = ap.parse_args(argv)
    methods = [m for m in args.methods.split(",") if m]
    records, notes, seen = [], [], set()
    for path in args.reports:
        report = json.loads(path.read_text())
        for r in report["records"]:
            key = (r["method"], r["set"], r["kind"], r["name"])
            if key in seen:
                ap.error(f"{path}: {key} is in two reports")
            seen.add(key)
            records.append({k: (float("nan") if v is None and k in ("pmd", "jitter_ratio", "height") else v)
                            for k, v in r.items()})
        notes += [n for n in report.get("notes", []) if n not in notes]
    missing = [m for m in methods if not any(r["method"] == m for r in records)]
    if missing:
        ap.error(f"no records for {', '.join(missing)}")
    command = args.command or (
        "hmc-usd eval --methods " + ",".join(methods) + " --sets real,human,stylized,real-height "
        "--cases .cache/testsets/human --cases .cache/testsets/stylized -o " + str(args.json)
        + (f" --figure {args.figure}" if args.figure else "") + " --update-benchmarks"
    )
    suite.write_json(args.json, suite.to_json(records, notes, command))
    if args.update_benchmarks:
        suite.update_benchmarks(args.update_benchmarks,
                                suite.quality_section(records, notes, command, methods, args.figure, args.legend))
    print(suite.markdown_table(records, methods))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
