"""The training loop on toy tubes: checkpoints, logs, validation, resume, init."""

from __future__ import annotations

import csv

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from hmc_usd.model.checkpoint import load_model  # noqa: E402
from hmc_usd.model.graph_tensors import build_levels  # noqa: E402
from toy import bend, toy_character  # noqa: E402
from hmc_usd.training.loop import TrainConfig, train, validate  # noqa: E402

TINY = {"levels": 1, "parts": 4, "code_dim": 8, "widths": [8, 8, 8], "hidden": 16, "decoder_hidden": 16,
        "part_embed": 2}


class ToyBank:
    def __init__(self):
        self.levels = {
            "thin": build_levels([toy_character(((12, 14), (8, 10)), radius=0.10)]),
            "wide": build_levels([toy_character(((14, 12), (9, 8)), radius=0.22)]),
        }

    def graph_levels(self, name):
        return self.levels[name]


class ToySamples:
    """Paired / unpaired tube samples sharing a bend angle (the same pose)."""

    def __init__(self, kinds=("paired", "unpaired")):
        self.bank = ToyBank()
        self.kinds = kinds

    def sample(self, rng, kind=None):
        kind = kind or self.kinds[int(rng.integers(len(self.kinds)))]
        src, tgt = ("thin", "wide") if rng.random() < 0.5 else ("wide", "thin")
        angles = rng.uniform(-1.0, 1.0, size=2)

        def posed(name):
            rest = self.bank.levels[name][0].rest.double().numpy()
            return torch.tensor(np.stack([bend(rest, a) for a in angles]), dtype=torch.float32)

        def joints(name):
            y = self.bank.levels[name][0].rest[:, 1:2]
            w = torch.sigmoid(20 * y)
            return torch.cat([1 - w, w], dim=1)

        if kind == "rest":
            return {"kind": kind, "source": src, "target": tgt, "source_posed": None, "target_posed": None,
                    "source_weights": joints(src), "target_weights": joints(tgt)}
        return {"kind": kind, "source": src, "target": tgt, "source_posed": posed(src),
                "target_posed": posed(tgt) if kind == "paired" else None,
                "source_weights": joints(src), "target_weights": joints(tgt)}

    def batches(self, batch_size, seed=0):
        rng = np.random.default_rng(seed)
        while True:
            yield [self.sample(rng) for _ in range(batch_size)]


def _rows(path):
    return list(csv.DictReader(open(path)))


def best_state(run):
    return load_model(run / "best.pt")[0].state_dict()


def test_train_checkpoints_logs_and_resumes(tmp_path):
    data = ToySamples()
    val = [data.sample(np.random.default_rng(7), "paired") for _ in range(2)]
    cfg = TrainConfig(model=TINY, steps=4, batch=2, val_every=2, checkpoint_every=2, warmup=1)
    out = train(cfg, tmp_path, dataset=data, val_set=val, progress=False)
    assert out["step"] == 4
    for name in ("last.pt", "best.pt", "log.csv", "val.csv", "loss.png", "config.json"):
        assert (tmp_path / name).is_file(), name
    assert [int(r["step"]) for r in _rows(tmp_path / "log.csv")] == [1, 2, 3, 4]
    assert len(_rows(tmp_path / "val.csv")) == 2
    assert all(np.isfinite(float(r["val_pmd"])) for r in _rows(tmp_path / "val.csv"))
    model, meta = load_model(tmp_path / "best.pt")
    assert meta["working_vertices"] == cfg.working_vertices and model.config.parts == 4

    cfg.steps = 6
    out = train(cfg, tmp_path, resume=True, dataset=data, val_set=val, progress=False)
    assert out["step"] == 6
    assert [int(r["step"]) for r in _rows(tmp_path / "log.csv")] == [1, 2, 3, 4, 5, 6]


