"""Triangle meshes: an immutable vertex/face pair with cached derived quantities and clean-up.

:class:`TriMesh` is the form every geometry routine passes around.  Derived
data (normals, areas, edges, connected pieces, bounds) is computed on first
use and cached on the instance; the arrays are read-only so the cache can
never go stale.

Units are whatever the vertices are in (the canonical frame is metres);
:meth:`TriMesh.normalized` rescales to unit height (the paper's convention)
and returns the :class:`~hmc_usd.geometry.normalize.Normalization` to undo it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from .normalize import Normalization

__all__ = ["TriMesh", "CleanResult"]


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class TriMesh:
    """A triangle mesh.

    Attributes
    ----------
    vertices : (V, 3) float64
        Positions (read-only copy of the input).
    faces : (F, 3) int64
        Triangles as vertex indices in ``[0, V)`` (read-only).  The winding
        defines the normal direction (right-handed: counter-clockwise seen
        from the side the normal points to).

    Raises
    ------
    ValueError
        Wrong shapes, non-integer or out-of-range faces, or non-finite vertices.
    """

    vertices: np.ndarray
    faces: np.ndarray

    def __post_init__(self):
        v = np.array(self.vertices, dtype=np.float64, copy=True)
        f = np.asarray(self.faces)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"vertices must have shape (V, 3), got {v.shape}")
        if f.size == 0:
            f = np.zeros((0, 3), dtype=np.int64)
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"faces must have shape (F, 3) (triangles), got {f.shape}")
        if not np.issubdtype(f.dtype, np.integer):
            if not np.all(np.isfinite(f)) or not np.all(f == np.round(f)):
                raise ValueError("faces must hold integer vertex indices")
        f = np.array(f, dtype=np.int64, copy=True)
        if len(f) and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(
                f"faces index vertices outside [0, {len(v)}): min {f.min()}, max {f.max()}"
            )
        if not np.all(np.isfinite(v)):
            raise ValueError("vertices contain NaN or inf")
        object.__setattr__(self, "vertices", _readonly(v))
        object.__setattr__(self, "faces", _readonly(f))

    def __repr__(self) -> str:
        return f"TriMesh(V={self.n_vertices}, F={self.n_faces}, pieces={self.n_pieces})"

    # ------------------------------------------------------------------ sizes
    @property
    def n_vertices(self) -> int:
        """V."""
        return len(self.vertices)

    @property
    def n_faces(self) -> int:
        """F."""
        return len(self.faces)

    # --------------------------------------------------------- face quantities
    @cached_property
    def triangles(self) -> np.ndarray:
        """(F, 3, 3) float64: corner positions of each face."""
        return _readonly(self.vertices[self.faces])

    @cached_property
    def face_cross(self) -> np.ndarray:
        """(F, 3) float64: ``(b - a) × (c - a)``, length = twice the face area."""
        t = self.triangles
        return _readonly(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]))

    @cached_property
    def face_areas(self) -> np.ndarray:
        """(F,) float64: triangle areas (units²); 0 for degenerate faces."""
        return _readonly(0.5 * np.linalg.norm(self.face_cross, axis=1))

    @cached_property
    def face_normals(self) -> np.ndarray:
        """(F, 3) float64: unit normals from the winding; zero vectors for zero-area faces."""
        c = self.face_cross
        n = np.linalg.norm(c, axis=1, keepdims=True)
        return _readonly(np.divide(c, n, out=np.zeros_like(c), where=n > 0))

    @cached_property
    def vertex_normals(self) -> np.ndarray:
        """(V, 3) float64: area-weighted mean of incident face normals, unit length.

        Unreferenced vertices, and vertices whose incident normals cancel
        (e.g. inconsistent winding, see :meth:`oriented`), get ``(0, 0, 0)``.
        """
        c = self.face_cross  # |c| = twice the area, so summing c weights by area
        acc = np.zeros((self.n_vertices, 3))
        for j in range(3):
            for k in range(3):
                # bincount is much faster than np.add.at on large meshes.
                acc[:, k] += np.bincount(self.faces[:, j], weights=c[:, k], minlength=self.n_vertices)
        n = np.linalg.norm(acc, axis=1, keepdims=True)
        tiny = 1e-300
        return _readonly(np.divide(acc, n, out=np.zeros_like(acc), where=n > tiny))

    # ----------------------------------------------------------- connectivity
    @cached_property
    def edges(self) -> np.ndarray:
        """(E, 2) int64: unique undirected edges ``(i, j)`` with ``i < j``, sorted lexicographically.

        Edges of degenerate faces with a repeated index (``i == j``) are left out.
        """
        f = self.faces
        a = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
        b = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
        # minimum/maximum, not np.sort(axis=1): sorting rows of 2 is ~10x slower.
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        keep = lo != hi
        key = _unique_int(lo[keep] * np.int64(self.n_vertices) + hi[keep])
        return _readonly(np.stack([key // self.n_vertices, key % self.n_vertices], axis=1))

    @cached_property
    def adjacency(self) -> sp.csr_matrix:
        """(V, V) CSR, symmetric 0/1 matrix of :attr:`edges` (no self loops)."""
        e = self.edges
        n = self.n_vertices
        data = np.ones(2 * len(e))
        a = sp.csr_matrix(
            (data, (np.concatenate([e[:, 0], e[:, 1]]), np.concatenate([e[:, 1], e[:, 0]]))),
            shape=(n, n),
        )
        a.sort_indices()
        return a

    @cached_property
    def pieces(self) -> np.ndarray:
        """(V,) int64: connected-component label per vertex (edge-connected).

        Labels are ``0 .. n_pieces-1`` in order of each piece's lowest vertex
        index; an unreferenced vertex is a piece of its own.
        """
        f = self.faces
        n = self.n_vertices
        # Face edges (0-1, 1-2) already connect each triangle; duplicates are harmless here.
        g = sp.csr_matrix(
            (np.ones(2 * len(f), dtype=np.int8), (np.r_[f[:, 0], f[:, 1]], np.r_[f[:, 1], f[:, 2]])),
            shape=(n, n),
        )
        _, labels = connected_components(g, directed=False)
        # Relabel by first occurrence so labels are deterministic and ordered.
        labels = labels.astype(np.int64)
        first = np.full(labels.max() + 1 if n else 0, n, dtype=np.int64)
        np.minimum.at(first, labels, np.arange(n))
        order = np.argsort(first, kind="stable")
        remap = np.empty_like(order)
        remap[order] = np.arange(len(order))
        return _readonly(remap[labels])

    @property
    def n_pieces(self) -> int:
        """Number of connected pieces (including isolated vertices)."""
        return int(self.pieces.max()) + 1 if self.n_vertices else 0

    @cached_property
    def face_pieces(self) -> np.ndarray:
        """(F,) int64: piece label of each face."""
        return _readonly(self.pieces[self.faces[:, 0]])

    # -------------------------------------------------------------- extents
    @cached_property
    def bounds(self) -> np.ndarray:
        """(2, 3) float64: ``[min, max]`` corners of the axis-aligned bounding box."""
        if self.n_vertices == 0:
            raise ValueError("mesh has no vertices; bounds are undefined")
        return _readonly(np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)]))

    @property
    def height(self) -> float:
        """Y extent (the character's height, input units); the largest extent if flat in Y."""
        return float(Normalization.fit(self.vertices).scale)

    def normalized(self) -> tuple["TriMesh", Normalization]:
        """The mesh moved to its bounding-box centre and scaled to unit height, plus the inverse map."""
        norm = Normalization.fit(self.vertices)
        return TriMesh(norm.apply(self.vertices), self.faces), norm

    # --------------------------------------------------------------- clean-up
    def clean(self, merge_duplicates: bool = True) -> "CleanResult":
        """Remove what breaks decimation and graphs, keeping a map back to every original vertex.

        Steps, in order: merge vertices with bit-identical positions (UV /
        normal seams split them in USD; merging reconnects the surface),
        drop faces with a repeated vertex, zero area, or the same vertex set
        as an earlier face, then drop vertices no face references.

        Parameters
        ----------
        merge_duplicates : bool
            Merge exactly coincident vertices (default True).

        Returns
        -------
        CleanResult
            ``mesh`` (the cleaned TriMesh), ``vertex_map`` ``(V,)`` int64 from
            each original vertex to its cleaned vertex, ``-1`` for vertices
            that were removed as unreferenced (locate those by position, e.g.
            with :func:`~hmc_usd.geometry.proximity.closest_points`), and
            ``face_map`` ``(F',)`` int64, the original face of each kept face.
        """
        v, f = self.vertices, self.faces
        nv = len(v)
        if merge_duplicates and nv:
            # + 0.0 turns -0.0 into 0.0 so they compare equal.
            rep = _duplicate_representative(v + 0.0)  # + 0.0: -0.0 equals 0.0
            f = rep[f]
        # Faces: repeated index, zero area, duplicates (same vertex set, any order or winding).
        keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
        t = v[f]
        cross = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        area2 = np.linalg.norm(cross, axis=1)
        # Zero area relative to the face's own size (scale-free test).
        edge2 = ((t[:, [1, 2, 0]] - t) ** 2).sum(axis=2).max(axis=1)
        keep &= area2 > 1e-12 * edge2
        idx = np.flatnonzero(keep)
        if len(idx):
            g = f[idx]
            lo = g.min(axis=1)
            hi = g.max(axis=1)
            mid = g.sum(axis=1) - lo - hi
            first = _duplicate_representative(np.stack([lo, mid, hi], axis=1))
            idx = idx[first == np.arange(len(idx))]
        f = f[idx]
        used = np.zeros(nv, dtype=bool)
        used[f.reshape(-1)] = True
        new_index = np.full(nv, -1, dtype=np.int64)
        new_index[used] = np.arange(int(used.sum()))
        if merge_duplicates and nv:
            vertex_map = new_index[rep]
        else:
            vertex_map = new_index
        mesh = TriMesh(v[used], new_index[f])
        return CleanResult(mesh=mesh, vertex_map=_readonly(vertex_map), face_map=_readonly(idx))

    def oriented(self) -> "TriMesh":
        """A copy with consistent winding inside each piece.

        Orientation is propagated across manifold edges (shared by exactly
        two faces); each edge-connected face patch then keeps the winding
        that covers the larger area in the input, so a correctly authored
        mesh is returned unchanged.  Non-manifold edges (3+ faces) do not
        propagate; non-orientable surfaces get one consistent-as-possible
        winding.
        """
        f = self.faces
        flip = _orientation_flips(f, self.n_vertices, self.face_areas)
        if not flip.any():
            return self
        g = f.copy()
        g[flip] = g[flip][:, [0, 2, 1]]
        return TriMesh(self.vertices, g)


def _unique_int(a: np.ndarray) -> np.ndarray:
    """Sorted unique values of an int array (np.unique is ~50x slower on large int arrays in numpy 2.4)."""
    s = np.sort(a)
    if len(s) == 0:
        return s
    return s[np.r_[True, s[1:] != s[:-1]]]


def _duplicate_representative(rows: np.ndarray) -> np.ndarray:
    """(N,) int64: for each row of ``rows`` (N, 3), the lowest index of an identical row.

    Rows (float64 or int64) are grouped by a 64-bit hash of their bits with
    one stable integer sort (≈ 5× faster than a 3-key lexsort on 1M rows);
    if two different rows ever share a hash inside a run, the exact lexsort
    is used instead, so the answer never depends on the hash.
    """
    n = len(rows)
    bits = np.ascontiguousarray(rows).view(np.uint64).reshape(n, 3)
    with np.errstate(over="ignore"):
        key = (bits[:, 0] * np.uint64(0x9E3779B97F4A7C15)
               ^ (bits[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F) + np.uint64(0x165667B19E3779F9))
               ^ (bits[:, 2] * np.uint64(0x27D4EB2F165667C5)))
        key ^= key >> np.uint64(29)
    order = np.argsort(key, kind="stable")
    r = rows[order]
    ks = key[order]
    same_key = ks[1:] == ks[:-1]
    diff_row = np.any(r[1:] != r[:-1], axis=1)
    if np.any(same_key & diff_row):  # a hash collision: fall back to the exact sort
        order = np.lexsort((rows[:, 2], rows[:, 1], rows[:, 0]))
        r = rows[order]
        diff_row = np.any(r[1:] != r[:-1], axis=1)
    new_group = np.ones(n, dtype=bool)
    new_group[1:] = diff_row
    gid = np.cumsum(new_group) - 1
    # Both sorts are stable, so the first member of each group has the lowest index.
    rep_sorted = order[np.flatnonzero(new_group)][gid]
    out = np.empty(n, dtype=np.int64)
    out[order] = rep_sorted
    return out


def _orientation_flips(f: np.ndarray, n_vertices: int, areas: np.ndarray) -> np.ndarray:
    """(F,) bool: faces to flip so manifold neighbours agree (majority area keeps its winding)."""
    from scipy.sparse.csgraph import breadth_first_order

    nf = len(f)
    if nf < 2:
        return np.zeros(nf, dtype=bool)
    he = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])  # (3F, 2) directed half-edges
    hf = np.tile(np.arange(nf), 3)
    key = he.min(axis=1) * np.int64(n_vertices) + he.max(axis=1)
    order = np.argsort(key, kind="stable")
    ks = key[order]
    start = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    counts = np.diff(np.r_[start, len(ks)])
    two = start[counts == 2]  # manifold edges only: non-manifold ones do not propagate
    h0, h1 = order[two], order[two + 1]
    fa, fb = hf[h0], hf[h1]
    ok = fa != fb
    fa, fb, h0, h1 = fa[ok], fb[ok], h0[ok], h1[ok]
    # Consistent neighbours traverse their shared edge in opposite directions.
    same = he[h0, 0] == he[h1, 0]
    if len(fa) == 0:
        return np.zeros(nf, dtype=bool)  # no manifold edge: nothing to make consistent
    ncomp, comp = connected_components(
        sp.coo_matrix((np.ones(len(fa)), (fa, fb)), shape=(nf, nf)), directed=False
    )
    # One BFS from a virtual root linked to the first face of every patch.
    roots = np.unique(comp, return_index=True)[1]
    n = nf + 1
    rows = np.r_[fa, fb, np.full(len(roots), nf)]
    cols = np.r_[fb, fa, roots]
    g = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n)).tocsr()
    _, pred = breadth_first_order(g, nf, directed=False, return_predecessors=True)
    pred = pred[:nf].astype(np.int64)
    is_root = pred == nf
    parent = np.where(is_root, np.arange(nf), pred)
    # rel[f]: does f disagree with its BFS parent?  Look the pair up among the manifold edges.
    pair = np.r_[fa * np.int64(n) + fb, fb * np.int64(n) + fa]
    pair_same = np.r_[same, same]
    srt = np.argsort(pair)
    q = np.arange(nf) * np.int64(n) + parent
    pos = np.clip(np.searchsorted(pair[srt], q), 0, len(pair) - 1)
    rel = np.where(is_root, False, pair_same[srt][pos])
    # Pointer jumping: flip[f] = XOR of rel along the path to the patch root.
    x, p = rel.copy(), parent.copy()
    while not np.all(p[p] == p):
        x = x ^ x[p]
        p = p[p]
    # Keep the winding that covers the larger area of each patch.
    flipped_area = np.bincount(comp, weights=np.where(x, areas, 0.0), minlength=ncomp)
    total = np.bincount(comp, weights=areas, minlength=ncomp)
    invert = flipped_area > 0.5 * total
    return x ^ invert[comp]


@dataclass(frozen=True, eq=False)
class CleanResult:
    """Output of :meth:`TriMesh.clean`.

    Attributes
    ----------
    mesh : TriMesh
        The cleaned mesh (V' ≤ V vertices, F' ≤ F faces).
    vertex_map : (V,) int64
        Cleaned vertex of each original vertex; -1 for removed unreferenced vertices.
    face_map : (F',) int64
        Original face index of each kept face.
    """

    mesh: TriMesh
    vertex_map: np.ndarray
    face_map: np.ndarray
