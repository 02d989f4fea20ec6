"""``hmc-usd batch`` against separate ``hmc-usd retarget`` processes, and a batch worker's memory.

Throughput (default): N jobs = shots × targets, built in a temporary folder
from the bundled sample stage (never committed):

* targets: the sample's unrigged Anny bodies (Tall, Stocky, Child; 6,863
  vertices each) midpoint-subdivided and decimated (fast-simplification) to
  the sizes asked for, side by side in one targets layer;
* shots: the sample walker (``sample_stages/assets/walker.usdc``, 13,718
  vertices, 120 frames) sublayered with a different time offset per shot
  (other poses on every frame), over the targets.

The same jobs run (1) as ``hmc-usd batch JOBS --workers W`` (a LocalCluster of
W single-threaded workers) and (2) as one ``hmc-usd retarget`` process per job,
W at a time, each with ``OMP_NUM_THREADS=1`` (W processes on W cores, and the
thread count the workers use, so the outputs can match byte for byte).  It
reports the wall time and the CPU time (user + system of the whole process
tree, from ``getrusage(RUSAGE_CHILDREN)``) of each run over its jobs, the median job time
(batch: the worker's time per job; separate: each process's wall time,
start-up included), and whether every output pair is byte-identical.

    python benchmarks/bench_batch.py                 # 2 shots × 2 targets (5k, 10k), 20 frames
    python benchmarks/bench_batch.py --full --write  # 10 shots × 4 targets (5k-20k), 120 frames = 40 jobs
    python benchmarks/bench_batch.py --full --sample 8 --write   # separate processes for 8 of the 40 only

``--memory``: one job of a 200k-vertex target × 1000 frames (the synthetic
stage of ``bench_e2e.py``) in a one-worker LocalCluster; the worker's peak RSS
(``getrusage``) against the output layer's size + 1.5 GB.

``--write`` replaces the "## Batch" section of BENCHMARKS.md (throughput and,
when run, memory; the section's other parts are kept, among them the killed-workers
part that ``bench_batch_kill.py`` writes).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
SAMPLE = REPO / "sample_stages" / "assets"
TARGET_SOURCES = ["Tall", "Stocky", "Child", "Tall"]


def _env(threads: int | None = None) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["SOURCE_DATE_EPOCH"] = "1700000000"  # the layers' only clock-dependent value
    if threads:
        env["OMP_NUM_THREADS"] = env["MKL_NUM_THREADS"] = str(threads)
    return env


def resample(vertices: np.ndarray, faces: np.ndarray, n: int):
    """A copy of a triangle mesh with about ``n`` vertices: midpoint rounds until it has more, then QEM decimation."""
    import fast_simplification
    import trimesh

    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    while len(v) < n:
        v, f = trimesh.remesh.subdivide(v, f)
    if len(v) > n * 1.02:
        v, f = fast_simplification.simplify(v.astype(np.float32), f.astype(np.int32), target_reduction=1.0 - n / len(v))
    return np.asarray(v, np.float64), np.asarray(f, np.int64)


def write_targets(path: Path, sizes) -> list[str]:
    """A layer of unrigged targets ``/World/T<k>`` resampled from the sample bodies; returns their prim paths."""
    import hmc_usd  # noqa: F401
    from pxr import Gf, Usd, UsdGeom

    src = Usd.Stage.Open(str(SAMPLE / "targets.usdc"))
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, "Y")
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    prims = []
    for k, n in enumerate(sizes):
        body = UsdGeom.Mesh(src.GetPrimAtPath(f"/World/{TARGET_SOURCES[k % len(TARGET_SOURCES)]}/Body"))
        pts = np.asarray(body.GetPointsAttr().Get(), np.float64)
        faces = np.asarray(body.GetFaceVertexIndicesAttr().Get(), np.int64).reshape(-1, 3)
        v, f = resample(pts, faces, n)
        prim = f"/World/T{k}_{len(v) // 1000}k"
        xf = UsdGeom.Xform.Define(stage, prim)
        xf.AddTranslateOp().Set(Gf.Vec3d(1.0 + 0.8 * k, 0.0, 0.0))
        mesh = UsdGeom.Mesh.Define(stage, prim + "/Body")
        mesh.GetPointsAttr().Set(v.astype(np.float32))
        mesh.GetFaceVertexCountsAttr().Set(np.full(len(f), 3, np.int32))
        mesh.GetFaceVertexIndicesAttr().Set(f.astype(np.int32).ravel())
        prims.append(prim)
    stage.GetRootLayer().Save()
    return prims


def write_shots(folder: Path, shots: int, frames: int) -> list[Path]:
    """Shot stages sublayering [targets, walker] with the walker shifted by 3·k frames."""
    from pxr import Sdf

    out = []
    for k in range(shots):
        layer = Sdf.Layer.CreateNew(str(folder / f"shot{k:02d}.usda"))
        layer.subLayerPaths = ["targets.usdc", str(SAMPLE / "walker.usdc")]
        layer.subLayerOffsets[1] = Sdf.LayerOffset(offset=-3.0 * k)
        layer.startTimeCode, layer.endTimeCode = 1, frames
        layer.timeCodesPerSecond = layer.framesPerSecond = 30
        layer.pseudoRoot.SetInfo("upAxis", "Y")
        layer.pseudoRoot.SetInfo("metersPerUnit", 1.0)
        layer.Save()
        out.append(folder / layer.identifier.rsplit("/", 1)[-1])
    return out


def _sha(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _children_cpu() -> float:
    """CPU seconds (user + system) of every finished child process and their reaped descendants."""
    import resource

    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def run_batch(jobs_file: Path, workers: int) -> dict:
    t0 = time.perf_counter()
    cpu0 = _children_cpu()
    proc = subprocess.run([str(BIN / "hmc-usd"), "batch", str(jobs_file), "--workers", str(workers), "--json",
                           "--overwrite"], capture_output=True, text=True, env=_env())
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"hmc-usd batch failed ({proc.returncode}): {proc.stderr.strip()[-2000:]}")
    summary = json.loads(proc.stdout)
    return {"wall": wall, "cpu": _children_cpu() - cpu0, "job_seconds": [r["seconds"] for r in summary["results"]],
            "summary": summary}


def run_separate(commands, parallel: int) -> dict:
    """Each command in its own process, ``parallel`` at a time; wall time of each and of all."""
    t0 = time.perf_counter()
    cpu0 = _children_cpu()
    pending = list(enumerate(commands))
    running, seconds = {}, [0.0] * len(commands)
    while pending or running:
        while pending and len(running) < parallel:
            i, cmd = pending.pop(0)
            running[i] = (subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                           env=_env(threads=1)), time.perf_counter())
        for i, (proc, start) in list(running.items()):
            if proc.poll() is not None:
                if proc.returncode != 0:
                    raise SystemExit(f"{' '.join(commands[i])} failed: {proc.stderr.read().strip()[-2000:]}")
                seconds[i] = time.perf_counter() - start
                del running[i]
        time.sleep(0.05)
    return {"wall": time.perf_counter() - t0, "cpu": _children_cpu() - cpu0, "job_seconds": seconds}


def sample_jobs(n_jobs: int, k: int | None) -> list[int]:
    """Indices of ``k`` jobs spread evenly over the list (all when k is None or ≥ n)."""
    if not k or k >= n_jobs:
        return list(range(n_jobs))
    return sorted({int(round(x)) for x in np.linspace(0, n_jobs - 1, k)})


def throughput(args) -> dict:
    import contextlib

    sizes = [5000, 10000, 15000, 20000][:args.targets] if args.sizes is None else \
        [int(s) for s in args.sizes.split(",")]
    if args.dir:
        Path(args.dir).mkdir(parents=True, exist_ok=True)
        holder = contextlib.nullcontext(str(args.dir))
    else:
        holder = tempfile.TemporaryDirectory(prefix="bench_batch_", dir=args.tmp)
    with holder as tmp:
        return _throughput(Path(tmp), args, sizes)


def _throughput(tmp: Path, args, sizes) -> dict:
    from pxr import Usd, UsdGeom

    from hmc_usd.batching import load_jobs

    jobs_file = tmp / "jobs.toml"
    if not jobs_file.exists():
        prims = write_targets(tmp / "targets.usdc", sizes)
        write_shots(tmp, args.shots, args.frames)
        jobs_file.write_text(
            "[defaults]\n"
            f'frames = "1:{args.frames}"\n'
            'output = "batch/{stem}.{target}.hmc.usdc"\n'
            "[[job]]\n"
            'stage = "shot*.usda"\n'
            f"targets = {json.dumps(prims)}\n")
    jobs = load_jobs(jobs_file)
    prims = list(dict.fromkeys(j.target for j in jobs))
    st = Usd.Stage.Open(str(tmp / "targets.usdc"))
    vertex_counts = [len(UsdGeom.Mesh(st.GetPrimAtPath(p + "/Body")).GetPointsAttr().Get()) for p in prims]
    shots = len({j.stage for j in jobs})
    frames = int(float(jobs[0].frames.split(":")[1]))
    (tmp / "batch").mkdir(exist_ok=True)
    (tmp / "separate").mkdir(exist_ok=True)
    print(f"{len(jobs)} jobs: {shots} shots x {len(prims)} targets ({', '.join(map(str, vertex_counts))} "
          f"vertices), {frames} frames; {args.workers} workers", file=sys.stderr)
    load_before = os.getloadavg()
    saved = Path(args.batch_json) if args.batch_json else None
    if saved and saved.exists():
        bat = json.loads(saved.read_text())
        print(f"batch: {bat['wall']:.1f} s (from {saved})", file=sys.stderr)
    else:
        bat = run_batch(jobs_file, args.workers)
        bat = {"wall": bat["wall"], "cpu": bat["cpu"], "job_seconds": bat["job_seconds"]}
        print(f"batch: {bat['wall']:.1f} s", file=sys.stderr)
        if saved:
            saved.write_text(json.dumps(bat))
    picked = sample_jobs(len(jobs), args.sample)
    commands = []
    for i in picked:
        cmd = jobs[i].command()
        cmd[0] = str(BIN / "hmc-usd")
        cmd[cmd.index("-o") + 1] = str(tmp / "separate" / Path(jobs[i].output).name)
        commands.append(cmd + ["-q", "--overwrite"])
    sep = run_separate(commands, args.workers)
    print(f"separate ({len(picked)} jobs): {sep['wall']:.1f} s", file=sys.stderr)
    same = [_sha(jobs[i].output) == _sha(tmp / "separate" / Path(jobs[i].output).name) for i in picked]
    return {
        "jobs": len(jobs), "shots": shots, "targets": len(prims), "target_vertices": vertex_counts,
        "frames": frames, "workers": args.workers, "separate_jobs": len(picked),
        "batch_wall": bat["wall"], "separate_wall": sep["wall"],
        "batch_per_job": bat["wall"] / len(jobs), "separate_per_job": sep["wall"] / len(picked),
        "batch_cpu_per_job": bat["cpu"] / len(jobs) if bat.get("cpu") else None,
        "separate_cpu_per_job": sep["cpu"] / len(picked),
        "batch_job_median": statistics.median(bat["job_seconds"]) if bat.get("job_seconds") else None,
        "separate_job_median": statistics.median(sep["job_seconds"]),
        "identical": int(sum(same)), "load_before": list(load_before), "load_after": list(os.getloadavg()),
    }


def memory(args) -> dict:
    """One 200k × 1000 job in a one-worker LocalCluster: the worker's peak RSS against the output size."""
    sys.path.insert(0, str(REPO / "benchmarks"))
    from bench_e2e import write_stage
    from distributed import Client, LocalCluster

    import hmc_usd

    with tempfile.TemporaryDirectory(prefix="bench_batch_mem_", dir=args.tmp) as tmp:
        tmp = Path(tmp)
        stage = tmp / "big.usda"
        print(f"writing a {args.memory_vertices}-vertex x {args.memory_frames}-frame stage", file=sys.stderr)
        write_stage(stage, args.memory_vertices, args.memory_frames)
        os.environ.update({k: v for k, v in _env().items() if k in ("PYTHONPATH", "SOURCE_DATE_EPOCH")})
        cluster = LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None,
                               memory_limit=0, env={"OMP_NUM_THREADS": "1"})
        client = Client(cluster)
        try:
            def peak_kb():
                import resource

                return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss

            idle = next(iter(client.run(peak_kb).values()))
            t0 = time.perf_counter()
            out = tmp / "big.hmc.usdc"
            (res,) = hmc_usd.batch([{"stage": str(stage), "target": "/World/Target", "output": str(out),
                                     "method": args.memory_method}], client=client)
            wall = time.perf_counter() - t0
            if res.status != "done":
                raise SystemExit(f"memory job failed: {res.error}")
            peak = next(iter(client.run(peak_kb).values()))
            size = out.stat().st_size
        finally:
            client.close()
            cluster.close()
        return {"vertices": args.memory_vertices, "frames": args.memory_frames, "method": args.memory_method,
                "peak_rss_gb": peak / 2 ** 20, "idle_rss_gb": idle / 2 ** 20, "output_gb": size / 2 ** 30,
                "budget_gb": size / 2 ** 30 + 1.5, "wall": wall}


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def markdown_throughput(r: dict) -> str:
    when = time.strftime("%Y-%m-%d", time.gmtime())
    ratio = r["separate_per_job"] / r["batch_per_job"]
    return "\n".join([
        f"### Batch against separate processes ({when}, commit {_commit()}, {os.cpu_count()} CPUs, {platform.machine()})",
        "",
        f"`python benchmarks/bench_batch.py{' --full' if r['jobs'] == 40 else ''}`: {r['jobs']} jobs "
        f"({r['shots']} shots × {r['targets']} targets of {', '.join(f'{v:,}' for v in r['target_vertices'])} vertices, "
        f"{r['frames']} frames each, hmc with the shipped weights) as `hmc-usd batch` on a {r['workers']}-worker "
        f"LocalCluster and as {r['jobs']} separate `hmc-usd retarget` processes {r['workers']} at a time "
        "(`OMP_NUM_THREADS=1` each, the workers' thread count).",
        "",
        "| | jobs run | wall | wall per job | CPU per job | median job |",
        "|---|---|---|---|---|---|",
        f"| `hmc-usd batch` | {r['jobs']} | {r['batch_wall']:.1f} s | {r['batch_per_job']:.2f} s | "
        + (f"{r['batch_cpu_per_job']:.2f} s | " if r.get("batch_cpu_per_job") else "— | ")
        + (f"{r['batch_job_median']:.2f} s (on its worker) |" if r.get("batch_job_median") else "— |"),
        f"| separate processes | {r['separate_jobs']} | {r['separate_wall']:.1f} s | {r['separate_per_job']:.2f} s | "
        f"{r['separate_cpu_per_job']:.2f} s | {r['separate_job_median']:.2f} s (process wall, start-up included) |",
        "",
        (f"The separate processes ran {r['separate_jobs']} of the {r['jobs']} jobs, spread evenly over the list "
         "(`--sample`; a separate process's cost does not depend on how many others run, so its wall per job is "
         "the same on a sample). " if r["separate_jobs"] < r["jobs"] else "")
        + f"Wall time per job: {ratio:.2f}× lower in batch (the issue asks ≥ 2.5×)"
        + (f"; CPU time per job (user + system of every process, workers and scheduler included): "
           f"{r['separate_cpu_per_job'] / r['batch_cpu_per_job']:.2f}× lower. " if r.get("batch_cpu_per_job") else ". ")
        + 
        f"Outputs byte-identical: {r['identical']} of {r['separate_jobs']} compared. "
        f"One run each on a shared machine (load average {r['load_before'][0]:.1f} before, "
        f"{r['load_after'][0]:.1f} after: other work was running), so the figures are noisy.",
    ])


