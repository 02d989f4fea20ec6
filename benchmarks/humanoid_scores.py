"""The humanoid check (:mod:`hmc_usd.methods.humanoid`) on every character we have: verdict against truth.

    PYTHONPATH=. python benchmarks/humanoid_scores.py [--lib ../shared/data/real_lib] [--real ../shared/data/real]
        [--testsets .cache/testsets] [--markdown]

Characters:

* every glTF of the real-character library (``--lib``), truth from its README's ``humanoid`` column
  (y / n).  Rest mesh: what a glTF viewer shows at rest (:func:`hmc_usd.gltf.posed_points` with no
  clip: skinned pieces by the spec's skinning from the nodes' rest transforms, the mesh node's own
  transform ignored; +Y up as glTF specifies).  ``trimesh``'s scene dump applies the skinned mesh
  node's transform, which the spec ignores (Quaternius Animated Human comes out with fused legs).
  With ``--imported CACHE``: instead, each character's unrigged target as ``hmc-usd import`` writes
  it (:func:`hmc_usd.eval.real_lib.import_library`, imported into CACHE when missing), read the way
  ``hmc-usd retarget`` reads a target — what hmc itself sees;
* the real set (``--real``: CesiumMan, RiggedFigure humanoid; RiggedSimple, a 9.5 m cylinder, not);
* the sample stages' Anny walker and its three targets (humanoid), and the procedural creatures of
  :mod:`hmc_usd.data.creatures` (quadrupeds, snakes: not);
* every source and target of the exported test sets under ``--testsets`` when present (Anny sets
  humanoid, ``creature`` not).

Prints one row per character: the model's joint-tree score (template distance, threshold
``THRESHOLDS.humanoid_score``), the shape (feet share, head-over-feet stack), the verdict and why,
the truth; then the false accepts and false rejects.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def library_truth(lib: Path) -> dict:
    """{file name: True/False} from the library README's table (column ``humanoid``)."""
    truth, header = {}, None
    for line in (lib / "README.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if header is None and "humanoid" in cells and "file" in cells:
            header = cells
            continue
        if header and len(cells) == len(header) and cells[0].startswith("`"):
            truth[cells[0].strip("`")] = cells[header.index("humanoid")] == "y"
    return truth


def gltf_rest(path: Path):
    """(vertices, faces) of a glTF file's rest as a viewer shows it (every triangle primitive merged)."""
    from hmc_usd.gltf import posed_points, read_gltf

    char = read_gltf(path)
    points = posed_points(char)
    faces, offset = [], 0
    for piece, pts in zip(char.pieces, points):
        faces.append(np.asarray(piece.faces, np.int64) + offset)
        offset += len(pts)
    return np.concatenate(points).astype(np.float64), np.concatenate(faces)


def characters(args):
    """Yields (group, name, truth, vertices, faces)."""
    lib = Path(args.lib)
    if args.imported and (lib / "README.md").is_file():
        from hmc_usd.eval.real_lib import import_library, library
        from hmc_usd.usd.read_target import read_target
        from hmc_usd.usd.stage import open_stage

        for c in library(lib.parent):
            _, target = import_library(lib.parent, args.imported, names={c.name})[c.name]
            t = read_target(open_stage(str(target)), f"/World/{c.name}_Target")
            yield "library (imported)", c.name, bool(c.humanoid), t.rest_vertices, t.faces
    elif (lib / "README.md").is_file():
        truth = library_truth(lib)
        for path in sorted(p for p in lib.iterdir() if p.suffix in (".glb", ".gltf")):
            if path.name not in truth:
                print(f"note: {path.name} is not in the library README; skipped")
                continue
            v, f = gltf_rest(path)
            yield "library", path.stem, truth[path.name], v, f
    else:
        print(f"note: no library at {lib}")
    from hmc_usd.usd.read_source import read_source
    from hmc_usd.usd.read_target import read_target
    from hmc_usd.usd.stage import open_stage

    real = Path(args.real)
    for name, human in (("CesiumMan", True), ("RiggedFigure", True), ("RiggedSimple", False)):
        if (real / f"{name}.usda").is_file():
            src = read_source(open_stage(str(real / f"{name}.usda")), frames="1:2")
            yield "real", name, human, src.rest_vertices, src.faces
    stage = REPO / "sample_stages" / "walk_to_tall.usda"
    if stage.is_file():
        st = open_stage(str(stage))
        src = read_source(st, source="/World/Walker", frames="1:2")
        yield "sample (Anny)", "Walker", True, src.rest_vertices, src.faces
        for name in ("Tall", "Stocky", "Child"):
            t = read_target(st, f"/World/{name}")
            yield "sample (Anny)", name, True, t.rest_vertices, t.faces
    from hmc_usd.data import creatures

    for kind, name in (("quadruped", "dog"), ("quadruped", "dachshund"), ("snake", "python"), ("snake", "viper")):
        c = creatures.build(kind, name)
        yield "creature", name, False, np.asarray(c.vertices, np.float64), np.asarray(c.faces, np.int64)
    sets = Path(args.testsets)
    if sets.is_dir():
        for d in sorted(p for p in sets.iterdir() if (p / "cases.json").is_file()):
            seen = set()
            for c in json.loads((d / "cases.json").read_text())["cases"]:
                for role, prim in (("source", c.get("source")), ("target", c["target"])):
                    key = (c["stage"], prim)
                    if key in seen:
                        continue
                    seen.add(key)
                    st = open_stage(str(d / c["stage"]))
                    ch = read_source(st, source=prim, frames="1:2") if role == "source" else read_target(st, prim)
                    yield f"testset {d.name}", f"{c['stage']}:{prim}", d.name != "creature", ch.rest_vertices, ch.faces


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lib", default=str(REPO.parent / "shared" / "data" / "real_lib"))
    ap.add_argument("--real", default=str(REPO.parent / "shared" / "data" / "real"))
    ap.add_argument("--testsets", default=str(REPO / ".cache" / "testsets"))
    ap.add_argument("--imported", default=None, help="score the library as `hmc-usd import` writes it, "
                    "imported into (or read from) this cache folder")
    ap.add_argument("--markdown", action="store_true", help="print the table as Markdown")
    args = ap.parse_args(argv)

    import hmc_usd  # noqa: F401  (registers the schema)
    from hmc_usd.methods import humanoid
    from hmc_usd.methods.hmc import HMCMethod
    from hmc_usd.methods.route import THRESHOLDS

    m = HMCMethod()
    template = humanoid.load_template()
    rows = []
    t0 = time.perf_counter()
    for group, name, truth, v, f in characters(args):
        s = humanoid.humanoid_score(m, v, f, template)
        rows.append(dict(group=group, name=name, truth=truth, vertices=len(v), **s))
        r = rows[-1]
        if not args.markdown:
            print(f"{group:16s} {name:34s} {len(v):6d}  score {r['score']:.3f}  feet {r['feet']:.2f}  "
                  f"stack {r['stack']:.3f}  {'humanoid' if r['humanoid'] else 'not':8s}  truth "
                  f"{'humanoid' if truth else 'not':8s}{'' if r['humanoid'] == truth else '  <-- WRONG'}"
                  f"{'  (' + r['why'] + ')' if r['why'] else ''}", flush=True)
    seconds = time.perf_counter() - t0
    if args.markdown:
        print("| group | character | vertices | joint score | feet | stack | verdict | truth |")
        print("|---|---|---:|---:|---:|---:|---|---|")
        for r in rows:
            verdict = "humanoid" if r["humanoid"] else f"not ({r['why']})"
            mark = "" if r["humanoid"] == r["truth"] else " **wrong**"
            print(f"| {r['group']} | {r['name']} | {r['vertices']} | {r['score']:.3f} | {r['feet']:.2f} | "
                  f"{r['stack']:.3f} | {verdict}{mark} | {'y' if r['truth'] else 'n'} |")
    fa = [r for r in rows if r["humanoid"] and not r["truth"]]
    fr = [r for r in rows if not r["humanoid"] and r["truth"]]
    old_fa = [r for r in rows if r["score"] <= THRESHOLDS.humanoid_score and not r["truth"]]
    old_fr = [r for r in rows if r["score"] > THRESHOLDS.humanoid_score and r["truth"]]
    print()
    print(f"thresholds: joint score <= {THRESHOLDS.humanoid_score}, feet >= {THRESHOLDS.humanoid_feet}, "
          f"stack <= {THRESHOLDS.humanoid_stack}")
    print(f"{len(rows)} characters ({sum(r['truth'] for r in rows)} humanoid), {seconds:.0f} s")
    print(f"false accepts: {len(fa)}: {', '.join(r['name'] for r in fa) or '-'}")
    print(f"false rejects: {len(fr)}: {', '.join(r['name'] for r in fr) or '-'}")
    print(f"joint score alone: false accepts {len(old_fa)}: {', '.join(r['name'] for r in old_fa) or '-'}; "
          f"false rejects {len(old_fr)}: {', '.join(r['name'] for r in old_fr) or '-'}")
    for group in dict.fromkeys(r["group"] for r in rows):
        g = [r for r in rows if r["group"] == group]
        print(f"  {group}: n={len(g)}, wrong {sum(r['humanoid'] != r['truth'] for r in g)}")


if __name__ == "__main__":
    main()
