"""Humanoid scores (:mod:`hmc_usd.methods.humanoid`) of every source and target of the test sets.

    PYTHONPATH=. python benchmarks/humanoid_scores.py [--testsets .cache/testsets] [--real ../shared/data/real]

Prints per set the number of characters, min / median / max score and how many would make
``hmc`` fall back to nn-transfer (score > threshold), and each real character's score.
BENCHMARKS.md ``## Creatures`` has the figures.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--testsets", default=".cache/testsets")
    ap.add_argument("--real", default="../shared/data/real")
    args = ap.parse_args()

    import hmc_usd  # noqa: F401  (registers the schema)
    from hmc_usd.methods import humanoid
    from hmc_usd.methods.hmc import HMCMethod
    from hmc_usd.usd.read_source import read_source
    from hmc_usd.usd.read_target import read_target
    from hmc_usd.usd.stage import open_stage

    m = HMCMethod()
    template = humanoid.load_template()
    by_set: dict = {}
    for d in sorted(p for p in Path(args.testsets).iterdir() if (p / "cases.json").is_file()):
        seen = set()
        for c in json.loads((d / "cases.json").read_text())["cases"]:
            for role, prim in (("source", c.get("source")), ("target", c["target"])):
                key = (c["stage"], prim)
                if key in seen:
                    continue
                seen.add(key)
                stage = open_stage(str(d / c["stage"]))
                ch = read_source(stage, source=prim, frames="1:2") if role == "source" else read_target(stage, prim)
                s = humanoid.humanoid_score(m, ch.rest_vertices, ch.faces, template)["score"]
                by_set.setdefault(d.name, []).append(s)
    real = Path(args.real)
    for name in ("CesiumMan", "RiggedFigure", "RiggedSimple"):
        if (real / f"{name}.usda").is_file():
            src = read_source(open_stage(str(real / f"{name}.usda")), frames="1:2")
            s = humanoid.humanoid_score(m, src.rest_vertices, src.faces, template)["score"]
            print(f"real {name}: {s:.3f}")
    t = template["threshold"]
    print(f"threshold {t}")
    for name, xs in by_set.items():
        xs = np.asarray(xs)
        print(f"{name}: n={len(xs)} min {xs.min():.3f} median {np.median(xs):.3f} max {xs.max():.3f} "
              f"fall back {int((xs > t).sum())}")


if __name__ == "__main__":
    main()
