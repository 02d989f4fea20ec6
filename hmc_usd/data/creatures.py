"""Procedural skinned creatures (not humanoids) with a procedural gait, for the ``creature`` test set.

A creature is a joint tree with rest frames (translation only), a mesh of swept tubes
(:func:`tube`) along paths through its joints, and smooth skin weights over its own tree:
each tube segment is owned by one joint, and across every node of a path the weight passes
from one segment's owner to the next's with a smoothstep of half-width ``blend`` (in units
of the shorter neighbouring segment, at least 3 cm).  Posing is linear blend skinning with the joints' own
rotations (:func:`pose`), so the ground truth of a retarget between two creatures of one
kind is exact: the target's own skinning with the same local joint rotations (root travel
scaled by the root height).

Kinds (:data:`KINDS`), two proportion presets each (:data:`PRESETS`):

* ``quadruped``: pelvis → spine → chest → neck → head, a three-joint tail from the pelvis,
  four legs of three segments (hip, knee, ankle; the hind legs from the pelvis, the fore
  legs from the chest).  Meshes: the main tube (tail tip … nose) and one tube per leg.
  Gait (:func:`walk_quadruped`): a lateral-sequence walk (phases LH 0, LF ¼, RH ½, RF ¾),
  hip swing about the lateral axis, knee and ankle flexion in the swing phase, spine yaw,
  head bob, tail wag, forward root travel.
* ``snake``: a chain of ``segments`` joints from head to tail, the front raised; one tube.
  Gait (:func:`slither`): a travelling lateral wave (yaw about the up axis), amplitude
  growing towards the tail, forward root travel.

The forward direction is +z, up +y, metres; feet at y = 0.  Numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

KINDS = ("quadruped", "snake")


@dataclass(eq=False)
class Creature:
    """A skinned creature in its bind pose (metres, Y-up, feet at y = 0).

    Attributes
    ----------
    name : str
    kind : str, one of :data:`KINDS`
    vertices : (V, 3) float64, faces : (F, 3) int64
    weights : (V, J) float64, rows sum to 1
    joint_names : list[str] (J), parents : (J,) int64 (parents before children)
    bind_world : (J, 4, 4) float64, translation-only rest frames
    params : dict, the proportions it was built from
    """

    name: str
    kind: str
    vertices: np.ndarray
    faces: np.ndarray
    weights: np.ndarray
    joint_names: list
    parents: np.ndarray
    bind_world: np.ndarray
    params: dict = field(default_factory=dict)

    @property
    def joint_positions(self) -> np.ndarray:
        return self.bind_world[:, :3, 3]

    @property
    def root_height(self) -> float:
        return float(self.bind_world[0, 1, 3] - self.vertices[:, 1].min())


#: Proportions per kind: two characters each.
PRESETS = {
    "quadruped": {
        "dog": dict(body=0.55, leg=0.45, neck=0.22, head=0.2, tail=0.4, girth=0.13, leg_r=0.045, neck_up=0.6),
        "dachshund": dict(body=0.75, leg=0.22, neck=0.15, head=0.22, tail=0.3, girth=0.11, leg_r=0.04, neck_up=0.35),
    },
    "snake": {
        "python": dict(length=2.2, segments=12, radius=0.07, raise_=0.35),
        "viper": dict(length=1.4, segments=12, radius=0.045, raise_=0.3),
    },
}


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _frame(d, ref):
    """Two unit vectors orthogonal to unit ``d`` (the first as close to ``ref`` as possible)."""
    u = ref - np.dot(ref, d) * d
    if np.linalg.norm(u) < 1e-6:
        u = np.array([1.0, 0.0, 0.0]) - d[0] * d
    u /= np.linalg.norm(u)
    return u, np.cross(d, u)


def tube(nodes, radii, owners, n_joints, rings_per_unit=60.0, sides=16, blend=0.35, cap_rings=4, min_blend=0.03):
    """A closed swept tube along a polyline with smooth skin weights.

    Parameters
    ----------
    nodes : (N, 3) float, path points (N ≥ 2)
    radii : (N,) float, radius at each node (linearly interpolated along the path)
    owners : (N-1,) int, the joint that moves each segment
    n_joints : int, J (columns of the weights)
    rings_per_unit : float, rings per metre of path (the tessellation density)
    sides : int, vertices per ring
    blend : float, half-width of the weight transition at a node, in units of the shorter
        neighbouring segment, at least ``min_blend`` (metres; independent of the tessellation, so
        a re-tessellation has the same skin weights as functions on the surface)
    cap_rings : int, rings of each hemispherical end cap

    Returns
    -------
    vertices (V, 3) float64, faces (F, 3) int64, weights (V, J) float64
    """
    nodes = np.asarray(nodes, np.float64)
    radii = np.asarray(radii, np.float64)
    owners = np.asarray(owners, np.int64)
    if nodes.ndim != 2 or nodes.shape[1] != 3 or len(nodes) < 2:
        raise ValueError(f"nodes must be (N>=2, 3), got {nodes.shape}")
    if radii.shape != (len(nodes),) or owners.shape != (len(nodes) - 1,):
        raise ValueError(f"radii must be ({len(nodes)},) and owners ({len(nodes) - 1},), got {radii.shape}, {owners.shape}")
    if np.any(radii <= 0) or sides < 3 or rings_per_unit <= 0:
        raise ValueError("radii must be > 0, sides >= 3, rings_per_unit > 0")
    seg = np.linalg.norm(np.diff(nodes, axis=0), axis=1)
    if np.any(seg <= 1e-9):
        raise ValueError("path segments must have non-zero length")
    s_node = np.concatenate([[0.0], np.cumsum(seg)])
    total = s_node[-1]
    n_rings = max(int(np.ceil(total * rings_per_unit)), 2) + 1
    s = np.linspace(0.0, total, n_rings)
    # centre, radius and a smoothly transported frame per ring
    centre = np.stack([np.interp(s, s_node, nodes[:, i]) for i in range(3)], axis=1)
    radius = np.interp(s, s_node, radii)
    # tangent: a smoothed direction (central differences of the centre line)
    tang = np.gradient(centre, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    ref = np.array([0.0, 1.0, 0.0]) if abs(tang[0, 1]) < 0.9 else np.array([0.0, 0.0, 1.0])
    us, vs = [], []
    u_prev = None
    for t in tang:
        u, v = _frame(t, ref if u_prev is None else u_prev)
        us.append(u)
        vs.append(v)
        u_prev = u
    us, vs = np.array(us), np.array(vs)
    ang = 2 * np.pi * np.arange(sides) / sides
    ring_s, ring_c, ring_r, ring_u, ring_v = list(s), list(centre), list(radius), list(us), list(vs)
    # hemispherical caps: shrinking rings beyond each end, then a pole
    caps = []
    for end, sign in ((0, -1.0), (-1, 1.0)):
        rs, cs = [], []
        for k in range(1, cap_rings + 1):
            phi = 0.5 * np.pi * k / (cap_rings + 1)
            cs.append(centre[end] + sign * tang[end] * radius[end] * np.sin(phi))
            rs.append(radius[end] * np.cos(phi))
        caps.append((cs, rs, centre[end] + sign * tang[end] * radius[end]))
    (c0, r0, p0), (c1, r1, p1) = caps
    ring_c = c0[::-1] + ring_c + c1
    ring_r = r0[::-1] + ring_r + r1
    ring_u = [us[0]] * cap_rings + ring_u + [us[-1]] * cap_rings
    ring_v = [vs[0]] * cap_rings + ring_v + [vs[-1]] * cap_rings
    ring_s = [0.0] * cap_rings + ring_s + [total] * cap_rings
    ring_c, ring_u, ring_v = np.array(ring_c), np.array(ring_u), np.array(ring_v)
    ring_r, ring_s = np.array(ring_r), np.array(ring_s)
    R = len(ring_c)
    verts = (ring_c[:, None] + ring_r[:, None, None] * (np.cos(ang)[None, :, None] * ring_u[:, None]
                                                        + np.sin(ang)[None, :, None] * ring_v[:, None])).reshape(-1, 3)
    verts = np.vstack([verts, p0, p1])
    vs_param = np.concatenate([np.repeat(ring_s, sides), [0.0, total]])
    faces = []
    for r in range(R - 1):
        for k in range(sides):
            a, b = r * sides + k, r * sides + (k + 1) % sides
            c, d = a + sides, b + sides
            faces += [(a, c, b), (b, c, d)]
    pole0, pole1 = R * sides, R * sides + 1
    for k in range(sides):
        faces.append((pole0, k, (k + 1) % sides))
        last = (R - 1) * sides
        faces.append((pole1, last + (k + 1) % sides, last + k))
    faces = np.asarray(faces, np.int64)
    # weights: segment owners blended across interior nodes
    w = np.zeros((len(verts), int(n_joints)))
    seg_w = np.zeros((len(verts), len(seg)))
    for i in range(len(seg)):
        lo = np.ones(len(verts)) if i == 0 else None
        hi = np.ones(len(verts)) if i == len(seg) - 1 else None
        if lo is None:
            h = max(blend * min(seg[i - 1], seg[i]), min_blend)
            lo = _smoothstep((vs_param - (s_node[i] - h)) / (2 * h))
        if hi is None:
            h = max(blend * min(seg[i], seg[i + 1]), min_blend)
            hi = 1.0 - _smoothstep((vs_param - (s_node[i + 1] - h)) / (2 * h))
        seg_w[:, i] = lo * hi
    seg_w /= seg_w.sum(axis=1, keepdims=True)
    for i, j in enumerate(owners):
        w[:, j] += seg_w[:, i]
    return verts, faces, w


def _assemble(name, kind, joints, tubes, params, density):
    names = [n for n, _, _ in joints]
    parents = np.array([names.index(p) if p else -1 for _, p, _ in joints], np.int64)
    pos = np.array([p for _, _, p in joints], np.float64)
    vs, fs, ws, off = [], [], [], 0
    for nodes, radii, owners in tubes:
        v, f, w = tube(nodes, radii, [names.index(o) for o in owners], len(names), rings_per_unit=density)
        vs.append(v)
        fs.append(f + off)
        ws.append(w)
        off += len(v)
    v, f, w = np.vstack(vs), np.vstack(fs), np.vstack(ws)
    lift = -v[:, 1].min()
    v[:, 1] += lift
    pos[:, 1] += lift
    bind = np.tile(np.eye(4), (len(names), 1, 1))
    bind[:, :3, 3] = pos
    return Creature(name, kind, v, f, w, names, parents, bind, dict(params, density=density))


def quadruped(name="dog", density=60.0, **overrides) -> Creature:
    """A quadruped of preset ``name`` (:data:`PRESETS`), tessellated at ``density`` rings per metre."""
    p = dict(PRESETS["quadruped"][name] if name in PRESETS["quadruped"] else PRESETS["quadruped"]["dog"], **overrides)
    L, H = p["body"], p["leg"]
    y = H + p["girth"] * 0.6
    pelvis, spine, chest = np.array([0, y, 0.0]), np.array([0, y + 0.01, L / 2]), np.array([0, y + 0.02, L])
    up = p["neck_up"]
    neck = chest + np.array([0, 0.02, 0.05 * L])
    head = neck + p["neck"] * np.array([0, np.sin(up * np.pi / 2), np.cos(up * np.pi / 2)])
    nose = head + np.array([0, -0.2 * p["head"], p["head"]])
    tail = [pelvis + np.array([0, 0.02, -0.05])]
    for k in range(3):
        tail.append(tail[-1] + p["tail"] / 3 * np.array([0, 0.25 - 0.3 * k, -1.0]) / np.linalg.norm([0, 0.25 - 0.3 * k, 1]))
    joints = [("pelvis", None, pelvis), ("spine", "pelvis", spine), ("chest", "spine", chest), ("neck", "chest", neck),
              ("head", "neck", head), ("tail1", "pelvis", tail[0]), ("tail2", "tail1", tail[1]),
              ("tail3", "tail2", tail[2])]
    g = p["girth"]
    tubes = [([tail[3], tail[2], tail[1], tail[0], pelvis, spine, chest, neck, head, nose],
              [0.25 * p["leg_r"], 0.4 * p["leg_r"], 0.6 * p["leg_r"], 0.6 * g, 0.95 * g, g, 0.95 * g, 0.45 * g,
               0.5 * g, 0.25 * g],
              ["tail3", "tail2", "tail1", "pelvis", "pelvis", "spine", "chest", "neck", "head"])]
    for side, x in (("l", 1.0), ("r", -1.0)):
        for end, root, z in (("hind", "pelvis", pelvis[2] + 0.02), ("fore", "chest", chest[2] - 0.02)):
            hip = np.array([x * 0.55 * g, y - 0.2 * g, z])
            bend = 1.0 if end == "hind" else -1.0
            knee = hip + np.array([0, -0.45 * H, 0.08 * H * bend])
            ankle = knee + np.array([0, -0.45 * H, -0.1 * H * bend])
            toe = np.array([hip[0], 0.0 + 0.3 * p["leg_r"], ankle[2] + 0.12 * H + 0.02])
            ankle[1] = max(ankle[1], 0.09 * H + p["leg_r"])
            pre = f"{end}_{side}"
            joints += [(f"{pre}_hip", root, hip), (f"{pre}_knee", f"{pre}_hip", knee),
                       (f"{pre}_ankle", f"{pre}_knee", ankle)]
            top = hip + np.array([0, 0.5 * g, 0])
            r = p["leg_r"]
            tubes.append(([top, hip, knee, ankle, toe], [1.2 * r, 1.1 * r, 0.8 * r, 0.6 * r, 0.55 * r],
                          [root, f"{pre}_hip", f"{pre}_knee", f"{pre}_ankle"]))
    return _assemble(name, "quadruped", joints, tubes, p, density)


def snake(name="python", density=60.0, **overrides) -> Creature:
    """A snake of preset ``name`` (:data:`PRESETS`): a joint chain from head (the root) to tail."""
    p = dict(PRESETS["snake"][name] if name in PRESETS["snake"] else PRESETS["snake"]["python"], **overrides)
    n, L, r = int(p["segments"]), p["length"], p["radius"]
    # centre line: tail along -z on the ground, the front third rising to ``raise_``
    s = np.linspace(0.0, 1.0, n + 1)
    z = -L * s
    yv = r + p["raise_"] * _smoothstep((0.3 - s) / 0.3)
    z = z + 0.5 * p["raise_"] * (1 - _smoothstep(s / 0.3))  # the raised front leans back a little
    pts = np.stack([np.zeros_like(s), yv, z], axis=1)
    names = [f"seg{k:02d}" for k in range(n)]
    joints = [(names[k], names[k - 1] if k else None, pts[k]) for k in range(n)]
    head_tip = pts[0] + np.array([0, -0.2 * r, 2.5 * r])
    nodes = np.vstack([head_tip, pts])
    radii = np.concatenate([[0.8 * r], r * (1.0 - 0.75 * s ** 2)])
    radii[-1] = 0.2 * r
    owners = [names[0]] + [names[k] for k in range(n)]
    return _assemble(name, "snake", joints, [(nodes, radii, owners)], p, density)


def build(kind: str, name: str, density: float = 60.0) -> Creature:
    if kind == "quadruped":
        return quadruped(name, density)
    if kind == "snake":
        return snake(name, density)
    raise ValueError(f"unknown creature kind {kind!r}; known: {', '.join(KINDS)}")


def _rot(axis, ang):
    """(..., 3, 3) rotations by ``ang`` (...,) about a fixed unit axis."""
    ang = np.asarray(ang, np.float64)
    x, y, z = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    s, c = np.sin(ang)[..., None, None], np.cos(ang)[..., None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def walk_quadruped(c: Creature, n_frames: int, fps: float = 30.0, period: float = 1.0, phase: float = 0.0,
                   speed: float = 1.0):
    """A lateral-sequence walk: local rotations (T, J, 3, 3) and root translation (T, 3), in body heights / s."""
    t = np.arange(n_frames) / fps
    J = len(c.joint_names)
    rot = np.tile(np.eye(3), (n_frames, J, 1, 1))
    w = 2 * np.pi * (t / period + phase)
    idx = {n: i for i, n in enumerate(c.joint_names)}
    lat = (1.0, 0.0, 0.0)
    for leg, ph in (("hind_l", 0.0), ("fore_l", 0.25), ("hind_r", 0.5), ("fore_r", 0.75)):
        a = w - 2 * np.pi * ph
        swing = np.clip(np.sin(a), 0, None)  # the lifted half of the cycle
        sign = 1.0 if leg.startswith("hind") else -1.0
        rot[:, idx[f"{leg}_hip"]] = _rot(lat, -0.35 * np.cos(a))
        rot[:, idx[f"{leg}_knee"]] = _rot(lat, sign * (0.15 + 0.6 * swing))
        rot[:, idx[f"{leg}_ankle"]] = _rot(lat, -sign * 0.4 * swing)
    up = (0.0, 1.0, 0.0)
    rot[:, idx["spine"]] = _rot(up, 0.08 * np.sin(w))
    rot[:, idx["chest"]] = _rot(up, -0.08 * np.sin(w))
    rot[:, idx["neck"]] = _rot(lat, 0.12 * np.sin(2 * w))
    rot[:, idx["head"]] = _rot(lat, -0.1 * np.sin(2 * w + 0.5))
    for k, n in enumerate(("tail1", "tail2", "tail3")):
        rot[:, idx[n]] = _rot(up, 0.3 * np.sin(w - 0.6 * k)) @ _rot(lat, -0.1)
    root = np.zeros((n_frames, 3))
    root[:, 2] = speed * t * 0.5
    root[:, 1] = 0.015 * np.sin(2 * w)
    return rot, root


def slither(c: Creature, n_frames: int, fps: float = 30.0, period: float = 1.2, wavelength: float = 0.5,
            amplitude: float = 0.35):
    """A travelling lateral wave: local rotations (T, J, 3, 3), root translation (T, 3) in root heights / s."""
    t = np.arange(n_frames) / fps
    J = len(c.joint_names)
    k = np.arange(J) / max(J - 1, 1)
    ang = amplitude * (0.3 + k)[None] * np.sin(2 * np.pi * (t[:, None] / period - k[None] / wavelength))
    ang[:, 0] *= 0.5
    rot = _rot((0.0, 1.0, 0.0), ang)
    root = np.zeros((n_frames, 3))
    root[:, 2] = 0.4 * t
    return rot, root


def gait(c: Creature, n_frames: int, variant: int = 0):
    """The creature's gait: ``variant`` 0 the plain one, 1 a faster one with another phase."""
    if c.kind == "quadruped":
        return walk_quadruped(c, n_frames, period=1.0 if variant == 0 else 0.7, phase=0.13 * variant)
    if c.kind == "snake":
        return slither(c, n_frames, period=1.2 if variant == 0 else 0.9, amplitude=0.35 if variant == 0 else 0.45)
    raise ValueError(f"unknown creature kind {c.kind!r}")


