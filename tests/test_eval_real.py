"""The real set (../shared/data/real) through the harness; skips when the data is absent."""

from __future__ import annotations

import numpy as np
import pytest

from hmc_usd.eval import suite
from hmc_usd.eval.real import real_tasks


@pytest.mark.slow
def test_real_set_rest_pose_and_nn_transfer(shared_data):
    from hmc_usd.usd.read_source import read_source
    from hmc_usd.usd.stage import open_stage

    tasks = real_tasks(shared_data)
    kinds = sorted({(t.kind, t.name) for t in tasks})
    assert ("ret", "CesiumMan→RiggedFigure") in kinds and ("ret", "RiggedFigure→CesiumMan") in kinds
    assert {k for k, _ in kinds} == {"ret", "rec", "cyc"} and len(tasks) == 8

    records, notes = suite.run_suite(["rest-pose", "nn-transfer"], tasks, keep_arrays=True)
    assert notes == []
    by = {(r["method"], r["kind"], r["name"]): r for r in records}

    # rec. ground truth (UsdSkel, via skel_gt) equals what the pipeline's own reader sees,
    # and the rest-pose PMD is the hand-computed mean displacement over the height.
    src = read_source(open_stage(str(shared_data / "stages" / "cesium_self.usda")))
    r = by[("rest-pose", "rec", "CesiumMan→CesiumMan")]
    np.testing.assert_allclose(r["_gt"], src.frames, atol=1e-5)
    h = np.ptp(src.rest_vertices[:, 1])
    assert r["pmd"] == pytest.approx(np.linalg.norm(src.frames - src.rest_vertices, axis=-1).mean() / h, rel=1e-6)

    for (method, kind, name), rec in by.items():
        if method == "nn-transfer":
            assert rec["pmd"] < by[("rest-pose", kind, name)]["pmd"], (kind, name)
    # The rotation-transfer truth is ~2 % of height; a sane transfer lands near it.
    assert by[("nn-transfer", "ret", "CesiumMan→RiggedFigure")]["pmd"] < 0.03
