"""A glTF character as a UsdSkel character (``hmc-usd import``), and the check that both pose alike.

Layout written (the one :mod:`hmc_usd.eval.real` reads)::

    /World                      Xform (defaultPrim), upAxis Y, metersPerUnit 1
      /<Name>                   SkelRoot, skel:skeleton → Skeleton; variantSet "clip"
        /Skeleton               Skeleton: joints, bindTransforms, restTransforms
          /<clip>               SkelAnimation per glTF animation (animated joints only)
        /Geom/<piece>           Mesh per triangle primitive, skinned by jointIndices/jointWeights

and, with a target copy, ``/World/<Name>_Target`` holding the same meshes unrigged, in the
bind pose, same names and vertex order.

The skeleton's joints are the skins' joints, every node a clip animates, and their ancestors,
in the file's hierarchy.  ``bindTransforms`` are ``W · IBM⁻¹`` with ``IBM`` the first skin's inverse
bind matrices and ``W`` where that skin's meshes sit (identity, or their node's rest world
matrix where that puts the mesh on its rest pose: :func:`_skin_placement`; a joint no skin
uses: its rest world matrix), and those meshes' ``geomBindTransform`` is ``W``; the skinning
equals glTF's (which ignores the skinned node) either way.  A mesh of another skin or node gets the one common transform that makes its skinning
equal glTF's too, or the import is refused.  A mesh parented to a
bone (a rigid prop) is bound to that joint with weight 1 (constant interpolation) and its
static offset as ``geomBindTransform``.  Each clip is sampled at ``fps`` on integer frames
``f`` (time ``f / fps`` s); joints a clip leaves at rest are not in its SkelAnimation and
take ``restTransforms`` (double precision).

:func:`hmc_usd.usd.gltf_check.check_import` compares UsdSkel's skinning of the written stage with
:func:`hmc_usd.gltf.posed_points` at several frames of every clip; the clips' authoring is
:mod:`hmc_usd.usd.gltf_clips`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import gltf as G
from ..errors import bad_input
from .gltf_clips import author_clip
from .gltf_meshes import author_meshes, gf_matrices

__all__ = ["ImportPlan", "plan_import", "write_import", "character_name", "clip_names", "build_stage",
           "build_target_stage"]

#: Joint names that mark the head and the hips, for saying which way is up.
_HEAD = re.compile(r"head", re.I)
_HIPS = re.compile(r"hip|pelvis|root|torso_joint_1", re.I)


def character_name(path) -> str:
    """A USD prim name from a file name (``KayKit_Barbarian.glb`` → ``KayKit_Barbarian``, ``3d.glb`` → ``_3d``)."""
    return _valid(Path(path).stem) if Path(path).stem else "Character"


@dataclass
class ImportPlan:
    """What :func:`write_import` authors, computed from a :class:`~hmc_usd.gltf.GltfCharacter`.

    ``joint_nodes`` ``(J,)`` node index of each skeleton joint (parents first); ``joint_paths``
    their UsdSkel paths; ``bind`` / ``rest`` ``(J, 4, 4)`` column-vector world bind and local rest
    matrices; ``piece_joint`` per piece the ``(n, k)`` skeleton joint indices (``(1, 1)`` for a
    rigid piece), ``piece_weights`` the weights, ``piece_geom_bind`` ``(4, 4)`` each.
    """

    char: G.GltfCharacter
    name: str
    joint_nodes: np.ndarray
    joint_paths: list
    bind: np.ndarray
    rest: np.ndarray
    piece_names: list
    piece_joint: list
    piece_weights: list
    piece_geom_bind: list
    animated: list  # per clip: skeleton joint indices its SkelAnimation holds
    fps: float
    joint_parent: np.ndarray | None = None  # (J,) parent joint index, -1 for a root
    skel_scale: float = 1.0  # the Skeleton prim's uniform scale (see _skeleton_scale); joint matrices below it

    def bind_points(self, i: int) -> np.ndarray:
        """Piece ``i``'s ``(n, 3)`` bind-pose positions (its ``geomBindTransform`` applied)."""
        p = self.char.pieces[i].points
        m = self.piece_geom_bind[i]
        return (p @ m[:3, :3].T + m[:3, 3]) * self.skel_scale


