"""Preview rendering benchmark: :func:`hmc_usd.render.contact_sheet` of R rows × T frames × 2 views.

A synthetic 1.8 m body (a stretched UV sphere of about V vertices, bent a little
differently each frame), R rows of it at different scales, drawn front and side
into a PNG (and a GIF) at the default panel height (200 px); median of
``--repeat`` runs, wall clock and process CPU time (the machine is shared, so
CPU time is the steadier figure).  Also the rasteriser alone per panel.

Small by default (5k vertices, 2 frames, 1 run); ``--full`` is the size the
preview is specified for: 20k vertices × 6 frames × 2 views × 3 rows, 3 runs.
Prints a Markdown section; ``--write`` replaces (or appends) "## Preview
rendering" in BENCHMARKS.md.

Usage: ``python benchmarks/bench_render.py [--full] [--vertices V] [--frames T] [--rows R] [--repeat N] [--write]``
"""

from __future__ import annotations

import argparse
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
SECTION = "## Preview rendering"


def body(vertices: int, frames: int):
    """(T, V, 3) metres Y-up and (F, 3) faces of a bending, stretched sphere of about ``vertices`` vertices."""
    import trimesh

    n = max(8, int(round(np.sqrt(vertices / 2))))  # a UV sphere of count [n, n] has ~2n² vertices
    m = trimesh.creation.uv_sphere(radius=1.0, count=[n, n])
    v = np.asarray(m.vertices) * [0.22, 0.9, 0.14] + [0.0, 0.9, 0.0]
    out = []
    for t in range(frames):
        a = 0.4 * np.sin(2 * np.pi * t / max(frames, 1))
        bent = v.copy()
        bent[:, 0] += a * (bent[:, 1] / 1.8) ** 2
        bent[:, 2] += 0.3 * a * np.sin(3 * bent[:, 1])
        out.append(bent)
    return np.stack(out), np.asarray(m.faces, np.int64)


def _time(fn, repeat: int):
    wall, cpu = [], []
    for _ in range(repeat):
        w, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    return statistics.median(wall), statistics.median(cpu)


def run(vertices: int, frames: int, rows_n: int, repeat: int) -> dict:
    from hmc_usd import render

    fr, faces = body(vertices, frames)
    rows = [(f"row {k}", fr * (1.0 - 0.15 * k), faces) for k in range(rows_n)]
    win = render._windows([(t, f, fa) for t, f, fa in rows], "front")[0, 0]
    out = {"V": fr.shape[1], "F": len(faces), "T": frames, "R": rows_n, "repeat": repeat}
    with tempfile.TemporaryDirectory() as tmp:
        out["panel"] = _time(lambda: render.render_panel(fr[0], faces, "front", win, 200), repeat)
        out["png"] = _time(lambda: render.contact_sheet(rows, Path(tmp) / "s.png"), repeat)
        out["gif"] = _time(lambda: render.contact_sheet(rows, Path(tmp) / "s.gif"), repeat)
        out["png_size"] = (Path(tmp) / "s.png").stat().st_size
    return out


def section(r: dict) -> str:
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                                text=True).stdout.strip()
    except OSError:
        commit = "?"
    panels = r["R"] * r["T"] * 2
    lines = [
        SECTION,
        "",
        f"`benchmarks/bench_render.py{' --full' if r['V'] > 15000 else ''}` ({time.strftime('%Y-%m-%d')}, "
        f"commit {commit}): a synthetic body of {r['V']:,} vertices / {r['F']:,} triangles, {r['R']} rows × "
        f"{r['T']} frames × 2 views = {panels} panels of 200 px, supersampled 2×; median of {r['repeat']} runs "
        f"on {platform.machine()} ({os.cpu_count()} CPUs shared by several jobs, Python {platform.python_version()}).",
        "",
        "| step | wall s | CPU s |",
        "|---|---:|---:|",
        f"| one panel (rasterise + shade) | {r['panel'][0]:.3f} | {r['panel'][1]:.3f} |",
        f"| contact sheet PNG ({r['png_size'] / 1e3:.0f} kB) | {r['png'][0]:.2f} | {r['png'][1]:.2f} |",
        f"| animated GIF ({r['T']} pictures) | {r['gif'][0]:.2f} | {r['gif'][1]:.2f} |",
        "",
        "A numpy z-buffer rasteriser (`hmc_usd/render.py`), not matplotlib's PolyCollection: a "
        "40k-triangle collection alone costs about a second to build and draw. The sheet adds "
        "matplotlib's layout and text and Pillow's palette PNG/GIF encoding.",
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="20k vertices × 6 frames × 3 rows, 3 runs")
    ap.add_argument("--vertices", type=int, default=None)
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--rows", type=int, default=None)
    ap.add_argument("--repeat", type=int, default=None)
    ap.add_argument("--write", action="store_true", help="replace the section in BENCHMARKS.md")
    args = ap.parse_args(argv)
    full = (20000, 6, 3, 3) if args.full else (5000, 2, 3, 1)
    v, t, r, n = (x if x is not None else d for x, d in zip((args.vertices, args.frames, args.rows, args.repeat), full))
    text = section(run(v, t, r, n))
    print(text)
    if args.write:
        from hmc_usd.eval.report import replace_section

        replace_section(REPO / "BENCHMARKS.md", "Preview rendering", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
