"""Piece strain and a retarget of a retarget (S → T → S) between real characters of the validation split.

For each pair of :data:`hmc_usd.eval.limbs.SOURCES` onto a validation humanoid of another family
(the limb-agreement pairs, ``benchmarks/limbs.py``):

* **piece strain** of the result on the target (:func:`hmc_usd.eval.metrics.piece_strains`: per
  welded piece, the RMS relative change of its edge lengths), over every piece and over the pieces
  the target's own rig moves rigidly (every vertex bound to one joint with weight 1: a prop on a
  hand bone, a KayKit body part), where the truth is 0.  Beside it, the target's own clip through
  its own rig: the strain its artist's skinning gives (the floor on the skinned pieces).
* **S → T → S**: the result, written with ``Result.write`` as a user would (over T's copy), is read
  back as a point cache and retargeted onto S's own unrigged copy; PMD ×10⁻² (S's height) against
  S's own skinning at the same times, and the rest pose (S's copy left still) the same way.

The methods see only the imported USD files (``hmc-usd import``); the rigs are read from the glTF.

    PYTHONPATH=. python benchmarks/real_pieces_chain.py --json benchmarks/real_pieces_chain.json \
        --update-benchmarks BENCHMARKS.md
"""

from __future__ import annotations

import argparse
import datetime
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HEADER = "## Piece strain and retarget of a retarget (real characters)"


def rigid_piece_mask(tgt_rig, leaves: list, rest: np.ndarray, faces: np.ndarray, tol=None) -> np.ndarray:
    """``(P,)`` bool, pieces in :func:`~hmc_usd.eval.metrics.piece_strains` order: moved rigidly by the rig.

    A welded piece is rigid when all its vertices are bound to one and the same joint with weight
    ≥ 0.999; the pieces are those ``piece_strains`` lists (:func:`~hmc_usd.eval.metrics.strained_pieces`).
    """
    from hmc_usd.eval.metrics import strained_pieces

    by = {n: i for i, n in enumerate(tgt_rig.piece_names)}
    idx, w = [], []
    for leaf in leaves:
        j, ww = tgt_rig.piece_influences(by[leaf])
        k = np.argmax(ww, axis=1)
        idx.append(j[np.arange(len(j)), k])
        w.append(ww[np.arange(len(ww)), k])
    joint, top = np.concatenate(idx), np.concatenate(w)
    label, listed = strained_pieces(rest, faces, tol)
    out = np.zeros(len(listed), bool)
    for i, p in enumerate(listed):
        vs = label == p
        out[i] = bool(top[vs].min() >= 0.999 and len(np.unique(joint[vs])) == 1)
    return out


def _summary(strains: np.ndarray, mask: np.ndarray) -> dict:
    s = np.asarray(strains, np.float64)
    r = s[mask]
    return {"strain_mean": float(s.mean()) if len(s) else float("nan"),
            "strain_p95": float(np.percentile(s, 95)) if len(s) else float("nan"),
            "rigid_strain_mean": float(r.mean()) if len(r) else float("nan"),
            "rigid_strain_max": float(r.max()) if len(r) else float("nan")}


def case(method: str, opts, src_rig, src_files, tgt_rig, tgt_files, clip, frames: int, work: Path) -> dict:
    from hmc_usd.api import retarget
    from hmc_usd.eval.limbs import retarget_clip
    from hmc_usd.eval.metrics import piece_strains
    from hmc_usd.eval.tasks import compose_stage

    res, clip_obj, times = retarget_clip(method, src_rig, src_files[0], tgt_files[1], f"/World/{tgt_rig.name}_Target",
                                         clip, frames, opts)
    leaves = [m.prim_path.rsplit("/", 1)[-1] for m in res.target.meshes]
    rest = np.asarray(res.target.rest_vertices, np.float64)
    faces = np.asarray(res.target.faces)
    mask = rigid_piece_mask(tgt_rig, leaves, rest, faces)
    row = {"pieces": int(len(mask)), "rigid_pieces": int(mask.sum()),
           **_summary(piece_strains(np.asarray(res.points, np.float64), rest, faces), mask)}
    # S -> T -> S: the result as a user writes it, read back as a point cache.
    layer = work / f"{src_rig.name}_{tgt_rig.name}_{method}.usdc"
    res.write(layer, overwrite=True)
    stage = compose_stage([src_files[1], layer, tgt_files[1]], times_from=layer)
    back = retarget(stage, target=f"/World/{src_rig.name}_Target", source=f"/World/{tgt_rig.name}_Target",
                    frames=(float(res.times[0]), float(res.times[-1]),
                            float(res.times[1] - res.times[0]) if len(res.times) > 1 else 1.0),
                    method=method, method_options=opts)
    back_leaves = [m.prim_path.rsplit("/", 1)[-1] for m in back.target.meshes]
    gt = src_rig.skinned(clip_obj, np.asarray(back.times, np.float64) / src_rig.plan.fps, back_leaves)
    still = np.asarray(back.target.rest_vertices, np.float64)
    # the copy is the bind pose; the rig's skinning is in the rig's own placement: align the rests.
    shift = still.mean(0) - src_rig.points_in_order(back_leaves).mean(0)
    gt = gt + shift
    h = float(np.ptp(still[:, 1]))
    pts = np.asarray(back.points, np.float64)
    row["cycle_pmd"] = float(np.linalg.norm(pts - gt, axis=-1).mean() / h * 100)
    row["cycle_rest_pmd"] = float(np.linalg.norm(still[None] - gt, axis=-1).mean() / h * 100)
    row["cycle_frames"] = int(len(back.times))
    return row