def _valid(name: str) -> str:
    """A USD identifier: invalid characters become ``_``; a leading digit is kept behind one
    (``1H_Melee`` → ``_1H_Melee``, not ``_H_Melee``, which would meet ``2H_Melee``'s)."""
    from pxr import Tf

    name = str(name)
    if name[:1].isdigit():
        name = "_" + name
    return Tf.MakeValidIdentifier(name) or "_"


def _unique(names: list) -> list:
    seen, out = {}, []
    for n in names:
        k = seen.get(n, 0)
        seen[n] = k + 1
        out.append(n if k == 0 else f"{n}_{k}")
    return out


def clip_names(char: G.GltfCharacter) -> list:
    """The USD names of ``char``'s clips, in file order: their SkelAnimation prims and ``clip`` variants."""
    return _unique([_valid(c.name) for c in char.clips])


def _moves(char: G.GltfCharacter, clip: G.Clip) -> set:
    """Nodes whose animated channels leave their rest value at some key (constant re-statements of rest do not count)."""
    out = set()
    for ch in clip.channels:
        n = char.nodes[ch.node]
        if n.matrix is not None:
            continue
        rest = {"translation": n.translation, "rotation": n.rotation, "scale": n.scale}[ch.path]
        vals = ch.values[:, 1] if ch.interpolation == "CUBICSPLINE" else ch.values
        if ch.path == "rotation":
            dev = 1.0 - np.abs(vals @ rest)
            if np.max(dev) > 1e-9:
                out.add(ch.node)
        elif np.max(np.abs(vals - rest[None, :])) > 1e-7:
            out.add(ch.node)
    return out


def _skin_placement(char: G.GltfCharacter, k: int, rest_world: np.ndarray, rest: list) -> np.ndarray:
    """Where skin ``k``'s meshes sit in the bind pose: identity or their node's rest world matrix.

    glTF's skinning ignores a skinned mesh node's transform, yet for some files (CesiumMan,
    RiggedFigure: Z-up meshes under a Y-up node) it is where the artist placed the mesh, and for
    others (the Blender-converted FBX files) it is not.  The one whose bind-pose mesh lies nearer
    the rest pose's skinned mesh (``rest``: :func:`hmc_usd.gltf.posed_points`) is taken.
    """
    pieces = [i for i, p in enumerate(char.pieces) if p.skin == k]
    if not pieces:
        return np.eye(4)
    node_w = rest_world[char.pieces[pieces[0]].node]

    def err(m):
        return max(float(np.abs(char.pieces[i].points @ m[:3, :3].T + m[:3, 3] - rest[i]).max(initial=0.0))
                   for i in pieces)

    return node_w if err(node_w) < err(np.eye(4)) else np.eye(4)


