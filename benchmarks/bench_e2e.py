"""End-to-end speed and memory of ``hmc-usd retarget`` as a whole process.

For each (target vertices V, frames T) in the grid, writes a synthetic stage
(a skinned, bending and walking cylinder as the source with
``--source-vertices`` vertices and 8 joints; an unrigged cylinder of about V
vertices as the target), runs ``hmc-usd retarget STAGE --target /World/Target
--json`` in a fresh process (``--repeats`` times, median; cells with
V·T > ``--once-above`` run once) and records:

* wall time of the process (including Python start and imports); ``start`` is
  wall − the command's own total (interpreter start, CLI imports, exit),
* the command's own breakdown (``seconds``): ``read`` (stage, source, target),
  ``load`` (method imports), ``setup`` (frame-independent method work:
  correspondences, parts, target weights), ``frames`` (per-frame part fits),
  ``write`` (all layers) of which ``skin`` (streamed LBS) and ``export``,
* peak RSS of the child process (``os.wait4``) and the output file size.

Then fits the marginal cost per extra frame (least-squares slope of wall time
against T, per V), and draws log-log plots of time against vertices and
against frames.

    python benchmarks/bench_e2e.py                       # 5k/20k × 30/120, nn-transfer
    python benchmarks/bench_e2e.py --full --json benchmarks/e2e.json --plot benchmarks/e2e.png
    python benchmarks/bench_e2e.py --method rest-pose --vertices 20000 --frames 30,120
    python benchmarks/bench_e2e.py --method hmc --vertices 16000 --frames 120 --pieces 80   # multi-piece target

Goals (issue 6, 2-core machine): 120 frames onto 20k vertices ≤ 5 s including
process start; ≤ 10 ms per extra frame; 200k × 1000 with peak RSS ≤ output
size + 1.5 GB.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def cylinder(rings: int, segments: int, height: float, radius: float):
    """Closed-side cylinder along Y from 0 to ``height``: (rings·segments, 3) vertices, triangles."""
    y = np.linspace(0.0, height, rings)
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    v = np.stack(np.broadcast_arrays(radius * np.cos(a)[None], y[:, None], radius * np.sin(a)[None]), -1)
    v = v.reshape(-1, 3)
    r, s = np.meshgrid(np.arange(rings - 1), np.arange(segments), indexing="ij")
    i0 = r * segments + s
    i1 = r * segments + (s + 1) % segments
    faces = np.concatenate([np.stack([i0, i1, i1 + segments], -1), np.stack([i0, i1 + segments, i0 + segments], -1)])
    return v, faces.reshape(-1, 3)


def _ring_shape(n_vertices: int):
    segments = max(8, int(round(np.sqrt(n_vertices / 2.0))))
    rings = max(2, int(round(n_vertices / segments)))
    return rings, segments


def pieces_target(n_vertices: int, pieces: int, height: float = 1.6, radius: float = 0.25):
    """A multi-piece target: ``pieces`` separate stacked cylinders (gaps between), about ``n_vertices`` in all."""
    vs, fs, n = [], [], 0
    step = height / pieces
    for i in range(pieces):
        v, f = cylinder(*_ring_shape(max(16, n_vertices // pieces)), 0.85 * step, radius * (0.9 + 0.2 * (i % 2)))
        v[:, 1] += i * step
        vs.append(v)
        fs.append(f + n)
        n += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def write_stage(path: Path, target_vertices: int, frames: int, source_vertices: int = 2000, joints: int = 8,
                pieces: int = 1) -> dict:
    """A shot stage with a skinned bending source at ``/World/Source`` and a target at ``/World/Target``."""
    import hmc_usd  # noqa: F401  (schema registration before the first stage)
    from pxr import Usd, UsdGeom
    from scipy.spatial.transform import Rotation

    from hmc_usd.usd.export_skel import export_skinned_character, export_static_mesh, set_stage_metadata

    height = 1.8
    sv, sf = cylinder(*_ring_shape(source_vertices), height, 0.15)
    jy = np.linspace(0.0, height, joints, endpoint=False)
    names = ["J0"]
    for j in range(1, joints):
        names.append(names[-1] + f"/J{j}")
    bind = np.tile(np.eye(4), (joints, 1, 1))
    bind[:, 1, 3] = jy
    rest_local = np.tile(np.eye(4), (joints, 1, 1))
    rest_local[0, 1, 3] = jy[0]
    rest_local[1:, 1, 3] = np.diff(jy)
    # Smooth weights along Y (hat functions around the joints).
    d = np.abs(sv[:, 1:2] - jy[None]) / (jy[1] - jy[0])
    w = np.clip(1.0 - d, 0.0, None) + 1e-6
    w /= w.sum(1, keepdims=True)
    t = np.arange(frames, dtype=np.float64)
    local = np.tile(rest_local, (frames, 1, 1, 1))
    angles = 0.15 * np.sin(2 * np.pi * t / 40.0)[:, None] * np.ones(joints)[None]
    local[:, :, :3, :3] = Rotation.from_euler("z", angles.reshape(-1, 1)).as_matrix().reshape(frames, joints, 3, 3)
    local[:, 0, 0, 3] = 0.01 * t  # walk along X

    stage = Usd.Stage.CreateNew(str(path))
    set_stage_metadata(stage, 24, 1, frames)
    UsdGeom.Xform.Define(stage, "/World")
    export_skinned_character(stage, "/World/Source", sv, sf, w, names, bind, rest_local, local,
                             np.arange(1, frames + 1, dtype=float))
    tv, tf = cylinder(*_ring_shape(target_vertices), 1.6, 0.25) if pieces <= 1 else pieces_target(target_vertices, pieces)
    export_static_mesh(stage, "/World/Target", tv, tf)
    stage.GetRootLayer().Save()
    return {"target_vertices": int(len(tv)), "source_vertices": int(len(sv)), "frames": frames}


def api_child(stage: str, out: str, method: str) -> int:
    """``--runner api``: what ``hmc-usd retarget`` does, through :func:`hmc_usd.api.retarget` only.

    Prints the same ``{"seconds": ...}`` JSON; never reads ``Result.points`` (which
    would materialise (T, V, 3)), so it shows the pipeline's own streaming memory.
    """
    t_start = time.perf_counter()
    from hmc_usd.api import retarget

    result = retarget(stage, target="/World/Target", source="/World/Source", method=method)
    result.write(out, overwrite=True)
    seconds = {k: round(v, 4) for k, v in result.timings.items()}
    seconds["total"] = round(time.perf_counter() - t_start, 4)
    print(json.dumps({"seconds": seconds, "target_vertices": result.vertex_count}))
    return 0


#: Extra ``hmc-usd retarget`` arguments (``--weights``, ``--no-detail``), set by main().
EXTRA_ARGS: list = []


def run_once(stage: Path, out: Path, method: str, runner: str = "cli") -> dict:
    """Run ``hmc-usd retarget`` (or the ``api`` child) in a fresh process; wall time, peak RSS, the JSON summary."""
    if runner == "api":
        cmd = [sys.executable, __file__, "--child", str(stage), str(out), method]
    else:
        # the console script of this interpreter's environment (what a user runs), else on PATH
        local = Path(sys.executable).parent / "hmc-usd"
        exe = str(local) if local.is_file() else shutil.which("hmc-usd")
        cmd = ([exe] if exe else [sys.executable, "-m", "hmc_usd.cli.main"]) + [
            "retarget", str(stage), "--target", "/World/Target", "--source", "/World/Source",
            "--method", method, "-o", str(out), "--overwrite", "--json", "-q", *EXTRA_ARGS]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    stdout = proc.stdout.read()
    stderr = proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): {stderr.decode()[-2000:]}")
    summary = json.loads(stdout)
    seconds = dict(summary.get("seconds", {}))
    seconds["start"] = wall - seconds.get("total", wall)
    return {
        "wall_s": wall,
        "peak_rss_mb": usage.ru_maxrss / 1024.0,  # Linux: kilobytes
        "output_mb": out.stat().st_size / 2**20,
        "seconds": seconds,
    }


def median_run(stage: Path, out: Path, method: str, repeats: int, runner: str = "cli") -> dict:
    """Median over ``repeats`` runs of every figure (wall, RSS, each breakdown entry)."""
    runs = [run_once(stage, out, method, runner) for _ in range(repeats)]
    keys = sorted({k for r in runs for k in r["seconds"]})
    return {
        "wall_s": float(np.median([r["wall_s"] for r in runs])),
        "wall_all_s": [round(r["wall_s"], 3) for r in runs],
        "peak_rss_mb": float(np.median([r["peak_rss_mb"] for r in runs])),
        "output_mb": runs[-1]["output_mb"],
        "seconds": {k: float(np.median([r["seconds"].get(k, 0.0) for r in runs])) for k in keys},
        "repeats": repeats,
    }


def marginal_per_frame(rows, key=None) -> dict:
    """Least-squares slope of wall time (or ``seconds[key]``) against frames, per target size (s / frame)."""
    out = {}
    for v in sorted({r["target_vertices"] for r in rows}):
        pts = sorted((r["frames"], r["wall_s"] if key is None else r["seconds"].get(key, 0.0))
                     for r in rows if r["target_vertices"] == v)
        if len(pts) >= 2:
            f, s = np.array(pts).T
            out[str(v)] = float(np.polyfit(f, s, 1)[0])
    return out


def plot(rows, path: Path) -> None:
    """Log-log wall time against vertices and against frames, and the breakdown of each cell."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b, c) = plt.subplots(1, 3, figsize=(14, 4.2), layout="constrained",
                                  gridspec_kw={"width_ratios": [1, 1, 1.4]})
    for t in sorted({r["frames"] for r in rows}):
        sel = sorted((r["target_vertices"], r["wall_s"]) for r in rows if r["frames"] == t)
        a.loglog(*np.array(sel).T, "o-", label=f"{t} frames")
    for v in sorted({r["target_vertices"] for r in rows}):
        sel = sorted((r["frames"], r["wall_s"]) for r in rows if r["target_vertices"] == v)
        b.loglog(*np.array(sel).T, "o-", label=f"{v} vertices")
    a.plot([20000], [5.0], "r*", ms=10, label="goal: 20k × 120 ≤ 5 s")
    a.set_xlabel("target vertices")
    b.set_xlabel("frames")
    for ax in (a, b):
        ax.set_ylabel("wall time of the whole process (s)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    # Breakdown: share of each cell's wall time per step (100 % stacked), wall time on top.
    labels = [f"{r['target_vertices'] // 1000}k×{r['frames']}" for r in rows]
    wall = np.array([r["wall_s"] for r in rows])
    bottom = np.zeros(len(rows))
    author = [max(0.0, r["seconds"].get("write", 0.0) - r["seconds"].get("skin", 0.0) - r["seconds"].get("export", 0.0))
              for r in rows]
    parts = [("start", "start (+ CLI summary)"), ("read", "read"), ("load", "load"), ("setup", "setup"),
             ("frames", "frames"), ("skin", "skin (write)"), ("export", "export (write)")]
    for key, label in parts + [(None, "author (write)")]:
        vals = np.array(author if key is None else [r["seconds"].get(key, 0.0) for r in rows]) / wall
        c.bar(labels, 100 * vals, bottom=100 * bottom, label=label)
        bottom += vals
    for x, (w, top) in enumerate(zip(wall, bottom)):
        c.text(x, 100 * top + 1, f"{w:.1f}s", ha="center", fontsize=7)
    c.set_ylim(0, 112)
    c.set_ylabel("share of wall time (%)")
    c.tick_params(axis="x", rotation=60, labelsize=7)
    c.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
    method = rows[0]["method"]
    runner = rows[0].get("runner", "cli")
    fig.suptitle(f"hmc-usd retarget end to end ({method}, runner {runner}; medians)", fontsize=9)
    fig.savefig(path, dpi=110)
    plt.close(fig)


#: Breakdown columns of the table (keys of the command's ``seconds``).
STEPS = ("start", "read", "load", "setup", "frames", "skin", "export", "write")


def markdown(rows, marginal, marginal_steps) -> str:
    head = "| target V | frames | wall s | " + " | ".join(STEPS) + " | peak RSS MB | output MB | RSS − output MB |"
    lines = [head, "|" + "---:|" * (head.count("|") - 1)]
    for r in rows:
        s = r["seconds"]
        lines.append(f"| {r['target_vertices']} | {r['frames']} | {r['wall_s']:.2f} | "
                     + " | ".join(f"{s.get(k, 0.0):.2f}" for k in STEPS)
                     + f" | {r['peak_rss_mb']:.0f} | {r['output_mb']:.1f} | {r['peak_rss_mb'] - r['output_mb']:.0f} |")
    if not marginal:
        return "\n".join(lines)
    lines.append("")
    lines.append("Marginal cost per extra frame (slope of wall time over T = "
                 + "/".join(str(t) for t in sorted({r["frames"] for r in rows})) + "): "
                 + ", ".join(f"{int(v) // 1000}k vertices {1000 * s:.1f} ms" for v, s in marginal.items()) + ".")
    for v, steps in marginal_steps.items():
        lines.append(f"Of which at {int(v) // 1000}k: " + ", ".join(f"{k} {1000 * s:.2f} ms" for k, s in steps.items()) + ".")
    return "\n".join(lines)


def replace_section(path: Path, title: str, body: str) -> None:
    """Replace the ``## title`` section of a markdown file (append it when absent)."""
    from hmc_usd.eval.report import replace_section as _replace

    _replace(path, title, body)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["--child"]:
        return api_child(*argv[1:4])
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--method", default="nn-transfer")
    ap.add_argument("--weights", type=Path, default=None, help="hmc: this checkpoint instead of the shipped one")
    ap.add_argument("--no-detail", action="store_true", help="hmc: without detail transfer (the LBS rig alone)")
    ap.add_argument("--vertices", default=None, help="comma-separated target sizes (default 5000,20000)")
    ap.add_argument("--frames", default=None, help="comma-separated frame counts (default 30,120)")
    ap.add_argument("--full", action="store_true", help="the issue's grid: 5k/20k/200k × 30/120/1000")
    ap.add_argument("--repeats", type=int, default=3, help="runs per cell (median)")
    ap.add_argument("--once-above", type=float, default=1e8, help="cells with V·T above this run once")
    ap.add_argument("--runner", choices=("cli", "api"), default="cli",
                    help="cli: the hmc-usd command; api: hmc_usd.api.retarget + Result.write in a child process")
    ap.add_argument("--source-vertices", type=int, default=2000)
    ap.add_argument("--pieces", type=int, default=1,
                    help="a multi-piece target: this many separate stacked cylinders (piece-aware skinning at work)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--plot", type=Path, default=None)
    ap.add_argument("--keep", type=Path, default=None, help="keep (and reuse) the stages in this folder")
    args = ap.parse_args(argv)
    if args.weights:
        EXTRA_ARGS[:] = ["--weights", str(args.weights)]
    if args.no_detail:
        EXTRA_ARGS.append("--no-detail")
    vs = [int(x) for x in (args.vertices or ("5000,20000,200000" if args.full else "5000,20000")).split(",")]
    ts = [int(x) for x in (args.frames or ("30,120,1000" if args.full else "30,120")).split(",")]

    work = args.keep or Path(tempfile.mkdtemp(prefix="hmc_bench_"))
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    try:
        for v in vs:
            for t in ts:
                stage = work / (f"bench_{v}_{t}.usdc" if args.pieces <= 1 else f"bench_{v}_{t}_p{args.pieces}.usdc")
                meta_path = stage.with_suffix(".json")
                if args.keep and stage.exists() and meta_path.exists():
                    meta = json.loads(meta_path.read_text())
                else:
                    meta = write_stage(stage, v, t, args.source_vertices, pieces=args.pieces)
                    meta_path.write_text(json.dumps(meta))
                repeats = 1 if v * t > args.once_above else args.repeats
                out = work / f"out_{v}_{t}.usdc"
                res = median_run(stage, out, args.method, repeats, args.runner)
                rows.append({**meta, **res, "method": args.method, "runner": args.runner})
                print(f"V={meta['target_vertices']:>7} T={t:>5}: {res['wall_s']:.2f} s wall {res['wall_all_s']}, "
                      f"peak RSS {res['peak_rss_mb']:.0f} MB, output {res['output_mb']:.1f} MB, "
                      f"{ {k: round(x, 3) for k, x in res['seconds'].items()} }", file=sys.stderr, flush=True)
                out.unlink(missing_ok=True)
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    marginal = marginal_per_frame(rows)
    steps = ("read", "frames", "skin", "write")
    marginal_steps = {v: {k: marginal_per_frame([r for r in rows if str(r["target_vertices"]) == v], k)[v]
                          for k in steps} for v in marginal}
    print(markdown(rows, marginal, marginal_steps))
    if args.json:
        from hmc_usd.eval.suite import machine

        args.json.write_text(json.dumps({
            "rows": rows, "marginal_s_per_frame": marginal, "marginal_steps_s_per_frame": marginal_steps,
            "machine": machine(), "load_average": os.getloadavg(),
            "command": "python benchmarks/bench_e2e.py " + " ".join(argv),
        }, indent=2) + "\n")
    if args.plot and rows:
        plot(rows, args.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