def own_clip_strain(tgt_rig, tgt_files, frames: int) -> dict:
    """The target's own first clip through its own rig: the strain its artist's skinning gives."""
    from hmc_usd.eval.limbs import clip_of
    from hmc_usd.eval.metrics import piece_strains
    from hmc_usd.gltf import clip_frames
    from hmc_usd.usd.read_target import read_target
    from hmc_usd.usd.stage import open_stage

    tgt = read_target(open_stage(str(tgt_files[1])), f"/World/{tgt_rig.name}_Target")
    leaves = [m.prim_path.rsplit("/", 1)[-1] for m in tgt.meshes]
    clip_obj, _ = clip_of(tgt_rig, None)
    fr = clip_frames(clip_obj, tgt_rig.plan.fps)
    fr = fr[:: max(1, int(np.ceil(len(fr) / frames)))]
    pts = tgt_rig.skinned(clip_obj, np.asarray(fr, np.float64) / tgt_rig.plan.fps, leaves)
    own = tgt_rig.points_in_order(leaves)
    rest = np.asarray(tgt.rest_vertices, np.float64)
    pts = pts + (rest.mean(0) - own.mean(0))
    mask = rigid_piece_mask(tgt_rig, leaves, rest, np.asarray(tgt.faces))
    return {"pieces": int(len(mask)), "rigid_pieces": int(mask.sum()),
            **_summary(piece_strains(pts, rest, np.asarray(tgt.faces)), mask)}


def run(data: Path, cache: Path, methods: list, frames: int, progress=print) -> dict:
    from hmc_usd.eval import real_lib as R
    from hmc_usd.eval.limbs import SOURCES, load_rig
    from hmc_usd.eval.suite import parse_method_spec

    val = R.split(data, "val", humanoid=True)
    fam = {c.name: c.family for c in val}
    files = R.import_library(data, cache, names={c.name for c in val})
    rigs = {c.name: load_rig(c.file, c.name) for c in val}
    work = Path(tempfile.mkdtemp(prefix="hmc_pieces_"))
    rows, own = [], {}
    try:
        for tgt in rigs:
            if rigs[tgt].plan.char.clips:
                own[tgt] = own_clip_strain(rigs[tgt], files[tgt], frames)
        for src, clip in SOURCES:
            if src not in rigs:
                continue
            for tgt in [c.name for c in val if fam[c.name] != fam[src]]:
                for m in methods:
                    name, opts = parse_method_spec(m)
                    t0 = time.perf_counter()
                    try:
                        r = case(name, opts or None, rigs[src], files[src], rigs[tgt], files[tgt], clip, frames, work)
                        row = {"source": src, "target": tgt, "method": m, **r, "seconds": time.perf_counter() - t0}
                    except Exception as exc:  # a row per case, whatever happens
                        row = {"source": src, "target": tgt, "method": m, "error": f"{type(exc).__name__}: {exc}"}
                    rows.append(row)
                    progress(json.dumps(row))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return {"rows": rows, "own": own}


def _pct(x) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{100 * x:.2f} %"