def plan_import(char: G.GltfCharacter, fps: float = 30.0, name: str | None = None) -> ImportPlan:
    """Decide the skeleton, bindings and clips of ``char``; raises ``ValueError`` on a rig USD cannot hold."""
    n = char.node_count
    need = np.zeros(n, dtype=bool)
    for s in char.skins:
        need[s.joints] = True
    moves = [_moves(char, c) for c in char.clips]
    for m in moves:
        need[list(m)] = True
    for i in np.flatnonzero(need):  # ancestors
        p = char.nodes[i].parent
        while p >= 0 and not need[p]:
            need[p] = True
            p = char.nodes[p].parent
    children = [[] for _ in range(n)]
    for i, nd in enumerate(char.nodes):
        if nd.parent >= 0:
            children[nd.parent].append(i)
    order, paths = [], []

    def walk(i, here):
        order.append(i)
        paths.append(here)
        names = _unique([_valid(char.nodes[c].name) for c in children[i]])
        for c, nm in zip(children[i], names):
            if need[c]:
                walk(c, f"{here}/{nm}")

    roots = [r for r in char.roots] + [i for i in range(n) if char.nodes[i].parent < 0 and i not in char.roots]
    root_names = _unique([_valid(char.nodes[r].name) for r in roots])
    for r, nm in zip(roots, root_names):
        if need[r]:
            walk(r, nm)
    if not order:
        raise ValueError("no skin and no animation: nothing to rig")
    joint_of = {node: j for j, node in enumerate(order)}
    rest_local = G.local_matrices(char)
    rest_world = G.world_matrices(char, rest_local)
    bind = rest_world[order].copy()
    bound = np.zeros(len(order), dtype=bool)
    rest_posed = G.posed_points(char) if char.skins else []
    for k, s in enumerate(char.skins):
        w0 = _skin_placement(char, k, rest_world, rest_posed)
        for node, ibm in zip(s.joints, s.inverse_bind):
            j = joint_of[int(node)]
            if not bound[j]:
                bind[j] = w0 @ np.linalg.inv(ibm)
                bound[j] = True

    rest_joint = rest_local[order].copy()
    jparent = np.array([joint_of.get(char.nodes[i].parent, -1) for i in order], dtype=np.int64)
    skel_scale = _skeleton_scale(char, order, jparent)
    if skel_scale != 1.0:  # everything in the Skeleton's space, which the prim's scale puts in the world
        bind[:, :3, :] /= skel_scale
        rest_joint[jparent < 0, :3, :] /= skel_scale

    piece_names = _unique([_valid(p.name) for p in char.pieces])
    pj, pw, pg = [], [], []
    for p in char.pieces:
        if p.skin is not None:
            skin = char.skins[p.skin]
            used = np.unique(p.joints[p.weights > 0]) if np.any(p.weights > 0) else np.array([0])
            # the common transform M with IBM_skin = IBM_bind · M over the joints this piece uses
            ms = [bind[joint_of[int(skin.joints[u])]] @ skin.inverse_bind[u] for u in used]
            m = ms[0]
            scale = max(1.0, float(np.abs(m).max()))
            if any(np.abs(x - m).max() > 1e-6 * scale for x in ms[1:]):
                raise ValueError(f"mesh {p.name}: its skin's inverse bind matrices disagree with another skin's "
                                 "by more than one common transform (one USD Skeleton cannot bind both)")
            pj.append(np.array([[joint_of[int(skin.joints[k])] for k in row] for row in p.joints], dtype=np.int64)
                      if len(p.joints) else np.zeros((0, p.joints.shape[1]), np.int64))
            pw.append(p.weights.copy())
            pg.append(m if np.abs(m - np.eye(4)).max() > 1e-12 else np.eye(4))
            continue
        # a rigid piece: bound to its nearest joint ancestor-or-self, the static chain below as geomBind
        node, chain = p.node, np.eye(4)
        while node >= 0 and node not in joint_of:
            chain = rest_local[node] @ chain
            node = char.nodes[node].parent
        if node < 0:  # under no joint at all (static): follows the first joint from its rest placement
            j = 0
            geom = bind[0] @ np.linalg.inv(rest_world[order[0]]) @ chain
        else:  # world(t) = world_J(t) · chain, and UsdSkel gives world_J(t) · bind_J⁻¹ · geomBind
            j = joint_of[node]
            geom = bind[j] @ chain
        pj.append(np.array([[j]], dtype=np.int64))
        pw.append(np.array([[1.0]]))
        pg.append(geom)
    animated = []
    for c, m in zip(char.clips, moves):
        moving = np.zeros(len(order), dtype=bool)
        moving[[joint_of[i] for i in m]] = True
        # a scale that half precision (SkelAnimation's scales) cannot hold moves every joint below it:
        # their translations are re-solved against the rounded scale (_author_clip)
        lossy = np.zeros(len(order), dtype=bool)
        times = G.clip_frames(c, fps) / fps
        for ch in c.channels:
            if ch.path == "scale" and ch.node in joint_of:
                v = G.sample_channel(ch, times)  # the values written, keys and in-betweens alike
                lossy[joint_of[ch.node]] |= bool(np.any(v.astype(np.float16).astype(np.float64) != v))
        for j in range(len(order)):
            if not moving[j] and char.nodes[order[j]].matrix is None and _below_lossy(j, jparent, lossy, moving):
                moving[j] = True
        animated.append([int(j) for j in np.flatnonzero(moving)])
    return ImportPlan(char=char, name=name or character_name(char.path), joint_nodes=np.asarray(order),
                      joint_paths=paths, bind=bind, rest=rest_joint, piece_names=piece_names,
                      piece_joint=pj, piece_weights=pw, piece_geom_bind=pg, animated=animated, fps=float(fps),
                      joint_parent=jparent, skel_scale=skel_scale)


