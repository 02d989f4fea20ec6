"""Several targets in one `hmc-usd retarget`, and `hmc-usd batch` on Dask.

Stages are small synthetic shots (a ~1k-vertex skinned prism walking, targets
of 1.5–2k vertices, at most 8 frames) so the file stays around a minute on two
cores; the Dask tests start real `dask scheduler` / `dask worker` processes.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom

from hmc_usd.cli.main import main
from usd_fixtures import _define_mesh, _new_stage, make_skinned_stage, prism_mesh

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
TARGETS = {"/World/Slim": (16, 100, 0.08, 0.9), "/World/Wide": (20, 90, 0.15, 1.1)}  # sides, rings, radius, height


def _sha(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _targets_stage(path) -> str:
    stage = _new_stage(path)
    for prim, (sides, rings, radius, height) in TARGETS.items():
        UsdGeom.Xform.Define(stage, prim)
        _define_mesh(stage, prim + "/Body", *prism_mesh(sides, rings, radius=radius, height=height))
    stage.GetRootLayer().Save()
    return str(path)


def _shot(folder: Path, name: str, n_frames: int = 6, bend: int = 3) -> str:
    """A shot stage sublayering [targets, a skinned source] like the shipped samples."""
    folder.mkdir(parents=True, exist_ok=True)
    tgt = folder / "targets.usda"
    if not tgt.exists():
        _targets_stage(tgt)
    src = make_skinned_stage(folder / f"src_{name}.usda", n_sides=24, n_rings=40, n_joints=bend, n_frames=n_frames)
    layer = Sdf.Layer.CreateNew(str(folder / f"{name}.usda"))
    layer.subLayerPaths = [tgt.name, Path(src).name]
    src_layer = Sdf.Layer.FindOrOpen(src)
    for key in ("startTimeCode", "endTimeCode", "timeCodesPerSecond", "upAxis", "metersPerUnit"):
        if src_layer.pseudoRoot.HasInfo(key):
            layer.pseudoRoot.SetInfo(key, src_layer.pseudoRoot.GetInfo(key))
    layer.Save()
    return str(folder / f"{name}.usda")


@pytest.fixture(autouse=True)
def _fixed_date(monkeypatch):
    # the layers' only clock-dependent value; fixed so runs compare byte for byte
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")


@pytest.fixture
def one_thread():
    """Torch on one thread, as on a batch worker (float sums depend on the thread count)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def run(args, capsys):
    rc = main([str(a) for a in args])
    out = capsys.readouterr()
    return rc, out.out, out.err


# --------------------------------------------------------------------------- repeatable --target


def test_several_targets_write_the_layers_of_single_runs(tmp_path, capsys):
    shot = _shot(tmp_path / "s", "walk", n_frames=5)
    alone = {}
    for target in TARGETS:
        out = tmp_path / f"alone_{target.rsplit('/', 1)[-1]}.usdc"
        rc, _, err = run(["retarget", shot, "-t", target, "-o", out, "-q"], capsys)
        assert rc == 0, err
        alone[target] = _sha(out)
    rc, stdout, err = run(["retarget", shot, *[a for t in TARGETS for a in ("-t", t)],
                           "-o", tmp_path / "many_{target}.usdc", "--json"], capsys)
    assert rc == 0, err
    summary = json.loads(stdout)
    assert [r["target"] for r in summary["results"]] == list(TARGETS)
    for target, digest in alone.items():
        assert _sha(tmp_path / f"many_{target.rsplit('/', 1)[-1]}.usdc") == digest, target
    # default names carry each target's name next to the stage (compared with single runs written there
    # too: a layer records its input relative to its own folder)
    beside = {}
    for target in ("/World/Slim", "/World/Wide"):
        out = Path(shot).with_name(f"alone_{target.rsplit('/', 1)[-1]}.usdc")
        rc, _, err = run(["retarget", shot, "-t", target, "-o", out, "-q"], capsys)
        assert rc == 0, err
        beside[target] = _sha(out)
    rc, _, err = run(["retarget", shot, "-t", "/World/Slim", "-t", "/World/Wide", "-q"], capsys)
    assert rc == 0, err
    assert _sha(Path(shot).with_name("walk.Slim.hmc.usdc")) == beside["/World/Slim"]
    assert _sha(Path(shot).with_name("walk.Wide.hmc.usdc")) == beside["/World/Wide"]


