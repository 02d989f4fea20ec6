"""Package a training run's best checkpoint as the shipped default model.

    python scripts/ship_model.py runs/hmc_default [--eval benchmarks/quality.json]
    python scripts/ship_model.py runs/hmc_joints --base runs/hmc_default --base-command "..." \
        --base runs/hmc_fk --base-command "..." --command "..."

``--base`` (repeatable, in training order): the run was fine-tuned
(``hmc-usd train --init``) from the last base's best checkpoint, that one from
the one before; the card records every stage.  ``--from-shipped``: the run was
fine-tuned from the shipped weights themselves (``--init hmc_usd/model/weights/hmc_default.pt``);
their record and card's stages are kept and this run becomes the next stage.

Writes ``hmc_usd/model/weights/hmc_default.pt`` (weights only, no optimizer
state), ``hmc_default.json`` (its SHA-256 and how it was trained) and
``MODEL_CARD.md``.  Loading verifies the checksum
(:func:`hmc_usd.model.checkpoint.load_default`).
"""

from __future__ import annotations

import argparse
import csv
import json
import platform
from pathlib import Path

from hmc_usd.model.checkpoint import read_checkpoint, save_checkpoint
from hmc_usd.model.hmc import HMC, HMCConfig, parse_weightless

WEIGHTS = Path(__file__).resolve().parents[1] / "hmc_usd" / "model" / "weights"


def _val_pmd(path, overrides: dict) -> float:
    """Validation PMD of a checkpoint under other weightless settings (as benchmarks/val_settings.py)."""
    import torch

    from hmc_usd.model.checkpoint import load_model
    from hmc_usd.training.loop import TrainConfig, validate, validation_samples

    model, meta = load_model(path, overrides=overrides)
    bank, val = validation_samples(TrainConfig.from_dict(meta["train_config"]), 24)
    with torch.no_grad():
        return validate(model.eval(), bank, val)


