"""Torch tensors for one mesh hierarchy (or several packed together), built from numpy/scipy.

The geometry layer hands over, per level k (k = 0 finest … K coarsest):

* rest vertices ``(V_k, 3)`` and faces ``(F_k, 3)``,
* a scipy CSR graph ``(V_k, V_k)`` (1-ring + ε edges; values ignored),
* ``A_inv[k]`` scipy CSR ``(V_k, V_{k+1})``: each fine vertex as barycentric
  coordinates on a coarse face (rows sum to 1), absent at the coarsest level,
* optionally ``A[k]`` scipy CSR ``(V_{k+1}, V_k)``: each coarse vertex on a
  fine face.  When missing it is approximated by the row-normalised
  transpose of ``A_inv[k]`` (only used to carry poses down the hierarchy).

Several characters can be *packed* into one :class:`GraphLevel` (block-diagonal
matrices, vertices concatenated) so a training batch of different characters
runs as one graph; ``seg_id`` says which character (segment) a vertex belongs
to.  Independently of packing, every op accepts a leading batch dimension B of
poses that share the graph (frames of one animation): ``(B, N, C)``.

Sparse products go through :class:`SparseOp`, which keeps the CSR matrix and
its transpose so that the backward pass is also a CSR × dense product
(torch's own CSR backward transposes on the fly; see benchmarks/bench_graphconv.py).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import scipy.sparse as sp
import torch


def csr_to_torch(mat, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """scipy sparse ``(M, N)`` → torch sparse CSR tensor ``(M, N)`` of ``dtype``."""
    m = sp.csr_matrix(mat)
    m.sort_indices()
    with warnings.catch_warnings():
        # torch warns that CSR support is "beta" on first use; pytest treats warnings as errors.
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(
            torch.from_numpy(m.indptr.astype(np.int64)),
            torch.from_numpy(m.indices.astype(np.int64)),
            torch.from_numpy(m.data.astype(np.float32 if dtype == torch.float32 else np.float64)),
            size=m.shape,
            dtype=dtype,
            check_invariants=False,
        )


class _SpMM(torch.autograd.Function):
    """``mat @ x`` with a stored transpose for the backward pass (x dense 2-D)."""

    @staticmethod
    def forward(ctx, x, mat, mat_t):
        ctx.mat_t = mat_t
        return mat @ x

    @staticmethod
    def backward(ctx, grad):
        return ctx.mat_t @ grad.contiguous(), None, None


class SparseOp:
    """A constant sparse matrix ``(M, N)`` applied to dense ``(N, C)`` or ``(B, N, C)`` tensors.

    The batch is folded into the channel dimension (``(N, B*C)``) so B poses of
    one graph cost a single sparse product.  Gradients flow to ``x`` only.
    """

    def __init__(self, mat, dtype: torch.dtype = torch.float32):
        m = sp.csr_matrix(mat, dtype=np.float64)
        self.shape = m.shape
        self.nnz = m.nnz
        self.scipy = m
        self.mat = csr_to_torch(m, dtype)
        self.mat_t = csr_to_torch(m.T.tocsr(), dtype)

    def __matmul__(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-2] != self.shape[1]:
            raise ValueError(f"sparse operator is {self.shape}, input has {x.shape[-2]} rows: {tuple(x.shape)}")
        if x.dim() == 2:
            return _SpMM.apply(x.contiguous(), self.mat, self.mat_t)
        if x.dim() != 3:
            raise ValueError(f"expected (N, C) or (B, N, C), got {tuple(x.shape)}")
        b, n, c = x.shape
        folded = x.permute(1, 0, 2).reshape(n, b * c)
        out = _SpMM.apply(folded, self.mat, self.mat_t)
        return out.reshape(self.shape[0], b, c).permute(1, 0, 2)

    def dense(self) -> torch.Tensor:
        """Dense ``(M, N)`` copy (tests only)."""
        return torch.from_numpy(self.scipy.toarray()).to(self.mat.dtype)


def mean_aggregation(graph) -> sp.csr_matrix:
    """Row-normalised adjacency without self loops: ``(A x)_i`` = mean of the neighbours of i.

    graph : (V, V) scipy sparse; non-zero pattern = edges (values ignored, symmetrised).
    Isolated vertices get an all-zero row (their aggregate is 0).
    """
    g = sp.csr_matrix(graph)
    if g.shape[0] != g.shape[1]:
        raise ValueError(f"graph must be square (V, V), got {g.shape}")
    pattern = (g != 0).astype(np.float64)
    pattern = ((pattern + pattern.T) > 0).astype(np.float64).tolil()
    pattern.setdiag(0.0)
    pattern = pattern.tocsr()
    pattern.eliminate_zeros()
    deg = np.asarray(pattern.sum(axis=1)).ravel()
    inv = np.where(deg > 0, 1.0 / np.maximum(deg, 1.0), 0.0)
    return sp.diags(inv) @ pattern


def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges ``(E, 2) int64`` (a < b) of triangles ``(F, 3)``."""
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.sort(e, axis=1)
    e = e[e[:, 0] != e[:, 1]]
    return np.unique(e, axis=0) if len(e) else np.zeros((0, 2), np.int64)


