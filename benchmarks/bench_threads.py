"""Thread-count determinism: hmc results at 1, 2 and 4 torch threads, and what the fixed-order sums cost.

The sums over vertices in the model (part centroids, pooled part codes, Kabsch
covariances, joint points) run single-threaded under
:func:`hmc_usd.model.reduce.fixed_order`, so the result does not depend on
``torch.set_num_threads``.  This script retargets one case with the guard on and
off (``hmc_usd.model.reduce.ENABLED``) at each thread count and reports the
largest point difference from the 1-thread result and the median seconds of
``--repeat`` runs of the method (reading excluded).

Default case: a synthetic 3,000-vertex skinned source onto a 2,400-vertex target,
16 frames (``--real``: RiggedFigure onto CesiumMan_target from ../shared/data, 24 frames).
Prints the table and replaces the "## Thread-count determinism" section of
BENCHMARKS.md (``--dry-run``: print only).

Usage: ``python benchmarks/bench_threads.py [--real] [--repeat 3] [--dry-run]``
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import hmc_usd  # noqa: F401  (registers the schema before any stage is opened)

REPO = Path(__file__).resolve().parents[1]
SECTION = "## Thread-count determinism"


def load_case(real: bool):
    from hmc_usd.usd.read_source import read_source
    from hmc_usd.usd.read_target import read_target
    from hmc_usd.usd.stage import open_stage

    if real:
        data = REPO.parent / "shared" / "data" / "real"
        src = read_source(open_stage(data / "RiggedFigure.usda"), frames="1:24")
        tgt = read_target(open_stage(data / "CesiumMan_target.usda"), "/World")
        return "RiggedFigure -> CesiumMan_target", src, tgt
    sys.path.insert(0, str(REPO / "tests"))
    from usd_fixtures import make_skinned_stage, make_target_stage

    d = Path(tempfile.mkdtemp())
    src = read_source(open_stage(make_skinned_stage(d / "s.usda", n_sides=60, n_rings=50, n_frames=16)))
    t_stage = open_stage(make_target_stage(d / "t.usda", "prism"))
    tgt = read_target(t_stage, "/World/Target")
    return "synthetic", src, tgt


def run(real: bool, repeat: int):
    import torch

    from hmc_usd.methods import get_method
    from hmc_usd.model import reduce

    label, src, tgt = load_case(real)
    method = get_method("hmc")
    rows, ref = [], None
    threads0 = torch.get_num_threads()
    try:
        for guard in (True, False):
            reduce.ENABLED = guard
            for n in (1, 2, 4):
                torch.set_num_threads(n)
                secs = []
                for _ in range(repeat):
                    t0 = time.perf_counter()
                    out = method.retarget(src.rest_vertices, src.faces, src.frames, tgt.rest_vertices, tgt.faces)
                    pts = out.frame_points(0, len(src.times))
                    secs.append(time.perf_counter() - t0)
                if ref is None:
                    ref = pts
                rows.append((guard, n, float(np.abs(pts - ref).max()), statistics.median(secs)))
    finally:
        reduce.ENABLED = True
        torch.set_num_threads(threads0)
    meta = {"case": label, "V_src": len(src.rest_vertices), "V_tgt": len(tgt.rest_vertices),
            "T": len(src.times), "repeat": repeat}
    return rows, meta


def section(rows, meta) -> str:
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                            text=True).stdout.strip()
    lines = [
        SECTION,
        "",
        f"`benchmarks/bench_threads.py` ({datetime.date.today()}, commit {commit}): hmc on {meta['case']} "
        f"({meta['V_src']:,} source / {meta['V_tgt']:,} target vertices, {meta['T']} frames), median of "
        f"{meta['repeat']} runs of the method on {platform.machine()} ({os.cpu_count()} CPUs shared).",
        "",
        "| fixed-order sums | torch threads | max point difference from the guarded 1-thread run (m) | seconds |",
        "|---|---:|---:|---:|",
    ]
    for guard, n, diff, secs in rows:
        lines.append(f"| {'on' if guard else 'off'} | {n} | {diff:.3g} | {secs:.2f} |")
    lines += [
        "",
        "The differences without the guard come from torch splitting sums over vertices between its "
        "threads (each thread count adds the partial sums in another order); with it those sums run on "
        "one thread and the points are bit-identical for any thread count. Every difference is against "
        "the guarded 1-thread run. The two 1-thread rows run the same code (the guard does nothing at "
        "one thread): their spread is this machine's run-to-run noise, which bounds what the table can "
        "say about the guard's cost.",
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--real", action="store_true", help="RiggedFigure -> CesiumMan_target (../shared/data)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--dry-run", action="store_true", help="print only; leave BENCHMARKS.md alone")
    args = ap.parse_args(argv)
    rows, meta = run(args.real, args.repeat)
    text = section(rows, meta)
    print(text)
    if not args.dry_run:
        from hmc_usd.eval.report import replace_section

        replace_section(REPO / "BENCHMARKS.md", SECTION[3:], text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