def test_train_budget_stops_and_init_loads_weights(tmp_path):
    data = ToySamples(kinds=("paired",))
    val = [data.sample(np.random.default_rng(3), "paired")]
    first = TrainConfig(model=TINY, steps=2, batch=1, val_every=1, checkpoint_every=1, warmup=1)
    train(first, tmp_path / "a", dataset=data, val_set=val, progress=False)
    budget = TrainConfig(model=TINY, steps=1000, batch=1, val_every=500, checkpoint_every=500, warmup=1,
                         max_minutes=1e-6)
    out = train(budget, tmp_path / "b", dataset=data, val_set=val, progress=False, init=tmp_path / "a" / "last.pt")
    assert out["step"] == 1, "the time budget must stop the run (checkpointed)"
    assert (tmp_path / "b" / "last.pt").is_file()
    # the initial weights are validated first (step 0) and stay best.pt unless a step beats them
    rows = _rows(tmp_path / "b" / "val.csv")
    assert [int(r["step"]) for r in rows] == [0, 1]
    init_model, _ = load_model(tmp_path / "a" / "last.pt")
    assert float(rows[0]["val_pmd"]) == pytest.approx(validate(init_model, data.bank, val), rel=1e-6)
    best, meta = load_model(tmp_path / "b" / "best.pt")
    want = 0 if float(rows[0]["val_pmd"]) <= float(rows[1]["val_pmd"]) else 1
    assert meta["step"] == want and meta["best_val_pmd"] == pytest.approx(min(float(r["val_pmd"]) for r in rows))
    # a fine-tune that cannot improve (lr 0) keeps the initial weights as best.pt
    still = TrainConfig(model=TINY, steps=2, batch=1, val_every=1, checkpoint_every=1, warmup=1, lr=0.0, lr_min=0.0,
                        weight_decay=0.0)
    train(still, tmp_path / "d", dataset=data, val_set=val, progress=False, init=tmp_path / "a" / "last.pt")
    _, meta = load_model(tmp_path / "d" / "best.pt")
    assert meta["step"] == 0
    for name, tensor in best_state(tmp_path / "d").items():
        torch.testing.assert_close(tensor, init_model.state_dict()[name])
    other = dict(TINY, parts=5)
    with pytest.raises(ValueError, match="model config differs"):
        train(TrainConfig(model=other, steps=1), tmp_path / "c", dataset=data, val_set=val, progress=False,
              init=tmp_path / "a" / "last.pt")


def test_init_accepts_other_weightless_settings_only(tmp_path):
    """Fine-tuning may switch translation / root travel / source fit (no weights), nothing else."""
    data = ToySamples(kinds=("paired",))
    val = [data.sample(np.random.default_rng(5), "paired")]
    train(TrainConfig(model=TINY, steps=1, batch=1, val_every=1, checkpoint_every=1, warmup=1), tmp_path / "a",
          dataset=data, val_set=val, progress=False)
    old, _ = load_model(tmp_path / "a" / "last.pt")
    new = dict(TINY, translation="fk", part_parents=[-1, 0, 1, 0], root_travel="hip", source_fit="lbs")
    train(TrainConfig(model=new, steps=1, batch=1, val_every=1, checkpoint_every=1, warmup=1, lr=0.0),
          tmp_path / "b", dataset=data, val_set=val, progress=False, init=tmp_path / "a" / "last.pt")
    tuned, _ = load_model(tmp_path / "b" / "last.pt")
    assert tuned.config.translation == "fk" and tuned.config.part_parents == (-1, 0, 1, 0)
    for (name, a), (_, b) in zip(old.state_dict().items(), tuned.state_dict().items()):
        torch.testing.assert_close(a, b, atol=0, rtol=0, msg=name)  # lr 0: the weights came through unchanged
    with pytest.raises(ValueError, match="model config differs"):
        train(TrainConfig(model=dict(new, hidden=8), steps=1), tmp_path / "c", dataset=data, val_set=val,
              progress=False, init=tmp_path / "a" / "last.pt")


def test_init_adds_a_zero_initialised_joint_regressor(tmp_path):
    """--init from a checkpoint without a joint head: it starts at the plain joint estimate (same output)."""
    data = ToySamples(kinds=("paired",))
    val = [data.sample(np.random.default_rng(6), "paired")]
    fk = dict(TINY, translation="fk", part_parents=[-1, 0])
    train(TrainConfig(model=fk, steps=1, batch=1, val_every=1, checkpoint_every=1, warmup=1), tmp_path / "a",
          dataset=data, val_set=val, progress=False)
    old, _ = load_model(tmp_path / "a" / "last.pt")
    train(TrainConfig(model=dict(fk, joint_regressor=True), steps=1, batch=1, val_every=1, checkpoint_every=1,
                      warmup=1, lr=0.0),
          tmp_path / "b", dataset=data, val_set=val, progress=False, init=tmp_path / "a" / "last.pt")
    new, _ = load_model(tmp_path / "b" / "last.pt")
    assert any("joint_head" in k for k in new.state_dict()) and not any("joint_head" in k for k in old.state_dict())
    s = val[0]
    lev_s, lev_t = data.bank.levels[s["source"]], data.bank.levels[s["target"]]
    with torch.no_grad():
        a, b = old(lev_s, s["source_posed"], lev_t), new(lev_s, s["source_posed"], lev_t)
    torch.testing.assert_close(b.levels[0].vertices, a.levels[0].vertices, atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="part_parents cannot be changed"):
        load_model(tmp_path / "b" / "last.pt", overrides={"part_parents": [-1, -1]})
    # the other way round (dropping a trained head) is a real config difference
    with pytest.raises(ValueError, match="model config differs"):
        train(TrainConfig(model=fk, steps=1), tmp_path / "c", dataset=data, val_set=val, progress=False,
              init=tmp_path / "b" / "last.pt")


