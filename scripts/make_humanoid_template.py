"""Rebuild ``hmc_usd/model/weights/humanoid_template.json`` (the humanoid check of ``--method hmc``).

    PYTHONPATH=. python scripts/make_humanoid_template.py [-o PATH]

The mean predicted joint points of the first 10 human and 6 stylized training-split characters
of the cache (``hmc-usd data build``), by the shipped model.  Rerun after shipping new weights,
then ``benchmarks/humanoid_scores.py`` to check the threshold (BENCHMARKS.md ``## Creatures``).
"""

from __future__ import annotations

import argparse


def main():
    from hmc_usd.data import splits
    from hmc_usd.data.characters import character_dir, load_character
    from hmc_usd.methods import humanoid
    from hmc_usd.methods.hmc import HMCMethod

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--output", default=str(humanoid.TEMPLATE_PATH))
    args = ap.parse_args()
    names = splits.characters("train", "human")[:10] + splits.characters("train", "stylized")[:6]
    chars = [load_character(character_dir() / f"{n}.npz") for n in names]
    t = humanoid.build_template(HMCMethod(), chars, path=args.output)
    print(f"{args.output}: {len(names)} characters, largest distance {t['build_distance_max']:.3f}, "
          f"threshold {t['threshold']}")


if __name__ == "__main__":
    main()
