"""The UsdSkel reader (hmc_usd.usd.read_skel): the rig and the source animation read by one code path."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from hmc_usd.structures import SkinnedCharacter
from hmc_usd.usd.read_skel import read_skinned
from hmc_usd.usd.read_source import read_source
from hmc_usd.usd.stage import open_stage

REPO = Path(__file__).resolve().parents[1]


def _same_arrays(rig: SkinnedCharacter, src) -> None:
    """A one-mesh skinned source: both readers give exactly the same numbers (one implementation)."""
    assert [m.prim_path for m in rig.meshes] == [m.prim_path for m in src.meshes]
    assert np.array_equal(rig.rest_vertices, src.rest_vertices)
    assert np.array_equal(rig.faces, src.faces) and rig.faces.dtype == np.int64
    assert np.array_equal(rig.times, src.times)
    assert np.array_equal(rig.frames, src.frames)
    assert np.array_equal(rig.meshes[0].local_to_canonical, src.meshes[0].local_to_canonical)
    sk = src.skeleton
    assert rig.joint_names == sk.joint_names
    assert np.array_equal(rig.parents, sk.parents) and rig.parents.dtype == np.int64
    assert np.array_equal(rig.bind_world, sk.bind_world)
    assert np.array_equal(rig.world, sk.world)


def test_sample_walker_rig_equals_the_source_reader():
    stage = open_stage(str(REPO / "sample_stages" / "walk_self.usda"))
    src = read_source(stage, source="/World/Walker")
    rig = read_skinned(stage, "/World/Walker", src.times)
    _same_arrays(rig, src)
    v_count, j_count = len(rig.rest_vertices), len(rig.joint_names)
    assert sp.issparse(rig.weights) and rig.weights.shape == (v_count, j_count)
    np.testing.assert_allclose(np.asarray(rig.weights.sum(1)).ravel(), 1.0, atol=1e-6)
    assert rig.world.shape == (len(rig.times), j_count, 4, 4) and rig.frames.shape == (len(rig.times), v_count, 3)


def test_real_rigs_equal_the_source_reader(shared_data):
    for name in ("CesiumMan", "RiggedFigure", "RiggedSimple"):
        stage = open_stage(str(shared_data / "real" / f"{name}.usda"))
        src = read_source(stage, source=f"/World/{name}")
        if len(src.meshes) != 1:
            continue
        _same_arrays(read_skinned(stage, f"/World/{name}", src.times), src)


def test_the_type_checks_its_shapes():
    v = np.zeros((4, 3))
    f = np.array([[0, 1, 2]])
    w = np.full((4, 2), 0.5)
    bind = np.tile(np.eye(4), (2, 1, 1))
    ch = SkinnedCharacter(v, f, w, ["a", "b"], np.array([-1, 0]), bind)
    assert ch.piece_names == ["body"] and np.array_equal(ch.piece_of_vertex, np.zeros(4, np.int64))
    assert ch.rest_vertices is v  # held as given: the data builders move rigs in place
    with pytest.raises(ValueError, match=r"weights must be \(V, J\) = \(4, 2\), got \(4, 3\)"):
        SkinnedCharacter(v, f, np.ones((4, 3)), ["a", "b"], np.array([-1, 0]), bind)
    with pytest.raises(ValueError, match="rest_vertices must be"):
        SkinnedCharacter(np.zeros((4, 2)), f, w, ["a", "b"], np.array([-1, 0]), bind)
    with pytest.raises(ValueError, match="bind_world"):
        SkinnedCharacter(v, f, w, ["a", "b"], np.array([-1, 0]), bind[:1])
