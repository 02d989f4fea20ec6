"""Atomic output files: a temporary next to each destination, moved onto it only on success.

The one implementation of atomic file writing in hmc-usd, importable by every layer (it
imports nothing of the package but :mod:`hmc_usd.errors`): the USD layers
(:mod:`hmc_usd.usd.atomic` adds exporting a layer), pictures (:mod:`hmc_usd.render`),
checkpoints (:mod:`hmc_usd.model.checkpoint`) and the training caches
(:mod:`hmc_usd.data.poses`, :mod:`hmc_usd.data.characters`).  One file:
:func:`write_atomically`; several that appear together or not at all: :class:`AtomicFiles`.

A temporary of ``dst`` is ``.<name>~hmc~<pid>~<random><suffix>`` in ``dst``'s
directory (:func:`temp_prefix` keeps the whole name within 255 bytes).  Runs that
died (kill -9, power loss) leave theirs behind; the next write to the same
destination deletes them (:func:`remove_stale_temporaries`).
"""

from __future__ import annotations

import contextlib
import os
import signal
import tempfile
from pathlib import Path

from .errors import bad_input

#: Longest file name most file systems allow (bytes).
NAME_MAX = 255
#: Marker between a temporary file's parts: ``.<name>~hmc~<pid>~<random><suffix>``.
TMP_MARK = "~hmc~"


def temp_prefix(dst: Path) -> str:
    """``.<name>~hmc~`` for the temporaries of ``dst``: the name cut (plus a hash of it) so that a
    temporary's whole name stays within 255 bytes even for a 250-byte destination name."""
    import hashlib

    dst = Path(dst)
    name = dst.name
    room = NAME_MAX - len(dst.suffix.encode()) - 1 - len(TMP_MARK) - 8 - 1 - 10  # pid, "~", random
    if len(name.encode()) > room:
        digest = hashlib.sha1(name.encode()).hexdigest()[:10]
        name = name.encode()[: room - 11].decode("utf-8", "ignore") + "-" + digest
    return f".{name}{TMP_MARK}"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # somebody else's live process
        return True
    return True


def remove_stale_temporaries(dst) -> list:
    """Delete the temporaries of ``dst`` left by runs that died (kill -9, power loss); returns them.

    A temporary is ``.<name>~hmc~<pid>~<random><suffix>`` next to ``dst``; it is stale
    when process ``pid`` no longer exists (or is this process, from an earlier write).
    """
    dst = Path(dst)
    parent = dst.parent if str(dst.parent) else Path(".")
    prefix = temp_prefix(dst)
    removed = []
    try:
        entries = os.listdir(parent)
    except OSError:
        return removed
    for entry in entries:
        if not (entry.startswith(prefix) and entry.endswith(dst.suffix)):
            continue
        pid_text = entry[len(prefix):].split("~", 1)[0]
        if not pid_text.isdigit() or (int(pid_text) != os.getpid() and _pid_alive(int(pid_text))):
            continue
        try:
            os.unlink(parent / entry)
            removed.append(str(parent / entry))
        except OSError:
            pass
    return removed


def writable_dir(parent: Path) -> bool:
    """Writable by ``os.access`` and by its permission bits (root passes ``os.access`` everywhere)."""
    import stat

    return os.access(parent, os.W_OK) and bool(parent.stat().st_mode & (stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))


#: Signals held back while the set of temporaries or of outputs is half-changed.
_DEFERRED = {signal.SIGINT, signal.SIGTERM}


@contextlib.contextmanager
def signals_deferred():
    """Hold SIGINT and SIGTERM back for the block; one that arrived meanwhile goes to the handler
    that was in place (which raises, or ends the process) as the block ends, so a creation and its
    bookkeeping, or a commit's moves, are never cut in half.

    Done with Python handlers, not a thread's signal mask: the process's other threads (USD's,
    torch's) would take a masked signal and the main thread would still raise.  Outside the main
    thread, where Python delivers no signal anyway, it does nothing; an ignored signal stays
    ignored.  The promise of no temporary left holds where the handler raises (the CLI's, Python's
    SIGINT); under ``SIG_DFL`` (a library caller's SIGTERM) the process ends at once, and the next
    write removes what it left (:func:`remove_stale_temporaries`).
    """
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []

    def hold(signum, frame):
        caught.append(signum)

    previous = {}
    try:
        for sig in _DEFERRED:
            handler = signal.getsignal(sig)
            # None: installed outside Python, cannot be put back; SIG_IGN: nothing to hold back
            if handler is not None and handler != signal.SIG_IGN:
                previous[sig] = handler
                signal.signal(sig, hold)
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if caught:
            sig = caught[0]
            handler = previous[sig]
            if callable(handler):
                handler(sig, None)
            elif handler == signal.SIG_DFL:
                signal.raise_signal(sig)


