"""Stylized characters (our stand-in for Mixamo): part scaling through the skeleton,
global non-uniform scaling and accessories as separate skinned mesh pieces.

Everything works on a full-resolution rig, a :class:`~hmc_usd.structures.SkinnedCharacter`
with dense weights and bone tails (an Anny body, :func:`rounded`), in the canonical frame
(Y-up, metres, facing +Z, left on +X, soles at y = 0).

Part scaling (SfPT's recipe: head ×0.5–3, arm length ×0.7–1, leg length
×0.5–1.5, log-uniform) is applied *through the skeleton* so the result is
again a valid rig with the same skin weights:

* each joint j gets a scaling ``S_j`` (3×3, in the bone's frame: the bone's
  +Y column points along the bone) about its head; the affine map
  ``T_j(x) = h'_j + R_j S_j R_jᵀ (x − h_j)`` with ``R_j`` the bind rotation
  and ``h'_j`` the new head, which follows the parent's map:
  ``h'_c = T_p(h_c)`` (so scaling a thigh along its length moves the knee);
* rest vertices move by the skin-weight blend of these maps,
  ``v' = Σ_j w_j T_j v`` (LBS with affine transforms);
* the new bind transforms keep the rotations and take the new heads, so they
  stay rigid and posing the result by LBS is exactly a rig evaluation.

Accessories are closed surfaces of their own (separate connected pieces):
hat, skirt, cape, ponytail, tail, backpack.  Rigid ones (hat, ponytail →
Head; tail → Hips; backpack → Spine1) get one-hot weights; cloth-like ones
(skirt, cape) take the inverse-distance blend of the weights of the nearest
body vertices, so they follow the bones they hang on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from hmc_usd.geometry.skinning import lbs
from hmc_usd.structures import SkinnedCharacter

__all__ = [
    "ACCESSORIES",
    "StyleParams",
    "add_accessories",
    "global_scale",
    "ground",
    "lathe",
    "part_scale",
    "proximity_weights",
    "rounded",
    "sample_style",
    "stylize",
    "tube",
]

ACCESSORIES = ("hat", "skirt", "cape", "ponytail", "tail", "backpack")


def rounded(body: SkinnedCharacter) -> SkinnedCharacter:
    """A copy of an Anny body (:func:`hmc_usd.data.anny_chars.make_bodies`) with positions rounded to 1 µm.

    Anny's forward pass differs by ~1e-14 m with the batch size and thread
    count; QEM decimation would amplify that into different working meshes.
    Rounding makes the cache reproducible whatever the build batching.
    """
    bind = np.array(body.bind_world, np.float64)
    bind[:, :3, 3] = np.round(bind[:, :3, 3], 6)
    return SkinnedCharacter(
        rest_vertices=np.round(np.array(body.rest_vertices, np.float64), 6),
        faces=np.array(body.faces, np.int64),
        weights=np.array(body.weights, np.float64),
        joint_names=list(body.joint_names),
        parents=np.array(body.parents, np.int64),
        bind_world=bind,
        bone_tails=np.round(np.array(body.bone_tails, np.float64), 6),
    )


def ground(rig: SkinnedCharacter) -> None:
    """Put the lowest vertex at y = 0, in place (moves vertices, joints and tails)."""
    lift = -float(rig.rest_vertices[:, 1].min())
    rig.rest_vertices[:, 1] += lift
    rig.bind_world[:, 1, 3] += lift
    rig.bone_tails[:, 1] += lift


@dataclass(frozen=True)
class StyleParams:
    """Stylization of one character (all factors are multipliers, 1 = unchanged).

    head : uniform head scale; arm : arm length (upper + fore arm, along the bones);
    leg : leg length (thigh + shin); hand, foot : uniform hand / foot scale
    ("oversized hands or feet"); global_xyz : (3,) non-uniform world scale;
    accessories : tuple of names from :data:`ACCESSORIES`; seed : for accessory shapes.
    """

    head: float = 1.0
    arm: float = 1.0
    leg: float = 1.0
    hand: float = 1.0
    foot: float = 1.0
    global_xyz: tuple = (1.0, 1.0, 1.0)
    accessories: tuple = ()
    seed: int = 0

    def to_dict(self) -> dict:
        return {
            "head": self.head, "arm": self.arm, "leg": self.leg, "hand": self.hand, "foot": self.foot,
            "global_xyz": list(self.global_xyz), "accessories": list(self.accessories), "seed": self.seed,
        }  # fmt: skip


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def sample_style(rng: np.random.Generator) -> StyleParams:
    """Random stylization: SfPT's part-scale ranges (log-uniform), oversized hands/feet
    sometimes, global non-uniform scale ×0.8–1.25 per axis, and 0–3 accessories
    (≥ 1 with probability ~0.85, so multi-piece characters are the common case)."""
    head = _log_uniform(rng, 0.5, 3.0)
    arm = _log_uniform(rng, 0.7, 1.0)
    leg = _log_uniform(rng, 0.5, 1.5)
    hand = _log_uniform(rng, 1.2, 2.0) if rng.random() < 0.25 else 1.0
    foot = _log_uniform(rng, 1.2, 1.8) if rng.random() < 0.25 else 1.0
    g = tuple(_log_uniform(rng, 0.8, 1.25) for _ in range(3))
    n_acc = int(rng.choice([0, 1, 2, 3], p=[0.15, 0.35, 0.35, 0.15]))
    acc = tuple(sorted(rng.choice(ACCESSORIES, size=n_acc, replace=False).tolist()))
    if "cape" in acc and "backpack" in acc:  # they would overlap on the back
        acc = tuple(a for a in acc if a != "backpack")
    return StyleParams(head, arm, leg, hand, foot, g, acc, int(rng.integers(2**31)))


def _side_names(base: str) -> list:
    return [f"Left{base}", f"Right{base}"]


def joint_scales(rig: SkinnedCharacter, style: StyleParams) -> np.ndarray:
    """Per-joint scale (J, 3) in the bone frame (x, y = along the bone, z) for ``style``."""
    s = np.ones((len(rig.joint_names), 3))
    names = {n: j for j, n in enumerate(rig.joint_names)}

    def set_(name, value):
        if name in names:
            s[names[name]] = value

    set_("Head", style.head)
    for n in _side_names("Arm") + _side_names("ForeArm"):
        set_(n, (1.0, style.arm, 1.0))
    for n in _side_names("UpLeg") + _side_names("Leg"):
        set_(n, (1.0, style.leg, 1.0))
    for n in _side_names("Hand") + _side_names("FingerBase") + _side_names("HandFinger1") + ["LThumb", "RThumb"]:
        set_(n, style.hand)
    for n in _side_names("Foot") + _side_names("ToeBase"):
        set_(n, style.foot)
    return s


def part_scale(rig: SkinnedCharacter, scales: np.ndarray) -> SkinnedCharacter:
    """Scale parts through the skeleton (see module docstring).

    Parameters
    ----------
    rig : SkinnedCharacter
    scales : (J, 3) float, per-joint scale along the bone frame's x, y (bone), z.

    Returns
    -------
    SkinnedCharacter with moved vertices, heads and tails; same weights and bind rotations.
    """
    scales = np.asarray(scales, np.float64)
    j_count = len(rig.parents)
    if scales.shape != (j_count, 3):
        raise ValueError(f"scales must be (J, 3) = ({j_count}, 3), got {scales.shape}")
    rot = rig.bind_world[:, :3, :3]
    heads = rig.bind_world[:, :3, 3]
    t = np.tile(np.eye(4), (j_count, 1, 1))
    new_heads = heads.copy()
    for j, p in enumerate(rig.parents):
        if p >= 0:
            new_heads[j] = t[p, :3, :3] @ heads[j] + t[p, :3, 3]
        lin = rot[j] @ np.diag(scales[j]) @ rot[j].T
        t[j, :3, :3] = lin
        t[j, :3, 3] = new_heads[j] - lin @ heads[j]
    verts = lbs(rig.rest_vertices, rig.weights, t)
    tails = np.einsum("jab,jb->ja", t[:, :3, :3], rig.bone_tails) + t[:, :3, 3]
    bind = rig.bind_world.copy()
    bind[:, :3, 3] = new_heads
    return SkinnedCharacter(verts, rig.faces.copy(), rig.weights.copy(), list(rig.joint_names), rig.parents.copy(),
                            bind, tails, list(rig.piece_names), rig.piece_of_vertex.copy())


def global_scale(rig: SkinnedCharacter, xyz) -> SkinnedCharacter:
    """Non-uniform world scaling diag(xyz) of the mesh and the joint heads (rotations kept rigid)."""
    g = np.asarray(xyz, np.float64).reshape(3)
    bind = rig.bind_world.copy()
    bind[:, :3, 3] *= g
    return SkinnedCharacter(rig.rest_vertices * g, rig.faces.copy(), rig.weights.copy(), list(rig.joint_names),
                            rig.parents.copy(), bind, rig.bone_tails * g, list(rig.piece_names),
                            rig.piece_of_vertex.copy())


# ---------------------------------------------------------------- primitive meshes


def lathe(profile, n_around: int = 24, center=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Surface of revolution about the vertical axis through ``center`` (x, z).

    profile : (K, 2) (radius, y) points.  A profile whose first/last radius is 0
    ends in a pole (one vertex); a profile with all radii > 0 is treated as a
    closed polygon (first point joined to the last), giving a closed ring
    surface.  Returns ``vertices (V, 3)``, ``faces (F, 3)`` with outward normals
    when the profile runs top-down on the outside (pole profiles: bottom → top).
    """
    prof = np.asarray(profile, np.float64)
    ang = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    cx, cz = center
    start_pole = prof[0, 0] <= 1e-9
    end_pole = prof[-1, 0] <= 1e-9
    ring_rows = prof[int(start_pole): len(prof) - int(end_pole)]
    verts = []
    for r, y in ring_rows:
        verts.append(np.stack([cx + r * np.sin(ang), np.full(n_around, y), cz + r * np.cos(ang)], 1))
    verts = np.concatenate(verts)
    n_rings = len(ring_rows)
    faces = []
    idx = np.arange(n_around)
    nxt = (idx + 1) % n_around

    def band(a, b):  # ring a → ring b quads
        ia, ib = a * n_around, b * n_around
        faces.append(np.stack([ia + idx, ib + idx, ib + nxt], 1))
        faces.append(np.stack([ia + idx, ib + nxt, ia + nxt], 1))

    for k in range(n_rings - 1):
        band(k, k + 1)
    extra = []
    if start_pole:
        sp_i = len(verts) + len(extra)
        extra.append([cx, prof[0, 1], cz])
        faces.append(np.stack([np.full(n_around, sp_i), idx, nxt], 1))
    if end_pole:
        ep_i = len(verts) + len(extra)
        extra.append([cx, prof[-1, 1], cz])
        last = (n_rings - 1) * n_around
        faces.append(np.stack([np.full(n_around, ep_i), last + nxt, last + idx], 1))
    if not start_pole and not end_pole:
        band(n_rings - 1, 0)
    if extra:
        verts = np.concatenate([verts, np.asarray(extra)])
    f = np.concatenate(faces).astype(np.int64)
    return verts, _orient_outward(verts, f)


