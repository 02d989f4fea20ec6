"""Limb agreement: does the target take the source's pose?  The angle between each limb bone of the
result and the same bone of the source, between two different real characters.

For a source S (a rigged, animated glTF character) and a target T (another one, retargeted from its
unrigged copy), eight bones — upper arm, forearm, thigh, shin, left and right — are found in each
rig by name (:func:`limb_joints`).  A bone's direction in a posed mesh is its bind direction (head
joint → tail joint) turned by the rigid fit of the vertices it moves (:func:`bone_directions`), so
it is read the same way off the source's own skinning and off the result through **T's original
rig, which the retargeter never sees**.  On the source's own frames this reads the rig's joint line
to 0.9–2.4° (mean over bones and frames; KayKit's stubby shins 5–8°).  (Reading the bone as the line
between two groups of skin vertices, one at each joint, tilts it by the skin's asymmetry around the
bone, by a different angle for each character: an exact transfer of CesiumMan's walk onto KayKit
Rogue's rig scored 27° that way, its shins 54°.)  The two directions are
compared in each character's body frame (up, and the line from its right limbs to its left), so a
target facing another way is not penalised; the score is the mean angle in degrees over bones
and frames.

Floors and ceilings: the source's own frames on its own copy score 0; doing nothing (the rest pose)
scores what the rests and the motion differ by.

Units: positions in the characters' own units (the directions are unit vectors); angles in degrees.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

#: Heading of the BENCHMARKS section.
HEADER = "## Limb agreement (real characters)"
#: (source, clip) of the validation split that drive the others.
SOURCES = (("CesiumMan", None), ("RiggedFigure", None), ("KayKit_Rogue", "Walking_A"), ("KayKit_Barbarian", "Walking_B"))

#: The eight bones scored, each (limb, side).
BONES = ("upper_arm_l", "forearm_l", "upper_arm_r", "forearm_r", "thigh_l", "shin_l", "thigh_r", "shin_r")

_TOKENS = re.compile(r"[A-Z]+(?![a-z])|[A-Z]?[a-z]+|\d+")
_ARM = re.compile(r"arm", re.I)
_NOT_UPPER_ARM = re.compile(r"fore|lower|twist", re.I)
_LEG = re.compile(r"thigh|upleg|upperleg|leg", re.I)
_NOT_UPPER_LEG = re.compile(r"lower|calf|shin|ik|knee|foot|roll|twist", re.I)


def _side(name: str) -> str | None:
    """``'l'`` / ``'r'`` from a joint name's tokens (``LeftArm``, ``upperarm.l``, ``arm_joint_L_1``), else None."""
    leaf = name.rsplit("/", 1)[-1]
    toks = [t.lower() for part in re.split(r"[._\s\-]+", leaf) for t in _TOKENS.findall(part)]
    if "left" in toks or "l" in toks:
        return "l"
    if "right" in toks or "r" in toks:
        return "r"
    return None


def _depths(parents: np.ndarray) -> np.ndarray:
    d = np.zeros(len(parents), dtype=int)
    for j in range(len(parents)):  # parents first
        d[j] = 0 if parents[j] < 0 else d[parents[j]] + 1
    return d


def _heights(parents: np.ndarray) -> np.ndarray:
    """Per joint, the number of joints on its longest chain down to a leaf."""
    h = np.zeros(len(parents), dtype=int)
    for j in range(len(parents) - 1, -1, -1):
        if parents[j] >= 0:
            h[parents[j]] = max(h[parents[j]], h[j] + 1)
    return h


