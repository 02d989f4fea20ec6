"""``hmc-usd train`` under hostile input (issue 27): every fault made for real, one line, exit 2, nothing written.

A FIFO named like a USD file, vertices without joint weights, a pickle that torch warns about, a
best.pt put where last.pt belongs, a config nested 3,000 deep.  The FIFO test is bounded: a
watchdog opens the FIFO's writing end after a while, so a reader that blocks on it is released
(and the test fails) instead of hanging the suite.
"""

from __future__ import annotations

import json
import os
import pickle
import threading
import warnings

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from pxr import Usd, UsdGeom, UsdSkel  # noqa: E402

from hmc_usd.cli.main import main  # noqa: E402
from test_data_poses import NAMES, random_delta, toy_rig  # noqa: E402
from test_data_user import _big_headed, _write  # noqa: E402

TINY = {"model": {"levels": 1, "parts": 30, "code_dim": 8, "widths": [8, 8, 8], "hidden": 16, "decoder_hidden": 16,
                  "part_embed": 2},
        "steps": 2, "batch": 1, "val_every": 1, "checkpoint_every": 1, "warmup": 1, "working_vertices": 400}


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    """Two toy characters of one skeleton (a pairable library)."""
    d = tmp_path_factory.mktemp("lib")
    rng = np.random.default_rng(2)
    a = toy_rig()
    _write(d / "a.usda", a, random_delta(rng, 4, len(NAMES), 40))
    _write(d / "b.usda", _big_headed(a, 1.5), random_delta(rng, 4, len(NAMES), 40))
    return d


