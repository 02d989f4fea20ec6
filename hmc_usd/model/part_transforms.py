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
    mass = ws.sum(0)  # (S*P,)
    cen = torch.einsum("nq,bnc->bqc", ws, vertices) / (mass[:, None] + eps)
    s, p = level.n_segments, weights.shape[1]
    return cen.reshape(vertices.shape[0], s, p, 3), mass.reshape(s, p)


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
    rest64, posed64, w64 = rest.double(), posed.double(), weights.double()
    b, n = posed64.shape[:2]
    s, p = level.n_segments, weights.shape[1]
    ws = level.segment_weights(w64)  # (N, S*P)
    mass = ws.sum(0)  # (S*P,)
    denom = mass[:, None] + eps
    c_rest = (ws.T @ rest64) / denom  # (S*P, 3)
    c_posed = torch.einsum("nq,bnc->bqc", ws, posed64) / denom  # (B, S*P, 3)
    # H_j = Σ w (x − c̄)(y − c)^T = Σ w x y^T − m c̄ c^T (one product for every part and segment).
    outer = (rest64[None, :, :, None] * posed64[:, :, None, :]).reshape(b, n, 9)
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
