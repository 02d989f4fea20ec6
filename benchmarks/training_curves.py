"""Validation PMD of training runs at equal steps: the "## Training" section of BENCHMARKS.md.

    python benchmarks/training_curves.py runs/hmc_default runs/single_level ... [--stage2 runs/hmc_fk ...] \
        [--stage3 runs/hmc_joints ...] [--stage4 runs/hmc_joint_fit ...] [--write]

Every run's ``val.csv`` (written by ``hmc-usd train``) gives the level-0 PMD on
the same fixed validation samples; runs sharing a step count share their
learning-rate schedule step for step, so equal steps mean equal budgets.
Also writes ``benchmarks/training_curves.png``.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def read_run(run: Path) -> dict:
    rows = list(csv.DictReader(open(run / "val.csv")))
    cfg = json.loads((run / "config.json").read_text())
    return {"name": run.name, "config": cfg,
            "val": {int(r["step"]): float(r["val_pmd"]) for r in rows},
            "minutes": {int(r["step"]): float(r["seconds"]) / 60 for r in rows}}


def section(runs: list, command: str) -> str:
    steps = sorted({s for r in runs for s in r["val"]})
    head = "| run | " + " | ".join(f"step {s}" for s in steps) + " |"
    lines = ["## Training", "",
             f"`{command}` — validation PMD ×10⁻² (level 0, unit height, 24 fixed paired samples of the val",
             "split) at equal steps; same seed, data and learning-rate schedule. Minutes are training time on",
             "this shared 2-core CPU (1 torch thread per run, two runs at a time).", "",
             head, "|---|" + "---:|" * len(steps)]
    for r in runs:
        cells = [f"{100 * r['val'][s]:.2f}" if s in r["val"] else "" for s in steps]
        lines.append(f"| {r['name']} | " + " | ".join(cells) + " |")
    lines += ["", "Run configs: " + ", ".join(f"`{r['name']}`: `{json.dumps(r['config'].get('model', {}))}`"
                                              + (f" loss `{json.dumps(r['config']['loss'])}`" if r['config'].get('loss') else "")
                                              + (f" joint_ce {r['config'].get('joint_ce', 0.0)}")
                                              for r in runs), ""]
    return "\n".join(lines)


def stage_table(runs: list, start: dict, stage: int = 2) -> list:
    """Fine-tuning runs (``hmc-usd train --init``): steps count from the initial weights."""
    steps = sorted({s for r in runs for s in r["val"] if s > 0})
    lines = ["", f"### Stage {stage}: fine-tuning from the runs above (`hmc-usd train --init`)", "",
             f"Steps count from the initial weights; step 0 is those weights with the stage-{stage} model settings.", "",
             "| run | " + " | ".join(f"step {s}" for s in [0, *steps]) + " | minutes |",
             "|---|" + "---:|" * (len(steps) + 2)]
    for r in runs:
        # runs of `hmc-usd train --init` log their initial weights as step 0; older runs take --start
        zero = 100 * r["val"][0] if 0 in r["val"] else start.get(r["name"])
        cells = [f"{zero:.2f}" if zero is not None else ""]
        cells += [f"{100 * r['val'][s]:.2f}" if s in r["val"] else "" for s in steps]
        lines.append(f"| {r['name']} | " + " | ".join(cells) + f" | {max(r['minutes'].values()):.0f} |")
    lines += ["", f"Stage-{stage} configs: " + ", ".join(
        f"`{r['name']}`: `{json.dumps(r['config'].get('model', {}))}` lr {r['config'].get('lr')}, "
        f"{r['config'].get('steps')} steps"
        + (f", joint_l2 {r['config']['joint_l2']}" if r['config'].get('joint_l2') else "")
        + (f", joint_pair {r['config']['joint_pair']}" if r['config'].get('joint_pair') else "")
        + (f", {'/'.join(r['config']['kinds'])} samples" if r['config'].get('kinds') == ["rest"] else "")
        + (f", frozen {'/'.join(r['config']['freeze'])}" if r['config'].get('freeze') else "")
        for r in runs), ""]
    return lines


def plot(runs: list, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for r in runs:
        s = sorted(r["val"])
        ax.plot(s, [100 * r["val"][k] for k in s], marker="o", label=r["name"])
    ax.set_xlabel("step")
    ax.set_ylabel("val PMD (x1e-2)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--write", action="store_true", help="replace the Training section of BENCHMARKS.md")
    ap.add_argument("--note", action="append", default=[], help="a line added under the table (repeatable)")
    ap.add_argument("--stage2", nargs="*", type=Path, default=[], help="fine-tuning runs (their own table)")
    ap.add_argument("--start", action="append", default=[],
                    help="RUN=PMD: a stage-2 run's validation PMD (×10⁻²) before its first step")
    ap.add_argument("--stage2-note", action="append", default=[], help="a line under the stage-2 table")
    ap.add_argument("--stage3", nargs="*", type=Path, default=[], help="runs fine-tuned from stage 2")
    ap.add_argument("--stage3-note", action="append", default=[], help="a line under the stage-3 table")
    ap.add_argument("--stage4", nargs="*", type=Path, default=[], help="runs fine-tuned from stage 3")
    ap.add_argument("--stage4-note", action="append", default=[], help="a line under the stage-4 table")
    args = ap.parse_args()
    runs = [read_run(r) for r in args.runs if (r / "val.csv").is_file()]
    command = "python benchmarks/training_curves.py " + " ".join(str(r) for r in args.runs)
    if args.stage2:
        command += " --stage2 " + " ".join(str(r) for r in args.stage2)
    if args.stage3:
        command += " --stage3 " + " ".join(str(r) for r in args.stage3)
    if args.stage4:
        command += " --stage4 " + " ".join(str(r) for r in args.stage4)
    if args.stage2 or args.stage3 or args.stage4:
        command += "".join(f" --start {a}" for a in args.start)
    text = section(runs, command) + "".join(f"\n{n}\n" for n in args.note)
    start = {k: float(v) for k, v in (a.split("=", 1) for a in args.start)}
    for stage, paths, notes in ((2, args.stage2, args.stage2_note), (3, args.stage3, args.stage3_note),
                                (4, args.stage4, args.stage4_note)):
        later = [read_run(r) for r in paths if (r / "val.csv").is_file()]
        if later:
            text += "\n".join(stage_table(later, start, stage)) + "".join(f"\n{n}\n" for n in notes)
    print(text)
    plot(runs, REPO / "benchmarks" / "training_curves.png")
    if args.write:
        from hmc_usd.eval.report import replace_section

        replace_section(REPO / "BENCHMARKS.md", "Training", text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