def test_init_turns_off_ablation_switches_on_the_full_models_weights(tmp_path):
    """w/o ref keeps every weight; w/o HR keeps the coarsest layer's (the only one it has); never the reverse."""
    data = ToySamples(kinds=("paired",))
    val = [data.sample(np.random.default_rng(9), "paired")]
    step = dict(steps=1, batch=1, val_every=1, checkpoint_every=1, warmup=1)
    train(TrainConfig(model=TINY, **step), tmp_path / "full", dataset=data, val_set=val, progress=False)
    full, _ = load_model(tmp_path / "full" / "last.pt")
    for name, switch in (("wo_ref", {"refine": False}), ("wo_hr", {"hr": False})):
        train(TrainConfig(model=dict(TINY, **switch), lr=0.0, **step), tmp_path / name, dataset=data,
              val_set=val, progress=False, init=tmp_path / "full" / "last.pt")
    wo_ref, _ = load_model(tmp_path / "wo_ref" / "last.pt")
    wo_hr, _ = load_model(tmp_path / "wo_hr" / "last.pt")
    assert not wo_ref.config.refine and not wo_hr.config.hr and len(wo_hr.layers) == 1
    for a, b in zip(full.state_dict().values(), wo_ref.state_dict().values()):
        torch.testing.assert_close(b, a, atol=0, rtol=0)
    coarse = full.layer(TINY["levels"]).state_dict()
    for key, value in wo_hr.layer(TINY["levels"]).state_dict().items():
        torch.testing.assert_close(value, coarse[key], atol=0, rtol=0, msg=key)
    s = val[0]
    lev_s, lev_t = data.bank.levels[s["source"]], data.bank.levels[s["target"]]
    with torch.no_grad():
        a, b = full(lev_s, s["source_posed"], lev_t), wo_hr(lev_s, s["source_posed"], lev_t)
    torch.testing.assert_close(b.levels[-1].vertices, a.levels[-1].vertices)  # the coarse level is the same model
    # w/o HR one level deeper starts from the same coarse layer
    deep = ToySamples(kinds=("paired",))
    deep.bank.levels = {"thin": build_levels([toy_character(((12, 14), (8, 10), (6, 7)), radius=0.10)]),
                        "wide": build_levels([toy_character(((14, 12), (9, 8), (6, 6)), radius=0.22)])}
    train(TrainConfig(model=dict(TINY, hr=False, levels=2), lr=0.0, **step), tmp_path / "deeper", dataset=deep,
          val_set=[deep.sample(np.random.default_rng(9), "paired")], progress=False,
          init=tmp_path / "full" / "last.pt")
    deeper, _ = load_model(tmp_path / "deeper" / "last.pt")
    for key, value in deeper.layer(2).state_dict().items():
        torch.testing.assert_close(value, coarse[key], atol=0, rtol=0, msg=key)
    with pytest.raises(ValueError, match="no fine-level layers"):
        train(TrainConfig(model=TINY, **step), tmp_path / "back", dataset=data, val_set=val, progress=False,
              init=tmp_path / "wo_hr" / "last.pt")


