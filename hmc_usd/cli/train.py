"""``hmc-usd train``: train or fine-tune the HMC model."""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

import click

from .options import output_opt, quiet_option


@click.command("train")
@click.option("--config", "config_path", default=None, metavar="FILE|NAME",
              help="Training config JSON (TrainConfig fields), or the name of one shipped with the package "
                   "(e.g. fine_tune_user: configs/fine_tune_user.json); default: the shipped default config.")
@output_opt(type=click.Path(file_okay=False, path_type=Path), required=True, aliases=("--out",),
            help="Run directory: checkpoints, logs, plots.")
@click.option("--resume", is_flag=True, help="Continue from OUTPUT/last.pt.")
@click.option("--steps", type=int, default=None, help="Override the number of steps.")
@click.option("--max-minutes", type=float, default=None, help="Stop (checkpointed) after this much wall time.")
@click.option("--threads", type=int, default=None, help="torch CPU threads.")
@click.option("--init", "init_path", default=None, metavar="FILE|default",
              help="Start from these weights (fine-tuning); 'default': the shipped weights (checked against "
                   "their recorded SHA-256).")
@click.option("--data", "data_dir", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
              help="Fine-tune on your own animated UsdSkel characters in this folder (paired by joint names; "
                   "see hmc_usd/training/user_data.py) instead of the Anny/CMU cache; use with --init.")
@click.option("--holdout", type=click.FloatRange(0.0, 1.0, max_open=True), default=0.2, show_default=True,
              help="With --data: the last fraction of every animation, kept out of training and used for "
                   "validation (0: validate on training frames).")
@click.option("--mix-base", type=click.FloatRange(0.0, 1.0, max_open=True), default=0.0, show_default=True,
              help="With --data: draw this fraction of the samples from the base training data (the Anny/CMU "
                   "cache, `make data`), so the model does not forget the characters it was trained on.")
@click.option("--cross-rig", is_flag=True,
              help="With --data: also pair humanoids of different rigs, each target limb pointing where the "
                   "source's points (hmc_usd/training/real_pairs.py); without it only characters of one rig pair. "
                   "Experimental: a first run made unseen characters worse (docs/experiments.md).")
@click.option("--joint-map", "joint_map_path", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              default=None, help="With --data: a JSON object renaming joints ({\"mixamorig:Hips\": \"Hips\", ...}) "
                                 "so that rigs sharing a skeleton under other names are paired.")