def restriction_from_lift(a_inv) -> sp.csr_matrix:
    """Approximate ``A (V_{k+1}, V_k)`` by the row-normalised transpose of ``A_inv (V_k, V_{k+1})``.

    A coarse vertex that no fine vertex maps to gets an empty row; poses carried
    down with it fall back to the coarse rest position (see :func:`GraphLevel.restrict`).
    """
    t = sp.csr_matrix(a_inv).T.tocsr()
    s = np.asarray(t.sum(axis=1)).ravel()
    return sp.diags(np.where(s > 0, 1.0 / np.where(s > 0, s, 1.0), 0.0)) @ t


@dataclass
class LevelData:
    """numpy/scipy inputs for one level of one character (see module docstring)."""

    vertices: np.ndarray  # (V_k, 3) float
    faces: np.ndarray  # (F_k, 3) int
    graph: object  # (V_k, V_k) scipy sparse
    a_inv: object = None  # (V_k, V_{k+1}) scipy sparse, None at the coarsest level
    a: object = None  # (V_{k+1}, V_k) scipy sparse or None


class GraphLevel:
    """Torch tensors of one level (one character, or several packed block-diagonally).

    Attributes
    ----------
    rest : (N, 3) float32
        Rest vertices (normalised space).
    faces : (F, 3) int64
    edges : (E, 2) int64
        Unique mesh edges (for the rigidity loss).
    adj : SparseOp (N, N)
        Mean aggregation over graph neighbours.
    a_inv : SparseOp (N, N_next) or None
        Lift from the next coarser level.
    a : SparseOp (N_next, N) or None
        Restriction to the next coarser level.
    seg_id : (N,) int64
        Segment (packed character) of each vertex; ``n_segments`` segments.
    offsets : (S + 1,) int64
        Vertex ranges of the segments.
    """

    def __init__(self, data: Sequence[LevelData], dtype: torch.dtype = torch.float32):
        data = list(data)
        if not data:
            raise ValueError("need at least one character")
        sizes = []
        for d in data:
            v = np.asarray(d.vertices, dtype=np.float64)
            if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
                raise ValueError(f"vertices must be (V, 3) with V > 0, got {v.shape}")
            if sp.csr_matrix(d.graph).shape != (len(v), len(v)):
                raise ValueError(f"graph must be ({len(v)}, {len(v)}), got {sp.csr_matrix(d.graph).shape}")
            sizes.append(len(v))
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self.n_segments = len(data)
        self.offsets = torch.from_numpy(offsets)
        self.seg_id = torch.from_numpy(np.repeat(np.arange(len(data)), sizes))
        self.rest = torch.from_numpy(np.concatenate([np.asarray(d.vertices, np.float64) for d in data])).to(dtype)
        faces = [np.asarray(d.faces, np.int64).reshape(-1, 3) + o for d, o in zip(data, offsets[:-1])]
        self.faces = torch.from_numpy(np.concatenate(faces))
        self.edges = torch.from_numpy(mesh_edges(self.faces.numpy()))
        self.adj = SparseOp(sp.block_diag([mean_aggregation(d.graph) for d in data], format="csr"), dtype)
        self._geodesic_inputs = [(np.asarray(d.vertices, np.float64), d.graph) for d in data]
        self._geodesic = [None]  # a list, so that translated() copies share what one computes
        has_next = [d.a_inv is not None for d in data]
        if any(has_next) and not all(has_next):
            raise ValueError("packed characters must have the same number of levels")
        self.a_inv = self.a = None
        if all(has_next):
            lifts = [sp.csr_matrix(d.a_inv) for d in data]
            for d, m in zip(data, lifts):
                if m.shape[0] != len(d.vertices):
                    raise ValueError(f"A_inv must have {len(d.vertices)} rows, got {m.shape}")
            self.a_inv = SparseOp(sp.block_diag(lifts, format="csr"), dtype)
            downs = [sp.csr_matrix(d.a) if d.a is not None else restriction_from_lift(m) for d, m in zip(data, lifts)]
            self.a = SparseOp(sp.block_diag(downs, format="csr"), dtype)

    @property
    def n_vertices(self) -> int:
        return int(self.rest.shape[0])

    @property
    def geodesic(self) -> torch.Tensor:
        """``(N, 3)`` float32: each segment's :func:`~hmc_usd.geometry.geodesic.geodesic_features` of its
        rest vertices as given (computed on first use; shared by :meth:`translated` copies)."""
        if self._geodesic[0] is None:
            from ..geometry.geodesic import geodesic_features

            self._geodesic[0] = torch.from_numpy(np.concatenate([geodesic_features(v, g) for v, g in self._geodesic_inputs]))
        return self._geodesic[0]

    def translated(self, offset: torch.Tensor) -> "GraphLevel":
        """The same level with its rest vertices moved by ``offset`` ((3,), or (S, 3): one per segment);
        graphs, maps and faces are shared with this one."""
        import copy

        out = copy.copy(self)
        offset = torch.as_tensor(offset, dtype=self.rest.dtype)
        out.rest = self.rest + (offset if offset.dim() == 1 else offset[self.seg_id])
        return out

    def segment_weights(self, w: torch.Tensor) -> torch.Tensor:
        """Spread per-vertex handle weights ``(N, H)`` over segments: ``(N, S*H)``.

        Column ``s*H + h`` is ``w[:, h]`` on segment s and 0 elsewhere, so one
        dense product pools / blends every packed character at once.
        """
        if self.n_segments == 1:
            return w
        onehot = torch.nn.functional.one_hot(self.seg_id, self.n_segments).to(w.dtype)  # (N, S)
        return (onehot[:, :, None] * w[:, None, :]).reshape(w.shape[0], -1)

    def segment_max(self, x: torch.Tensor, dim: int = 1) -> torch.Tensor:
        """Per-segment max over vertices: ``(B, N, C)`` → ``(B, S, C)`` (vertices on ``dim``;
        ``dim=0``: vertex-major ``(N, B, C)`` → ``(S, B, C)``)."""
        if self.n_segments == 1:
            return x.amax(dim=dim, keepdim=True)
        shape = [1] * x.dim()
        shape[dim] = x.shape[dim]
        index = self.seg_id.view(shape).expand(x.shape)
        size = list(x.shape)
        size[dim] = self.n_segments
        out = x.new_full(size, float("-inf"))
        return out.scatter_reduce(dim, index, x, reduce="amax", include_self=True)

    def broadcast(self, per_segment: torch.Tensor, dim: int = 1) -> torch.Tensor:
        """``(B, S, C)`` → ``(B, N, C)``: each vertex gets its segment's row (segments on ``dim``)."""
        if self.n_segments == 1:
            size = list(per_segment.shape)
            size[dim] = self.n_vertices
            return per_segment.expand(size)
        return per_segment.index_select(dim, self.seg_id)

    def restrict(self, pose: torch.Tensor, coarse_rest: torch.Tensor) -> torch.Tensor:
        """Carry a pose ``(B, N, 3)`` to the next coarser level: ``rest_c + A (pose − rest)``.

        Transferring the displacement (not the positions) keeps the coarse pose
        consistent with the coarse rest mesh even where ``A`` is approximate.
        """
        if self.a is None:
            raise ValueError("this is the coarsest level; nothing to restrict to")
        return coarse_rest + self.a @ (pose - self.rest)