def _shipped_stages():
    """(bases, card lines) of the shipped weights as the stages before a run fine-tuned from them.

    The shipped record's bases, then the shipped run itself; the card's stage lines as written,
    then its validation table as one "validation PMD by step" line, as for any base.
    """
    import re

    old = json.loads((WEIGHTS / "hmc_default.json").read_text())
    card = (WEIGHTS / "MODEL_CARD.md").read_text()
    start, end = card.index("- **Base training (stage 1)**"), card.index("- **Validation PMD**")
    stage = len(old.get("bases", [])) + 1
    rows = re.findall(r"^\| (\d+) \| \d+ \| ([0-9.]+) \|$", card[end:], flags=re.M)
    lines = card[start:end].rstrip("\n") + "\n"
    lines += (f"  Stage-{stage} validation PMD by step: "
              + ", ".join(f"{step}: {float(v):.2f}" for step, v in rows if int(step) > 0)
              + f"; shipped as SHA-256 `{old['sha256'][:8]}…`, which stage {stage + 1} starts from.\n")
    base = {k: old.get(k) for k in ("command", "train_config", "best_step", "best_val_pmd", "final_step",
                                    "train_seconds", "sha256", "checkpoint", "choice")}
    return list(old.get("bases", [])) + [base], lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--checkpoint", default="best.pt")
    ap.add_argument("--eval", type=Path, default=None, help="hmc-usd eval JSON to quote test PMD from")
    ap.add_argument("--command", default=None, help="how the run was started (recorded)")
    ap.add_argument("--base", type=Path, action="append", default=[],
                    help="a run this one descends from (repeatable, first stage first)")
    ap.add_argument("--base-command", action="append", default=[], help="how each base run was started (recorded)")
    ap.add_argument("--from-shipped", action="store_true",
                    help="the run was fine-tuned from the shipped weights: keep their stages, add this one")
    ap.add_argument("--choice", default=None, help="why this checkpoint, when it is not best.pt (recorded)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="ship with another weightless setting (chosen on validation; recorded)")
    args = ap.parse_args()

    if args.from_shipped and args.base:
        ap.error("--from-shipped keeps the shipped weights' stages; do not name --base runs too")
    previous = _shipped_stages() if args.from_shipped else None
    payload = read_checkpoint(args.run / args.checkpoint)
    last = read_checkpoint(args.run / "last.pt")
    try:
        shipped_settings = parse_weightless(args.set)
    except ValueError as exc:
        ap.error(str(exc))
    if "val_pmd" not in payload["meta"]:  # last.pt: scored here as training scores its best.pt
        payload["meta"] = {**payload["meta"], "val_pmd": _val_pmd(args.run / args.checkpoint, {})}
    if shipped_settings:
        meta_val = _val_pmd(args.run / args.checkpoint, shipped_settings)
        payload["config"] = {**payload["config"], **shipped_settings}
        payload["meta"] = {**payload["meta"], "trained_val_pmd": payload["meta"].get("val_pmd"), "val_pmd": meta_val,
                           "shipped_settings": shipped_settings}
    model = HMC(HMCConfig.from_dict(payload["config"]))
    model.load_state_dict(payload["state_dict"])
    meta = dict(payload["meta"])
    meta["name"] = "hmc_default"
    WEIGHTS.mkdir(parents=True, exist_ok=True)
    digest = save_checkpoint(WEIGHTS / "hmc_default.pt", model, meta)
    size_mb = (WEIGHTS / "hmc_default.pt").stat().st_size / 1e6

    val_rows = list(csv.DictReader(open(args.run / "val.csv")))
    train_cfg = json.loads((args.run / "config.json").read_text())
    record = {
        "sha256": digest,
        "file": "hmc_default.pt",
        "size_mb": round(size_mb, 2),
        "config": payload["config"],
        "parameters": model.n_parameters(),
        "checkpoint": args.checkpoint,
        "choice": args.choice,
        "best_step": meta.get("step"),  # the shipped checkpoint's step and validation (best.pt unless --checkpoint)
        "best_val_pmd": meta.get("val_pmd"),
        "final_step": last["meta"].get("step"),
        "train_seconds": last["meta"].get("seconds"),
        "train_config": train_cfg,
        "command": args.command or f"hmc-usd train --config <config> -o {args.run}",
        "shipped_settings": shipped_settings,
        "torch": meta.get("torch"),
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
    }
    base_lines = ""
    record["bases"] = []
    if previous is not None:
        record["bases"], base_lines = previous
    if len(args.base_command) > len(args.base):
        ap.error("more --base-command than --base")
    commands = args.base_command + [None] * (len(args.base) - len(args.base_command))
    for stage, (base, command) in enumerate(zip(args.base, commands), start=1):
        base_last = read_checkpoint(base / "last.pt")
        base_best = read_checkpoint(base / "best.pt")
        base_cfg = json.loads((base / "config.json").read_text())
        b = {
            "run": str(base), "command": command or f"hmc-usd train -o {base}",
            "train_config": base_cfg, "best_step": base_best["meta"].get("step"),
            "best_val_pmd": base_best["meta"].get("val_pmd"), "final_step": base_last["meta"].get("step"),
            "train_seconds": base_last["meta"].get("seconds"),
        }
        record["bases"].append(b)
        # every other validation after step 0 (the initial weights' row, logged by --init runs)
        base_rows = [r for r in csv.DictReader(open(base / "val.csv")) if int(r["step"]) > 0]
        base_lines += (
            f"- **{'Base training' if stage == 1 else 'Fine-tuning'} (stage {stage})**: `{b['command']}`; "
            f"config `{json.dumps(base_cfg)}`.\n"
            f"  {b['final_step']} steps, {float(b['train_seconds'] or 0) / 60:.0f} min; best validation checkpoint at "
            f"step {b['best_step']} ({100 * float(b['best_val_pmd']):.2f} ×10⁻² with that run's settings), "
            f"which stage {stage + 1} starts from.\n"
            f"  Stage-{stage} validation PMD by step: "
            + ", ".join(f"{r['step']}: {100 * float(r['val_pmd']):.2f}" for r in base_rows[::2]) + ".\n"
        )
    (WEIGHTS / "hmc_default.json").write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")

    quality = ""
    if args.eval and args.eval.is_file():
        table = json.loads(args.eval.read_text())["table"]
        cols = ["human/ret", "human/rec", "human/cyc", "stylized/ret", "stylized/rec", "stylized/cyc",
                "real/ret", "real/rec", "real/cyc"]
        rows = [f"| {m} | " + " | ".join(f"{100 * table[m][c]['pmd']:.2f}" if c in table[m] else "" for c in cols) + " |"
                for m in ("hmc", "hmc:detail=false", "nn-transfer", "rest-pose") if m in table]
        quality = ("\n## Test PMD (×10⁻², lower is better; from `" + str(args.eval) + "`, see BENCHMARKS.md)\n\n"
                   "Human and stylized: 12 ret. cases per set, each also scored as rec. and cyc.; real: 2 ret., 3 rec., 3 cyc.\n\n"
                   "| method | " + " | ".join(c.replace("/", " ") + "." for c in cols) + " |\n"
                   "|---|" + "---:|" * len(cols) + "\n" + "\n".join(rows) + "\n")
    val_lines = "\n".join(f"| {r['step']} | {float(r['seconds']) / 60:.0f} | {100 * float(r['val_pmd']):.3f} |"
                          for r in val_rows)
    fk_limit = ""
    if payload["config"].get("translation") == "fk":
        decoder_pmd = _val_pmd(args.run / args.checkpoint,
                               {**shipped_settings, "translation": "decoder", "root_travel": "copy"})
        fk_limit = ("Part translations come from forward kinematics over the training rig's humanoid joint tree\n"
                    "(`part_parents`). For a character whose parts cannot follow that tree, pass\n"
                    "`translation=\"decoder\", root_travel=\"copy\"` (Python `HMCMethod(...)`, eval\n"
                    "`hmc:translation=decoder:root_travel=copy`) for the stage-1 behaviour; on the validation pairs\n"
                    f"these weights then score {100 * decoder_pmd:.2f}, against "
                    f"{100 * float(meta.get('val_pmd')):.2f} with FK.\n"
                    "The real set's ret. ground truth scales root travel by hip height (BENCHMARKS.md, Quality).\n")
    shipped_note = ""
    if shipped_settings:
        shipped_note = (
            f"\n  Shipped with {', '.join(f'`{k}={v}`' for k, v in shipped_settings.items())} (weightless, chosen on the "
            f"validation pairs): validation PMD {100 * float(meta['val_pmd']):.3f}, against "
            f"{100 * float(meta['trained_val_pmd']):.3f} with the training setting.")
    ckpt_line = f"Best validation\n  checkpoint at step {record['best_step']}."
    if args.checkpoint != "best.pt":
        ckpt_line = (f"Shipped checkpoint: `{args.checkpoint}`, step {record['best_step']}"
                     + (f" ({args.choice})" if args.choice else "") + ".")
    rest_note = ""
    if list(train_cfg.get("kinds", [])) == ["rest"]:
        rest_note = (";\n  the last stage fits the joint heads on the training characters' rest meshes alone "
                     "(`rest` samples, `joint_pair`)")
    card = f"""# Model card: hmc_default

The default weights of `hmc-usd retarget --method hmc` (the CLI's and API's default method).

- **Model**: HMC (hierarchical mesh coarsening), `HMCConfig` = `{json.dumps(payload['config'])}`;
  {model.n_parameters():,} parameters, {size_mb:.1f} MB (float32).
- **File**: `hmc_default.pt`, SHA-256 `{digest}` (checked at load).
- **Data**: `hmc_usd.data` v1 splits — Anny humans and stylized characters (part scaling,
  accessories) at ~2,500 working vertices, posed with CMU motion clips (train clips only),
  random poses within joint limits, mirroring; paired / self / unpaired (cycle) samples{rest_note}.
  See `hmc_usd/data/README.md`.
{base_lines}- **{f"Fine-tuning (stage {len(record['bases']) + 1})" if record['bases'] else "Training"}**: `{record['command']}`; config `{json.dumps(train_cfg)}`.
  {record['final_step']} steps, {float(record['train_seconds'] or 0) / 60:.0f} min of training on a
  2-core CPU ({record['machine']}, torch {record['torch']}, 1 thread). {ckpt_line}{shipped_note}
- **Validation PMD** (level 0, unit height, fixed 24 paired val samples):

| step | minutes | val PMD ×10⁻² |
|---|---|---|
{val_lines}
{quality}
## Limits

Trained only on humanoids (Anny bodies and their stylized variants) in CMU motions, on a
CPU budget of about two hours — far less than the paper's 125k GPU iterations. Expect it to
be weaker on non-humanoid characters; compare with `--method nn-transfer` on your own shots.
To fit your own characters, fine-tune on them: `hmc-usd train --config fine_tune_user
--init default --data DIR --mix-base 0.5` (README, "Fine-tuning on
your own characters"; measured in BENCHMARKS.md, "Fine-tuning on your own characters").
{fk_limit}
Every training character is in one A-pose rest, of one welded piece, at about 2,500 working
vertices; only the joint heads' last stage also sees them re-tessellated (low-poly, glTF facets,
hard-edge splits, slide-and-project: `configs/hmc_tess_fit.json`), so that the joint errors of two
characters of different tessellations still agree. At inference `HMCMethod` makes up for the
first two without retraining: a character
delivered in another rest is re-posed into the model's rest template before its skinning is
predicted (`rest_template.json`, `rest_align`), and welded pieces that should not bend move
rigidly (`pieces`); a character the joint template does not take for a humanoid falls back to
nn-transfer (`humanoid_template.json`, `fallback`). What they do on the rest-pose, rigid and
remesh test sets is in BENCHMARKS.md, "Real-character test sets". These weights were not
retrained on rests or builds; beside them ships a *builds head* (`hmc_builds.pt`, its record
`hmc_builds.json`, written by `scripts/ship_head.py builds`): the skinning and joint heads of
the stage-4 weights fine-tuned for 1,000 steps on the training characters mixed with rigid builds,
re-tessellations and (for the joint terms only) other rest poses (`configs/hmc_mix.json`; pose
encoders and decoders frozen, so they are these weights'). `HMCMethod` uses it for characters
that are builds of pieces, and for the other character of a pair with a build, and these
weights' heads for every other pair (`builds`). A
*rest head* (`hmc_rest.pt` / `hmc_rest.json`, `scripts/ship_head.py rest`) is the same two heads
fine-tuned for 1,500 steps on rest meshes delivered in random rest poses (`configs/hmc_rest.json`);
`HMCMethod` asks it only where re-posing a character through these weights' joint points does
not converge (arms straight forward), and skins the re-posed mesh with these weights (`rest_head`).

Beside the weights ship two *joint refinements* (`joint_refinement.npz` for these weights' heads,
`joint_refinement_builds.npz` for the builds head; `scripts/fit_joint_refinement.py`, `make
refinement`): ridge maps from a character's shape (its joint points, each part's thickness about
its bone, its width and depth) onto its joint errors, fitted on the training characters in their
own and three other tessellations (builds: and one build cut from each). `HMCMethod` refines both
characters of a pair with them, or neither (a re-posed character, a rest further from the
template, a shape outside the fit's range: `joint_refinement`, `info["jointRefinement"]`). They
are numbers fitted to these weights: re-fit them after shipping new weights.
"""
    (WEIGHTS / "MODEL_CARD.md").write_text(card)
    print(json.dumps({"sha256": digest, "size_mb": size_mb, "best_val_pmd": meta.get("val_pmd")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
