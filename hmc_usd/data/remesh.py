"""Other tessellations of one character's surface, with the skin weights carried exactly.

Every function takes a :class:`~hmc_usd.data.characters.Character` and returns a new one
whose vertices lie on (or, for QEM, next to) the original surface and whose skin weights
are the **barycentric interpolation of the original weights at each vertex's nearest
surface point** (:func:`hmc_usd.data.derive.carry_weights`); its ground-truth motion is
that LBS (same joints, same transforms), so it is exact for the same rig.  Pieces are
carried the same way.  Units: metres.

* :func:`subdivide` — midpoint subdivision (every new vertex an edge midpoint: on the surface);
* :func:`decimate` — QEM (``fast-simplification``, per connected piece, no piece dropped);
* :func:`slide_project` — every vertex moved tangentially by a random offset (a fraction of
  its mean edge length) and projected back onto the original surface;
* :func:`facets` — flat-shaded facets as glTF exports them: every face its own three vertices;
* :func:`split_hard_edges` — vertices split along edges whose dihedral angle exceeds a threshold;
* :func:`remesh` — named recipes (:data:`RECIPES`): ``lowpoly`` (QEM to ≤ 1.5k vertices +
  slide), ``lowpoly_facets``, ``hard_edges``, ``slide``, ``dense`` (subdivided to ≥ 30k + slide).
"""

from __future__ import annotations

import numpy as np

from .characters import Character

RECIPES = ("lowpoly", "lowpoly_facets", "hard_edges", "slide", "dense")
LOWPOLY_VERTICES = 1200
DENSE_VERTICES = 30000


