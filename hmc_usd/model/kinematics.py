"""Part kinematics (torch): joint points between parts and forward kinematics of part centroids.

Used by HMC's ``translation="fk"`` mode (see :mod:`hmc_usd.model.hmc`).  The
first J parts form a tree (``parents[j] < j``, -1 for a root): the training
rig's joint hierarchy, which the joint cross-entropy pins part j to.  A
part's posed centroid then follows from the rotations of the parts above it
and the *target's own* joint points, instead of being copied from the
source, so a longer thigh carries the shin further.

A part transform is ``v ↦ R_j (v − c_j) + c_j + t_j`` (paper eq. 5); the
joint between part j and its parent p is ``q_j``.  Forward kinematics::

    root r:   q'_r = q_r + d              (d: the root's travel)
    child j:  q'_j = c'_p + R_p (q_j − c_p)
    every j:  c'_j = q'_j + R_j (c_j − q_j),   t_j = c'_j − c_j

Packed characters give every tensor a segment axis S (see graph_tensors).
"""

from __future__ import annotations

from typing import Sequence

import torch

from .graph_tensors import GraphLevel
from .reduce import fixed_order


def check_parents(parents: Sequence[int], parts: int) -> tuple:
    """Validate a part tree: J ≤ parts entries, ``-1 ≤ parents[j] < j``, at least one root."""
    parents = tuple(int(p) for p in parents)
    if not parents:
        raise ValueError("part_parents is empty")
    if len(parents) > parts:
        raise ValueError(f"part_parents has {len(parents)} entries, the model has {parts} parts")
    for j, p in enumerate(parents):
        if not -1 <= p < j:
            raise ValueError(f"part_parents[{j}] = {p}: parents must come first (-1 for a root)")
    return parents


def joint_points(rest: torch.Tensor, weights: torch.Tensor, level: GraphLevel, parents: Sequence[int],
                 eps: float = 1e-6, logits: torch.Tensor | None = None) -> torch.Tensor:
    """Rest joint point of every tree part with its parent.

    ``q_j = Σ_i w_ij w_ip v̄_i / Σ_i w_ij w_ip`` — where part j's and its parent's
    skinning overlap (for LBS weights, around the joint).  A root's joint point
    (its pivot) is the mean of its children's; a root without children uses its
    centroid.  Parts with no overlap fall back to the mean of the two centroids.

    With ``logits`` g (N, J) — the learned joint regressor — each overlap weight
    is scaled by ``exp(g_ij − max_segment g_j)``: g = 0 is the plain estimate.

    rest : (N, 3); weights : (N, P); parents : J entries → (S, J, 3).
    """
    s, p = level.n_segments, weights.shape[1]
    w = level.segment_weights(weights).reshape(-1, s, p)  # (N, S, P)
    with fixed_order():  # sums over vertices: the same bits for any thread count
        mass = w.sum(0)  # (S, P)
        cent = torch.einsum("nsp,nc->spc", w, rest) / (mass[..., None] + eps)
    J = len(parents)
    child = [j for j in range(J) if parents[j] >= 0]
    q = cent[:, :J].clone()
    if child:
        par = [parents[j] for j in child]
        ov = w[:, :, child] * w[:, :, par]  # (N, S, C)
        if logits is not None:
            g = logits[:, child]
            # stable per character; the shipped heads give |g| < 13 on the validation characters,
            # so exp(g − max) ≥ e^-26 stays far from float32 underflow
            g = g - level.broadcast(level.segment_max(g[None]))[0]
            ov = ov * torch.exp(g)[:, None, :]
        mid = 0.5 * (cent[:, child] + cent[:, par])
        with fixed_order():
            q_child = (torch.einsum("nsk,nc->skc", ov, rest) + eps * mid) / (ov.sum(0)[..., None] + eps)
        q[:, child] = q_child
    for r in (j for j in range(J) if parents[j] < 0):
        kids = [i for i, j in enumerate(child) if parents[j] == r]
        if kids:
            q[:, r] = q_child[:, kids].mean(1)
    return q


def forward_kinematics(rotations: torch.Tensor, centroids: torch.Tensor, joints: torch.Tensor,
                       parents: Sequence[int], root_travel: torch.Tensor) -> torch.Tensor:
    """Posed centroids of the tree parts.

    rotations : (B, S, P, 3, 3) part rotations (world rotation change of each part)
    centroids : (S, P, 3) rest centroids c_j
    joints : (S, J, 3) rest joint points q_j (:func:`joint_points`)
    parents : J entries
    root_travel : (B, S, 3) displacement d of every root's joint point

    Returns (B, S, J, 3) posed centroids c'_j.
    """
    J = len(parents)
    posed = [None] * J
    for j in range(J):
        p = parents[j]
        q = joints[:, j]
        if p < 0:
            q_posed = q + root_travel
        else:
            q_posed = posed[p] + (rotations[:, :, p] @ (q - centroids[:, p])[..., None])[..., 0]
        posed[j] = q_posed + (rotations[:, :, j] @ (centroids[:, j] - q)[..., None])[..., 0]
    return torch.stack(posed, dim=2)


def pivot_displacement(rotations: torch.Tensor, centroids: torch.Tensor, posed_centroids: torch.Tensor,
                       joints: torch.Tensor, root: int) -> torch.Tensor:
    """How far the root's joint point moves under the root part's rigid motion: (B, S, 3).

    rotations (B, S, P, 3, 3), centroids (S, P, 3), posed_centroids (B, S, P, 3), joints (S, J, 3).
    """
    q = joints[:, root]
    moved = posed_centroids[:, :, root] + (rotations[:, :, root] @ (q - centroids[:, root])[..., None])[..., 0]
    return moved - q
