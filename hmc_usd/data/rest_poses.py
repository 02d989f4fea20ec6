"""Characters *delivered* in another rest pose: T, A, arms forward, legs apart, knees bent, random mixes.

A real character arrives in whatever pose its modeller chose.  :func:`with_rest_pose`
takes a canonical character (Anny bind = its A-pose) and returns the same body deformed
into a new rest pose **through its own skinning**, with its bind transforms moved to
match:

* rest world joints ``W⁰ = pose_to_world(D, root = 0)`` for per-joint world-rotation
  changes ``D`` (J, 3, 3) (:func:`rest_delta`); joint heads follow their parents, the
  root (Hips) stays where it was, so bone lengths and the hip height are unchanged;
* vertices ``V' = LBS(V, W, W⁰ B⁻¹)`` (the canonical weights ``W``, bind ``B``);
* ``bind_world' = W⁰``, ``rest_delta = D``; weights, faces and pieces unchanged.

The same motion drives both: a pose ``delta`` on the canonical rig (world-rotation change
relative to the canonical bind, :mod:`hmc_usd.data.poses`) is ``delta' = delta Dᵀ``
relative to the new bind (:func:`own_delta`), so every posed joint transform (rotation
and head position) equals the canonical character's exactly.  The delivered mesh, posed
by its own skinning, equals the canonical posed mesh up to LBS's blending of the rest
deformation (exact where one joint has all the weight; elsewhere the difference is what
re-rigging a T-posed mesh with the same weights gives).  That is the ground truth of a
rest-pose case: each character delivered in its own rest, posed by its own rig with the
same joint rotations.

Rest poses are parametrised by angles (degrees; :class:`RestPose`):
``arm_raise`` (upper arm from straight down: the Anny A-pose is about 45–50°, T = 90°),
``arm_forward`` (0 = in the frontal plane, 90 = pointing forward), ``elbow`` (bend),
``leg_apart`` (abduction of each thigh), ``knee`` (bend; the hip flexes by half and the
ankle by half back, so the foot stays flat).  Presets: :data:`PRESETS`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .characters import Character

SIDES = ("Left", "Right")


@dataclass(frozen=True)
class RestPose:
    """Rest-pose angles, degrees (see the module docstring); ``None`` keeps the canonical bind there."""

    arm_raise: float | None = None
    arm_forward: float = 0.0
    elbow: float = 0.0
    leg_apart: float | None = None
    knee: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)


PRESETS = {
    "A": RestPose(),                                   # the Anny default, unchanged
    "T": RestPose(arm_raise=90.0),
    "arms_forward": RestPose(arm_raise=90.0, arm_forward=90.0),
    "legs_apart": RestPose(arm_raise=60.0, leg_apart=15.0),
    "knees_bent": RestPose(knee=20.0),
    "T_bent": RestPose(arm_raise=90.0, elbow=15.0, leg_apart=8.0, knee=12.0),
}


def random_rest_pose(rng: np.random.Generator) -> RestPose:
    """A random mix within limits: arm raise 20–100°, forward 0–90° (often 0), elbow 0–30°,
    legs apart 0–20°, knees 0–25° (half the draws keep the legs canonical)."""
    fwd = float(rng.uniform(0, 90)) if rng.random() < 0.4 else 0.0
    legs = rng.random() < 0.5
    return RestPose(
        arm_raise=float(rng.uniform(20, 100)),
        arm_forward=fwd,
        elbow=float(rng.uniform(0, 30)) * float(rng.random() < 0.5),
        leg_apart=float(rng.uniform(0, 20)) if legs else None,
        knee=float(rng.uniform(0, 25)) if legs and rng.random() < 0.6 else 0.0,
    )


def _rot_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation (3, 3) taking unit direction ``a`` to ``b``."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        perp /= np.linalg.norm(perp)
        return 2 * np.outer(perp, perp) - np.eye(3)
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    ang = np.arctan2(s, c)
    return np.eye(3) + np.sin(ang) * kx + (1 - np.cos(ang)) * kx @ kx


def _axis_rot(axis, deg: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    axis = np.asarray(axis, np.float64)
    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(deg)).as_matrix()


def body_axes(ch: Character) -> tuple[float, float]:
    """(left, forward) signs: +1 when the character's left side is at +x, and when it faces +z."""
    names = list(ch.joint_names)
    heads = ch.bind_world[:, :3, 3]
    left = float(np.sign(heads[names.index("LeftArm"), 0] - heads[names.index("RightArm"), 0]) or 1.0)
    foot, toe = names.index("LeftFoot"), names.index("LeftToeBase")
    fwd = float(np.sign(heads[toe, 2] - heads[foot, 2]) or 1.0)
    return left, fwd


