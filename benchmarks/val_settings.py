"""Validation PMD of checkpoints under other weightless model settings (no training).

    python benchmarks/val_settings.py runs/hmc_default/best.pt runs/ablation_wo_hr/best.pt \
        --set translation=fk --set root_travel=hip --set part_parents=rig

The weightless settings (``hmc_usd.model.hmc.WEIGHTLESS``: translation,
root_travel, part_parents, source_fit) change what the network's outputs are
turned into, not the network, so a checkpoint trained under one setting can
be scored under another.  ``part_parents=rig`` is the training rig's joint
tree (the one the joint cross-entropy pins the parts to).  Prints the same
number ``hmc-usd train`` logs: level-0 PMD ×10⁻² on the fixed validation pairs,
plus the reconstruction (S → S) PMD on the sources of the first 12 of them.

``--blend R`` (repeatable) also scores each checkpoint with the refinement
blend r (the weight of the coarser levels' handles, trained at 0.6) set to R:
a diagnostic of what each level contributes, not a setting to ship (r is not
weightless; the network was trained with its own).  r = 0 leaves the finest
level's handles alone, r = 1 the coarser levels' alone.

``--offset N`` scores the fixed validation pairs N … N + samples − 1 instead of the first
``samples``: ``--offset 24 --samples 96`` gives 96 pairs that no run's ``best.pt`` was
chosen on (training validates on the first 24).

``--joints-from K`` (repeatable) also scores each checkpoint with every
level's forward kinematics run through level K's joint points (the same rig
joints, estimated by each level's own regressor): a diagnostic of which
level's joint estimate is better, not a setting to ship.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from hmc_usd.model.checkpoint import load_model  # noqa: E402
from hmc_usd.model.hmc import WEIGHTLESS, parse_weightless  # noqa: E402
from hmc_usd.training.loop import TrainConfig, _levels, validate, validation_samples  # noqa: E402


def rig_parents() -> list:
    from hmc_usd.training.dataset import CharacterBank
    from hmc_usd.data.splits import characters

    bank = CharacterBank(characters("val", ("human",))[:1], skip_missing=True)
    return [int(p) for p in bank[bank.names[0]].parents]


def _share_joints(model, level):
    """Make ``model.encode`` hand every level level ``level``'s joint points (None: undo)."""
    model.__dict__.pop("encode", None)
    if level is None:
        return
    own = type(model).encode.__get__(model)

    def encode(levels):
        enc = own(levels)
        if enc.joints is not None and enc.joints[level] is not None:
            enc.joints = [enc.joints[level] if j is not None else None for j in enc.joints]
        return enc

    model.encode = encode


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoints", nargs="+")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help=f"a weightless setting ({', '.join(WEIGHTLESS)})")
    ap.add_argument("--samples", type=int, default=24)
    ap.add_argument("--offset", type=int, default=0, help="skip the first N fixed validation pairs")
    ap.add_argument("--blend", type=float, action="append", default=[], metavar="R",
                    help="also score with the refinement blend r = R (diagnostic)")
    ap.add_argument("--joints-from", type=int, action="append", default=[], metavar="K",
                    help="also score with every level's FK through level K's joint points (diagnostic)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    try:
        overrides = parse_weightless(args.set)
    except ValueError as exc:
        ap.error(str(exc))
    if args.offset < 0 or args.samples < 1:
        ap.error("--offset must be >= 0 and --samples >= 1")
    bad = [b for b in args.blend if not 0.0 <= b <= 1.0]
    if bad:
        ap.error(f"--blend must be in [0, 1], got {bad[0]}")
    if overrides.get("part_parents") == "rig":
        overrides["part_parents"] = rig_parents()
    val = None
    for path in args.checkpoints:
        model, meta = load_model(path, overrides=overrides)
        if val is None:
            bank, val = validation_samples(TrainConfig.from_dict(meta["train_config"]), args.offset + args.samples)
            val = val[args.offset:]
        trained_r = model.config.r
        for blend, joints_from in [(None, None)] + [(b, None) for b in args.blend] + [(None, k) for k in args.joints_from]:
            model.config.r = trained_r if blend is None else blend
            if joints_from is not None and not 0 <= joints_from <= model.config.levels:
                print(f"{path}: --joints-from {joints_from} skipped (levels 0..{model.config.levels})")
                continue
            _share_joints(model, joints_from)
            with torch.no_grad():
                ret = validate(model, bank, val)
                rec = []
                for s in val[:12]:
                    lev = _levels(model, bank, s["source"])
                    out = model(lev, s["source_posed"], lev)
                    rec.append(float((out.levels[0].vertices - s["source_posed"]).norm(dim=-1).mean()))
            tag = ("" if blend is None else f" r={blend:g}") + ("" if joints_from is None else f" joints from level {joints_from}")
            print(f"{path} step {meta.get('step')}{tag}: val ret. {100 * ret:.2f}  rec. {100 * np.mean(rec):.2f}",
                  flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