def posed_world(c: Creature, local_rot, root) -> np.ndarray:
    """(T, J, 4, 4) posed world joints: local rotations (T, J, 3, 3) about the rest frames, root travel (T, 3).

    ``root`` is in units of the creature's root height, so two creatures of one kind travel alike.
    """
    local_rot = np.asarray(local_rot, np.float64)
    root = np.asarray(root, np.float64)
    T, J = local_rot.shape[:2]
    if local_rot.shape != (T, len(c.joint_names), 3, 3) or root.shape != (T, 3):
        raise ValueError(f"local_rot must be (T, {len(c.joint_names)}, 3, 3) and root (T, 3), got "
                         f"{local_rot.shape}, {root.shape}")
    pos = c.joint_positions
    world = np.tile(np.eye(4), (T, J, 1, 1))
    for j, p in enumerate(c.parents):
        if p < 0:
            world[:, j, :3, :3] = local_rot[:, j]
            world[:, j, :3, 3] = pos[j] + root * c.root_height
        else:
            world[:, j, :3, :3] = world[:, p, :3, :3] @ local_rot[:, j]
            world[:, j, :3, 3] = world[:, p, :3, 3] + np.einsum("tij,j->ti", world[:, p, :3, :3], pos[j] - pos[p])
    return world


def pose(c: Creature, local_rot, root) -> np.ndarray:
    """(T, V, 3) posed vertices by the creature's own skinning (LBS)."""
    world = posed_world(c, local_rot, root)
    skin = world @ np.linalg.inv(c.bind_world)[None]
    vh = np.concatenate([c.vertices, np.ones((len(c.vertices), 1))], axis=1)
    per = np.einsum("tjab,vb->tvja", skin[..., :3, :], vh)
    return np.einsum("tvja,vj->tva", per, c.weights)