def limb_joints(joint_names, parents, bind_positions, up=(0.0, 1.0, 0.0)) -> dict:
    """Each bone of :data:`BONES` as ``(head joint, tail joint)`` indices into ``joint_names``.

    The upper arm starts at the shallowest joint named like an arm (not fore-/lower-), the thigh at
    the shallowest named like a leg (not calf / shin / IK …) whose bone points down, each on its side;
    a side with no joint named like an arm takes the shallowest leg-named joint whose bone does not
    point down and that sits at least a quarter of the rig's extent above the thigh (a rig that
    names its arms legs, as Quaternius' Skeleton does); the next two joints
    along the longest chain below give the elbow and wrist (knee and ankle).  Checked in the bind
    pose: the thighs must point down and every bone must have a length.

    Raises ``ValueError`` naming what is missing when the rig is not a recognisable humanoid.
    """
    names = [str(n) for n in joint_names]
    parents = np.asarray(parents)
    pos = np.asarray(bind_positions, dtype=np.float64)
    depth, height = _depths(parents), _heights(parents)
    children = [[] for _ in names]
    for j, p in enumerate(parents):
        if p >= 0:
            children[p].append(j)

    def chain(j0):
        out = [j0]
        for _ in range(2):
            kids = children[out[-1]]
            if not kids:
                return None
            out.append(max(kids, key=lambda k: (height[k], -k)))
        return out

    up = np.asarray(up, dtype=np.float64)
    extent = float(np.ptp(pos, axis=0).max()) or 1.0

    def named(yes, no, side):
        return [j for j, n in enumerate(names)
                if yes.search(n.rsplit("/", 1)[-1]) and not no.search(n.rsplit("/", 1)[-1])
                and _side(n) == side and chain(j) is not None]

    def points_down(j0):
        d = pos[chain(j0)[1]] - pos[j0]
        return d @ up <= -0.5 * np.linalg.norm(d)

    def shallowest(cand):
        return min(cand, key=lambda j: (depth[j], j))

    bones = {}
    for side in ("l", "r"):
        legs = named(_LEG, _NOT_UPPER_LEG, side)
        if not legs:
            raise ValueError(f"no leg joint on the {'left' if side == 'l' else 'right'} side")
        down = [j for j in legs if points_down(j)]
        thigh = shallowest(down or legs)
        arms = named(_ARM, _NOT_UPPER_ARM, side)
        if not arms:  # a second pair of "legs" held out at the shoulders (Quaternius Skeleton's UpperLeg.001)
            arms = [j for j in legs if not points_down(j) and (pos[j] - pos[thigh]) @ up > 0.25 * extent]
        if not arms:
            raise ValueError(f"no arm joint on the {'left' if side == 'l' else 'right'} side")
        for j0, (upper, lower) in ((shallowest(arms), ("upper_arm", "forearm")), (thigh, ("thigh", "shin"))):
            j0, j1, j2 = chain(j0)
            for a, b in ((j0, j1), (j1, j2)):
                if np.linalg.norm(pos[b] - pos[a]) < 0.01 * extent:
                    raise ValueError(f"bone {names[a]} → {names[b]} has no length")
            bones[f"{upper}_{side}"] = (j0, j1)
            bones[f"{lower}_{side}"] = (j1, j2)
    for side in ("l", "r"):
        j0, j1 = bones[f"thigh_{side}"]
        d = pos[j1] - pos[j0]
        if d @ up > -0.5 * np.linalg.norm(d):
            raise ValueError(f"the {side} thigh ({names[j0]}) does not point down in the bind pose")
    return bones


