"""The limb metric's floor: an exact absolute transfer of the source's pose onto the target's own rig, scored.

For each pair, the source clip's joint rotations are turned into the target rig's by
``hmc_usd.training.real_pairs.absolute_transfer`` (every limb bone pointed where the source's points),
the target is skinned with them through its own rig, and the result is scored as ``hmc-usd eval
--sets limbs`` scores a method (``hmc_usd.eval.limbs``): what a perfect retargeter would score.

    PYTHONPATH=. python benchmarks/limbs_oracle.py [--data ../shared/data]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

PAIRS = (("CesiumMan", "KayKit_Rogue"), ("CesiumMan", "Kenney_human"), ("KayKit_Rogue", "CesiumMan"),
         ("KayKit_Barbarian", "RiggedFigure"), ("RiggedFigure", "KayKit_Mage"))


def _unit(m: np.ndarray) -> np.ndarray:
    """Rotation parts with a uniform scale divided out."""
    return m / np.cbrt(np.linalg.det(m))[..., None, None]


def oracle(rs, rt, frame_count: int = 20) -> np.ndarray:
    """``(T, 8)`` degrees: the exact absolute transfer of ``rs``'s clip onto ``rt``'s rig, scored."""
    from hmc_usd import gltf as G
    from hmc_usd.eval import limbs as L
    from hmc_usd.training.real_pairs import RigMap, absolute_transfer
    from hmc_usd.training.real_parts import _topological, character_arrays, skin_points

    clip, _ = L.clip_of(rs, dict(L.SOURCES).get(rs.name))
    frames = G.clip_frames(clip, rs.plan.fps)
    times = frames[:: max(1, len(frames) // frame_count)] / rs.plan.fps
    delta = np.einsum("tjab,jcb->tjac", _unit(rs.world(clip, times)[:, :, :3, :3]), _unit(rs.bind_world[:, :3, :3]))
    rot = absolute_transfer(delta, RigMap(rs.joint_names, rs.parents, rs.bind_world),
                            RigMap(rt.joint_names, rt.parents, rt.bind_world), len(rt.parents))
    pos = rt.bind_positions
    count = len(times)
    new = np.repeat(pos[None], count, axis=0)
    mats = np.repeat(np.eye(4)[None, None], count, axis=0).repeat(len(pos), axis=1)
    for j in _topological(rt.parents):  # FK of the world-rotation changes about the bind joints, root fixed
        p = rt.parents[j]
        if p >= 0:
            new[:, j] = new[:, p] + np.einsum("tab,b->ta", rot[:, p], pos[j] - pos[p])
        mats[:, j, :3, :3] = rot[:, j]
        mats[:, j, :3, 3] = new[:, j] - np.einsum("tab,b->ta", rot[:, j], pos[j])
    pts, _, idx, wts, _ = character_arrays(rt)
    posed = np.stack([skin_points(pts, idx, wts, mats[t]) for t in range(count)])
    src_leaves = list(rs.piece_names)
    sd = rs.directions(rs.skinned(clip, times, src_leaves), src_leaves)
    td = rt.directions(posed, list(rt.piece_names))
    return L.angles(sd, rs.frame, td, rt.frame)


def main(argv=None) -> int:
    from hmc_usd.eval import limbs as L
    from hmc_usd.eval import real_lib as R

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("../shared/data"))
    a = ap.parse_args(argv)
    if not (a.data / "real_lib").is_dir():
        print(f"limbs_oracle: {a.data / 'real_lib'} is missing", file=sys.stderr)
        return 2
    val = {c.name: c for c in R.split(a.data, "val", humanoid=True)}
    for src, tgt in PAIRS:
        ang = oracle(L.load_rig(val[src].file, src), L.load_rig(val[tgt].file, tgt))
        print(f"{src} -> {tgt}: exact transfer {ang.mean():.1f}°  per bone "
              + " ".join(f"{b} {x:.0f}" for b, x in zip(L.BONES, ang.mean(0))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
