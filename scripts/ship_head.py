"""Package a fine-tuning run's skinning and joint heads as a shipped head (builds or rest).

    python scripts/ship_head.py builds runs/hmc_mix [--checkpoint best.pt] [--command "..."]
    python scripts/ship_head.py rest runs/hmc_rest --checkpoint last.pt [--command "..."]

The run must have started from the shipped default weights with the pose encoders and decoders
frozen (``freeze: ["enc", "dec"]``, e.g. ``configs/hmc_mix.json``, ``configs/hmc_rest.json``):
only its ``skin`` and ``joint_head`` sub-networks may differ from ``hmc_default.pt``'s, so
:func:`hmc_usd.model.checkpoint.load_head` can use them beside the default model.  Writes
``hmc_usd/model/weights/<stem>.pt`` (weights only) and ``<stem>.json`` (its SHA-256 and how it
was trained), the stem being :data:`hmc_usd.model.records.HEADS`' for the kind.
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

import torch

from hmc_usd.model.checkpoint import HEAD_PARTS, HEADS, load_default, load_model, save_checkpoint

WEIGHTS = Path(__file__).resolve().parents[1] / "hmc_usd" / "model" / "weights"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("kind", choices=sorted(HEADS))
    ap.add_argument("run", type=Path)
    ap.add_argument("--checkpoint", default="best.pt")
    ap.add_argument("--command", default="", help="the training command, as run (recorded)")
    args = ap.parse_args()
    stem = HEADS[args.kind]
    model, meta = load_model(args.run / args.checkpoint)
    base, _ = load_default()
    mine, theirs = model.state_dict(), base.state_dict()
    changed = sorted({k.split(".")[2] for k in mine if not torch.equal(mine[k], theirs[k])})
    if set(changed) - set(HEAD_PARTS):
        raise SystemExit(f"{args.run}: sub-networks {changed} differ from the default weights; "
                         f"only {HEAD_PARTS} may (freeze enc and dec)")
    record_meta = {"name": stem, "run": str(args.run), "checkpoint": args.checkpoint,
                   "step": meta.get("step"), "best_val_pmd": meta.get("best_val_pmd"),
                   "train_config": meta.get("train_config"), "seconds": meta.get("seconds")}
    digest = save_checkpoint(WEIGHTS / f"{stem}.pt", model, record_meta)
    record = {"file": f"{stem}.pt", "sha256": digest, "replaces": list(HEAD_PARTS), "changed": changed,
              "command": args.command, "machine": platform.machine(), "torch": str(torch.__version__),
              **{k: v for k, v in record_meta.items() if k != "name"}}
    (WEIGHTS / f"{stem}.json").write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
    print(f"wrote {WEIGHTS / (stem + '.pt')} ({digest[:12]}…), changed: {', '.join(changed)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
