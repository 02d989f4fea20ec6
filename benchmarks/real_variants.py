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
import tempfile
import time
from pathlib import Path

import numpy as np

HEADER = "## Real-character variant sets"
KINDS = ("proportion", "rest", "copy")
CLIPS = {"KayKit_Barbarian": "Walking_B", "KayKit_Mage": "Walking_A", "KayKit_Rogue": "Walking_A",
         "KayKit_Rogue_Hooded": "Walking_A"}


def run(data: Path, cache: Path, methods: list, frame_count: int) -> list:
    from hmc_usd.eval import limbs as L
    from hmc_usd.eval import real_lib as R
    from hmc_usd.eval.real_variants import score_variant
    from hmc_usd.eval.suite import parse_method_spec

    val = [c for c in R.split(data, "val", humanoid=True)]
    files = R.import_library(data, cache, names={c.name for c in val})
    rows = []
    work = Path(tempfile.mkdtemp(prefix="hmc_variants_"))
    for c in val:
        rig = L.load_rig(c.file, c.name)
        if not rig.plan.char.clips:
            continue
        for kind in KINDS:
            for m in methods:
                name, opts = parse_method_spec(m)
                t0 = time.perf_counter()
                try:
                    r = score_variant(name, rig, files[c.name][0], kind, work, clip=CLIPS.get(c.name),
                                      frame_count=frame_count, method_options=opts or None)
                    row = {"character": c.name, "kind": kind, "method": m, **r, "seconds": time.perf_counter() - t0}
                except Exception as exc:  # a row per case, whatever happens
                    row = {"character": c.name, "kind": kind, "method": m, "error": f"{type(exc).__name__}: {exc}"}
                rows.append(row)
                print(json.dumps(row), flush=True)
    return rows


def _gmean_ratio(rows, kind, a, b):
    by = {(r["character"], r["method"]): r["pmd"] for r in rows if r["kind"] == kind and "pmd" in r}
    ratios = [by[(c, a)] / by[(c, b)] for (c, m) in by if m == a and (c, b) in by and by[(c, b)] > 0]
    return float(np.exp(np.mean(np.log(np.maximum(ratios, 1e-6))))) if ratios else float("nan"), len(ratios)


def table(rows, methods, commit, frame_count) -> str:
    lines = [HEADER, "",
             f"{datetime.date.today().isoformat()}, commit {commit} (`benchmarks/real_variants.py`, up to {frame_count} "
             "frames a clip, CPU). PMD ×10⁻² of the height. Each **validation** humanoid with a clip "
             "(`hmc_usd/eval/real_lib.py`) drives a variant of itself, delivered unrigged, with exact ground truth "
             "from its own rig (`hmc_usd/eval/real_variants.py`): `proportion` (arm bones 1.25×, leg bones 0.85×), "
             "`rest` (re-posed before binding: upper arms 40° down, thighs 8° apart), `copy` (its own unrigged copy).",
             ""]
    chars = sorted({r["character"] for r in rows})
    lines += ["| character | " + " | ".join(f"{k} {m}" for k in KINDS for m in methods) + " |",
              "|---|" + "---:|" * (len(KINDS) * len(methods))]
    for c in chars:
        cells = []
        for k in KINDS:
            for m in methods:
                r = next((r for r in rows if (r["character"], r["kind"], r["method"]) == (c, k, m)), None)
                cells.append("–" if r is None else ("failed" if "error" in r else f"{r['pmd']:.2f}"))
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    lines.append("")
    if len(methods) >= 2:
        a, b = methods[0], methods[1]
        parts = []
        for k in KINDS:
            g, n = _gmean_ratio(rows, k, a, b)
            parts.append(f"{k} {g:.2f}× ({n} cases)")
        lines += [f"{a} against {b}, geometric mean of per-case PMD ratios: " + "; ".join(parts) + ".", ""]
    return "\n".join(lines)


def update(path: Path, section: str) -> None:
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
    methods = a.methods.split(",")
    if a.from_json:
        rec = json.loads(a.from_json.read_text())
        rows, commit, frames = rec["rows"], rec["commit"], rec["frames"]
    else:
        rows = run(a.data, a.cache, methods, a.frames)
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
        frames = a.frames
        if a.json:
            a.json.write_text(json.dumps({"commit": commit, "frames": frames, "rows": rows}, indent=1))
    if a.update_benchmarks:
        update(a.update_benchmarks, table(rows, methods, commit, frames))
    return 0


if __name__ == "__main__":
    sys.exit(main())
