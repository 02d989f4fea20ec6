"""Does ``hmc-usd train --data`` help on real characters?  Scored on frames the runs never saw.

    hmc-usd train --config configs/fine_tune_user.json -o runs/ft_real \\
        --init hmc_usd/model/weights/hmc_default.pt --data ../shared/data/real
    python benchmarks/fine_tune_real.py runs/ft_real [runs/other ...] [--update-benchmarks]

Each run directory holds ``data.json`` (written by ``hmc-usd train --data``):
the library it was fine-tuned on and, per character, the held-out time codes
(the last ``--holdout`` fraction of its animation).  The real set's tasks
(:mod:`hmc_usd.eval.real`) are rebuilt with every task's source animation cut
to its held-out frames, and scored with the shipped weights, each run's
``best.pt`` and nn-transfer.  A character's frames are those held out by
every run that trained on it (runs that did not train on it have seen none
of its frames); tasks whose source no run trained on are left out.  With
``--human`` the human test set's ret. tasks (``.cache/testsets/human``, from
``make testsets``) show what fine-tuning does to characters no run saw.

Prints PMD ×10⁻² per task and per set; ``--update-benchmarks`` writes the
section "## Fine-tuning on your own characters" of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from hmc_usd.eval.real import real_tasks  # noqa: E402
from hmc_usd.eval.report import replace_section  # noqa: E402
from hmc_usd.eval.suite import KIND_LABEL, collect_tasks, machine, run_suite  # noqa: E402

SECTION = "Fine-tuning on your own characters"


def character(entry: dict) -> str:
    """A ``data.json`` character entry's name in the real set (its SkelRoot's leaf name)."""
    return entry["prim"].rsplit("/", 1)[-1]


def frames_range(times, name: str = "") -> tuple:
    """``(start, end, step)`` (``--frames`` as a tuple: no rounding) of evenly spaced time codes."""
    t = np.asarray(sorted(times), dtype=np.float64)
    if len(t) == 0:
        raise SystemExit(f"{name}: no frame is held out by every run that trained on it "
                         "(train with --holdout > 0, the same for every run)")
    step = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    if len(t) > 1 and not np.allclose(np.diff(t), step):
        raise SystemExit(f"{name}: held-out time codes are not evenly spaced: {t.tolist()}")
    return float(t[0]), float(t[-1]), step


def held_out_tasks(data_root, records: list) -> list:
    """The real set's ret./rec./cyc. tasks, each cut to its source's held-out frames.

    records : the runs' ``data.json`` dicts; a character's frames are those held out by every
        run that lists it.
    """
    held = {}
    for rec in records:
        for ch in rec["characters"].values():
            name = character(ch)
            held[name] = held.get(name, set(ch["holdout_times"])) & set(ch["holdout_times"])
    held = {name: frames_range(times, name) for name, times in held.items()}
    tasks = []
    for t in real_tasks(data_root):
        src = t.source.rsplit("/", 1)[-1]
        if src not in held:
            continue
        # real_tasks builds every task with one selection; give this one its source's frames
        t.frames = held[src]
        tasks.append(t)
    return tasks


def trained_on(records, run_names) -> dict:
    """``{run: set of character names it fine-tuned on}``."""
    return {r: {character(ch) for ch in rec["characters"].values()} for r, rec in zip(run_names, records)}


def table(records, methods, labels) -> str:
    rows = {}
    for r in records:
        rows.setdefault((r["set"], r["kind"], r["name"], r["frames"]), {})[r["method"]] = 100 * r["pmd"]
    head = "| set | task | held-out frames | " + " | ".join(labels[m] for m in methods) + " |"
    lines = [head, "|" + "---|" * 3 + "---:|" * len(methods)]
    for (s, k, name, frames), vals in sorted(rows.items()):
        best = min(round(v, 3) for v in vals.values())
        cells = [(f"**{vals[m]:.3f}**" if round(vals[m], 3) == best else f"{vals[m]:.3f}") if m in vals else "–"
                 for m in methods]
        lines.append(f"| {s} | {KIND_LABEL[k]} {name} | {frames} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def means(records, methods, labels) -> str:
    groups = sorted({(r["set"], r["kind"]) for r in records})
    lines = ["| method | " + " | ".join(f"{s} {KIND_LABEL[k]}" for s, k in groups) + " |",
             "|---|" + "---:|" * len(groups)]
    for m in methods:
        cells = []
        for s, k in groups:
            v = [100 * r["pmd"] for r in records if r["method"] == m and (r["set"], r["kind"]) == (s, k)]
            cells.append(f"{np.mean(v):.2f}" if v else "–")
        lines.append(f"| {labels[m]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run directories of `hmc-usd train --data`")
    ap.add_argument("--data-root", type=Path, default=REPO.parent / "shared" / "data",
                    help="the folder holding real/ (default ../shared/data)")
    ap.add_argument("--human", action="store_true", help="also score the human test set's ret. tasks")
    ap.add_argument("--update-benchmarks", action="store_true")
    ap.add_argument("--make", action="store_true", help="say the section comes from `make finetune-real`")
    ap.add_argument("--note", action="append", default=[], help="a line to add under the tables")
    args = ap.parse_args(argv)

    records = []
    for run in args.runs:
        path = run / "data.json"
        if not path.is_file():
            raise SystemExit(f"{run}: no data.json (not a run of `hmc-usd train --data`)")
        records.append(json.loads(path.read_text()))
    tasks = held_out_tasks(args.data_root, records)
    if not tasks:
        raise SystemExit(f"{args.data_root}/real: no real-set character of these runs found")
    methods = ["hmc"] + [f"hmc:checkpoint={run / 'best.pt'}" for run in args.runs] + ["nn-transfer"]
    names = [str(run) for run in args.runs]
    seen = trained_on(records, names)
    labels = {"hmc": "shipped", "nn-transfer": "nn-transfer"}
    labels.update({f"hmc:checkpoint={run / 'best.pt'}": f"`{run.name}`" for run in args.runs})
    out, notes = run_suite(methods, tasks, progress=print)
    if args.human:
        human, more_notes = collect_tasks(["human"], case_dirs=[REPO / ".cache" / "testsets" / "human"], kinds=("ret",))
        more, run_notes = run_suite(methods, human, progress=print)
        more_notes += run_notes
        out += more
        notes += more_notes
    body = [means(out, methods, labels), "", table(out, methods, labels)]
    text = "\n".join(body)
    print(text)
    for n in notes:
        print("note:", n)
    if args.update_benchmarks:
        runs_txt = "; ".join(
            f"`{r}` fine-tuned on {', '.join(sorted(seen[r]))}"
            + (f", {rec['mix_base']:g} of its samples from the base data (`--mix-base`)" if rec.get("mix_base") else "")
            + (f", joints renamed by `--joint-map {Path(rec['joint_map']).name}`" if rec.get("joint_map") else "")
            for r, rec in zip(names, records))
        cmd = "python benchmarks/fine_tune_real.py " + " ".join(str(r) for r in args.runs) + (
            " --human" if args.human else "")
        if args.make:
            cmd = f"make finetune-real` (the runs below, then `{cmd}"
        section = "\n".join([
            f"## {SECTION}",
            "",
            f"`{cmd}` — PMD ×10⁻² on the real set's tasks, every task's source cut to its held-out "
            "frames (the last `--holdout` fraction of its animation, never trained on); "
            + ("the human rows are the human test set's ret. tasks (characters no run saw). " if args.human else "")
            + f"Runs (`hmc-usd train --config configs/fine_tune_user.json --init` the shipped weights, "
            f"best held-out checkpoint): {runs_txt}. nn-transfer and the shipped weights are the references. "
            "Held-out frames are few and one seed was run: read the differences as indications.",
            "",
            text,
            "",
            *args.note,
            "",
            f"Machine: {machine()}.",
        ])
        replace_section(REPO / "BENCHMARKS.md", SECTION, section)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
