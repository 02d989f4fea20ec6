"""Training loop of HMC (paper §3.4): seeded, resumable, logged, validated.

``hmc-usd train --config CONFIG.json -o DIR`` runs :func:`train`.  DIR gets

* ``last.pt`` — model + optimizer + step, written every ``checkpoint_every`` steps
  (atomically; ``--resume`` continues from it),
* ``best.pt`` — the checkpoint with the lowest validation PMD so far,
* ``log.csv`` — one row per step (loss terms, learning rate, seconds),
  ``val.csv`` — one row per validation, ``loss.png`` — both plotted,
* ``config.json`` — the full configuration used.

A training step draws ``batch`` samples (each a character pair sharing
``poses_per_sample`` poses) and accumulates their gradients; characters have
different vertex counts, so each sample is its own graph (the pair's rest
encodings are computed once for all its poses).  Paired and self samples use
:func:`hmc_usd.model.losses.hmc_loss`; unpaired samples use the cycle loss; rest
samples (two characters, no poses) only the joint terms (``joint_ce``, ``joint_l2``,
``joint_pair``), which makes a joint-head fit about as cheap as the rest encodings.
The validation PMD is the mean over target vertices of ‖pred − GT‖₂ at the
working level, in unit-height units, on a fixed set of validation samples.
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..model.checkpoint import _state_problem, read_checkpoint, save_checkpoint
from ..model.hmc import HMC, HMCConfig, config_from_dict, weightless_fields
from ..model.losses import (LossWeights, cycle_loss, edge_length_loss, hmc_loss, joint_pair_loss,
                            joint_position_loss, skinning_joint_ce)


@dataclass
class TrainConfig:
    """Everything that defines a training run (stored in ``config.json`` and checkpoints)."""

    model: dict = field(default_factory=dict)  # HMCConfig fields
    loss: dict = field(default_factory=dict)  # LossWeights fields
    steps: int = 6000
    batch: int = 2
    poses_per_sample: int = 4
    lr: float = 5e-4
    lr_min: float = 2e-5
    warmup: int = 100
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    cycle_weight: float = 0.5
    joint_ce: float = 0.0  # weight of losses.skinning_joint_ce (part j <-> rig joint j); 0 = paper losses only
    joint_l2: float = 0.0  # weight of losses.joint_position_loss (needs model.joint_regressor and the shared rig)
    joint_pair: float = 0.0  # weight of losses.joint_pair_loss on the two characters of each sample (same needs)
    freeze: tuple = ()  # sub-networks kept as initialised, e.g. ("enc", "dec") = pose encoder and decoder
    kinds: tuple = ("paired", "self", "unpaired")  # training.dataset.KINDS; "rest" samples train the joint terms only
    kind_weights: tuple = (0.7, 0.15, 0.15)
    character_kinds: tuple = ("human", "stylized")
    variants: tuple = ()  # training.dataset.VARIANTS drawn for sources and targets (training and validation)
    variant_weights: tuple = ()  # probability of each variant per side; empty = 0.2 each
    variant_versions: int = 8  # distinct versions per (character, variant), built on first use (~1 s each)
    variant_kinds: dict = field(default_factory=dict)  # {variant: [kinds]} where it is drawn; default every kind
    val_every: int = 250
    val_samples: int = 24
    checkpoint_every: int = 50
    seed: int = 0
    threads: int = 1  # measured: 2 threads on the shared 2-core machine ran a step 7-10x slower
    max_minutes: float | None = None
    working_vertices: int = 2500
    ratio: float = 0.6
    eps: float = 0.01
    skip_missing: bool = True

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        return config_from_dict(cls, d, "training", ("kinds", "kind_weights", "character_kinds", "freeze",
                                                         "variants", "variant_weights"))

    def to_dict(self) -> dict:
        d = asdict(self)
        for key in ("kinds", "kind_weights", "character_kinds", "freeze", "variants", "variant_weights"):
            d[key] = list(d[key])
        return d


def learning_rate(cfg: TrainConfig, step: int) -> float:
    """Linear warm-up then cosine decay from ``lr`` to ``lr_min``."""
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    x = min(1.0, (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup))
    return cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1 + math.cos(math.pi * x))


def _joints_per_level(levels, weights: torch.Tensor) -> list:
    """Ground-truth joint skinning (N_k, J) at every level: pooled down with A."""
    out = [weights]
    for k in range(len(levels) - 1):
        out.append(levels[k].a @ out[-1])
    return out


def _levels(model: HMC, bank, name: str) -> list:
    """The character's cached level tensors, cut to the model's K + 1 levels (K = 0 uses level 0 only)."""
    levels = bank.graph_levels(name)
    if len(levels) < model.n_levels and getattr(bank, "deeper_levels", False):
        levels = bank.graph_levels(name, k_levels=model.config.levels)  # rebuilt deeper, once
    if len(levels) < model.n_levels:
        raise ValueError(f"{name}: cached hierarchy has {len(levels)} levels, the model needs {model.n_levels}")
    return levels[: model.n_levels]


def _rig_joints(bank, name: str, count: int) -> torch.Tensor:
    """The character's first ``count`` bind joint heads in its normalised frame: (1, count, 3)."""
    ch = bank[name]
    heads = bank.norm[name].apply(np.asarray(ch.bind_world, np.float64)[:count, :3, 3])
    return torch.as_tensor(heads, dtype=torch.float32)[None]


