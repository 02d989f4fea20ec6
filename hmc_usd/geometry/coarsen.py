"""Mesh coarsening (paper §3.2): working resolution and the QEM hierarchy with sparse barycentric maps.

Two uses, same machinery:

* :func:`working_mesh` reduces an artist mesh of any size (up to ~1M
  vertices) to a *working mesh* of about ``target_vertices`` vertices, and
  returns ``lift`` ``(V_full, V_work)`` so that ``lift @ working_points``
  gives every original vertex back (each original vertex expressed in
  barycentric coordinates of its nearest working face).  The model runs on
  the working mesh; its cost no longer grows with the artist's vertex count.

* :func:`build_hierarchy` coarsens a mesh ``K`` times at ratio ``r`` and
  builds the paper's maps between consecutive levels::

      A[k]     : (V_{k+1}, V_k)   coarse vertex -> barycentric on its nearest fine face
      A_inv[k] : (V_k, V_{k+1})   fine vertex   -> barycentric on its nearest coarse face

  Both are scipy CSR, three non-zeros per row, rows summing to 1, never dense.
  ``A[k] @ X_k`` pools per-vertex data to level ``k+1``; ``A_inv[k] @ X_{k+1}``
  up-samples it back to level ``k`` (the paper's Fig. 5 "lift").

Decimation is fast-simplification's quadric error metric (Garland–Heckbert),
run **per connected piece** so that every piece survives: a piece too small
to decimate (fewer than ``min_piece_faces`` faces) or that QEM would destroy
is kept as it is, never dropped.  ``ratio`` is the fraction of each piece's
faces kept (≈ fraction of vertices for closed surfaces, as in the paper's
``0.6``).

Coarse vertices keep their QEM-optimal positions (as in the paper), slightly
off the fine surface.  With ``snap=True`` each coarse vertex is moved onto
the fine surface at its ``A[k]`` position, so ``A[k] @ V_k == V_{k+1}``
exactly (the coarse rest mesh equals the pooled fine mesh); measured on the
real characters this roughly doubles the lift-back Chamfer distance, so it is
off by default.

fast-simplification keeps module-level state; calls are serialised with a
lock (it is not thread-safe).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .mesh import TriMesh
from .proximity import barycentric_matrix, closest_points

__all__ = [
    "Hierarchy",
    "WorkingMesh",
    "build_hierarchy",
    "decimate",
    "map_to_surface",
    "working_mesh",
]

_QEM_LOCK = threading.Lock()

#: Pieces with fewer faces than this are kept as they are (QEM would collapse them).
MIN_PIECE_FACES = 8


def map_to_surface(points, mesh: TriMesh) -> tuple[sp.csr_matrix, np.ndarray]:
    """Barycentric map of ``points`` onto their nearest faces of ``mesh``.

    Parameters
    ----------
    points : (Q, 3) float64
    mesh : TriMesh with at least one face.

    Returns
    -------
    A : scipy.sparse.csr_matrix, shape (Q, mesh.n_vertices)
        Three non-zeros per row, rows sum to 1; ``A @ mesh.vertices`` are the
        closest surface points.
    distance : (Q,) float64
        Distance from each point to the surface (mesh units).
    """
    fi, bary, _, dist = closest_points(mesh.vertices, mesh.faces, points)
    return barycentric_matrix(fi, bary, mesh.faces, mesh.n_vertices), dist


def _split_pieces(mesh: TriMesh):
    """Yield ``(label, vertex_ids (n,), local_faces (m, 3))`` per connected piece with faces."""
    labels = mesh.pieces
    n_pieces = mesh.n_pieces
    v_order = np.argsort(labels, kind="stable")
    v_counts = np.bincount(labels, minlength=n_pieces)
    v_start = np.r_[0, np.cumsum(v_counts)]
    local = np.empty(mesh.n_vertices, dtype=np.int64)
    local[v_order] = np.arange(mesh.n_vertices) - v_start[labels[v_order]]
    fl = mesh.face_pieces
    f_order = np.argsort(fl, kind="stable")
    f_counts = np.bincount(fl, minlength=n_pieces)
    f_start = np.r_[0, np.cumsum(f_counts)]
    for p in range(n_pieces):
        if f_counts[p] == 0:
            continue  # isolated vertex: has no surface to keep
        ids = v_order[v_start[p]:v_start[p + 1]]
        faces = local[mesh.faces[f_order[f_start[p]:f_start[p + 1]]]]
        yield p, ids, faces


#: A piece QEM leaves with more than this times its face target counts as stalled (see :func:`decimate`).
STALLED = 1.5
#: A piece whose median triangle aspect (longest edge over the altitude onto it) exceeds this is a
#: strip of slivers, on which QEM stalls (see :func:`decimate`): it is decimated stretched first.
#: Pieces of the test sets' characters stay under 21; the rings of ``benchmarks/bench_e2e.py`` are 170-190.
SLIVER_ASPECT = 50.0


def median_aspect(points: np.ndarray, faces: np.ndarray) -> float:
    """Median over faces of the longest edge over the altitude onto it (1.15 for an equilateral
    triangle; large for slivers): points (V, 3), faces (F, 3) → float; inf for an all-degenerate piece."""
    a, b, c = (points[faces[:, k]] for k in range(3))
    longest = np.max(np.stack([np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1),
                               np.linalg.norm(a - c, axis=1)]), axis=0)
    twice_area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        aspect = np.where(twice_area > 0, longest ** 2 / twice_area, np.inf)
    return float(np.median(aspect))


def _qem(points, faces, target: int, agg: float, stretch=None):
    """fast-simplification's QEM of one piece, optionally in the piece stretched by ``stretch`` (3,)
    about its lowest corner and mapped back (affine maps keep planes planar)."""
    import fast_simplification

    if stretch is None:
        return fast_simplification.simplify(points, faces.astype(np.int32), target_count=target, agg=agg)
    lo = points.min(0)
    p, f = fast_simplification.simplify((points - lo) * stretch, faces.astype(np.int32), target_count=target, agg=agg)
    return p / stretch + lo, f


def decimate(mesh: TriMesh, ratio: float, min_piece_faces: int = MIN_PIECE_FACES,
             agg: float = 7.0, return_source: bool = False):
    """QEM-decimate each connected piece to ``ratio`` of its faces; no piece is dropped.

    Parameters
    ----------
    mesh : TriMesh
        Should be :meth:`~TriMesh.clean`; vertices no face uses are not carried over.
    ratio : float in (0, 1]
        Fraction of faces kept per piece.
    min_piece_faces : int
        Pieces with fewer faces, or whose target would fall below this, are
        decimated only down to it (and kept as they are if already smaller).
    agg : float
        fast-simplification's aggressiveness (7 is its default).

    A piece QEM cannot reduce (more than :data:`STALLED` × its target left: thin plates and
    rings of sliver triangles, whose collapses its flip test refuses) is decimated again
    stretched to its bounding cube and mapped back; a piece of slivers (:func:`median_aspect`
    over :data:`SLIVER_ASPECT`) stretched first, then as it is if that stalls too.

    Returns
    -------
    TriMesh
        The coarse mesh: pieces in the input's piece order, each with at
        least one face, degenerate faces removed.  (QEM can pinch a piece in
        two, so the coarse mesh may have more pieces, never fewer.)
    source : (F', ) int64, only with ``return_source``
        The input piece (``mesh.pieces`` label) each coarse face came from.
    """
    if not 0.0 < ratio <= 1.0:
        raise ValueError(f"coarsening ratio must be in (0, 1], got {ratio}")
    if mesh.n_faces == 0:
        raise ValueError("mesh has no faces; nothing to coarsen")
    out_v, out_f, out_s, offset = [], [], [], 0
    for label, ids, faces in _split_pieces(mesh):
        pts = mesh.vertices[ids]
        target = max(int(round(len(faces) * ratio)), min_piece_faces)
        piece = None
        if target < len(faces):
            # QEM stalls on a thin piece (a plate, a ring) of sliver triangles: its flip test refuses
            # every collapse.  Such a piece is decimated again stretched to its bounding cube and
            # mapped back; a strip of slivers is decimated stretched first (a stalled QEM spends
            # its hundred passes for nothing: 4.6 ms against 0.15 a piece of bench_e2e's rings),
            # so a sliver piece that plain QEM could have reduced gets the stretched result too.
            ext = np.ptp(pts, 0)
            stretch = ext.max() / np.maximum(ext, 1e-3 * ext.max()) if ext.max() > 0 else np.ones(3)
            order = (stretch, None) if median_aspect(pts, faces) > SLIVER_ASPECT else (None, stretch)
            with _QEM_LOCK:
                p, f = _qem(pts, faces, target, agg, order[0])
                if len(f) > STALLED * target:
                    p2, f2 = _qem(pts, faces, target, agg, order[1])
                    if len(f2) < len(f):
                        p, f = p2, f2
            cand = TriMesh(p, f).clean(merge_duplicates=False).mesh
            # QEM may collapse a thin piece to nothing: then keep the piece as it is.
            if cand.n_faces > 0 and cand.n_vertices >= 3:
                piece = cand
        if piece is None:
            piece = TriMesh(pts, faces).clean(merge_duplicates=False).mesh
            if piece.n_faces == 0:  # all faces degenerate: keep the raw triangles
                piece = TriMesh(pts, faces)
        out_v.append(piece.vertices)
        out_f.append(piece.faces + offset)
        out_s.append(np.full(piece.n_faces, label, dtype=np.int64))
        offset += piece.n_vertices
    coarse = TriMesh(np.concatenate(out_v), np.concatenate(out_f))
    return (coarse, np.concatenate(out_s)) if return_source else coarse


@dataclass(frozen=True, eq=False)
class WorkingMesh:
    """A full-resolution mesh reduced to working resolution, with the way back.

    Attributes
    ----------
    mesh : TriMesh
        The working mesh (≈ ``target_vertices`` vertices; more when many pieces
        are too small to decimate).
    lift : scipy.sparse.csr_matrix, shape (V_full, V_work)
        Each original vertex (including duplicates and unreferenced ones) in
        barycentric coordinates of its nearest working face: three non-zeros a
        row, rows sum to 1.  ``lift @ mesh.vertices`` ≈ the full mesh;
        ``lift @ X`` carries any per-vertex quantity (posed points, weights)
        from the working mesh to full resolution.
    residual : (V_full, 3) float64
        ``full_vertices - lift @ mesh.vertices`` at rest (add it back, or carry
        it with the local frame, for an exact rest reconstruction).
    distance : (V_full,) float64
        Norm of ``residual`` (full-mesh units).
    """

    mesh: TriMesh
    lift: sp.csr_matrix
    residual: np.ndarray
    distance: np.ndarray


def working_mesh(mesh: TriMesh, target_vertices: int = 5000, snap: bool = False, densify: bool = False) -> WorkingMesh:
    """Reduce ``mesh`` to about ``target_vertices`` vertices by per-piece QEM.

    Parameters
    ----------
    mesh : TriMesh
        Full-resolution mesh (duplicate / unreferenced vertices and degenerate
        faces allowed; they are cleaned before decimation).
    target_vertices : int
        Wanted working size.  A mesh already this small is only cleaned.
    snap : bool
        Move working vertices onto the full surface (their nearest point).
    densify : bool
        A mesh with at most a quarter of ``target_vertices`` is midpoint-subdivided
        (flat, so the surface is unchanged and every original vertex stays a
        working vertex) until one more round would pass ``target_vertices``.
        A low-poly mesh then has about the vertex density the model was trained on.

    Returns
    -------
    WorkingMesh
    """
    if not isinstance(mesh, TriMesh):
        raise TypeError(f"working_mesh expects a TriMesh, got {type(mesh).__name__}")
    if target_vertices < 3:
        raise ValueError(f"target_vertices must be >= 3, got {target_vertices}")
    cleaned = mesh.clean()
    clean = cleaned.mesh
    if clean.n_faces == 0:
        raise ValueError("mesh has no non-degenerate faces; cannot build a working mesh")
    ratio = min(1.0, target_vertices / clean.n_vertices)
    work = decimate(clean, ratio) if ratio < 1.0 else clean
    if densify and ratio == 1.0:
        work = _densify(clean, target_vertices)
    if snap and work is not clean:
        work = TriMesh(_snap(work.vertices, clean), work.faces)
    # Query each distinct position once (seam duplicates share a cleaned vertex), then expand.
    vmap = cleaned.vertex_map
    loose = np.flatnonzero(vmap < 0)
    rows = np.where(vmap >= 0, vmap, clean.n_vertices + np.searchsorted(loose, np.arange(len(vmap))))
    lift_u, _ = map_to_surface(np.concatenate([clean.vertices, mesh.vertices[loose]]), work)
    lift = lift_u[rows]
    residual = mesh.vertices - lift @ work.vertices
    return WorkingMesh(mesh=work, lift=lift, residual=residual, distance=np.linalg.norm(residual, axis=1))


def _densify(mesh: TriMesh, target_vertices: int) -> TriMesh:
    v, f = mesh.vertices, mesh.faces
    # Midpoint subdivision: V' = V + E ≈ 4V on a closed surface.
    while 4 * len(v) <= target_vertices:
        import trimesh.remesh  # here: trimesh's import (~1 s) is paid only by a mesh that needs it

        v, f = trimesh.remesh.subdivide(v, f)
    return TriMesh(np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64)) if len(v) != mesh.n_vertices else mesh


def _snap(points: np.ndarray, surface: TriMesh) -> np.ndarray:
    _, _, p, _ = closest_points(surface.vertices, surface.faces, points)
    return p


@dataclass(frozen=True, eq=False)
class Hierarchy:
    """Coarsening levels ``0..K`` and the maps between them (paper §3.2).

    Attributes
    ----------
    meshes : list[TriMesh], length K + 1
        ``meshes[0]`` is the input mesh unchanged; ``meshes[k]`` has ``V_k`` vertices.
    A : list[scipy.sparse.csr_matrix], length K
        ``A[k]`` shape ``(V_{k+1}, V_k)``: coarse vertex → barycentric on its
        nearest level-``k`` face.  ``A[k] @ X_k`` pools to level ``k+1``.
    A_inv : list[scipy.sparse.csr_matrix], length K
        ``A_inv[k]`` shape ``(V_k, V_{k+1})``: level-``k`` vertex → barycentric
        on its nearest level-``k+1`` face.  ``A_inv[k] @ X_{k+1}`` up-samples.
    graphs : list[scipy.sparse.csr_matrix], length K + 1
        ``graphs[k]`` shape ``(V_k, V_k)``, from :func:`~hmc_usd.geometry.graph.mesh_graph`
        (1-ring + ε-proximity edges between pieces, row-normalised with self loops).
    ratio : float
    eps : float
        ε of the proximity edges, in units of the level-0 mesh height.
    info : dict
        ``"source_pieces"``: list of K ``(F_{k+1},)`` int64 arrays, the piece of
        the cleaned level-``k`` mesh each level-``k+1`` face was decimated from.

    All maps have three non-zeros per row and rows summing to 1.
    """

    meshes: list
    A: list
    A_inv: list
    graphs: list
    ratio: float = 0.6
    eps: float = 0.01
    info: dict = field(default_factory=dict)

    @property
    def levels(self) -> int:
        """K, the number of coarsening steps."""
        return len(self.A)

    def lift(self, x, level: int | None = None) -> np.ndarray:
        """Carry per-vertex data from ``level`` (default K) down to level 0 through the ``A_inv`` chain.

        ``x`` : ``(V_level, ...)``; returns ``(V_0, ...)``.
        """
        level = self.levels if level is None else int(level)
        x = np.asarray(x, dtype=np.float64)
        for k in range(level - 1, -1, -1):
            x = self.A_inv[k] @ x
        return x

    def pool(self, x, level: int | None = None) -> np.ndarray:
        """Carry per-vertex data from level 0 up to ``level`` (default K) through the ``A`` chain."""
        level = self.levels if level is None else int(level)
        x = np.asarray(x, dtype=np.float64)
        for k in range(level):
            x = self.A[k] @ x
        return x


def build_hierarchy(mesh: TriMesh, levels: int = 1, ratio: float = 0.6, eps: float = 0.01,
                    snap: bool = False, min_piece_faces: int = MIN_PIECE_FACES) -> Hierarchy:
    """Coarsen ``mesh`` ``levels`` times at ``ratio`` and build ``A``, ``A_inv`` and the graphs.

    Parameters
    ----------
    mesh : TriMesh
        Level 0 (typically :func:`working_mesh`'s output); kept unchanged as
        ``meshes[0]`` so the maps index its vertices.
    levels : int
        K ≥ 0 (paper default 1; K = 3 is supported).
    ratio : float in (0, 1]
        Fraction of faces (≈ vertices) kept per level (paper default 0.6).
    eps : float
        ε for the graphs' proximity edges, as a fraction of the level-0 height.
    snap : bool
        Put coarse vertices exactly on the finer surface (``A[k] @ V_k == V_{k+1}``).
    min_piece_faces : int
        See :func:`decimate`.

    Returns
    -------
    Hierarchy
    """
    from .graph import mesh_graph

    if not isinstance(mesh, TriMesh):
        raise TypeError(f"build_hierarchy expects a TriMesh, got {type(mesh).__name__}")
    levels = int(levels)
    if levels < 0:
        raise ValueError(f"levels must be >= 0, got {levels}")
    if not 0.0 < ratio <= 1.0:
        raise ValueError(f"ratio must be in (0, 1], got {ratio}")
    if mesh.n_faces == 0:
        raise ValueError("mesh has no faces; cannot build a hierarchy")
    height = mesh.height
    meshes, a_maps, a_inv = [mesh], [], []
    fine_clean = mesh.clean().mesh
    if fine_clean.n_faces == 0:
        raise ValueError("mesh has only degenerate faces; cannot build a hierarchy")
    sources = []
    for _ in range(levels):
        fine = meshes[-1]
        coarse, src = decimate(fine_clean, ratio, min_piece_faces=min_piece_faces, return_source=True)
        sources.append(src)
        a, _ = map_to_surface(coarse.vertices, fine)
        if snap:
            coarse = TriMesh(a @ fine.vertices, coarse.faces)
        b, _ = map_to_surface(fine.vertices, coarse)
        meshes.append(coarse)
        a_maps.append(a)
        a_inv.append(b)
        fine_clean = coarse.clean(merge_duplicates=False).mesh
    graphs = [mesh_graph(m, eps=eps, scale=height) for m in meshes]
    return Hierarchy(meshes=meshes, A=a_maps, A_inv=a_inv, graphs=graphs, ratio=float(ratio),
                     eps=float(eps), info={"source_pieces": sources})
