"""Real-character variant sets (``hmc_usd.eval.real_variants``): each validation humanoid's own motion onto
itself re-proportioned, re-posed before binding, and as its own copy; exact ground truth from its rig.

Writes a JSON record and, with ``--update-benchmarks``, the section "## Real-character variant sets"; the
record's ``notes`` (paragraphs written into it by hand) close the section, so ``--from-json`` rebuilds it as it is.

    PYTHONPATH=. python benchmarks/real_variants.py --json benchmarks/real_variants.json --update-benchmarks BENCHMARKS.md
"""

from __future__ import annotations

import argparse
import datetime
import json
import subprocess
import sys
from pathlib import Path


def update(path: Path, section: str) -> None:
    from hmc_usd.eval.real_variants import HEADER
    from hmc_usd.eval.report import replace_section

    replace_section(path, HEADER.removeprefix("## "), section)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("../shared/data"))
    ap.add_argument("--cache", type=Path, default=Path(".cache/real_lib"))
    ap.add_argument("--methods", default="hmc,nn-transfer,rest-pose")
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--update-benchmarks", type=Path)
    ap.add_argument("--from-json", type=Path)
    a = ap.parse_args(argv)
    from hmc_usd.eval.real_variants import variant_records, variant_table

    methods = a.methods.split(",")
    if a.from_json:  # the record's own methods, date and notes: the section comes out as it was written
        rec = json.loads(a.from_json.read_text())
        methods = rec.get("methods", methods)
    else:
        rows = variant_records(a.data, a.cache, methods, a.frames, progress=lambda m: print(m, flush=True))
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
        rec = {"commit": commit, "date": datetime.date.today().isoformat(), "frames": a.frames, "methods": methods,
               "notes": [], "rows": rows}
        if a.json:
            a.json.write_text(json.dumps(rec, indent=1))
    if a.update_benchmarks:
        update(a.update_benchmarks, variant_table(rec["rows"], methods, rec["commit"], rec["frames"],
                                                  rec.get("date", ""), rec.get("notes", ())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