def test_freeze_keeps_named_sub_networks_as_initialised(tmp_path):
    data = ToySamples(kinds=("paired",))
    val = [data.sample(np.random.default_rng(8), "paired")]
    train(TrainConfig(model=TINY, steps=1, batch=1, val_every=1, checkpoint_every=1, warmup=1), tmp_path / "a",
          dataset=data, val_set=val, progress=False)
    start, _ = load_model(tmp_path / "a" / "last.pt")
    train(TrainConfig(model=TINY, steps=3, batch=1, val_every=3, checkpoint_every=3, warmup=1, lr=1e-2,
                      freeze=("enc", "dec")),
          tmp_path / "b", dataset=data, val_set=val, progress=False, init=tmp_path / "a" / "last.pt")
    tuned, meta = load_model(tmp_path / "b" / "last.pt")
    before, after = start.state_dict(), tuned.state_dict()
    for name in before:
        same = torch.equal(before[name], after[name])
        if ".enc." in name or ".dec." in name:
            assert same, f"{name} is frozen but changed"
    assert not all(torch.equal(before[n], after[n]) for n in before if ".skin." in n), "skin must train"
    assert meta["train_config"]["freeze"] == ["enc", "dec"]
    with pytest.raises(ValueError, match="no sub-network decoder"):
        train(TrainConfig(model=TINY, steps=1, freeze=("decoder",)), tmp_path / "c", dataset=data, val_set=val,
              progress=False)


class _Norm:
    def apply(self, x):
        return np.asarray(x, np.float64)


class _Rigged:
    def __init__(self, heads):
        self.bind_world = np.tile(np.eye(4), (len(heads), 1, 1))
        self.bind_world[:, :3, 3] = heads


class JointBank(ToyBank):
    """ToyBank with rig joints at the bend's pivot (a root's joint point is its children's mean)."""

    def __init__(self):
        super().__init__()
        self.norm = {name: _Norm() for name in self.levels}
        self.rigs = {}
        for name in self.levels:
            self.rigs[name] = _Rigged(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]))

    def __getitem__(self, name):
        return self.rigs[name]


JOINT_MODEL = dict(TINY, translation="fk", part_parents=[-1, 0], joint_regressor=True)


def _joint_points(path, bank) -> dict:
    """{character: its joint points per level} of a checkpoint on the toy bank."""
    model, _ = load_model(path)
    with torch.no_grad():
        return {n: model.encode(bank.levels[n]).joints for n in ("thin", "wide")}


def _fit_joint_heads(data, val, tmp_path, **terms):
    """One lr-0 step (the log row and the untrained heads, run ``a``), then 60 steps of the joint heads
    alone from it (run ``b``); returns (first log row, fit) with ``fit(run, **changes)`` for more runs."""
    cfg = dict(steps=1, batch=2, val_every=1, checkpoint_every=1, warmup=1, lr=0.0, **terms)
    train(TrainConfig(model=JOINT_MODEL, **cfg), tmp_path / "a", dataset=data, val_set=val, progress=False)
    cfg.update(steps=60, lr=3e-2, val_every=60, checkpoint_every=60, freeze=("skin", "enc", "dec"))

    def fit(run, **changes):
        train(TrainConfig(model=JOINT_MODEL, **{**cfg, **changes}), tmp_path / run, dataset=data, val_set=val,
              progress=False, init=tmp_path / "a" / "last.pt")
        return tmp_path / run / "last.pt"

    fit("b")
    return _rows(tmp_path / "a" / "log.csv")[0], fit


def test_joint_l2_trains_the_joint_regressor_towards_the_rig_joints(tmp_path):
    from hmc_usd.training.loop import _rig_joints

    data = ToySamples(kinds=("paired",))
    data.bank = JointBank()
    val = [data.sample(np.random.default_rng(9), "paired")]

    def joint_error(path):
        q = _joint_points(path, data.bank)
        return float(np.mean([(q[n][0] - _rig_joints(data.bank, n, 2)).norm(dim=-1).mean() for n in q]))

    row, _ = _fit_joint_heads(data, val, tmp_path, joint_l2=1.0)
    assert float(row["joint_l2"]) > 0
    before, after = joint_error(tmp_path / "a" / "last.pt"), joint_error(tmp_path / "b" / "last.pt")
    assert after < 0.5 * before, (before, after)


