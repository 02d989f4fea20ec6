"""Package a fine-tuning run's skinning and joint heads as the shipped builds head.

    python scripts/ship_builds_head.py runs/hmc_mix [--checkpoint best.pt] [--command "..."]

The run must have started from the shipped default weights with the pose encoders and decoders
frozen (``freeze: ["enc", "dec"]``, e.g. ``configs/hmc_mix.json``): only its ``skin`` and
``joint_head`` sub-networks may differ from ``hmc_default.pt``'s, so
:func:`hmc_usd.model.checkpoint.builds_head` can use them beside the default model.  Writes
``hmc_usd/model/weights/hmc_builds.pt`` (weights only) and ``hmc_builds.json`` (its SHA-256 and
how it was trained).
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

import torch

from hmc_usd.model.checkpoint import BUILDS_PARTS, load_default, load_model, save_checkpoint

WEIGHTS = Path(__file__).resolve().parents[1] / "hmc_usd" / "model" / "weights"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--checkpoint", default="best.pt")
    ap.add_argument("--command", default="", help="the training command, as run (recorded)")
    args = ap.parse_args()
    model, meta = load_model(args.run / args.checkpoint)
    base, _ = load_default()
    mine, theirs = model.state_dict(), base.state_dict()
    changed = sorted({k.split(".")[2] for k in mine if not torch.equal(mine[k], theirs[k])})
    if set(changed) - set(BUILDS_PARTS):
        raise SystemExit(f"{args.run}: sub-networks {changed} differ from the default weights; "
                         f"only {BUILDS_PARTS} may (freeze enc and dec)")
    record_meta = {"name": "hmc_builds", "run": str(args.run), "checkpoint": args.checkpoint,
                   "step": meta.get("step"), "best_val_pmd": meta.get("best_val_pmd"),
                   "train_config": meta.get("train_config"), "seconds": meta.get("seconds")}
    digest = save_checkpoint(WEIGHTS / "hmc_builds.pt", model, record_meta)
    record = {"file": "hmc_builds.pt", "sha256": digest, "replaces": list(BUILDS_PARTS), "changed": changed,
              "command": args.command, "machine": platform.machine(), "torch": str(torch.__version__),
              **{k: v for k, v in record_meta.items() if k != "name"}}
    (WEIGHTS / "hmc_builds.json").write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
    print(f"wrote {WEIGHTS / 'hmc_builds.pt'} ({digest[:12]}…), changed: {', '.join(changed)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