def build_levels(characters: Sequence[Sequence[LevelData]], dtype: torch.dtype = torch.float32) -> list:
    """Pack one or more characters' hierarchies into ``list[GraphLevel]`` (finest first).

    characters : list over characters of list over levels (k = 0 … K) of :class:`LevelData`.
    Every character must have the same number of levels.
    """
    characters = [list(c) for c in characters]
    n_levels = {len(c) for c in characters}
    if len(n_levels) != 1:
        raise ValueError(f"characters have different numbers of levels: {sorted(n_levels)}")
    (count,) = n_levels
    levels = [GraphLevel([c[k] for c in characters], dtype) for k in range(count)]
    for k in range(count - 1):
        if levels[k].a_inv is None or levels[k].a_inv.shape[1] != levels[k + 1].n_vertices:
            raise ValueError(f"level {k}: A_inv must map onto the {levels[k + 1].n_vertices} vertices of level {k + 1}")
    if levels[-1].a_inv is not None:
        raise ValueError("the coarsest level must not have an A_inv")
    return levels


def hierarchy_from_arrays(vertices, faces, graphs, a_inv, a=None) -> list:
    """Convenience: one character's per-level lists (as the geometry layer returns them) → LevelData list."""
    count = len(vertices)
    if not (len(faces) == len(graphs) == count) or len(a_inv) != count - 1:
        raise ValueError(
            f"need K+1 vertices/faces/graphs and K A_inv maps, got {len(vertices)}, {len(faces)}, {len(graphs)}, {len(a_inv)}"
        )
    a = list(a) if a is not None else [None] * (count - 1)
    return [
        LevelData(vertices[k], faces[k], graphs[k], a_inv[k] if k < count - 1 else None, a[k] if k < count - 1 else None)
        for k in range(count)
    ]


