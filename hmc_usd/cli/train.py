"""``hmc-usd train``: train or fine-tune the HMC model."""

from __future__ import annotations

import json
from pathlib import Path

import click

from .options import output_opt, quiet_option


@click.command("train")
@click.option("--config", "config_path", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="Training config JSON (TrainConfig fields); default: the shipped default config.")
@output_opt(type=click.Path(file_okay=False, path_type=Path), required=True, aliases=("--out",),
            help="Run directory: checkpoints, logs, plots.")
@click.option("--resume", is_flag=True, help="Continue from OUTPUT/last.pt.")
@click.option("--steps", type=int, default=None, help="Override the number of steps.")
@click.option("--max-minutes", type=float, default=None, help="Stop (checkpointed) after this much wall time.")
@click.option("--threads", type=int, default=None, help="torch CPU threads.")
@click.option("--init", "init_path", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="Start from these weights (fine-tuning), e.g. the shipped default.")
@click.option("--data", "data_dir", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
              help="Fine-tune on your own animated UsdSkel characters in this folder (paired by joint names; "
                   "see hmc_usd/training/user_data.py) instead of the Anny/CMU cache; use with --init.")
@click.option("--holdout", type=click.FloatRange(0.0, 1.0, max_open=True), default=0.2, show_default=True,
              help="With --data: the last fraction of every animation, kept out of training and used for "
                   "validation (0: validate on training frames).")
@click.option("--mix-base", type=click.FloatRange(0.0, 1.0, max_open=True), default=0.0, show_default=True,
              help="With --data: draw this fraction of the samples from the base training data (the Anny/CMU "
                   "cache, `make data`), so the model does not forget the characters it was trained on.")
@click.option("--joint-map", "joint_map_path", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              default=None, help="With --data: a JSON object renaming joints ({\"mixamorig:Hips\": \"Hips\", ...}) "
                                 "so that rigs sharing a skeleton under other names are paired.")
@quiet_option("No progress bar (the final JSON summary still prints).")
def train_cmd(config_path, output, resume, steps, max_minutes, threads, init_path, data_dir, holdout, mix_base,
              joint_map_path, quiet):
    """Train HMC on the cached Anny/CMU data (build it first with `hmc-usd data build`).

    \b
    $ hmc-usd train --config configs/hmc_default.json -o runs/hmc_default
    $ hmc-usd train --config configs/hmc_default.json -o runs/hmc_default --resume
    $ hmc-usd train --config configs/fine_tune_user.json -o runs/mine \\
        --init hmc_usd/model/weights/hmc_default.pt --data studio_chars/ --mix-base 0.5
    """
    from ..errors import BadInputError
    from ..training.loop import TrainConfig, train

    out_dir = output
    if config_path:
        try:
            cfg = TrainConfig.from_dict(json.loads(config_path.read_text()))
        except (ValueError, TypeError, AttributeError) as exc:  # bad JSON, unknown key, wrong value type
            raise BadInputError(f"{config_path}: bad training config ({exc})") from None
    else:
        cfg = TrainConfig()
    if steps is not None:
        cfg.steps = steps
    if max_minutes is not None:
        cfg.max_minutes = max_minutes
    if threads is not None:
        cfg.threads = threads
    dataset = val = None
    if data_dir is None:
        given = [o for o in ("holdout", "mix_base", "joint_map_path")
                 if click.get_current_context().get_parameter_source(o) == click.core.ParameterSource.COMMANDLINE]
        if given:
            option = "--" + given[0].removesuffix("_path").replace("_", "-")
            raise BadInputError(f"{option} applies to a user library: it needs --data DIR")
    if data_dir is not None:
        from ..training.user_data import UserSamples

        if "rest" in cfg.kinds:
            raise BadInputError(f"{config_path}: 'rest' samples fit the joint heads to the training rig's joints; "
                                "they do not apply to --data (use configs/fine_tune_user.json)")

        joint_map = _read_joint_map(joint_map_path) if joint_map_path else None
        try:
            dataset = UserSamples(data_dir, target_vertices=cfg.working_vertices, seed=cfg.seed,
                                  poses_per_sample=cfg.poses_per_sample, holdout=holdout, joint_map=joint_map)
        except ValueError as exc:
            raise BadInputError(f"{data_dir}: {exc}") from None
        if mix_base > 0:
            dataset = _mixed(dataset, cfg, mix_base)
        val = dataset.fixed(min(cfg.val_samples, 8))
        user = getattr(dataset, "user", dataset)
        bare = [n for n in user.names if not len(user.rows[n][1])]
        if len(bare) == len(user.names):
            click.echo(f"hmc-usd train: no held-out frames in {data_dir} (--holdout {holdout:g}); "
                       "validation uses training frames", err=True)
        elif bare:
            click.echo(f"hmc-usd train: {', '.join(bare)}: too few frames to hold any out; "
                       "validation leaves them out", err=True)
        # Part j <-> joint j only holds for the training rig; a studio rig's joint order would scramble
        # the parts (and the part tree the FK translations use).
        cfg.joint_ce = 0.0
        cfg.joint_l2 = 0.0
        cfg.joint_pair = 0.0
        _record_user_data(out_dir, data_dir, user, mix_base, resume, joint_map_path)
    summary = train(cfg, out_dir, resume=resume, progress=not quiet, init=init_path, dataset=dataset, val_set=val)
    click.echo(json.dumps(summary))


