"""Fit the shipped model's joint refinements and write ``hmc_usd/model/weights/joint_refinement*.npz``.

    PYTHONPATH=. python scripts/fit_joint_refinement.py [--heads default|builds] [--variants N] [--lam L]

Every training-split character of the data cache (``hmc-usd data build``), in its own
tessellation and ``--variants`` re-tessellations (``--heads builds``: builds of pieces cut from
it), encoded by the shipped ``hmc`` method with those heads; a ridge regression from each
character's shape descriptor to its joint errors (:mod:`hmc_usd.training.joint_refinement`).
Prints the test split's joint errors (its 32 characters and one other version of each) with and
without the refinement, and records the fit (data, λ, commit, wall time, those figures) in the
file: ``joint_refinement.npz`` for the default heads, ``joint_refinement_builds.npz`` for the
builds head.
"""

from __future__ import annotations

import argparse
import datetime
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from hmc_usd.data import splits  # noqa: E402
from hmc_usd.data.characters import character_dir, load_character  # noqa: E402
from hmc_usd.model.joint_refinement import fit_ridge  # noqa: E402
from hmc_usd.model.records import refinement_path  # noqa: E402
from hmc_usd.training import joint_refinement as jr  # noqa: E402

#: Joint groups reported (part j is rig joint j of the shipped part tree).
GROUPS = {"knees": (3, 28), "root": (0,), "hip joints": (2, 27), "ankles": (4, 29), "elbows": (11, 21)}


def summary(errors: np.ndarray) -> dict:
    out = {"mean": float(errors.mean() * 100)}
    for name, idx in GROUPS.items():
        out[name] = float(errors[:, list(idx)].mean() * 100)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--heads", choices=("default", "builds"), default="default")
    ap.add_argument("--variants", type=int, default=None, help="default: 3 (default heads), 1 (builds head)")
    ap.add_argument("--lam", type=float, default=None, help="default: 0.3 (default heads), 1.0 (builds head)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache-dir", type=Path, default=REPO / ".cache" / "hmc_data")
    ap.add_argument("-o", "--output", type=Path, default=None, help="default: the shipped file of --heads")
    args = ap.parse_args(argv)
    # the shipped choices: λ by 5-fold cross-validation over the training characters (default heads)
    if args.variants is None:
        args.variants = 3 if args.heads == "default" else 1
    if args.lam is None:
        args.lam = 0.3 if args.heads == "default" else 1.0

    from hmc_usd.methods.hmc import HMCMethod

    method = HMCMethod(joint_refinement=False)
    cdir = character_dir(args.cache_dir)

    def load(split):
        return [load_character(cdir / f"{n}.npz") for n in splits.characters(split)]

    t0 = time.perf_counter()
    train = load("train")
    x, y, labels, degrees = jr.collect(method, train, args.variants, args.seed, args.heads,
                              progress=lambda i, n: print(f"\r{i}/{n} training characters", end="", flush=True))
    print()
    def git(*a):
        return subprocess.run(["git", "-C", str(REPO), *a], capture_output=True, text=True).stdout.strip()

    commit = git("rev-parse", "--short", "HEAD") + ("+" if git("status", "--porcelain", "--untracked-files=no") else "")
    meta = {"what": "ridge map from a character's shape descriptor to its joint errors (unit heights)",
            "model_sha256": method.meta.get("sha256", ""), "characters": "training split, " + str(len(train)),
            "versions": list(jr.RECIPES) if args.heads == "default" else "random builds (data.pieces.random_rigid)",
            "commit": commit, "date": datetime.date.today().isoformat()}
    ref = fit_ridge(x, y, method.model.config.part_parents, args.lam, rest_degrees=degrees, meta=dict(
        meta, samples=len(labels), variants=args.variants, seed=args.seed, lam=args.lam, heads=args.heads))
    fit_s = time.perf_counter() - t0
    xt, yt, _, _ = jr.collect(method, load("test"), 1, args.seed + 1, args.heads)
    before, after = (summary(jr.joint_errors(r, xt, yt)) for r in (None, ref))
    bias = np.mean(y[:, -1], axis=0)
    debiased = summary(np.linalg.norm(yt[:, -1] - bias, axis=2))
    outside = int(sum(not ref.fits(d) for d in xt))
    ref.meta.update(wall_s=round(fit_s, 1), test_errors={"heads": before, "heads less their mean error": debiased,
                                                         "refined": after}, test_outside=outside)
    output = args.output or refinement_path(args.heads)
    ref.save(output)
    print(f"wrote {output} ({len(labels)} samples, {fit_s:.0f} s)")
    for name, s in (("heads", before), ("heads less their mean error", debiased), ("refined", after)):
        print(f"{name:>28}: " + ", ".join(f"{k} {v:.2f}" for k, v in s.items()))
    print(f"test characters outside the fit's range: {outside} of {len(xt)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