def prepare_character(rest: np.ndarray, faces: np.ndarray, *, levels: int, working_vertices: int, densify: bool = True,
                      ratio: float = 0.6, eps: float = 0.01, standing: bool = True) -> tuple:
    """``(Normalization, full TriMesh, WorkingMesh, Hierarchy, LevelData list)`` of one character, as the
    method sees it: its unit-height frame (centred on its feet with ``standing``, else on its bounding
    box), the normalised mesh, the working mesh of about ``working_vertices`` and its ``levels``-level
    coarsening (``ratio``, ``eps``: the weights' record) as the model's level data, finest first."""
    from ..geometry.coarsen import build_hierarchy, working_mesh
    from ..geometry.mesh import TriMesh
    from ..geometry.normalize import Normalization

    norm = Normalization.fit_standing(rest, faces) if standing else Normalization.fit(rest)
    full = TriMesh(norm.apply(rest), np.asarray(faces, dtype=np.int64))
    work = working_mesh(full, target_vertices=working_vertices, densify=densify)
    hier = build_hierarchy(work.mesh, levels=levels, ratio=ratio, eps=eps)
    data = hierarchy_from_arrays([m.vertices for m in hier.meshes], [m.faces for m in hier.meshes],
                                 hier.graphs, hier.A_inv, hier.A)
    return norm, full, work, hier, data
