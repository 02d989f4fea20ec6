"""Tests of hmc_usd.atomic_io (re-exported by hmc_usd.usd.atomic): a signal that lands inside a creation or a commit cuts neither.

The signal is sent by the process to itself at the worst moment (right after a temporary's
file exists but before it is recorded; between a commit's two moves); the handler raises an
exception of the test's own, so pytest's Ctrl-C handling is never involved.
"""

from __future__ import annotations

import os
import signal
import tempfile
from pathlib import Path

import pytest

from hmc_usd import atomic_io as atomic
from hmc_usd.atomic_io import AtomicFiles, signals_deferred, write_atomically


class Landed(Exception):
    """What the test's signal handler raises."""


@pytest.fixture(params=[signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def sig(request):
    def handler(signum, frame):
        raise Landed(signum)

    previous = signal.signal(request.param, handler)
    yield request.param
    signal.signal(request.param, previous)


def _temporaries(d):
    return sorted(p.name for p in Path(d).iterdir() if atomic.TMP_MARK in p.name)


def test_signal_right_after_a_temporary_is_created_leaves_none(tmp_path, sig, monkeypatch):
    real = tempfile.mkstemp
    made = []

    def mkstemp_then_signal(*args, **kw):
        out = real(*args, **kw)
        made.append(out[1])
        if len(made) == 2:  # the second file exists on disk, not yet in AtomicFiles.temps
            os.kill(os.getpid(), sig)
        return out

    monkeypatch.setattr(atomic.tempfile, "mkstemp", mkstemp_then_signal)
    with pytest.raises(Landed):
        with AtomicFiles([tmp_path / "a.usdc", tmp_path / "a.rig.usdc"]) as files:
            files.commit()
    assert len(made) == 2 and _temporaries(tmp_path) == []
    assert sorted(os.listdir(tmp_path)) == []


@pytest.mark.parametrize("overwrite", [True, False])
def test_signal_between_a_commits_moves_lands_after_all_of_them(tmp_path, sig, monkeypatch, overwrite):
    paths = [tmp_path / "a.usdc", tmp_path / "a.rig.usdc"]
    if overwrite:
        for p in paths:
            p.write_text("old")
    move = "replace" if overwrite else "link"
    real = getattr(atomic.os, move)
    calls = []

    def move_then_signal(src, dst):
        real(src, dst)
        calls.append(dst)
        if len(calls) == 1:
            os.kill(os.getpid(), sig)

    monkeypatch.setattr(atomic.os, move, move_then_signal)
    with pytest.raises(Landed):
        with AtomicFiles(paths, overwrite=overwrite) as files:
            for tmp in files.temps:
                Path(tmp).write_text("new")
            files.commit()
    assert len(calls) == 2
    assert [p.read_text() for p in paths] == ["new", "new"]  # every output, not one of two
    assert _temporaries(tmp_path) == []


def test_signals_deferred_delivers_the_signal_as_the_block_ends(sig):
    order = []
    with pytest.raises(Landed):
        with signals_deferred():
            os.kill(os.getpid(), sig)
            order.append("still inside")
    assert order == ["still inside"]
    with pytest.raises(Landed):  # the mask is restored: the next signal lands at once
        os.kill(os.getpid(), sig)
        for _ in range(1000):  # the handler runs at the next bytecode boundary
            pass


def test_an_ignored_signal_stays_ignored_and_does_not_hide_another():
    def handler(signum, frame):
        raise Landed(signum)

    previous = signal.signal(signal.SIGINT, signal.SIG_IGN), signal.signal(signal.SIGTERM, handler)
    try:
        with pytest.raises(Landed) as got:
            with signals_deferred():
                os.kill(os.getpid(), signal.SIGINT)  # ignored (a background job's Ctrl-C)
                os.kill(os.getpid(), signal.SIGTERM)
        assert got.value.args == (signal.SIGTERM,)
        assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous[0])
        signal.signal(signal.SIGTERM, previous[1])


def test_write_atomically_replaces_only_on_success(tmp_path):
    dst = tmp_path / "weights.pt"
    dst.write_bytes(b"old")

    def fail(tmp):
        Path(tmp).write_bytes(b"half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        write_atomically(dst, fail)
    assert dst.read_bytes() == b"old" and _temporaries(tmp_path) == []
    write_atomically(dst, lambda tmp: Path(tmp).write_bytes(b"new"))
    assert dst.read_bytes() == b"new" and _temporaries(tmp_path) == []
    umask = os.umask(0)
    os.umask(umask)
    assert dst.stat().st_mode & 0o777 == 0o666 & ~umask


def test_write_atomically_without_overwrite_refuses_an_existing_file(tmp_path):
    from hmc_usd.errors import BadInputError

    dst = tmp_path / "bank.npz"
    write_atomically(dst, lambda tmp: Path(tmp).write_bytes(b"first"), overwrite=False)
    with pytest.raises(BadInputError, match="output exists"):
        write_atomically(dst, lambda tmp: Path(tmp).write_bytes(b"second"), overwrite=False)
    assert dst.read_bytes() == b"first" and _temporaries(tmp_path) == []


def test_no_other_module_writes_files_atomically_on_its_own():
    """One implementation: nobody else makes a temporary file (mkstemp, ``<name>.tmp<pid>``) to move onto a
    destination (folders built aside and moved whole, the test sets', are another matter)."""
    import re

    package = Path(atomic.__file__).parent
    own = []
    for path in package.rglob("*.py"):
        text = path.read_text()
        if path.name != "atomic_io.py" and re.search(r"os\.replace\(", text) and re.search(r"mkstemp|with_suffix\(f\"\.tmp", text):
            own.append(str(path.relative_to(package)))
    assert own == []
