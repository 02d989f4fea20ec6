"""I/O benchmark: read a 20k-vertex target, write its 120-frame result (points, rig, shot).

Builds a synthetic input stage in a temporary directory (Y-up, metres; one
Xform target holding two Meshes totalling V vertices), then times, median of
``--repeat`` runs:

* read: ``Usd.Stage.Open`` + :func:`hmc_usd.usd.read_target.read_target`;
* write: :func:`hmc_usd.usd.write.write_result` for the points layer
  (``.usdc`` and ``.usda``), and points + rig + shot layers (``.usdc``),
  with P = 40 rigid parts and top-k = 4.

Prints the table and replaces (or appends) the "## I/O" section of
BENCHMARKS.md (``--dry-run``: print only).

Usage: ``python benchmarks/bench_io.py [--vertices 20000] [--frames 120] [--repeat 5] [--dry-run]``
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import hmc_usd  # noqa: F401  (registers the schema before any stage is opened)
from hmc_usd.geometry.skinning import lbs
from hmc_usd.structures import MethodOutput
from hmc_usd.usd.write import write_result

REPO = Path(__file__).resolve().parents[1]
SECTION = "## I/O"


def build_stage(path: Path, v_count: int) -> str:
    """Two grid meshes (60 % / 40 % of ``v_count`` vertices) under /World/Target."""
    from pxr import Gf, Usd, UsdGeom, Vt

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(24)
    stage.SetStartTimeCode(1)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    UsdGeom.Xform.Define(stage, "/World/Target").AddTranslateOp().Set(Gf.Vec3d(1, 0, 0))
    for name, n, offset in (("Body", int(v_count * 0.6), 0.0), ("Cloth", v_count - int(v_count * 0.6), 0.3)):
        cols = int(np.sqrt(n))
        rows = int(np.ceil(n / cols))
        g = np.stack(np.meshgrid(np.linspace(0, 0.5, cols), np.linspace(0, 1.8, rows)), -1).reshape(-1, 2)[:n]
        pts = np.column_stack([g[:, 0], g[:, 1], np.full(n, offset) + 0.05 * np.sin(8 * g[:, 1])])
        quads = [
            [r * cols + c, r * cols + c + 1, (r + 1) * cols + c + 1, (r + 1) * cols + c]
            for r in range(rows - 1)
            for c in range(cols - 1)
            if (r + 1) * cols + c + 1 < n
        ]
        mesh = UsdGeom.Mesh.Define(stage, f"/World/Target/{name}")
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)))
        mesh.CreateFaceVertexCountsAttr([4] * len(quads))
        mesh.CreateFaceVertexIndicesAttr(np.asarray(quads, dtype=np.int32).ravel().tolist())
        mesh.AddRotateYOp().Set(15.0)
    stage.GetRootLayer().Save()
    del stage  # close it: the read benchmark must parse the file
    return "/World/Target"


def fake_output(rest: np.ndarray, t_count: int, p_count: int, seed: int = 0) -> MethodOutput:
    """Smooth part weights and rigid part transforms; points = their LBS."""
    rng = np.random.default_rng(seed)
    centres = rest[rng.choice(len(rest), p_count, replace=False)]
    d2 = ((rest[:, None, :] - centres[None]) ** 2).sum(-1)
    w = np.exp(-d2 / 0.05)
    w = (w / w.sum(1, keepdims=True)).astype(np.float32)
    xf = np.tile(np.eye(4), (t_count, p_count, 1, 1))
    angles = np.linspace(0, 0.5, t_count)
    for t, a in enumerate(angles):
        c, s = np.cos(a), np.sin(a)
        xf[t, :, :3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
        xf[t, :, :3, 3] = centres - centres @ xf[t, 0, :3, :3].T
    return MethodOutput(lbs(rest, w, xf), w, xf)


def median_time(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def run(v_count: int, t_count: int, p_count: int, repeat: int) -> tuple[list, dict]:
    from pxr import Sdf, Usd

    try:
        from hmc_usd.usd.read_target import read_target
    except ImportError:  # readers not there: benchmark writing alone
        read_target = None
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        stage_path = tmp / "input.usda"
        target_path = build_stage(stage_path, v_count)
        if read_target is None:
            raise SystemExit("hmc_usd.usd.read_target is missing; this benchmark needs the reader")

        def read():
            # No stage is kept open between runs, so every run parses the file again.
            s = Usd.Stage.Open(str(stage_path))
            assert not Sdf.Layer.Find(str(stage_path)).dirty
            read_target(s, target_path)

        assert Sdf.Layer.Find(str(stage_path)) is None
        rows.append(("read (open .usda + read_target)", median_time(read, repeat), None))
        stage = Usd.Stage.Open(str(stage_path))
        target = read_target(stage, target_path)
        out = fake_output(target.rest_vertices, t_count, p_count)
        times = np.arange(1.0, t_count + 1.0)
        os.environ.setdefault("SOURCE_DATE_EPOCH", "0")

        def write(name, **kw):
            return write_result(
                str(tmp / name), stage, target, out, times, source_prim="/World/Source", provenance={"method": "bench"},
                top_k=4, **kw
            )

        for label, name, kw in (
            ("write points .usdc", "r.usdc", {}),
            ("write points .usda", "r.usda", {}),
            ("write points + rig + shot .usdc", "rr.usdc", {"rig": True, "shot_path": str(tmp / "shot.usda")}),
        ):
            secs = median_time(lambda: write(name, **kw), repeat)
            size = (tmp / name).stat().st_size
            if kw.get("rig"):
                size += (tmp / "rr.rig.usdc").stat().st_size
            rows.append((label, secs, size))
    meta = {"V": len(target.rest_vertices), "T": t_count, "P": p_count, "repeat": repeat}
    return rows, meta


def section(rows, meta) -> str:
    lines = [
        SECTION,
        "",
        f"`benchmarks/bench_io.py`: a synthetic target of {meta['V']:,} vertices (2 meshes), "
        f"{meta['T']} frames, P = {meta['P']} parts, top-k = 4; median of {meta['repeat']} runs "
        f"on {platform.machine()} ({os.cpu_count()} CPUs shared, Python {platform.python_version()}).",
        "",
        "| step | seconds | file size |",
        "|---|---:|---:|",
    ]
    for label, secs, size in rows:
        lines.append(f"| {label} | {secs:.3f} | {'' if size is None else f'{size / 1e6:.1f} MB'} |")
    lines += [
        "",
        "Write = validation + top-k + authoring (Sdf, one ChangeBlock) + export to a temporary "
        "file + rename. The rig row includes the rig layer (SkelAnimation, bindings, rest "
        "points) and both shot layers; its size is points layer + rig layer.",
        "",
    ]
    return "\n".join(lines)


def write_section(text: str, path: Path = REPO / "BENCHMARKS.md") -> None:
    """Replace (or append) the '## I/O' section of BENCHMARKS.md."""
    from hmc_usd.eval.report import replace_section

    replace_section(path, "I/O", text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vertices", type=int, default=20000)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--parts", type=int, default=40)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--dry-run", action="store_true", help="print only; leave BENCHMARKS.md alone")
    args = ap.parse_args(argv)
    rows, meta = run(args.vertices, args.frames, args.parts, args.repeat)
    text = section(rows, meta)
    print(text)
    if not args.dry_run:
        write_section(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