def test_several_targets_need_a_target_placeholder(tmp_path, capsys):
    shot = _shot(tmp_path / "s", "walk", n_frames=3)
    rc, _, err = run(["retarget", shot, "-t", "/World/Slim", "-t", "/World/Wide", "-o", tmp_path / "x.usdc"], capsys)
    assert rc == 2 and "{target}" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.usdc").exists()


def test_target_labels_stay_distinct():
    from hmc_usd.api import target_labels

    assert target_labels(["/World/Tall", "/World/Child"]) == ["Tall", "Child"]
    assert target_labels(["/World/A/Body", "/World/B/Body", "/World/C"]) == ["World_A_Body", "World_B_Body", "C"]


# --------------------------------------------------------------------------- jobs files and plans


def _jobs(tmp_path, text: str) -> Path:
    path = tmp_path / "jobs.toml"
    path.write_text(text)
    return path


def test_dry_run_expands_globs_and_targets(tmp_path, capsys):
    for name in ("shot_a", "shot_b", "shot_c"):
        _shot(tmp_path / "shots", name, n_frames=3)
    jobs = _jobs(tmp_path, """
[defaults]
frames = "1:3"
output = "out/{stem}.{target}.hmc.usdc"
[[job]]
name = "crowd"
stage = "shots/shot_*.usda"
targets = ["/World/Slim", "/World/Wide"]
[[job]]
stage = "shots/shot_a.usda"
target = "/World/Slim"
output = "out/extra.usda"
method = "nn-transfer"
rig = true
""")
    rc, stdout, err = run(["batch", jobs, "--dry-run", "--json", "--workers", "2"], capsys)
    assert rc == 0, err
    plan = json.loads(stdout)
    assert plan["count"] == 7
    labels = [p["job"] for p in plan["jobs"]]
    assert labels[:6] == [f"shot_{s}.usda:{t}" for s in "abc" for t in TARGETS]
    assert plan["jobs"][0]["outputs"] == [str(tmp_path / "out" / "shot_a.Slim.hmc.usdc")]
    assert plan["jobs"][6]["outputs"] == [str(tmp_path / "out" / "extra.usda"), str(tmp_path / "out" / "extra.rig.usda")]
    assert "nn-transfer" in plan["jobs"][6]["command"] and "--rig" in plan["jobs"][6]["command"]
    # one task per shot (its targets share the source's work); the nn-transfer job is its own task;
    # shots onto the same targets spread over both workers
    task = [p["task"] for p in plan["jobs"]]
    assert task[0] == task[1] and task[2] == task[3] and task[4] == task[5]
    assert len(set(task)) == 4
    assert len({p["worker"] for p in plan["jobs"][:6]}) == 2
    assert not (tmp_path / "out").exists(), "a dry run writes nothing"