def midpoint_subdivide(vertices, faces, values=None):
    """One midpoint subdivision: every triangle → 4, new vertices at edge midpoints.

    Returns (vertices (V + E, 3), faces (4F, 3), values (V + E, ...) or None): ``values``
    (V, ...) per-vertex data interpolated the same way (edge means).
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e_sorted = np.sort(e, axis=1)
    uniq, inv = np.unique(e_sorted, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    mid = len(v) + inv.reshape(3, -1).T  # (F, 3): midpoint of edge (0,1), (1,2), (2,0)
    nv = np.concatenate([v, v[uniq].mean(1)])
    a, b, c = f.T
    m01, m12, m20 = mid.T
    nf = np.concatenate([np.stack([a, m01, m20], 1), np.stack([m01, b, m12], 1),
                         np.stack([m20, m12, c], 1), np.stack([m01, m12, m20], 1)])
    nvals = None
    if values is not None:
        vals = np.asarray(values)
        nvals = np.concatenate([vals, vals[uniq].mean(1)])
    return nv, nf, nvals


def _new(ch: Character, suffix: str, vertices, faces, hierarchy: bool, meta: dict, weights=None, piece=None):
    from .derive import carry_weights, derived

    if weights is None:
        weights, piece, _ = carry_weights(vertices, ch)
    return derived(ch, suffix, vertices, faces, weights, piece, ch.piece_names, meta=meta, hierarchy=hierarchy)


def subdivide(ch: Character, times: int = 1, suffix: str | None = None, hierarchy: bool = True) -> Character:
    """Midpoint-subdivide ``times`` times (V → ≈ 4ᵗ V); weights are edge means (= barycentric, exact)."""
    v, f = ch.vertices.astype(np.float64), ch.faces.astype(np.int64)
    vals = np.concatenate([ch.weights.astype(np.float64), ch.piece[:, None].astype(np.float64)], 1)
    for _ in range(int(times)):
        v, f, vals = midpoint_subdivide(v, f, vals)
    # an edge between two pieces does not exist (pieces share no faces), so piece ids stay integral
    return _new(ch, suffix or f"subdiv{times}", v, f, hierarchy, {"remesh": "subdivide", "times": int(times)},
                weights=vals[:, :-1], piece=np.rint(vals[:, -1]).astype(np.int16))


def decimate(ch: Character, target_vertices: int = LOWPOLY_VERTICES, suffix: str | None = None,
             hierarchy: bool = True) -> Character:
    """QEM-decimate to about ``target_vertices`` (each connected piece keeps ≥ 8 faces)."""
    from hmc_usd.geometry.coarsen import decimate as qem
    from hmc_usd.geometry.mesh import TriMesh

    if target_vertices < 4:
        raise ValueError(f"target_vertices must be ≥ 4, got {target_vertices}")
    mesh = TriMesh(ch.vertices.astype(np.float64), ch.faces.astype(np.int64))
    ratio = min(1.0, target_vertices / mesh.n_vertices)
    out = qem(mesh, ratio)
    # a few rounds when per-piece minimums leave it above the target
    for _ in range(3):
        if out.n_vertices <= target_vertices:
            break
        ratio *= 0.9 * target_vertices / out.n_vertices
        out = qem(mesh, ratio)
    return _new(ch, suffix or f"qem{out.n_vertices}", out.vertices, out.faces, hierarchy,
                {"remesh": "decimate", "vertices": int(out.n_vertices)})


def _vertex_normals(v, f):
    n = np.zeros_like(v)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def slide_project(ch: Character, rng: np.random.Generator, amount: float = 0.3, suffix: str | None = None,
                  hierarchy: bool = True) -> Character:
    """Move every vertex tangentially by a random offset of up to ``amount`` × its mean edge
    length and project it back onto the original surface (nearest point); same faces."""
    if not 0 <= amount <= 1:
        raise ValueError(f"amount must be in [0, 1], got {amount}")
    v, f = ch.vertices.astype(np.float64), ch.faces.astype(np.int64)
    n = _vertex_normals(v, f)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    length = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    mean_len = np.bincount(e.ravel(), np.repeat(length, 2), minlength=len(v)) / np.maximum(
        np.bincount(e.ravel(), minlength=len(v)), 1)
    r = rng.normal(size=v.shape)
    r -= (r * n).sum(1, keepdims=True) * n
    r /= np.maximum(np.linalg.norm(r, axis=1, keepdims=True), 1e-12)
    moved = v + r * (amount * mean_len * rng.random(len(v)))[:, None]
    from hmc_usd.geometry.proximity import closest_points

    _, _, proj, _ = closest_points(v, f, moved)
    return _new(ch, suffix or "slide", proj, f, hierarchy, {"remesh": "slide_project", "amount": float(amount)})


def facets(ch: Character, suffix: str | None = None, hierarchy: bool = True) -> Character:
    """Every face its own three vertices (flat-shaded glTF export): V = 3F, weights copied (exact)."""
    f = ch.faces.astype(np.int64)
    idx = f.reshape(-1)
    return _new(ch, suffix or "facets", ch.vertices.astype(np.float64)[idx], np.arange(len(idx)).reshape(-1, 3),
                hierarchy, {"remesh": "facets"}, weights=ch.weights.astype(np.float64)[idx], piece=ch.piece[idx])


def split_hard_edges(ch: Character, angle_deg: float = 35.0, suffix: str | None = None,
                     hierarchy: bool = True) -> Character:
    """Split vertices along edges whose faces meet at more than ``angle_deg`` (glTF hard-edge export).

    Corners of two faces sharing an edge with a smaller normal angle stay one vertex; each
    group of corners around a vertex connected that way becomes one output vertex.
    """
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    v, f = ch.vertices.astype(np.float64), ch.faces.astype(np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
    n_f = len(f)
    # corner id = face * 3 + k; half-edge (face, k) runs f[k] → f[k+1]
    he_a = f.reshape(-1)
    he_b = f[:, [1, 2, 0]].reshape(-1)
    key = np.minimum(he_a, he_b) * len(v) + np.maximum(he_a, he_b)
    order = np.argsort(key, kind="stable")
    ks = key[order]
    same = np.flatnonzero(ks[1:] == ks[:-1])
    h1, h2 = order[same], order[same + 1]
    f1, f2 = h1 // 3, h2 // 3
    smooth = (fn[f1] * fn[f2]).sum(1) > np.cos(np.radians(angle_deg))
    h1, h2 = h1[smooth], h2[smooth]
    # join the corners at both ends of the shared edge: corner of vertex a in f1 with that in f2
    rows, cols = [], []
    for ha, hb in ((h1, h2),):
        a1, b1 = he_a[ha], he_b[ha]
        for vert in (a1, b1):
            c1 = (ha // 3) * 3 + np.argmax(f[ha // 3] == vert[:, None], axis=1)
            c2 = (hb // 3) * 3 + np.argmax(f[hb // 3] == vert[:, None], axis=1)
            rows.append(c1)
            cols.append(c2)
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    g = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(3 * n_f, 3 * n_f))
    n_comp, label = connected_components(g, directed=False)
    corner_vertex = f.reshape(-1)
    src = np.zeros(n_comp, np.int64)
    src[label] = corner_vertex
    return _new(ch, suffix or "hard_edges", v[src], label.reshape(-1, 3), hierarchy,
                {"remesh": "split_hard_edges", "angle_deg": float(angle_deg)},
                weights=ch.weights.astype(np.float64)[src], piece=ch.piece[src])


def remesh(ch: Character, recipe: str, rng: np.random.Generator, hierarchy: bool = True) -> Character:
    """A named re-tessellation (:data:`RECIPES`) of ``ch``'s surface (see the module docstring)."""
    if recipe == "lowpoly":
        low = decimate(ch, int(rng.integers(600, LOWPOLY_VERTICES + 1)), hierarchy=False)
        out = slide_project(low, rng, 0.25, hierarchy=False)
        out = _carry_from(ch, out, "lowpoly", hierarchy, keep_positions=True)
    elif recipe == "lowpoly_facets":
        out = facets(decimate(ch, int(rng.integers(300, 700)), hierarchy=False), hierarchy=False)
        out = _carry_from(ch, out, "lowpoly_facets", hierarchy, keep_positions=True)
    elif recipe == "hard_edges":
        out = split_hard_edges(decimate(ch, int(rng.integers(900, 1500)), hierarchy=False),
                               float(rng.uniform(25, 45)), hierarchy=False)
        out = _carry_from(ch, out, "hard_edges", hierarchy, keep_positions=True)
    elif recipe == "slide":
        out = slide_project(ch, rng, float(rng.uniform(0.2, 0.45)), suffix="slide", hierarchy=hierarchy)
    elif recipe == "dense":
        times = int(np.ceil(np.log(DENSE_VERTICES / len(ch.vertices)) / np.log(4.0) - 1e-9))
        sub = subdivide(ch, max(times, 1), hierarchy=False)
        while len(sub.vertices) < DENSE_VERTICES:
            sub = subdivide(sub, 1, hierarchy=False)
        out = slide_project(sub, rng, 0.3, hierarchy=False)
        out = _carry_from(ch, out, "dense", hierarchy, keep_positions=True)
    else:
        raise ValueError(f"unknown remesh recipe {recipe!r}; known: {', '.join(RECIPES)}")
    return out


def _carry_from(ch: Character, out: Character, suffix: str, hierarchy: bool, keep_positions: bool) -> Character:
    """``out``'s mesh with weights and pieces carried from ``ch``'s (original) surface, named ``ch.name+suffix``."""
    from .derive import carry_weights, derived

    w, piece, _ = carry_weights(out.vertices, ch)
    meta = {"remesh": suffix, "steps": [d.get("name") for d in out.meta.get("derived", [])[len(ch.meta.get("derived", [])):]]}
    return derived(ch, suffix, out.vertices, out.faces, w, piece, ch.piece_names, meta=meta, hierarchy=hierarchy)
