"""Training-data loader throughput (paired samples/s at working resolution).

    python benchmarks/bench_loader.py [--update-benchmarks]

Needs the cache (`hmc-usd data build`).  Writes/replaces the "## Data loader"
section of BENCHMARKS.md with --update-benchmarks.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

from hmc_usd.training.dataset import RetargetSamples

REPO = Path(__file__).resolve().parents[1]


def rate(ds, n: int, **kw) -> float:
    it = ds.batches(8, **kw)
    next(it)  # warm up
    t = time.perf_counter()
    done = 0
    while done < n:
        done += len(next(it))
    return done / (time.perf_counter() - t)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=400)
    ap.add_argument("--update-benchmarks", action="store_true")
    args = ap.parse_args()
    rows = []
    t0 = time.perf_counter()
    ds = RetargetSamples("train", kinds=("paired",), seed=0, skip_missing=True)
    init_s = time.perf_counter() - t0
    verts = [len(ds.bank[n].vertices) for n in ds.names]
    for threads in (1, 2):
        torch.set_num_threads(threads)
        for p in (1, 8):
            ds.poses_per_sample = p
            r = rate(ds, args.samples if p == 1 else args.samples // 4)
            rows.append((threads, p, r, r * p))
    ds.poses_per_sample = 1
    t = time.perf_counter()
    for n in ds.names[:10]:
        ds.bank._graph_levels.pop(n, None)
        ds.bank._levels.pop(n, None)
        ds.bank.graph_levels(n)
    gl_ms = (time.perf_counter() - t) / 10 * 1e3
    lines = [
        "## Data loader",
        "",
        f"`python benchmarks/bench_loader.py` — `RetargetSamples('train', kinds=('paired',))`, {len(ds.names)} train "
        f"characters ({min(verts)}–{max(verts)} working vertices), {len(ds.poses.bank)} train-clip frames; "
        f"each sample poses source and target by torch LBS (31 joints) in their normalised spaces. "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs (shared), torch {torch.__version__}.",
        "",
        "| torch threads | poses per sample | samples/s | posed pairs/s |",
        "|---:|---:|---:|---:|",
    ]
    lines += [f"| {a} | {b} | {c:.0f} | {d:.0f} |" for a, b, c, d in rows]
    lines += [
        "",
        f"Start-up (load {len(ds.names)} character npz + pose bank + joint limits): {init_s:.1f} s. "
        f"First `bank.graph_levels(name)` (torch GraphLevel tensors of both levels): {gl_ms:.0f} ms per character, "
        "then cached. Target: ≥ 50 paired samples/s on 2 cores.",
        "",
    ]
    text = "\n".join(lines)
    print(text)
    if args.update_benchmarks:
        from hmc_usd.eval.report import replace_section

        replace_section(REPO / "BENCHMARKS.md", "Data loader", text)


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
