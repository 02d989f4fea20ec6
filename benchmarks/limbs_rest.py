"""Does a target's rest pose change the result?  Limb agreement onto each T-posed validation target as
delivered, and onto the same target re-bound with its arms lowered 40° (nearer the A-posed source's rest).

    PYTHONPATH=. python benchmarks/limbs_rest.py [--methods hmc,nn-transfer] [--frames 24]
        [--json benchmarks/limbs_rest.json]

Sources: the A-posed validation humanoids (CesiumMan, RiggedFigure); targets: the T-posed ones of other
families (the KayKit four, Kenney_human). The lowered target is :func:`hmc_usd.eval.real_variants.variant_rig`
(``rest``: the rig re-posed before binding, upper arms 40° down, thighs 8° apart, the mesh carried by its
own skin), scored through that rig (:func:`hmc_usd.eval.limbs.score_pair`). The issue's goal: the target as
delivered (T) no worse than 1.2× the same target in the source's rest; the lowered target stands in for it
(its arms hang 50° from straight down, the sources' 63°: nearer, not the same).
"""

from __future__ import annotations

import argparse
import datetime
import json
import subprocess
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SOURCES = ("CesiumMan", "RiggedFigure")
TARGETS = ("KayKit_Barbarian", "KayKit_Mage", "KayKit_Rogue", "KayKit_Rogue_Hooded", "Kenney_human")


def main(argv=None) -> int:
    from hmc_usd.eval import limbs as L
    from hmc_usd.eval import real_lib as R
    from hmc_usd.eval import real_variants as V
    from hmc_usd.eval.suite import parse_method_spec

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=str(REPO.parent / "shared" / "data"))
    p.add_argument("--methods", default="hmc,nn-transfer")
    p.add_argument("--frames", type=int, default=24)
    p.add_argument("--json", default=str(REPO / "benchmarks" / "limbs_rest.json"))
    a = p.parse_args(argv)
    methods = a.methods.split(",")
    lib = {c.name: c for c in R.library(a.data)}
    names = set(SOURCES) | set(TARGETS)
    files = R.import_library(a.data, R.default_cache(), names=names)
    rigs = {n: L.load_rig(lib[n].file, n) for n in names}
    work = Path(tempfile.mkdtemp(prefix="hmc_limbs_rest_"))
    lowered = {}  # target: (its rig re-bound with the arms lowered, that target's file)
    for t in TARGETS:
        rig = V.variant_rig(rigs[t], "rest")
        path = work / f"{t}_lowered.usda"
        V.write_target(rig, np.concatenate(rig.piece_points), path, rigs[t].plan.fps)
        lowered[t] = (rig, path)
    rows = []
    for s in SOURCES:
        for t in TARGETS:
            for m in methods:
                name, opts = parse_method_spec(m)
                as_is = L.score_pair(name, rigs[s], files[s][0], rigs[t], files[t][1], frame_count=a.frames,
                                     method_options=opts or None)
                low = L.score_pair(name, rigs[s], files[s][0], lowered[t][0], lowered[t][1], frame_count=a.frames,
                                   method_options=opts or None)
                rows.append({"source": s, "target": t, "method": m, "delivered": as_is["mean"], "lowered": low["mean"],
                             "info_delivered": as_is["info"], "info_lowered": low["info"]})
                print(f"{s} → {t} [{m}]: delivered {as_is['mean']:.1f}°, lowered {low['mean']:.1f}° "
                      f"(ratio {as_is['mean'] / low['mean']:.2f})", flush=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=REPO).stdout.strip()
    Path(a.json).write_text(json.dumps({"date": datetime.date.today().isoformat(), "commit": commit, "frames": a.frames,
                                        "methods": methods, "rows": rows}, indent=1))
    print()
    print("| source → target | " + " | ".join(f"{m} delivered (T) | {m} lowered | {m} ratio" for m in methods) + " |")
    print("|---|" + "---:|---:|---:|" * len(methods))
    for s in SOURCES:
        for t in TARGETS:
            cells = []
            for m in methods:
                r = next(r for r in rows if (r["source"], r["target"], r["method"]) == (s, t, m))
                cells += [f"{r['delivered']:.1f}°", f"{r['lowered']:.1f}°", f"{r['delivered'] / r['lowered']:.2f}"]
            print(f"| {s} → {t} | " + " | ".join(cells) + " |")
    for m in methods:
        ratios = [r["delivered"] / r["lowered"] for r in rows if r["method"] == m]
        print(f"{m}: ratio delivered : lowered, geometric mean {np.exp(np.mean(np.log(ratios))):.2f}, "
              f"max {max(ratios):.2f}; {sum(x <= 1.2 for x in ratios)} of {len(ratios)} within 1.2")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