@pytest.mark.parametrize("text, needle", [
    ("[[job]\nstage = 'a.usda'", "not a valid TOML"),
    ("[[job]]\nstage = 'shots/shot_a.usda'\ntarget = '/World/Slim'\ncolour = 'red'", "job 1: unknown key 'colour'"),
    ("[[job]]\nstage = 'nothing/*.usda'\ntarget = '/World/Slim'", "job 1: stage 'nothing/*.usda' matches no file"),
    ("[[job]]\nstage = 'shots/shot_a.usda'\ntarget = 'World'", "job 1: target(s) must be absolute prim paths"),
    ("[[job]]\nstage = 'shots/shot_a.usda'\ntarget = '/World/Slim'\nframes = '9:1'", "job 1: --frames end"),
    ("[[job]]\nstage = 'shots/shot_a.usda'\ntarget = '/World/Slim'\n[[job]]\nname = 'again'\n"
     "stage = 'shots/shot_a.usda'\ntarget = '/World/Slim'", "job 2 (again): shot_a.usda:/World/Slim writes"),
    ("[[job]]\nstage = 'shots/shot_a.usda'\ntarget = '/World/Slim'\nmethod = 'magic'", "job 1: unknown method 'magic'"),
    ("[defaults]\ntop_k = 'many'\n[[job]]\nstage = 'shots/shot_a.usda'\ntarget = '/World/Slim'", "top_k must be an integer"),
    ("title = 'x'", "unknown table 'title'"),
])
def test_bad_jobs_files_exit_2_with_one_line(tmp_path, capsys, text, needle):
    (tmp_path / "shots").mkdir()
    (tmp_path / "shots" / "shot_a.usda").write_text("#usda 1.0\n")
    jobs = _jobs(tmp_path, text)
    rc, stdout, err = run(["batch", jobs, "--dry-run"], capsys)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and str(jobs) in lines[0] and needle in lines[0], lines


def test_existing_outputs_need_overwrite_or_resume(tmp_path, capsys):
    shot = _shot(tmp_path / "s", "walk", n_frames=3)
    (tmp_path / "s" / "walk.Slim.hmc.usdc").write_text("old")
    jobs = _jobs(tmp_path, f"[[job]]\nstage = '{shot}'\ntarget = '/World/Slim'\n")
    rc, _, err = run(["batch", jobs, "-q"], capsys)
    assert rc == 2 and "output exists" in err and "pass --overwrite" in err and len(err.strip().splitlines()) == 1
    assert str(tmp_path / "s" / "walk.Slim.hmc.usdc") in err
    assert (tmp_path / "s" / "walk.Slim.hmc.usdc").read_text() == "old"


def test_a_worker_builds_the_method_and_each_setup_once(tmp_path, monkeypatch, one_thread):
    from hmc_usd import batching
    from hmc_usd.methods.hmc import HMCMethod

    shots = [_shot(tmp_path / "s", f"shot_{k}", n_frames=3, bend=2 + k) for k in range(2)]
    jobs = batching.expand_entries([{"stage": s, "targets": list(TARGETS),
                                     "output": str(tmp_path / "o" / "{stem}.{target}.usdc")} for s in shots],
                                   base=tmp_path)
    monkeypatch.setattr(batching, "_METHODS", {})
    built, prepared = [], []
    init, prepare = HMCMethod.__init__, HMCMethod._prepare
    monkeypatch.setattr(HMCMethod, "__init__", lambda self, *a, **k: (built.append(1), init(self, *a, **k))[1])
    monkeypatch.setattr(HMCMethod, "_prepare", lambda self, r, f: (prepared.append(len(r)), prepare(self, r, f))[1])
    results = [batching.run_job(job) for job in jobs]
    assert [r.status for r in results] == ["done"] * 4, [r.error for r in results]
    assert len(built) == 1
    # both shots share the source's rest mesh: one source and two target setups for four jobs
    assert sorted(prepared) == [24 * 40] + sorted(s * r for s, r, _, _ in TARGETS.values())


def test_without_dask_the_command_says_how_to_install_it(tmp_path, capsys, monkeypatch):
    shot = _shot(tmp_path / "s", "walk", n_frames=3)
    jobs = _jobs(tmp_path, f"[[job]]\nstage = '{shot}'\ntarget = '/World/Slim'\n")
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    rc, _, err = run(["batch", jobs, "-q"], capsys)
    assert rc == 1 and len(err.strip().splitlines()) == 1 and 'pip install "hmc-usd[batch]"' in err
    rc, _, err = run(["batch", jobs, "--dry-run"], capsys)  # planning needs no Dask
    assert rc == 0, err


