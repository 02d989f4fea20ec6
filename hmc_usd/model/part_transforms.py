"""Part-level rigid transforms (torch): rotations from 6D, weighted centroids, weighted Kabsch.

A part transform here is ``(R_j, c_j, t_j)``: rotate about the rest centroid
``c_j`` and translate by ``t_j``, ``v ↦ R_j (v − c_j) + c_j + t_j`` (paper eq. 5).
As a 4×4 column-vector matrix: ``[R_j | c_j + t_j − R_j c_j]``.

Packed characters (see graph_tensors) give part tensors a segment axis:
``(B, S, P, ...)``.
"""

from __future__ import annotations

import torch

from .graph_tensors import GraphLevel
from .reduce import fixed_order


def rotation_6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """Continuous 6D rotation (Zhou et al. 2019) ``(..., 6)`` → ``(..., 3, 3)`` by Gram–Schmidt.

    The two 3-vectors become the first two *columns* of R; the third is their cross product.
    """
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = torch.nn.functional.normalize(a1, dim=-1, eps=1e-8)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1, eps=1e-8)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rotation_6d(r: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)`` → ``(..., 6)``: the first two columns."""
    return torch.cat([r[..., :, 0], r[..., :, 1]], dim=-1)


def compose(r: torch.Tensor, c: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``(R (..., 3, 3), c (..., 3), t (..., 3))`` → 4×4 ``[R | c + t − R c]`` ``(..., 4, 4)``."""
    shape = r.shape[:-2]
    m = torch.zeros(*shape, 4, 4, dtype=r.dtype, device=r.device)
    m[..., :3, :3] = r
    m[..., :3, 3] = c + t - (r @ c.unsqueeze(-1)).squeeze(-1)
    m[..., 3, 3] = 1.0
    return m


def part_centroids(vertices: torch.Tensor, weights: torch.Tensor, level: GraphLevel, eps: float = 1e-8):
    """Weighted centroids ``c_j = W_j^T V / |W_j|_1`` per segment.

    vertices : (B, N, 3) ; weights : (N, P) → centroids (B, S, P, 3), mass (S, P) = |W_j|_1.
    """
    ws = level.segment_weights(weights)  # (N, S*P)
    with fixed_order():  # sums over vertices: the same bits for any thread count
        mass = ws.sum(0)  # (S*P,)
        cen = torch.einsum("nq,bnc->bqc", ws, vertices) / (mass[:, None] + eps)
    s, p = level.n_segments, weights.shape[1]
    return cen.reshape(vertices.shape[0], s, p, 3), mass.reshape(s, p)


def _centroids64(rest64, posed64, weights, level: GraphLevel, eps: float):
    """Segment weights (N, S*P), masses (S*P,), rest (S*P, 3) and posed (B, S*P, 3) centroids, float64."""
    ws = level.segment_weights(weights.double())
    with fixed_order():  # sums over vertices: the same bits for any thread count
        mass = ws.sum(0)
        denom = mass[:, None] + eps
        return ws, mass, (ws.T @ rest64) / denom, torch.einsum("nq,bnc->bqc", ws, posed64) / denom


def weighted_centroids(rest: torch.Tensor, posed: torch.Tensor, weights: torch.Tensor, level: GraphLevel,
                       eps: float = 1e-8):
    """The centroids of :func:`weighted_kabsch` without its rotations: (S, P, 3) rest, (B, S, P, 3) posed."""
    _, _, c_rest, c_posed = _centroids64(rest.double(), posed.double(), weights, level, eps)
    s, p = level.n_segments, weights.shape[1]
    return c_rest.reshape(s, p, 3).to(rest.dtype), c_posed.reshape(posed.shape[0], s, p, 3).to(rest.dtype)