@pytest.fixture(scope="module")
def weightless(tmp_path_factory, lib):
    """The library with the first 10 vertices of b.usda's mesh weighted to no joint."""
    d = tmp_path_factory.mktemp("weightless")
    for name in ("a.usda", "b.usda"):
        (d / name).write_bytes((lib / name).read_bytes())
    stage = Usd.Stage.Open(str(d / "b.usda"))
    (mesh,) = [p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
    weights = UsdSkel.BindingAPI(mesh).GetJointWeightsPrimvar()
    w = np.array(weights.Get())
    w[:40] = 0.0  # elementSize 4: 10 vertices
    weights.Set(w.tolist())
    stage.GetRootLayer().Save()
    return d


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    path = tmp_path_factory.mktemp("cfg") / "tiny.json"
    path.write_text(json.dumps(TINY))
    return path


def run(args, capsys):
    code = main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, [ln for ln in captured.err.splitlines() if ln.strip()]


def _checkpoint(path, model=TINY["model"], optimizer=False):
    from hmc_usd.model.checkpoint import save_checkpoint
    from hmc_usd.model.hmc import HMC, HMCConfig

    net = HMC(HMCConfig.from_dict(model))
    extra = {"optimizer": torch.optim.AdamW(net.parameters()).state_dict()} if optimizer else None
    save_checkpoint(path, net, meta={"step": 1} if optimizer else {}, extra=extra)
    return path


def _train_bounded(args, fifo, capsys, seconds=30):
    """``main(args)``, with a watchdog that opens ``fifo``'s writing end after ``seconds`` (releasing a
    reader blocked on it): returns (exit code, stderr lines, whether the watchdog had to fire)."""
    done, fired = threading.Event(), []

    def watchdog():
        if not done.wait(seconds):
            fired.append(True)
            try:
                os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
            except OSError:  # no reader on it
                pass

    threading.Thread(target=watchdog, daemon=True).start()
    try:
        code, err = run(args, capsys)
    finally:
        done.set()
    return code, err, bool(fired)


def test_a_fifo_named_like_a_usd_file_is_refused_without_opening_it(tmp_path, lib, config, capsys):
    data = tmp_path / "data"
    data.mkdir()
    os.mkfifo(data / "a.usda")  # sorts first: a reader that opens it blocks until a writer comes
    (data / "b.usda").write_bytes((lib / "b.usda").read_bytes())
    code, err, blocked = _train_bounded(["train", "--config", config, "-o", tmp_path / "run", "--data", data, "-q"],
                                        data / "a.usda", capsys)
    assert not blocked, "train blocked on the FIFO"
    assert code == 2 and len(err) == 1, err
    assert "a.usda: a FIFO, not a USD file" in err[0]
    assert not (tmp_path / "run").exists()


def test_a_fifo_composed_by_a_library_file_is_refused_before_the_stage_opens(tmp_path, lib, config, capsys):
    from pxr import Sdf

    data = tmp_path / "data"
    data.mkdir()
    (data / "a.usda").write_bytes((lib / "a.usda").read_bytes())
    os.mkfifo(data / "extra_target.usda")  # *_target files are not library entries: only the sublayer reaches it
    layer = Sdf.Layer.FindOrOpen(str(data / "a.usda"))
    layer.subLayerPaths.append("extra_target.usda")
    layer.Save()
    code, err, blocked = _train_bounded(["train", "--config", config, "-o", tmp_path / "run", "--data", data, "-q"],
                                        data / "extra_target.usda", capsys)
    assert not blocked, "train blocked on the FIFO sublayer"
    assert code == 2 and len(err) == 1, err
    assert "a.usda: composes extra_target.usda" in err[0] and "not a regular file" in err[0]
    assert not (tmp_path / "run").exists()


def test_vertices_without_joint_weights_are_one_line_naming_file_prim_and_mesh(tmp_path, weightless, config, capsys):
    code, err = run(["train", "--config", config, "-o", tmp_path / "run", "--data", weightless, "-q"], capsys)
    assert code == 2 and len(err) == 1, err  # no numpy warning, no LinAlgError
    assert "b.usda:/World/Char: 10 of" in err[0] and "/World/Char/Body" in err[0] and "no joint weights" in err[0]
    assert not (tmp_path / "run").exists()  # no half-written run folder


def test_a_refused_init_is_checked_before_the_library(tmp_path, weightless, config, capsys):
    # raw pickle protocol 4 with a code-running GLOBAL: torch warns (2 lines) before refusing it
    class Evil:
        def __reduce__(self):
            return (os.system, ("echo owned",))

    evil = tmp_path / "evil.pt"
    evil.write_bytes(pickle.dumps(Evil(), protocol=4))
    # the library is bad too: the checkpoint must be what is named, and nothing written
    with warnings.catch_warnings(record=True) as caught:  # a warning would print its own 2 lines on stderr
        warnings.simplefilter("always")
        code, err = run(["train", "--config", config, "-o", tmp_path / "run", "--data", weightless, "--init", evil,
                         "-q"], capsys)
    assert code == 2 and len(err) == 1, err
    assert not [w for w in caught if "pickle" in str(w.message)], [str(w.message) for w in caught]
    assert err[0].startswith(f"hmc-usd: error: {evil}: not a loadable hmc-usd checkpoint"), err
    assert not (tmp_path / "run").exists()
    # a config mismatch is the checkpoint's, not the library's
    other = _checkpoint(tmp_path / "other.pt", dict(TINY["model"], hidden=32))
    code, err = run(["train", "--config", config, "-o", tmp_path / "run", "--data", weightless, "--init", other,
                     "-q"], capsys)
    assert code == 2 and len(err) == 1, err
    assert f"--init {other}: its model config differs" in err[0] and "hidden" in err[0]
    assert str(weightless) not in err[0]
    assert not (tmp_path / "run").exists()


def test_resume_from_a_checkpoint_without_optimizer_state_is_one_line(tmp_path, lib, config, capsys):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    _checkpoint(run_dir / "last.pt")  # what best.pt holds: weights, no optimizer, no step
    before = sorted(p.name for p in run_dir.iterdir())
    code, err = run(["train", "--config", config, "-o", run_dir, "--data", lib, "--resume", "-q"], capsys)
    assert code == 2 and len(err) == 1, err
    assert f"{run_dir / 'last.pt'}: holds no optimizer state" in err[0] and "--init" in err[0]
    assert sorted(p.name for p in run_dir.iterdir()) == before  # no data.json, config.json, logs
    # a last.pt of another model config: named, with the way out
    _checkpoint(run_dir / "last.pt", dict(TINY["model"], hidden=32), optimizer=True)
    code, err = run(["train", "--config", config, "-o", run_dir, "--data", lib, "--resume", "-q"], capsys)
    assert code == 2 and len(err) == 1, err
    assert "does not fit this run's model config" in err[0] and "config.json" in err[0]


def test_a_config_nested_3000_deep_is_one_line_naming_it(tmp_path, capsys):
    deep = tmp_path / "deep.json"
    deep.write_text('{"model": ' + "[" * 3000 + "]" * 3000 + "}")
    code, err = run(["train", "--config", deep, "-o", tmp_path / "run", "-q"], capsys)
    assert code == 2 and len(err) == 1, err
    assert f"{deep}: bad training config (nested too deeply" in err[0]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"model": {"levels": "two"}}))
    code, err = run(["train", "--config", bad, "-o", tmp_path / "run", "-q"], capsys)
    assert code == 2 and len(err) == 1 and f"{bad}: bad model config" in err[0], err
    assert not (tmp_path / "run").exists()


def test_a_read_only_run_folder_is_refused_before_any_work(tmp_path, lib, config, capsys):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)  # root writes here anyway unless the permission bits are checked
    try:
        for out in (folder / "run", folder):
            code, err = run(["train", "--config", config, "-o", out, "--data", lib, "-q"], capsys)
            assert code == 2 and len(err) == 1 and "writable" in err[0], err
        assert list(folder.iterdir()) == []
    finally:
        folder.chmod(0o755)