def sample_loss(model: HMC, bank, sample: dict, progress: float, cfg: TrainConfig, lw: LossWeights):
    """Loss of one sample; returns (scalar, dict of floats)."""
    s_levels = _levels(model, bank, sample["source"])
    t_levels = _levels(model, bank, sample["target"])
    src = model.encode(s_levels)
    tgt = src if sample["target"] == sample["source"] else model.encode(t_levels)
    pose = sample["source_posed"]
    rest = sample["kind"] == "rest"  # rest meshes only: the joint terms alone
    if rest or sample["target_posed"] is not None:
        if not rest or cfg.joint_ce > 0:
            js = _joints_per_level(s_levels, sample["source_weights"])
            jt = _joints_per_level(t_levels, sample["target_weights"])
        if rest:
            loss, terms = torch.zeros(()), {}
        else:
            out = model.retarget(src, pose, tgt)
            loss, terms = hmc_loss(model, out, src, tgt, sample["target_posed"], progress, lw,
                                   joints_source=js, joints_target=jt)
            terms = {k: float(v) for k, v in terms.items()}
        if cfg.joint_ce > 0:
            ce = sum(skinning_joint_ce(w, j) for enc, joints in ((src, js), (tgt, jt))
                     for w, j in zip(enc.weights, joints) if w is not None)
            loss = loss + cfg.joint_ce * ce
            terms["joint_ce"] = float(ce.detach())
        count = len(model.config.part_parents)
        if cfg.joint_l2 > 0:
            jl = sum(joint_position_loss(q, _rig_joints(bank, sample[role], count))
                     for role, enc in (("source", src), ("target", tgt)) for q in enc.joints if q is not None)
            loss = loss + cfg.joint_l2 * jl
            terms["joint_l2"] = float(jl.detach())
        if cfg.joint_pair > 0 and sample["target"] != sample["source"]:
            rig_s, rig_t = _rig_joints(bank, sample["source"], count), _rig_joints(bank, sample["target"], count)
            jp = sum(joint_pair_loss(qs, rig_s, qt, rig_t)
                     for qs, qt in zip(src.joints, tgt.joints) if qs is not None)
            loss = loss + cfg.joint_pair * jp
            terms["joint_pair"] = float(jp.detach())
        if rest and not loss.requires_grad:
            raise ValueError("'rest' samples: none of the joint terms reaches a trained sub-network "
                             "(joint_l2 / joint_pair train joint_head, joint_ce trains skin; check freeze)")
        terms["total"] = float(loss.detach())
        return loss, terms
    # Unpaired: S -> T -> S must give the source poses back (paper eq. 10, one direction).
    poses = model.pose_pyramid(s_levels, pose)
    cyc = cycle_loss(model, src, poses, tgt)
    there = model.retarget(src, poses, tgt)
    rig = sum(edge_length_loss(o.vertices, t_levels[k]) for k, o in enumerate(there.levels))
    loss = cfg.cycle_weight * cyc + lw.rigidity * rig
    return loss, {"cycle": float(cyc.detach()), "rig_unpaired": float(rig.detach()), "total": float(loss.detach())}


