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


def _smoothstep(x: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    if hi <= lo:
        return (x >= lo).to(x.dtype)
    u = ((x - lo) / (hi - lo)).clamp(0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def _swing(a: torch.Tensor, b: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
    """The smallest rotation taking unit direction ``a`` onto ``b``: (..., 3) → (..., 3, 3) (Rodrigues)."""
    v = torch.cross(a, b, dim=-1)
    c = (a * b).sum(-1).clamp(-1.0, 1.0)
    s = v.norm(dim=-1)
    theta = torch.atan2(s, c)
    axis = v / s.clamp_min(eps)[..., None]
    # antiparallel: any axis orthogonal to a
    anti = (s < 1e-6) & (c < 0)
    if anti.any():
        ref = torch.where(a[..., :1].abs() < 0.9, torch.tensor([1.0, 0.0, 0.0], dtype=a.dtype),
                          torch.tensor([0.0, 1.0, 0.0], dtype=a.dtype))
        ortho = torch.cross(a, ref, dim=-1)
        ortho = ortho / ortho.norm(dim=-1, keepdim=True).clamp_min(eps)
        axis = torch.where(anti[..., None], ortho, axis)
    return axis_angle_matrix(axis, theta)


def axis_angle_matrix(axis: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) from unit axes (..., 3) and angles (...) in radians."""
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(axis.shape[:-1] + (3, 3))
    eye = torch.eye(3, dtype=axis.dtype).expand_as(k)
    st, ct = torch.sin(theta)[..., None, None], torch.cos(theta)[..., None, None]
    return eye + st * k + (1.0 - ct) * (k @ k)


def matrix_axis_angle(r: torch.Tensor, eps: float = 1e-9):
    """Axis (..., 3) and angle (...) in [0, π] of rotation matrices (..., 3, 3)."""
    tr = r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2]
    v = torch.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1)
    n = v.norm(dim=-1)  # 2 sin θ
    theta = torch.atan2(n / 2.0, (tr - 1.0) / 2.0)  # exact near 0, unlike acos
    axis = v / n.clamp_min(eps)[..., None]
    near_pi = n < 1e-6
    if near_pi.any():
        # θ ≈ π: the axis is the column of (R + I) / 2 with the largest norm
        b = (r + torch.eye(3, dtype=r.dtype)) / 2.0
        col = b.norm(dim=-2).argmax(-1)
        alt = torch.gather(b, -1, col[..., None, None].expand(b.shape[:-1] + (1,)))[..., 0]
        alt = alt / alt.norm(dim=-1, keepdim=True).clamp_min(eps)
        axis = torch.where(near_pi[..., None], alt, axis)
    return axis, theta


def rest_alignment(source_joints: torch.Tensor, target_joints: torch.Tensor, parents: Sequence[int],
                   dead_zone: tuple = (0.0, 0.0), min_length: float = 0.0, fixed: Sequence[int] = ()) -> torch.Tensor:
    """World rotations ``D_j`` that turn each tree part of the target's rest onto the source's rest.

    A part's rest direction is its bone, joint point q_j → each child's joint point; with
    one child ``D_j`` is the smallest rotation taking the target's bone direction onto the
    source's, with several the rotation that best fits all unit bone directions (Kabsch,
    det +1).  Only bones at least ``min_length`` long in both characters count (a short bone's
    direction is mostly joint-estimate noise); a part with none, like a leaf, takes its
    parent's ``D`` (a root the identity).  Composed on the right of a part's
    rest-relative rotation R_j (``R_j D_j``), the target's bone then points where the
    source's points at every frame: the two characters share the *pose*, whatever rest
    pose each was delivered in.

    ``fixed``: parts that keep the identity (their children still align: a part's D is its
    own bones' rotation, not its parent's).

    ``dead_zone = (lo, hi)`` radians: a rotation of angle θ is scaled to
    ``θ · smoothstep(θ; lo, hi)``, so rests that differ by less than ``lo`` (proportions,
    joint-estimate noise) are treated as the same rest and left alone.

    source_joints, target_joints : (S, J, 3) rest joint points (:func:`joint_points`) in
    each character's own normalised frame (both upright, facing +Z); parents : J entries.
    Returns (S, J, 3, 3).
    """
    J = len(parents)
    if source_joints.shape != target_joints.shape or source_joints.shape[1] != J:
        raise ValueError(f"joints must both be (S, {J}, 3), got {tuple(source_joints.shape)} "
                         f"and {tuple(target_joints.shape)}")
    S = source_joints.shape[0]
    dtype = source_joints.dtype
    out = [None] * J
    children = [[c for c in range(J) if parents[c] == j] for j in range(J)]
    eye = torch.eye(3, dtype=dtype).expand(S, 3, 3)
    for j in range(J):
        inherit = out[parents[j]] if parents[j] >= 0 else eye
        kids = children[j]
        if j in fixed:
            out[j] = eye
            continue
        if not kids:
            out[j] = inherit
            continue
        bs = source_joints[:, kids] - source_joints[:, j:j + 1]  # (S, C, 3)
        bt = target_joints[:, kids] - target_joints[:, j:j + 1]
        ls, lt = bs.norm(dim=-1), bt.norm(dim=-1)
        use = ((ls >= min_length) & (lt >= min_length)).to(dtype)  # (S, C)
        bs = bs / ls.clamp_min(1e-9)[..., None]
        bt = bt / lt.clamp_min(1e-9)[..., None]
        n_use = use.sum(1)  # (S,)
        # one long bone: its swing; several: Kabsch of the long ones; none: the parent's
        first = use.argmax(1)
        pick = torch.arange(S)
        swing = _swing(bt[pick, first], bs[pick, first])
        h = (bt * use[..., None]).transpose(1, 2) @ bs  # (S, 3, 3): Σ t sᵀ over long bones
        u, _, vh = torch.linalg.svd(h)
        d = torch.sign(torch.det(vh.transpose(1, 2) @ u.transpose(1, 2)))
        fix = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
        kabsch = vh.transpose(1, 2) @ fix @ u.transpose(1, 2)
        sel = n_use[:, None, None]
        out[j] = torch.where(sel >= 2, kabsch, torch.where(sel >= 1, swing, inherit))
    rot = torch.stack(out, dim=1)  # (S, J, 3, 3)
    lo, hi = dead_zone
    if hi > 0 or lo > 0:
        axis, theta = matrix_axis_angle(rot)
        rot = axis_angle_matrix(axis, theta * _smoothstep(theta, lo, hi))
    return rot
