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
* the regressor is the mean of the two sides.

Because each side's weights sum to 1 and reproduce the head, the regressed joint is exact
when the vertices of each side move rigidly with their bone (the head is where the parent
and the child transform agree), and close under smooth skinning.  Units follow the vertices.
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


def joint_regressor(vertices, weights, bind_world, parents, joint_names, joints=ARM_JOINTS, k: int = 24,
                    ridge: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Fixed vertex combinations reproducing ``joints``' bind heads from the rest ``vertices``.

    Parameters
    ----------
    vertices : (V, 3) rest vertices; weights : (V, J) skin weights; bind_world : (J, 4, 4) bind transforms
        (heads in the vertices' units); parents : (J,); joint_names : list (J)
    joints : names to regress; k : vertices per side

    Returns
    -------
    index : (N, 8k) int64 vertex ids, weight : (N, 8k) float64 (rows sum to 1; unused slots have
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
    out_i = np.zeros((len(joints), 8 * k), np.int64)
    out_w = np.zeros((len(joints), 8 * k))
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
        col = 0
        for ids, a in sides:
            out_i[n_i, col:col + len(ids)] = ids
            out_w[n_i, col:col + len(ids)] = a / len(sides)
            col += len(ids)
    return out_i, out_w


def regress(points, index, weight) -> np.ndarray:
    """(…, V, 3) points → (…, N, 3) regressed joints (see :func:`joint_regressor`)."""
    p = np.asarray(points, np.float64)
    return np.einsum("nk,...nkc->...nc", np.asarray(weight, np.float64), p[..., np.asarray(index), :])
