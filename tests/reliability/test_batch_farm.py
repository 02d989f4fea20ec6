"""`hmc-usd batch` on a farm: the exit code tells the truth, nothing is overwritten, nothing hangs (issue 27).

Faults are made for real: a LocalCluster whose worker is SIGKILLed, a `dask scheduler` and `dask worker`
processes started here on 127.0.0.1 (killed with SIGKILL, stopped with SIGSTOP), a listener socket that
accepts and never answers, two batch runs racing on one set of outputs.  Every wait in a test is bounded
(subprocess timeouts, deadlines).  Stages are tiny synthetic shots (a ~1k-vertex skinned prism, two
prism targets, a few frames).
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pxr import Sdf, UsdGeom

from hmc_usd.cli.main import main
from usd_fixtures import _define_mesh, _new_stage, make_skinned_stage, prism_mesh

REPO = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
TARGETS = {"/World/Slim": (16, 60, 0.08, 0.9), "/World/Wide": (20, 50, 0.15, 1.1)}


def _sha(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _digests(folder: Path) -> dict:
    return {str(p): _sha(p) for p in sorted(folder.rglob("*")) if p.is_file()}


def _shot(folder: Path, name: str, n_frames: int = 3, bend: int = 2) -> str:
    """A shot sublayering [targets.usda, src_<name>.usda] (a skinned source and two prism targets)."""
    folder.mkdir(parents=True, exist_ok=True)
    tgt = folder / "targets.usda"
    if not tgt.exists():
        stage = _new_stage(tgt)
        for prim, (sides, rings, radius, height) in TARGETS.items():
            UsdGeom.Xform.Define(stage, prim)
            _define_mesh(stage, prim + "/Body", *prism_mesh(sides, rings, radius=radius, height=height))
        stage.GetRootLayer().Save()
    src = make_skinned_stage(folder / f"src_{name}.usda", n_sides=24, n_rings=40, n_joints=bend, n_frames=n_frames)
    layer = Sdf.Layer.CreateNew(str(folder / f"{name}.usda"))
    layer.subLayerPaths = [tgt.name, Path(src).name]
    src_layer = Sdf.Layer.FindOrOpen(src)
    for key in ("startTimeCode", "endTimeCode", "timeCodesPerSecond", "upAxis", "metersPerUnit"):
        if src_layer.pseudoRoot.HasInfo(key):
            layer.pseudoRoot.SetInfo(key, src_layer.pseudoRoot.GetInfo(key))
    layer.Save()
    return str(folder / f"{name}.usda")


def _env(**extra) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), str(REPO / "tests"), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["SOURCE_DATE_EPOCH"] = "1700000000"
    env.update(extra)
    return env


def _batch(args, timeout=300, **kw) -> subprocess.CompletedProcess:
    """`hmc-usd batch ...` in its own process, stderr redirected (not a terminal), bounded in time."""
    return subprocess.run([str(BIN / "hmc-usd"), "batch", *map(str, args)], capture_output=True, text=True,
                          env=_env(), timeout=timeout, **kw)


def run(args, capsys):
    rc = main([str(a) for a in args])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


@pytest.fixture(autouse=True)
def _fixed_date(monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")


@pytest.fixture(scope="module")
def shots(tmp_path_factory):
    """Three small shots in one folder (targets.usda composed by all of them)."""
    d = tmp_path_factory.mktemp("shots")
    return [_shot(d, f"shot_{k}", n_frames=3, bend=2 + k % 2) for k in range(3)]


def _jobs(folder: Path, text: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "jobs.toml"
    path.write_text(text)
    return path


# --------------------------------------------------------------------------- the plan check (no Dask needed)


@pytest.mark.parametrize("output, hit", [
    ("{dir}/{stem}.usda", "shot_0.usda"),                 # a job's own stage
    ("{dir}/shot_1.usda", "shot_1.usda"),                 # another job's stage
    ("{dir}/targets.usda", "targets.usda"),               # a layer every stage sublayers
    ("{dir}/src_shot_2.usda", "src_shot_2.usda"),         # a layer another job's stage sublayers
])
@pytest.mark.parametrize("flag", [None, "--overwrite", "--resume"])
def test_an_output_that_is_an_input_refuses_the_plan(shots, tmp_path, capsys, output, hit, flag):
    folder = Path(shots[0]).parent
    before = _digests(folder)
    entries = "".join(f"[[job]]\nstage = '{s}'\ntarget = '/World/Slim'\n"
                      + (f"output = '{output}'\n" if k == 0 else f"output = '{tmp_path}/o{k}.usdc'\n")
                      for k, s in enumerate(shots))
    jobs = _jobs(tmp_path, entries)
    for extra in (["--dry-run"], []):
        rc, _, err = run(["batch", jobs, "-q", "--workers", "1", *extra, *([flag] if flag else [])], capsys)
        line = _one_line(err)
        assert rc == 2 and str(folder / hit) in line and "input" in line, line
    assert _digests(folder) == before, "an input changed"
    assert not any(tmp_path.glob("o*.usdc"))


def test_a_reference_or_payload_target_is_an_input_too(tmp_path, capsys):
    d = tmp_path / "s"
    shot = _shot(d, "walk")
    layer = Sdf.Layer.FindOrOpen(shot)
    prim = Sdf.CreatePrimInLayer(layer, "/Props")
    prim.referenceList.Prepend(Sdf.Reference("props/chair.usda"))
    prim2 = Sdf.CreatePrimInLayer(layer, "/Set")
    prim2.payloadList.Prepend(Sdf.Payload("props/set.usda"))
    layer.Save()
    (d / "props").mkdir()
    for name in ("chair", "set"):
        Sdf.Layer.CreateNew(str(d / "props" / f"{name}.usda")).Save()
    for name in ("chair", "set"):
        jobs = _jobs(tmp_path, f"[[job]]\nstage = '{shot}'\ntarget = '/World/Slim'\noutput = '{{dir}}/props/{name}.usda'\n")
        rc, _, err = run(["batch", jobs, "--dry-run", "--overwrite"], capsys)
        assert rc == 2 and str(d / "props" / f"{name}.usda") in _one_line(err), err


def test_two_jobs_writing_one_file_refuse_the_plan_also_from_python(shots, tmp_path):
    from hmc_usd.batching import Job, run_jobs
    from hmc_usd.errors import BadInputError

    out = str(tmp_path / "same.usdc")
    jobs = [Job(stage=shots[0], target="/World/Slim", output=out), Job(stage=shots[1], target="/World/Slim", output=out)]
    with pytest.raises(BadInputError, match="written by two jobs"):
        run_jobs(jobs, workers=1)
    assert not Path(out).exists()


def test_existing_outputs_dry_run_says_what_the_run_would_do(shots, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "shot_0.Slim.hmc.usdc").write_text("old")
    jobs = _jobs(tmp_path, "[defaults]\noutput = 'out/{stem}.{target}.hmc.usdc'\n"
                 f"[[job]]\nstage = '{Path(shots[0]).parent}/shot_*.usda'\ntarget = '/World/Slim'\n")
    rc, stdout, err = run(["batch", jobs, "--dry-run", "--json"], capsys)
    plan = json.loads(stdout)
    assert rc == 2 and "shot_0.Slim.hmc.usdc" in _one_line(err) and "--overwrite" in err
    assert [p["action"] for p in plan["jobs"]] == ["refuse (exists)", "run", "run"]
    rc, stdout, _ = run(["batch", jobs, "--dry-run", "--json", "--overwrite"], capsys)
    assert rc == 0 and [p["action"] for p in json.loads(stdout)["jobs"]] == ["replace", "run", "run"]
    rc, stdout, _ = run(["batch", jobs, "--dry-run", "--json", "--resume"], capsys)
    assert rc == 0 and [p["action"] for p in json.loads(stdout)["jobs"]] == ["redo (stale)", "run", "run"]
    # the real run answers as its dry run said, before starting any worker
    rc, _, err = run(["batch", jobs, "-q", "--workers", "1"], capsys)
    assert rc == 2 and "shot_0.Slim.hmc.usdc" in _one_line(err)
    assert (out / "shot_0.Slim.hmc.usdc").read_text() == "old" and len(list(out.iterdir())) == 1


def test_a_glob_never_picks_up_hmc_usd_outputs(shots, tmp_path, capsys):
    folder = Path(shots[0]).parent
    # what a first run leaves next to its stages: a result layer (customLayerData["hmcUsd"]) and a shot
    # layer over it; a second run's `*.usda` glob (e.g. with --resume) must find the same jobs
    result = Sdf.Layer.CreateNew(str(folder / "shot_0.Slim.hmc.usda"))
    result.customLayerData = {"hmcUsd": {"method": "hmc", "inputs": {"stage": "x"}}}
    result.Save()
    shot_layer = Sdf.Layer.CreateNew(str(folder / "shot_0.Slim.shot.usda"))
    shot_layer.subLayerPaths = ["shot_0.Slim.hmc.usda", "shot_0.usda"]
    shot_layer.Save()
    try:
        jobs = _jobs(tmp_path, f"[[job]]\nstage = '{folder}/shot_*.usda'\ntarget = '/World/Slim'\n"
                     f"output = '{tmp_path}/out/{{stem}}.usdc'\n")
        rc, stdout, err = run(["batch", jobs, "--dry-run", "--json"], capsys)
        assert rc == 0, err
        assert [p["job"] for p in json.loads(stdout)["jobs"]] == [f"shot_{k}.usda:/World/Slim" for k in range(3)]
        # named explicitly, a result layer is the user's choice (a retarget of a retarget)
        jobs = _jobs(tmp_path, f"[[job]]\nstage = '{folder}/shot_0.Slim.hmc.usda'\ntarget = '/World/Slim'\n"
                     f"output = '{tmp_path}/out/{{stem}}.usdc'\n")
        rc, stdout, err = run(["batch", jobs, "--dry-run", "--json"], capsys)
        assert rc == 0 and json.loads(stdout)["count"] == 1, err
    finally:
        for p in (folder / "shot_0.Slim.hmc.usda", folder / "shot_0.Slim.shot.usda"):
            p.unlink()


def test_a_stage_named_with_glob_characters(tmp_path, capsys):
    shot = Path(_shot(tmp_path / "s", "walk"))
    named = shot.with_name("shot[1].usda")
    shot.rename(named)
    jobs = _jobs(tmp_path, "[[job]]\nstage = 's/shot[1].usda'\ntarget = '/World/Slim'\n")
    rc, stdout, err = run(["batch", jobs, "--dry-run", "--json"], capsys)
    assert rc == 0, err
    (job,) = json.loads(stdout)["jobs"]
    assert job["job"] == "shot[1].usda:/World/Slim" and job["outputs"] == [str(tmp_path / "s" / "shot[1].Slim.hmc.usdc")]


def test_an_output_name_over_255_bytes_refuses_the_plan(shots, tmp_path, capsys):
    jobs = _jobs(tmp_path, f"[[job]]\nstage = '{shots[0]}'\ntarget = '/World/Slim'\n"
                 f"output = 'out/{'é' * 130}.usdc'\n")  # 260 + 5 bytes in UTF-8
    for extra in (["--dry-run"], []):
        rc, _, err = run(["batch", jobs, "-q", "--workers", "1", *extra], capsys)
        line = _one_line(err)
        assert rc == 2 and "265 bytes" in line and str(tmp_path / "out") in line, line
    assert not (tmp_path / "out").exists()


def test_a_jobs_file_nested_3000_deep_is_one_line(tmp_path, capsys):
    jobs = tmp_path / "deep.toml"
    jobs.write_text("x = " + "[" * 3000 + "]" * 3000 + "\n")
    rc, _, err = run(["batch", jobs, "--dry-run"], capsys)
    line = _one_line(err)
    assert rc == 2 and str(jobs) in line and "internal error" not in line, line


def test_python_api_bad_arguments_are_bad_input(shots):
    import hmc_usd
    from hmc_usd.errors import BadInputError

    entry = [{"stage": shots[0], "target": "/World/Slim", "output": "/nonexistent/x.usdc"}]
    for call, needle in ((lambda: hmc_usd.batch(None), "jobs must be"),
                         (lambda: hmc_usd.batch(42), "jobs must be"),
                         (lambda: hmc_usd.batch([]), "empty"),
                         (lambda: hmc_usd.batch(entry, client="tcp://127.0.0.1:8786"), "scheduler="),
                         (lambda: hmc_usd.batch(entry, max_targets=0), "max_targets"),
                         (lambda: hmc_usd.batch(entry, retries=-1), "retries"),
                         (lambda: hmc_usd.batch(entry, job_timeout=0), "job_timeout"),
                         (lambda: hmc_usd.batch(entry, scheduler="ftp://x"), "ftp://")):
        with pytest.raises(BadInputError, match=needle):
            call()


@pytest.mark.parametrize("address, needle", [
    ("not a url", "not a Dask scheduler address"),
    ("ftp://x", "ftp:// is not a Dask protocol"),
    ("tcp://", "not a Dask scheduler address"),
    ("tcp://host:99999", "not a Dask scheduler address"),
])
def test_garbage_scheduler_addresses_are_one_line_exit_2(shots, tmp_path, capsys, address, needle):
    jobs = _jobs(tmp_path, f"[[job]]\nstage = '{shots[0]}'\ntarget = '/World/Slim'\noutput = '{tmp_path}/o.usdc'\n")
    t0 = time.monotonic()
    rc, _, err = run(["batch", jobs, "-q", "--scheduler", address], capsys)
    line = _one_line(err)
    assert rc == 2 and needle in line and repr(address) in line, line
    assert time.monotonic() - t0 < 60  # no connection is tried (importing distributed is the cost)


def test_a_rerun_task_knows_the_outputs_its_lost_attempt_wrote_from_another_runs(shots, tmp_path):
    """A task rerun after its worker died: an output its own lost attempt wrote (the inode of the scheduler's
    receipt) counts as done and is left alone; a file another run put there is refused, never replaced."""
    import shutil

    from hmc_usd.batching import expand_entries, run_task

    jobs = expand_entries([{"stage": shots[0], "targets": list(TARGETS), "method": "nn-transfer",
                            "output": str(tmp_path / "out" / "{stem}.{target}.usdc")}], base=tmp_path)
    (first,) = run_task(jobs[:1], [False])  # the lost attempt got this far
    assert first.status == "done", first.error
    st = os.stat(jobs[0].output)
    receipts = {jobs[0].output: [st.st_dev, st.st_ino]}
    digest = _sha(jobs[0].output)
    again = run_task(jobs, [False, False], "run-token", receipts)
    assert [r.status for r in again] == ["done", "done"], [r.error for r in again]
    assert os.stat(jobs[0].output).st_ino == st.st_ino and _sha(jobs[0].output) == digest
    assert Path(jobs[1].output).is_file()
    # the same name, another run's file (another inode): this run's job fails and leaves it be
    shutil.copy(jobs[0].output, tmp_path / "theirs.usdc")
    os.replace(tmp_path / "theirs.usdc", jobs[0].output)
    theirs = os.stat(jobs[0].output).st_ino
    (res,) = run_task(jobs[:1], [False], "run-token", receipts)
    assert res.status == "failed" and "written by another run meanwhile" in res.error and jobs[0].output in res.error
    assert os.stat(jobs[0].output).st_ino == theirs


# --------------------------------------------------------------------------- bounded waits


@pytest.mark.slow
def test_a_scheduler_that_accepts_and_never_answers_is_one_line_within_the_bound(shots, tmp_path):
    pytest.importorskip("distributed")
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(8)
    held = []
    stop = threading.Event()

    def accept():
        listener.settimeout(0.5)
        while not stop.is_set():
            try:
                held.append(listener.accept()[0])  # accepted, never read from or answered
            except OSError:
                pass

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    address = f"tcp://127.0.0.1:{listener.getsockname()[1]}"
    jobs = _jobs(tmp_path, f"[[job]]\nstage = '{shots[0]}'\ntarget = '/World/Slim'\noutput = '{tmp_path}/o.usdc'\n")
    try:
        t0 = time.monotonic()
        proc = _batch([jobs, "--scheduler", address, "--connect-timeout", "4", "-q"], timeout=90)
        took = time.monotonic() - t0
    finally:
        stop.set()
        thread.join(5)
        for c in held:
            c.close()
        listener.close()
    line = _one_line(proc.stderr)
    assert proc.returncode == 1 and address in line and "did not answer within 4 s" in line, line
    assert took < 60 and held, (took, len(held))
    assert not Path(tmp_path / "o.usdc").exists()


class _Dask:
    """A `dask scheduler` on 127.0.0.1 and `dask worker` processes (no nanny: a killed worker stays dead)."""

    def __init__(self, tmp_path: Path):
        pytest.importorskip("distributed")
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.tmp = tmp_path
        self.logs = tmp_path / "dask_logs"
        self.logs.mkdir(exist_ok=True)
        self.procs = {}
        self.scheduler = self._start([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(self.port),
                                      "--no-dashboard"], "scheduler")
        from distributed import Client

        deadline = time.monotonic() + 120
        while True:
            try:
                self.client = Client(self.address, timeout=5, set_as_default=False)
                break
            except OSError:
                if time.monotonic() > deadline or self.scheduler.poll() is not None:
                    raise
                time.sleep(0.5)

    def _start(self, cmd, name):
        log = open(self.logs / f"{name}.log", "a")
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=_env(OMP_NUM_THREADS="1"),
                                start_new_session=True)
        self.procs[name] = proc
        return proc

    def worker(self, name: str) -> subprocess.Popen:
        proc = self._start([str(BIN / "dask"), "worker", self.address, "--nthreads", "1", "--no-nanny",
                            "--no-dashboard", "--host", "127.0.0.1", "--name", name,
                            "--local-directory", str(self.tmp / f"dask_{name}")], name)
        deadline = time.monotonic() + 120
        while not any(w.get("name") == name for w in self.client.scheduler_info()["workers"].values()):
            assert time.monotonic() < deadline and proc.poll() is None, f"worker {name} did not start"
            time.sleep(0.2)
        return proc

    def address_of(self, name: str) -> str:
        return next(a for a, w in self.client.scheduler_info()["workers"].items() if w.get("name") == name)

    def busy(self, timeout=240):
        """The first worker seen holding an hmc-usd task, and its task keys (bounded wait)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            got = {w: keys for w, keys in self.client.processing().items()
                   if any(str(k).startswith("hmc-usd-jobs-") for k in keys)}
            if got:
                w = sorted(got)[0]
                return w, got[w]
            time.sleep(0.1)
        raise AssertionError("no worker took an hmc-usd task")

    def close(self):
        try:
            self.client.close(timeout=10)
        except Exception:
            pass
        for name, proc in self.procs.items():
            if proc.poll() is None:
                if name == "scheduler":
                    proc.terminate()
                else:  # a worker (maybe stopped): nothing of it is needed any more
                    proc.kill()
        for proc in self.procs.values():
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=20)