def body_frame(bind_positions, bones: dict, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """``(3, 3)`` columns (left, up, forward) of a character's bind pose: left from its right limbs' roots to its left ones."""
    pos = np.asarray(bind_positions, dtype=np.float64)
    up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    left = sum(pos[bones[f"{b}_l"][0]] - pos[bones[f"{b}_r"][0]] for b in ("upper_arm", "thigh"))
    left = left - (left @ up) * up
    if np.linalg.norm(left) < 1e-12:
        raise ValueError("the left and right limbs coincide")
    left /= np.linalg.norm(left)
    return np.stack([left, up, np.cross(left, up)], axis=1)


def bone_groups(weights: dict, bones: dict) -> dict:
    """Per bone, the vertices it moves and their weights: ``{bone: (indices, weights)}``.

    The vertices whose weight on the bone's head joint is at least 0.5 (else at least 0.2, else
    the 6 it weighs most, for a bone that shares every vertex): the bone's own core, whose motion
    is the bone's.  ``weights`` is ``{joint: (V,) weight}``.
    """
    out = {}
    for b in BONES:
        j0 = bones[b][0]
        cand = np.array([], dtype=int)
        for floor in (0.5, 0.2):
            cand = np.flatnonzero(weights[j0] >= floor)
            if len(cand) >= 6:
                break
        if len(cand) < 6:
            cand = np.argsort(-weights[j0])[:6]
            cand = cand[weights[j0][cand] > 0]
        if len(cand) < 3:
            raise ValueError(f"bone {b}: fewer than 3 vertices bound to it")
        out[b] = (cand, weights[j0][cand])
    return out


def bone_directions(rest: np.ndarray, frames: np.ndarray, groups: dict, bind_positions, bones: dict) -> np.ndarray:
    """``(T, 8, 3)`` unit directions of each limb bone in ``frames`` ``(T, V, 3)``: the bind bone (head
    joint → tail joint) turned by the rotation that best carries the bone's vertices from ``rest``
    ``(V, 3)`` to each frame (weighted Kabsch over :func:`bone_groups`).

    Exactly the bone's direction wherever its core moves rigidly, whatever the shape of the skin
    around it (a stubby chibi leg, a low-poly block): reading the bone off two groups of skin
    vertices instead would tilt it by the skin's own asymmetry, a different angle for each
    character.  Translations of ``rest`` against the rig (a target read in another place) do not
    matter."""
    from ..geometry.kabsch import weighted_kabsch

    pos = np.asarray(bind_positions, dtype=np.float64)
    frames = np.asarray(frames, dtype=np.float64)
    out = np.zeros((len(frames), len(BONES), 3))
    for k, b in enumerate(BONES):
        idx, w = groups[b]
        r, _ = weighted_kabsch(np.broadcast_to(rest[idx], frames[:, idx].shape), frames[:, idx],
                               np.broadcast_to(w, frames.shape[:1] + w.shape))
        d = pos[bones[b][1]] - pos[bones[b][0]]
        out[:, k] = r @ (d / np.linalg.norm(d))
    return out


def angles(src_dirs: np.ndarray, src_frame: np.ndarray, tgt_dirs: np.ndarray, tgt_frame: np.ndarray) -> np.ndarray:
    """``(T, 8)`` degrees between source and result bones, each in its character's body frame."""
    a = np.einsum("ij,tbj->tbi", src_frame.T, src_dirs)
    b = np.einsum("ij,tbj->tbi", tgt_frame.T, tgt_dirs)
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=2), -1.0, 1.0)))