def weighted_kabsch(rest: torch.Tensor, posed: torch.Tensor, weights: torch.Tensor, level: GraphLevel, eps: float = 1e-8):
    """Best rigid motion per part from rest to posed vertices, weighted by skinning.

    Minimises ``Σ_i w_ij |R_j (v̄_i − c̄_j) + c_j − v_i|²`` per part j; the SVD
    solution is corrected to a proper rotation (det = +1), never a reflection.
    Computed in float64.  Differentiable through ``torch.linalg.svd`` but its
    gradient is unstable for near-degenerate parts: use it for targets and
    inputs under ``torch.no_grad()``.

    Parameters
    ----------
    rest : (N, 3)
    posed : (B, N, 3)
    weights : (N, P), non-negative
    level : GraphLevel (segments)

    Returns
    -------
    R : (B, S, P, 3, 3)  rotation, identity for parts with no weight
    c_rest : (S, P, 3)  rest centroids
    c_posed : (B, S, P, 3)  posed centroids (so ``t = c_posed − c_rest``)
    """
    dtype = rest.dtype
    rest64, posed64 = rest.double(), posed.double()
    b, n = posed64.shape[:2]
    s, p = level.n_segments, weights.shape[1]
    ws, mass, c_rest, c_posed = _centroids64(rest64, posed64, weights, level, eps)
    # H_j = Σ w (x − c̄)(y − c)^T = Σ w x y^T − m c̄ c^T (one product for every part and segment).
    outer = (rest64[None, :, :, None] * posed64[:, :, None, :]).reshape(b, n, 9)
    with fixed_order():
        cov = torch.einsum("nq,bnk->bqk", ws, outer).reshape(b, -1, 3, 3)
    cov = cov - mass[None, :, None, None] * c_rest[None, :, :, None] * c_posed[:, :, None, :]
    u, _sv, vh = torch.linalg.svd(cov)
    v = vh.transpose(-1, -2)
    d = torch.sign(torch.linalg.det(v @ u.transpose(-1, -2)))
    d = torch.where(d == 0, torch.ones_like(d), d)
    diag = torch.ones(*d.shape, 3, dtype=d.dtype)
    diag[..., 2] = d
    r = v @ (diag[..., :, None] * u.transpose(-1, -2))
    empty = (mass <= eps).view(1, -1, 1, 1)
    r = torch.where(empty, torch.eye(3, dtype=r.dtype).expand_as(r), r)
    return (
        r.reshape(b, s, p, 3, 3).to(dtype),
        c_rest.reshape(s, p, 3).to(dtype),
        c_posed.reshape(b, s, p, 3).to(dtype),
    )