@pytest.fixture
def dask_pair(tmp_path):
    d = _Dask(tmp_path)
    yield d
    d.close()


@pytest.mark.slow
def test_a_scheduler_with_no_workers_is_a_bounded_wait_then_one_line(shots, tmp_path, dask_pair):
    jobs = _jobs(tmp_path, f"[[job]]\nstage = '{shots[0]}'\ntarget = '/World/Slim'\noutput = '{tmp_path}/o.usdc'\n")
    t0 = time.monotonic()
    proc = _batch([jobs, "--scheduler", dask_pair.address, "--worker-timeout", "3", "-q"], timeout=120)
    line = _one_line(proc.stderr)
    assert proc.returncode == 1 and dask_pair.address in line and "no workers" in line and "3 s" in line, line
    assert time.monotonic() - t0 < 90


def _popen_batch(args) -> subprocess.Popen:
    return subprocess.Popen([str(BIN / "hmc-usd"), "batch", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=_env())


def _communicate(proc, timeout):
    try:
        return proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate(timeout=30)
        raise AssertionError(f"hmc-usd batch hung (killed after {timeout} s): {err[-2000:]}")


@pytest.mark.slow
def test_the_only_worker_sigkilled_then_restarted_takes_its_tasks_else_a_bounded_failure(shots, tmp_path, dask_pair):
    """One `dask worker`, SIGKILLed while it holds a task: a worker started afterwards finishes the run (Dask
    alone keeps the task pinned to the dead address forever); with none started, the jobs fail after
    --worker-timeout with one line each, exit 1."""
    folder = Path(shots[0]).parent
    before = _digests(folder)
    jobs = _jobs(tmp_path / "a", "[defaults]\nmethod = 'nn-transfer'\n"
                 f"output = '{tmp_path}/a/out/{{stem}}.{{target}}.usdc'\n"
                 f"[[job]]\nstage = '{folder}/shot_*.usda'\ntargets = ['/World/Slim', '/World/Wide']\n")
    victim = dask_pair.worker("w0")
    proc = _popen_batch([jobs, "--scheduler", dask_pair.address, "--json", "--worker-timeout", "120"])
    dask_pair.busy()
    victim.send_signal(signal.SIGKILL)
    victim.wait(timeout=30)
    dask_pair.worker("w1")
    out, err = _communicate(proc, 300)
    assert proc.returncode == 0, err
    summary = json.loads(out)
    assert (summary["done"], summary["failed"]) == (6, 0), summary
    for r in summary["results"]:
        assert Path(r["job"]["output"]).is_file()

    # again, and no worker comes back: a bounded wait, then every job left fails with one line
    jobs = _jobs(tmp_path / "b", "[defaults]\nmethod = 'nn-transfer'\n"
                 f"output = '{tmp_path}/b/out/{{stem}}.{{target}}.usdc'\n"
                 f"[[job]]\nstage = '{folder}/shot_*.usda'\ntargets = ['/World/Slim', '/World/Wide']\n")
    proc = _popen_batch([jobs, "--scheduler", dask_pair.address, "--json", "--worker-timeout", "5"])
    addr, _ = dask_pair.busy()
    dask_pair.procs["w1"].send_signal(signal.SIGKILL)
    t0 = time.monotonic()
    out, err = _communicate(proc, 120)
    assert proc.returncode == 1, err
    assert time.monotonic() - t0 < 90
    summary = json.loads(out)
    failed = [r for r in summary["results"] if r["status"] == "failed"]
    assert failed and all("no Dask worker alive" in r["error"] and "5 s" in r["error"] for r in failed)
    assert summary["done"] + len(failed) == 6
    last = err.strip().splitlines()[-1]
    assert last.startswith("hmc-usd: error: 6 jobs:") and f"{len(failed)} failed" in last, err
    assert _digests(folder) == before, "an input changed"


@pytest.mark.slow
def test_a_stopped_worker_is_given_up_after_the_job_timeout(shots, tmp_path, dask_pair):
    """SIGSTOP: the scheduler still sees the worker (its heartbeat stops, the TCP connection stays), the
    task never ends; --job-timeout bounds it and names the worker."""
    jobs = _jobs(tmp_path, "[defaults]\nmethod = 'nn-transfer'\n"
                 f"output = '{tmp_path}/out/{{stem}}.{{target}}.usdc'\n"
                 f"[[job]]\nstage = '{shots[0]}'\ntarget = '/World/Slim'\n")
    w = dask_pair.worker("w0")
    addr = dask_pair.address_of("w0")
    w.send_signal(signal.SIGSTOP)  # before the run: the scheduler keeps it listed (no heartbeat for minutes)
    proc = _popen_batch([jobs, "--scheduler", dask_pair.address, "--job-timeout", "4", "--worker-timeout", "4"])
    try:
        t0 = time.monotonic()
        out, err = _communicate(proc, 120)
    finally:
        w.send_signal(signal.SIGCONT)
    assert proc.returncode == 1 and time.monotonic() - t0 < 90, err
    assert f"worker {addr} did not finish it within 4 s" in err, err


@pytest.mark.slow
def test_two_runs_racing_on_the_same_outputs_write_each_file_once(shots, tmp_path, dask_pair):
    """Both runs pass the plan check (nothing exists yet), then race on 2 workers: each output is created by
    exactly one run; the other's job says so and its run exits 1."""
    from distributed import Event

    folder = Path(shots[0]).parent
    text = ("[defaults]\nmethod = 'nn-transfer'\n"
            f"output = '{tmp_path}/out/{{stem}}.{{target}}.usdc'\n"
            f"[[job]]\nstage = '{folder}/shot_*.usda'\ntargets = ['/World/Slim', '/World/Wide']\n")
    jobs_a, jobs_b = _jobs(tmp_path / "a", text), _jobs(tmp_path / "b", text)
    names = ["w0", "w1"]
    for n in names:
        dask_pair.worker(n)
    # hold both workers until both runs have submitted their tasks, so neither finds an output at its plan check
    gate = Event("hmc-usd-test-gate", client=dask_pair.client)

    def hold(name):
        from distributed import Event as E

        E(name).wait(timeout=240)

    holds = [dask_pair.client.submit(hold, "hmc-usd-test-gate", workers=[dask_pair.address_of(n)], pure=False)
             for n in names]
    procs = [_popen_batch([j, "--scheduler", dask_pair.address, "--json"]) for j in (jobs_a, jobs_b)]
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline:
        keys = [str(k) for ks in dask_pair.client.processing().values() for k in ks]
        pids = {p.pid for p in procs if any(f"-{p.pid}-" in k for k in keys)}
        if len(pids) == 2:
            break
        assert all(p.poll() is None for p in procs), [p.communicate() for p in procs]
        time.sleep(0.2)
    else:
        raise AssertionError("the two runs did not both submit")
    gate.set()
    outs = [_communicate(p, 300) for p in procs]
    for h in holds:
        h.result(timeout=30)
    summaries = [json.loads(o) for o, _ in outs]
    writers: dict = {}
    for run_no, summary in enumerate(summaries):
        for r in summary["results"]:
            if r["status"] == "done":
                writers.setdefault(r["job"]["output"], []).append(run_no)
            else:
                assert "output exists" in r["error"] and r["job"]["output"] in r["error"], r
    assert len(writers) == 6 and all(len(w) == 1 for w in writers.values()), writers
    for (o, e), p, summary in zip(outs, procs, summaries):
        assert p.returncode == (1 if summary["failed"] else 0), e
    assert sum(s["failed"] for s in summaries) == 6 and any(p.returncode == 1 for p in procs)


# --------------------------------------------------------------------------- a LocalCluster, for real


def _worker_pids(parent_pid: int) -> list:
    import psutil

    out = []
    for child in psutil.Process(parent_pid).children(recursive=True):
        try:
            cmd = " ".join(child.cmdline())
        except psutil.Error:
            continue
        if "spawn_main" in cmd:
            out.append(child.pid)
    return out


@pytest.mark.slow
def test_local_cluster_one_worker_sigkilled_failures_exit_1_and_stderr_is_plain(shots, tmp_path):
    """--workers 1: the worker is SIGKILLed while it runs a task; its nanny starts another, which must take
    the task (Dask alone leaves it pinned to the dead worker's address). A broken stage and a read-only
    output folder fail their own jobs: exit 1. Redirected stderr gets no progress bar (no carriage return)
    and no Dask warning, even with port 8787 taken."""
    folder = Path(shots[0]).parent
    before = _digests(folder)
    bad = tmp_path / "broken" / "broken.usda"
    bad.parent.mkdir()
    bad.write_text('#usda 1.0\n(\n    startTimeCode = 1\n    endTimeCode = 3\n)\ndef Xform "World" {}\n')
    ro = tmp_path / "readonly"
    ro.mkdir()
    ro.chmod(0o555)
    jobs = _jobs(tmp_path, "[defaults]\nframes = '1:3'\n"
                 f"output = '{tmp_path}/out/{{stem}}.{{target}}.usdc'\n"
                 f"[[job]]\nstage = '{folder}/shot_*.usda'\ntarget = '/World/Slim'\n"
                 f"[[job]]\nstage = '{bad}'\ntarget = '/World/Slim'\n"
                 f"[[job]]\nstage = '{shots[0]}'\ntarget = '/World/Wide'\noutput = '{ro}/x.usdc'\n")
    port = socket.socket()
    try:
        port.bind(("127.0.0.1", 8787))
        port.listen(1)
    except OSError:  # taken already: just as good
        pass
    try:
        proc = _popen_batch([jobs, "--workers", "1", "--json"])
        killed = None
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and proc.poll() is None:
            # once the first result is written the worker has moved on to the next task: kill it there
            if any((tmp_path / "out").glob("*.usdc")):
                time.sleep(0.3)
                pids = _worker_pids(proc.pid)
                if pids:
                    os.kill(pids[0], signal.SIGKILL)
                    killed = pids[0]
                break
            time.sleep(0.05)
        out, err = _communicate(proc, 400)
    finally:
        port.close()
        ro.chmod(0o755)
    assert killed, "the worker was not killed mid-run"
    assert proc.returncode == 1, err
    summary = json.loads(out)
    status = {Path(r["job"]["output"]).name: (r["status"], r["error"]) for r in summary["results"]}
    assert status["shot_0.Slim.usdc"][0] == status["shot_1.Slim.usdc"][0] == status["shot_2.Slim.usdc"][0] == "done", status
    assert status["broken.Slim.usdc"][0] == "failed" and "broken.usda" in status["broken.Slim.usdc"][1]
    assert status["x.usdc"][0] == "failed" and str(ro) in status["x.usdc"][1]
    assert "\r" not in err and "8787" not in err and "Warning" not in err, err
    lines = err.strip().splitlines()
    assert lines[-1].startswith("hmc-usd: error: 5 jobs: 3 done") and len(lines) == 1, lines
    assert _digests(folder) == before
