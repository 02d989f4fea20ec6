"""Joint regressors: each joint as a fixed affine combination of nearby rest vertices.

The arm-bone direction metric (:func:`hmc_usd.eval.metrics.arm_direction_errors`) measures a
result's upper arm through *its own* joints; a retargeting result has vertices only, so each
joint is regressed from them with weights fixed on the rest mesh:

* for joint ``j`` with parent ``p``: the ``k`` rest vertices nearest to ``j``'s head among
  those skinned to ``j`` with weight ≥ 0.9 (child side; ≥ 0.5 when there are fewer than ``k``),
  and the same for ``p`` (parent side), one vertex per distinct position (2k or 4k when the
  k nearest are coplanar);
* on each side, weights ``a`` (summing to 1) with ``Σ aᵢ vᵢ`` equal to the head exactly: the
  inverse-distance prior corrected by the minimum-norm change that satisfies the four affine
  constraints;
* the regressor is the mean of the two sides;
* ``fit_poses`` > 0 (default 48): refined on that many random poses of the character's own rig
  (local rotations up to 45° at every joint, posed by its own skinning): the weights on the same
  vertices closest to that prior which minimise the squared error to the true posed heads, still
  reproducing the rest head exactly and summing to 1.

Because each side's weights sum to 1 and reproduce the head, the geometric regressor is exact
when the vertices of each side move rigidly with their bone (the head is where the parent and
the child transform agree); the pose fit makes it close under smooth skinning too (arm
direction through regressed joints on the character's own LBS: ~0.2–0.5° median against
~2° without it).  Units follow the vertices.
"""

from __future__ import annotations

import numpy as np

#: The joints of the arm-bone direction metric: (shoulder, elbow) per arm, CMU names.
ARM_JOINTS = ("LeftArm", "LeftForeArm", "RightArm", "RightForeArm")


def _side_weights(v: np.ndarray, head: np.ndarray, ridge: float) -> np.ndarray:
    d = np.linalg.norm(v - head, axis=1)
    a0 = 1.0 / (d + d.mean() * 0.1 + 1e-12)
    a0 /= a0.sum()
    c = np.vstack([v.T, np.ones(len(v))])  # (4, k)
    r = np.r_[head, 1.0] - c @ a0
    scale = float(np.trace(c @ c.T)) / 4
    return a0 + c.T @ np.linalg.solve(c @ c.T + ridge * scale * np.eye(4), r)


def _fit_samples(v, w, bind_world, parents, joint_names, count: int, seed: int):
    """(S, V, 3) posed vertices and (S, J, 3) posed heads of ``count`` random poses of the character's own rig."""
    from hmc_usd.geometry.lbs import lbs

    from .dataset import forward_world
    from .poses import delta_from_local, root_index

    rng = np.random.default_rng(seed)
    j_count = len(parents)
    rv = rng.normal(size=(count, j_count, 3))
    rv *= np.radians(45.0) * rng.random((count, j_count, 1)) ** (1 / 3) / np.linalg.norm(rv, axis=-1, keepdims=True)
    delta = delta_from_local(rv, bind_world, parents)
    world = forward_world(delta, np.zeros((count, 3)), np.asarray(bind_world, np.float64), parents,
                          root_index(joint_names), 1.0)
    posed = lbs(v, w, world @ np.linalg.inv(bind_world)[None])
    return posed, world[:, :, :3, 3]


def _refine(v_rest, posed, heads, head0, a_geo, rel_ridge: float = 1e-5) -> np.ndarray:
    """Weights on the same vertices: min Σ_s ‖P_sᵀ a − J_s‖² + λ‖a − a_geo‖², exact at rest, Σ a = 1."""
    k = len(a_geo)
    m = np.einsum("skc,slc->kl", posed, posed)
    b = np.einsum("skc,sc->k", posed, heads)
    lam = rel_ridge * np.trace(m) / k
    c = np.vstack([v_rest.T, np.ones(k)])  # (4, k)
    kkt = np.zeros((k + 4, k + 4))
    kkt[:k, :k] = 2 * (m + lam * np.eye(k))
    kkt[:k, k:] = c.T
    kkt[k:, :k] = c
    rhs = np.r_[2 * (b + lam * a_geo), head0, 1.0]
    sol = np.linalg.lstsq(kkt, rhs, rcond=None)[0]
    return sol[:k]