@dataclass
class Rig:
    """A glTF character's rig as the limb metric needs it (from :mod:`hmc_usd.gltf`, never from the stage)."""

    name: str
    joint_names: list
    parents: np.ndarray
    bind_positions: np.ndarray  # (J, 3) world
    bind_world: np.ndarray  # (J, 4, 4) world, column vectors
    bones: dict
    frame: np.ndarray  # (3, 3) body frame
    piece_names: list
    piece_points: list  # per piece (n, 3) bind pose, world
    piece_joints: list  # per piece (n, k) joint indices
    piece_weights: list  # per piece (n, k)
    plan: object = None

    def world(self, clip, times) -> np.ndarray:
        """``(T, J, 4, 4)`` joint world matrices at ``times`` (seconds) of glTF clip ``clip``."""
        from .. import gltf as G

        char = self.plan.char
        return G.world_matrices(char, G.local_matrices(char, clip, np.asarray(times, dtype=np.float64)))[
            :, self.plan.joint_nodes]

    def piece_influences(self, i: int) -> tuple:
        """Piece ``i``'s ``(n, k)`` joint indices and weights, a rigid piece's one joint given to every vertex."""
        idx, w = self.piece_joints[i], self.piece_weights[i]
        n = len(self.piece_points[i])
        if idx.shape[0] == 1 and n != 1:
            idx, w = np.repeat(idx, n, axis=0), np.repeat(w, n, axis=0)
        return idx, w

    def vertex_order(self, mesh_leaves: list) -> np.ndarray:
        """Indices into the pieces' vertices (file order) that list the meshes named ``mesh_leaves`` in turn."""
        starts = np.cumsum([0] + [len(p) for p in self.piece_points])
        by = {n: i for i, n in enumerate(self.piece_names)}
        return np.concatenate([np.arange(starts[by[n]], starts[by[n] + 1]) for n in mesh_leaves])

    def weights_in_order(self, mesh_leaves: list, joints) -> dict:
        """``{joint: (V,) weight}`` for ``joints``, vertices in the order of meshes named ``mesh_leaves``."""
        by = {n: i for i, n in enumerate(self.piece_names)}
        out = {j: [] for j in joints}
        for leaf in mesh_leaves:
            idx, w = self.piece_influences(by[leaf])
            for j in joints:
                out[j].append(np.sum(np.where(idx == j, w, 0.0), axis=1))
        return {j: np.concatenate(v) for j, v in out.items()}

    def groups(self, mesh_leaves: list) -> dict:
        """:func:`bone_groups`, vertices in the order of meshes named ``mesh_leaves``."""
        return bone_groups(self.weights_in_order(mesh_leaves, sorted({self.bones[b][0] for b in BONES})), self.bones)

    def directions(self, frames: np.ndarray, mesh_leaves: list) -> np.ndarray:
        """:func:`bone_directions` of ``frames`` (T, V, 3), vertices in the order of meshes named ``mesh_leaves``."""
        return bone_directions(self.points_in_order(mesh_leaves), frames, self.groups(mesh_leaves),
                               self.bind_positions, self.bones)

    def skinned(self, clip, times, mesh_leaves: list) -> np.ndarray:
        """``(T, V, 3)``: the file's own skinning (:func:`hmc_usd.gltf.posed_points`) at ``times`` (s)."""
        from .. import gltf as G

        order = self.vertex_order(mesh_leaves)
        return np.stack([np.concatenate(G.posed_points(self.plan.char, clip, float(t)))[order] for t in times])

    def points_in_order(self, mesh_leaves: list) -> np.ndarray:
        return np.concatenate(self.piece_points)[self.vertex_order(mesh_leaves)]


def load_rig(path, name: str | None = None) -> Rig:
    """The rig of glTF file ``path`` (bones found by :func:`limb_joints`; ValueError if not a humanoid)."""
    from .. import gltf as G
    from ..usd.from_gltf import plan_import

    char = G.read_gltf(path)
    plan = plan_import(char, name=name)
    bind_world = plan.bind.copy()
    bind_world[:, :3, :] *= plan.skel_scale
    bind_pos = bind_world[:, :3, 3]
    bones = limb_joints(plan.joint_paths, plan.joint_parent, bind_pos)
    return Rig(name=plan.name, joint_names=plan.joint_paths, parents=plan.joint_parent, bind_positions=bind_pos,
               bind_world=bind_world,
               bones=bones, frame=body_frame(bind_pos, bones), piece_names=plan.piece_names,
               piece_points=[plan.bind_points(i) for i in range(len(char.pieces))],
               piece_joints=plan.piece_joint, piece_weights=plan.piece_weights, plan=plan)


def clip_of(rig: Rig, clip: str | None) -> tuple:
    """``(glTF clip, its variant name)`` for ``clip`` (its glTF name or the imported variant name), or the first."""
    from ..usd.from_gltf import clip_names

    clips = rig.plan.char.clips
    if not clips:
        raise ValueError(f"{rig.name} has no clip")
    names = clip_names(rig.plan.char)
    for i, c in enumerate(clips):
        if clip is None or clip in (c.name, names[i]):
            return c, names[i]
    raise ValueError(f"{rig.name} has no clip {clip!r}")


