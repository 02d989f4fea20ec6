"""Training losses of HMC (paper §3.4), adapted where the paper is ambiguous.

All vertex quantities are in the normalised frame (unit height).

* :func:`level_weights` — varied level weights: the coarse levels' total weight
  goes linearly from α = 0.6 to β = 0.4 with training progress x/x_max
  (eqs. 11–12); level 0 gets the rest.  With K > 1 the coarse weight is split
  equally over levels 1..K (the paper leaves α_k per level open).  w/o var:
  ``varied=False`` uses the constant (α + β)/2.
* :func:`retarget_level_loss` — L_ret^(k): mean per-vertex L1 (Σ over xyz)
  plus L1 on the level's own part transforms J^(k): rotation-matrix entries
  and posed centroids.  The ground-truth J^(k) comes from the ground-truth
  level-k pose by weighted Kabsch with the *predicted* target skinning
  (detached), as the paper's J definition (eq. 5) implies.
* Skinning similarity (L_sk), three terms; the paper's KL over "W_j" between
  meshes with different vertices is not defined literally, so:
  - :func:`skinning_level_kl` (the paper's cross-resolution term): per fine
    vertex, KL(W^(k)_i ‖ (A_inv^(k) W^(k+1))_i) over parts — part j means the
    same body region at every level, which the concatenated handles rely on.
  - :func:`skinning_pair_kl` (source ↔ target): with ground-truth joint
    skinning G of both characters (paired data share a skeleton), the part
    profile of each joint, q(j | g) = Σ_i G_ig W_ij / Σ_i G_ig, must agree:
    KL(q_T(·|g) ‖ q_S(·|g)), averaged with the target's joint masses.  Without
    G, the parts' vertex-mass fractions are compared instead.
  - :func:`skinning_gt_kl` (prediction ↔ ground truth, when G is known): each
    part's vertex distribution W_j/|W_j|_1 against the most similar GT joint's
    (cosine of the columns), KL(W_j ‖ Ḡ_j*).
* :func:`edge_length_loss` — L_rig: mean |‖ṽ_a − ṽ_b‖ − ‖v̄_a − v̄_b‖| over mesh edges.
* :func:`cycle_loss` — one direction of L_cyc: A → B → A at every level.
* :func:`joint_position_loss`, :func:`joint_pair_loss` (our additions) — the joint regressor's
  targets: each character's joint points against its rig's, and the difference of two
  characters' errors, which is what FK translations see.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .graph_tensors import GraphLevel
from .part_transforms import weighted_kabsch

_EPS = 1e-8


def level_weights(progress: float, levels: int, alpha: float = 0.6, beta: float = 0.4, varied: bool = True) -> list:
    """Per-level loss weights ``[w_0, w_1..w_K]`` (sum 1) at training progress x/x_max ∈ [0, 1]."""
    if levels == 0:
        return [1.0]
    x = min(max(float(progress), 0.0), 1.0)
    coarse = alpha + x * (beta - alpha) if varied else 0.5 * (alpha + beta)
    if not 0.0 <= coarse < 1.0:
        raise ValueError(f"coarse level weight must be in [0, 1), got {coarse}")
    return [1.0 - coarse] + [coarse / levels] * levels


def vertex_l1(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Mean over batch and vertices of Σ_xyz |pred − gt|; (B, N, 3) each."""
    return (pred - gt).abs().sum(-1).mean()


@torch.no_grad()
def gt_part_transforms(level: GraphLevel, gt_pose: torch.Tensor, weights: torch.Tensor):
    """Ground-truth J^(k): R (B, S, P, 3, 3), posed centroids (B, S, P, 3), part mass (S, P)."""
    r, _c_rest, c_posed = weighted_kabsch(level.rest, gt_pose, weights.detach(), level)
    mass = level.segment_weights(weights.detach()).sum(0).reshape(level.n_segments, -1)
    return r, c_posed, mass


def transform_l1(rot, posed_centroids, gt_rot, gt_centroids, mass, min_mass: float = 1e-3) -> torch.Tensor:
    """Mean over parts with ``mass > min_mass`` of Σ|R − R_gt| + Σ|c − c_gt|."""
    keep = (mass > min_mass).to(rot.dtype)[None]  # (1, S, P)
    per = (rot - gt_rot).abs().sum((-1, -2)) + (posed_centroids - gt_centroids).abs().sum(-1)
    return (per * keep).sum() / (keep.sum() * rot.shape[0]).clamp_min(1.0)


def retarget_level_loss(out_level, level: GraphLevel, gt_pose: torch.Tensor):
    """L_ret^(k) terms (vertex L1, transform L1) of one level; the transform term is 0 without own handles."""
    lv = vertex_l1(out_level.vertices, gt_pose)
    if out_level.rotations is None:
        return lv, lv.new_zeros(())
    gt_r, gt_c, mass = gt_part_transforms(level, gt_pose, out_level.weights)
    return lv, transform_l1(out_level.rotations, out_level.posed_centroids, gt_r, gt_c, mass)


