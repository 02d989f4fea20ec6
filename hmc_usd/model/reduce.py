"""Reductions whose result does not depend on torch's thread count.

torch splits a long reduction (a sum over vertices, the contraction of an
``einsum`` / matmul over them) between its intra-op threads, and each thread
count adds the partial sums in another order: results differ in the last bits
(6e-8 m on RiggedFigure -> CesiumMan between 1 and 2 threads; 4.8e-7 m reported
at higher counts), and the model carries them to the points.  :func:`fixed_order`
runs the enclosed ops on one thread, so they add in one order whatever
``torch.get_num_threads()`` is (BENCHMARKS.md "Thread-count determinism").  It
guards inference only (autograd off, as ``retarget`` runs the model): training
keeps every thread for these sums, its steps need no bit-reproducibility.

Dense matrix products are MKL's: on some CPUs its sgemm splits the work
differently at some thread counts (an AMD EPYC: 3 and 4 threads against 1 and 2).
``import hmc_usd`` sets ``MKL_CBWR=AUTO,STRICT`` (MKL's strict reproducibility
mode, unless the variable is set) before torch's first product, which makes
them thread-count independent too.
"""

from __future__ import annotations

import contextlib

import torch

#: Switch for the benchmark (benchmarks/bench_threads.py) only: False lets the guarded sums use every thread.
ENABLED = True


@contextlib.contextmanager
def single_thread():
    """Run the enclosed torch ops on one intra-op thread, then restore the thread count."""
    n = torch.get_num_threads()
    if n == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


@contextlib.contextmanager
def fixed_order():
    """Run the enclosed torch ops single-threaded (a fixed summation order), then restore the thread count.

    A no-op while autograd records (training).
    """
    if not ENABLED or torch.is_grad_enabled():
        yield
        return
    with single_thread():
        yield
