"""Real-character variant sets (``hmc_usd.eval.real_variants``): each validation humanoid's own motion onto
itself re-proportioned, re-posed before binding, and as its own copy; exact ground truth from its rig.

Writes a JSON record and, with ``--update-benchmarks``, the section "## Real-character variant sets".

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
    if a.from_json:
        rec = json.loads(a.from_json.read_text())
        rows, commit, frames = rec["rows"], rec["commit"], rec["frames"]
    else:
        rows = variant_records(a.data, a.cache, methods, a.frames, progress=lambda m: print(m, flush=True))
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
        frames = a.frames
        if a.json:
            a.json.write_text(json.dumps({"commit": commit, "frames": frames, "rows": rows}, indent=1))
    if a.update_benchmarks:
        update(a.update_benchmarks, variant_table(rows, methods, commit, frames, datetime.date.today().isoformat()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