# --------------------------------------------------------------------------- on Dask


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), str(REPO / "tests"), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["SOURCE_DATE_EPOCH"] = "1700000000"
    return env


class _Cluster:
    """`dask scheduler` and two `dask worker` processes (no nanny: a killed worker stays dead)."""

    def __init__(self, tmp_path: Path):
        pytest.importorskip("distributed")
        self.port = _free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.logs = tmp_path / "dask_logs"
        self.logs.mkdir()
        dask = str(BIN / "dask")
        self.scheduler = self._start([dask, "scheduler", "--host", "127.0.0.1", "--port", str(self.port),
                                      "--no-dashboard"], "scheduler")
        self.workers = [self._start([dask, "worker", self.address, "--nthreads", "1", "--no-nanny",
                                     "--no-dashboard", "--name", f"w{k}", "--local-directory", str(tmp_path / f"w{k}")],
                                    f"worker{k}") for k in range(2)]
        from distributed import Client

        deadline = time.time() + 120
        while True:
            try:
                self.client = Client(self.address, timeout=5)
                break
            except OSError:
                if time.time() > deadline:
                    raise
                time.sleep(0.5)
        self.client.wait_for_workers(2, timeout=120)

    def _start(self, cmd, name):
        log = open(self.logs / f"{name}.log", "w")
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=_env(), start_new_session=True)

    def worker_pid(self, address: str) -> int:
        return self.client.run(os.getpid, workers=[address])[address]

    def close(self):
        try:
            self.client.close()
        except Exception:
            pass
        for proc in self.workers + [self.scheduler]:
            if proc.poll() is None:
                proc.terminate()
        for proc in self.workers + [self.scheduler]:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


@pytest.fixture
def cluster(tmp_path):
    c = _Cluster(tmp_path)
    yield c
    c.close()


