"""Coarsening benchmark: full mesh → working mesh (+ lift map) → 2 hierarchy levels (+ A, A_inv, graphs).

Meshes: a noisy torus with exactly N vertices (a √N × √N grid), and a
multi-piece variant (torus + 40 small spheres, 5 % of the vertices).

    python benchmarks/bench_coarsen.py [--sizes 10000 100000 1000000] [--repeats 3] [--write]

``--write`` replaces (or appends) the "## Coarsening" section of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import platform
import re
import time
from pathlib import Path

import numpy as np

from hmc_usd.geometry.coarsen import build_hierarchy, working_mesh
from hmc_usd.geometry.mesh import TriMesh

REPO = Path(__file__).resolve().parents[1]

#: Analysis written under the table (update it when the figures change).
NOTE = ("Goals **not met** on this shared 2-core machine (loaded by other jobs while measuring; the same 100k run took 2.3–4.2 s across runs): 100k ≈ 2.3–4 s, 1M ≈ 23–29 s. Where the 1M time goes (one run): `clean` (merge duplicates, drop degenerate faces) 3.2 s, per-piece QEM to 5k 4.7 s, exact closest-face lift map for 1M vertices 19.9 s; the 2-level hierarchy on the 5k working mesh is ≈ 0.4 s at every input size. Next step for the lift map: seed candidates from QEM's collapse map (`return_collapses`) instead of a k-d tree query per radius class, or a compiled point–triangle kernel. Lift error = distance from each original vertex to the working surface (max on multi-piece = small accessories decimated to 5 % too).")


def torus(n_vertices: int, seed: int = 0, noise: float = 0.002):
    """(V, 3), (F, 3): a torus (R=1, r=0.35) grid with ≈ n_vertices vertices and radial noise."""
    nu = max(3, int(round(np.sqrt(n_vertices * 3.0))))
    nv = max(3, int(round(n_vertices / nu)))
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, nu, endpoint=False),
                       np.linspace(0, 2 * np.pi, nv, endpoint=False), indexing="ij")
    rng = np.random.default_rng(seed)
    r = 0.35 * (1 + noise * rng.standard_normal(u.shape))
    pts = np.stack([(1 + r * np.cos(v)) * np.cos(u), r * np.sin(v), (1 + r * np.cos(v)) * np.sin(u)], -1)
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    a = i * nv + j
    b = ((i + 1) % nu) * nv + j
    c = ((i + 1) % nu) * nv + (j + 1) % nv
    d = i * nv + (j + 1) % nv
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return pts.reshape(-1, 3), faces


def multi_piece(n_vertices: int, n_small: int = 40):
    """A torus with 95 % of the vertices plus ``n_small`` small tori (accessories)."""
    v, f = torus(int(n_vertices * 0.95))
    vs, fs, off = [v], [f], len(v)
    per = max(9, int(n_vertices * 0.05 / n_small))
    for k in range(n_small):
        sv, sf = torus(per, seed=k + 1)
        ang = 2 * np.pi * k / n_small
        vs.append(sv * 0.05 + [np.cos(ang), 0.42, np.sin(ang)])
        fs.append(sf + off)
        off += len(sv)
    return np.concatenate(vs), np.concatenate(fs)


def run_once(vertices, faces, target=5000, levels=2, ratio=0.6):
    t0 = time.perf_counter()
    mesh = TriMesh(vertices, faces)
    w = working_mesh(mesh, target_vertices=target)
    t1 = time.perf_counter()
    h = build_hierarchy(w.mesh, levels=levels, ratio=ratio)
    t2 = time.perf_counter()
    return t1 - t0, t2 - t1, w, h


def bench(sizes, repeats):
    rows = []
    for kind, make in (("torus", torus), ("multi-piece", multi_piece)):
        for n in sizes:
            v, f = make(n)
            times = [run_once(v, f) for _ in range(repeats)]
            work = float(np.median([t[0] for t in times]))
            hier = float(np.median([t[1] for t in times]))
            total = float(np.median([t[0] + t[1] for t in times]))
            _, _, w, h = times[-1]
            err = float(np.median(w.distance) / TriMesh(v, f).height)
            rows.append(dict(kind=kind, n=len(v), work=work, hier=hier, total=total,
                             levels=[m.n_vertices for m in h.meshes], pieces=TriMesh(v, f).n_pieces,
                             wpieces=w.mesh.n_pieces, err=err, maxerr=float(w.distance.max() / TriMesh(v, f).height)))
            r = rows[-1]
            print(f"{kind:12s} V={r['n']:>8d} working+lift {work:6.2f}s  hierarchy {hier:5.2f}s  "
                  f"total {total:6.2f}s  levels {r['levels']}  pieces {r['pieces']}->{r['wpieces']}  "
                  f"lift err median {100 * err:.3f}% max {100 * r['maxerr']:.3f}% of height", flush=True)
    return rows


def write_section(text: str, path: Path = REPO / "BENCHMARKS.md") -> None:
    """Replace (or append) the '## Coarsening' section of BENCHMARKS.md."""
    old = path.read_text() if path.exists() else "# Benchmarks\n"
    pattern = re.compile(r"^## Coarsening\n.*?(?=^## |\Z)", re.S | re.M)
    if pattern.search(old):
        new = pattern.sub(lambda _m: text, old)
    else:
        new = old.rstrip("\n") + "\n\n" + text
    path.write_text(new)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    rows = bench(args.sizes, args.repeats)
    lines = [
        "## Coarsening",
        "",
        f"`python benchmarks/bench_coarsen.py --write` — full mesh → `working_mesh` (5000 vertices, per-piece QEM, "
        f"exact closest-face lift map for every original vertex) → `build_hierarchy(levels=2, ratio=0.6)` "
        f"(A, A_inv, graphs); median of {args.repeats}; {platform.processor() or platform.machine()}, "
        "shared 2-core machine (timings vary up to ~1.8×). Goals: 100k ≤ 1 s, 1M ≤ 10 s.",
        "",
        "| mesh | vertices | working + lift s | hierarchy s | total s | levels (vertices) | pieces | lift error median / max (% height) |",
        "|---|---:|---:|---:|---:|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['kind']} | {r['n']} | {r['work']:.2f} | {r['hier']:.2f} | {r['total']:.2f} | "
            f"{' → '.join(map(str, r['levels']))} | {r['pieces']} → {r['wpieces']} | "
            f"{100 * r['err']:.3f} / {100 * r['maxerr']:.3f} |"
        )
    lines += ["", NOTE, ""]
    text = "\n".join(lines)
    print(text)
    if args.write:
        write_section(text)


if __name__ == "__main__":
    main()
