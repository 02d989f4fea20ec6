"""``hmc-usd batch`` on a real Dask cluster whose workers keep getting killed (issue 27).

Starts a ``dask scheduler`` and two ``dask worker`` processes on 127.0.0.1 (each a nanny and
one single-threaded worker process, as on a farm node), then runs the same jobs twice
through ``hmc-usd batch --scheduler``:

1. quietly, nothing killed;
2. with one worker process SIGKILLed every ``--kill-every`` seconds (20), the two in turn
   (a worker holding a task when there is one); its nanny starts a new one, as a farm's
   process supervisor would.

It reports both runs' wall times, how many kills landed, whether every job was done in
the killed run, and whether each of its outputs is byte-identical to the quiet run's.
The jobs are ``bench_batch.py``'s (shots of the sample walker over targets resampled from
the sample bodies, built in a temporary folder, never committed):

    python benchmarks/bench_batch_kill.py                      # 4 shots x 2 targets, 20 frames
    python benchmarks/bench_batch_kill.py --full --write       # 10 shots x 4 targets, 120 frames = 40 jobs

``--write`` replaces the "Workers killed" part of BENCHMARKS.md's "## Batch" section.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

from bench_batch import BIN, _commit, _env, write_section, write_shots, write_targets  # noqa: E402


def _sha(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Cluster:
    """``dask scheduler`` + ``dask worker`` processes (each with its nanny) on loopback."""

    def __init__(self, folder: Path, workers: int):
        from distributed import Client

        self.address = f"tcp://127.0.0.1:{_free_port()}"
        self.logs = folder / "dask_logs"
        self.logs.mkdir(exist_ok=True)
        self.procs = [self._start([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1",
                                   "--port", self.address.rsplit(":", 1)[1], "--no-dashboard"], "scheduler")]
        self.nannies = [self._start([str(BIN / "dask"), "worker", self.address, "--nthreads", "1", "--nworkers", "1",
                                     "--host", "127.0.0.1", "--no-dashboard", "--name", f"w{k}",
                                     "--local-directory", str(folder / f"dask_w{k}")], f"worker{k}")
                        for k in range(workers)]
        self.procs += self.nannies
        deadline = time.monotonic() + 180
        while True:
            try:
                self.client = Client(self.address, timeout=10)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(1)
        self.client.wait_for_workers(workers, timeout=180)

    def _start(self, cmd, name):
        log = open(self.logs / f"{name}.log", "a")
        env = _env(threads=1)
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)

    def worker_process(self, k: int):
        """The pid of nanny ``k``'s worker process (its child), or None while it restarts."""
        import psutil

        try:
            kids = psutil.Process(self.nannies[k].pid).children(recursive=True)
        except psutil.Error:
            return None
        for child in kids:
            try:
                if "spawn_main" in " ".join(child.cmdline()):
                    return child.pid
            except psutil.Error:
                continue
        return None

    def busy(self) -> set:
        try:
            return {w for w, keys in self.client.processing().items() if keys}
        except Exception:  # noqa: BLE001
            return set()

    def close(self):
        with contextlib.suppress(Exception):
            self.client.close(timeout=10)
        for proc in reversed(self.procs):
            if proc.poll() is None:
                proc.terminate()
        for proc in self.procs:
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=30)


