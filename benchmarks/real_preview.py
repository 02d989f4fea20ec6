"""The picture of a T-posed multi-piece target driven by an A-posed walk, through the command line.

CesiumMan (A-posed, one skinned mesh; CC-BY 4.0 © 2017 Cesium, Khronos glTF sample assets) walks; the
target is KayKit Rogue's unrigged copy (T-posed chibi, 12 meshes, 29 welded pieces, props on its hand bones;
CC0, Kay Lousberg), both validation characters of the real library, imported with ``hmc-usd import``.
For each method a user would run::

    hmc-usd retarget pair.usda -t /World/KayKit_Rogue_Target -s /World/CesiumMan --method M --shot shot_M.usda
    hmc-usd preview shot_M.usda -o benchmarks/real_preview_M.png --frames ...

    PYTHONPATH=. python benchmarks/real_preview.py [--methods hmc,nn-transfer,rest-pose] [--out benchmarks]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

SOURCE, TARGET = "CesiumMan", "KayKit_Rogue"


def _exe() -> str:
    return shutil.which("hmc-usd") or str(Path(sys.executable).with_name("hmc-usd"))


def pair_stage(path: Path, target_usd: Path, source_usd: Path) -> None:
    """A stage file sublayering [target copy, source], with the source's time range, units and up axis."""
    from hmc_usd.eval.tasks import compose_stage

    compose_stage([target_usd, source_usd], times_from=source_usd).GetRootLayer().Export(str(path))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("../shared/data"))
    ap.add_argument("--cache", type=Path, default=Path(".cache/real_lib"))
    ap.add_argument("--methods", default="hmc,nn-transfer,rest-pose")
    ap.add_argument("--frames", default="1,11,21,31,41,51")
    ap.add_argument("--out", type=Path, default=Path("benchmarks"))
    ap.add_argument("--weights", type=Path, help="hmc only: a checkpoint (the picture is named real_preview_hmc_<its folder's name>)")
    a = ap.parse_args(argv)
    if not (a.data / "real_lib").is_dir():
        print(f"real_preview: {a.data / 'real_lib'} is missing", file=sys.stderr)
        return 2
    from hmc_usd.eval import real_lib as R

    files = R.import_library(a.data, a.cache, names={SOURCE, TARGET})
    work = Path(tempfile.mkdtemp(prefix="hmc_preview_"))
    try:
        stage = work / "pair.usda"
        pair_stage(stage, files[TARGET][1], files[SOURCE][0])
        for m in a.methods.split(","):
            extra = ["--weights", str(a.weights)] if a.weights and m == "hmc" else []
            tag = m + (f"_{a.weights.parent.name}" if extra else "")
            shot = work / f"shot_{tag}.usda"
            subprocess.run([_exe(), "retarget", str(stage), "-t", f"/World/{TARGET}_Target", "-s", f"/World/{SOURCE}",
                            "--method", m, *extra, "-o", str(work / f"result_{tag}.usdc"), "--shot", str(shot), "-q"],
                           check=True)
            png = a.out / f"real_preview_{tag}.png"
            subprocess.run([_exe(), "preview", str(shot), "-o", str(png), "--frames", a.frames, "--views", "front,side",
                            "--size", "160", "--overwrite"], check=True)
            print(png)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
