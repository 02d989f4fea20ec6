"""Coarsening benchmark: full mesh → working mesh (+ lift map) → 2 hierarchy levels (+ A, A_inv, graphs).

Meshes: a noisy torus with exactly N vertices (a √N × √N grid), and a
multi-piece variant (torus + 40 small spheres, 5 % of the vertices).

    python benchmarks/bench_coarsen.py [--sizes 10000 100000 1000000] [--repeats 3] [--write]

``--write`` replaces (or appends) the "## Coarsening" section of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np

from hmc_usd.geometry.coarsen import build_hierarchy, working_mesh
from hmc_usd.geometry.mesh import TriMesh

REPO = Path(__file__).resolve().parents[1]

#: Analysis written under the table (update it when the figures change).
NOTE = ("Goals **not met** under this load (load average 3.5–4.8 on the 2 cores: two training jobs and another benchmark running): 1M 10.4 s (torus) / 13.5 s (multi-piece), medians of 3 — one earlier profiled 1M torus run took 8.96 s, so ≤ 10 s is within reach on a quieter machine but not shown; 100k 1.4–1.6 s (goal 1 s). Before/after, measured 2026-12-13 at commit 2719cd7 under the same load (medians; before = commit ad93d46, 1M before is 1 run): 10k 0.87 → 0.55 s (torus) / 0.80 → 0.64 s (multi-piece); 100k 3.64 → 1.44 s / 3.71 → 1.58 s; 1M 25.98 → 10.41 s / 27.56 → 13.49 s. Lift errors are identical before and after: the maps are still exact closest-face maps. What changed: `closest_points` first tries a precomputed list of the 32 nearest faces per radius class of each query's nearest mesh vertex (its 1-ring, then only listed faces the triangle inequality cannot rule out) and accepts it when the bound on unlisted faces proves it (99.9 % of queries on the torus, 94 % on multi-piece; the rest take the k-d tree search); a point–triangle kernel from the edge Gram matrix (one gather of 17 per-face constants, ~50 flops; not benchmarked alone) for that path; k-d tree threads only for big queries (thread start-up cost 0.1–0.2 s per hierarchy); duplicate vertices/faces grouped by a 64-bit hash sort (exact lexsort fallback on a collision). Where 1M time goes now (one profiled run, loaded): fast-simplification QEM to 5k 2.8–3.2 s (its own C++; untouched), `clean` of the 1M input 2.1–2.5 s, seeded lift map 2.9–3.0 s (kernel 1.4 s, gathers 0.5 s, nearest-vertex k-d query 0.4 s); the hierarchy on the 5k working mesh ≈ 0.3–0.4 s at every size. The seeded path is used only when Q ≥ 4 V (what was tried and dropped: docs/experiments.md). Lift error = distance from each original vertex to the working surface (max on multi-piece = small accessories decimated to 5 % too).")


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
    from hmc_usd.eval.report import replace_section

    replace_section(path, "Coarsening", text)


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