def run_batch(jobs_file: Path, address: str, extra=()) -> dict:
    t0 = time.perf_counter()
    proc = subprocess.run([str(BIN / "hmc-usd"), "batch", str(jobs_file), "--scheduler", address, "--json",
                           *extra], capture_output=True, text=True, env=_env(threads=1))
    wall = time.perf_counter() - t0
    try:
        summary = json.loads(proc.stdout)
    except json.JSONDecodeError:
        raise SystemExit(f"hmc-usd batch failed ({proc.returncode}): {proc.stderr.strip()[-2000:]}") from None
    return {"wall": wall, "rc": proc.returncode, "summary": summary, "stderr": proc.stderr.strip()[-2000:]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="10 shots x 4 targets (5k-20k), 120 frames: 40 jobs")
    ap.add_argument("--shots", type=int, default=None)
    ap.add_argument("--targets", type=int, default=None, help="how many of 5k, 10k, 15k, 20k")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--kill-every", type=float, default=20.0, help="seconds between SIGKILLs")
    ap.add_argument("--retries", type=int, default=10, help="hmc-usd batch --retries for the killed run")
    ap.add_argument("--tmp", default=None)
    ap.add_argument("--write", action="store_true", help="replace the killed-workers part of BENCHMARKS.md ## Batch")
    args = ap.parse_args(argv)
    shots = args.shots or (10 if args.full else 4)
    targets = args.targets or (4 if args.full else 2)
    frames = args.frames or (120 if args.full else 20)
    sizes = [5000, 10000, 15000, 20000][:targets]

    with tempfile.TemporaryDirectory(prefix="bench_batch_kill_", dir=args.tmp) as tmp:
        tmp = Path(tmp)
        prims = write_targets(tmp / "targets.usdc", sizes)
        write_shots(tmp, shots, frames)
        files = {}
        for run in ("quiet", "killed"):  # same depth: the layers record their input relative to themselves
            files[run] = tmp / f"jobs_{run}.toml"
            files[run].write_text("[defaults]\n" f'frames = "1:{frames}"\n'
                                  f'output = "{run}/{{stem}}.{{target}}.hmc.usdc"\n'
                                  "[[job]]\n" 'stage = "shot*.usda"\n' f"targets = {json.dumps(prims)}\n")
        n_jobs = shots * len(prims)
        print(f"{n_jobs} jobs: {shots} shots x {len(prims)} targets, {frames} frames; "
              f"a dask scheduler + {args.workers} dask workers", file=sys.stderr)
        cluster = Cluster(tmp, args.workers)
        try:
            quiet = run_batch(files["quiet"], cluster.address)
            print(f"quiet: {quiet['wall']:.1f} s, rc {quiet['rc']}", file=sys.stderr)
            kills, stop = [], threading.Event()

            def killer():
                k = 0
                while not stop.wait(args.kill_every):
                    # the next worker in turn; one holding a task when the other is idle
                    busy = cluster.busy()
                    order = [(k + j) % args.workers for j in range(args.workers)]
                    names = {a: w.get("name") for a, w in cluster.client.scheduler_info()["workers"].items()}
                    busy_names = {str(names.get(a)) for a in busy}
                    pick = next((i for i in order if f"w{i}" in busy_names), order[0])
                    pid = cluster.worker_process(pick)
                    if pid:
                        with contextlib.suppress(OSError):
                            os.kill(pid, signal.SIGKILL)
                            kills.append({"t": time.monotonic() - t0, "worker": f"w{pick}",
                                          "busy": f"w{pick}" in busy_names})
                    k = pick + 1

            t0 = time.monotonic()
            thread = threading.Thread(target=killer, daemon=True)
            thread.start()
            try:
                killed = run_batch(files["killed"], cluster.address,
                                   ["--retries", str(args.retries), "--worker-timeout", "300"])
            finally:
                stop.set()
                thread.join(10)
            print(f"killed: {killed['wall']:.1f} s, rc {killed['rc']}, {len(kills)} kills", file=sys.stderr)
        finally:
            cluster.close()
        res_q = {Path(r["job"]["output"]).name: r for r in quiet["summary"]["results"]}
        res_k = {Path(r["job"]["output"]).name: r for r in killed["summary"]["results"]}
        same = sum(1 for name, r in res_k.items() if r["status"] == "done" and res_q.get(name, {}).get("status") == "done"
                   and _sha(tmp / "killed" / name) == _sha(tmp / "quiet" / name))
        result = {
            "jobs": n_jobs, "shots": shots, "targets": len(prims), "frames": frames, "workers": args.workers,
            "kill_every": args.kill_every, "kills": len(kills), "kills_busy": sum(k["busy"] for k in kills),
            "quiet_wall": quiet["wall"], "quiet_rc": quiet["rc"], "quiet_done": quiet["summary"]["done"],
            "killed_wall": killed["wall"], "killed_rc": killed["rc"], "killed_done": killed["summary"]["done"],
            "killed_failed": killed["summary"]["failed"], "identical": same,
            "errors": sorted({r["error"] for r in res_k.values() if r["status"] == "failed"})[:5],
            "load": list(os.getloadavg()),
        }
    print(json.dumps(result, indent=2))
    text = markdown(result)
    print(text)
    if args.write:
        write_section({"killed": text})
    return 0 if result["killed_done"] == n_jobs and same == n_jobs else 1


def markdown(r: dict) -> str:
    when = time.strftime("%Y-%m-%d", time.gmtime())
    ok = r["killed_done"] == r["jobs"] and r["identical"] == r["jobs"]
    return "\n".join([
        f"### Workers killed ({when}, commit {_commit()}, {os.cpu_count()} CPUs)",
        "",
        f"`python benchmarks/bench_batch_kill.py{' --full' if r['jobs'] == 40 else ''}`: {r['jobs']} jobs "
        f"({r['shots']} shots × {r['targets']} targets, {r['frames']} frames, hmc) through `hmc-usd batch --scheduler` "
        f"on a real `dask scheduler` and {r['workers']} `dask worker` processes on 127.0.0.1 (each a nanny and one "
        f"single-threaded worker), once quietly and once with one worker process SIGKILLed every "
        f"{r['kill_every']:g} s, in turn ({r['kills']} kills, {r['kills_busy']} of them while it held a task; "
        "its nanny started another).",
        "",
        "| run | wall | done | failed | exit |",
        "|---|---|---|---|---|",
        f"| quiet | {r['quiet_wall']:.1f} s | {r['quiet_done']} | {r['jobs'] - r['quiet_done']} | {r['quiet_rc']} |",
        f"| a worker killed every {r['kill_every']:g} s | {r['killed_wall']:.1f} s | {r['killed_done']} | "
        f"{r['killed_failed']} | {r['killed_rc']} |",
        "",
        (f"**All {r['jobs']} jobs done, every output byte-identical to the quiet run's** ({r['identical']} of "
         f"{r['jobs']} compared)." if ok else
         f"Done {r['killed_done']} of {r['jobs']}, byte-identical {r['identical']}; errors: {r['errors']}.")
        + " The quiet run went first, so its wall includes the workers' first imports and weights; the killed "
        "run's includes every replacement worker's."
        + f" Load average {r['load'][0]:.1f} at the end (a shared machine: the walls are noisy).",
    ])


if __name__ == "__main__":
    sys.exit(main())
