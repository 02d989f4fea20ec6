"""Atomic USD layers: :mod:`hmc_usd.atomic_io`'s temporaries, plus exporting a layer into one.

The atomic machinery itself (temporaries, stale ones removed, signals held back, exclusive
creation) is :mod:`hmc_usd.atomic_io`, re-exported here for the writers of layers:
:func:`hmc_usd.usd.write.write_result` and :func:`hmc_usd.usd.coarsen_variants.write_coarsen_variants`.
"""

from __future__ import annotations

import os

from ..atomic_io import (NAME_MAX, TMP_MARK, AtomicFiles, create_exclusive, remove_stale_temporaries,  # noqa: F401
                         signals_deferred, temp_prefix, writable_dir, write_atomically)
from ..errors import HmcError

__all__ = ["AtomicFiles", "export_layer", "write_failure", "write_atomically", "remove_stale_temporaries",
           "signals_deferred", "temp_prefix", "create_exclusive", "writable_dir", "TMP_MARK", "NAME_MAX"]


def export_layer(layer, tmp: str, dst) -> None:
    """``layer.Export(tmp)`` or one HmcError naming ``dst`` and why (disk full, file size limit)."""
    from pxr import Tf

    from .stage import tf_reasons

    reasons = []
    try:
        ok = layer.Export(tmp)
    except Tf.ErrorException as exc:
        ok, reasons = False, [r for r in tf_reasons(str(exc)) if r]
    if ok:
        return
    raise HmcError(f"{dst}: could not write the layer ({write_failure(tmp, reasons)})")


def write_failure(tmp: str, reasons: list) -> str:
    """Why writing ``tmp`` failed, in words: USD often says nothing (an empty ErrorException)."""
    import resource

    size = os.path.getsize(tmp) if os.path.exists(tmp) else 0
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if limit != resource.RLIM_INFINITY and size >= limit * 0.5:
        return f"file too large: the file size limit (ulimit -f) is {limit} bytes"
    try:
        st = os.statvfs(os.path.dirname(os.path.abspath(tmp)))
        if st.f_bavail * st.f_frsize < max(size, 1 << 20):
            return "no space left on the device"
    except OSError:
        pass
    return reasons[0] if reasons else "USD failed to export it"