def _skeleton_scale(char: G.GltfCharacter, order: list, jparent: np.ndarray) -> float:
    """A uniform scale to hold on the Skeleton prim instead of the root joint.

    SkelAnimation keeps scales as half floats: a root joint scaled 0.6918 (Blender's armature
    object, Quaternius) would carry a 1e-4 error into every bone below it.  When every root
    joint's rest scale is the same uniform value that half floats cannot hold, it moves to the
    Skeleton prim (double precision) and the joints keep ``scale / s``, exactly 1 at rest.
    """
    roots = [order[j] for j in np.flatnonzero(jparent < 0)]
    if not roots or any(char.nodes[r].matrix is not None for r in roots):
        return 1.0
    sc = np.array([char.nodes[r].scale for r in roots])
    s = float(sc[0, 0])
    if not np.allclose(sc, s, rtol=0, atol=1e-12) or s <= 0 or float(np.float16(s)) == s:
        return 1.0
    return s


def _below_lossy(j: int, parent: np.ndarray, lossy: np.ndarray, moving: np.ndarray) -> bool:
    """Whether an ancestor of joint ``j`` both moves and has a scale half precision cannot hold."""
    p = parent[j]
    while p >= 0:
        if lossy[p] and moving[p]:
            return True
        p = parent[p]
    return False


def build_stage(plan: ImportPlan, clip: str | None = None):
    """The character as an in-memory ``Usd.Stage`` (see the module docstring); ``clip`` picks the bound clip."""
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(plan.fps)
    stage.SetFramesPerSecond(plan.fps)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    root_path = f"/World/{plan.name}"
    root = UsdSkel.Root.Define(stage, root_path)
    skel_path = f"{root_path}/Skeleton"
    skel = UsdSkel.Skeleton.Define(stage, skel_path)
    if plan.skel_scale != 1.0:
        skel.AddScaleOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(plan.skel_scale))
    skel.CreateJointsAttr(plan.joint_paths)
    skel.CreateJointNamesAttr([plan.char.nodes[i].name for i in plan.joint_nodes])
    skel.CreateBindTransformsAttr(gf_matrices(plan.bind))
    skel.CreateRestTransformsAttr(gf_matrices(plan.rest))
    UsdSkel.BindingAPI.Apply(root.GetPrim()).CreateSkeletonRel().SetTargets([Sdf.Path(skel_path)])
    UsdSkel.BindingAPI.Apply(skel.GetPrim())
    author_meshes(stage, f"{root_path}/Geom", plan, skinned=True)

    names = clip_names(plan.char)
    clips = {}
    for c, nm in enumerate(names):
        author_clip(stage, f"{skel_path}/{nm}", plan, c)
        frames = G.clip_frames(plan.char.clips[c], plan.fps)
        clips[nm] = {"gltfIndex": c, "gltfName": plan.char.clips[c].name, "prim": f"{skel_path}/{nm}",
                     "startFrame": int(frames[0]), "endFrame": int(frames[-1]),
                     "startSeconds": plan.char.clips[c].start, "endSeconds": plan.char.clips[c].end}
    chosen = None
    if clip is not None and not names:
        raise ValueError(f"--clip {clip}: the file has no clip (it is imported in its bind pose without --clip)")
    if names:
        if clip is None:
            chosen = names[0]
        else:
            hits = [nm for c, nm in enumerate(names) if clip in (nm, plan.char.clips[c].name)]
            if not hits:
                raise ValueError(f"no clip {clip!r} (clips: {', '.join(c.name for c in plan.char.clips)})")
            chosen = hits[0]
        vset = root.GetPrim().GetVariantSets().AddVariantSet("clip")
        for nm in names:
            vset.AddVariant(nm)
            vset.SetVariantSelection(nm)
            with vset.GetVariantEditContext():
                over = stage.OverridePrim(skel_path)
                UsdSkel.BindingAPI(over).CreateAnimationSourceRel().SetTargets([Sdf.Path(clips[nm]["prim"])])
        vset.SetVariantSelection(chosen)
        stage.SetStartTimeCode(clips[chosen]["startFrame"])
        stage.SetEndTimeCode(clips[chosen]["endFrame"])
    root.GetPrim().SetCustomData({"fps": plan.fps, "clips": clips, "clipOrder": Vt.StringArray(names),
                                  "boundClip": chosen or ""})
    skel.GetPrim().SetCustomDataByKey("gltf:jointNodeIndices", Vt.IntArray([int(i) for i in plan.joint_nodes]))
    return stage


