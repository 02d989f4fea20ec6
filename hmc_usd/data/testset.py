"""Export the test split as USD case sets for ``hmc-usd eval`` (manifest format of :mod:`hmc_usd.eval.cases`).

Two sets, each a directory with ``cases.json``:

* ``human``: test-split human → test-split human;
* ``stylized``: test-split character (human or stylized) → test-split stylized character.

Per case (``<name>.usda``, Y-up, metres, 30 fps, time codes 1 … T):

* ``/World/Source``: SkelRoot with the source's working mesh (top-4 skin
  influences), Skeleton and SkelAnimation of a test clip (T frames);
* ``/World/Target``: the target's rest mesh, unrigged (Xform + Mesh ``Body``,
  translated +1.5 m in x so the two do not overlap);
* ``/World/Source_Target``: unrigged copy of the source's rest mesh (for rec./cyc.);
* ``gt/<name>.gt.usdc``: ``/World/Target_GT/Body`` with the same translate and
  time-sampled ``points``: the target posed by the same pose (world-rotation
  changes relative to the bind pose, root displacement scaled by the hip
  height, :mod:`hmc_usd.data.poses`) with its own dense skin weights.

Cases per stage: ``ret`` (Source → Target), ``rec`` (Source → Source_Target)
and ``cyc`` (Source → Target → Source_Target).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from . import splits as _splits
from .characters import DEFAULT_TARGET_VERTICES, character_dir, load_character

TARGET_OFFSET = (1.5, 0.0, 0.0)
FPS = 30.0


def default_testset_dir() -> Path:
    return Path(__file__).resolve().parents[2] / ".cache" / "testsets"


def _pick_cases(set_name: str, n_cases: int, rng: np.random.Generator, available: set) -> list:
    humans = [n for n in _splits.characters("test", "human") if n in available]
    styl = [n for n in _splits.characters("test", "stylized") if n in available]
    out = []
    for _ in range(n_cases):
        if set_name == "human":
            s, t = rng.choice(humans, 2, replace=False)
        else:
            t = rng.choice(styl)
            pool = [n for n in humans + styl if n != t]
            s = rng.choice(pool)
        out.append((str(s), str(t)))
    return out


def _world(ch, delta, root) -> np.ndarray:
    from .poses import forward_world, hip_height

    hips = ch.joint_names.index("Hips")
    return forward_world(delta, root, ch.bind_world, ch.parents, hips, hip_height(ch.bind_world, ch.joint_names))


def write_case(directory: Path, name: str, source, target, delta, root) -> dict:
    """Write one case stage + GT layer; returns ``{"stage", "gt"}`` relative paths."""
    from pxr import Usd, UsdGeom, Vt

    from hmc_usd.geometry.skinning import lbs
    from hmc_usd.usd.export_skel import (
        export_skinned_character,
        export_static_mesh,
        local_from_world,
        set_stage_metadata,
    )

    from .anny_chars import joint_paths

    t_count = len(delta)
    times = np.arange(1, t_count + 1, dtype=np.float64)
    stage_rel, gt_rel = f"{name}.usda", f"gt/{name}.gt.usdc"
    stage_path, gt_path = directory / stage_rel, directory / gt_rel
    gt_path.parent.mkdir(parents=True, exist_ok=True)
    for p in (stage_path, gt_path):
        if p.exists():
            p.unlink()

    src_world = _world(source, delta, root)
    rest_local = local_from_world(source.parents, source.bind_world[None])[0]
    stage = Usd.Stage.CreateNew(str(stage_path))
    UsdGeom.Xform.Define(stage, "/World")
    set_stage_metadata(stage, FPS, times[0], times[-1], "/World")
    export_skinned_character(
        stage, "/World/Source", source.vertices.astype(np.float64), source.faces, source.weights.astype(np.float64),
        joint_paths(source.joint_names, source.parents), source.bind_world, rest_local,
        local_from_world(source.parents, src_world), times, k=4,
    )
    export_static_mesh(stage, "/World/Target", target.vertices.astype(np.float64), target.faces,
                       translate=TARGET_OFFSET)
    export_static_mesh(stage, "/World/Source_Target", source.vertices.astype(np.float64), source.faces)
    stage.GetRootLayer().Save()

    tgt_world = _world(target, delta, root)
    gt = lbs(target.vertices.astype(np.float64), target.weights.astype(np.float64),
             tgt_world @ np.linalg.inv(target.bind_world)[None])
    gstage = Usd.Stage.CreateNew(str(gt_path))
    UsdGeom.Xform.Define(gstage, "/World")
    set_stage_metadata(gstage, FPS, times[0], times[-1], "/World")
    mesh = export_static_mesh(gstage, "/World/Target_GT", target.vertices.astype(np.float64), target.faces,
                              translate=TARGET_OFFSET)
    attr = mesh.GetPointsAttr()
    extent = mesh.GetExtentAttr()
    for t, code in enumerate(times):
        pts = Vt.Vec3fArray.FromNumpy(gt[t].astype(np.float32))
        attr.Set(pts, float(code))
        extent.Set(UsdGeom.PointBased.ComputeExtent(pts), float(code))
    gstage.GetRootLayer().Save()
    return {"stage": stage_rel, "gt": gt_rel, "times": times}


def export_testsets(output, n_cases: int = 12, n_frames: int = 40, seed: int = 0, cache_dir=None,
                    target_vertices: int = DEFAULT_TARGET_VERTICES, sets=("human", "stylized")) -> list:
    """Write the ``human`` and ``stylized`` case sets under ``output``; returns their directories."""
    from .poses import load_pose_bank

    output = Path(output)
    cdir = character_dir(cache_dir, target_vertices)
    available = {p.stem for p in cdir.glob("*.npz")}
    bank = load_pose_bank(Path(cache_dir) / "poses" / "v1_30fps.npz" if cache_dir else None, build=False)
    test_clips = _splits.clips("test", bank.clips)
    if not test_clips:
        raise ValueError("the pose bank has no test clips")
    out_dirs = []
    for set_name in sets:
        rng = np.random.default_rng([int(seed), 0 if set_name == "human" else 1])
        d = output / set_name
        d.mkdir(parents=True, exist_ok=True)
        cases = []
        for i, (s, t) in enumerate(_pick_cases(set_name, n_cases, rng, available)):
            clip = test_clips[i % len(test_clips)]
            rows = bank.clip_frames(clip)
            start = int(rng.integers(max(1, len(rows) - n_frames + 1)))
            rows = rows[start: start + n_frames]
            src, tgt = load_character(cdir / f"{s}.npz"), load_character(cdir / f"{t}.npz")
            base = f"{s}__{clip.split('/')[1]}__{t}"
            w = write_case(d, base, src, tgt, bank.delta[rows].astype(np.float64), bank.root[rows].astype(np.float64))
            frames = f"1:{len(rows)}"
            label = f"{s}[{clip}]"
            cases += [
                {"name": f"{label}→{t}", "task": "ret", "stage": w["stage"], "source": "/World/Source",
                 "target": "/World/Target", "ground_truth": {"layer": w["gt"], "prim": "/World/Target_GT"},
                 "frames": frames},
                {"name": label, "task": "rec", "stage": w["stage"], "source": "/World/Source",
                 "target": "/World/Source_Target", "frames": frames},
                {"name": f"{label}→{t}→{s}", "task": "cyc", "stage": w["stage"], "source": "/World/Source",
                 "via": "/World/Target", "target": "/World/Source_Target", "frames": frames},
            ]
        manifest = {
            "format": "hmc-usd-eval-cases",
            "version": 1,
            "set": set_name,
            "description": (f"hmc-usd data export-testset (splits v{_splits.VERSION}, seed {seed}): test-split "
                            f"characters at {target_vertices} working vertices, test clips, {n_frames} frames at 30 fps; "
                            "GT = target posed by world-rotation transfer with its own skin weights."),
            "cases": cases,
        }
        (d / "cases.json").write_text(json.dumps(manifest, indent=2, ensure_ascii=False) + "\n")
        out_dirs.append(d)
    return out_dirs
