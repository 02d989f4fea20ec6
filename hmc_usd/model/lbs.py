"""Linear blend skinning with rigid part handles (torch, differentiable).

``v'_i = Σ_h w_ih (R_h (v̄_i − c_h) + c_h + t_h) = Σ_h w_ih M_h v̄_i`` with
``M_h = [R_h | c_h + t_h − R_h c_h]`` (see part_transforms.compose).  The 3×4
matrices are blended per vertex by one dense product (weights spread over the
packed segments), then applied: no per-part loop.
"""

from __future__ import annotations

import torch

from .graph_tensors import GraphLevel


def lbs(rest: torch.Tensor, weights: torch.Tensor, transforms: torch.Tensor, level: GraphLevel | None = None) -> torch.Tensor:
    """Skin rest vertices with per-handle transforms.

    Parameters
    ----------
    rest : (N, 3) or (B, N, 3)
        Rest vertices (a batch of rest positions is allowed, e.g. lifted meshes).
    weights : (N, H)
        Rows should sum to 1 (not enforced).
    transforms : (B, S, H, 4, 4) or (B, H, 4, 4)
        Rest → posed transform of each handle, per packed segment S.
    level : GraphLevel, needed when S > 1 (which segment each vertex is in).

    Returns
    -------
    posed : (B, N, 3)
    """
    if transforms.dim() == 4:
        transforms = transforms.unsqueeze(1)
    b, s, h = transforms.shape[:3]
    if weights.shape[1] != h:
        raise ValueError(f"weights have {weights.shape[1]} handles, transforms {h}")
    if s > 1 and (level is None or level.n_segments != s):
        raise ValueError(f"{s} segments in transforms need the matching packed GraphLevel")
    ws = level.segment_weights(weights) if s > 1 else weights  # (N, S*H)
    blended = torch.einsum("nq,bqk->bnk", ws, transforms[..., :3, :].reshape(b, s * h, 12)).reshape(b, -1, 3, 4)
    if rest.dim() == 2:
        rest = rest.unsqueeze(0)
    return (blended[..., :3] @ rest.unsqueeze(-1)).squeeze(-1) + blended[..., 3]


def lbs_naive(rest: torch.Tensor, weights: torch.Tensor, transforms: torch.Tensor, seg_id=None) -> torch.Tensor:
    """Slow reference for :func:`lbs`: loops over batch, vertices and handles."""
    if transforms.dim() == 4:
        transforms = transforms.unsqueeze(1)
    b, _s, h = transforms.shape[:3]
    n = weights.shape[0]
    out = torch.zeros(b, n, 3, dtype=rest.dtype)
    for bi in range(b):
        for i in range(n):
            s = 0 if seg_id is None else int(seg_id[i])
            v = rest[i] if rest.dim() == 2 else rest[bi, i]
            for j in range(h):
                m = transforms[bi, s, j]
                out[bi, i] += weights[i, j] * (m[:3, :3] @ v + m[:3, 3])
    return out
