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
import datetime
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HEADER = "## Limb agreement (real characters)"
#: (source, clip) of the validation split that drive the others.
SOURCES = (("CesiumMan", None), ("RiggedFigure", None), ("KayKit_Rogue", "Walking_A"), ("KayKit_Barbarian", "Walking_B"))


def run(data: Path, cache: Path, methods: list, frame_count: int, only=None) -> list:
    from hmc_usd.data import real_lib as R
    from hmc_usd.eval import limbs as L

    val = R.split(data, "val", humanoid=True)
    fam = {c.name: c.family for c in val}
    files = R.import_library(data, cache, names={c.name for c in val})
    rigs = {c.name: L.load_rig(c.file, c.name) for c in val}
    rows = []
    for src, clip in SOURCES:
        if src not in rigs:
            continue
        targets = [c.name for c in val if fam[c.name] != fam[src]] + [src]
        for tgt in targets:
            if only and f"{src}>{tgt}" not in only:
                continue
            for m in methods:
                t0 = time.perf_counter()
                try:
                    r = L.score_pair(m, rigs[src], files[src][0], rigs[tgt], files[tgt][1], clip=clip,
                                     frame_count=frame_count)
                    row = {"source": src, "clip": clip, "target": tgt, "method": m, "kind": "copy" if tgt == src else "pair",
                           **r, "seconds": time.perf_counter() - t0}
                except Exception as exc:  # one row per case, whatever happens
                    row = {"source": src, "clip": clip, "target": tgt, "method": m, "error": f"{type(exc).__name__}: {exc}"}
                rows.append(row)
                print(json.dumps({k: v for k, v in row.items() if k != "bones"}), flush=True)
    return rows


def table(rows: list, methods: list, commit: str, frame_count: int) -> str:
    ok = [r for r in rows if "error" not in r]
    lines = [HEADER, "",
             f"{datetime.date.today().isoformat()}, commit {commit} (`benchmarks/limbs.py`, {frame_count} frames a clip, "
             "CPU). Mean angle (degrees) between the limb bones (upper arm, forearm, thigh, shin, left and right) of the "
             "result and of the source, each read off the skin around its joints through the character's own rig (the "
             "target's rig is never shown to the method), in each character's body frame. Every character is of the "
             "**validation split** (`hmc_usd/data/real_lib.py`: Cesium pair, KayKit family, Kenney); pairs are across "
             "families. `copy`: the source onto its own unrigged copy.", ""]
    head = "| source → target | " + " | ".join(methods) + " |"
    lines += [head, "|---|" + "---:|" * len(methods)]
    keys = sorted({(r["source"], r["target"], r["kind"]) for r in rows}, key=lambda k: (k[2] == "copy", k[0], k[1]))
    for s, t, kind in keys:
        cells = []
        for m in methods:
            r = next((r for r in rows if (r["source"], r["target"], r["method"]) == (s, t, m)), None)
            cells.append("–" if r is None else ("failed" if "error" in r else f"{r['mean']:.1f}"))
        lines.append(f"| {s} → {t}{' (copy)' if kind == 'copy' else ''} | " + " | ".join(cells) + " |")
    for kind in ("pair", "copy"):
        means = []
        for m in methods:
            v = [r["mean"] for r in ok if r["method"] == m and r["kind"] == kind]
            means.append(f"**{np.mean(v):.1f}**" if v else "–")
        lines.append(f"| mean over {kind}s | " + " | ".join(means) + " |")
    lines.append("")
    by_bone = {m: np.mean([[r["bones"][b] for b in r["bones"]] for r in ok if r["method"] == m and r["kind"] == "pair"],
                          axis=0) for m in methods if any(r["method"] == m and r["kind"] == "pair" for r in ok)}
    if by_bone:
        bones = list(next(r["bones"] for r in ok))
        lines += ["Per bone, over the pairs:", "", "| method | " + " | ".join(bones) + " |",
                  "|---|" + "---:|" * len(bones)]
        for m, v in by_bone.items():
            lines.append(f"| {m} | " + " | ".join(f"{x:.1f}" for x in v) + " |")
        lines.append("")
    return "\n".join(lines)


def update(path: Path, section: str) -> None:
    text = path.read_text()
    if HEADER in text:
        start = text.index(HEADER)
        nxt = text.find("\n## ", start + len(HEADER))
        text = text[:start] + section + (text[nxt + 1:] if nxt >= 0 else "")
    else:
        text = text.rstrip("\n") + "\n\n" + section
    path.write_text(text)


def main(argv=None) -> int:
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
    rows = run(a.data, a.cache, methods, a.frames, a.only)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    if a.json:
        a.json.write_text(json.dumps({"commit": commit, "frames": a.frames, "rows": rows}, indent=1))
    if a.update_benchmarks:
        update(a.update_benchmarks, table(rows, methods, commit, a.frames))
    return 0


if __name__ == "__main__":
    sys.exit(main())
