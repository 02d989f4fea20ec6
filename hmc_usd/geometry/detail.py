"""Detail transfer: the source motion that the part rig misses, carried over to the target.

A rig of P(K+1) rigid parts cannot reproduce every vertex of a skinned source:
the source's own rig has other joints and weights, and may carry corrective
shapes or soft tissue.  What it misses is measured by retargeting the source
onto itself — the residual ``D = P_S − LBS(V_S, W_S, M_S)`` of the source's own
frames — expressed in each vertex's blended part frame (``d = R̄_Sᵀ D``),
carried to each target vertex through its exact closest point on the source
surface among the faces of its part (:func:`surface_correspondence`: the
barycentric interpolation of the three corners' ``d`` over the closest
triangle, not the nearest vertex's), attenuated by how far that point is, and
re-posed with the target's blended part rotation: ``ΔP_T = g · R̄_T d``.  With
the source as its own target the closest point of every vertex is itself and
the source frames come back exactly; on the same surface re-tessellated the
detail is the source surface's, interpolated.

Our addition (the paper's output is the LBS alone); ``hmc`` turns it on by
default (:class:`hmc_usd.methods.hmc.HMCMethod`, ``detail``), with the
attenuation scale chosen on the validation pairs (BENCHMARKS.md).

Blended rotations are normalised quaternion blends of the handles'
rotations (per vertex, weights as in the LBS): one sparse product per group of
vertices sharing a dominant handle, over all frames at once, where a polar decomposition of the blended matrix costs an SVD per vertex
and frame (~5 µs each here, 20 s for 120 frames of two 20k-vertex meshes).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from .skinning import Skinning


#: Largest |R Rᵀ − I| entry of a matrix :func:`quaternions` converts without orthogonalising it.
_ROTATION_TOL = 1e-4


def quaternions(rotations: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(..., 4)`` as (w, x, y, z), w ≥ 0, of rotation matrices ``(..., 3, 3)``.

    Rotations up to float rounding (the model's part rotations are: orthonormal within
    :data:`_ROTATION_TOL`, determinant > 0) are converted directly (Markley's method), without
    scipy's orthogonalisation by an SVD per matrix (``assume_valid``, scipy ≥ 1.16; older
    versions have no such step); any other matrix takes scipy's full path.  The quaternions are
    normalised.
    """
    r = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    gram = np.einsum("nij,nkj->nik", r, r) - np.eye(3)
    valid = (np.abs(gram).reshape(len(r), 9).max(axis=1) <= _ROTATION_TOL) & (np.linalg.det(r) > 0)
    xyzw = np.empty((len(r), 4))
    if valid.any():
        try:
            xyzw[valid] = Rotation.from_matrix(r[valid], assume_valid=True).as_quat()
        except TypeError:  # scipy < 1.16: no orthogonalisation to skip
            xyzw[valid] = Rotation.from_matrix(r[valid]).as_quat()
    if not valid.all():
        xyzw[~valid] = Rotation.from_matrix(r[~valid]).as_quat()
    xyzw /= np.linalg.norm(xyzw, axis=1, keepdims=True)
    q = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    q[q[:, 0] < 0] *= -1.0  # a canonical sign (blending aligns signs per vertex)
    return q.reshape(np.shape(rotations)[:-2] + (4,))


