"""Fine-tune the default model's skinning and joint heads on real characters in random rests.

    python scripts/train_real_parts.py -o runs/real_parts [--steps N] [--data ../shared/data] [--fresh]

Resumes from ``<out>/last.pt`` unless ``--fresh``; see :mod:`hmc_usd.training.real_parts`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _fixed_parts() -> tuple:
    """The parts ``hmc``'s rest alignment leaves alone with the shipped weights (the pairs run through it)."""
    from hmc_usd.methods.hmc import HMCMethod

    return tuple(int(x) for x in HMCMethod().model.config.rest_fixed_parts)


def main(argv=None) -> int:
    from hmc_usd.training.real_parts import RealPartsConfig, train

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("-o", "--out", required=True)
    p.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    p.add_argument("--steps", type=int, default=RealPartsConfig.steps)
    p.add_argument("--rests", type=int, default=RealPartsConfig.rests)
    p.add_argument("--lr", type=float, default=RealPartsConfig.lr)
    p.add_argument("--chibi", type=float, default=RealPartsConfig.chibi,
                   help="share of random rests with a chibi's proportions (big head, short legs)")
    p.add_argument("--anny-weight", type=float, default=RealPartsConfig.anny_weight)
    p.add_argument("--anny-characters", type=int, default=RealPartsConfig.anny_characters,
                   help="Anny training bodies in the mix, spread over the list (humans and stylized)")
    p.add_argument("--anny-distill", type=float, default=RealPartsConfig.anny_distill,
                   help="weight of the shipped model's own skinning and joints on the Anny samples (0: off)")
    p.add_argument("--geodesic", action="store_true",
                   help="the heads also read each vertex's graph-geodesic place on the body (new input, zero-initialised)")
    p.add_argument("--anny-pairs", type=float, default=RealPartsConfig.anny_pairs,
                   help="weight of the Anny retargeting objective, one paired sample a step (0: off; "
                        "train the decoders with it: --freeze enc)")
    p.add_argument("--pairs", type=float, default=RealPartsConfig.pairs,
                   help="weight of the limb metric as a loss on pairs of training characters (0: off)")
    p.add_argument("--pair-poses", type=int, default=RealPartsConfig.pair_poses)
    p.add_argument("--seed", type=int, default=RealPartsConfig.seed,
                   help="seeds the random rests (a bank per seed, cached) and the sampling")
    p.add_argument("--max-minutes", type=float, default=RealPartsConfig.max_minutes)
    p.add_argument("--val-every", type=int, default=RealPartsConfig.val_every)
    p.add_argument("--freeze", default=",".join(RealPartsConfig.freeze),
                   help="comma-separated module prefixes kept frozen (default enc,dec; '' trains all)")
    p.add_argument("--fresh", action="store_true", help="start over instead of resuming last.pt")
    a = p.parse_args(argv)
    if not (Path(a.data) / "real_lib").is_dir():
        print(f"{a.data}: no real_lib/ folder (the real-character library)", file=sys.stderr)
        return 2
    cfg = RealPartsConfig(steps=a.steps, rests=a.rests, lr=a.lr, chibi=a.chibi, anny_weight=a.anny_weight,
                          anny_characters=a.anny_characters, anny_distill=a.anny_distill, geodesic=a.geodesic, anny_pairs=a.anny_pairs,
                          pairs=a.pairs, pair_poses=a.pair_poses, rest_fixed_parts=_fixed_parts() if a.pairs > 0 else (),
                          max_minutes=a.max_minutes, val_every=a.val_every, seed=a.seed,
                          freeze=tuple(x for x in a.freeze.split(",") if x))
    rec = train(cfg, a.out, a.data, resume=not a.fresh, progress=lambda m: print(m, flush=True))
    print(f"done: step {rec['step']}, validation {rec['validation']['mean']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