def _valid(path, target, frames) -> None:
    stage = Usd.Stage.Open(str(path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(target + "/Body"))
    times = mesh.GetPointsAttr().GetTimeSamples()
    assert len(times) == frames
    pts = np.asarray(mesh.GetPointsAttr().Get(times[-1]))
    assert pts.shape == (TARGETS[target][0] * TARGETS[target][1], 3) and np.isfinite(pts).all()


def test_cli_batch_on_a_started_cluster_is_byte_identical_and_resumes(tmp_path, capsys, cluster, one_thread):
    for name, bend in (("shot_a", 3), ("shot_b", 2), ("shot_c", 4)):
        _shot(tmp_path / "shots", name, n_frames=6, bend=bend)
    jobs = _jobs(tmp_path, """
[defaults]
output = "out/{stem}.{target}.hmc.usdc"
[[job]]
stage = "shots/shot_*.usda"
targets = ["/World/Slim", "/World/Wide"]
""")
    proc = subprocess.run([str(BIN / "hmc-usd"), "batch", str(jobs), "--scheduler", cluster.address, "--json"],
                          capture_output=True, text=True, env=_env(), timeout=600)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert (summary["jobs"], summary["done"], summary["failed"]) == (6, 6, 0)
    assert {r["worker"] for r in summary["results"]} == set(cluster.client.scheduler_info()["workers"])
    for r in summary["results"]:
        _valid(r["written"][0], r["job"]["target"], 6)

    # the same `hmc-usd retarget` command writes the same bytes (torch on one thread, as on a worker);
    # the last job ran after others onto its target on the same worker (cached setups)
    first = summary["results"][-1]
    from hmc_usd.batching import load_jobs

    job = next(j for j in load_jobs(jobs) if j.output == first["job"]["output"])
    again = Path(job.output).with_name("again.hmc.usdc")  # beside it: the layer records its input relative to itself
    cmd = job.command()
    cmd[cmd.index("-o") + 1] = str(again)
    rc, _, err = run(cmd[1:] + ["-q"], capsys)
    assert rc == 0, err
    assert _sha(again) == _sha(job.output)

    # --resume: every output current -> skipped; a changed stage file -> only its jobs redone
    stamps = {r["job"]["output"]: os.stat(r["job"]["output"]).st_mtime_ns for r in summary["results"]}
    proc = subprocess.run([str(BIN / "hmc-usd"), "batch", str(jobs), "--scheduler", cluster.address, "--resume",
                           "--json"], capture_output=True, text=True, env=_env(), timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["skipped"] == 6
    src = tmp_path / "shots" / "src_shot_b.usda"
    src.write_text(src.read_text() + "\n")  # same scene, other bytes: stale by content hash
    proc = subprocess.run([str(BIN / "hmc-usd"), "batch", str(jobs), "--scheduler", cluster.address, "--resume",
                           "--json"], capture_output=True, text=True, env=_env(), timeout=600)
    assert proc.returncode == 0, proc.stderr
    redo = json.loads(proc.stdout)
    assert (redo["skipped"], redo["done"]) == (4, 2)
    for r in redo["results"]:
        changed = os.stat(r["job"]["output"]).st_mtime_ns != stamps[r["job"]["output"]]
        assert changed == ("shot_b" in r["job"]["stage"]), r["job"]["label"]


def test_faults_bad_stage_and_killed_worker(tmp_path, cluster):
    import hmc_usd

    shots = [_shot(tmp_path / "shots", f"shot_{k}", n_frames=8, bend=2 + k % 3) for k in range(5)]
    bad = tmp_path / "shots" / "broken.usda"
    bad.write_text("#usda 1.0\n(\n    startTimeCode = 1\n    endTimeCode = 8\n)\ndef Xform \"World\" {}\n")
    entries = [{"stage": s, "target": "/World/Slim", "output": str(tmp_path / "out" / "{stem}.{target}.hmc.usdc")}
               for s in shots + [str(bad)]]
    # a task of two targets, one missing: the other still completes
    entries[0] = dict(entries[0], targets=["/World/Slim", "/World/Missing"])
    del entries[0]["target"]
    client = cluster.client
    state = {}

    def progress(res):
        state.setdefault("done", []).append(res)

    # kill -9 a worker while it holds a job (its job must be retried on the other one)
    import threading

    def killer():
        deadline = time.time() + 300
        while time.time() < deadline and "killed" not in state and "finished" not in state:
            try:
                busy = {w: keys for w, keys in client.processing().items() if keys}
            except Exception:  # the client closed: the batch is over
                return
            # any worker holding a job will do: the other one must take the retry
            if busy:
                victim = sorted(busy)[0]
                state["victim_keys"] = set(busy[victim])
                state["victim"] = victim
                os.kill(cluster.worker_pid(victim), signal.SIGKILL)
                state["killed"] = True
            time.sleep(0.2)

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    results = hmc_usd.batch(entries, client=client, retries=1, progress=progress)
    state["finished"] = True
    thread.join(timeout=5)
    assert state.get("killed"), "no worker was killed mid-batch"
    missing = [r for r in results if r.job.target == "/World/Missing"]
    assert len(missing) == 1 and missing[0].status == "failed" and "/World/Missing" in missing[0].error
    by_stage = {Path(r.job.stage).name: r for r in results if r.job.target == "/World/Slim"}
    failed = by_stage.pop("broken.usda")
    assert failed.status == "failed" and "broken.usda" in failed.error and "\n" not in failed.error
    assert len(by_stage) == 5
    for name, r in by_stage.items():
        assert r.status == "done", (name, r.error)
        _valid(r.job.output, "/World/Slim", 8)
    # the job the killed worker held was rerun elsewhere and completed
    held_jobs = {int(i) for k in state["victim_keys"] for i in k[len("hmc-usd-jobs-"):].split("-")[:-2]}
    held = [results[i] for i in held_jobs if results[i].job.target == "/World/Slim"
            and "broken" not in results[i].job.stage]
    assert held and all(r.status == "done" and r.worker != state["victim"] for r in held)