class QuaternionBlend:
    """Per-vertex blends of handle rotations for fixed weights, any number of frames.

    Each vertex blends its handles' quaternions after turning each into the hemisphere
    of its dominant handle's (q and −q are the same rotation; blending them would cancel),
    as dual-quaternion skinning does; that also makes the blend commute with a rotation
    applied to every handle.  Vertices sharing a dominant handle share their signs, so
    once sorted by it (done here, once) each group is one sparse product over all frames.

    Parameters
    ----------
    weights : (V, H) array or scipy sparse matrix
        Skinning weights, rows summing to 1.
    dominant : (V,) int, optional
        Each vertex's largest-weight handle (computed when not given).
    dtype : float64 or float32
        The precision of the blend and of the quaternions returned.

    Attributes
    ----------
    order : (V,) int64
        The vertices in grouped order (the row order of ``__call__(..., grouped=True)``).
    """

    def __init__(self, weights, dominant=None, dtype=np.float64):
        w = sp.csr_matrix(weights, dtype=np.float64)
        self.shape = w.shape
        self.dtype = np.dtype(dtype)
        dom = row_argmax(w) if dominant is None else np.asarray(dominant)
        self.order = np.argsort(dom, kind="stable")
        self._weights = w[self.order].astype(self.dtype)
        groups, starts = np.unique(dom[self.order], return_index=True)
        self._groups = list(zip(groups, starts, np.r_[starts[1:], len(dom)]))

    def __call__(self, quats: np.ndarray, grouped: bool = False) -> np.ndarray:
        """quats (T, H, 4) unit handle quaternions (w, x, y, z), from :func:`quaternions` →
        (V, T, 4) unit quaternions of :attr:`dtype`, vertex-major (identity where the blend
        cancels out); rows in :attr:`order` when ``grouped``, else in vertex order."""
        q = np.asarray(quats, dtype=np.float64)
        t_count, h = q.shape[:2]
        if h != self.shape[1]:
            raise ValueError(f"quats must be (T, {self.shape[1]}, 4), got {q.shape}")
        # sign[t, d, j]: handle j turned into handle d's hemisphere.
        sign = np.where(np.einsum("tdk,tjk->tdj", q, q) < 0, -1.0, 1.0)
        q = q.astype(self.dtype)
        sign = sign.astype(self.dtype)
        out = np.empty((self.shape[0], t_count * 4), dtype=self.dtype)
        for d, a, b in self._groups:
            rhs = (sign[:, d, :, None] * q).transpose(1, 0, 2).reshape(h, t_count * 4)
            out[a:b] = self._weights[a:b] @ rhs
        out = out.reshape(-1, t_count, 4)
        norm = np.sqrt(np.einsum("vtk,vtk->vt", out, out))
        bad = norm <= (1e-12 if self.dtype == np.float64 else 1e-6)
        out /= np.where(bad, 1.0, norm)[..., None]
        out[bad] = [1.0, 0.0, 0.0, 0.0]
        if grouped:
            return out
        back = np.empty_like(out)
        back[self.order] = out
        return back


def blended_quaternions(weights, quats: np.ndarray, dominant: np.ndarray | None = None,
                        vertex_major: bool = False) -> np.ndarray:
    """Per-vertex blend of handle rotations (:class:`QuaternionBlend`, for one call).

    Parameters
    ----------
    weights : (V, H) array or scipy sparse matrix
        Skinning weights, rows summing to 1.
    quats : (T, H, 4) float
        Handle rotations as unit quaternions (w, x, y, z), from :func:`quaternions`.
    dominant : (V,) int, optional
        Each vertex's largest-weight handle (computed when not given).
    vertex_major : bool
        Return the (V, T, 4) array it computes (contiguous) instead of its (T, V, 4) view.

    Returns
    -------
    (T, V, 4) float64 unit quaternions (identity where the blend cancels out).
    """
    out = QuaternionBlend(weights, dominant)(quats)
    return out if vertex_major else out.transpose(1, 0, 2)


