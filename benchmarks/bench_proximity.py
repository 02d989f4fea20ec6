"""Closest points benchmark: ``geometry.proximity.closest_points`` on 20.6k queries × 27.2k triangles.

    python benchmarks/bench_proximity.py [--repeats 3] [--before COMMIT] [--write]

The mesh is a noisy torus of 13.6k vertices / 27.2k triangles (``bench_coarsen.torus``);
the queries are 20.6k points near its surface (vertices moved by N(0, 0.02) on a unit-size
torus), the size of a working-mesh lift.  ``--before COMMIT`` also times the
``closest_points`` of ``hmc_usd/geometry/proximity.py`` at that commit (read from git into a
temporary module: the k-d tree implementation before libigl) and compares the answers.
Medians of ``--repeats`` runs.  ``--write`` replaces the "## Closest points" section of
BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

from bench_coarsen import torus  # noqa: E402

from hmc_usd.geometry.proximity import closest_points  # noqa: E402


def problem(n_vertices: int = 13700, n_queries: int = 20600, seed: int = 0):
    v, f = torus(n_vertices, seed=seed)
    v, f = np.asarray(v, np.float64), np.asarray(f, np.int64)
    rng = np.random.default_rng(seed)
    q = v[rng.integers(len(v), size=n_queries)] + rng.normal(scale=0.02, size=(n_queries, 3))
    return v, f, q


def old_closest_points(commit: str):
    """``closest_points`` of ``hmc_usd/geometry/proximity.py`` at ``commit``, as a stand-alone module."""
    src = subprocess.run(["git", "-C", str(REPO), "show", f"{commit}:hmc_usd/geometry/proximity.py"],
                         check=True, capture_output=True, text=True).stdout
    src = src.replace("from ..errors import BadInputError", "from hmc_usd.errors import BadInputError")
    tmp = Path(tempfile.mkdtemp()) / "proximity_before.py"
    tmp.write_text(src)
    spec = importlib.util.spec_from_file_location("proximity_before", tmp)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.closest_points


def median_time(fn, repeats: int) -> tuple[float, tuple]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--before", metavar="COMMIT", help="also time closest_points as it was at COMMIT")
    ap.add_argument("--write", action="store_true", help="replace the '## Closest points' section of BENCHMARKS.md")
    args = ap.parse_args(argv)

    v, f, q = problem()
    rows = []
    t_new, new = median_time(lambda: closest_points(v, f, q), args.repeats)
    rows.append(("libigl AABB tree (`igl.point_mesh_squared_distance`) + exact barycentrics", t_new))
    notes = []
    if args.before:
        old_fn = old_closest_points(args.before)
        t_old, old = median_time(lambda: old_fn(v, f, q), args.repeats)
        rows.insert(0, (f"k-d tree over face centroids with a proof bound (commit {args.before})", t_old))
        diff = np.abs(new[3] - old[3]).max()
        other = int((new[0] != old[0]).sum())
        moved = np.abs(new[2] - old[2]).max()
        notes.append(f"Same answers: distances agree to {diff:.1e} (max over the queries); {other} of "
                     f"{len(q):,} queries get another face, each a tie (a shared edge or corner: the closest "
                     f"points agree to {moved:.1e}).  Speed-up {t_old / t_new:.0f}×.")
    head = (git_head() or "working tree")
    lines = [
        f"Measured {datetime.date.today().isoformat()} at commit {head} by `python benchmarks/bench_proximity.py"
        f"{' --before ' + args.before if args.before else ''} --repeats {args.repeats}` on "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs (shared, loaded): "
        f"{len(q):,} queries onto a {len(v):,}-vertex / {len(f):,}-triangle noisy torus; medians of "
        f"{args.repeats} runs.",
        "",
        "| closest_points | median |",
        "|---|---|",
    ] + [f"| {name} | {1e3 * t:,.0f} ms |" for name, t in rows] + ([""] + notes if notes else [])
    text = "\n".join(lines)
    print(text)
    if args.write:
        from hmc_usd.eval.report import replace_section

        replace_section(REPO / "BENCHMARKS.md", "Closest points", text)
    return 0


def git_head() -> str | None:
    r = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    return r.stdout.strip() or None


if __name__ == "__main__":
    sys.exit(main())
