"""Reductions whose result does not depend on torch's thread count.

torch splits a long reduction (a sum over vertices, the contraction of an
``einsum`` / matmul over them) between its intra-op threads, and each thread
count adds the partial sums in another order: results differ in the last bits
(4.8e-7 m on a real character between 1 and 16 threads), and the model amplifies
them.  :func:`fixed_order` runs the enclosed ops on one thread, so they add in
one order whatever ``torch.get_num_threads()`` is; the sums it guards are small
(vertices × parts × 3), so the cost is a few percent of a retarget
(BENCHMARKS.md "Thread-count determinism").
"""

from __future__ import annotations

import contextlib

import torch

#: Switch for the benchmark (benchmarks/bench_threads.py) only: False lets the guarded sums use every thread.
ENABLED = True


@contextlib.contextmanager
def fixed_order():
    """Run the enclosed torch ops single-threaded (a fixed summation order), then restore the thread count."""
    n = torch.get_num_threads()
    if n == 1 or not ENABLED:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)
