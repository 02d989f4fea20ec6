"""Map BVH motion (CMU clips) onto an Anny ``cmu_mb`` body.

Method: transfer each joint's *world-space rotation change relative to its
skeleton's rest pose*, after aligning the two rest poses.

For an Anny joint ``a`` mapped to BVH joint ``b``:

* ``G_b(t)`` is b's world rotation at frame t, ``G_b^0`` at the BVH rest pose.
* ``A_a`` is the smallest rotation taking a's rest bone direction (its head to
  the head of its nearest mapped descendant, or its tail) onto b's rest
  direction (to the mapped descendant's BVH joint, or its End Site).  It
  absorbs the A-pose / T-pose difference and different joint axes.
* Posed world rotation ``R_a(t) = G_b(t) (G_b^0)ᵀ A_a B_a`` with ``B_a`` the
  Anny bind rotation.  Hence a's bone direction at t is exactly b's.

Unmapped Anny joints (and mapped ones whose direction is undefined, e.g.
zero-length BVH bones) follow their parent rigidly.  Heads follow parents
(:func:`hmc_usd.data.anny_chars.pose_world`), so Anny keeps its own bone
lengths; the root translation is scaled by the leg-length ratio and the clip is
put on the ground (the lowest skinned vertex over the clip at y = 0).

Both skeletons are taken Y-up facing +Z with their left on +X (true for the
CMU files and for Anny after :data:`~hmc_usd.data.anny_chars.ANNY_TO_CANONICAL`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hmc_usd.data.anny_chars import pose_world, skin
from hmc_usd.data.bvh import BvhClip, clip_world, rest_world
from hmc_usd.structures import SkinnedCharacter
from hmc_usd.usd.export_skel import local_from_world

# Anny cmu_mb joint → BVH joint, per BVH skeleton family.
_CMU_NAMES = [
    "Hips", "LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase",
    "RHipJoint", "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase",
    "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LeftFingerBase", "LThumb",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand", "RightFingerBase", "RThumb",
]  # fmt: skip
NAME_MAPS = {
    # Classic 31-joint CMU skeleton (e.g. 12_03): same names but the fingers.
    "cmu_classic": {
        **{n: n for n in _CMU_NAMES},
        "LeftHandFinger1": "LeftHandIndex1",
        "RightHandFinger1": "RightHandIndex1",
    },
    # Poser/DAZ-style CMU conversion (hip, abdomen, chest, lThigh, …; e.g. 02_02).
    "daz": {
        "Hips": "hip", "LowerBack": "abdomen", "Spine1": "chest", "Neck": "neck", "Head": "head",
        "LeftShoulder": "lCollar", "LeftArm": "lShldr", "LeftForeArm": "lForeArm", "LeftHand": "lHand",
        "RightShoulder": "rCollar", "RightArm": "rShldr", "RightForeArm": "rForeArm", "RightHand": "rHand",
        "LeftUpLeg": "lThigh", "LeftLeg": "lShin", "LeftFoot": "lFoot",
        "RightUpLeg": "rThigh", "RightLeg": "rShin", "RightFoot": "rFoot",
        "LeftHandFinger1": "lMid1", "RightHandFinger1": "rMid1",
    },
    # 19-joint CMU conversion (Hips, LeftHip, LeftKnee, …; e.g. 10_01).
    "cmu19": {
        "Hips": "Hips", "LeftUpLeg": "LeftHip", "LeftLeg": "LeftKnee", "LeftFoot": "LeftAnkle",
        "RightUpLeg": "RightHip", "RightLeg": "RightKnee", "RightFoot": "RightAnkle",
        "LowerBack": "Chest", "Spine1": "CS_BVH", "LeftShoulder": "LeftCollar", "LeftArm": "LeftShoulder",
        "LeftForeArm": "LeftElbow", "LeftHand": "LeftWrist", "RightShoulder": "RightCollar",
        "RightArm": "RightShoulder", "RightForeArm": "RightElbow", "RightHand": "RightWrist",
        "Neck": "Neck", "Head": "Head",
    },
}  # fmt: skip
# Which child a joint with several children aims at (rest-direction alignment).
_AIM_PREFERENCE = ("LowerBack", "Neck", "Neck1", "LeftFingerBase", "RightFingerBase", "LeftHandFinger1", "RightHandFinger1")


def detect_name_map(clip: BvhClip) -> dict:
    """The entry of :data:`NAME_MAPS` whose BVH names the clip has most of."""
    names = set(clip.joint_names)
    best = max(NAME_MAPS, key=lambda k: sum(v in names for v in NAME_MAPS[k].values()) / len(NAME_MAPS[k]))
    m = NAME_MAPS[best]
    if sum(v in names for v in m.values()) < 0.8 * len(m):
        raise ValueError(f"no name map fits this BVH skeleton ({', '.join(clip.joint_names[:8])}, …)")
    return {a: b for a, b in m.items() if b in names}


@dataclass(frozen=True)
class RetargetedMotion:
    """A BVH clip on an Anny body.

    Attributes
    ----------
    world : (T, J, 4, 4) float64, posed world joint transforms (metres)
    local : (T, J, 4, 4) float64, the same relative to each parent
    times : (T,) float64, time codes (frames at ``fps``, from 0)
    fps : float
    scale : float, BVH units → metres applied to the root translation
    source_frames : (T,) int64, the BVH frame of each output frame
    name_map : dict[str, str], Anny joint → BVH joint
    """

    world: np.ndarray
    local: np.ndarray
    times: np.ndarray
    fps: float
    scale: float
    source_frames: np.ndarray
    name_map: dict = field(default_factory=dict)


def _min_rotation(e: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Smallest rotation taking unit direction e onto unit direction d, (3, 3)."""
    v = np.cross(e, d)
    c = float(np.dot(e, d))
    if c < -1 + 1e-9:  # opposite: any half-turn about an axis ⟂ e
        axis = np.cross(e, [1.0, 0, 0]) if abs(e[0]) < 0.9 else np.cross(e, [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def _leg_length(points: dict) -> float:
    return float(
        np.linalg.norm(points["LeftUpLeg"] - points["LeftLeg"]) + np.linalg.norm(points["LeftLeg"] - points["LeftFoot"])
    )


def aim_targets(body: SkinnedCharacter, name_map: dict, clip: BvhClip) -> list:
    """Per Anny joint, its nearest mapped descendant (breadth first, preferred
    names first), or None when there is none or it lies at zero distance in
    either rest pose: the bone direction used for the rest alignment."""
    heads = body.bind_world[:, :3, 3]
    bpos = rest_world(clip)[:, :3, 3]
    eps = 1e-6 * max(1.0, float(np.ptp(bpos[:, 1])))
    children: dict = {j: [] for j in range(len(body.parents))}
    for j, p in enumerate(body.parents):
        if p >= 0:
            children[int(p)].append(j)
    out = []
    for a in range(len(body.parents)):
        a_name = body.joint_names[a]
        target = None
        frontier = children[a]
        while frontier and target is None:
            mapped = [c for c in frontier if body.joint_names[c] in name_map]
            if mapped:
                # Zero-length bones (CMU's Spine1→Neck, Hand→FingerBase) give no
                # direction: the joint then inherits its parent's alignment.
                mapped = [
                    c
                    for c in mapped
                    if a_name in name_map
                    and np.linalg.norm(heads[c] - heads[a]) > 1e-6
                    and np.linalg.norm(bpos[clip.index(name_map[body.joint_names[c]])] - bpos[clip.index(name_map[a_name])]) > eps
                ]
                mapped.sort(key=lambda c: (body.joint_names[c] not in _AIM_PREFERENCE, c))
                target = mapped[0] if mapped else None
                break
            frontier = [g for c in frontier for g in children[c]]
        out.append(target)
    return out


def bone_direction_error(clip: BvhClip, body: SkinnedCharacter, motion: "RetargetedMotion") -> dict:
    """Worst angle (degrees) over the clip between each mapped Anny bone and
    its BVH bone (head → mapped child); ≈ 0 when the transfer is exact."""
    bvh = clip_world(clip, motion.source_frames)[..., :3, 3]
    pos = motion.world[..., :3, 3]
    out = {}
    for a, target in enumerate(aim_targets(body, motion.name_map, clip)):
        name = body.joint_names[a]
        if name not in motion.name_map or target is None:
            continue
        e = pos[:, target] - pos[:, a]
        d = bvh[:, clip.index(motion.name_map[body.joint_names[target]])] - bvh[:, clip.index(motion.name_map[name])]
        ne, nd = np.linalg.norm(e, axis=1), np.linalg.norm(d, axis=1)
        if ne.min() < 1e-6 or nd.min() < 1e-9:
            continue
        cos = np.clip(np.einsum("ti,ti->t", e, d) / (ne * nd), -1, 1)
        out[name] = float(np.degrees(np.arccos(cos)).max())
    return out


def rest_alignment(clip: BvhClip, body: SkinnedCharacter, name_map: dict) -> tuple[np.ndarray, np.ndarray]:
    """Per-Anny-joint rest alignment rotations.

    Returns
    -------
    align : (J, 3, 3) float64, ``A_a`` for mapped joints (identity elsewhere)
    defined : (J,) bool, whether A_a was measured (False: inherit the parent)
    """
    bw = rest_world(clip)
    bpos = bw[:, :3, 3]
    heads = body.bind_world[:, :3, 3]
    aims = aim_targets(body, name_map, clip)
    align = np.tile(np.eye(3), (len(body.parents), 1, 1))
    defined = np.zeros(len(body.parents), bool)
    for a, name in enumerate(body.joint_names):
        if name not in name_map:
            continue
        b = clip.index(name_map[name])
        target = aims[a]
        if target is not None:
            e = heads[target] - heads[a]
            d = bpos[clip.index(name_map[body.joint_names[target]])] - bpos[b]
        elif b in clip.end_sites:
            e = body.bone_tails[a] - heads[a]
            d = bw[b, :3, :3] @ clip.end_sites[b]
        else:
            continue
        ne, nd = np.linalg.norm(e), np.linalg.norm(d)
        if ne < 1e-6 or nd < 1e-6 * max(1.0, np.ptp(bpos[:, 1])):
            continue
        align[a] = _min_rotation(e / ne, d / nd)
        defined[a] = True
    return align, defined


def retarget_clip(
    clip: BvhClip,
    body: SkinnedCharacter,
    name_map: dict | None = None,
    fps: float = 30.0,
    start: float = 0.0,
    duration: float | None = None,
    center: bool = True,
) -> RetargetedMotion:
    """Retarget a BVH clip onto ``body`` and resample it to ``fps``.

    Parameters
    ----------
    clip : BvhClip
    body : SkinnedCharacter
    name_map : Anny joint → BVH joint; detected from the BVH names if None
    fps : output frame rate (nearest source frame, no interpolation)
    start, duration : seconds of the clip to keep (None: to the end)
    center : move the root path's horizontal midpoint to the origin
    """
    if name_map is None:
        name_map = detect_name_map(clip)
    missing = [n for n in ("Hips", "LeftUpLeg", "LeftLeg", "LeftFoot") if n not in name_map]
    if missing:
        raise ValueError(f"name map lacks {missing}")
    clip_len = clip.frame_count * clip.frame_time
    end = clip_len if duration is None else min(clip_len, start + duration)
    frames = np.round(np.arange(start, end - 1e-9, 1.0 / fps) / clip.frame_time).astype(int)
    frames = frames[frames < clip.frame_count]
    if len(frames) == 0:
        raise ValueError(f"no frames in [{start}, {end}) s of a {clip_len:.2f} s clip")
    bvh_world = clip_world(clip, frames)  # (T, Jb, 4, 4)
    bvh_rest = rest_world(clip)

    align, defined = rest_alignment(clip, body, name_map)
    t_count, j_count = len(frames), len(body.parents)
    rot = np.empty((t_count, j_count, 3, 3))
    bind_rot = body.bind_world[:, :3, :3]
    for a, p in enumerate(body.parents):
        name = body.joint_names[a]
        if name in name_map and (defined[a] or p < 0):
            b = clip.index(name_map[name])
            delta = bvh_world[:, b, :3, :3] @ bvh_rest[b, :3, :3].T
            rot[:, a] = delta @ align[a] @ bind_rot[a]
        elif name in name_map:
            # Direction undefined (e.g. zero-length bone): keep the BVH rotation change,
            # aligned like the parent.
            b = clip.index(name_map[name])
            delta = bvh_world[:, b, :3, :3] @ bvh_rest[b, :3, :3].T
            rot[:, a] = delta @ _inherited_alignment(align, defined, body.parents, a) @ bind_rot[a]
        else:
            # Unmapped: rigidly follow the parent.
            rot[:, a] = rot[:, p] @ (bind_rot[p].T @ bind_rot[a])

    bvh_legs = _leg_length({n: bvh_rest[clip.index(name_map[n]), :3, 3] for n in ("LeftUpLeg", "LeftLeg", "LeftFoot")})
    anny_legs = _leg_length({n: body.bind_world[body.index(n), :3, 3] for n in ("LeftUpLeg", "LeftLeg", "LeftFoot")})
    scale = anny_legs / bvh_legs
    root = bvh_world[:, clip.index(name_map["Hips"]), :3, 3] * scale
    if center:
        mid = 0.5 * (root.min(0) + root.max(0))
        root[:, [0, 2]] -= mid[[0, 2]]
    world = pose_world(body, rot, root)
    # Ground: the lowest skinned vertex over the whole clip touches y = 0.
    verts = skin(body, world)
    world[:, :, 1, 3] -= verts[..., 1].min()
    return RetargetedMotion(
        world=world,
        local=local_from_world(body.parents, world),
        times=np.arange(t_count, dtype=np.float64),
        fps=float(fps),
        scale=float(scale),
        source_frames=frames,
        name_map=dict(name_map),
    )


def _inherited_alignment(align, defined, parents, a) -> np.ndarray:
    p = parents[a]
    while p >= 0 and not defined[p]:
        p = parents[p]
    return align[p] if p >= 0 else np.eye(3)


def motion_quality(body: SkinnedCharacter, motion: RetargetedMotion) -> dict:
    """Plausibility numbers of a retargeted clip (metres, degrees).

    * ``min_height_per_frame``: (lowest vertex per frame) min / median / max —
      ≈ 0 on every frame when a foot is planted, never below 0.
    * ``knee_hyperextension_deg``: worst backward knee bend (≤ ~5 is fine).
    * ``knee_gap_min_m``: closest approach of the two knees.
    * ``hand_torso_min_dist``: closest hand head to the Hips–Neck segment over
      the clip (a hand inside the torso would be ≲ 0.1).
    """
    verts = skin(body, motion.world)
    lowest = verts[..., 1].min(axis=1)
    pos = motion.world[..., :3, 3]
    idx = body.index

    def bend(upper, lower, end, axis_joint):
        # Signed flexion about the joint's lateral (bone X) axis; the sign is
        # calibrated at the rest pose so it is skeleton-independent.
        u = pos[:, idx(lower)] - pos[:, idx(upper)]
        v = pos[:, idx(end)] - pos[:, idx(lower)]
        lateral = motion.world[:, idx(axis_joint), :3, 0]
        s = np.einsum("ti,ti->t", np.cross(u, v), lateral)
        ang = np.degrees(np.arctan2(np.abs(s), np.einsum("ti,ti->t", u, v)))
        return ang, np.sign(s)

    knee = []
    for side in ("Left", "Right"):
        ang, sgn = bend(f"{side}UpLeg", f"{side}Leg", f"{side}Foot", "Hips")
        # Knees flex backwards: (thigh × shin) · x > 0 means the foot goes behind.
        knee.append(np.where(sgn < 0, ang, 0.0).max())
    # Opposite knees closer than this would mean legs passing through each other.
    knee_gap = np.linalg.norm(pos[:, idx("LeftLeg")] - pos[:, idx("RightLeg")], axis=1).min()
    a, b = pos[:, idx("Hips")], pos[:, idx("Neck")]
    dists = []
    for hand in ("LeftHand", "RightHand"):
        h = pos[:, idx(hand)]
        ab = b - a
        tt = np.clip(np.einsum("ti,ti->t", h - a, ab) / np.einsum("ti,ti->t", ab, ab), 0, 1)
        dists.append(np.linalg.norm(h - (a + tt[:, None] * ab), axis=1).min())
    return {
        "frames": int(len(motion.times)),
        "min_height_per_frame": [float(lowest.min()), float(np.median(lowest)), float(lowest.max())],
        "knee_hyperextension_deg": float(max(knee)),
        "knee_gap_min_m": float(knee_gap),
        "hand_torso_min_dist": float(min(dists)),
        "root_travel_m": float(np.linalg.norm(pos[-1, 0, [0, 2]] - pos[0, 0, [0, 2]])),
        "height_m": body.height(),
    }