class AtomicFiles:
    """Temporary files next to each destination, moved onto them only on success.

    ``overwrite=False`` commits create-exclusively (a hard link, which fails when the
    destination exists): of two runs racing for one new path, one wins and the other
    gets "exists", never a silent replace.  Temporaries are named after the process
    (:func:`remove_stale_temporaries` deletes those of dead runs first) and removed on
    any failure, SIGINT and SIGTERM included: those are held back (:func:`signals_deferred`)
    while a temporary is created and recorded and while the commit moves the files, so an
    interruption leaves either every output or none, and no temporary.

    Use as ``with AtomicFiles(paths) as files:``, write ``files.temps[i]`` (one per
    path, same order), then ``files.commit()``; leaving the block without a commit
    removes every temporary.
    """

    def __init__(self, paths, overwrite: bool = True):
        self.paths = [Path(p) for p in paths]
        self.temps: list[str] = []
        self.overwrite = overwrite

    def __enter__(self):
        try:
            for p in self.paths:
                parent = p.parent if str(p.parent) else Path(".")
                if not parent.is_dir():
                    raise bad_input("output directory does not exist", str(parent))
                if not writable_dir(parent):
                    raise bad_input("output directory is not writable", str(parent))
                if not self.overwrite and (p.exists() or p.is_symlink()):
                    raise bad_input("output exists; pass --overwrite (in Python overwrite=True) to replace it", str(p))
                remove_stale_temporaries(p)
                with signals_deferred():  # created and recorded, or neither
                    try:
                        fd, tmp = tempfile.mkstemp(dir=parent, prefix=f"{temp_prefix(p)}{os.getpid()}~",
                                                   suffix=p.suffix)
                    except OSError as exc:
                        raise bad_input(f"output directory is not writable ({exc.strerror})",
                                        str(parent)) from None
                    os.close(fd)
                    self.temps.append(tmp)
        except BaseException:
            self._cleanup()
            raise
        return self

    def commit(self):
        """Move every temporary onto its destination, SIGINT / SIGTERM held back until all have moved.

        Without ``overwrite`` a failed move undoes the earlier ones; with it, a move that fails
        (a destination that became a directory) leaves the earlier destinations replaced."""
        with signals_deferred():
            self._commit()

    def _commit(self):
        umask = os.umask(0)
        os.umask(umask)
        for tmp in self.temps:
            # mkstemp creates 0600 files; give the result the usual permissions.
            os.chmod(tmp, 0o666 & ~umask)
        if self.overwrite:
            for tmp, dst in zip(self.temps, self.paths):
                os.replace(tmp, dst)
            self.temps = []
            return
        done = []
        try:
            for tmp, dst in zip(self.temps, self.paths):
                create_exclusive(tmp, dst)
                done.append(dst)
        except BaseException:
            for dst in done:  # ours: created a moment ago by this commit
                try:
                    os.unlink(dst)
                except OSError:
                    pass
            raise
        self._cleanup()

    def _cleanup(self):
        with signals_deferred():  # a second Ctrl-C does not cut the cleanup short
            for tmp in self.temps:
                try:
                    os.unlink(tmp)
                except OSError:
                    pass
            self.temps = []

    def __exit__(self, exc_type, exc, tb):
        self._cleanup()
        return False


_EXISTS_MEANWHILE = ("output exists (written by another run meanwhile); pass --overwrite (in Python overwrite=True) "
                     "to replace it")


def create_exclusive(tmp: str, dst: Path) -> None:
    """Put ``tmp``'s content at ``dst`` only if ``dst`` does not exist (atomically where links work)."""
    try:
        os.link(tmp, dst)
        return
    except FileExistsError:
        raise bad_input(_EXISTS_MEANWHILE, str(dst)) from None
    except OSError:  # no hard links here (some network / FUSE file systems): claim the name, then move
        pass
    try:
        fd = os.open(dst, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        raise bad_input(_EXISTS_MEANWHILE, str(dst)) from None
    os.close(fd)
    os.replace(tmp, dst)


def write_atomically(path, write, overwrite: bool = True) -> None:
    """Call ``write(tmp)`` with a temporary file's path next to ``path`` (same suffix), then move it onto
    ``path``; on any failure (an interruption included) the temporary is removed and ``path`` untouched.

    ``overwrite=False`` refuses an existing ``path`` (BadInputError) and creates it exclusively.
    The file gets the usual permissions (``0666 & ~umask``), not ``mkstemp``'s 0600.
    """
    with AtomicFiles([path], overwrite=overwrite) as files:
        write(files.temps[0])
        files.commit()