def joint_regressor(vertices, weights, bind_world, parents, joint_names, joints=ARM_JOINTS, k: int = 24,
                    ridge: float = 1e-9, fit_poses: int = 48, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Fixed vertex combinations reproducing ``joints``' bind heads from the rest ``vertices``.

    Parameters
    ----------
    vertices : (V, 3) rest vertices; weights : (V, J) skin weights; bind_world : (J, 4, 4) bind transforms
        (heads in the vertices' units); parents : (J,); joint_names : list (J)
    joints : names to regress; k : vertices per side
    fit_poses : random poses for the refinement (0: the geometric regressor alone); seed : their seed

    Returns
    -------
    index : (N, 10k) int64 vertex ids, weight : (N, 10k) float64 (rows sum to 1; unused slots have
        weight 0; a side takes 2k or 4k vertices when its k nearest are coplanar); ``(weight[..., None] * points[index]).sum(-2)`` regresses
        the joints from any (…, V, 3) points in the rest's vertex order.

    Raises
    ------
    ValueError
        When a joint has no vertex skinned mostly to it or to its parent.
    """
    v = np.asarray(vertices, np.float64)
    w = np.asarray(weights, np.float64)
    names = list(joint_names)
    dom = np.argmax(w, axis=1)
    samples = None
    out_i = np.zeros((len(joints), 10 * k), np.int64)
    out_w = np.zeros((len(joints), 10 * k))
    for n_i, name in enumerate(joints):
        j = names.index(name)
        p = int(parents[j])
        head = np.asarray(bind_world)[j, :3, 3]
        sides = []
        for bone in (j, p):
            ids = np.array([], np.int64)
            for thr in (0.9, 0.5):  # vertices that move (almost) rigidly with the bone first
                ids = np.flatnonzero((dom == bone) & (w[:, bone] >= thr))
                # one vertex per position (split / flat-shaded meshes repeat positions)
                _, first = np.unique(np.round(v[ids], 6), axis=0, return_index=True)
                ids = ids[np.sort(first)]
                if len(ids) >= k:
                    break
            if len(ids) < 4:
                continue
            order = ids[np.argsort(np.linalg.norm(v[ids] - head, axis=1))]
            for kk in (k, 2 * k, 4 * k):
                near = order[:kk]
                # widen until the candidates span 3-D (the nearest ones of a box side are coplanar)
                sv = np.linalg.svd(v[near] - v[near].mean(0), compute_uv=False)
                if len(near) >= 4 and sv[-1] > 1e-3 * sv[0]:
                    break
            sides.append((near, _side_weights(v[near], head, ridge)))
        if not sides:
            raise ValueError(f"joint {name}: no vertex is skinned mostly to it or its parent")
        ids = np.concatenate([i for i, _ in sides])
        a = np.concatenate([a / len(sides) for _, a in sides])
        if fit_poses:
            # the fit may also use the blended vertices around the joint (prior weight 0)
            near = np.flatnonzero(w[:, j] + (w[:, p] if p >= 0 else 0) >= 0.3)
            _, first = np.unique(np.round(v[near], 6), axis=0, return_index=True)
            near = near[np.sort(first)]
            near = near[np.argsort(np.linalg.norm(v[near] - head, axis=1))[:2 * k]]
            extra = np.setdiff1d(near, ids)
            ids = np.concatenate([ids, extra])
            a = np.concatenate([a, np.zeros(len(extra))])
            if samples is None:
                samples = _fit_samples(v, w, np.asarray(bind_world, np.float64), parents, names, fit_poses, seed)
            a = _refine(v[ids], samples[0][:, ids], samples[1][:, j], head, a)
        out_i[n_i, :len(ids)] = ids
        out_w[n_i, :len(ids)] = a
    return out_i, out_w


def regress(points, index, weight) -> np.ndarray:
    """(…, V, 3) points → (…, N, 3) regressed joints (see :func:`joint_regressor`)."""
    p = np.asarray(points, np.float64)
    return np.einsum("nk,...nkc->...nc", np.asarray(weight, np.float64), p[..., np.asarray(index), :])