def test_rest_samples_fit_the_joint_heads_to_the_pair_term(tmp_path):
    """'rest' samples (no poses) train the joint terms only; joint_pair lowers the difference of the two
    characters' joint errors, which is what FK sees (losses.joint_pair_loss)."""
    from hmc_usd.model.losses import joint_pair_loss
    from hmc_usd.training.loop import _rig_joints

    data = ToySamples(kinds=("rest",))
    data.bank = JointBank()
    data.bank.rigs["wide"] = _Rigged(np.array([[0.0, 0.05, 0.0], [0.0, 0.05, 0.0]]))  # errors that differ
    val = [ToySamples(kinds=("paired",)).sample(np.random.default_rng(9), "paired")]

    def pair_error(path):
        q = _joint_points(path, data.bank)
        return sum(float(joint_pair_loss(a, _rig_joints(data.bank, "thin", 2), b, _rig_joints(data.bank, "wide", 2)))
                   for a, b in zip(q["thin"], q["wide"]))

    def joint_height(path):
        return float(np.mean([q[0][..., 1].mean() for q in _joint_points(path, data.bank).values()]))

    row, fit = _fit_joint_heads(data, val, tmp_path, joint_pair=1.0)
    assert float(row["joint_pair"]) > 0 and row["vert0"] == "" and row["joint_l2"] == ""
    before, after = pair_error(tmp_path / "a" / "last.pt"), pair_error(tmp_path / "b" / "last.pt")
    assert after < 0.5 * before, (before, after)
    # Only the difference of the two errors trains: with both rigs' joints moved by one offset along the
    # tubes, the pair fit places the joint points where it did; an absolute fit (joint_l2) follows the rigs.
    l2 = dict(joint_pair=0.0, joint_l2=1.0)
    for name in ("thin", "wide"):
        data.bank.rigs[name].bind_world[:, 1, 3] += 0.2
    moved_pair, moved_l2 = fit("b2"), fit("c2", **l2)
    for name in ("thin", "wide"):
        data.bank.rigs[name].bind_world[:, 1, 3] -= 0.2
    pair_shift = joint_height(moved_pair) - joint_height(tmp_path / "b" / "last.pt")
    l2_shift = joint_height(moved_l2) - joint_height(fit("c", **l2))
    # The pair loss is flat along a shift common to both characters, so there Adam's steps are its
    # rounding noise normalised to the learning rate: the pair fit wanders (0.01-0.08 here between
    # float-rounding variants of the same network) but does not follow the rigs as the absolute fit does.
    assert l2_shift > 0.15 and abs(pair_shift) < 0.5 * l2_shift, (pair_shift, l2_shift)
    with pytest.raises(ValueError, match="none of the joint terms reaches a trained sub-network"):
        fit("d", freeze=("skin", "joint_head"))
    with pytest.raises(ValueError, match="'rest' samples train only the joint terms"):
        train(TrainConfig(model=JOINT_MODEL, steps=1, kinds=("rest",)), tmp_path / "c", dataset=data, val_set=val,
              progress=False)


def test_joint_losses_are_refused_where_they_cannot_apply(tmp_path):
    data = ToySamples(kinds=("paired",))
    val = [data.sample(np.random.default_rng(10), "paired")]
    for name in ("joint_l2", "joint_pair"):
        with pytest.raises(ValueError, match=f"{name} > 0 needs model.joint_regressor"):
            train(TrainConfig(model=TINY, steps=1, **{name: 1.0}), tmp_path / name, dataset=data, val_set=val,
                  progress=False)
    data.shared_rig = False  # as UserSamples: each character brings its own rig
    with pytest.raises(ValueError, match="need the training rig's joints"):
        train(TrainConfig(model=TINY, steps=1, joint_ce=1.0), tmp_path / "b", dataset=data, val_set=val,
              progress=False)


def test_levels_asks_a_deeper_bank_for_a_deeper_model():
    """_levels rebuilds a deeper hierarchy only from banks that can (``deeper_levels``)."""
    from hmc_usd.model.hmc import HMC, HMCConfig
    from hmc_usd.training.loop import _levels

    class DeepToyBank(ToyBank):
        deeper_levels = True

        def __init__(self):
            super().__init__()
            self.calls = []

        def graph_levels(self, name, k_levels=None):
            if k_levels is None:
                return self.levels[name]
            self.calls.append((name, k_levels))
            return build_levels([toy_character(((12, 14), (8, 10), (6, 7)), radius=0.10)])

    deep = HMC(HMCConfig.from_dict(dict(TINY, levels=2, hr=False)))
    bank = DeepToyBank()
    assert len(_levels(deep, bank, "thin")) == 3 and bank.calls == [("thin", 2)]
    assert len(_levels(HMC(HMCConfig.from_dict(TINY)), bank, "thin")) == 2 and len(bank.calls) == 1
    with pytest.raises(ValueError, match="cached hierarchy has 2 levels"):
        _levels(deep, ToyBank(), "thin")