def retarget_clip(method: str, rig: Rig, src_usd, target_usd, target_prim: str, clip: str | None = None,
                  frame_count: int = 24, method_options: dict | None = None) -> tuple:
    """Retarget ``rig``'s clip (the character imported at ``src_usd``) onto ``target_prim`` of ``target_usd``.

    At most ``frame_count`` frames, evenly stepped over the clip.  Returns ``(result, glTF clip,
    times in seconds)``; the method sees only the two USD files.
    """
    from ..api import retarget
    from ..gltf import clip_frames
    from .tasks import compose_stage

    clip_obj, variant = clip_of(rig, clip)
    stage = compose_stage([target_usd, src_usd], times_from=src_usd)
    stage.GetPrimAtPath(f"/World/{rig.name}").GetVariantSets().SetSelection("clip", variant)
    frames = clip_frames(clip_obj, rig.plan.fps)
    step = max(1, int(np.ceil(len(frames) / frame_count)))
    stage.SetStartTimeCode(float(frames[0]))
    stage.SetEndTimeCode(float(frames[-1]))
    res = retarget(stage, target=target_prim, source=f"/World/{rig.name}",
                   frames=(float(frames[0]), float(frames[-1]), float(step)), method=method,
                   method_options=method_options)
    return res, clip_obj, np.asarray(res.times, dtype=np.float64) / rig.plan.fps


def score_pair(method: str, src_rig: Rig, src_usd, tgt_rig: Rig, tgt_copy_usd, clip: str | None = None,
               frame_count: int = 24, method_options: dict | None = None) -> dict:
    """Retarget ``src_rig``'s clip onto ``tgt_rig``'s unrigged copy with ``method`` and score its limbs.

    ``src_usd`` is the source imported as UsdSkel (``hmc-usd import``), ``tgt_copy_usd`` the target's
    unrigged copy; the method sees only these.  Returns ``{"mean": deg, "bones": {bone: deg},
    "frames": T, "info": method info}``.
    """
    res, clip_obj, times = retarget_clip(method, src_rig, src_usd, tgt_copy_usd, f"/World/{tgt_rig.name}_Target",
                                         clip, frame_count, method_options)
    src_leaves = list(src_rig.piece_names)
    src_dirs = src_rig.directions(src_rig.skinned(clip_obj, times, src_leaves), src_leaves)
    leaves = [m.prim_path.rsplit("/", 1)[-1] for m in res.target.meshes]
    rest = np.asarray(res.target.rest_vertices, dtype=np.float64)
    own = tgt_rig.points_in_order(leaves)
    if np.abs((rest - rest.mean(0)) - (own - own.mean(0))).max() > 1e-3 * np.ptp(own, axis=0).max():
        raise ValueError(f"{tgt_rig.name}: the target the method read is not the rig's bind pose")
    tgt_dirs = tgt_rig.directions(np.asarray(res.points, dtype=np.float64), leaves)
    a = angles(src_dirs, src_rig.frame, tgt_dirs, tgt_rig.frame)
    info = getattr(res, "info", None) or getattr(getattr(res, "output", None), "info", None) or {}
    return {"mean": float(a.mean()), "bones": {b: float(a[:, k].mean()) for k, b in enumerate(BONES)},
            "frames": int(len(times)), "info": {k: str(v) for k, v in dict(info).items()
                                                if k in ("fallback", "heads", "sourceRest", "targetRest")}}


