"""Several targets in one `hmc-usd retarget`.

Stages are small synthetic shots (a ~1k-vertex skinned prism walking, targets
of 1.5–2k vertices, at most 8 frames) so the file stays around a minute on two
cores; the Dask tests start real `dask scheduler` / `dask worker` processes.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
from pxr import Sdf, UsdGeom

from hmc_usd.cli.main import main
from usd_fixtures import _define_mesh, _new_stage, make_skinned_stage, prism_mesh

TARGETS = {"/World/Slim": (16, 100, 0.08, 0.9), "/World/Wide": (20, 90, 0.15, 1.1)}  # sides, rings, radius, height


def _sha(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _targets_stage(path) -> str:
    stage = _new_stage(path)
    for prim, (sides, rings, radius, height) in TARGETS.items():
        UsdGeom.Xform.Define(stage, prim)
        _define_mesh(stage, prim + "/Body", *prism_mesh(sides, rings, radius=radius, height=height))
    stage.GetRootLayer().Save()
    return str(path)


def _shot(folder: Path, name: str, n_frames: int = 6, bend: int = 3) -> str:
    """A shot stage sublayering [targets, a skinned source] like the shipped samples."""
    folder.mkdir(parents=True, exist_ok=True)
    tgt = folder / "targets.usda"
    if not tgt.exists():
        _targets_stage(tgt)
    src = make_skinned_stage(folder / f"src_{name}.usda", n_sides=24, n_rings=40, n_joints=bend, n_frames=n_frames)
    layer = Sdf.Layer.CreateNew(str(folder / f"{name}.usda"))
    layer.subLayerPaths = [tgt.name, Path(src).name]
    src_layer = Sdf.Layer.FindOrOpen(src)
    for key in ("startTimeCode", "endTimeCode", "timeCodesPerSecond", "upAxis", "metersPerUnit"):
        if src_layer.pseudoRoot.HasInfo(key):
            layer.pseudoRoot.SetInfo(key, src_layer.pseudoRoot.GetInfo(key))
    layer.Save()
    return str(folder / f"{name}.usda")


@pytest.fixture(autouse=True)
def _fixed_date(monkeypatch):
    # the layers' only clock-dependent value; fixed so runs compare byte for byte
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")


@pytest.fixture
def one_thread():
    """Torch on one thread, as on a batch worker (float sums depend on the thread count)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def run(args, capsys):
    rc = main([str(a) for a in args])
    out = capsys.readouterr()
    return rc, out.out, out.err


# --------------------------------------------------------------------------- repeatable --target


def test_several_targets_write_the_layers_of_single_runs(tmp_path, capsys):
    shot = _shot(tmp_path / "s", "walk", n_frames=5)
    alone = {}
    for target in TARGETS:
        out = tmp_path / f"alone_{target.rsplit('/', 1)[-1]}.usdc"
        rc, _, err = run(["retarget", shot, "-t", target, "-o", out, "-q"], capsys)
        assert rc == 0, err
        alone[target] = _sha(out)
    rc, stdout, err = run(["retarget", shot, *[a for t in TARGETS for a in ("-t", t)],
                           "-o", tmp_path / "many_{target}.usdc", "--json"], capsys)
    assert rc == 0, err
    summary = json.loads(stdout)
    assert [r["target"] for r in summary["results"]] == list(TARGETS)
    for target, digest in alone.items():
        assert _sha(tmp_path / f"many_{target.rsplit('/', 1)[-1]}.usdc") == digest, target
    # default names carry each target's name next to the stage
    rc, _, err = run(["retarget", shot, "-t", "/World/Slim", "-t", "/World/Wide", "-q"], capsys)
    assert rc == 0, err
    assert _sha(Path(shot).with_name("walk.Slim.hmc.usdc")) == alone["/World/Slim"]
    assert _sha(Path(shot).with_name("walk.Wide.hmc.usdc")) == alone["/World/Wide"]


def test_several_targets_need_a_target_placeholder(tmp_path, capsys):
    shot = _shot(tmp_path / "s", "walk", n_frames=3)
    rc, _, err = run(["retarget", shot, "-t", "/World/Slim", "-t", "/World/Wide", "-o", tmp_path / "x.usdc"], capsys)
    assert rc == 2 and "{target}" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.usdc").exists()


def test_target_labels_stay_distinct():
    from hmc_usd.api import target_labels

    assert target_labels(["/World/Tall", "/World/Child"]) == ["Tall", "Child"]
    assert target_labels(["/World/A/Body", "/World/B/Body", "/World/C"]) == ["World_A_Body", "World_B_Body", "C"]
