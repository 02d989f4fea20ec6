"""Hypothesis fuzz of the mesh path: any target mesh either retargets to finite points or is a
BadInputError naming the stage and the prim, never another exception (bounded: max_examples)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hmc_usd.errors import BadInputError

SPECIALS = [float("nan"), float("inf"), -float("inf"), 3.4e38, 1e7, 1e-30]
CORRUPTIONS = ["none", "none", "none", "special", "negative_index", "index_out_of_range", "count_mismatch",
               "negative_count", "coincident", "no_faces", "no_points", "duplicate_corner"]


@st.composite
def meshes(draw):
    """A valid random polygon soup, then at most one corruption of it."""
    n = draw(st.integers(3, 30))
    pts = np.asarray(draw(st.lists(st.tuples(*[st.floats(-1.0, 1.0, width=32)] * 3), min_size=n, max_size=n)),
                     dtype=np.float32)
    counts = draw(st.lists(st.integers(3, 5), min_size=1, max_size=20))
    indices = draw(st.lists(st.integers(0, n - 1), min_size=sum(counts), max_size=sum(counts)))
    corruption = draw(st.sampled_from(CORRUPTIONS))
    at = draw(st.integers(0, 10**6))
    if corruption == "special":
        pts.reshape(-1)[at % pts.size] = draw(st.sampled_from(SPECIALS))
    elif corruption == "negative_index":
        indices[at % len(indices)] = -1 - at % 5
    elif corruption == "index_out_of_range":
        indices[at % len(indices)] = n + at % 5
    elif corruption == "count_mismatch":
        counts[at % len(counts)] += 1
    elif corruption == "negative_count":
        counts[at % len(counts)] = -counts[at % len(counts)]
    elif corruption == "coincident":
        pts[:] = pts[at % n]
    elif corruption == "no_faces":
        counts, indices = [], []
    elif corruption == "no_points":
        pts = pts[:0]
    elif corruption == "duplicate_corner":
        indices = [indices[0]] * len(indices)
    return pts, counts, indices, draw(st.booleans()), corruption


@pytest.fixture(scope="module")
def source_file(tmp_path_factory):
    from usd_fixtures import make_skinned_stage

    return make_skinned_stage(tmp_path_factory.mktemp("fuzz") / "src.usda", n_frames=3)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(mesh=meshes())
def test_any_target_mesh_retargets_or_is_one_named_bad_input(source_file, mesh):
    from pxr import Sdf, Usd, UsdGeom, Vt

    import hmc_usd

    pts, counts, indices, left, corruption = mesh
    layer = Sdf.Layer.CreateAnonymous("fuzz.usda")
    layer.subLayerPaths.append(source_file)
    stage = Usd.Stage.Open(layer)
    m = UsdGeom.Mesh.Define(stage, "/World/Target/Body")
    m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts))
    m.CreateFaceVertexCountsAttr(Vt.IntArray(counts))
    m.CreateFaceVertexIndicesAttr(Vt.IntArray(indices))
    if left:
        m.CreateOrientationAttr(UsdGeom.Tokens.leftHanded)
    try:
        result = hmc_usd.retarget(stage, target="/World/Target", method="nn-transfer")
    except BadInputError as exc:
        text = str(exc)
        assert "\n" not in text and "/World/Target" in text, text
        return
    assert corruption in ("none", "special"), f"{corruption} was accepted"
    pts_out = result.frame_points(0, len(result.times))
    assert pts_out.shape == (3, len(pts), 3) and np.isfinite(pts_out).all()
