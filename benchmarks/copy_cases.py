"""Copy cases: a real source retargeted onto (nearly) its own surface, hmc against nn-transfer.

    PYTHONPATH=. python benchmarks/copy_cases.py [--real ../shared/data/real] [--names CesiumMan,RiggedFigure]

Where the target is the source's own surface, copying the source's motion is exactly right;
issue 28 item 4 asks that ``hmc`` never lose to ``nn-transfer`` there.  Per character S of the
real set (``<S>.usda``):

* ``copy``: S → its own unrigged copy (its rest mesh, as ``<S>_target.usda`` holds it); GT = S's frames;
* ``slide``: S → its surface re-tessellated: every vertex moved tangentially by up to 0.3 of its
  mean edge length and projected back onto the surface (same faces, no vertex kept);
* ``subdivide``: one midpoint subdivision (original vertices kept, one edge midpoint per edge);
* ``lowpoly``: QEM-decimated to a third of the vertices, every vertex projected onto the surface.

GT of a re-tessellation = the posed source surface at each vertex's point on the rest surface
(barycentric interpolation of the posed corners of its face).  PMD ×10⁻² of the target's height,
over every frame of the clip (``--frames`` to subsample).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def _on_surface(v, f, points):
    from hmc_usd.geometry.proximity import closest_points

    face, bary, proj, _ = closest_points(v, f, points)
    return face, bary, proj


def variants(rest, faces, rng):
    """{name: (vertices, faces, face_index, barycentric)}: the re-tessellations, each vertex on the rest surface."""
    import fast_simplification

    from hmc_usd.data.remesh import midpoint_subdivide

    v, f = np.asarray(rest, np.float64), np.asarray(faces, np.int64)
    out = {}
    # slide: tangential moves projected back (hmc_usd.data.remesh.slide_project's recipe)
    # one random move per position: a seam's split vertices (UVs, normals) move together, as a
    # re-tessellation keeps them welded
    _, weld = np.unique(np.round(v, 7), axis=0, return_inverse=True)
    weld = weld.reshape(-1)
    n = np.zeros((weld.max() + 1, 3))
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    for k in range(3):
        np.add.at(n, weld[f[:, k]], fn)
    n = n[weld] / np.maximum(np.linalg.norm(n[weld], axis=1, keepdims=True), 1e-12)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    length = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    mean_len = np.bincount(e.ravel(), np.repeat(length, 2), minlength=len(v)) / np.maximum(
        np.bincount(e.ravel(), minlength=len(v)), 1)
    r = rng.normal(size=(weld.max() + 1, 3))[weld]
    r -= (r * n).sum(1, keepdims=True) * n
    r /= np.maximum(np.linalg.norm(r, axis=1, keepdims=True), 1e-12)
    moved = v + r * (0.3 * mean_len * (0.5 + 0.5 * rng.random(weld.max() + 1)[weld]))[:, None]
    face, bary, proj = _on_surface(v, f, moved)
    out["slide"] = (proj, f, face, bary)
    sv, sf, _ = midpoint_subdivide(v, f)
    face, bary, proj = _on_surface(v, f, sv)
    out["subdivide"] = (proj, sf, face, bary)
    dv, df = fast_simplification.simplify(v.astype(np.float32), f.astype(np.int32), target_reduction=2 / 3)
    face, bary, proj = _on_surface(v, f, np.asarray(dv, np.float64))
    out["lowpoly"] = (proj, np.asarray(df, np.int64), face, bary)
    return out


def pmd(pred, gt, height):
    return float(np.linalg.norm(np.asarray(pred) - gt, axis=-1).mean() / height * 100.0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--real", default="../shared/data/real")
    ap.add_argument("--names", default="CesiumMan,RiggedFigure")
    ap.add_argument("--frames", default=None, help="USD frame spec, e.g. 1:60x3 (default: the clip)")
    ap.add_argument("--methods", default="hmc,nn-transfer", help="comma-separated NAME or NAME:key=value:...")
    args = ap.parse_args(argv)

    import hmc_usd  # noqa: F401
    from hmc_usd.methods import get_method
    from hmc_usd.usd.read_source import read_source
    from hmc_usd.usd.stage import open_stage

    def make(spec):  # NAME or NAME:key=value:... (hmc:copy=false: the model's own path)
        name, *opts = spec.split(":")
        return get_method(name, **dict(o.split("=", 1) for o in opts))

    methods = {spec: make(spec) for spec in args.methods.split(",")}
    rows = []
    for name in args.names.split(","):
        src_path = Path(args.real) / f"{name}.usda"
        if not src_path.is_file():
            print(f"{name}: not found, skipped")
            continue
        src = read_source(open_stage(str(src_path)), frames=args.frames)
        # the unrigged copy: the source's own rest mesh (``<S>_target.usda`` holds the same meshes;
        # its vertex order may differ by mesh, so the source's is used as is)
        cases = {"copy": (src.rest_vertices, src.faces, src.frames)}
        for kind, (v, f, face, bary) in variants(src.rest_vertices, src.faces, np.random.default_rng(0)).items():
            corners = src.faces[face]  # (V, 3)
            gt = np.einsum("vk,tvkd->tvd", bary, src.frames[:, corners])
            cases[kind] = (v, f, gt)
        for kind, (v, f, gt) in cases.items():
            height = float(np.ptp(v[:, 1]))
            row = {"case": f"{name} → {kind}", "vertices": len(v)}
            for mname, m in methods.items():
                t0 = time.perf_counter()
                out = m.retarget(src.rest_vertices, src.faces, src.frames, v, f)
                row[mname] = pmd(out.points, gt, height)
                row[f"{mname} s"] = time.perf_counter() - t0
            rows.append(row)
            print("  ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()), flush=True)
    names = list(methods)
    print()
    print("| case | vertices | " + " | ".join(names) + " |")
    print("|---|---|" + "---|" * len(names))
    for r in rows:
        print(f"| {r['case']} | {r['vertices']} | " + " | ".join(f"{r[n]:.3f}" for n in names) + " |")


if __name__ == "__main__":
    main()