def limb_records(data, cache, methods: list, frame_count: int = 24, only=None, progress=None) -> list:
    """Score ``methods`` on every validation pair of :data:`SOURCES` (and each source's copy): one record per case.

    ``data`` holds ``real_lib/``; the characters are imported into ``cache``
    (:func:`hmc_usd.eval.real_lib.import_library`).  A case that fails gets ``"error"`` instead of scores.
    """
    import time

    from . import real_lib as R
    from .suite import parse_method_spec

    val = R.split(data, "val", humanoid=True)
    fam = {c.name: c.family for c in val}
    files = R.import_library(data, cache, names={c.name for c in val})
    rigs = {c.name: load_rig(c.file, c.name) for c in val}
    rows = []
    for src, clip in SOURCES:
        if src not in rigs:
            continue
        targets = [c.name for c in val if fam[c.name] != fam[src]] + [src]
        for tgt in targets:
            if only and f"{src}>{tgt}" not in only:
                continue
            for m in methods:
                t0 = time.perf_counter()
                try:
                    name, opts = parse_method_spec(m)
                    r = score_pair(name, rigs[src], files[src][0], rigs[tgt], files[tgt][1], clip=clip,
                                   method_options=opts or None, frame_count=frame_count)
                    row = {"source": src, "clip": clip, "target": tgt, "method": m, "kind": "copy" if tgt == src else "pair",
                           **r, "seconds": time.perf_counter() - t0}
                except Exception as exc:  # one row per case, whatever happens
                    row = {"source": src, "clip": clip, "target": tgt, "method": m, "error": f"{type(exc).__name__}: {exc}"}
                rows.append(row)
                if progress is not None:
                    score = f"{row['mean']:.1f}°" if "mean" in row else f"failed ({row['error']})"
                    progress(f"limbs: {src} → {tgt} [{m}]: {score}")
    return rows


def limb_table(rows: list, methods: list, commit: str, frame_count: int) -> str:
    """The BENCHMARKS section of :func:`limb_records`' rows (markdown)."""
    import datetime

    ok = [r for r in rows if "error" not in r]
    lines = [HEADER, "",
             f"{datetime.date.today().isoformat()}, commit {commit} (`benchmarks/limbs.py`, up to {frame_count} frames a clip, "
             "CPU). Mean angle (degrees) between the limb bones (upper arm, forearm, thigh, shin, left and right) of the "
             "result and of the source, each bone's bind direction turned by the rigid fit of the vertices it moves through "
             "the character's own rig (the target's rig is never shown to the method; `bone_directions`), in each "
             "character's body frame. An exact transfer onto the target's own rig scores 0.7–3.8° on the five pairs of "
             "`benchmarks/limbs_oracle.py` "
             "(9.5° for KayKit_Barbarian → RiggedFigure, whose left upper arm's vertices are shared with the forearm). Every character is of the "
             "**validation split** (`hmc_usd/eval/real_lib.py`: the Cesium pair CesiumMan and RiggedFigure, the KayKit "
             "family, Kenney); pairs are across families. `copy`: the source onto its own unrigged copy. `rest-pose` is "
             "doing nothing (the target stays in its rest pose): a method above it makes the pose worse.", ""]
    head = "| source → target | " + " | ".join(methods) + " |"
    lines += [head, "|---|" + "---:|" * len(methods)]
    keys = sorted({(r["source"], r["target"], r["kind"]) for r in rows}, key=lambda k: (k[2] == "copy", k[0], k[1]))
    for s, t, kind in keys:
        cells = []
        for m in methods:
            r = next((r for r in rows if (r["source"], r["target"], r["method"]) == (s, t, m)), None)
            cells.append("–" if r is None else ("failed" if "error" in r else f"{r['mean']:.1f}"))
        lines.append(f"| {s} → {t}{' (copy)' if kind == 'copy' else ''} | " + " | ".join(cells) + " |")
    for kind in ("pair", "copy"):
        means = []
        for m in methods:
            v = [r["mean"] for r in ok if r["method"] == m and r["kind"] == kind]
            means.append(f"**{np.mean(v):.1f}**" if v else "–")
        lines.append(f"| mean over {'pairs' if kind == 'pair' else 'copies'} | " + " | ".join(means) + " |")
    lines.append("")
    by_bone = {m: np.mean([[r["bones"][b] for b in r["bones"]] for r in ok if r["method"] == m and r["kind"] == "pair"],
                          axis=0) for m in methods if any(r["method"] == m and r["kind"] == "pair" for r in ok)}
    if by_bone:
        bones = list(next(r["bones"] for r in ok))
        lines += ["Per bone, over the pairs:", "", "| method | " + " | ".join(bones) + " |",
                  "|---|" + "---:|" * len(bones)]
        for m, v in by_bone.items():
            lines.append(f"| {m} | " + " | ".join(f"{x:.1f}" for x in v) + " |")
        lines.append("")
    return "\n".join(lines)