def build_target_stage(plan: ImportPlan):
    """The unrigged target copy: ``/World/<Name>_Target`` with the meshes in the bind pose, no skeleton."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(plan.fps)  # the character's, so that a shot of both agrees
    stage.SetFramesPerSecond(plan.fps)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    UsdGeom.Xform.Define(stage, f"/World/{plan.name}_Target")
    author_meshes(stage, f"/World/{plan.name}_Target", plan, skinned=False)
    return stage


def up_direction(plan: ImportPlan) -> tuple[str, str]:
    """``(axis, how)``: which signed world axis points up in the bind pose (``'+Y'`` …) and from what.

    From the hips joint to the head joint when both are named; otherwise the longest extent of
    the bind-pose meshes (its sign unknown: ``'Y'``).
    """
    names = [plan.char.nodes[i].name for i in plan.joint_nodes]
    head = [j for j, n in enumerate(names) if _HEAD.search(n)]
    hips = [j for j, n in enumerate(names) if _HIPS.search(n)]
    if head and hips:
        d = plan.bind[head[0], :3, 3] - plan.bind[hips[0], :3, 3]
        if np.linalg.norm(d) > 0:
            a = int(np.argmax(np.abs(d)))
            return ("+" if d[a] > 0 else "-") + "XYZ"[a], f"{names[hips[0]]} → {names[head[0]]}"
    pts = np.concatenate([plan.bind_points(i) for i in range(len(plan.char.pieces))])
    a = int(np.argmax(np.ptp(pts, axis=0)))
    return "XYZ"[a], "the longest extent"


def write_import(src, out, target=None, fps: float = 30.0, clip: str | None = None, overwrite: bool = False,
                 name: str | None = None) -> dict:
    """Read glTF ``src``, write the UsdSkel character to ``out`` (and the unrigged copy to ``target``).

    Both written atomically (temporaries moved on success; without ``overwrite`` an existing
    output is refused).  Returns a summary dict (name, joints, meshes, vertices, clips, up axis).
    Raises BadInputError naming the file for an unreadable or unsupported glTF.
    """
    from .atomic import AtomicFiles, export_layer
    from .paths import check_output_path

    if not Path(src).is_file():
        raise bad_input("no such file", str(src))
    if not (fps > 0 and np.isfinite(fps)):
        raise bad_input(f"--fps must be a positive number, got {fps}")
    if name is not None and (not name or _valid(name) != name):
        raise bad_input(f"--name {name!r} is not a USD prim name (letters, digits and _, not starting with a "
                        f"digit): try {_valid(name or 'Character')!r}")
    outs = [Path(out)] + ([Path(target)] if target else [])
    for p, what in zip(outs, ("output", "target copy")):
        check_output_path(p, overwrite, what=what)
    if target and Path(target).resolve() == Path(out).resolve():
        raise bad_input("the target copy and the character are the same file", str(target))
    try:
        char = G.read_gltf(src)
        plan = plan_import(char, fps=fps, name=name)
        stage = build_stage(plan, clip)
    except ValueError as exc:
        msg = str(exc)
        raise bad_input(msg.split(": ", 1)[1] if msg.startswith(f"{src}: ") else msg, str(src)) from None
    stages = [stage] + ([build_target_stage(plan)] if target else [])  # held: a layer lives while its stage does
    layers = [s.GetRootLayer() for s in stages]
    for lyr in layers:
        lyr.customLayerData = {"hmcUsdImport:source": Path(src).name, "hmcUsdImport:generator": char.generator}
    with AtomicFiles(outs, overwrite=overwrite) as files:
        for lyr, tmp, dst in zip(layers, files.temps, outs):
            export_layer(lyr, tmp, dst)
        files.commit()
    up, how = up_direction(plan)
    n_rigid = sum(p.skin is None for p in char.pieces)
    zero = sum(int(np.sum(np.sum(w, axis=1) <= 0)) for p, w in zip(char.pieces, plan.piece_weights) if p.skin is not None)
    return {"name": plan.name, "prim": f"/World/{plan.name}", "output": str(out), "target": str(target) if target else None,
            "targetPrim": f"/World/{plan.name}_Target" if target else None,
            "joints": len(plan.joint_paths), "meshes": len(char.pieces), "rigidMeshes": n_rigid,
            "vertices": int(sum(len(p.points) for p in char.pieces)),
            "clips": [{"name": nm, "gltfName": d["gltfName"], "frames": [int(d["startFrame"]), int(d["endFrame"])]}
                      for nm, d in stage.GetPrimAtPath(f"/World/{plan.name}").GetCustomDataByKey("clips").items()],
            "boundClip": stage.GetPrimAtPath(f"/World/{plan.name}").GetCustomDataByKey("boundClip") or None,
            "up": up, "upFrom": how, "zeroWeightVertices": zero}
