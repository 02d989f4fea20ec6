"""Write a ``--joint-map`` for two UsdSkel rigs with the same joint hierarchy under other names.

    python scripts/joint_map_by_order.py A.usda B.usda -o a_to_b.json
    hmc-usd train ... --data LIB --joint-map a_to_b.json

Joint j of A's skeleton is mapped onto joint j of B's (leaf names), after checking
that both skeletons have the same number of joints and the same parent of every
joint; anything else is a one-line error.  Each file must hold one skeleton.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def skeleton(path: Path):
    """(leaf names, parent indices) of the one UsdSkel Skeleton in ``path``."""
    from pxr import Usd, UsdSkel

    try:
        stage = Usd.Stage.Open(str(path))
    except Exception:  # pxr.Tf.ErrorException for a file USD cannot read
        stage = None
    if stage is None:
        raise SystemExit(f"{path}: cannot open as a USD stage")
    skels = [p for p in stage.Traverse() if p.IsA(UsdSkel.Skeleton)]
    if len(skels) != 1:
        raise SystemExit(f"{path}: expected one Skeleton, found {len(skels)}")
    joints = [str(j) for j in UsdSkel.Skeleton(skels[0]).GetJointsAttr().Get() or []]
    index = {j: i for i, j in enumerate(joints)}
    parents = [index.get(j.rsplit("/", 1)[0], -1) if "/" in j else -1 for j in joints]
    return [j.rsplit("/", 1)[-1] for j in joints], parents


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    ap.add_argument("-o", "--out", type=Path, required=True)
    args = ap.parse_args(argv)
    (na, pa), (nb, pb) = skeleton(args.a), skeleton(args.b)
    if pa != pb:
        raise SystemExit(f"{args.a} and {args.b}: the joint hierarchies differ ({len(na)} vs {len(nb)} joints)")
    args.out.write_text(json.dumps(dict(zip(na, nb)), indent=1) + "\n")
    print(f"{args.out}: {len(na)} joints of {args.a.name} mapped onto {args.b.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
