"""End-to-end speed on real characters against the job's floor.

``hmc-usd retarget`` with ``--method hmc`` on a shot of two real characters (by default CesiumMan's
walk onto M2M_Human_Female's unrigged copy: 24k vertices in 2 meshes / 84 pieces, 119 frames from
``1:60x0.5``), against the **floor**: what any retargeter of the shot must do — start Python, import
torch and pxr, read and skin the source, read the target, write the points layer.  The floor is
measured as ``--method rest-pose`` (which does all of that but the torch import, and computes
nothing) plus the extra cost of ``import torch`` in a fresh interpreter.  Medians of ``--repeats``
fresh processes each.

    PYTHONPATH=. python benchmarks/bench_real_e2e.py --cache .cache/real_lib
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SHOT = """#usda 1.0
(
    defaultPrim = "World"
    upAxis = "Y"
    metersPerUnit = 1
    timeCodesPerSecond = 30
    framesPerSecond = 30
    startTimeCode = 1
    endTimeCode = 60
    subLayers = [@{target}@, @{source}@]
)
"""


def _wall(cmd) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))}: {proc.stderr[-1500:]}")
    return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("../shared/data"))
    ap.add_argument("--cache", type=Path, default=Path(".cache/real_lib"))
    ap.add_argument("--source", default="CesiumMan")
    ap.add_argument("--target", default="M2M_Human_Female")
    ap.add_argument("--frames", default="1:60x0.5")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    from hmc_usd.eval.real_lib import import_library

    files = import_library(a.data, a.cache, names={a.source, a.target})
    work = Path(tempfile.mkdtemp(prefix="hmc_real_e2e_"))
    try:
        shot = work / "shot.usda"
        shot.write_text(SHOT.format(target=Path(files[a.target][1]).resolve(), source=Path(files[a.source][0]).resolve()))
        exe = Path(sys.executable).parent / "hmc-usd"
        base = [str(exe), "retarget", str(shot), "-t", f"/World/{a.target}_Target", "-s", f"/World/{a.source}",
                "--frames", a.frames, "--overwrite", "-q"]
        rows = {}
        for method in ("hmc", "rest-pose"):
            runs = [_wall(base + ["--method", method, "-o", str(work / f"{method}.usdc")]) for _ in range(a.repeats)]
            rows[method] = runs
        py = [sys.executable, "-c"]
        torch_extra = [_wall(py + ["import torch"]) - _wall(py + ["pass"]) for _ in range(a.repeats)]
        summary = json.loads(subprocess.run(base + ["--method", "hmc", "-o", str(work / "h.usdc"), "--json"],
                                            capture_output=True, text=True).stdout or "{}")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    hmc = float(np.median(rows["hmc"]))
    floor = float(np.median(rows["rest-pose"])) + float(np.median(torch_extra))
    out = {"source": a.source, "target": a.target, "frames": a.frames, "hmc_s": rows["hmc"],
           "rest_pose_s": rows["rest-pose"], "torch_import_s": torch_extra, "hmc_median_s": hmc,
           "floor_s": floor, "ratio": hmc / floor, "vertices": summary.get("target_vertices"),
           "frame_count": summary.get("frame_count"), "route": summary.get("route"), "heads": summary.get("heads")}
    print(json.dumps(out, indent=1))
    print(f"hmc {hmc:.2f} s median, floor {floor:.2f} s: {hmc / floor:.2f}x", file=sys.stderr)
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
