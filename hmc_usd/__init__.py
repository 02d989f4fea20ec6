"""hmc-usd: skeleton-free animation retargeting for USD stages.

The flow is ``usd → geometry → model → usd``:

* :mod:`hmc_usd.usd` reads a skinned / point-cached source and an unrigged
  target from a ``Usd.Stage`` and writes the result as a new layer;
* :mod:`hmc_usd.geometry` holds meshes, normalisation, QEM coarsening,
  barycentric maps, graphs and skinning maths (numpy, no pxr, no torch);
* :mod:`hmc_usd.model` is the HMC network (torch only, no pxr);
* :mod:`hmc_usd.methods` puts every retargeting method behind one interface.

Above that core, :mod:`hmc_usd.training`, :mod:`hmc_usd.eval` and :mod:`hmc_usd.data`
(training data, the training loop, the evaluation) and :mod:`hmc_usd.cli`; the allowed
import directions are written down, and checked, in ``tests/test_layers.py``.

Dimension names used in docstrings: V vertices, F triangles, T frames,
J skeleton joints, P parts (handles), K influences kept per vertex, B batch.

Importing the package registers the ``HmcPartSkinningAPI`` codeless schema
with USD's plugin registry; it must happen before the first stage is opened
in the process (``import hmc_usd`` first).  It also asks MKL, torch's CPU BLAS,
for results that do not depend on the thread count (``MKL_CBWR=AUTO,STRICT``
unless ``MKL_CBWR`` is set; MKL reads it at its first call, so this holds when
nothing in the process multiplied matrices through torch before; see
:mod:`hmc_usd.model.reduce`).
"""

from __future__ import annotations

import os

from ._version import __version__

# MKL's strict conditional numerical reproducibility: a matrix product gives the same bits for any
# number of threads (without it, on an AMD EPYC, 3 threads change a 1600x128 @ 128x40 sgemm by 2e-5;
# at 1 and 2 threads it is bit-identical with or without).  Read once, at MKL's first call.
os.environ.setdefault("MKL_CBWR", "AUTO,STRICT")


def _register_schemas() -> None:
    from .usd.schema import register

    register()


_register_schemas()


def batch(jobs, client=None, **kwargs):
    """Run many retarget jobs on Dask; see :func:`hmc_usd.batching.batch`.

    ``jobs``: a jobs file's path (TOML, schema in :mod:`hmc_usd.batching`), or a list of
    :class:`~hmc_usd.batching.Job` or ``[[job]]``-style dicts; ``client``: an existing
    ``distributed.Client`` (default: a LocalCluster on this machine, closed after).
    Returns one :class:`~hmc_usd.batching.JobResult` per job, in order.
    """
    from importlib import import_module

    return import_module(".batching", __name__).batch(jobs, client=client, **kwargs)


def __getattr__(name):
    # retarget and Result are hmc_usd.api's own (so help(hmc_usd.retarget) shows the real signature and
    # docstring), imported on first use: the api brings scipy (about 1 s), which `import hmc_usd` need not.
    if name in ("retarget", "Result", "method_options"):
        from . import api

        return getattr(api, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    # The lazy names too: dir(hmc_usd) and tab completion list retarget and Result before their first use.
    # Not os or annotations, which the package uses, not offers; its loaded subpackages, yes.
    from types import ModuleType

    own = {n for n, v in globals().items()
           if n.startswith("__") or (isinstance(v, ModuleType) and v.__name__.startswith(__name__ + "."))}
    return sorted(own | set(__all__))


__all__ = ["retarget", "batch", "Result", "method_options", "__version__"]
