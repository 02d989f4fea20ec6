"""Part supervision from real rigs: the skinning and joint heads learn real characters in random rests.

A real character's rig has its own joints, so its skinning cannot pin part j to joint j as the
Anny rig's does (:func:`hmc_usd.model.losses.skinning_joint_ce`).  What every humanoid rig shares is
its *roles*: the eight limb bones (upper arm, forearm, thigh, shin, each side; found by name,
:func:`hmc_usd.eval.limbs.limb_joints`) and the torso (every joint no limb bone drives; hands and
feet follow their forearm and shin, :class:`~hmc_usd.training.real_pairs.RigMap`).  The template's
31 tree parts fall into the same nine roles (:data:`PART_ROLE`), so two terms supervise the model
on a real character:

* **role cross-entropy** (:func:`role_ce`): per vertex, ``−Σ_r g_r log Σ_{p ∈ r} w_p``, where g is
  the rig's skinning pooled by role (:func:`vertex_roles`: the nine, with the hands, the feet and the
  head split off, :data:`hmc_usd.model.template.ROLES`) and w the predicted part skinning;
* **limb joint distance** (:func:`limb_joint_loss`): the predicted joint points of the template's
  shoulders, elbows, wrists, hips, knees and ankles (:data:`LIMB_JOINT_PARTS`) against the rig's
  own joints (normalised units).

Every sample is delivered in a **random rest** (:func:`random_rest`): the rig's limbs swung to a
random arm elevation (from over the horizontal to near the sides), arms forward, elbows and knees
bent, legs apart, both sides alike up to a few degrees; the rig re-skins the mesh, so its roles
and joints stay exact.  The working mesh and hierarchy are then built from the re-posed mesh as
inference builds them (:func:`prepare_levels`), so the network sees what it will see on a user's
character.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..eval.limbs import BONES

from ..model.template import LIMB_JOINT_PARTS, PART_ROLE, ROLES, TORSO  # noqa: F401 - re-exported for the trainer
from .real_pairs import parents_first


def role_matrix(parts: int) -> np.ndarray:
    """``(parts, 9)`` float32: part → role one-hot (rows of parts without a role are zero)."""
    if parts < len(PART_ROLE):
        raise ValueError(f"the model has {parts} parts, the role table {len(PART_ROLE)}")
    m = np.zeros((parts, len(ROLES)), dtype=np.float32)
    m[np.arange(len(PART_ROLE)), PART_ROLE] = 1.0
    return m


def role_ce(weights, roles, part_roles, eps: float = 1e-8):
    """Cross-entropy of predicted part skinning pooled by role against the rig's roles.

    weights : (N, P) predicted skinning (rows sum to 1); roles : (N, R) the rig's skinning pooled
    by role (rows sum to 1); part_roles : (P, R) :func:`role_matrix`.  Returns the mean over vertices.
    """
    if weights.shape[0] != roles.shape[0] or part_roles.shape != (weights.shape[1], roles.shape[1]):
        raise ValueError(f"weights {tuple(weights.shape)}, roles {tuple(roles.shape)}, "
                         f"part_roles {tuple(part_roles.shape)} do not agree")
    pooled = (weights @ part_roles).clamp_min(eps)
    return -(roles * pooled.log()).sum(-1).mean()


def limb_joint_loss(joints, targets):
    """Mean distance (normalised units) of the limb joint points from the rig's.

    joints : (S, J, 3) predicted joint points; targets : (12, 3) the rig's joints in the order of
    :data:`LIMB_JOINT_PARTS`.
    """
    parts = list(LIMB_JOINT_PARTS)
    return (joints[0, parts] - targets).norm(dim=-1).mean()


# --- random rests on a real rig ------------------------------------------------------------------

def _rotation_about(r: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(4, 4) rotation ``r`` (3, 3) about point ``p``."""
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = p - r @ p
    return m


def _unit(v):
    return v / np.linalg.norm(v)


def _min_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    from .real_pairs import _min_rotation as mr

    return mr(_unit(a)[None], _unit(b)[None])[0]



@dataclass
class RestDraw:
    """One random rest (degrees): arm elevation below the horizontal, arm forward, elbow bend,
    leg spread, leg forward, knee bend; ``asym`` degrees of noise per side; and proportions: the
    arm bones' and the leg bones' lengths as a share of the rig's (each bone stretched along itself)
    and the head's size (its vertices and everything below the head joint scaled about it).

    ``chibi`` is the share of draws given a game character's proportions (a head 1.4–2.4× as large,
    legs 0.3–0.6× and arms 0.5–0.9× as long): the library's chibis (KayKit) have their hip joints at
    0.19–0.24 of the height, below every Anny training body (0.29–0.64)."""

    arm_down: float
    arm_forward: float
    elbow: float
    leg_out: float
    leg_forward: float
    knee: float
    asym: float = 5.0
    arm_length: float = 1.0
    leg_length: float = 1.0
    head_scale: float = 1.0

    @classmethod
    def draw(cls, rng: np.random.Generator, chibi: float = 0.0) -> "RestDraw":
        short = rng.random() < 0.5  # half the draws keep the rig's proportions
        d = cls(arm_down=float(rng.uniform(-15, 75)), arm_forward=float(rng.uniform(-10, 45)),
                elbow=float(rng.uniform(0, 50) if rng.random() < 0.6 else 0.0),
                leg_out=float(rng.uniform(-3, 15)), leg_forward=float(rng.uniform(-5, 20)),
                knee=float(rng.uniform(0, 30) if rng.random() < 0.4 else 0.0),
                arm_length=float(rng.uniform(0.55, 1.25)) if short else 1.0,
                leg_length=float(rng.uniform(0.45, 1.2)) if short else 1.0)
        if chibi > 0 and rng.random() < chibi:
            d.head_scale = float(rng.uniform(1.4, 2.4))
            d.leg_length = float(rng.uniform(0.3, 0.6))
            d.arm_length = float(rng.uniform(0.5, 0.9))
        return d


