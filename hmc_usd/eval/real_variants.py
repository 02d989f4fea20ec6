"""Variants of a real character with exact ground truth from its own rig: other proportions, another rest.

A validation character's own motion drives a variant of itself, delivered unrigged:

* ``proportion``: the rig with its arms' bones 1.25× and its legs' 0.85× as long (every joint's
  offset from its parent scaled by the bone it ends), the mesh carried by the skin
  (``x' = Σ w (B'_j B_j⁻¹) x``); the ground truth is the same clip on that rig.
* ``rest``: the rig re-posed before binding — upper arms turned 40° down about the body's forward
  axis (a T-pose becomes an A-pose, an A-pose hangs lower), thighs 8° apart — and the mesh carried
  with it; the ground truth is the clip on that rig, which the source's pose fully decides (so the
  target, whatever its rest, must take the source's pose).

In both, ``GT(t) = Σ w (G'_j(t) B'_j⁻¹) x'`` with the character's own weights: exact by construction.
Scored by PMD (×10⁻² of the height) against the ground truth, with the ``copy`` of the character
(its own unrigged copy) beside them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .limbs import Rig, clip_of

ARM_SCALE, LEG_SCALE = 1.25, 0.85
ARM_DOWN_DEG, THIGH_OUT_DEG = 40.0, 8.0


def _lbs(points, joints, weights, mats):
    """``(V, 3)``: Σ_k w_k (mats[j_k] @ p) for ``mats`` ``(J, 4, 4)``."""
    hom = np.c_[points, np.ones(len(points))]
    out = np.zeros((len(points), 3))
    for k in range(joints.shape[1]):
        m = mats[joints[:, k]]
        out += weights[:, k, None] * np.einsum("nij,nj->ni", m[:, :3, :], hom)
    return out


def _per_vertex(rig: Rig):
    """Bind points, ``(V, k)`` joint indices and weights of every piece, in the pieces' order."""
    inf = [rig.piece_influences(i) for i in range(len(rig.piece_points))]
    k = max(j.shape[1] for j, _ in inf)
    js = np.concatenate([np.pad(j, ((0, 0), (0, k - j.shape[1]))) for j, _ in inf])
    ws = np.concatenate([np.pad(w, ((0, 0), (0, k - w.shape[1]))) for _, w in inf])
    return np.concatenate(rig.piece_points), js, ws


def _joint_scales(rig: Rig) -> np.ndarray:
    """Per joint, the factor of its offset from its parent (the bone ending there)."""
    s = np.ones(len(rig.joint_names))
    for b, (j0, j1) in rig.bones.items():
        f = ARM_SCALE if b.startswith(("upper_arm", "forearm")) else LEG_SCALE
        s[j1] = f
    return s


