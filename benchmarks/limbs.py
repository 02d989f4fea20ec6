"""Limb agreement between different real characters of the validation split (``hmc_usd.eval.limbs``).

Each validation humanoid with clips drives every validation humanoid of another family (its
unrigged copy); each method's result is scored by the mean angle between its limb bones and the
source's (degrees; the target's bones through its own rig, which the method never sees).  Also
each source onto its own copy (``copy``: where copying is exactly right).  Writes a JSON record and,
with ``--update-benchmarks``, the section "## Limb agreement (real characters)" of BENCHMARKS.md.

    PYTHONPATH=. python benchmarks/limbs.py --methods hmc,nn-transfer,rest-pose \
        --json benchmarks/limbs.json --update-benchmarks BENCHMARKS.md
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path




def update(path: Path, section: str) -> None:
    from hmc_usd.eval.limbs import HEADER
    from hmc_usd.eval.report import replace_section

    replace_section(path, HEADER.removeprefix("## "), section)


def main(argv=None) -> int:
    from hmc_usd.eval.limbs import limb_records, limb_table

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("../shared/data"))
    ap.add_argument("--cache", type=Path, default=Path(".cache/real_lib"))
    ap.add_argument("--methods", default="hmc,nn-transfer,rest-pose")
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--only", nargs="*", help="SRC>TGT pairs to run")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--update-benchmarks", type=Path)
    a = ap.parse_args(argv)
    if not (a.data / "real_lib").is_dir():
        print(f"limbs: {a.data / 'real_lib'} is missing", file=sys.stderr)
        return 2
    methods = a.methods.split(",")
    rows = limb_records(a.data, a.cache, methods, a.frames, a.only, progress=lambda s: print(s, flush=True))
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    if a.json:
        a.json.write_text(json.dumps({"commit": commit, "frames": a.frames, "rows": rows}, indent=1))
    if a.update_benchmarks:
        update(a.update_benchmarks, limb_table(rows, methods, commit, a.frames))
    return 0


if __name__ == "__main__":
    sys.exit(main())