def rest_delta(ch: Character, pose: RestPose) -> np.ndarray:
    """(J, 3, 3) world-rotation change of every joint from ``ch``'s canonical bind to ``pose``.

    Built down the hierarchy, ``D_j = D_parent A_j``: an aimed limb bone (upper arm, forearm,
    thigh, shin) takes the ``A_j`` that points it at the wanted world direction, a foot the one
    that gives it back its bind world rotation (flat on the floor), every other joint ``A_j = I``.
    """
    names = list(ch.joint_names)
    heads = np.asarray(ch.bind_world, np.float64)[:, :3, 3]
    left, fwd = body_axes(ch)
    nxt = {f"{s}{a}": f"{s}{b}" for s in SIDES for a, b in (("Arm", "ForeArm"), ("ForeArm", "Hand"),
                                                             ("UpLeg", "Leg"), ("Leg", "Foot"))}

    def bone(n):
        v = heads[names.index(nxt[n])] - heads[names.index(n)]
        return v / np.linalg.norm(v)

    forward = np.array([0.0, 0.0, fwd])
    aims, flat = {}, set()
    for s in SIDES:
        sx = left if s == "Left" else -left
        if pose.arm_raise is not None or pose.arm_forward:
            up = bone(f"{s}Arm")
            raise_ = np.radians(pose.arm_raise) if pose.arm_raise is not None else np.arccos(np.clip(-up[1], -1, 1))
            fw = np.radians(pose.arm_forward)
            u = np.array([sx * np.sin(raise_) * np.cos(fw), -np.cos(raise_), fwd * np.sin(raise_) * np.sin(fw)])
            aims[f"{s}Arm"] = aims[f"{s}ForeArm"] = u
        if pose.elbow:
            u = aims.get(f"{s}Arm", bone(f"{s}Arm"))
            f_perp = forward - (forward @ u) * u
            if np.linalg.norm(f_perp) < 1e-6:
                f_perp = np.array([0.0, 1.0, 0.0]) - u[1] * u
            f_perp /= np.linalg.norm(f_perp)
            e = np.radians(pose.elbow)
            aims[f"{s}ForeArm"] = np.cos(e) * u + np.sin(e) * f_perp
        if pose.leg_apart is not None or pose.knee:
            if pose.leg_apart is not None:
                a = np.radians(pose.leg_apart)
                thigh = np.array([sx * np.sin(a), -np.cos(a), 0.0])
            else:
                thigh = bone(f"{s}UpLeg")
            half = pose.knee / 2.0
            aims[f"{s}UpLeg"] = _axis_rot([1.0, 0.0, 0.0], -fwd * half) @ thigh
            aims[f"{s}Leg"] = _axis_rot([1.0, 0.0, 0.0], fwd * half) @ thigh
            flat.add(f"{s}Foot")
    d = np.empty((len(names), 3, 3))
    for j, p in enumerate(ch.parents):
        dp = np.eye(3) if p < 0 else d[p]
        n = names[j]
        if n in aims:
            d[j] = dp @ _rot_between(bone(n), dp.T @ aims[n])
        elif n in flat:
            d[j] = np.eye(3)
        else:
            d[j] = dp
    return d


def own_delta(ch: Character, delta) -> np.ndarray:
    """A canonical-rig pose (..., J, 3, 3) relative to ``ch``'s own bind: ``delta @ rest_deltaᵀ``."""
    delta = np.asarray(delta, np.float64)
    if ch.rest_delta is None:
        return delta
    return delta @ np.swapaxes(np.asarray(ch.rest_delta, np.float64), -1, -2)


def posed_world(ch: Character, delta, root) -> np.ndarray:
    """(T, J, 4, 4) posed world joints of ``ch`` for canonical-rig poses delta (T, J, 3, 3), root (T, 3)."""
    from .dataset import forward_world
    from .poses import hip_height, root_index

    return forward_world(own_delta(ch, delta), root, ch.bind_world, ch.parents, root_index(ch.joint_names),
                         hip_height(ch.bind_world, ch.joint_names))


def posed_vertices(ch: Character, delta, root, weights=None) -> np.ndarray:
    """(T, V, 3) float64: ``ch`` posed by its own skinning (``weights`` overrides its own)."""
    from hmc_usd.geometry.lbs import lbs

    world = posed_world(ch, delta, root)
    w = np.asarray(ch.weights if weights is None else weights, np.float64)
    return lbs(ch.vertices.astype(np.float64), w, world @ np.linalg.inv(ch.bind_world)[None])


def with_rest_pose(ch: Character, pose: RestPose | str, suffix: str | None = None, hierarchy: bool = True) -> Character:
    """``ch`` delivered in rest pose ``pose`` (a :class:`RestPose` or a :data:`PRESETS` name); see the module docstring.

    ``ch`` must be canonical (``rest_delta`` None): rest poses are defined on the Anny bind.
    """
    from hmc_usd.geometry.lbs import lbs

    from .derive import derived
    from .poses import pose_to_world

    if ch.rest_delta is not None:
        raise ValueError(f"{ch.name}: already delivered in another rest pose; start from the canonical character")
    name = pose if isinstance(pose, str) else None
    if isinstance(pose, str):
        if pose not in PRESETS:
            raise ValueError(f"unknown rest pose {pose!r}; presets: {', '.join(PRESETS)}")
        pose = PRESETS[pose]
    d = rest_delta(ch, pose)
    world = pose_to_world(d[None], np.zeros((1, 3)), ch.bind_world, ch.parents, ch.joint_names)[0]
    verts = lbs(ch.vertices.astype(np.float64), ch.weights.astype(np.float64),
                (world @ np.linalg.inv(ch.bind_world))[None])[0]
    return derived(ch, suffix or f"rest_{name or 'custom'}", verts, ch.faces, ch.weights, ch.piece, ch.piece_names,
                   bind_world=world, rest_delta=d, meta={"rest_pose": pose.to_dict()}, hierarchy=hierarchy)