def _nearest_rotation(a: torch.Tensor) -> torch.Tensor:
    """Closest proper rotation (polar factor, det +1) of ``(..., 3, 3)`` matrices."""
    u, _, vh = torch.linalg.svd(a)
    d = torch.sign(torch.linalg.det(u @ vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    diag = torch.ones(*d.shape, 3, dtype=a.dtype)
    diag[..., 2] = d
    return u @ (diag[..., :, None] * vh)


def lbs_fit(rest: torch.Tensor, posed: torch.Tensor, weights: torch.Tensor, level: GraphLevel,
            ridge: float = 1.0, eps: float = 1e-8):
    """Rigid part motions that best reproduce ``posed`` by LBS with ``weights``, fitted jointly.

    Weighted Kabsch fits every part on its own, as if it were a rigid piece;
    where soft weights blend parts, its LBS reconstruction is off by up to a
    few ×10⁻³ of the height.  Here all parts are fitted together, each part's
    map written about its own rest centroid, ``v ↦ A_j (v − c̄_j) + b_j``:

    1. affine least squares ``min Σ_i |Σ_j w_ij (A_j (v̄_i − c̄_j) + b_j) − v_i|²``,
       ridge-regularised towards the Kabsch solution ``(R_j, c_j)``; every
       unknown's ridge is ``ridge`` × its own normal-equation diagonal, so the
       fit does not depend on where the origin is or on which characters are
       packed together.  The ridge trades reconstruction for rotations that
       stay part-like: with the stage-1 weights on the validation pairs,
       ridge 1e-4 / 1 / 10 give rec. PMD 0.15 / 0.21 / 0.28 ×10⁻² (Kabsch 0.30)
       but ret. 3.11 / 2.92 / 2.86 (Kabsch 2.85) — freer rotations absorb
       skinning errors that do not transfer to another character;
    2. each ``A_j`` → its nearest proper rotation ``R_j``;
    3. the ``b_j`` re-fitted jointly for those rotations (same ridge, towards step 1's);
    4. a character whose result reconstructs the batch worse than Kabsch's (parts so
       blended that step 2 breaks the fit) gets Kabsch's.

    Same arguments and returns as :func:`weighted_kabsch` (``t = c_posed − c_rest``,
    ``c_posed = b_j``).  Parts without weight keep Kabsch's answer (identity).
    float64 inside; use under ``torch.no_grad()``.
    """
    dtype = rest.dtype
    r_k, c_rest, c_posed = weighted_kabsch(rest, posed, weights, level, eps)
    b, n = posed.shape[:2]
    s, p = level.n_segments, weights.shape[1]
    q = s * p
    rest64, posed64 = rest.double(), posed.double()
    ws = level.segment_weights(weights.double())  # (N, Q)
    empty = ws.sum(0) <= eps  # (Q,)
    r0 = r_k.reshape(b, q, 3, 3).double()
    c0 = c_rest.reshape(q, 3).double()
    b0 = c_posed.reshape(b, q, 3).double()
    # 1. affine fit; unknowns X (4Q, 3): rows [A_jᵀ; b_jᵀ] per part
    rel = rest64[:, None, :] - c0[None]  # (N, Q, 3) v̄_i − c̄_j
    phi = torch.cat([ws[:, :, None] * rel, ws[:, :, None]], dim=2).reshape(n, 4 * q)
    gram = phi.T @ phi
    diag = gram.diagonal()
    reg = ridge * diag + 1e-12 * diag.mean()
    x0 = torch.cat([r0, b0[..., None]], dim=-1).transpose(-1, -2).reshape(b, 4 * q, 3)
    x = torch.linalg.solve(gram + torch.diag(reg), phi.T @ posed64 + reg[None, :, None] * x0)
    affine = x.reshape(b, q, 4, 3).transpose(-1, -2)  # (B, Q, 3, 4) = [A_j | b_j]
    # 2. rotations
    r = torch.where(empty.view(1, q, 1, 1), r0, _nearest_rotation(affine[..., :3]))
    # 3. centroid images for those rotations
    resid = posed64 - torch.einsum("nq,bqij,nqj->bni", ws, r, rel)
    gram_t = ws.T @ ws
    reg_t = ridge * gram_t.diagonal() + 1e-12 * gram_t.diagonal().mean()
    b1 = affine[..., 3]
    bj = torch.linalg.solve(gram_t + torch.diag(reg_t), ws.T @ resid + reg_t[None, :, None] * b1)
    bj = torch.where(empty.view(1, q, 1), b0, bj)
    # Where parts blend so much that the affine maps are far from rigid (e.g. an untrained
    # skinning predictor), their nearest rotations can fit worse than Kabsch: keep whichever
    # reconstructs a character better over the whole batch of frames.
    def recon_error(rot, cen):
        v = torch.einsum("nq,bqij,nqj->bni", ws, rot, rel) + torch.einsum("nq,bqi->bni", ws, cen)
        e = (v - posed64).norm(dim=-1)  # (B, N)
        return torch.einsum("bn,ns->s", e, ws.reshape(n, s, p).sum(2))  # per segment
    worse = recon_error(r, bj) > recon_error(r0, b0)  # (S,)
    if bool(worse.any()):
        seg = worse.repeat_interleave(p)  # (Q,)
        r = torch.where(seg.view(1, q, 1, 1), r0, r)
        bj = torch.where(seg.view(1, q, 1), b0, bj)
    return (r.reshape(b, s, p, 3, 3).to(dtype), c_rest, bj.reshape(b, s, p, 3).to(dtype))