def _read_joint_map(path: Path) -> dict:
    """``--joint-map``: a JSON object of joint name → shared name (one-line error otherwise)."""
    from ..errors import BadInputError

    try:
        mapping = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BadInputError(f"{path}: not a readable JSON joint map ({exc})") from None
    if not isinstance(mapping, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in mapping.items()):
        raise BadInputError(f"{path}: a joint map must be a JSON object of joint name -> shared name (strings)")
    return mapping


def _mixed(user, cfg, fraction: float):
    """``user`` mixed with the base training split (:class:`~hmc_usd.training.user_data.MixedSamples`)."""
    from ..training.dataset import RetargetSamples
    from ..training.user_data import MixedSamples
    from ..errors import BadInputError

    try:
        base = RetargetSamples("train", seed=cfg.seed, kinds=cfg.kinds, kind_weights=cfg.kind_weights,
                               character_kinds=cfg.character_kinds, poses_per_sample=cfg.poses_per_sample,
                               target_vertices=cfg.working_vertices, skip_missing=True)
    except (FileNotFoundError, ValueError) as exc:
        raise BadInputError(f"--mix-base needs the base training data (build it with `make data`): {exc}") from None
    return MixedSamples(user, base, fraction, seed=cfg.seed)


def _record_user_data(out_dir: Path, data_dir: Path, dataset, mix_base: float = 0.0, resume: bool = False,
                      joint_map_path: Path | None = None) -> None:
    """``OUTPUT/data.json``: the library and each character's training / held-out time codes,
    so a run can be evaluated on exactly the frames it never trained on.  A resumed run must
    keep the split it started with (else its held-out frames would have been trained on)."""
    from ..errors import BadInputError

    out_dir.mkdir(parents=True, exist_ok=True)
    chars = {}
    for name in dataset.names:
        meta = dataset.bank[name].meta
        train_times, holdout_times = dataset.split_times(name)
        chars[name] = {"file": meta["file"], "prim": meta["prim"], "train_times": train_times,
                       "holdout_times": holdout_times}
    record = {"data": str(data_dir.resolve()), "holdout": dataset.holdout, "mix_base": mix_base,
              "joint_map": str(joint_map_path.resolve()) if joint_map_path else None, "characters": chars}
    path = out_dir / "data.json"
    if resume and (out_dir / "last.pt").is_file() and path.is_file():
        before = json.loads(path.read_text())
        if before.get("characters") != chars:
            raise BadInputError(f"{path}: this run trained on another split of its library (other characters, "
                                "frames or --holdout); resume it with the same --data and --holdout")
        return
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(record, indent=2))
    tmp.replace(path)