def _rescale(world: np.ndarray, parents: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """World matrices ``(..., J, 4, 4)`` with every joint's local translation scaled (FK anew)."""
    out = world.copy()
    for j in range(world.shape[-3]):
        p = parents[j]
        if p < 0:
            continue
        local = np.linalg.inv(world[..., p, :, :]) @ world[..., j, :, :]
        local[..., :3, 3] *= scales[j]
        out[..., j, :, :] = out[..., p, :, :] @ local
    return out


def _rotation(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.radians(deg)
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def _descendants(parents, j):
    out = {j}
    for i in range(len(parents)):
        if parents[i] in out:
            out.add(i)
    return sorted(out)


def _reposed_bind(rig: Rig) -> np.ndarray:
    """``(J, 4, 4)`` bind matrices with the upper arms turned down and the thighs apart (see module docstring).

    Each limb turns about its root joint, towards the body's down for the arms (never past it) and
    outwards for the thighs, taking every joint below it along.
    """
    b = rig.bind_world.copy()
    left, up = rig.frame[:, 0], rig.frame[:, 1]
    for bone, towards, deg in (("upper_arm_l", -up, ARM_DOWN_DEG), ("upper_arm_r", -up, ARM_DOWN_DEG),
                               ("thigh_l", left, THIGH_OUT_DEG), ("thigh_r", -left, THIGH_OUT_DEG)):
        j0, j1 = rig.bones[bone]
        d = b[j1, :3, 3] - b[j0, :3, 3]
        d /= np.linalg.norm(d)
        axis = np.cross(d, towards)
        if np.linalg.norm(axis) < 1e-6:
            continue
        deg = min(deg, float(np.degrees(np.arccos(np.clip(d @ towards, -1, 1)))))
        r = _rotation(axis, deg)
        pivot = b[j0, :3, 3].copy()
        m = np.eye(4)
        m[:3, :3] = r
        m[:3, 3] = pivot - r @ pivot
        for j in _descendants(rig.parents, j0):
            b[j] = m @ b[j]
    return b


def _variant_bind(rig: Rig, kind: str) -> tuple:
    """``(bind matrices (J, 4, 4) of the variant, per-joint offset scales or None)`` of ``kind``."""
    if kind == "proportion":
        s = _joint_scales(rig)
        return _rescale(rig.bind_world, rig.parents, s), s
    if kind == "rest":
        return _reposed_bind(rig), None
    raise ValueError(f"variant kind must be proportion or rest, got {kind!r}")


def variant(rig: Rig, kind: str, clip=None, times=None):
    """``(rest (V, 3), gt (T, V, 3) or None)`` of ``kind`` (``proportion`` / ``rest``) for ``rig``.

    ``times`` in seconds of glTF ``clip``; vertices in the rig's piece order.
    """
    x, js, ws = _per_vertex(rig)
    b = rig.bind_world
    b2, s = _variant_bind(rig, kind)
    rest = _lbs(x, js, ws, b2 @ np.linalg.inv(b))
    if clip is None:
        return rest, None
    g = rig.world(clip, times)
    if s is not None:
        g = _rescale(g, rig.parents, s)
    gt = np.stack([_lbs(rest, js, ws, g[t] @ np.linalg.inv(b2)) for t in range(len(times))])
    return rest, gt


def variant_rig(rig: Rig, kind: str) -> Rig:
    """``rig`` bound in its ``kind`` variant's rest (:func:`variant`): the same joints, skin and clips, the
    variant's bind matrices and bind points, so that the limb metric reads a result on that variant."""
    import dataclasses

    from .limbs import body_frame

    b2, _ = _variant_bind(rig, kind)
    rest, _ = variant(rig, kind)
    cuts = np.cumsum([len(p) for p in rig.piece_points])[:-1]
    pos = b2[:, :3, 3].copy()
    return dataclasses.replace(rig, bind_world=b2, bind_positions=pos, frame=body_frame(pos, rig.bones),
                               piece_points=np.split(rest, cuts))


def write_target(rig: Rig, points: np.ndarray, path, fps: float = 30.0) -> str:
    """The variant's meshes, unrigged, as ``/World/<Name>_Target`` in a new layer at ``path``; returns the prim."""
    from pxr import Gf, Usd, UsdGeom, Vt

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(fps)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/World").GetPrim())
    prim = f"/World/{rig.name}_Target"
    UsdGeom.Xform.Define(stage, prim)
    start = 0
    for name, piece, faces in zip(rig.piece_names, rig.piece_points, [p.faces for p in rig.plan.char.pieces]):
        n = len(piece)
        pts = points[start:start + n]
        start += n
        mesh = UsdGeom.Mesh.Define(stage, f"{prim}/{name}")
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(pts, dtype=np.float32)))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, dtype=np.int32)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.astype(np.int32).ravel()))
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*pts.min(0).tolist()), Gf.Vec3f(*pts.max(0).tolist())]))
    stage.GetRootLayer().Save()
    return prim


def score_variant(method: str, rig: Rig, src_usd, kind: str, work, clip: str | None = None, frame_count: int = 24,
                  method_options: dict | None = None) -> dict:
    """Retarget ``rig``'s clip (imported at ``src_usd``) onto its ``kind`` variant (or ``copy``); PMD ×10⁻²."""
    from ..gltf import clip_frames
    from .limbs import retarget_clip
    from .metrics import mesh_height, pmd

    clip_obj, _ = clip_of(rig, clip)
    frames = clip_frames(clip_obj, rig.plan.fps)
    step = max(1, int(np.ceil(len(frames) / frame_count)))
    times = np.arange(frames[0], frames[-1] + 1, step) / rig.plan.fps  # the frames retarget_clip reads
    if kind == "copy":
        rest, gt = np.concatenate(rig.piece_points), rig.skinned(clip_obj, times, rig.piece_names)
    else:
        rest, gt = variant(rig, kind, clip_obj, times)
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    tgt_file = work / f"{rig.name}_{kind}.usda"
    tgt_file.unlink(missing_ok=True)
    prim = write_target(rig, rest, tgt_file, rig.plan.fps)
    res, _, got = retarget_clip(method, rig, src_usd, tgt_file, prim, clip, frame_count, method_options)
    if len(got) != len(times):
        raise ValueError(f"{rig.name}: {len(got)} frames retargeted, {len(times)} expected")
    order = rig.vertex_order([m.prim_path.rsplit("/", 1)[-1] for m in res.target.meshes])
    pred = np.asarray(res.points, dtype=np.float64)
    return {"pmd": 100.0 * pmd(pred, gt[:, order], height=mesh_height(rest)), "frames": int(len(times))}


