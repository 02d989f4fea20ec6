"""Process-level promises: SIGTERM / SIGKILL mid-write, two concurrent runs, long names, the API's refusals."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from corpus import dense_target, edit, good, shot
from hmc_usd.cli.main import main
from hmc_usd.errors import BadInputError

REPO = Path(__file__).resolve().parents[2]


def _cli(args, **kw):
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("HMC_USD_DEBUG", None)
    return subprocess.Popen([sys.executable, "-m", "hmc_usd.cli.main", *map(str, args)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _temporaries(d):
    return sorted(p.name for p in Path(d).iterdir() if "~hmc~" in p.name)


@pytest.fixture(scope="module")
def big_shot(tmp_path_factory):
    """A 40k-vertex target and 120 frames: writing takes long enough to be interrupted."""
    d = tmp_path_factory.mktemp("big")
    s, _, tgt = good(d, n_frames=120)
    edit(tgt, dense_target)
    return s


def _default_signals():
    # A runner started in the background (``cmd &`` without job control) ignores SIGINT, and its
    # children inherit that: give the CLI the default disposition, as a terminal's Ctrl-C finds it.
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _interrupt_during_write(s, out, sig, timeout=120):
    """Start a run, wait for its first temporary file, send ``sig``; returns (rc, stderr, temps seen)."""
    proc = _cli(["retarget", s, "-t", "/World/Target", "-m", "rest-pose", "-o", out, "--rig", "-q"],
                preexec_fn=_default_signals)
    deadline = time.monotonic() + timeout
    seen = []
    while time.monotonic() < deadline and proc.poll() is None:
        seen = _temporaries(out.parent)
        if seen:
            break
        time.sleep(0.005)
    assert seen, f"the run ended before writing (rc {proc.poll()}): make the fixture bigger"
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=timeout)
    return proc.returncode, err, seen


@pytest.mark.slow
@pytest.mark.parametrize("sig, code, line", [(signal.SIGTERM, 143, "hmc-usd: terminated"),
                                             (signal.SIGINT, 130, "hmc-usd: interrupted")])
def test_sigterm_and_sigint_mid_write_remove_temporaries(big_shot, tmp_path, sig, code, line):
    # Whenever the signal lands: no temporary, and both outputs or neither.  One that lands after
    # the commit leaves both (exit 0, or ``code`` if it beat the exit); retry until one lands
    # mid-write, which must exit ``code`` and leave nothing behind.
    for attempt in range(4):
        d = tmp_path / f"try{attempt}"
        d.mkdir()
        out = d / "o.usdc"
        rc, err, _ = _interrupt_during_write(big_shot, out, sig)
        assert _temporaries(d) == [], err
        written = [out.exists(), (d / "o.rig.usdc").exists()]
        assert written in ([True, True], [False, False]), err
        assert rc in (0, code), err
        if rc == code:
            assert err.strip().splitlines()[-1] == line
        if written == [True, True]:
            continue
        assert rc == code, err
        return
    pytest.fail("the signal never landed mid-write in 4 runs: make the fixture bigger")


@pytest.mark.slow
def test_kill_9_leaves_temporaries_that_the_next_run_removes(big_shot, tmp_path):
    out = tmp_path / "o.usdc"
    rc, _, seen = _interrupt_during_write(big_shot, out, signal.SIGKILL)
    assert rc == -signal.SIGKILL
    assert _temporaries(tmp_path), "kill -9 cannot clean up; the next run must"
    assert not out.exists()
    # The next run (here in process, same output) removes the dead run's temporaries.
    from hmc_usd.usd.atomic import remove_stale_temporaries

    removed = remove_stale_temporaries(out) + remove_stale_temporaries(tmp_path / "o.rig.usdc")
    assert removed and _temporaries(tmp_path) == []


def test_file_too_large_is_one_line_and_leaves_nothing(tmp_path):
    """A write that hits the file size limit (as a full disk would): one line, exit 1, no temporaries."""
    import resource

    s, _, _ = good(tmp_path, n_frames=6)
    out = tmp_path / "o.usdc"

    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # write() then fails with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (1500, 1500))

    proc = _cli(["retarget", s, "-t", "/World/Target", "-m", "rest-pose", "-o", out, "-q"], preexec_fn=limit)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 1, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "o.usdc: could not write the layer (file too large" in lines[0], err
    assert not out.exists() and _temporaries(tmp_path) == []


def test_stale_temporaries_of_a_dead_process_are_removed_by_the_next_run(tmp_path, capsys):
    s, _, _ = good(tmp_path)
    out = tmp_path / "o.usdc"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".o.usdc~hmc~{dead.pid}~abcd1234.usdc"
    stale.write_bytes(b"half a layer")
    alive = tmp_path / f".o.usdc~hmc~{os.getppid()}~abcd1234.usdc"  # a live process's: kept
    alive.write_bytes(b"being written")
    assert main(["retarget", s, "-t", "/World/Target", "-m", "rest-pose", "-o", str(out), "-q"]) == 0
    assert out.is_file() and not stale.exists() and alive.exists()


@pytest.mark.slow
def test_two_concurrent_runs_on_one_new_output_one_wins(tmp_path):
    s, _, _ = good(tmp_path, n_frames=6)
    out = tmp_path / "o.usdc"
    procs = [_cli(["retarget", s, "-t", "/World/Target", "-m", "rest-pose", "-o", out, "-q"]) for _ in range(2)]
    results = [(p.wait(timeout=300), p.communicate()[1]) for p in procs]
    codes = sorted(rc for rc, _ in results)
    assert codes == [0, 2], results
    loser = next(err for rc, err in results if rc == 2)
    assert "o.usdc" in loser and "exists" in loser and len(loser.strip().splitlines()) == 1
    from pxr import Sdf

    assert Sdf.Layer.OpenAsAnonymous(str(out)) is not None
    assert _temporaries(tmp_path) == []


def test_create_exclusive_commit_refuses_a_file_written_meanwhile(tmp_path):
    from hmc_usd.usd.atomic import AtomicFiles

    dst = tmp_path / "o.usdc"
    with pytest.raises(BadInputError, match="exists"):
        with AtomicFiles([dst], overwrite=False) as files:
            Path(files.temps[0]).write_bytes(b"mine")
            dst.write_bytes(b"the other run's")  # another run won the race
            files.commit()
    assert dst.read_bytes() == b"the other run's" and _temporaries(tmp_path) == []


def test_a_250_character_output_name_works(tmp_path, capsys):
    s, _, _ = good(tmp_path)
    name = "n" * (250 - len(".usdc")) + ".usdc"
    assert len(name) == 250
    out = tmp_path / name
    assert main(["retarget", s, "-t", "/World/Target", "-m", "rest-pose", "-o", str(out), "-q"]) == 0, \
        capsys.readouterr().err
    assert out.is_file() and _temporaries(tmp_path) == []
    from hmc_usd.usd.atomic import temp_prefix

    assert len((temp_prefix(out) + "4194304~abcdefgh.usdc").encode()) <= 255


def test_result_write_refuses_a_read_only_directory(tmp_path):
    import hmc_usd

    s, _, _ = good(tmp_path)
    result = hmc_usd.retarget(s, target="/World/Target", method="rest-pose")
    ro = tmp_path / "ro"
    ro.mkdir()
    os.chmod(ro, 0o555)
    try:
        with pytest.raises(BadInputError, match="not writable"):
            result.write(ro / "o.usdc")
    finally:
        os.chmod(ro, 0o755)
    assert list(ro.iterdir()) == []
    (tmp_path / "exists.usdc").write_bytes(b"x")
    with pytest.raises(BadInputError, match="exists"):
        result.write(tmp_path / "exists.usdc", overwrite=False)
    assert (tmp_path / "exists.usdc").read_bytes() == b"x"


@pytest.mark.parametrize("kwargs, match", [
    (dict(frames=(float("nan"), 3.0)), "finite"),
    (dict(frames=(1.0, float("inf"))), "finite"),
    (dict(method="nn-transfer", method_options={"chunk_size": 3}), "unknown option 'chunk_size'"),
    (dict(method="hmc", method_options={"chunk": 0}), "chunk must be a positive integer"),
    (dict(method="hmc", method_options={"chunk": 2.5}), "chunk must be a positive integer"),
    (dict(method="nn-transfer", method_options={"influences": -1}), "influences must be a positive integer"),
    (dict(method="rest-pose", method_options={"anything": 1}), "unknown option 'anything'"),
    (dict(method="rest-pose", method_options=[1]), "must be a dict"),
    (dict(method="magic"), "unknown method"),
    (dict(target=None), "target must be a prim path"),
])
def test_api_refuses_bad_arguments(tmp_path, kwargs, match):
    import hmc_usd

    s, _, _ = good(tmp_path)
    args = dict(target="/World/Target")
    args.update(kwargs)
    with pytest.raises(BadInputError, match=match):
        hmc_usd.retarget(s, **args)


def test_api_unknown_keywords_are_bad_input_and_the_signature_is_real(tmp_path):
    import inspect

    import hmc_usd

    s, _, _ = good(tmp_path)
    with pytest.raises(BadInputError, match="retarget\\(\\): got an unexpected keyword argument 'frame'"):
        hmc_usd.retarget(s, target="/World/Target", frame="1:2")
    with pytest.raises(BadInputError, match="missing a required argument: 'target'"):
        hmc_usd.retarget(s)
    result = hmc_usd.retarget(s, target="/World/Target", method="rest-pose")
    with pytest.raises(BadInputError, match="write\\(\\): got an unexpected keyword argument 'rigs'"):
        result.write(tmp_path / "o.usdc", rigs=True)
    assert "allow_missing_layers" in inspect.signature(hmc_usd.api.retarget).parameters


@pytest.mark.parametrize("stage", [42, None, object(), b"shot.usda"])
def test_api_refuses_a_non_stage(stage):
    import hmc_usd

    with pytest.raises(BadInputError, match="stage must be a Usd.Stage or a file path"):
        hmc_usd.retarget(stage, target="/World/Target")