@quiet_option("No progress bar (the final JSON summary still prints).")
def train_cmd(config_path, output, resume, steps, max_minutes, threads, init_path, data_dir, holdout, mix_base,
              joint_map_path, cross_rig, quiet):
    """Train HMC on the cached Anny/CMU data (build it first with `hmc-usd data build`).

    \b
    $ hmc-usd train --config configs/hmc_default.json -o runs/hmc_default
    $ hmc-usd train --config configs/hmc_default.json -o runs/hmc_default --resume
    $ hmc-usd train --config fine_tune_user --init default -o runs/mine \\
        --data studio_chars/ --mix-base 0.5

    A --config NAME is one of the package's configs (the repository's configs/, installed with it).
    """
    from ..errors import BadInputError
    from ..training.loop import TrainConfig, check_init, check_resume, train

    out_dir = output
    _check_run_dir(out_dir)
    if config_path:
        config_path = resolve_config(config_path)
        cfg = read_config(config_path)
    else:
        cfg = TrainConfig()
    if steps is not None:
        cfg.steps = steps
    if max_minutes is not None:
        cfg.max_minutes = max_minutes
    if threads is not None:
        cfg.threads = threads
    _check_model_config(cfg, config_path)
    # The checkpoints are checked before any data is read or anything written: a refused one leaves no
    # run folder, and its problem is not blamed on the library.
    if init_path is not None:
        init_path = resolve_init(init_path)
        if not (resume and (out_dir / "last.pt").is_file()):  # a resumed run continues from last.pt instead
            check_init(cfg, init_path)
    if resume:
        check_resume(cfg, out_dir)
    dataset = val = None
    if data_dir is None:
        given = [o for o in ("holdout", "mix_base", "joint_map_path", "cross_rig")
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
            if cross_rig:
                from ..training.real_pairs import CrossRigSamples

                dataset = CrossRigSamples(data_dir, target_vertices=cfg.working_vertices, seed=cfg.seed,
                                          poses_per_sample=cfg.poses_per_sample, holdout=holdout,
                                          joint_map=joint_map)
            else:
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
    from ..errors import user_data

    # the user's library is built into hierarchies lazily, inside training: its numeric errors name it
    with user_data(str(data_dir)) if data_dir is not None else contextlib.nullcontext():
        summary = train(cfg, out_dir, resume=resume, progress=not quiet, init=init_path, dataset=dataset, val_set=val)
    click.echo(json.dumps(summary))


def _check_run_dir(out_dir: Path) -> None:
    """``-o DIR``: a folder that can be written, or that can be made in a writable one (permission bits
    checked too: ``os.access`` is always true for root), refused before any work."""
    from ..atomic_io import writable_dir
    from ..errors import BadInputError

    if out_dir.exists():
        if not writable_dir(out_dir):
            raise BadInputError(f"{out_dir}: the run folder is not writable")
        return
    parent = out_dir.parent
    while not parent.exists() and parent != parent.parent:  # train makes the missing folders
        parent = parent.parent
    if not parent.is_dir() or not writable_dir(parent):
        raise BadInputError(f"{out_dir}: cannot make the run folder: {parent} is not a writable folder")


def read_config(path: Path):
    """A ``--config`` file as a :class:`~hmc_usd.training.loop.TrainConfig`; anything unusable (unreadable,
    not JSON, nested too deeply to parse, unknown keys, wrong value types) is one BadInputError naming it."""
    from ..errors import BadInputError
    from ..training.loop import TrainConfig

    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise BadInputError(f"{path}: cannot read the training config ({getattr(exc, 'strerror', None) or exc})") \
            from None
    try:
        return TrainConfig.from_dict(json.loads(text))
    except RecursionError:  # json's parser recurses per level: a hostile file nests thousands deep
        raise BadInputError(f"{path}: bad training config (nested too deeply to parse)") from None
    except (ValueError, TypeError, AttributeError) as exc:  # bad JSON, unknown key, wrong value type
        raise BadInputError(f"{path}: bad training config ({' '.join(str(exc).split())[:300]})") from None


def _check_model_config(cfg, config_path) -> None:
    """The config's ``model`` section builds a model (else one line naming the config, not the library)."""
    from ..errors import BadInputError
    from ..model.hmc import HMC, HMCConfig

    try:
        HMC(HMCConfig.from_dict(cfg.model))  # the values are checked where the network is built
    except (ValueError, TypeError, AttributeError, RecursionError) as exc:
        name = config_path or "the default training config"
        raise BadInputError(f"{name}: bad model config ({' '.join(str(exc).split())[:300]})") from None


def config_dirs() -> list[Path]:
    """Where ``--config NAME`` looks: the configs installed in the package (``hmc_usd/configs``,
    mapped from the repository's ``configs/`` in a wheel), then a checkout's ``configs/``."""
    package = Path(__file__).resolve().parents[1]
    return [d for d in (package / "configs", package.parent / "configs") if d.is_dir()]


def shipped_configs() -> list[str]:
    """Names of the configs ``--config NAME`` accepts, sorted."""
    return sorted({p.stem for d in config_dirs() for p in d.glob("*.json")})


def resolve_config(value: str) -> Path:
    """``--config``: an existing file, else the name of a shipped config (with or without ``.json``)."""
    from ..errors import BadInputError

    path = Path(value)
    if path.is_file():
        return path
    if path.exists():
        raise BadInputError(f"--config {value}: not a file")
    name = path.name.removesuffix(".json")
    if path.parent == Path(".") or path.parent.name == "configs":  # a bare name, or configs/NAME.json
        for d in config_dirs():
            if (d / f"{name}.json").is_file():
                return d / f"{name}.json"
    raise BadInputError(f"--config {value}: no such file, nor a shipped config "
                        f"(one of: {', '.join(shipped_configs()) or 'none installed'})")


def resolve_init(value: str) -> Path:
    """``--init``: an existing checkpoint file, or ``default`` (the shipped weights, checksum verified)."""
    from ..errors import BadInputError
    from ..model.checkpoint import default_paths, sha256

    if value.strip().lower() == "default" and not Path(value).is_file():
        weights, record = default_paths()
        if not (weights.is_file() and record.is_file()):
            raise BadInputError(f"--init default: the shipped weights are not installed ({weights})")
        if sha256(weights) != json.loads(record.read_text())["sha256"]:
            raise BadInputError(f"--init default: {weights} does not match its recorded SHA-256 ({record})")
        return weights
    path = Path(value)
    if not path.is_file():
        raise BadInputError(f"--init {value}: no such checkpoint file (or 'default' for the shipped weights)")
    return path


def _read_joint_map(path: Path) -> dict:
    """``--joint-map``: a JSON object of joint name → shared name (one-line error otherwise)."""
    import os
    import stat

    from ..errors import BadInputError

    if not stat.S_ISREG(os.stat(path).st_mode):  # a FIFO would block the read
        raise BadInputError(f"{path}: a joint map must be a regular JSON file")
    try:
        mapping = json.loads(path.read_text())
    except RecursionError:
        raise BadInputError(f"{path}: not a readable JSON joint map (nested too deeply)") from None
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
        from ..data.characters import default_cache_dir

        raise BadInputError(f"--mix-base needs the base training data in {default_cache_dir()} (build it with "
                            f"`make data`, or `hmc-usd data build` with $HMC_DATA_DIR set): {exc}") from None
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