def table(rec: dict, methods: list) -> str:
    rows, own = rec["rows"], rec["own"]
    lines = [HEADER, "",
             f"{rec.get('date') or datetime.date.today().isoformat()}, commit {rec['commit']} (`benchmarks/real_pieces_chain.py`, up to "
             f"{rec['frames']} frames a clip, CPU). The limb-agreement pairs (validation split, across families). "
             "**Strain**: per welded piece of the target, the RMS relative change of its edge lengths, mean over "
             "pieces; `rigid` = the pieces the target's own rig moves rigidly (one joint, weight 1: props, KayKit "
             "body parts), where the truth is 0. **S → T → S**: the result layer over T's copy, read back as a "
             "point cache and retargeted onto S's own unrigged copy; PMD ×10⁻² of S's height against S's own "
             "skinning, and doing nothing (S's rest) the same way.", "",
             "| source → target | pieces (rigid) | " + " | ".join(
                 f"{m} strain / rigid | {m} S→T→S" for m in methods) + " | rest pose S→T→S |",
             "|---|---:|" + "---:|---:|" * len(methods) + "---:|"]
    pairs = sorted({(r["source"], r["target"]) for r in rows})
    for s, t in pairs:
        cells, npieces, rest = [], "–", None
        for m in methods:
            r = next((r for r in rows if (r["source"], r["target"], r["method"]) == (s, t, m)), None)
            if r is None or "error" in r:
                cells += ["failed" if r else "–", "–"]
                continue
            npieces = f"{r['pieces']} ({r['rigid_pieces']})"
            rest = r["cycle_rest_pmd"]
            cells += [f"{_pct(r['strain_mean'])} / {_pct(r['rigid_strain_mean'])}", f"{r['cycle_pmd']:.2f}"]
        lines.append(f"| {s} → {t} | {npieces} | " + " | ".join(cells) + f" | {'–' if rest is None else f'{rest:.2f}'} |")
    lines.append("")
    lines += ["The targets' own clips through their own rigs (the strain the artists' skinning gives):", "",
              "| target | pieces (rigid) | strain | rigid |", "|---|---:|---:|---:|"]
    for t, o in sorted(own.items()):
        lines.append(f"| {t} | {o['pieces']} ({o['rigid_pieces']}) | {_pct(o['strain_mean'])} | "
                     f"{_pct(o['rigid_strain_mean'])} |")
    lines.append("")
    for m in methods:
        ok = [r for r in rows if r["method"] == m and "error" not in r]
        if not ok:
            continue
        rig = [r["rigid_strain_mean"] for r in ok if np.isfinite(r["rigid_strain_mean"])]
        beat = sum(r["cycle_pmd"] < r["cycle_rest_pmd"] for r in ok)
        lines.append(f"{m}: strain {_pct(np.mean([r['strain_mean'] for r in ok]))} mean over {len(ok)} cases, on the "
                     f"rigid pieces {_pct(np.mean(rig) if rig else float('nan'))} (largest "
                     f"{_pct(max(r['rigid_strain_max'] for r in ok))}); S → T → S better than the rest pose on "
                     f"{beat} of {len(ok)} cases (PMD {np.mean([r['cycle_pmd'] for r in ok]):.2f} against "
                     f"{np.mean([r['cycle_rest_pmd'] for r in ok]):.2f}).")
    for note in rec.get("notes", ()):
        lines += ["", note]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("../shared/data"))
    ap.add_argument("--cache", type=Path, default=Path(".cache/real_lib"))
    ap.add_argument("--methods", default="hmc,nn-transfer")
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--from-json", type=Path)
    ap.add_argument("--update-benchmarks", type=Path)
    a = ap.parse_args(argv)
    methods = a.methods.split(",")
    if a.from_json:
        rec = json.loads(a.from_json.read_text())
    else:
        if not (a.data / "real_lib").is_dir():
            print(f"real_pieces_chain: {a.data / 'real_lib'} is missing", file=sys.stderr)
            return 2
        rec = run(a.data, a.cache, methods, a.frames)
        rec["commit"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                       text=True).stdout.strip()
        rec["frames"] = a.frames
        rec["date"] = datetime.date.today().isoformat()
        rec["notes"] = []  # paragraphs added by hand close the section
        if a.json:
            a.json.write_text(json.dumps(rec, indent=1))
    if a.update_benchmarks:
        from hmc_usd.eval.report import replace_section

        replace_section(a.update_benchmarks, HEADER.removeprefix("## "), table(rec, methods))
    return 0


if __name__ == "__main__":
    sys.exit(main())