#: The ``creature`` test set: (source kind, source preset, gait variant, target preset) per case;
#: every case also has a rec. task onto the source's body re-tessellated at :data:`REC_DENSITY`.
CASES = (("quadruped", "dog", 0, "dachshund"), ("quadruped", "dachshund", 1, "dog"),
         ("snake", "python", 0, "viper"), ("snake", "viper", 1, "python"))
DENSITY = 60.0
REC_DENSITY = 37.0
FPS = 30.0
TARGET_OFFSET = (1.5, 0.0, 0.0)
REC_OFFSET = (-1.5, 0.0, 0.0)


def _write_points(stage, path, c: Creature, points, times, translate):
    from pxr import UsdGeom, Vt

    from hmc_usd.usd.export_skel import export_static_mesh

    mesh = export_static_mesh(stage, path, c.vertices, c.faces, translate=translate)
    attr, extent = mesh.GetPointsAttr(), mesh.GetExtentAttr()
    for t, code in enumerate(times):
        pts = Vt.Vec3fArray.FromNumpy(np.asarray(points[t], np.float32))
        attr.Set(pts, float(code))
        extent.Set(UsdGeom.PointBased.ComputeExtent(pts), float(code))


def write_case(directory, name: str, source: Creature, target: Creature, rec_target: Creature, local_rot, root) -> dict:
    """Write one case stage ``<name>.usda`` and its ground-truth layer ``gt/<name>.gt.usdc``.

    Stage: ``/World/Source`` (SkelRoot, the source's own skinning and the gait as a
    SkelAnimation), ``/World/Target`` (+1.5 m x) and ``/World/Source_Target`` (−1.5 m x, the
    source's body re-tessellated), unrigged.  GT layer: ``/World/Target_GT`` and
    ``/World/Source_Target_GT``, each posed by its own skinning with the same local joint
    rotations (root travel in root heights).
    """
    from pathlib import Path

    from pxr import Usd, UsdGeom

    from hmc_usd.usd.export_skel import export_skinned_character, local_from_world, set_stage_metadata

    from .anny_chars import joint_paths

    directory = Path(directory)
    (directory / "gt").mkdir(parents=True, exist_ok=True)
    T = len(local_rot)
    times = np.arange(1, T + 1, dtype=np.float64)
    rel = {"stage": f"{name}.usda", "gt": f"gt/{name}.gt.usdc"}
    stage = Usd.Stage.CreateNew(str(directory / rel["stage"]))
    UsdGeom.Xform.Define(stage, "/World")
    set_stage_metadata(stage, FPS, times[0], times[-1], "/World")
    world = posed_world(source, local_rot, root)
    export_skinned_character(stage, "/World/Source", source.vertices, source.faces, source.weights,
                             joint_paths(source.joint_names, source.parents), source.bind_world,
                             local_from_world(source.parents, source.bind_world[None])[0],
                             local_from_world(source.parents, world), times, k=4)
    from hmc_usd.usd.export_skel import export_static_mesh

    export_static_mesh(stage, "/World/Target", target.vertices, target.faces, translate=TARGET_OFFSET)
    export_static_mesh(stage, "/World/Source_Target", rec_target.vertices, rec_target.faces, translate=REC_OFFSET)
    stage.GetRootLayer().Save()
    gstage = Usd.Stage.CreateNew(str(directory / rel["gt"]))
    UsdGeom.Xform.Define(gstage, "/World")
    set_stage_metadata(gstage, FPS, times[0], times[-1], "/World")
    for key, c, off in (("Target", target, TARGET_OFFSET), ("Source_Target", rec_target, REC_OFFSET)):
        _write_points(gstage, f"/World/{key}_GT", c, pose(c, local_rot, root), times, off)
    gstage.GetRootLayer().Save()
    return rel