@torch.no_grad()
def validate(model: HMC, bank, samples: list) -> float:
    """Mean level-0 PMD (unit-height units) over fixed paired/self samples."""
    model.eval()
    errs = []
    for s in samples:
        if s["target_posed"] is None:
            continue
        out = model(_levels(model, bank, s["source"]), s["source_posed"], _levels(model, bank, s["target"]))
        errs.append(float((out.levels[0].vertices - s["target_posed"]).norm(dim=-1).mean()))
    model.train()
    return float(np.mean(errs)) if errs else float("nan")


def _variant_args(cfg: TrainConfig) -> dict:
    """RetargetSamples' variant keywords for ``cfg`` (none when it draws no variants)."""
    if not cfg.variants:
        return {}
    return {"variants": tuple(cfg.variants), "variant_weights": tuple(cfg.variant_weights) or None,
            "variant_versions": cfg.variant_versions,
            "variant_kinds": {k: tuple(v) for k, v in cfg.variant_kinds.items()} or None}


def validation_samples(cfg: TrainConfig, count: int | None = None):
    """The fixed paired validation samples ``hmc-usd train`` scores: ``(bank, samples)``."""
    from .dataset import RetargetSamples

    ds = RetargetSamples("val", seed=cfg.seed, kinds=("paired",), kind_weights=(1.0,),
                         character_kinds=cfg.character_kinds, poses_per_sample=cfg.poses_per_sample,
                         target_vertices=cfg.working_vertices, skip_missing=cfg.skip_missing,
                         **_variant_args(cfg))
    return ds.bank, ds.fixed(cfg.val_samples if count is None else count)