def _translation(t: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = t
    return m


def attached_parents(rig, radius: float = 0.08) -> np.ndarray:
    """``(J,)`` parents with each IK-style hand or foot joint re-attached to its limb.

    Some rigs (seven of the library's Quaternius humanoids) parent the foot joints to the root, IK
    controls that the animation keeps at the ankle: posed through the parent tree alone, such a
    foot stays where it was bound while its leg swings or shortens, and its vertices read as the
    torso's.  A joint outside a forearm's or shin's subtree (and not on its chain to the root)
    whose bind position lies near the bone's tail — within ``radius`` × the height of the wrist or
    ankle, and at least 0.85 of the way along the bone — is given the bone's tail as its parent."""
    parents = np.asarray(rig.parents).copy()
    pos = rig.bind_positions
    pieces = getattr(rig, "piece_points", None)
    height = float(np.ptp((np.concatenate(pieces) if pieces else pos)[:, 1])) or 1.0

    def chain(k):
        out = []
        while k >= 0:
            out.append(int(k))
            k = int(rig.parents[k])
        return out

    for b in BONES:
        if not b.startswith(("forearm", "shin")):
            continue
        j0, j1 = rig.bones[b]
        axis = pos[j1] - pos[j0]
        length2 = float(axis @ axis)
        on_chain = set(chain(j1))
        for k in range(len(parents)):
            if k in on_chain or j0 in chain(k):
                continue
            t = float((pos[k] - pos[j0]) @ axis) / max(length2, 1e-12)
            if t >= 0.85 and np.linalg.norm(pos[k] - pos[j1]) < radius * height:
                parents[k] = j1
    return parents


def _head_joint(rig) -> int:
    """The rig's head joint: the first joint (from the root down) named head, else neck; -1 if none."""
    import re

    order = parents_first(rig.parents)
    for pattern in (r"head", r"neck"):
        for k in order:
            name = str(rig.joint_names[k]).rsplit("/", 1)[-1]
            if re.search(pattern, name, re.I) and not re.search(r"end|top|tip", name, re.I):
                return int(k)
    return -1


def random_rest(rig, draw: RestDraw, rng: np.random.Generator) -> tuple:
    """``(mats (J, 4, 4), joints (J, 3))``: world-space skinning matrices putting ``rig``
    (:class:`hmc_usd.eval.limbs.Rig`) into the rest ``draw``, and its joints there.

    The bind pose's torso is kept; each limb bone is stretched along itself to its drawn length
    (its vertices stretch, the joints below it move rigidly) and swung about its head joint; IK
    hands and feet move with their limbs (:func:`attached_parents`)."""
    frame = rig.frame  # columns: left, up, forward
    left, up, fwd = frame[:, 0], frame[:, 1], frame[:, 2]
    pos = rig.bind_positions
    noise = lambda: float(rng.normal(0.0, draw.asym))  # noqa: E731
    want = {}
    for side, s in (("l", 1.0), ("r", -1.0)):
        a, f = np.radians(draw.arm_down + noise()), np.radians(draw.arm_forward + noise())
        arm = np.cos(a) * np.cos(f) * s * left - np.sin(a) * up + np.cos(a) * np.sin(f) * fwd
        want[f"upper_arm_{side}"] = ("dir", arm, draw.arm_length)
        want[f"forearm_{side}"] = ("bend", fwd, np.radians(max(0.0, draw.elbow + noise())), draw.arm_length)
        o, f = np.radians(draw.leg_out + noise()), np.radians(draw.leg_forward + noise())
        leg = -np.cos(o) * np.cos(f) * up + np.sin(o) * s * left + np.cos(o) * np.sin(f) * fwd
        want[f"thigh_{side}"] = ("dir", leg, draw.leg_length)
        want[f"shin_{side}"] = ("bend", -fwd, np.radians(max(0.0, draw.knee + noise())), draw.leg_length)
    by_head = {rig.bones[b][0]: b for b in BONES}
    bone_vec = {b: pos[rig.bones[b][1]] - pos[rig.bones[b][0]] for b in BONES}
    n = len(rig.parents)
    d = np.repeat(np.eye(4)[None], n, axis=0)  # what skins each joint's vertices
    rigid = d.copy()  # what the joints below it inherit (the stretch as a translation only)
    joints = pos.copy()
    head_joint = _head_joint(rig) if draw.head_scale != 1.0 else -1
    tree = attached_parents(rig)
    for j in parents_first(tree):
        par = int(tree[j])
        base = rigid[par] if par >= 0 else np.eye(4)
        joints[j] = base[:3, :3] @ pos[j] + base[:3, 3]
        if j == head_joint:  # the head and all below it scaled about the head joint
            grow = np.eye(4)
            grow[:3, :3] *= draw.head_scale
            grow[:3, 3] = joints[j] - draw.head_scale * joints[j]
            d[j] = rigid[j] = grow @ base
            continue
        if j not in by_head:
            d[j] = rigid[j] = base
            continue
        b = by_head[j]
        head = joints[j]
        cur = base[:3, :3] @ bone_vec[b]
        length = float(np.linalg.norm(cur))
        u = cur / length
        spec = want[b]
        if spec[0] == "dir":
            target = spec[1]
        else:  # bend the bone's current line towards ``spec[1]`` by spec[2]
            t = spec[1] - (spec[1] @ u) * u
            target = u if np.linalg.norm(t) < 1e-6 else np.cos(spec[2]) * u + np.sin(spec[2]) * _unit(t)
        scale = spec[-1]
        rot = _rotation_about(_min_rotation(u, target), head)
        stretch = np.eye(4)
        stretch[:3, :3] += (scale - 1.0) * np.outer(u, u)
        stretch[:3, 3] = head - stretch[:3, :3] @ head
        d[j] = rot @ stretch @ base
        rigid[j] = rot @ _translation((scale - 1.0) * length * u) @ base
    return d, joints


def add_props(arrays, rig, rng: np.random.Generator, chance: float = 0.35):
    """``arrays`` (:func:`character_arrays`) with, on each hand by ``chance``, a random box held in it
    (a weapon, a shield, a tool: 0.1–0.5 × the height long), rigidly bound to the hand joint; its
    role is the hand's.  Props shift the bounding box off the body, as real characters' do."""
    import trimesh

    pts, faces, idx, wts, roles = arrays
    height = float(np.ptp(pts[:, 1]))
    frame = rig.frame
    extra = []
    for side in ("l", "r"):
        if rng.random() >= chance:
            continue
        wrist = rig.bones[f"forearm_{side}"][1]
        size = np.array([rng.uniform(0.02, 0.08), rng.uniform(0.1, 0.5), rng.uniform(0.02, 0.2)]) * height
        box = trimesh.creation.box(extents=size)
        axis = rng.normal(size=3)
        r = _min_rotation(np.array([0.0, 1.0, 0.0]), axis)
        v = (box.vertices @ r.T) @ frame.T + rig.bind_positions[wrist] + frame @ rng.normal(0, 0.03, 3) * height
        extra.append((v, box.faces, wrist))
    if not extra:
        return arrays
    role = np.zeros(roles.shape[1], np.float32)
    for v, f, wrist in extra:
        role[:] = 0.0
        role[ROLES.index("hand_" + ("l" if wrist == rig.bones["forearm_l"][1] else "r"))] = 1.0
        faces = np.concatenate([faces, f + len(pts)])
        pts = np.concatenate([pts, v])
        i = np.zeros((len(v), idx.shape[1]), np.int64)
        i[:, 0] = wrist
        w = np.zeros((len(v), wts.shape[1]))
        w[:, 0] = 1.0
        idx, wts = np.concatenate([idx, i]), np.concatenate([wts, w])
        roles = np.concatenate([roles, np.repeat(role[None], len(v), axis=0)])
    return pts, faces, idx, wts, roles


def skin_points(points: np.ndarray, joints: np.ndarray, weights: np.ndarray, mats: np.ndarray) -> np.ndarray:
    """``(V, 3)`` linear blend skinning of bind ``points`` (V, 3) with influences (V, k) by ``mats`` (J, 4, 4)."""
    m = np.einsum("vk,vkij->vij", weights / weights.sum(1, keepdims=True), mats[joints])
    return np.einsum("vij,vj->vi", m[:, :3, :3], points) + m[:, :3, 3]


# --- characters ---------------------------------------------------------------------------------

@dataclass
class RealPose:
    """One real character in one rest, prepared as inference prepares it."""

    name: str
    levels_data: list  # list[LevelData], finest first (normalised)
    roles: list  # per level (N_k, 9) float32
    joints: np.ndarray  # (12, 3) normalised, order of LIMB_JOINT_PARTS


def character_arrays(rig):
    """The rig's whole mesh at bind: ``(points (V, 3), faces (F, 3), influences (V, k), weights (V, k),
    roles (V, R))`` (:func:`vertex_roles`), pieces in file order."""
    pts, faces, idx, wts = [], [], [], []
    off = 0
    k = max(rig.piece_influences(i)[0].shape[1] for i in range(len(rig.piece_points)))
    for i, p in enumerate(rig.piece_points):
        ji, wi = rig.piece_influences(i)
        pad = k - ji.shape[1]
        ji = np.pad(ji, ((0, 0), (0, pad)))
        wi = np.pad(wi, ((0, 0), (0, pad)))
        pts.append(p)
        faces.append(np.asarray(rig.plan.char.pieces[i].faces, dtype=np.int64) + off)
        idx.append(ji)
        wts.append(wi)
        off += len(p)
    idx, wts = np.concatenate(idx).astype(np.int64), np.concatenate(wts).astype(np.float64)
    pts = np.concatenate(pts)
    return pts, np.concatenate(faces), idx, wts, vertex_roles(rig, pts, idx, wts)


def vertex_roles(rig, points: np.ndarray, idx: np.ndarray, wts: np.ndarray) -> np.ndarray:
    """``(V, len(ROLES))`` float32: each bind vertex's skinning pooled by role.

    The nine coarse roles come from the rig's joints (:class:`~hmc_usd.training.real_pairs.RigMap`:
    the eight limb bones by name, hands and feet with their forearm and shin, the torso); then the
    forearm's and shin's share of a vertex beyond the bone's tail joint (its projection on the bone
    past the wrist or ankle) is the hand's or foot's, and the torso's share on joints named neck or
    head, and every joint below them (hats, jaws, eyes), the head's."""
    import re

    from .real_pairs import RigMap

    coarse = RigMap(rig.joint_names, rig.parents, rig.bind_world, drive_parents=attached_parents(rig)).roles  # (J, 9)
    j = len(rig.parents)
    head = np.zeros(j, bool)
    for k in parents_first(rig.parents):
        name = str(rig.joint_names[k]).rsplit("/", 1)[-1]
        head[k] = bool(re.search(r"head|neck", name, re.I)) or (rig.parents[k] >= 0 and head[rig.parents[k]])
    roles_j = np.zeros((j, len(ROLES)), np.float32)
    roles_j[:, :coarse.shape[1]] = coarse
    torso_head = head & (coarse[:, TORSO] > 0)
    roles_j[torso_head, ROLES.index("head")] = roles_j[torso_head, TORSO]
    roles_j[torso_head, TORSO] = 0.0
    w = wts / np.maximum(wts.sum(1, keepdims=True), 1e-12)
    roles = np.einsum("vk,vkr->vr", w, roles_j[idx])
    pos = rig.bind_positions
    for split, bone in (("hand_l", "forearm_l"), ("hand_r", "forearm_r"), ("foot_l", "shin_l"), ("foot_r", "shin_r")):
        j0, j1 = rig.bones[bone]
        axis = pos[j1] - pos[j0]
        t = (points - pos[j0]) @ axis / float(axis @ axis)
        beyond = t > 1.0
        b, s_ = ROLES.index(bone), ROLES.index(split)
        roles[beyond, s_] += roles[beyond, b]
        roles[beyond, b] = 0.0
    return roles.astype(np.float32)


def prepare_levels(points: np.ndarray, faces: np.ndarray, levels: int = 1, working_vertices: int = 2000,
                   densify: bool = True, ratio: float = 0.6, eps: float = 0.01):
    """``(Normalization, list[LevelData], per-level vertices (N_k, 3))``: as ``HMCMethod`` prepares a character
    for a model trained here (:func:`hmc_usd.model.graph_tensors.prepare_character`, centred on its feet)."""
    from ..model.graph_tensors import prepare_character

    norm, _, _, hier, data = prepare_character(points, faces, levels=levels, working_vertices=working_vertices,
                                               densify=densify, ratio=ratio, eps=eps, standing=True)
    return norm, data, [m.vertices for m in hier.meshes]


def _prepared(points: np.ndarray, faces: np.ndarray, **prep) -> tuple:
    """``(Normalization, list[LevelData], per-level (N_k,) nearest mesh vertex)`` of a mesh already faced
    +Z (:func:`prepare_levels`; each level vertex's nearest vertex of ``points``, for roles and poses)."""
    from scipy.spatial import cKDTree

    norm, data, verts = prepare_levels(points, faces, **prep)
    tree = cKDTree(norm.apply(points))
    return norm, data, [tree.query(v)[1] for v in verts]


def real_pose(rig, arrays, draw: RestDraw | None, rng: np.random.Generator, props: bool = False,
              jitter: float = 0.01, **prep) -> RealPose:
    """``rig`` in rest ``draw`` (None: its bind pose) prepared for the model, with its roles and limb joints.

    The character is turned to face +Z first (its rig's body frame: some are authored sideways),
    then normalised as inference normalises it (:func:`prepare_levels`), plus a random offset of
    ``jitter`` (normalised units, normal, x and z).  ``props``: random boxes in the hands
    (:func:`add_props`)."""
    from ..model.graph_tensors import LevelData

    if props:
        arrays = add_props(arrays, rig, rng)
    pts, faces, idx, wts, roles = arrays
    if draw is None:
        posed, jpos = pts, rig.bind_positions
    else:
        mats, jpos = random_rest(rig, draw, rng)
        posed = skin_points(pts, idx, wts, mats)
    posed, jpos = posed @ rig.frame, jpos @ rig.frame
    norm, data, nearest = _prepared(posed, faces, **prep)
    level_roles = [roles[n] for n in nearest]
    limb = norm.apply(np.stack([jpos[rig.bones[b][e]] for b, e in LIMB_JOINT_PARTS.values()]))
    shift = rng.normal(0.0, jitter, 3) * np.array([1.0, 0.0, 1.0]) if jitter else np.zeros(3)
    data = [LevelData(x.vertices - shift, x.faces, x.graph, x.a_inv, x.a) for x in data]
    return RealPose(rig.name, data, level_roles, (limb - shift).astype(np.float32))


# --- the real-character bank ----------------------------------------------------------------------

def _build_character(args):
    """Worker: ``(name, [RealPose, ...])`` for one library character: its bind pose, then ``rests`` random rests."""
    file, name, rests, seed, prep, chibi = args
    from ..eval.limbs import load_rig

    rig = load_rig(file, name)
    arrays = character_arrays(rig)
    rng = np.random.default_rng([seed, *map(ord, name)])
    out = [real_pose(rig, arrays, None, rng, jitter=0.0, **prep)]
    for _ in range(rests):
        out.append(real_pose(rig, arrays, RestDraw.draw(rng, chibi=chibi), rng, props=True, **prep))
    return name, out


def real_bank(characters, cache_dir, rests: int = 7, seed: int = 0, prep: dict | None = None,
              workers: int = 1, progress=None, chibi: float = 0.0) -> dict:
    """``{name: [RealPose, ...]}`` for ``characters`` (:class:`hmc_usd.eval.real_lib.LibraryCharacter`),
    each in its bind pose and ``rests`` random rests (``chibi``: :meth:`RestDraw.draw`); cached per
    character in ``cache_dir``."""
    import pickle
    from pathlib import Path

    from ..atomic_io import write_atomically

    prep = dict(prep or {})
    cache_dir = Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    key = f"v6_r{rests}_s{seed}_" + (f"c{chibi:g}_" if chibi else "") + "_".join(f"{k}{prep[k]}" for k in sorted(prep))
    out, todo = {}, []
    for c in characters:
        path = cache_dir / f"{c.name}__{key}.pkl"
        if path.is_file():
            out[c.name] = pickle.loads(path.read_bytes())
        else:
            todo.append((str(c.file), c.name, rests, seed, prep, chibi))
    if todo:
        if workers > 1:
            from concurrent.futures import ProcessPoolExecutor

            with ProcessPoolExecutor(workers) as ex:
                results = list(ex.map(_build_character, todo))
        else:
            results = [_build_character(t) for t in todo]
        for name, poses in results:
            blob = pickle.dumps(poses)
            write_atomically(cache_dir / f"{name}__{key}.pkl", lambda tmp, b=blob: Path(tmp).write_bytes(b))
            out[name] = poses
            if progress:
                progress(f"real parts: {name} ready ({len(poses)} rests)")
    return out


def _levels_of(pose: RealPose, model):
    from ..model.graph_tensors import build_levels

    return build_levels([pose.levels_data])[: model.n_levels]


def real_terms(model, pose: RealPose, part_roles, joint_weight: float = 1.0):
    """``(loss, terms)`` of one real character in one rest: role cross-entropy at every level plus
    ``joint_weight`` × the limb joint distance at every level with joint points."""
    import torch

    levels = _levels_of(pose, model)
    enc = model.encode(levels, codes=False)
    ce = sum(role_ce(w, torch.from_numpy(r), part_roles) for w, r in zip(enc.weights, pose.roles) if w is not None)
    target = torch.from_numpy(pose.joints)
    jl = sum(limb_joint_loss(q, target) for q in enc.joints if q is not None)
    loss = ce + joint_weight * jl
    return loss, {"role_ce": float(ce.detach()), "limb_l2": float(jl.detach())}


# --- pairs of real characters: the source's pose on the target's bones ----------------------------

@dataclass
class PosableCharacter:
    """A real character at bind, prepared for the model, that :func:`posed_levels` can put in any pose of
    its rig: each level vertex follows its nearest vertex of the whole mesh."""

    name: str
    rig: object
    arrays: tuple  # character_arrays(rig)
    norm: object  # the bind's Normalization (after facing +Z)
    levels_data: list  # list[LevelData], finest first
    nearest: list  # per level (N_k,) indices into the mesh's vertices


def posable(rig, arrays, **prep) -> PosableCharacter:
    """``rig`` (facing +Z) prepared at bind as :func:`real_pose` prepares it, with each level vertex's nearest mesh vertex."""
    norm, data, nearest = _prepared(arrays[0] @ rig.frame, arrays[1], **prep)
    return PosableCharacter(rig.name, rig, arrays, norm, data, nearest)


def posed_levels(pc: PosableCharacter, mats: np.ndarray, joints: np.ndarray) -> tuple:
    """``(per-level posed vertices [(N_k, 3)], bone directions (8, 3))`` of ``pc`` skinned by ``mats``
    (:func:`random_rest`'s), normalised as its bind; the directions (unit, facing +Z) of the bones of
    :data:`~hmc_usd.eval.limbs.BONES` between the posed ``joints`` (J, 3, world)."""
    from ..eval.limbs import BONES

    pts, _, idx, wts, _ = pc.arrays
    world = skin_points(pts, idx, wts, mats) @ pc.rig.frame
    flat = pc.norm.apply(world)
    j = joints @ pc.rig.frame
    dirs = np.stack([j[pc.rig.bones[b][1]] - j[pc.rig.bones[b][0]] for b in BONES])
    return [flat[n] for n in pc.nearest], dirs / np.linalg.norm(dirs, axis=1, keepdims=True)


#: Each bone's (head, tail) rows of the 12 limb joints (:data:`LIMB_JOINT_PARTS` order: shoulder, elbow,
#: wrist left then right, hip, knee, ankle left then right).
_BONE_ENDS = {"upper_arm_l": (0, 1), "forearm_l": (1, 2), "upper_arm_r": (3, 4), "forearm_r": (4, 5),
              "thigh_l": (6, 7), "shin_l": (7, 8), "thigh_r": (9, 10), "shin_r": (10, 11)}


def result_bone_directions(rest, result, roles, joints, min_role: float = 0.5, near: float = 0.5):
    """``[(P, 3) or None] × 8``: unit directions of the limb bones of :data:`~hmc_usd.eval.limbs.BONES` in
    a result, read through the target's own roles (None where a bone has under 4 vertices).

    rest : (N, 3) target rest (level 0); result : (P, N, 3); roles : (N, 14) the rig's role weights;
    joints : (12, 3) the rest's limb joints (``_BONE_ENDS`` rows).  Each bone's vertices (role weight ≥
    ``min_role``, within ``near`` × its length of the bone's line and along its length: the limb, not
    a shield bound to it) are fitted rigidly, weighted by role (float64; the orthogonal polar factor of
    the cross-covariance by Newton's iteration, whose gradient stays finite where an SVD's does not: a
    limb is nearly a cylinder), and the fit turns the bone's rest direction.  Differentiable.
    """
    import torch

    from ..eval.limbs import BONES

    out = []
    for b in BONES:
        h, t = joints[_BONE_ENDS[b][0]], joints[_BONE_ENDS[b][1]]
        d = t - h
        w = roles[:, ROLES.index(b)]
        along = ((rest - h) @ d) / (d @ d)
        off = (rest - h - along[:, None] * d).norm(dim=-1)
        keep = (w >= min_role) & (off <= near * d.norm()) & (along > -0.1) & (along < 1.1)
        if int(keep.sum()) < 4:
            out.append(None)
            continue
        x = rest[keep].double()
        y = result[:, keep].double()
        ww = w[keep].double()
        ww = ww / ww.sum()
        cx = (x * ww[:, None]).sum(0)
        cy = (y * ww[None, :, None]).sum(1, keepdim=True)
        cov = torch.einsum("n,ni,pnj->pij", ww, x - cx, y - cy)  # (P, 3, 3)
        r = cov.transpose(1, 2)  # its orthogonal polar factor is the fit: Newton's iteration, no SVD
        r = r / r.norm(dim=(1, 2), keepdim=True).clamp_min(1e-12)
        for _ in range(12):
            r = 0.5 * (r + torch.linalg.inv(r).transpose(1, 2))
        out.append((r @ (d / d.norm()).double()).float())
    return out


def real_pair_terms(model, src: PosableCharacter, poses: list, src_dirs: np.ndarray, tgt: RealPose):
    """``(loss, terms)``: the limb metric as a loss.  ``src`` in ``poses`` (P of :func:`posed_levels`'
    level vertices) retargeted onto ``tgt``; each of the result's limb bones, read through the target's
    own roles (:func:`result_bone_directions`), against the source's (``src_dirs`` (P, 8, 3)): the mean
    of 1 − cos over bones and poses (both characters face +Z)."""
    import torch

    from ..model.graph_tensors import build_levels

    s_levels = build_levels([src.levels_data])[: model.n_levels]
    t_levels = _levels_of(tgt, model)
    s_enc, t_enc = model.encode(s_levels), model.encode(t_levels)
    pose = torch.from_numpy(np.stack([p[0] for p in poses]).astype(np.float32))
    with torch.no_grad():  # the rest alignment's SVD has no finite gradient on bones it turns by 0 (rank one)
        align = model.pair_alignment(s_enc, t_enc)
    out = model.retarget(s_enc, pose, t_enc, align=align)
    res = out.levels[0].vertices
    dirs = result_bone_directions(t_levels[0].rest, res, torch.from_numpy(tgt.roles[0]), torch.from_numpy(tgt.joints))
    want = torch.from_numpy(src_dirs.astype(np.float32))
    cos = [(d * want[:, k]).sum(-1) for k, d in enumerate(dirs) if d is not None]
    if not cos:
        return torch.zeros(()), {"pair_deg": float("nan")}
    cos = torch.stack(cos, 1)
    loss = (1.0 - cos).mean()
    deg = float(torch.rad2deg(torch.arccos(cos.detach().clamp(-1, 1))).mean())
    return loss, {"pair_loss": float(loss.detach()), "pair_deg": deg}


def spread(names: list, count: int) -> list:
    """``count`` of ``names`` evenly spread over the list (all when there are no more): the Anny
    training list holds its human bodies first and its stylized ones after them, so its first
    ``count`` would be humans only."""
    if len(names) <= count:
        return list(names)
    return [names[i] for i in np.linspace(0, len(names) - 1, count).round().astype(int)]


@dataclass
class RealPartsConfig:
    """What a real-parts run does (written to the run folder as ``config.json``)."""

    steps: int = 1500
    lr: float = 3e-4
    warmup: int = 50
    rests: int = 7
    chibi: float = 0.0  # share of the random rests drawn with a chibi's proportions (RestDraw.draw)
    seed: int = 0
    joint_weight: float = 1.0
    anny_weight: float = 1.0  # the Anny 'rest' terms (joint_ce + joint_l2 over the 31 joints) per step
    anny_variants: tuple = ("rest_pose", "rigid", "remesh")
    anny_versions: int = 3
    anny_characters: int = 60
    #: learning without forgetting: on each Anny sample, KL of the shipped model's skinning (all parts,
    #: every level) to this model's, plus the distance between the two models' joint points, times this.
    anny_distill: float = 0.0
    #: the skinning and joint heads also read the graph-geodesic features (HMCConfig.geodesic), their
    #: new input columns zero at the start (so the run starts from the shipped model's output).
    geodesic: bool = False
    #: the Anny retargeting objective (``hmc-usd train``'s paired samples: source pose → target pose,
    #: exact ground truth; the shipped run's losses) on one sample a step, times this (0: off); with
    #: ``freeze`` leaving ``dec`` out, the pose decoders follow the skinning the real terms move.
    anny_pairs: float = 0.0
    #: the limb metric as a loss on pairs of training characters (:func:`real_pair_terms`: one source in
    #: ``pair_poses`` random poses of its rig onto another character in one of its rests), times this.
    pairs: float = 0.0
    pair_poses: int = 2
    #: the parts the rest alignment leaves alone at inference (``HMCMethod``'s ``rest_fixed_parts``),
    #: given by the caller: the pairs run through the rest alignment as inference does.
    rest_fixed_parts: tuple = ()
    freeze: tuple = ("enc", "dec")
    checkpoint_every: int = 50
    val_every: int = 250
    threads: int = 1
    max_minutes: float = 120.0


def _anny_terms(model, bank, name: str, teacher=None, distill: float = 0.0):
    """The Anny rig's terms on one character: part j ↔ joint j cross-entropy and the 31 joint points;
    with a ``teacher`` (the shipped model, frozen) and ``distill`` > 0, also ``distill`` × (KL of the
    teacher's skinning to this model's, over all parts, mean over vertices and levels, plus the mean
    distance between the two models' joint points)."""
    from ..model.losses import joint_position_loss, skinning_joint_ce
    from .loop import _joints_per_level, _levels, _rig_joints

    import torch

    count = len(model.config.part_parents)
    rig = _rig_joints(bank, name, count)
    # centred on the feet, as the real characters are (Normalization.fit_standing on the bank's rest)
    from ..geometry.normalize import Normalization

    rest = bank.rest[name].double().numpy()
    shift = torch.from_numpy(Normalization.fit_standing(rest, bank.faces[name].numpy()).center).float()
    shift = shift * torch.tensor([1.0, 0.0, 1.0])  # the bank's rest is already unit height
    levels = [lev.translated(-shift) for lev in _levels(model, bank, name)]
    enc = model.encode(levels, codes=False)
    gt = _joints_per_level(levels, bank.weights[name])
    ce = sum(skinning_joint_ce(w, j) for w, j in zip(enc.weights, gt) if w is not None)
    jl = sum(joint_position_loss(q, rig - shift) for q in enc.joints if q is not None)
    terms = {"anny_ce": float(ce.detach()), "anny_l2": float(jl.detach())}
    loss = ce + jl
    if teacher is not None and distill > 0:
        with torch.no_grad():
            ref = teacher.encode(levels, codes=False)
        kl = sum((t * (t.clamp_min(1e-8).log() - w.clamp_min(1e-8).log())).sum(-1).mean()
                 for w, t in zip(enc.weights, ref.weights) if w is not None and t is not None)
        jd = sum((q - r).norm(dim=-1).mean() for q, r in zip(enc.joints, ref.joints) if q is not None and r is not None)
        loss = loss + distill * (kl + jd)
        terms["anny_kl"] = float(kl.detach())
    return loss, terms


def with_geodesic(model):
    """A copy of ``model`` whose skinning and joint heads also read the geodesic features
    (:attr:`HMCConfig.geodesic <hmc_usd.model.hmc.HMCConfig>`): the same weights, the new input columns
    of each head's first graph convolution zero, so it computes what ``model`` does."""
    import dataclasses

    import torch

    from ..model.hmc import HMC

    out = HMC(dataclasses.replace(model.config, geodesic=True))
    state = dict(model.state_dict())
    mine = out.state_dict()
    for key, value in state.items():
        if mine[key].shape != value.shape:  # layers.k.{skin,joint_head}.convs.0.{self,nbr}_lin.weight
            grown = torch.zeros_like(mine[key])
            grown[:, : value.shape[1]] = value
            state[key] = grown
    out.load_state_dict(state)
    return out


def limb_validation(model, poses: dict) -> dict:
    """Per character (bind pose only) and overall: the mean limb joint error (normalised units) and the
    mean angle (degrees) between the predicted and the rig's limb bones."""
    import torch

    parts = list(LIMB_JOINT_PARTS)
    out = {}
    with torch.no_grad():
        for name, ps in poses.items():
            p = ps[0]
            enc = model.encode(_levels_of(p, model), codes=False)
            q = next(j for j in enc.joints if j is not None)[0].double().numpy()
            err = float(np.linalg.norm(q[parts] - p.joints, axis=1).mean())
            ang = []
            for a, b in _BONE_ENDS.values():
                u, v = q[parts[b]] - q[parts[a]], p.joints[b] - p.joints[a]
                ang.append(np.degrees(np.arccos(np.clip(u @ v / np.linalg.norm(u) / np.linalg.norm(v), -1, 1))))
            out[name] = {"joint": err, "angle": float(np.mean(ang))}
    out["mean"] = {k: float(np.mean([v[k] for n, v in out.items()])) for k in ("joint", "angle")}
    return out


def train(cfg: RealPartsConfig, out_dir, data_root, resume: bool = True, progress=print) -> dict:
    """Fine-tune the shipped default model's skinning and joint heads on the real library's training
    humanoids (random rests) and the Anny training characters (with their variants).

    Writes ``out_dir``: ``config.json``, ``log.csv`` (one row per step), ``val.csv`` (limb validation on
    the library's validation humanoids), ``last.pt`` every ``checkpoint_every`` steps (resumable),
    ``record.json`` (commit, wall time, figures).  Returns the record.
    """
    import json
    import subprocess
    import time
    from dataclasses import asdict
    from pathlib import Path

    import torch

    from ..data import splits
    from ..eval import real_lib as R
    from ..model.checkpoint import load_default, read_checkpoint, save_checkpoint
    from .dataset import CharacterBank
    from .loop import trainable_parameters

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads)
    t_start = time.time()
    model, meta = load_default()
    if cfg.geodesic:
        model = with_geodesic(model)
    prep = {"levels": model.config.levels, "working_vertices": int(meta.get("working_vertices", 2000)),
            "ratio": float(meta.get("ratio", 0.6)), "eps": float(meta.get("eps", 0.01))}
    cache = R.default_cache().parent / "real_parts"
    train_chars = R.split(data_root, "train", humanoid=True)
    val_chars = R.split(data_root, "val", humanoid=True)
    bank_real = real_bank(train_chars, cache, rests=cfg.rests, seed=cfg.seed, prep=prep, workers=2, progress=progress,
                          chibi=cfg.chibi)
    val_real = real_bank(val_chars, cache, rests=0, seed=cfg.seed + 1, prep=prep, workers=2, progress=progress)
    names = [n for n in splits.characters("train")]
    anny = CharacterBank(names, skip_missing=True) if cfg.anny_weight > 0 else None
    if anny is not None:
        anny.names = spread(anny.names, cfg.anny_characters)
    teacher = None
    if anny is not None and cfg.anny_distill > 0:
        teacher, _ = load_default()
        teacher.eval()
        for prm in teacher.parameters():
            prm.requires_grad_(False)
    pairs = None
    if cfg.anny_pairs > 0:
        from ..model.losses import LossWeights
        from .dataset import RetargetSamples
        from .loop import TrainConfig, sample_loss

        tc = TrainConfig.from_dict(meta["train_config"])
        pairs = RetargetSamples("train", seed=cfg.seed, kinds=("paired",), kind_weights=(1.0,),
                                character_kinds=tc.character_kinds, poses_per_sample=tc.poses_per_sample,
                                target_vertices=tc.working_vertices, skip_missing=True)
        pair_weights = LossWeights(**tc.loss)
    posables = {}
    if cfg.pairs > 0:
        from ..eval.limbs import load_rig

        model.config.rest_align = True
        model.config.rest_fixed_parts = tuple(int(x) for x in cfg.rest_fixed_parts)
        for c in train_chars:
            rig = load_rig(c.file, c.name)
            posables[c.name] = posable(rig, character_arrays(rig), **prep)
        progress(f"real parts: {len(posables)} characters posable for pairs")
    params = trainable_parameters(model, cfg.freeze)
    opt = torch.optim.Adam(params, lr=cfg.lr)
    step = 0
    last = out_dir / "last.pt"
    if resume and last.is_file():
        payload = read_checkpoint(last)
        model.load_state_dict(payload["state_dict"])
        opt.load_state_dict(payload["optimizer"])
        step = int(payload["meta"]["step"])
        progress(f"real parts: resumed at step {step}")
    (out_dir / "config.json").write_text(json.dumps(asdict(cfg), indent=1))
    part_roles = torch.from_numpy(role_matrix(model.config.parts))
    rng = np.random.default_rng([cfg.seed, step])
    real_names = sorted(bank_real)
    log = (out_dir / "log.csv").open("a")
    if step == 0:
        log.write("step,role_ce,limb_l2,anny_ce,anny_l2,anny_kl,anny_pair,pair_deg,seconds\n")
        v = limb_validation(model, val_real)
        (out_dir / "val.csv").write_text("step,joint,angle\n" + f"0,{v['mean']['joint']:.5f},{v['mean']['angle']:.3f}\n")
        progress(f"real parts: step 0 validation joint {v['mean']['joint']:.4f} angle {v['mean']['angle']:.2f}°")
    deadline = t_start + 60 * cfg.max_minutes
    v, v_step = None, -1  # the latest validation and its step
    while step < cfg.steps and time.time() < deadline:
        t0 = time.time()
        lr = float(cfg.lr * min(1.0, (step + 1) / max(1, cfg.warmup)) * 0.5 * (1 + np.cos(np.pi * step / cfg.steps)))
        for g in opt.param_groups:
            g["lr"] = lr
        model.train()
        name = real_names[int(rng.integers(len(real_names)))]
        pose = bank_real[name][int(rng.integers(len(bank_real[name])))]
        loss, terms = real_terms(model, pose, part_roles, cfg.joint_weight)
        if anny is not None:
            a = anny.names[int(rng.integers(len(anny.names)))]
            r = rng.random()
            if cfg.anny_variants and r < 0.75:
                var = cfg.anny_variants[int(rng.integers(len(cfg.anny_variants)))]
                a = anny.variant(a, var, int(rng.integers(cfg.anny_versions)), seed=cfg.seed)
            al, at = _anny_terms(model, anny, a, teacher, cfg.anny_distill)
            loss = loss + cfg.anny_weight * al
            terms.update(at)
        if posables:
            i = int(rng.integers(len(real_names)))
            a_name = real_names[i]
            b_name = real_names[(i + 1 + int(rng.integers(len(real_names) - 1))) % len(real_names)]  # another one
            src = posables[a_name]
            poses, dirs = [], []
            for _ in range(cfg.pair_poses):
                d = RestDraw.draw(rng)
                d.arm_length = d.leg_length = d.head_scale = 1.0  # a pose, not other proportions
                mats, jpos = random_rest(src.rig, d, rng)
                lv, dd = posed_levels(src, mats, jpos)
                poses.append(lv)
                dirs.append(dd)
            tgt = bank_real[b_name][int(rng.integers(len(bank_real[b_name])))]
            ql, qt = real_pair_terms(model, src, poses, np.stack(dirs), tgt)
            loss = loss + cfg.pairs * ql
            terms.update(qt)
        if pairs is not None:
            pl, pt = sample_loss(model, pairs.bank, pairs.sample(rng), 1.0, tc, pair_weights)
            loss = loss + cfg.anny_pairs * pl
            terms["anny_pair"] = pt.get("total", 0.0)
        opt.zero_grad()
        loss.backward()
        if all(p.grad is None or bool(torch.isfinite(p.grad).all()) for p in params):
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
        else:  # a non-finite gradient (never seen without the pairs): skip the step, keep the weights
            terms["skipped"] = 1.0
            progress(f"real parts: step {step + 1} skipped (a non-finite gradient)")
        step += 1
        log.write(f"{step},{terms['role_ce']:.5f},{terms['limb_l2']:.5f},{terms.get('anny_ce', 0):.5f},"
                  f"{terms.get('anny_l2', 0):.5f},{terms.get('anny_kl', 0):.5f},{terms.get('anny_pair', 0):.5f},"
                  f"{terms.get('pair_deg', 0):.3f},"
                  f"{time.time() - t0:.3f}\n")
        log.flush()
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            save_checkpoint(last, model, meta={**meta, "step": step, "run": "real_parts", "centring": "feet"},
                            extra={"optimizer": opt.state_dict()})
        if step % cfg.val_every == 0 or step == cfg.steps:
            model.eval()
            v, v_step = limb_validation(model, val_real), step
            with (out_dir / "val.csv").open("a") as f:
                f.write(f"{step},{v['mean']['joint']:.5f},{v['mean']['angle']:.3f}\n")
            progress(f"real parts: step {step} validation joint {v['mean']['joint']:.4f} angle "
                     f"{v['mean']['angle']:.2f}° ({name}: ce {terms['role_ce']:.3f})")
    log.close()
    model.eval()
    if v_step != step:  # stopped by the time budget, or resumed at the end: validate what is there
        v = limb_validation(model, val_real)
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).resolve().parents[2]).stdout.strip()
    except OSError:
        commit = ""
    record = {"commit": commit, "step": step, "steps": cfg.steps, "wall_minutes": (time.time() - t_start) / 60,
              "config": asdict(cfg), "validation": v, "train_characters": real_names,
              "anny_characters": len(anny.names) if anny is not None else 0}
    prev = out_dir / "record.json"
    if prev.is_file():
        old = json.loads(prev.read_text())
        record["wall_minutes"] += old.get("wall_minutes", 0.0) if old.get("step", 0) < step else 0.0
    prev.write_text(json.dumps(record, indent=1))
    return record
