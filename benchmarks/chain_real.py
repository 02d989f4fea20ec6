"""A retarget of a retarget on the real characters, through the command line and USD layers.

For each real character S (``../shared/data/real``) and an intermediate T, as a user chains it:

1. ``hmc-usd retarget`` a stage sublayering [T's unrigged copy, S] onto T, with ``--shot``;
2. ``hmc-usd retarget`` a stage sublayering [S's unrigged copy, that shot] with T's result as the
   (point-cache) source onto S's unrigged copy;
3. score the final points against S's own frames (PMD ×10⁻², S's height), and the rest pose
   (S's copy left still) the same way.

The second leg reads T's result as a point cache whose rest is the authored default points
(T as delivered), not the first retargeted frame (``hmc_usd.usd.read_source.point_cache_rest``).

    python benchmarks/chain_real.py                         # hmc, every real character
    python benchmarks/chain_real.py --method nn-transfer --update-benchmarks
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
REAL = REPO.parent / "shared" / "data" / "real"
#: S → T: the two humanoids through each other; the bending cylinder through CesiumMan.
CHAINS = (("CesiumMan", "RiggedFigure"), ("RiggedFigure", "CesiumMan"), ("RiggedSimple", "CesiumMan"))


def _stage(path: Path, sublayers: list, like: Path) -> None:
    from pxr import Sdf, Usd, UsdGeom

    ref = Usd.Stage.Open(str(like))
    layer = Sdf.Layer.CreateNew(str(path))
    layer.subLayerPaths = [str(p) for p in sublayers]
    layer.startTimeCode, layer.endTimeCode = ref.GetStartTimeCode(), ref.GetEndTimeCode()
    layer.timeCodesPerSecond = ref.GetTimeCodesPerSecond()
    layer.framesPerSecond = ref.GetFramesPerSecond()
    stage = Usd.Stage.Open(layer)
    UsdGeom.SetStageMetersPerUnit(stage, UsdGeom.GetStageMetersPerUnit(ref))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.GetStageUpAxis(ref))
    layer.Save()


def _run(*args) -> None:
    exe = shutil.which("hmc-usd") or str(Path(sys.executable).with_name("hmc-usd"))
    proc = subprocess.run([exe, *map(str, args)], capture_output=True, text=True)
    if proc.returncode:
        raise SystemExit(f"hmc-usd {' '.join(map(str, args))}: {proc.stderr.strip()}")


def chain(s: str, t: str, method: str, work: Path) -> dict:
    from hmc_usd.usd.read_source import read_source
    from hmc_usd.usd.stage import open_stage

    first = work / f"{s}_to_{t}.usda"
    _stage(first, [REAL / f"{t}_target.usda", REAL / f"{s}.usda"], REAL / f"{s}.usda")
    _run("retarget", first, "--target", f"/World/{t}_Target", "--source", f"/World/{s}", "--method", method,
         "-o", work / f"{s}_to_{t}.hmc.usdc", "--shot", work / f"{s}_to_{t}_shot.usda", "--overwrite", "-q")
    back = work / f"{s}_to_{t}_to_{s}.usda"
    _stage(back, [REAL / f"{s}_target.usda", work / f"{s}_to_{t}_shot.usda"], REAL / f"{s}.usda")
    _run("retarget", back, "--target", f"/World/{s}_Target", "--source", f"/World/{t}_Target", "--method", method,
         "-o", work / f"{s}_cycle.hmc.usdc", "--shot", work / f"{s}_cycle_shot.usda", "--overwrite", "-q")
    from hmc_usd.eval.tasks import reorder_to_target
    from hmc_usd.usd.read_skel import read_skinned
    from hmc_usd.usd.read_target import read_target

    final = open_stage(str(work / f"{s}_cycle_shot.usda"))
    result = read_source(final, f"/World/{s}_Target")  # in S_Target's own mesh order
    via = read_source(final, f"/World/{t}_Target")
    char = read_skinned(open_stage(str(REAL / f"{s}.usda")), f"/World/{s}", result.times)
    gt = reorder_to_target(char.frames, [m.prim_path for m in char.meshes], [(m.start, m.count) for m in char.meshes],
                           read_target(open_stage(str(REAL / f"{s}_target.usda")), f"/World/{s}_Target"))
    h = float(np.ptp(result.rest_vertices[:, 1]))
    pmd = float(np.linalg.norm(result.frames - gt, axis=-1).mean() / h * 100)
    rest = float(np.linalg.norm(result.rest_vertices[None] - gt, axis=-1).mean() / h * 100)
    return {"source": s, "via": t, "method": method, "frames": int(len(result.times)), "pmd": pmd,
            "rest_pose_pmd": rest, "second_leg_rest": via.rest}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--method", default="hmc")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--update-benchmarks", action="store_true", help="write BENCHMARKS.md ## Retarget of a retarget")
    args = ap.parse_args(argv)
    if not REAL.is_dir():
        print(f"chain_real: {REAL} is missing (the real characters)", file=sys.stderr)
        return 2
    work = Path(tempfile.mkdtemp(prefix="hmc_chain_"))
    try:
        rows = []
        for s, t in CHAINS:
            rows.append(chain(s, t, args.method, work))
            r = rows[-1]
            print(f"{s} -> {t} -> {s} [{args.method}]: PMD {r['pmd']:.2f} (rest pose {r['rest_pose_pmd']:.2f}); "
                  f"second leg's source rest: {r['second_leg_rest']}", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    if args.update_benchmarks:
        import subprocess as sp

        from hmc_usd.eval.report import replace_section

        commit = sp.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
        lines = ["A retarget of a retarget, as a user chains it: `hmc-usd retarget` S onto T's unrigged copy "
                 "with `--shot`, then T's result (a point cache whose rest is its authored default points) onto S's "
                 "unrigged copy; PMD ×10⁻² against S's own frames (S's height), every frame of each clip. "
                 f"`python benchmarks/chain_real.py --method {args.method} --update-benchmarks` "
                 f"(commit {commit}, 2-core CPU).", "",
                 "| S → T → S | frames | method | PMD | rest pose |", "|---|---:|---|---:|---:|"]
        for r in rows:
            lines.append(f"| {r['source']} → {r['via']} → {r['source']} | {r['frames']} | {r['method']} | "
                         f"{r['pmd']:.2f} | {r['rest_pose_pmd']:.2f} |")
        replace_section(REPO / "BENCHMARKS.md", "Retarget of a retarget", "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
