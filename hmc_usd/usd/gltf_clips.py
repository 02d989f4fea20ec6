"""The clips of a glTF character as SkelAnimations (:mod:`hmc_usd.usd.from_gltf`'s animation half).

Each clip is sampled at the plan's fps on integer frames.  SkelAnimation holds translations and
rotations as float32 and scales as half floats: each joint's translation is solved against its
ancestors' rounded values (:func:`quantised_pose`), so joint origins land where glTF puts them and
only a bone's own frame carries a scale half floats cannot hold.
"""

from __future__ import annotations

import numpy as np

from .. import gltf as G

__all__ = ["author_clip", "quantised_pose"]


def author_clip(stage, path: str, plan, c: int):
    """Author clip ``c`` of ``plan`` (an :class:`~hmc_usd.usd.from_gltf.ImportPlan`) as a SkelAnimation at ``path``."""
    from pxr import Gf, UsdSkel, Vt

    clip = plan.char.clips[c]
    joints = plan.animated[c]
    anim = UsdSkel.Animation.Define(stage, path)
    anim.CreateJointsAttr([plan.joint_paths[j] for j in joints])
    tr, ro, sc = anim.CreateTranslationsAttr(), anim.CreateRotationsAttr(), anim.CreateScalesAttr()
    if not joints:
        tr.Set(Vt.Vec3fArray()), ro.Set(Vt.QuatfArray()), sc.Set(Vt.Vec3hArray())
        return
    frames = G.clip_frames(clip, plan.fps)
    inside = np.zeros(len(plan.joint_paths), dtype=bool)
    inside[joints] = True
    t, q, s = quantised_pose(plan, clip, frames / plan.fps, inside)
    t, q, s = t[:, joints], q[:, joints], s[:, joints]
    for i in range(1, len(frames)):  # same hemisphere as the frame before: USD's interpolation takes the short way
        q[i][np.sum(q[i] * q[i - 1], axis=1) < 0] *= -1
    for i, f in enumerate(frames):
        tc = float(f)
        tr.Set(Vt.Vec3fArray.FromNumpy(t[i].astype(np.float32)), tc)
        ro.Set(Vt.QuatfArray([Gf.Quatf(float(w), Gf.Vec3f(float(x), float(y), float(z))) for x, y, z, w in q[i]]), tc)
        sc.Set(Vt.Vec3hArray([Gf.Vec3h(*map(float, v)) for v in s[i]]), tc)


def _affine_inverse(m: np.ndarray) -> np.ndarray:
    """Inverse of ``(..., 4, 4)`` affine matrices."""
    out = np.zeros_like(m)
    inv = np.linalg.inv(m[..., :3, :3])
    out[..., :3, :3] = inv
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", inv, m[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def quantised_pose(plan, clip: G.Clip, times: np.ndarray, inside: np.ndarray):
    """Local translations ``(F, J, 3)``, quaternions ``(F, J, 4)`` and scales ``(F, J, 3)`` of the joints at
    ``times`` as SkelAnimation will hold them (float32, float32, half), each translation solved so that its
    joint's origin lands where glTF puts it despite its ancestors' rounding.

    Joints outside the animation (``inside`` False) keep their double-precision rest transform.
    """
    tt_all, qq_all, ss_all = G.local_trs_frames(plan.char, clip, times)
    nodes = plan.joint_nodes
    tt, qq, ss = tt_all[:, nodes], qq_all[:, nodes], ss_all[:, nodes]
    roots = plan.joint_parent < 0
    tt[:, roots] /= plan.skel_scale  # the Skeleton prim holds that factor (_skeleton_scale)
    ss[:, roots] /= plan.skel_scale
    f, n = len(times), len(nodes)
    local_true = G.trs_matrix(tt, qq, ss)  # (F, J, 4, 4)
    for j, node in enumerate(nodes):
        if plan.char.nodes[node].matrix is not None:
            local_true[:, j] = plan.char.nodes[node].matrix
            if roots[j]:
                local_true[:, j, :3, :] /= plan.skel_scale
    qh = qq.astype(np.float32).astype(np.float64)
    qh /= np.linalg.norm(qh, axis=2, keepdims=True)
    sh = ss.astype(np.float16).astype(np.float64)
    out_t = tt.copy()
    w_true = np.empty((f, n, 4, 4))
    w_held = np.empty((f, n, 4, 4))
    for j in range(n):  # parents first
        par = plan.joint_parent[j]
        w_true[:, j] = local_true[:, j] if par < 0 else w_true[:, par] @ local_true[:, j]
        if not inside[j]:
            w_held[:, j] = plan.rest[j] if par < 0 else w_held[:, par] @ plan.rest[j]
            continue
        if par >= 0:
            out_t[:, j] = np.einsum("fij,fj->fi", _affine_inverse(w_held[:, par]), w_true[:, j, :, 3])[:, :3]
        held = G.trs_matrix(out_t[:, j], qh[:, j], sh[:, j])
        w_held[:, j] = held if par < 0 else w_held[:, par] @ held
    return out_t, qh, sh