def _top4(c: Creature) -> Creature:
    """``c`` with its skin weights cut to the 4 largest per vertex (what the stage stores), renormalised."""
    import dataclasses

    w = c.weights.copy()
    if w.shape[1] > 4:
        cut = np.argpartition(-w, 3, axis=1)[:, 4:]
        np.put_along_axis(w, cut, 0.0, axis=1)
    return dataclasses.replace(c, weights=w / w.sum(axis=1, keepdims=True))


def export_creature_set(output, n_frames: int = 30, progress=None):
    """Write ``output/creature`` (replacing it when complete) in the :mod:`hmc_usd.eval.cases` format."""
    import json
    import os
    import shutil
    from pathlib import Path

    if n_frames < 2:
        raise ValueError(f"n_frames must be >= 2, got {n_frames}")
    output = Path(output)
    final, work = output / "creature", output / f".creature.tmp{os.getpid()}"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    cases = []
    try:
        for i, (kind, src_name, variant, tgt_name) in enumerate(CASES):
            src = _top4(build(kind, src_name, DENSITY))
            tgt = _top4(build(kind, tgt_name, DENSITY))
            rec = _top4(build(kind, src_name, REC_DENSITY))
            rec.name = f"{src_name}_retess"
            rot, root = gait(src, n_frames, variant)
            base = f"{i:02d}_{src_name}_gait{variant}__{tgt_name}"
            r = write_case(work, base, src, tgt, rec, rot, root)
            common = {"stage": r["stage"], "source": "/World/Source", "frames": f"1:{n_frames}",
                      "description": f"{kind}: {src_name} ({len(src.vertices)} v) gait {variant}"}
            cases += [
                {"name": f"{i:02d} {src_name}[gait{variant}]→{tgt_name}", "task": "ret", "target": "/World/Target",
                 "ground_truth": {"layer": r["gt"], "prim": "/World/Target_GT"}, **common},
                {"name": f"{i:02d} {src_name}[gait{variant}]→{rec.name}", "task": "rec",
                 "target": "/World/Source_Target",
                 "ground_truth": {"layer": r["gt"], "prim": "/World/Source_Target_GT"}, **common},
            ]
            if progress:
                progress(f"creature {i + 1}/{len(CASES)}: {base}")
        manifest = {
            "format": "hmc-usd-eval-cases", "version": 1, "set": "creature",
            "description": (f"hmc-usd data export-testset --set creature: procedural quadrupeds and snakes "
                            f"(hmc_usd/data/creatures.py), {n_frames} frames at 30 fps of a procedural gait; GT = "
                            "each target posed by its own skinning with the source's joint rotations; rec. targets "
                            f"are the source's body re-tessellated ({REC_DENSITY:g} vs {DENSITY:g} rings per metre)."),
            "cases": cases,
        }
        (work / "cases.json").write_text(json.dumps(manifest, indent=2, ensure_ascii=False) + "\n")
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    if final.exists():
        shutil.rmtree(final)
    os.replace(work, final)
    return final