#: The variant kinds scored, in table order.
KINDS = ("proportion", "rest", "copy")
#: Clip per character where its first is not a walk.
CLIPS = {"KayKit_Barbarian": "Walking_B", "KayKit_Mage": "Walking_A", "KayKit_Rogue": "Walking_A",
         "KayKit_Rogue_Hooded": "Walking_A"}
HEADER = "## Real-character variant sets"


def variant_records(data, cache, methods: list, frame_count: int = 24, names=None, progress=None) -> list:
    """Score ``methods`` on every kind of :data:`KINDS` for each validation humanoid with a clip.

    ``data`` holds ``real_lib/``; the characters are imported into ``cache``
    (:func:`hmc_usd.eval.real_lib.import_library`); ``names`` limits the characters.  One record per
    (character, kind, method); a case that fails gets ``"error"`` instead of ``"pmd"``.
    """
    import tempfile
    import time

    from . import limbs as L
    from . import real_lib as R
    from .suite import parse_method_spec

    val = [c for c in R.split(data, "val", humanoid=True) if names is None or c.name in names]
    files = R.import_library(data, cache, names={c.name for c in val})
    rows = []
    work = Path(tempfile.mkdtemp(prefix="hmc_variants_"))
    for c in val:
        rig = L.load_rig(c.file, c.name)
        if not rig.plan.char.clips:
            continue
        for kind in KINDS:
            for m in methods:
                name, opts = parse_method_spec(m)
                t0 = time.perf_counter()
                try:
                    r = score_variant(name, rig, files[c.name][0], kind, work, clip=CLIPS.get(c.name),
                                      frame_count=frame_count, method_options=opts or None)
                    row = {"character": c.name, "kind": kind, "method": m, **r, "seconds": time.perf_counter() - t0}
                except Exception as exc:  # a row per case, whatever happens
                    row = {"character": c.name, "kind": kind, "method": m, "error": f"{type(exc).__name__}: {exc}"}
                rows.append(row)
                if progress is not None:
                    score = f"{row['pmd']:.2f}" if "pmd" in row else f"failed ({row['error']})"
                    progress(f"real variants: {c.name} {kind} [{m}]: {score}")
    return rows


def gmean_ratio(rows: list, kind: str, a: str, b: str) -> tuple:
    """``(geometric mean of per-character PMD ratios a : b on kind, number of characters)``."""
    by = {(r["character"], r["method"]): r["pmd"] for r in rows if r["kind"] == kind and "pmd" in r}
    ratios = [by[(c, a)] / by[(c, b)] for (c, m) in by if m == a and (c, b) in by and by[(c, b)] > 0]
    return (float(np.exp(np.mean(np.log(np.maximum(ratios, 1e-6))))) if ratios else float("nan"), len(ratios))


def variant_table(rows: list, methods: list, commit: str, frame_count: int, date: str = "", notes=()) -> str:
    """The BENCHMARKS.md section (:data:`HEADER`): PMD per character and kind, the first two methods' ratios,
    then ``notes`` (paragraphs kept with the record, so that a section rebuilt from it is the same)."""
    lines = [HEADER, "",
             f"{date}, commit {commit} (`benchmarks/real_variants.py`, up to {frame_count} "
             "frames a clip, CPU). PMD ×10⁻² of the height. Each **validation** humanoid with a clip "
             "(`hmc_usd/eval/real_lib.py`) drives a variant of itself, delivered unrigged, with exact ground truth "
             "from its own rig (`hmc_usd/eval/real_variants.py`): `proportion` (arm bones 1.25×, leg bones 0.85×), "
             "`rest` (re-posed before binding: upper arms 40° down, thighs 8° apart), `copy` (its own unrigged copy).",
             ""]
    chars = sorted({r["character"] for r in rows})
    lines += ["| character | " + " | ".join(f"{k} {m}" for k in KINDS for m in methods) + " |",
              "|---|" + "---:|" * (len(KINDS) * len(methods))]
    for c in chars:
        cells = []
        for k in KINDS:
            for m in methods:
                r = next((r for r in rows if (r["character"], r["kind"], r["method"]) == (c, k, m)), None)
                cells.append("–" if r is None else ("failed" if "error" in r else f"{r['pmd']:.2f}"))
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    lines.append("")
    if len(methods) >= 2:
        a, b = methods[0], methods[1]
        parts = [f"{k} {g:.2f}× ({n} cases)" for k in KINDS for g, n in [gmean_ratio(rows, k, a, b)]]
        lines += [f"{a} against {b}, geometric mean of per-case PMD ratios: " + "; ".join(parts) + ".", ""]
    for note in notes:
        lines += [note, ""]
    return "\n".join(lines)