def markdown_memory(m: dict) -> str:
    when = time.strftime("%Y-%m-%d", time.gmtime())
    ok = "within" if m["peak_rss_gb"] <= m["budget_gb"] else "over"
    return "\n".join([
        f"### Worker memory ({when}, commit {_commit()})",
        "",
        f"`python benchmarks/bench_batch.py --memory`: one job of {m['vertices']:,} target vertices × {m['frames']:,} "
        f"frames ({m['method']}, the synthetic stage of `bench_e2e.py`) in a one-worker LocalCluster: the worker's peak "
        f"RSS {m['peak_rss_gb']:.2f} GB (idle {m['idle_rss_gb']:.2f} GB) against an output layer of "
        f"{m['output_gb']:.2f} GB, {ok} the budget of output + 1.5 GB = {m['budget_gb']:.2f} GB; "
        f"{m['wall']:.0f} s.",
    ])


def write_section(parts: dict, path: Path = REPO / "BENCHMARKS.md") -> None:
    """Replace the '## Batch' section, keeping a part (### heading) this run did not measure."""
    from hmc_usd.eval.report import replace_section

    text = path.read_text() if path.exists() else ""
    old = {}
    if "\n## Batch\n" in text:
        body = text.split("\n## Batch\n", 1)[1].split("\n## ", 1)[0]
        for chunk in body.split("\n### ")[1:]:
            key = ("memory" if chunk.startswith("Worker memory") else
                   "killed" if chunk.startswith("Workers killed") else "throughput")
            old[key] = "### " + chunk.strip()
    merged = {**old, **parts}
    replace_section(path, "Batch", "\n\n".join(merged[k] for k in ("throughput", "killed", "memory") if k in merged))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="the issue's size: 10 shots × 4 targets, 120 frames")
    ap.add_argument("--shots", type=int, default=None)
    ap.add_argument("--targets", type=int, default=None, help="how many of 5k, 10k, 15k, 20k")
    ap.add_argument("--sizes", default=None, help="comma-separated target vertex counts (instead of --targets)")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--memory", action="store_true", help="the 200k x 1000 worker-memory check instead")
    ap.add_argument("--memory-vertices", type=int, default=200_000)
    ap.add_argument("--memory-frames", type=int, default=1000)
    ap.add_argument("--memory-method", default="hmc")
    ap.add_argument("--tmp", default=None, help="folder for the temporary stages and outputs")
    ap.add_argument("--dir", default=None, help="build (or reuse) the stages and outputs in this folder, kept")
    ap.add_argument("--sample", type=int, default=None,
                    help="run only this many of the jobs as separate processes (spread over the list)")
    ap.add_argument("--batch-json", default=None,
                    help="save the batch run's times here, or reuse them when the file exists (with --dir)")
    ap.add_argument("--write", action="store_true", help="replace the '## Batch' section of BENCHMARKS.md")
    args = ap.parse_args(argv)
    args.shots = args.shots or (10 if args.full else 2)
    args.targets = args.targets or (4 if args.full else 2)
    args.frames = args.frames or (120 if args.full else 20)
    if args.memory:
        m = memory(args)
        print(json.dumps(m, indent=2))
        print(markdown_memory(m))
        if args.write:
            write_section({"memory": markdown_memory(m)})
        return 0
    r = throughput(args)
    print(json.dumps(r, indent=2))
    print(markdown_throughput(r))
    if args.write:
        write_section({"throughput": markdown_throughput(r)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