def tube(path, radii, n_around: int = 12, flat: float = 1.0, side=None) -> tuple[np.ndarray, np.ndarray]:
    """Closed tube along a polyline (capped), elliptical section ``(r, r * flat)``.

    path : (K, 3); radii : (K,) or scalar; side : (3,) direction of the section's
    wide axis (default: perpendicular to the path and world up).
    """
    path = np.asarray(path, np.float64)
    radii = np.broadcast_to(np.asarray(radii, np.float64), (len(path),))
    tang = np.gradient(path, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    ang = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    rings = []
    for k in range(len(path)):
        a = np.asarray(side, np.float64) if side is not None else np.cross(tang[k], [0.0, 1.0, 0.0])
        if np.linalg.norm(a) < 1e-6:
            a = np.cross(tang[k], [1.0, 0.0, 0.0])
        a = a - tang[k] * (a @ tang[k])
        a /= np.linalg.norm(a)
        b = np.cross(tang[k], a)
        rings.append(path[k] + radii[k] * (np.cos(ang)[:, None] * a + flat * np.sin(ang)[:, None] * b))
    verts = np.concatenate(rings + [path[:1], path[-1:]])
    n = len(path)
    idx = np.arange(n_around)
    nxt = (idx + 1) % n_around
    faces = []
    for k in range(n - 1):
        ia, ib = k * n_around, (k + 1) * n_around
        faces.append(np.stack([ia + idx, ia + nxt, ib + nxt], 1))
        faces.append(np.stack([ia + idx, ib + nxt, ib + idx], 1))
    c0, c1 = n * n_around, n * n_around + 1
    faces.append(np.stack([np.full(n_around, c0), nxt, idx], 1))
    last = (n - 1) * n_around
    faces.append(np.stack([np.full(n_around, c1), last + idx, last + nxt], 1))
    f = np.concatenate(faces).astype(np.int64)
    return verts, _orient_outward(verts, f)


def ellipsoid(center, radii, n_around: int = 16, n_rings: int = 10, power: float = 1.0):
    """Closed (super)ellipsoid; ``power`` < 1 makes it boxier.  Returns vertices, faces."""
    t = np.linspace(0, np.pi, n_rings + 2)[1:-1]
    def sgnpow(x, p):
        return np.sign(x) * np.abs(x) ** p
    prof = np.stack([sgnpow(np.sin(t), power), -sgnpow(np.cos(t), power)], 1)
    prof = np.concatenate([[[0.0, -1.0]], prof, [[0.0, 1.0]]])
    v, f = lathe(prof, n_around)
    # lathe rings are circles; boxier sections via the same power on the angle
    ang = np.arctan2(v[:, 0], v[:, 2])
    r = np.hypot(v[:, 0], v[:, 2])
    v = np.stack([r * sgnpow(np.sin(ang), power), v[:, 1], r * sgnpow(np.cos(ang), power)], 1)
    return v * np.asarray(radii) + np.asarray(center), f


def _orient_outward(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Flip all faces if the (closed) surface's signed volume is negative."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    vol = np.einsum("ij,ij->i", a, np.cross(b, c)).sum()
    return f[:, ::-1].copy() if vol < 0 else f


# ---------------------------------------------------------------- accessories


def proximity_weights(points, body_vertices, body_weights, k: int = 8) -> np.ndarray:
    """(Q, J) inverse-distance blend of the weights of the ``k`` nearest body vertices (rows sum to 1)."""
    d, i = cKDTree(body_vertices).query(np.asarray(points), k=k)
    w = 1.0 / np.maximum(d, 1e-4) ** 2
    out = np.einsum("qk,qkj->qj", w, np.asarray(body_weights)[i])
    return out / out.sum(1, keepdims=True)


def _one_hot(n: int, j: int, j_count: int) -> np.ndarray:
    w = np.zeros((n, j_count))
    w[:, j] = 1.0
    return w


def _part(rig: SkinnedCharacter, name: str, min_w: float = 0.5) -> np.ndarray:
    """Body vertices dominated by joint ``name``."""
    body = rig.piece_of_vertex == 0
    sel = body & (rig.weights[:, rig.index(name)] > min_w)
    return rig.rest_vertices[sel]


_ARM_PREFIXES = ("LeftShoulder", "RightShoulder", "LeftArm", "RightArm", "LeftForeArm", "RightForeArm", "LeftHand",
                 "RightHand", "LeftFinger", "RightFinger", "LThumb", "RThumb")


def _trunk_mask(rig: SkinnedCharacter) -> np.ndarray:
    """(V,) bool: body vertices not on the arms (so skirts and capes never fit or follow the hands)."""
    arms = [j for j, n in enumerate(rig.joint_names) if n.startswith(_ARM_PREFIXES)]
    return (rig.piece_of_vertex == 0) & (rig.weights[:, arms].sum(1) < 0.01)


def _slab(rig: SkinnedCharacter, y: float, half: float = 0.03, trunk: bool = False) -> np.ndarray:
    mask = _trunk_mask(rig) if trunk else rig.piece_of_vertex == 0
    body = rig.rest_vertices[mask]
    return body[np.abs(body[:, 1] - y) < half]


def _accessory(rig: SkinnedCharacter, kind: str, rng: np.random.Generator):
    """(vertices, faces, weights) of one accessory fitted to ``rig``."""
    j_count = len(rig.joint_names)
    heads = rig.bind_world[:, :3, 3]
    if kind == "hat":
        hv = _part(rig, "Head")
        top = hv[:, 1].max()
        cx, cz = np.median(hv[:, 0]), np.median(hv[:, 2])
        r = 0.5 * max(np.ptp(hv[:, 0]), np.ptp(hv[:, 2]))
        y0 = top - 0.35 * np.ptp(hv[:, 1]) * rng.uniform(0.4, 0.8)
        h = r * rng.uniform(0.6, 2.2)
        brim = r * rng.uniform(1.05, 1.8)
        t = 0.06 * r
        top_r = r * rng.uniform(0.3, 1.0)
        prof = [(0.0, y0), (brim, y0), (brim, y0 + t), (r * 1.02, y0 + t), (top_r, y0 + h), (0.0, y0 + h)]
        v, f = lathe(prof, 24, (cx, cz))
        return v, f, _one_hot(len(v), rig.index("Head"), j_count)
    if kind == "skirt":
        yw = heads[rig.index("Hips"), 1] + rng.uniform(0.0, 0.08) * heads[rig.index("Hips"), 1]
        ring = _slab(rig, yw, trunk=True)
        cx, cz = np.median(ring[:, 0]), np.median(ring[:, 2])
        r0 = np.percentile(np.hypot(ring[:, 0] - cx, ring[:, 2] - cz), 98) * 1.06
        knee = heads[rig.index("LeftLeg"), 1]
        y1 = knee + (yw - knee) * rng.uniform(-0.3, 0.5)
        low = _slab(rig, y1, 0.05, trunk=True)
        r_need = np.hypot(low[:, 0] - cx, low[:, 2] - cz).max() * 1.05 if len(low) else r0
        r1 = max(r_need, r0 * rng.uniform(1.1, 1.6))
        th = 0.01
        ys = np.linspace(yw, y1, 6)
        rs = np.linspace(r0, r1, 6)
        prof = [(r, y) for r, y in zip(rs, ys)] + [(r - th, y) for r, y in zip(rs[::-1], ys[::-1])]
        v, f = lathe(prof, 32, (cx, cz))
        trunk = _trunk_mask(rig)
        return v, f, proximity_weights(v, rig.rest_vertices[trunk], rig.weights[trunk], k=16)
    if kind == "cape":
        ys, yn = heads[rig.index("Spine1"), 1], heads[rig.index("Neck"), 1]
        top = yn - 0.02
        bottom = heads[rig.index("LeftLeg"), 1] * rng.uniform(0.6, 1.4)
        back = _slab(rig, ys, 0.05, trunk=True)
        zb = back[:, 2].min() - 0.03
        half_w = 0.5 * np.ptp(_slab(rig, top - 0.05, 0.03)[:, 0]) * rng.uniform(0.6, 0.9)
        ks = np.linspace(0, 1, 8)
        path = np.stack([np.zeros_like(ks), top + (bottom - top) * ks, zb - 0.12 * ks ** 1.5], 1)
        v, f = tube(path, half_w * (1 + 0.4 * ks), 14, flat=0.06, side=(1.0, 0.0, 0.0))
        trunk = _trunk_mask(rig)
        return v, f, proximity_weights(v, rig.rest_vertices[trunk], rig.weights[trunk], k=16)
    if kind == "ponytail":
        hv = _part(rig, "Head")
        start = np.array([np.median(hv[:, 0]), hv[:, 1].max() - 0.35 * np.ptp(hv[:, 1]), hv[:, 2].min() + 0.01])
        length = np.ptp(hv[:, 1]) * rng.uniform(0.8, 2.0)
        ks = np.linspace(0, 1, 7)
        path = start + np.stack([0 * ks, -length * ks, -0.3 * length * np.sin(ks * np.pi / 2)], 1)
        rad = 0.18 * np.ptp(hv[:, 0]) * (1 - 0.6 * ks)
        v, f = tube(path, rad, 10)
        return v, f, _one_hot(len(v), rig.index("Head"), j_count)
    if kind == "tail":
        hips = heads[rig.index("Hips")]
        ring = _slab(rig, hips[1] - 0.02, trunk=True)
        start = np.array([hips[0], hips[1] - 0.02, ring[:, 2].min() + 0.02])
        length = hips[1] * rng.uniform(0.5, 1.2)
        ks = np.linspace(0, 1, 10)
        curl = rng.uniform(-0.5, 0.8)
        path = start + length * np.stack([0 * ks, -0.5 * ks + curl * ks ** 2, -ks], 1)
        rad = hips[1] * rng.uniform(0.02, 0.05) * (1 - 0.7 * ks)
        v, f = tube(path, rad, 10)
        return v, f, _one_hot(len(v), rig.index("Hips"), j_count)
    if kind == "backpack":
        sp1 = heads[rig.index("Spine1")]
        back = _slab(rig, sp1[1], 0.05, trunk=True)
        w = 0.5 * np.ptp(back[:, 0]) * rng.uniform(0.5, 0.8)
        h = (heads[rig.index("Neck"), 1] - heads[rig.index("LowerBack"), 1]) * rng.uniform(0.4, 0.6)
        d = w * rng.uniform(0.4, 0.8)
        c = np.array([sp1[0], sp1[1] - 0.3 * h, back[:, 2].min() - d - 0.01])
        v, f = ellipsoid(c, (w, h, d), 16, 10, power=0.5)
        return v, f, _one_hot(len(v), rig.index("Spine1"), j_count)
    raise ValueError(f"unknown accessory {kind!r}; known: {ACCESSORIES}")


def add_accessories(rig: SkinnedCharacter, names, rng: np.random.Generator) -> SkinnedCharacter:
    """Append accessory pieces (separate closed meshes with their own weights)."""
    v, f, w = [rig.rest_vertices], [rig.faces], [rig.weights]
    pieces, piece_of = list(rig.piece_names), [rig.piece_of_vertex]
    n = len(rig.rest_vertices)
    for name in names:
        av, af, aw = _accessory(rig, name, rng)
        v.append(av)
        f.append(af + n)
        w.append(aw)
        piece_of.append(np.full(len(av), len(pieces), np.int64))
        pieces.append(name)
        n += len(av)
    return SkinnedCharacter(np.concatenate(v), np.concatenate(f), np.concatenate(w), list(rig.joint_names),
                            rig.parents.copy(), rig.bind_world.copy(), rig.bone_tails.copy(), pieces,
                            np.concatenate(piece_of))


def stylize(rig: SkinnedCharacter, style: StyleParams) -> SkinnedCharacter:
    """Part scaling → accessories (fitted to the scaled body) → global scaling → ground."""
    out = part_scale(rig, joint_scales(rig, style))
    ground(out)
    out = add_accessories(out, style.accessories, np.random.default_rng(style.seed))
    out = global_scale(out, style.global_xyz)
    ground(out)
    return out
