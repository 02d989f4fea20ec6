"""``hmc-usd import`` on every character of the real-character library, checked against the file's own skinning.

For each glTF / GLB file under ``DATA/real_lib``: import it (:func:`hmc_usd.usd.from_gltf.write_import`,
with the unrigged copy), then :func:`~hmc_usd.usd.gltf_check.check_import` at 3 frames of every clip
(the rest pose for a file without clips): the largest distance between UsdSkel's skinning of the
written stage and :func:`hmc_usd.gltf.posed_points`, over the bind pose's height.  Writes a JSON
record and, with ``--update-benchmarks``, the section "## Importing glTF characters" of BENCHMARKS.md.

    python benchmarks/import_library.py --data ../shared/data --out runs/import_lib \
        --json benchmarks/import_library.json --update-benchmarks BENCHMARKS.md
"""

from __future__ import annotations

import argparse
import datetime
import json
import subprocess
import sys
import time
from pathlib import Path

HEADER = "## Importing glTF characters"
TOLERANCE = 1e-5


def run(data: Path, out: Path, names=None) -> list:
    from hmc_usd.usd.from_gltf import write_import
    from hmc_usd.usd.gltf_check import check_import

    lib = data / "real_lib"
    files = sorted(p for p in lib.iterdir() if p.suffix in (".glb", ".gltf"))
    if names:
        files = [p for p in files if p.stem in names]
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for f in files:
        t0 = time.perf_counter()
        row = {"file": f.name}
        try:
            s = write_import(f, out / f"{f.stem}.usdc", out / f"{f.stem}_target.usdc", overwrite=True)
            t_imp = time.perf_counter() - t0
            c = check_import(f, out / f"{f.stem}.usdc", frames_per_clip=3)
            row.update(joints=s["joints"], meshes=s["meshes"], rigid=s["rigidMeshes"], vertices=s["vertices"],
                       clips=len(s["clips"]), frames=c["frames"], up=s["up"], height=c["height"],
                       max_rel=c["max_rel"], import_s=t_imp, zero_weight=s["zeroWeightVertices"])
        except Exception as exc:  # a row per file, whatever happens
            row["error"] = f"{type(exc).__name__}: {exc}"
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def table(rows: list, commit: str) -> str:
    ok = [r for r in rows if "error" not in r and r["max_rel"] <= TOLERANCE]
    lines = [HEADER, "",
             f"`hmc-usd import` on every file of `../shared/data/real_lib/` ({len(rows)} characters; "
             f"{datetime.date.today().isoformat()}, commit {commit}; `benchmarks/import_library.py`). Each is "
             "imported with its unrigged copy, then UsdSkel's skinning of the written stage is compared with "
             "the glTF file's own (our reader, `hmc_usd/gltf.py`: the spec's skinning, the skinned node's "
             "transform ignored) at 3 frames of every clip (first, middle, last; the rest pose where a file "
             "has no clip). Error: the largest vertex distance over the bind pose's height. "
             f"**{len(ok)} of {len(rows)} within {TOLERANCE:g}.**", "",
             "SkelAnimation holds scales as half floats: where a clip's scales are not exactly representable "
             "(Blender's 0.99994-style noise), the importer re-solves each joint's translation against its "
             "ancestors' rounded scales, so joint origins stay exact and only each bone's own frame carries the "
             "rounding (M2M_Dragon 8.0e-6 with it, 2.3e-5 without).", "",
             ]
    over = [r for r in rows if "error" not in r and r["max_rel"] > TOLERANCE]
    if over:
        lines += [f"Over {TOLERANCE:g}: " + ", ".join(f"`{r['file']}` ({r['max_rel']:.1e})" for r in over)
                  + ": leg bones whose own scale wobbles by up to 1e-4 around 1 in their clips; half floats hold 1 ± "
                  "2.4e-4 steps, so each such bone's own frame is off by its rounding (the joint origins are exact).", ""]
    lines += [
             "| file | joints | meshes (rigid) | vertices | clips | frames checked | up | max error / height | import s |",
             "|---|---:|---:|---:|---:|---:|---|---:|---:|"]
    for r in rows:
        if "error" in r:
            lines.append(f"| `{r['file']}` | | | | | | | **failed**: {r['error']} | |")
            continue
        lines.append(f"| `{r['file']}` | {r['joints']} | {r['meshes']} ({r['rigid']}) | {r['vertices']} | {r['clips']} | "
                     f"{r['frames']} | {r['up']} | {r['max_rel']:.1e} | {r['import_s']:.1f} |")
    lines.append("")
    return "\n".join(lines)


def update(path: Path, section: str) -> None:
    from hmc_usd.eval.report import replace_section

    replace_section(path, HEADER.removeprefix("## "), section)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("../shared/data"))
    ap.add_argument("--out", type=Path, default=Path("runs/import_lib"))
    ap.add_argument("--only", nargs="*", help="file stems to run (default: all)")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--update-benchmarks", type=Path)
    ap.add_argument("--from-json", type=Path, help="rewrite the section from a record this script wrote, without rerunning")
    a = ap.parse_args(argv)
    if a.from_json:
        rec = json.loads(a.from_json.read_text())
        if a.update_benchmarks:
            update(a.update_benchmarks, table(rec["rows"], rec["commit"]))
        return 0
    if not (a.data / "real_lib").is_dir():
        print(f"import_library: {a.data / 'real_lib'} is missing", file=sys.stderr)
        return 2
    rows = run(a.data, a.out, a.only)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    if a.json:
        a.json.write_text(json.dumps({"commit": commit, "rows": rows}, indent=1))
    if a.update_benchmarks:
        update(a.update_benchmarks, table(rows, commit))
    bad = [r for r in rows if "error" in r or r["max_rel"] > TOLERANCE]
    print(f"{len(rows) - len(bad)} of {len(rows)} within {TOLERANCE:g}", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