def row_argmax(weights) -> np.ndarray:
    """(V,) int64 column of each row's largest entry of a sparse (or dense) (V, H) matrix.

    The same result as ``np.asarray(weights.argmax(axis=1)).ravel()`` of scipy — the first
    largest stored entry in column order, implicit zeros counted — and the same side effect
    (scipy's sorts a CSR input's indices in place, ``sum_duplicates``, which later sparse
    products then accumulate in), without scipy's Python loop over rows (~50 ms per 10k
    rows here).  Rows whose largest entry is not positive (or NaN) take scipy's rule row by row.
    """
    if not sp.issparse(weights):
        return np.asarray(np.argmax(np.asarray(weights), axis=1)).ravel().astype(np.int64)
    mat = weights.tocsr()
    mat.sum_duplicates()
    v_count, line = mat.shape
    out = np.zeros(v_count, dtype=np.int64)
    indptr, data = mat.indptr, mat.data
    counts = np.diff(indptr)
    rows = np.flatnonzero(counts)
    if not len(rows):
        return out
    starts = indptr[rows]
    top = np.maximum.reduceat(data, starts)
    at = np.where(data == np.repeat(top, counts[rows]), np.arange(len(data)), len(data))
    first = np.minimum.reduceat(at, starts)
    fast = (first < len(data)) & ((top > 0) | (counts[rows] == line))
    out[rows[fast]] = mat.indices[first[fast]]
    slow = rows[~fast]
    if len(slow):
        out[slow] = np.asarray(mat[slow].argmax(axis=1)).ravel()
    return out


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` over the last axis, by components (np.cross copies strided inputs; ~8× slower here)."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


#: Vectors rotated per block: numpy's temporaries then stay in cache (~3× faster for millions).
_BLOCK = 16384


def rotate(q: np.ndarray, v: np.ndarray, inverse: bool = False, dtype=np.float64) -> np.ndarray:
    """Rotate vectors ``v (..., 3)`` by unit quaternions ``q (..., 4)`` (w, x, y, z); by q⁻¹ if ``inverse``.

    Leading axes broadcast; returns ``dtype`` (float64 or float32, the precision it computes in)
    of the broadcast shape.
    """
    q, v = np.asarray(q, dtype=dtype), np.asarray(v, dtype=dtype)
    shape = np.broadcast_shapes(q.shape[:-1], v.shape[:-1])
    qf = np.ascontiguousarray(np.broadcast_to(q, shape + (4,))).reshape(-1, 4)
    vf = np.ascontiguousarray(np.broadcast_to(v, shape + (3,))).reshape(-1, 3)
    out = np.empty_like(vf)
    for a in range(0, len(vf), _BLOCK):
        w, u, x = qf[a:a + _BLOCK, :1], qf[a:a + _BLOCK, 1:], vf[a:a + _BLOCK]
        if inverse:
            u = -u
        t = _cross(u, x)
        t *= 2.0
        r = _cross(u, t)
        t *= w
        r += t
        r += x
        out[a:a + _BLOCK] = r
    return out.reshape(shape + (3,))


def dominant_parts(weights, parts: int) -> np.ndarray:
    """(V,) int64 part of largest total weight, the handles of every level folded onto ``parts``.

    Handle ``h`` of a hierarchy's final rig is part ``h mod parts`` (level 0's parts first,
    then each coarser level's, which stand for the same rig joints).
    """
    w = sp.csr_matrix(weights)
    h = w.shape[1]
    fold = sp.csr_matrix((np.ones(h), (np.arange(h), np.arange(h) % parts)), shape=(h, parts))
    return row_argmax(w @ fold)


def part_correspondence(target_vertices, target_parts, source_vertices, source_parts):
    """Nearest source vertex of the same dominant part for every target vertex.

    Parameters
    ----------
    target_vertices : (V_t, 3) float, target_parts : (V_t,) int
    source_vertices : (V_s, 3) float, source_parts : (V_s,) int
        Rest vertices of both characters in a shared frame (unit height), and their
        dominant parts (:func:`dominant_parts`).  A target part that no source
        vertex has falls back to the nearest source vertex of any part.

    Returns
    -------
    index : (V_t,) int64 matched source vertex.
    distance : (V_t,) float64 distance to it.
    """
    xt = np.asarray(target_vertices, dtype=np.float64)
    xs = np.asarray(source_vertices, dtype=np.float64)
    pt, ps = np.asarray(target_parts), np.asarray(source_parts)
    dist, index = np.empty(len(xt)), np.empty(len(xt), dtype=np.int64)
    orphan = ~np.isin(pt, ps)  # parts no source vertex has: nearest of any part
    if orphan.any():
        dist[orphan], index[orphan] = cKDTree(xs).query(xt[orphan])
    for p in np.unique(pt[~orphan]):
        src = np.flatnonzero(ps == p)
        tgt = np.flatnonzero(pt == p)
        dist[tgt], i = cKDTree(xs[src]).query(xt[tgt])
        index[tgt] = src[i]
    return index, dist


def surface_correspondence(target_vertices, target_parts, source_vertices, source_faces, source_parts):
    """Exact closest point on the source surface, among the faces of the same dominant part, of
    every target vertex.

    A source face belongs to every part one of its corners has (so a target vertex near a part's
    border still finds the border's faces); a target part that no source vertex has takes the
    closest point on the whole surface.  Closest points are exact
    (:func:`hmc_usd.geometry.proximity.closest_points`).

    Parameters
    ----------
    target_vertices : (V_t, 3) float, target_parts : (V_t,) int
    source_vertices : (V_s, 3) float, source_faces : (F_s, 3) int, source_parts : (V_s,) int
        Rest meshes in a shared frame (unit height) and dominant parts (:func:`dominant_parts`).

    Returns
    -------
    corners : (V_t, 3) int64
        The source vertices of each target vertex's closest face.
    barycentric : (V_t, 3) float64
        The closest point's weights on them (non-negative, rows sum to 1).
    distance : (V_t,) float64
        Distance to the closest point.
    """
    from .proximity import closest_points

    xt = np.asarray(target_vertices, dtype=np.float64)
    xs = np.asarray(source_vertices, dtype=np.float64)
    fs = np.asarray(source_faces, dtype=np.int64)
    pt, ps = np.asarray(target_parts), np.asarray(source_parts)
    corners = np.empty((len(xt), 3), dtype=np.int64)
    bary = np.empty((len(xt), 3))
    dist = np.empty(len(xt))
    if not len(xt):
        return corners, bary, dist
    face_parts = ps[fs]  # (F, 3)
    orphan = ~np.isin(pt, ps)

    def fill(tgt, faces):
        fi, b, _, d = closest_points(xs, faces, xt[tgt])
        corners[tgt], bary[tgt], dist[tgt] = faces[fi], b, d

    if orphan.any():
        fill(np.flatnonzero(orphan), fs)
    for p in np.unique(pt[~orphan]):
        fill(np.flatnonzero(pt == p), fs[(face_parts == p).any(axis=1)])
    return corners, bary, dist


class SourceDetail:
    """What the source's own part rig misses, in each vertex's blended part frame, any chunk of frames.

    Parameters
    ----------
    rest_vertices : (V, 3) float
        The source's rest mesh.
    weights : (V, H) array or sparse
        The source's part rig weights (the model retargeting the source onto itself).
    rows : (R,) int, optional
        Only these source vertices (the ones some target vertex is matched to).

    The rig's skinning and its quaternion blend are set up once; calling it with the
    frames ``(T, V, 3)`` and the rig's transforms ``(T, H, 4, 4)`` of a chunk returns
    (R, T, 3) float32 ``R̄ᵀ (frames − LBS)``, vertex-major, in the units of the inputs.
    """

    def __init__(self, rest_vertices, weights, rows=None):
        v = np.asarray(rest_vertices, dtype=np.float64)
        w = sp.csr_matrix(weights, dtype=np.float64)
        self.rows = None if rows is None else np.asarray(rows)
        if self.rows is not None:
            v, w = v[self.rows], w[self.rows]
        self._skinning = Skinning(v, w)
        self._blend = QuaternionBlend(w)

    def __call__(self, frames, transforms) -> np.ndarray:
        f = np.asarray(frames)
        if self.rows is not None:
            f = f[:, self.rows]
        m = np.asarray(transforms, dtype=np.float64)
        residual = (f - self._skinning(m)).transpose(1, 0, 2)
        return rotate(self._blend(quaternions(m[..., :3, :3])), residual, inverse=True).astype(np.float32)


def source_detail(rest_vertices, frames, weights, transforms, rows=None) -> np.ndarray:
    """:class:`SourceDetail` of these frames: (R, T, 3) float32 (parameters as there).

    frames : (T, V, 3) float and transforms : (T, H, 4, 4) float, the source's frames (or a
    chunk of them) and its part rig's transforms.
    """
    return SourceDetail(rest_vertices, weights, rows)(frames, transforms)


class DetailTransfer:
    """Per-frame detail offsets for the target, computed a chunk of frames at a time.

    Parameters
    ----------
    local : (R, T, 3) float32
        :func:`source_detail` of the source vertices the target is matched to (vertex-major).
    index : (V_t,) or (V_t, k) int64, gain : (V_t,) float
        Each target vertex's row of ``local`` (or ``k`` rows, blended by ``barycentric``) and
        its attenuation.
    weights : (V_t, H) sparse or array, transforms : (T, H, 4, 4) float
        The target's part rig (its rotations re-pose the detail).
    scale : float
        Target units per unit of ``local`` (the target's height over the source's
        frame unit, e.g. both normalised to unit height).
    distance : (V_t,) float, optional
        The matches' distances (kept for diagnostics, e.g. ``benchmarks/detail_val.py``).
    barycentric : (V_t, k) float, optional
        With a (V_t, k) ``index``: each target vertex's detail is ``Σ_j barycentric[v, j] ·
        local[index[v, j]]`` (its closest source point's, :func:`surface_correspondence`).

    Calling ``detail(start, stop)`` returns (stop − start, V_t, 3) float64 offsets to add
    to the rig's points of those frames.
    """

    def __init__(self, local, index, gain, weights, transforms, scale: float, distance=None, barycentric=None):
        self.local = np.asarray(local, dtype=np.float32)
        index = np.asarray(index, dtype=np.int64)
        self.index = index if index.ndim == 2 else index[:, None]
        if barycentric is None:
            if index.ndim != 1:
                raise ValueError("a (V_t, k) index needs its barycentric weights")
            self.barycentric = np.ones((len(index), 1))
        else:
            self.barycentric = np.asarray(barycentric, dtype=np.float64)
            if self.barycentric.shape != self.index.shape:
                raise ValueError(f"barycentric must be shaped like index {self.index.shape}, "
                                 f"got {self.barycentric.shape}")
        self.gain = np.asarray(gain, dtype=np.float64)
        self.transforms = np.asarray(transforms, dtype=np.float64)
        self.scale = float(scale)
        self.distance = None if distance is None else np.asarray(distance, dtype=np.float64)
        if self.local.ndim != 3 or self.local.shape[1] != len(self.transforms):
            raise ValueError(f"detail must be (R, T, 3) with T = {len(self.transforms)} frames of the target rig, "
                             f"got {self.local.shape}")
        if len(self.index) != len(self.gain) or self.gain.ndim != 1:
            raise ValueError("index and gain must have one entry per target vertex")
        # Only vertices with a non-zero gain are re-posed (across characters of other shapes
        # most are faded to exactly 0).
        self.active = np.flatnonzero(self.gain != 0)
        self._blend = QuaternionBlend(sp.csr_matrix(weights)[self.active], dtype=np.float32)
        # The active vertices in the blend's grouped order: its rows need no reordering.
        self._vertices = self.active[self._blend.order]
        self._rows = self.index[self._vertices]  # (A, k)
        self._weights = self.barycentric[self._vertices].astype(np.float32)  # (A, k)
        self._factor = (self.gain[self._vertices] * self.scale).astype(np.float32)[:, None, None]

    def __call__(self, start: int, stop: int) -> np.ndarray:
        out = np.zeros((stop - start, len(self.gain), 3))
        if not len(self.active):
            return out
        # vertex-major throughout (the blend's own layout): one transpose at the end.  The
        # offsets are small (their float32 rounding is ~1e-7 of the offset), so they turn in float32.
        q = self._blend(quaternions(self.transforms[start:stop, :, :3, :3]), grouped=True)
        d = self._interpolated(self._rows, self._weights, start, stop)
        d = rotate(q, d, dtype=np.float32)
        d *= self._factor
        out[:, self._vertices] = d.transpose(1, 0, 2)
        return out

    def _interpolated(self, rows, weights, start, stop) -> np.ndarray:
        """(A, stop − start, 3) float32 ``Σ_j weights[:, j] · local[rows[:, j], start:stop]``."""
        if rows.shape[1] == 1 and np.all(weights == 1):
            return self.local[rows[:, 0], start:stop]
        d = self.local[rows[:, 0], start:stop] * weights[:, :1, None]
        for j in range(1, rows.shape[1]):
            d += self.local[rows[:, j], start:stop] * weights[:, j:j + 1, None]
        return d

    def magnitude(self) -> float:
        """Largest offset over all frames and vertices (target units)."""
        if self.local.size == 0 or not len(self.active):
            return 0.0
        rows = self.index[self.active]
        if rows.shape[1] == 1:
            row_max = np.linalg.norm(self.local, axis=-1).max(axis=1)  # (R,)
            return float((row_max[rows[:, 0]] * self.gain[self.active]).max() * self.scale)
        weights = self.barycentric[self.active].astype(np.float32)
        best = 0.0
        for a in range(0, len(rows), 4096):  # a block of vertices, every frame
            d = self._interpolated(rows[a:a + 4096], weights[a:a + 4096], 0, self.local.shape[1])
            top = np.linalg.norm(d, axis=-1).max(axis=1) * self.gain[self.active[a:a + 4096]]
            best = max(best, float(top.max()))
        return best * self.scale