def edge_length_loss(pred: torch.Tensor, level: GraphLevel) -> torch.Tensor:
    """L_rig of one level: mean over batch and mesh edges of | |ṽ_a − ṽ_b| − |v̄_a − v̄_b| |."""
    a, b = level.edges[:, 0], level.edges[:, 1]
    rest_len = (level.rest[a] - level.rest[b]).norm(dim=-1)
    pred_len = (pred[:, a] - pred[:, b]).norm(dim=-1)
    return (pred_len - rest_len).abs().mean()


def _kl_rows(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Row-wise KL(p ‖ q) of non-negative rows (normalised here): (..., C) → (...)."""
    p = p / (p.sum(-1, keepdim=True) + _EPS)
    q = q / (q.sum(-1, keepdim=True) + _EPS)
    return (p * (torch.log(p + _EPS) - torch.log(q + _EPS))).sum(-1)


def skinning_level_kl(w_fine: torch.Tensor, fine_level: GraphLevel, w_coarse: torch.Tensor) -> torch.Tensor:
    """Mean over fine vertices of KL(W^(k)_i ‖ (A_inv^(k) W^(k+1))_i); (N_k, P), (N_{k+1}, P)."""
    return _kl_rows(w_fine, fine_level.a_inv @ w_coarse).mean()


def _profiles(weights, level, joints):
    """Per segment and joint: joint mass (S, J) and part profile q(· | g) (S, J, P)."""
    gs = level.segment_weights(joints)  # (N, S*J)
    mass = gs.sum(0)
    prof = (gs.T @ weights) / (mass[:, None] + _EPS)
    s = level.n_segments
    return mass.reshape(s, -1), prof.reshape(s, joints.shape[1], -1)


def skinning_pair_kl(w_source, source_level, w_target, target_level, joints_source=None, joints_target=None):
    """Source ↔ target skinning similarity (see module docstring); returns a scalar.

    w_source (N_S, P), w_target (N_T, P); joints_* (N, J) ground-truth joint skinning with the
    same joint order on both sides (zero columns allowed), or None for the part-mass fallback.
    """
    if joints_source is None or joints_target is None:
        ms = source_level.segment_weights(w_source).sum(0).reshape(source_level.n_segments, -1)
        mt = target_level.segment_weights(w_target).sum(0).reshape(target_level.n_segments, -1)
        return _kl_rows(mt, ms).mean()
    mass_t, prof_t = _profiles(w_target, target_level, joints_target)
    mass_s, prof_s = _profiles(w_source, source_level, joints_source)
    present = ((mass_t > _EPS) & (mass_s > _EPS)).to(w_target.dtype)
    wt = mass_t * present
    kl = _kl_rows(prof_t, prof_s)  # (S, J)
    return ((kl * wt).sum(-1) / (wt.sum(-1) + _EPS)).mean()


def skinning_gt_kl(weights: torch.Tensor, level: GraphLevel, joints: torch.Tensor, min_mass: float = 1e-3):
    """Each part's vertex distribution vs the most similar GT joint's: mean KL(W_j ‖ G_j*) over parts.

    weights (N, P) predicted; joints (N, J) ground-truth joint skinning.
    """
    ws = level.segment_weights(weights)  # (N, S*P)
    gs = level.segment_weights(joints.to(weights.dtype))  # (N, S*J)
    s, p, j = level.n_segments, weights.shape[1], joints.shape[1]
    with torch.no_grad():
        wn = torch.nn.functional.normalize(ws, dim=0)
        gn = torch.nn.functional.normalize(gs, dim=0)
        cos = (wn.T @ gn).reshape(s, p, s, j)
        own = torch.arange(s)
        cos = cos[own, :, own, :]  # (S, P, J): only joints of the same character
        best = cos.argmax(-1)  # (S, P)
        cols = (own[:, None] * j + best).reshape(-1)  # (S*P,) columns of gs
    p_cols = ws.T  # (S*P, N)
    q_cols = gs.T[cols]
    kl = _kl_rows(p_cols, q_cols)  # (S*P,)
    keep = (ws.sum(0) > min_mass).to(kl.dtype)
    return (kl * keep).sum() / keep.sum().clamp_min(1.0)


def cycle_loss(model, a_enc, a_poses: list, b_enc) -> torch.Tensor:
    """One direction of L_cyc: retarget A's poses to B, back to A, L1 against A's poses at every level.

    a_enc, b_enc : CharacterEncoding (model.encode); a_poses : list of (B, N_k, 3) per level
    (model.pose_pyramid).  Call it with (S, T) and (T, S) for the paper's symmetric sum.
    """
    there = model.retarget(a_enc, a_poses, b_enc)
    back = model.retarget(b_enc, [o.vertices for o in there.levels], a_enc)
    return sum(vertex_l1(o.vertices, p) for o, p in zip(back.levels, a_poses))


@dataclass
class LossWeights:
    """Multipliers of the loss terms (defaults are our choice; the paper gives none)."""

    transform: float = 1.0
    skinning: float = 0.1
    rigidity: float = 1.0
    alpha: float = 0.6
    beta: float = 0.4
    varied: bool = True


def hmc_loss(model, out, source_enc, target_enc, gt_pose, progress: float, weights: LossWeights | None = None,
             joints_source=None, joints_target=None):
    """Paired-data loss of one batch; returns (total scalar, dict of detached terms).

    out : HMCOutput of ``model.retarget(source_enc, pose, target_enc)``; gt_pose : (B, N0_T, 3)
    ground-truth target pose (or one per level).  joints_* : optional lists (per level) of
    ground-truth joint skinning (N_k, J) for the source / target.
    """
    lw = weights or LossWeights()
    levels = target_enc.levels
    gts = model.pose_pyramid(levels, gt_pose)
    wl = level_weights(progress, len(levels) - 1, lw.alpha, lw.beta, lw.varied)
    terms = {}
    total = 0.0
    for k, (o, g) in enumerate(zip(out.levels, gts)):
        lv, lj = retarget_level_loss(o, levels[k], g)
        rig = edge_length_loss(o.vertices, levels[k])
        total = total + wl[k] * (lv + lw.transform * lj) + lw.rigidity * rig
        terms[f"vert{k}"], terms[f"trans{k}"], terms[f"rig{k}"] = lv.detach(), lj.detach(), rig.detach()
    sk = 0.0
    for k in range(len(levels)):
        wt, wsrc = target_enc.weights[k], source_enc.weights[k]
        if wt is None:
            continue
        js = joints_source[k] if joints_source is not None else None
        jt = joints_target[k] if joints_target is not None else None
        sk = sk + skinning_pair_kl(wsrc, source_enc.levels[k], wt, levels[k], js, jt)
        if jt is not None:
            sk = sk + skinning_gt_kl(wt, levels[k], jt) + skinning_gt_kl(wsrc, source_enc.levels[k], js)
        if k + 1 < len(levels) and target_enc.weights[k + 1] is not None:
            sk = sk + skinning_level_kl(wt, levels[k], target_enc.weights[k + 1])
            sk = sk + skinning_level_kl(wsrc, source_enc.levels[k], source_enc.weights[k + 1])
    if not isinstance(sk, float):
        total = total + lw.skinning * sk
        terms["skin"] = sk.detach()
    terms["total"] = total.detach()
    return total, terms


def skinning_joint_ce(weights: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of the predicted parts against ground-truth joints, part j ↔ joint j.

    weights : (N, P) predicted skinning (rows sum to 1); joints : (N, J) ground-truth
    joint skinning with J ≤ P.  Our addition (training data share one rig): it pins
    part j to joint j, so source and target parts correspond from the first steps
    instead of only after the permutation-free KL terms agree.  Parts J..P-1 stay free.
    """
    n, p = weights.shape
    if joints.shape[0] != n or joints.shape[1] > p:
        raise ValueError(f"joints must be (N={n}, J<={p}), got {tuple(joints.shape)}")
    w = weights[:, : joints.shape[1]].clamp_min(_EPS)
    return -(joints * w.log()).sum(-1).mean()


def joint_position_loss(predicted: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
    """Mean distance of the rest joint points from the rig's joints (the joint regressor's target).

    predicted, joints : (S, J, 3), normalised units (unit height).  Our addition: FK
    translations run through these points, and the plain skinning-overlap estimate
    is off by 2.4 % of the height on the validation characters (stage-2 weights).
    """
    if predicted.shape != joints.shape:
        raise ValueError(f"joint points {tuple(predicted.shape)} vs rig joints {tuple(joints.shape)}")
    return (predicted - joints).norm(dim=-1).mean()


def joint_pair_loss(predicted_s: torch.Tensor, joints_s: torch.Tensor,
                    predicted_t: torch.Tensor, joints_t: torch.Tensor) -> torch.Tensor:
    """Mean distance between two characters' joint-point errors, ``‖(q̂_T − q_T) − (q̂_S − q_S)‖``.

    predicted_*, joints_* : (S, J, 3), normalised units (unit height); the two characters of a
    pair.  Our addition: FK translations are FK(target joints) − FK(source joints) with the same
    rotations (hmc.py), so an error both characters share cancels and only their difference
    moves the target's parts: rig joints for both characters help far more than for either one
    alone, and fitting the joint heads to :func:`joint_position_loss` lowered the joint error
    while PMD rose (figures in docs/experiments.md).
    """
    if not (predicted_s.shape == joints_s.shape == predicted_t.shape == joints_t.shape):
        raise ValueError(f"joint points {tuple(predicted_s.shape)}, {tuple(predicted_t.shape)} vs rig joints "
                         f"{tuple(joints_s.shape)}, {tuple(joints_t.shape)}")
    return ((predicted_t - joints_t) - (predicted_s - joints_s)).norm(dim=-1).mean()
