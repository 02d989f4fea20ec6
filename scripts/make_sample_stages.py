#!/usr/bin/env python
"""Generate the committed ``sample_stages/`` from project-made characters.

Characters are Anny bodies (``anny`` package, MakeHuman data CC0); the motion
is CMU clip 12_03 (a walk, classic 31-joint CMU skeleton) retargeted onto the
Anny ``cmu_mb`` rig by :mod:`hmc_usd.data.retarget_motion`.  Nothing from
``../shared`` is written into the repo except that derived animation (CMU terms
permit redistributing derived motion).

Usage (needs the ``train`` extra; the first run builds the Anny model, ~2 min)::

    python scripts/make_sample_stages.py [--bvh ../shared/data/motions/cmu_classic/12_03.bvh] [--out sample_stages]

Layout written::

    sample_stages/
      walk_to_tall.usda    root: /World, sublayers walker + targets
      walk_self.usda       root: /World, sublayers walker + walker_target
      assets/walker.usdc   /World/Walker: SkelRoot, Skeleton, SkelAnimation, Mesh
      assets/targets.usdc  /World/Tall, /World/Stocky, /World/Child (unrigged, decimated)
      assets/walker_target.usdc  /World/Walker_Target (unrigged copy of the walker's mesh)
      preview.png          a few frames of the walk and the targets
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pxr import Sdf, Usd, UsdGeom  # noqa: E402

from hmc_usd.data.anny_chars import PHENOTYPES, joint_paths, make_bodies, skin  # noqa: E402
from hmc_usd.data.bvh import read_bvh  # noqa: E402
from hmc_usd.data.retarget_motion import bone_direction_error, motion_quality, retarget_clip  # noqa: E402
from hmc_usd.usd.export_skel import export_skinned_character, export_static_mesh, set_stage_metadata  # noqa: E402

FPS = 30.0
FRAMES = 120
START = 1  # first time code
TARGETS = {  # prim name → (phenotype, x offset in metres)
    "Tall": ("tall_thin", 1.7),
    "Stocky": ("stocky", 3.3),
    "Child": ("child", 4.6),
}
TARGET_VERTEX_FRACTION = 0.5  # targets decimated: a topology the source does not share


def _decimate(vertices, faces, fraction):
    import fast_simplification

    v, f = fast_simplification.simplify(vertices.astype(np.float32), faces.astype(np.int64), target_reduction=1 - fraction)
    return np.asarray(v, np.float64), np.asarray(f, np.int64)


def _new_layer_stage(path: Path, start: float, end: float) -> Usd.Stage:
    if path.exists():
        path.unlink()
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.Xform.Define(stage, "/World")
    set_stage_metadata(stage, FPS, start, end, "/World")
    return stage


def _root_stage(path: Path, sublayers: list, start: float, end: float, doc: str, info: dict) -> None:
    if path.exists():
        path.unlink()
    layer = Sdf.Layer.CreateNew(str(path))
    layer.subLayerPaths = sublayers
    layer.documentation = doc
    layer.customLayerData = info
    stage = Usd.Stage.Open(layer)
    UsdGeom.Xform.Define(stage, "/World")
    set_stage_metadata(stage, FPS, start, end, "/World")
    layer.Save()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bvh", default=str(REPO.parent / "shared" / "data" / "motions" / "cmu_classic" / "12_03.bvh"))
    ap.add_argument("--out", default=str(REPO / "sample_stages"))
    ap.add_argument("--no-preview", action="store_true")
    args = ap.parse_args(argv)
    out = Path(args.out)
    (out / "assets").mkdir(parents=True, exist_ok=True)

    names = ["average_man"] + [p for p, _ in TARGETS.values()]
    walker, *targets = make_bodies([PHENOTYPES[n] for n in names])
    clip = read_bvh(args.bvh)
    # Frame 0 of CMU clips is a T-pose calibration frame: start one frame later.
    motion = retarget_clip(clip, walker, fps=FPS, start=clip.frame_time, duration=FRAMES / FPS)
    quality = motion_quality(walker, motion)
    direction_err = max(bone_direction_error(clip, walker, motion).values())
    times = motion.times + START
    start, end = float(times[0]), float(times[-1])
    clip_name = Path(args.bvh).stem
    info = {
        "generator": "scripts/make_sample_stages.py",
        "motion": f"CMU Graphics Lab Motion Capture Database, clip {clip_name} (retargeted to Anny cmu_mb)",
        "characters": "Anny (anny 0.6.2; MakeHuman data CC0)",
    }

    # The rigged, animated source.
    stage = _new_layer_stage(out / "assets" / "walker.usdc", start, end)
    export_skinned_character(
        stage, "/World/Walker", walker.rest_vertices, walker.faces, walker.weights,
        joint_paths(walker.joint_names, walker.parents),
        walker.bind_world, walker.rest_local(), motion.local, times, k=4,
    )  # fmt: skip
    stage.GetPrimAtPath("/World/Walker").SetCustomDataByKey(
        "hmc:phenotype", json.dumps(walker.meta["phenotype"])
    )
    stage.GetRootLayer().customLayerData = info
    stage.Save()

    # Unrigged targets of other proportions, side by side, bind pose.
    stage = _new_layer_stage(out / "assets" / "targets.usdc", start, end)
    target_sizes = {}
    for (prim, (phen, x)), body in zip(TARGETS.items(), targets):
        v, f = _decimate(body.rest_vertices, body.faces, TARGET_VERTEX_FRACTION)
        mesh = export_static_mesh(stage, f"/World/{prim}", v, f, translate=(x, 0.0, 0.0))
        stage.GetPrimAtPath(f"/World/{prim}").SetCustomDataByKey("hmc:phenotype", json.dumps(body.meta["phenotype"]))
        target_sizes[prim] = (len(v), len(f), body.height())
        assert mesh
    stage.GetRootLayer().customLayerData = info
    stage.Save()

    # Self-check target: the walker's own mesh, same vertex order, unrigged, at the same place.
    stage = _new_layer_stage(out / "assets" / "walker_target.usdc", start, end)
    export_static_mesh(stage, "/World/Walker_Target", walker.rest_vertices, walker.faces)
    stage.GetRootLayer().customLayerData = info
    stage.Save()

    _root_stage(
        out / "walk_to_tall.usda", ["assets/targets.usdc", "assets/walker.usdc"], start, end,
        "Anny walker (CMU 12_03 walk) and three unrigged Anny targets: /World/Tall, /World/Stocky, /World/Child",
        info,
    )  # fmt: skip
    _root_stage(
        out / "walk_self.usda", ["assets/walker_target.usdc", "assets/walker.usdc"], start, end,
        "Self-retargeting check: /World/Walker_Target is the walker's unrigged mesh (same vertex order, same place); "
        "its ground truth is the walker's skinned points",
        info,
    )  # fmt: skip

    print(f"walker: {len(walker.rest_vertices)} vertices, {len(walker.faces)} triangles, height {walker.height():.2f} m")
    for prim, (nv, nf, h) in target_sizes.items():
        print(f"{prim}: {nv} vertices, {nf} triangles, height {h:.2f} m")
    print(f"motion: {clip_name}, {len(times)} frames at {FPS:g} fps, root scale {motion.scale:.4f} m/unit")
    print("quality:", json.dumps(quality), f"max bone direction error {direction_err:.2e} deg")
    total = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    print(f"sample_stages size: {total / 1e6:.2f} MB")
    if not args.no_preview:
        _preview(walker, motion, targets, out / "preview.png")
    return 0


def _preview(walker, motion, targets, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    verts = skin(walker, motion.world)
    frames = np.linspace(0, len(verts) - 1, 5).astype(int)
    fig, axes = plt.subplots(1, len(frames) + 1, figsize=(3 * (len(frames) + 1), 3.6), dpi=70)
    for ax, t in zip(axes, frames):
        v = verts[t][::4]
        ax.scatter(v[:, 2], v[:, 1], s=0.3, c=v[:, 0], cmap="coolwarm")
        ax.axhline(0, color="k", lw=0.5)
        ax.set_aspect("equal")
        ax.set_title(f"Walker, frame {t + START}", fontsize=9)
        ax.set_xticks([])
    ax = axes[-1]
    for (prim, (_, x)), body in zip(TARGETS.items(), targets):
        v = body.rest_vertices[::4]
        ax.scatter(v[:, 0] + x, v[:, 1], s=0.3)
        ax.text(x, -0.15, prim, ha="center", fontsize=8)
    ax.set_aspect("equal")
    ax.set_title("targets (front)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
