"""The library characters the humanoid check takes for humanoids though its README says not: are they
handled better than nn-transfer?

    PYTHONPATH=. python benchmarks/accepted_non_humanoids.py [--names Quaternius_Skeleton] [--frames 24]
        [--methods hmc,nn-transfer,rest-pose] [--json benchmarks/accepted_non_humanoids.json]

Each character (default: ``Quaternius_Skeleton``, the one false accept of ``benchmarks/humanoid_scores.py``)
is scored as a validation humanoid would be, with its limbs read from its own rig
(:func:`hmc_usd.eval.limbs.limb_joints`, which takes a second pair of leg-named chains held out at the
shoulders for the arms):

* limb agreement (:func:`hmc_usd.eval.limbs.score_pair`) between it and the two A-posed validation
  humanoids (CesiumMan, RiggedFigure), both directions: its walk-like clip drives them, theirs drive it;
* its own variant sets (:func:`hmc_usd.eval.real_variants.score_variant`: proportion, rest, copy), exact
  ground truth from its rig.

Prints a markdown table and writes the rows (with date and commit) to ``--json``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
#: Each character's clip that drives the others (a run or walk).
CLIPS = {"Quaternius_Skeleton": "SkeletonArmature|SkeletonArmature|Skeleton_Running"}
PARTNERS = ("CesiumMan", "RiggedFigure")


def main(argv=None) -> int:
    from hmc_usd.eval import limbs as L
    from hmc_usd.eval import real_lib as R
    from hmc_usd.eval import real_variants as V
    from hmc_usd.eval.suite import parse_method_spec

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=str(REPO.parent / "shared" / "data"))
    p.add_argument("--names", default="Quaternius_Skeleton")
    p.add_argument("--methods", default="hmc,nn-transfer,rest-pose")
    p.add_argument("--frames", type=int, default=24)
    p.add_argument("--json", default=str(REPO / "benchmarks" / "accepted_non_humanoids.json"))
    a = p.parse_args(argv)
    names = a.names.split(",")
    methods = a.methods.split(",")
    lib = {c.name: c for c in R.library(a.data)}
    files = R.import_library(a.data, R.default_cache(), names=set(names) | set(PARTNERS))
    rigs = {n: L.load_rig(lib[n].file, n) for n in set(names) | set(PARTNERS)}
    rows, work = [], Path(tempfile.mkdtemp(prefix="hmc_accepted_"))
    for n in names:
        cases = [(n, CLIPS.get(n), t) for t in PARTNERS] + [(s, None, n) for s in PARTNERS]
        for src, clip, tgt in cases:
            for m in methods:
                t0 = time.perf_counter()
                name, opts = parse_method_spec(m)
                r = L.score_pair(name, rigs[src], files[src][0], rigs[tgt], files[tgt][1], clip=clip,
                                 frame_count=a.frames, method_options=opts or None)
                rows.append({"character": n, "case": f"{src} → {tgt}", "kind": "limbs", "method": m,
                             "value": r["mean"], "fallback": r["info"].get("fallback", ""),
                             "seconds": time.perf_counter() - t0})
                print(f"{src} → {tgt} [{m}]: {r['mean']:.1f}° (fallback: {rows[-1]['fallback']})", flush=True)
        for kind in V.KINDS:
            for m in methods:
                name, opts = parse_method_spec(m)
                r = V.score_variant(name, rigs[n], files[n][0], kind, work, clip=CLIPS.get(n), frame_count=a.frames,
                                    method_options=opts or None)
                rows.append({"character": n, "case": kind, "kind": "variant", "method": m, "value": r["pmd"]})
                print(f"{n} {kind} [{m}]: PMD {r['pmd']:.2f}", flush=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=REPO).stdout.strip()
    Path(a.json).write_text(json.dumps({"date": datetime.date.today().isoformat(), "commit": commit,
                                        "frames": a.frames, "methods": methods, "rows": rows}, indent=1))
    print()
    print("| character | case | " + " | ".join(methods) + " |")
    print("|---|---|" + "---:|" * len(methods))
    for key in dict.fromkeys((r["character"], r["case"], r["kind"]) for r in rows):
        vals = {r["method"]: r["value"] for r in rows if (r["character"], r["case"], r["kind"]) == key}
        unit = "°" if key[2] == "limbs" else ""
        print(f"| {key[0]} | {key[1]}{' (PMD)' if key[2] == 'variant' else ''} | "
              + " | ".join(f"{vals[m]:.1f}{unit}" if key[2] == "limbs" else f"{vals[m]:.2f}" for m in methods) + " |")
    for m in methods[1:]:  # the limbs as one geometric mean; each variant on its own (a copy's 0 says nothing more)
        by = {(r["character"], r["case"], r["method"]): r["value"] for r in rows}
        ratio = [by[(c, k, methods[0])] / by[(c, k, m)] for (c, k, mm) in by
                 if mm == m and (c, k, methods[0]) in by and by[(c, k, m)] > 0 and "→" in k]
        if ratio:
            print(f"limbs: {methods[0]} : {m} geometric mean {np.exp(np.mean(np.log(ratio))):.2f}× over {len(ratio)} cases")
        for c, k, mm in by:
            if mm == m and "→" not in k and (c, k, methods[0]) in by and by[(c, k, m)] > 0:
                print(f"{c} {k}: {methods[0]} : {m} {by[(c, k, methods[0])] / by[(c, k, m)]:.2f}×")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
