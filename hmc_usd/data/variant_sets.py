"""The ``rest-pose``, ``rigid`` and ``remesh`` test sets: characters that look like real ones, exact ground truth.

Written by ``hmc-usd data export-testset --set rest-pose|rigid|remesh -o DIR`` as ``DIR/<set>/``
in the :mod:`hmc_usd.eval.cases` manifest format, like the human / stylized sets
(:mod:`hmc_usd.data.testset`).  Characters: a fixed pool of test-split characters
(:data:`POOL_HUMANS` humans, :data:`POOL_STYLIZED` stylized: the first by seed), test clips,
``frames`` (30) frames per case at 30 fps.

Per case stage ``<name>.usda`` (Y-up, metres, time codes 1 … T):

* ``/World/Source``: SkelRoot, the source delivered in its rest (bind) pose with its top-4
  skin weights, Skeleton + SkelAnimation of the clip;
* ``/World/Target`` (+1.5 m in x): the unrigged ret. target;
* ``/World/Source_Target`` (−1.5 m in x): the unrigged rec. target — another version of the
  *source's* body (another rest pose / a rigid build / another tessellation), never the
  source's own vertices;
* ``gt/<name>.gt.usdc``: ``/World/Target_GT`` and ``/World/Source_Target_GT``, time-sampled
  points of both, each posed by **its own** skinning (for the source's body: the source's
  top-4 weights carried onto it) with the same joint rotations as the source
  (:func:`hmc_usd.data.rest_poses.posed_vertices`; root travel scaled by the hip height);
* ``facts/<name>.npz``: what the arm-bone direction metric needs —
  ``times`` (T,), ``source_joints`` (T, 4, 3) the source's shoulder / elbow heads
  (:data:`~hmc_usd.data.joint_regressor.ARM_JOINTS`), and per final target ``<key>`` ∈
  {``Target``, ``Source_Target``}: ``<key>_index``/``<key>_weight`` (4, K) its joint regressor
  (:func:`~hmc_usd.data.joint_regressor.joint_regressor`, on its rest mesh, in the stage's
  vertex order) and ``<key>_joints`` (T, 4, 3) its true posed heads (stage frame).

Tasks per case: ``ret`` (Source → Target), ``rec`` (Source → Source_Target) and ``cyc``
(Source → Target → Source_Target), each with an explicit ground-truth layer and ``"joints"``
(the facts file) in the manifest.

Sets:

* ``rest-pose``: source and target each delivered in its own rest pose (A, T, arms forward,
  legs apart, knees bent, random mixes), including A-pose source → T-pose target and the
  reverse; the rec. target is the source's body in the target's rest pose.
* ``rigid``: multi-piece rigid targets (:func:`hmc_usd.data.pieces.rigid_pieces`: capped
  pieces with gaps, some or all boxed, swords / shields / armour plates); the rec. target is a
  rigid build of the source's own body.
* ``remesh``: targets re-tessellated (:func:`hmc_usd.data.remesh.remesh`: low-poly ≤ 1.5k,
  glTF facets, hard-edge splits, slide-and-project, dense ≥ 30k); the rec. target is another
  tessellation of the source's surface.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path

import numpy as np

from . import splits as _splits
from .characters import DEFAULT_TARGET_VERTICES, character_dir, load_character

SETS = ("rest-pose", "rigid", "remesh")
POOL_HUMANS = 6
POOL_STYLIZED = 3
FPS = 30.0
TARGET_OFFSET = (1.5, 0.0, 0.0)
REC_OFFSET = (-1.5, 0.0, 0.0)
SET_CODE = {"rest-pose": 11, "rigid": 12, "remesh": 13}

#: rest-pose cases: (source rest, target rest); "random" draws a random mix.
REST_PAIRS = (("A", "T"), ("T", "A"), ("A", "T"), ("T", "A"), ("arms_forward", "A"), ("A", "knees_bent"),
              ("legs_apart", "T_bent"), ("random", "random"))
#: remesh cases: (target recipe, rec. recipe).
REMESH_PAIRS = (("lowpoly", "slide"), ("dense", "lowpoly"), ("lowpoly_facets", "hard_edges"), ("hard_edges", "dense"),
                ("slide", "lowpoly_facets"), ("lowpoly", "hard_edges"), ("dense", "slide"), ("lowpoly_facets", "lowpoly"))
#: rigid cases: (boxes probability, props, plates) of the target; the rec. target is closed pieces with plates.
RIGID_TARGETS = ((0.0, (), ()), (0.3, ("sword",), ("chest",)), (1.0, (), ()), (0.0, ("sword", "shield"), ()),
                 (0.0, (), ("chest", "back", "shoulder_l", "shoulder_r")), (0.3, (), ("thigh_l", "thigh_r")),
                 (1.0, ("sword",), ("chest",)), (0.0, ("shield",), ("shoulder_l", "shoulder_r", "chest")))


def pool(kind: str) -> list:
    """The test-split characters the variant sets draw from (the first ones by seed)."""
    return _splits.characters("test", kind)[: POOL_HUMANS if kind == "human" else POOL_STYLIZED]


def _gt_mesh(stage, path, ch, points, times, translate):
    from pxr import UsdGeom, Vt

    from hmc_usd.usd.export_skel import export_static_mesh

    mesh = export_static_mesh(stage, path, ch.vertices.astype(np.float64), ch.faces, translate=translate)
    attr, extent = mesh.GetPointsAttr(), mesh.GetExtentAttr()
    for t, code in enumerate(times):
        pts = Vt.Vec3fArray.FromNumpy(points[t].astype(np.float32))
        attr.Set(pts, float(code))
        extent.Set(UsdGeom.PointBased.ComputeExtent(pts), float(code))


def write_variant_case(directory: Path, name: str, source, target, rec_target, delta, root) -> dict:
    """Write one case (stage, GT layer, facts; see the module docstring); returns relative paths."""
    from pxr import Usd, UsdGeom

    from hmc_usd.usd.export_skel import (
        export_skinned_character,
        export_static_mesh,
        local_from_world,
        set_stage_metadata,
    )

    from .anny_chars import joint_paths
    from .joint_regressor import ARM_JOINTS, joint_regressor
    from .rest_poses import posed_vertices, posed_world

    t_count = len(delta)
    times = np.arange(1, t_count + 1, dtype=np.float64)
    rel = {"stage": f"{name}.usda", "gt": f"gt/{name}.gt.usdc", "facts": f"facts/{name}.npz"}
    for sub in ("gt", "facts"):
        (directory / sub).mkdir(parents=True, exist_ok=True)

    src_world = posed_world(source, delta, root)
    stage = Usd.Stage.CreateNew(str(directory / rel["stage"]))
    UsdGeom.Xform.Define(stage, "/World")
    set_stage_metadata(stage, FPS, times[0], times[-1], "/World")
    rest_local = local_from_world(source.parents, source.bind_world[None])[0]
    export_skinned_character(
        stage, "/World/Source", source.vertices.astype(np.float64), source.faces, source.weights.astype(np.float64),
        joint_paths(source.joint_names, source.parents), source.bind_world, rest_local,
        local_from_world(source.parents, src_world), times, k=4,
    )
    export_static_mesh(stage, "/World/Target", target.vertices.astype(np.float64), target.faces, translate=TARGET_OFFSET)
    export_static_mesh(stage, "/World/Source_Target", rec_target.vertices.astype(np.float64), rec_target.faces,
                       translate=REC_OFFSET)
    stage.GetRootLayer().Save()

    gstage = Usd.Stage.CreateNew(str(directory / rel["gt"]))
    UsdGeom.Xform.Define(gstage, "/World")
    set_stage_metadata(gstage, FPS, times[0], times[-1], "/World")
    jid = [source.joint_names.index(n) for n in ARM_JOINTS]
    facts = {"times": times, "source_joints": src_world[:, jid][..., :3, 3]}
    for key, ch, off in (("Target", target, TARGET_OFFSET), ("Source_Target", rec_target, REC_OFFSET)):
        off = np.asarray(off, np.float64)
        # points in the Xform's frame: the translate is authored on the GT prim, as on the target
        _gt_mesh(gstage, f"/World/{key}_GT", ch, posed_vertices(ch, delta, root), times, tuple(off))
        idx, w = joint_regressor(ch.vertices, ch.weights, ch.bind_world, ch.parents, ch.joint_names)
        facts[f"{key}_index"], facts[f"{key}_weight"] = idx, w
        facts[f"{key}_joints"] = posed_world(ch, delta, root)[:, jid][..., :3, 3] + off
    gstage.GetRootLayer().Save()
    np.savez_compressed(directory / rel["facts"], **facts)
    return rel


def _load(cdir: Path, name: str):
    path = cdir / f"{name}.npz"
    if not path.is_file():
        from ..errors import BadInputError

        raise BadInputError(f"{path}: character missing from the cache (run `hmc-usd data build --split test`)")
    return load_character(path)


def _top4(ch):
    from .derive import top_k_weights

    return dataclasses.replace(ch, weights=top_k_weights(ch.weights, 4).astype(np.float32))


def _variant_cases(set_name: str, n_cases: int, rng: np.random.Generator, load):
    """Yield (source, target, rec_target, description) per case (characters, a short text)."""
    from . import pieces, remesh, rest_poses

    humans, styl = pool("human"), pool("stylized")
    for i in range(n_cases):
        if set_name == "rest-pose":
            s, t = rng.choice(humans, 2, replace=False)
            ps, pt = REST_PAIRS[i % len(REST_PAIRS)]
            ps = rest_poses.random_rest_pose(rng) if ps == "random" else ps
            pt = rest_poses.random_rest_pose(rng) if pt == "random" else pt
            ls, lt = (p if isinstance(p, str) else "random" for p in (ps, pt))
            src = rest_poses.with_rest_pose(_top4(load(s)), ps, suffix=f"rest_{ls}", hierarchy=False)
            tgt = rest_poses.with_rest_pose(load(t), pt, suffix=f"rest_{lt}", hierarchy=False)
            rec = rest_poses.with_rest_pose(_top4(load(s)), pt, suffix=f"rest_{lt}", hierarchy=False)
            yield src, tgt, rec, f"{ls} → {lt}"
        elif set_name == "rigid":
            s = rng.choice(humans + styl)
            t = rng.choice([n for n in humans + styl if n != s])
            boxes, props, plates = RIGID_TARGETS[i % len(RIGID_TARGETS)]
            src = _top4(load(s))
            tgt = pieces.rigid_pieces(load(t), rng, gap=float(rng.uniform(0.004, 0.012)), boxes=boxes, props=props,
                                      plates=plates, hierarchy=False)
            rec = pieces.rigid_pieces(src, rng, gap=0.006, boxes=0.0, plates=("chest",), suffix="rigid_rec",
                                      hierarchy=False)
            yield src, tgt, rec, f"boxes {boxes}, props {list(props)}, plates {list(plates)}"
        elif set_name == "remesh":
            s = rng.choice(humans + styl)
            t = rng.choice([n for n in humans + styl if n != s])
            rt, rr = REMESH_PAIRS[i % len(REMESH_PAIRS)]
            src = _top4(load(s))
            tgt = remesh.remesh(load(t), rt, rng, hierarchy=False)
            rec = remesh.remesh(src, rr, rng, hierarchy=False)
            yield src, tgt, rec, f"target {rt} ({len(tgt.vertices)} v), rec. {rr} ({len(rec.vertices)} v)"
        else:
            raise ValueError(f"unknown variant set {set_name!r}; known: {', '.join(SETS)}")


@dataclasses.dataclass
class VariantCase:
    """One drawn case of a variant set: its characters and motion (what :func:`write_variant_case` writes).

    ``delta`` (T, J, 3, 3) and ``root`` (T, 3) are the clip's poses on the shared rig
    (:mod:`hmc_usd.data.poses`); ``clip`` the pose bank's clip name; ``what`` a short description.
    """

    index: int
    base: str
    clip: str
    source: object
    target: object
    rec_target: object
    delta: np.ndarray
    root: np.ndarray
    what: str


def variant_cases(set_name: str, n_cases: int = 8, n_frames: int = 30, seed: int = 0, cache_dir=None,
                  target_vertices: int = DEFAULT_TARGET_VERTICES):
    """Yield the cases of a variant set as :func:`export_variant_set` draws them (:class:`VariantCase`),
    in memory: the same seed gives the same characters, clips and frames as the exported set."""
    from .poses import load_pose_bank

    if set_name not in SETS:
        raise ValueError(f"unknown variant set {set_name!r}; known: {', '.join(SETS)}")
    cdir = character_dir(cache_dir, target_vertices)
    bank = load_pose_bank(Path(cache_dir) / "poses" / "v1_30fps.npz" if cache_dir else None, build=False)
    test_clips = _splits.clips("test", bank.clips)
    if not test_clips:
        raise ValueError("the pose bank has no test clips")
    cache: dict = {}

    def load(n):
        if n not in cache:
            cache[n] = _load(cdir, str(n))
        return cache[n]

    rng = np.random.default_rng([int(seed), SET_CODE[set_name]])
    for i, (src, tgt, rec, what) in enumerate(_variant_cases(set_name, n_cases, rng, load)):
        clip = test_clips[i % len(test_clips)]
        rows = bank.clip_frames(clip)
        start = int(rng.integers(max(1, len(rows) - n_frames + 1)))
        rows = rows[start: start + n_frames]
        base = f"{i:02d}_{src.name}__{clip.split('/')[1]}__{tgt.name}".replace("+", "-")
        yield VariantCase(i, base, clip, src, tgt, rec, bank.delta[rows].astype(np.float64),
                          bank.root[rows].astype(np.float64), what)


def export_variant_set(output, set_name: str, n_cases: int = 8, n_frames: int = 30, seed: int = 0, cache_dir=None,
                       target_vertices: int = DEFAULT_TARGET_VERTICES, progress=None) -> Path:
    """Write ``output/<set_name>`` (replacing it when complete); returns the directory."""
    if set_name not in SETS:
        raise ValueError(f"unknown variant set {set_name!r}; known: {', '.join(SETS)}")
    output = Path(output)
    final = output / set_name
    work = output / f".{set_name}.tmp{os.getpid()}"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    cases = []
    try:
        for c in variant_cases(set_name, n_cases, n_frames, seed, cache_dir, target_vertices):
            i, base, clip, src, tgt, rec, what = c.index, c.base, c.clip, c.source, c.target, c.rec_target, c.what
            r = write_variant_case(work, base, src, tgt, rec, c.delta, c.root)
            frames = f"1:{len(c.delta)}"
            label = f"{i:02d} {src.name}[{clip}]"
            common = {"stage": r["stage"], "source": "/World/Source", "frames": frames, "joints": r["facts"],
                      "description": what}
            cases += [
                {"name": f"{label}→{tgt.name}", "task": "ret", "target": "/World/Target",
                 "ground_truth": {"layer": r["gt"], "prim": "/World/Target_GT"}, "joints_target": "Target", **common},
                {"name": f"{label}→{rec.name}", "task": "rec", "target": "/World/Source_Target",
                 "ground_truth": {"layer": r["gt"], "prim": "/World/Source_Target_GT"},
                 "joints_target": "Source_Target", **common},
                {"name": f"{label}→{tgt.name}→{rec.name}", "task": "cyc", "via": "/World/Target",
                 "target": "/World/Source_Target",
                 "ground_truth": {"layer": r["gt"], "prim": "/World/Source_Target_GT"},
                 "joints_target": "Source_Target", **common},
            ]
            if progress:
                progress(f"{set_name} {i + 1}/{n_cases}: {base} ({what})")
        manifest = {
            "format": "hmc-usd-eval-cases",
            "version": 1,
            "set": set_name,
            "description": (f"hmc-usd data export-testset --set {set_name} (splits v{_splits.VERSION}, seed {seed}): "
                            f"test-split characters ({POOL_HUMANS} humans, {POOL_STYLIZED} stylized) at {target_vertices} "
                            f"working vertices, test clips, {n_frames} frames at 30 fps; GT = each final target posed by "
                            "its own skinning with the source's joint rotations (hmc_usd/data/variant_sets.py)."),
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