def _plot(out_dir: Path) -> None:
    """``OUT/loss.png`` from the logs; skipped when matplotlib is not installed (the logs are the record)."""
    try:
        import matplotlib
    except ImportError:
        return

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log = np.genfromtxt(out_dir / "log.csv", delimiter=",", names=True)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    if log.size > 1:
        total = log["total"]
        k = max(1, len(total) // 50)
        smooth = np.convolve(total, np.ones(k) / k, mode="valid")
        axes[0].semilogy(log["step"], total, alpha=0.3, lw=0.5)
        axes[0].semilogy(log["step"][k - 1:], smooth)
    axes[0].set_title("training loss")
    axes[0].set_xlabel("step")
    if (out_dir / "val.csv").is_file():
        val = np.genfromtxt(out_dir / "val.csv", delimiter=",", names=True)
        if val.size:
            val = np.atleast_1d(val)
            axes[1].plot(val["step"], 100 * val["val_pmd"], marker="o")
    axes[1].set_title("validation PMD (x1e-2)")
    axes[1].set_xlabel("step")
    fig.tight_layout()
    fig.savefig(out_dir / "loss.png", dpi=90)
    plt.close(fig)


def _truncate_logs(out_dir: Path, step: int) -> None:
    """Drop log rows written after the checkpoint we resume from (they are redone)."""
    for name in ("log.csv", "val.csv"):
        path = out_dir / name
        if not path.is_file():
            continue
        lines = path.read_text().splitlines(keepends=True)
        keep = lines[:1] + [ln for ln in lines[1:] if ln.strip() and float(ln.split(",")[0]) <= step]
        path.write_text("".join(keep))


LOG_FIELDS = ["step", "seconds", "lr", "total", "vert0", "vert1", "trans0", "trans1", "rig0", "rig1", "skin",
              "joint_ce", "joint_l2", "joint_pair", "cycle", "rig_unpaired"]


#: Settings that add zero-initialised modules (``--init`` from a checkpoint without them starts them fresh).
ADDITIVE = {"joint_regressor": "joint_head."}


def trainable_parameters(model: HMC, freeze=()) -> list:
    """Parameters left to train: ``freeze`` names sub-networks of every layer (``skin``, ``enc``,
    ``dec``, ``joint_head``); theirs get ``requires_grad=False``."""
    known = {name.split(".")[2] for name, _ in model.named_parameters() if name.startswith("layers.")}
    unknown = sorted(set(freeze) - known)
    if unknown:
        raise ValueError(f"freeze: no sub-network {', '.join(unknown)} (the model has {', '.join(sorted(known))})")
    out = []
    for name, p in model.named_parameters():
        frozen = name.startswith("layers.") and name.split(".")[2] in freeze
        p.requires_grad_(not frozen)
        if not frozen:
            out.append(p)
    return out


#: Ablation switches a fine-tuning run may change on a checkpoint's weights: ``refine`` (either way) keeps
#: every weight; ``hr`` True → False keeps the coarsest level's layer (the only one w/o HR has), which may
#: then sit at another depth (``levels``); ``hr`` False → True is refused (no fine layers to start from).
ABLATION_INIT = ("refine", "hr")


def _load_init(model: HMC, payload: dict, path) -> None:
    """Start from a checkpoint's weights: same config up to its :func:`~hmc_usd.model.hmc.weightless_fields`
    (and :data:`ABLATION_INIT`)."""
    mine = model.config.to_dict()
    theirs = {**HMCConfig().to_dict(), **payload["config"]}  # fields added since it was written
    added = {k for k in ADDITIVE if mine.get(k) and not theirs.get(k)}
    if theirs["hr"] is False and mine["hr"] is True:
        raise ValueError(f"{path}: a model without HR has no fine-level layers to start the full model from")
    coarse_only = theirs["hr"] and not mine["hr"]
    free = {*weightless_fields(theirs), *added, *ABLATION_INIT, *(("levels",) if coarse_only else ())}
    differ = sorted(k for k in set(theirs) | set(mine) if k not in free and theirs.get(k) != mine.get(k))
    if differ:
        raise ValueError(f"{path}: its model config differs from the training config's in {', '.join(differ)}")
    state = payload["state_dict"]
    if coarse_only:
        coarse = f"layers.{theirs['levels']}."
        state = {"layers.0." + k[len(coarse):]: v for k, v in state.items() if k.startswith(coarse)}
    try:
        missing, unexpected = model.load_state_dict(state, strict=not added)
    except RuntimeError as exc:  # wrongly shaped tensors
        raise ValueError(f"{path}: state dict does not fit the model ({_state_problem(exc)})") from None
    fresh = tuple(ADDITIVE[k] for k in added)
    bad = [k for k in missing if not any(f in k for f in fresh)] + list(unexpected)
    if bad:
        raise ValueError(f"{path}: state dict does not fit the model ({', '.join(bad[:3])} ...)")


def check_init(cfg: TrainConfig, init) -> None:
    """Refuse an ``--init`` checkpoint before any data is read or written: unreadable or malformed
    (:func:`~hmc_usd.model.checkpoint.read_checkpoint`), or a model config that ``cfg`` cannot start from
    (:func:`_load_init`).  Raises BadInputError naming the file."""
    from ..errors import BadInputError

    model = HMC(HMCConfig.from_dict(cfg.model))
    try:
        _load_init(model, read_checkpoint(init), init)
    except ValueError as exc:
        raise BadInputError(f"--init {' '.join(str(exc).split())}") from None


def _resume_from(model: HMC, opt, last: Path) -> dict:
    """Load ``last`` (a ``last.pt`` this loop wrote) into ``model`` and ``opt``; returns its payload.

    A checkpoint without optimizer state or step (a ``best.pt``, shipped weights) or one whose
    tensors do not fit the run's config is a BadInputError naming it, in one line."""
    from ..errors import BadInputError

    payload = read_checkpoint(last)
    step = payload.get("meta", {}).get("step")
    if not isinstance(payload.get("optimizer"), dict) or not isinstance(step, int) or isinstance(step, bool):
        raise BadInputError(f"{last}: holds no optimizer state and step, so a run cannot resume from it (a best.pt "
                            "or a weights file?); resume needs the last.pt a run wrote, or start a new run from "
                            "these weights with --init")
    try:
        model.load_state_dict(payload["state_dict"])
    except RuntimeError as exc:
        raise BadInputError(f"{last}: does not fit this run's model config ({_state_problem(exc)}); resume with "
                            f"the config the run started with ({last.parent / 'config.json'})") from None
    try:
        opt.load_state_dict(payload["optimizer"])
    except (ValueError, KeyError, TypeError, RuntimeError) as exc:
        reason = " ".join(str(exc).split())[:160] or type(exc).__name__
        raise BadInputError(f"{last}: its optimizer state does not fit this run ({reason}); resume with the config "
                            f"the run started with ({last.parent / 'config.json'}), same freeze") from None
    return payload


def check_resume(cfg: TrainConfig, out_dir) -> None:
    """``--resume``: refuse ``OUT/last.pt`` before any data is read when the run could not continue
    from it (see :func:`_resume_from`); nothing to check when there is none (a new run starts)."""
    last = Path(out_dir) / "last.pt"
    if not last.is_file():
        return
    model = HMC(HMCConfig.from_dict(cfg.model))
    opt = torch.optim.AdamW(trainable_parameters(model, cfg.freeze), lr=cfg.lr, weight_decay=cfg.weight_decay)
    _resume_from(model, opt, last)


def train(cfg: TrainConfig, out_dir, resume: bool = False, dataset=None, val_set=None, progress=True,
          init=None) -> dict:
    """Run (or continue) a training run; returns a summary dict (see :func:`_train`).

    torch's thread count is set to ``cfg.threads`` for the run and restored afterwards.
    """
    threads = torch.get_num_threads()
    try:
        return _train(cfg, out_dir, resume, dataset, val_set, progress, init)
    finally:
        torch.set_num_threads(threads)


def _train(cfg: TrainConfig, out_dir, resume: bool = False, dataset=None, val_set=None, progress=True,
          init=None) -> dict:
    """Run (or continue) a training run; returns a summary dict.

    dataset : an object with ``.bank`` and ``.batches(batch_size, seed)`` (default:
        :class:`hmc_usd.training.dataset.RetargetSamples` on the train split).
    val_set : list of validation samples (default: a fixed set from the val split).
    init : checkpoint path whose weights start a new run (fine-tuning); they are validated first
        (``val.csv`` step 0) and are ``best.pt`` until a step beats them.
    """
    out_dir = Path(out_dir)
    torch.set_num_threads(max(1, int(cfg.threads)))
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    if dataset is None:
        from .dataset import RetargetSamples

        common = dict(kinds=cfg.kinds, kind_weights=cfg.kind_weights, character_kinds=cfg.character_kinds,
                      poses_per_sample=cfg.poses_per_sample, target_vertices=cfg.working_vertices,
                      skip_missing=cfg.skip_missing, **_variant_args(cfg))
        dataset = RetargetSamples("train", seed=cfg.seed, **common)
        if val_set is None:
            val_bank, val_set = validation_samples(cfg)
        else:
            val_bank = dataset.bank
    else:
        val_bank = getattr(dataset, "val_bank", dataset.bank)
        val_set = val_set or []

    model = HMC(HMCConfig.from_dict(cfg.model))
    for name in ("joint_l2", "joint_pair"):
        if getattr(cfg, name) > 0 and not model.config.joint_regressor:
            raise ValueError(f"{name} > 0 needs model.joint_regressor (and part_parents)")
    joint_terms = cfg.joint_ce > 0 or cfg.joint_l2 > 0 or cfg.joint_pair > 0
    if joint_terms and not getattr(dataset, "shared_rig", True):
        # part j <-> joint j only holds for the training rig; a studio rig's joint order would scramble it
        raise ValueError("joint_ce / joint_l2 / joint_pair need the training rig's joints; this dataset has its "
                         "own rigs (set them to 0)")
    if "rest" in cfg.kinds and not joint_terms:
        raise ValueError("'rest' samples train only the joint terms: set joint_l2, joint_pair or joint_ce above 0")
    if init is not None and not (resume and (out_dir / "last.pt").is_file()):
        payload = read_checkpoint(init)
        _load_init(model, payload, init)
    opt = torch.optim.AdamW(trainable_parameters(model, cfg.freeze), lr=cfg.lr, weight_decay=cfg.weight_decay)
    lw = LossWeights(**cfg.loss)
    step, best, elapsed = 0, float("inf"), 0.0
    last = out_dir / "last.pt"
    if resume and last.is_file():
        payload = _resume_from(model, opt, last)
        step = int(payload["meta"]["step"])
        best = float(payload["meta"].get("best_val_pmd", float("inf")))
        elapsed = float(payload["meta"].get("seconds", 0.0))
        _truncate_logs(out_dir, step)
    elif not resume:
        for name in ("log.csv", "val.csv"):
            (out_dir / name).unlink(missing_ok=True)
    out_dir.mkdir(parents=True, exist_ok=True)  # after every check: a refused run writes nothing
    (out_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))

    def meta(extra=None):
        d = {"step": step, "seconds": elapsed, "best_val_pmd": best, "working_vertices": cfg.working_vertices,
             "ratio": cfg.ratio, "eps": cfg.eps, "train_config": cfg.to_dict(), "torch": str(torch.__version__)}
        d.update(extra or {})
        return d

    new_log = not (out_dir / "log.csv").is_file() or (out_dir / "log.csv").stat().st_size == 0
    log_fh = open(out_dir / "log.csv", "a", newline="")
    fields = LOG_FIELDS
    if not new_log:  # a run resumed across versions keeps its own columns
        with open(out_dir / "log.csv", newline="") as fh:
            fields = next(csv.reader(fh), LOG_FIELDS) or LOG_FIELDS
    log = csv.DictWriter(log_fh, fieldnames=fields, extrasaction="ignore", restval="")
    if new_log:
        log.writeheader()
        log_fh.flush()
    new_val = not (out_dir / "val.csv").is_file() or (out_dir / "val.csv").stat().st_size == 0
    val_fh = open(out_dir / "val.csv", "a", newline="")
    val_log = csv.writer(val_fh)
    if new_val:
        val_log.writerow(["step", "seconds", "val_pmd"])
        val_fh.flush()

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=step, unit="step", dynamic_ncols=True)
    if init is not None and step == 0 and val_set and new_val:  # (once: not again on a --resume without last.pt)
        # A fine-tune's best.pt is never worse on validation than the weights it started from.
        pmd = validate(model, val_bank, val_set)
        val_log.writerow([0, 0.0, pmd])
        val_fh.flush()
        if pmd < best:
            best = pmd
            save_checkpoint(out_dir / "best.pt", model, meta({"val_pmd": pmd}))
    batches = dataset.batches(cfg.batch, seed=cfg.seed * 1_000_003 + step)  # a fresh, seeded stream on resume
    model.train()
    try:
        while step < cfg.steps:
            t0 = time.perf_counter()
            lr = learning_rate(cfg, step)
            for g in opt.param_groups:
                g["lr"] = lr
            opt.zero_grad(set_to_none=True)
            terms_sum: dict = {}
            for sample in next(batches):
                loss, terms = sample_loss(model, dataset.bank, sample, step / cfg.steps, cfg, lw)
                (loss / cfg.batch).backward()
                for k, v in terms.items():
                    terms_sum[k] = terms_sum.get(k, 0.0) + v / cfg.batch
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            step += 1
            elapsed += time.perf_counter() - t0
            log.writerow({"step": step, "seconds": round(elapsed, 2), "lr": lr, **terms_sum})
            if bar:
                bar.update(1)
                bar.set_postfix(loss=f"{terms_sum.get('total', 0):.4f}", best=f"{100 * best:.2f}")
            # The budget counts training time across resumes (checkpointed as meta["seconds"]).
            stop = bool(cfg.max_minutes) and elapsed > 60 * cfg.max_minutes
            if step % cfg.val_every == 0 or step == cfg.steps or stop:
                pmd = validate(model, val_bank, val_set)
                val_log.writerow([step, round(elapsed, 1), pmd])
                val_fh.flush()
                if pmd < best:
                    best = pmd
                    save_checkpoint(out_dir / "best.pt", model, meta({"val_pmd": pmd}))
                log_fh.flush()
                _plot(out_dir)
            if step % cfg.checkpoint_every == 0 or step == cfg.steps or stop:
                save_checkpoint(last, model, meta(), extra={"optimizer": opt.state_dict()})
                log_fh.flush()
            if stop:
                break
    finally:
        log_fh.close()
        val_fh.close()
        if bar:
            bar.close()
    return {"step": step, "seconds": elapsed, "best_val_pmd": best, "out": str(out_dir)}
