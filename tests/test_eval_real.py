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


def test_jitter_aggregate_counts_comparison_sets_once():
    rec = lambda s, k, j: {"method": "m", "set": s, "kind": k, "pmd": 0.01, "jitter_ratio": j}  # noqa: E731
    records = [rec("real", "ret", 2.0), rec("human", "ret", 8.0), rec("real-height", "ret", 1000.0),
               rec("real", "rec", 1000.0)]
    agg = suite.aggregate(records)
    assert agg["m"]["jitter_ratio"] == pytest.approx(4.0)  # geometric mean of the two ret. sets only
    assert agg["m"]["real-height/ret"]["pmd"] == pytest.approx(0.01)  # the set still has its column


@pytest.mark.slow
def test_real_height_set_rescores_the_ret_tasks_with_height_root_travel(shared_data):
    tasks, notes = suite.collect_tasks(["real", "real-height"], data_root=shared_data)
    assert notes == []
    hr = [t for t in tasks if t.set == "real-height"]
    assert sorted(t.kind for t in hr) == ["ret", "ret"]
    only_rec, notes = suite.collect_tasks(["real-height"], data_root=shared_data, kinds=("rec",))
    assert only_rec == [] and notes == ["set 'real-height' skipped: it has only ret. tasks"]
    # same task, two ground truths: root travel scaled by hip height vs by total height
    from hmc_usd.eval.real import _files, _skinned
    from hmc_usd.eval.skel_gt import hip_height_ratio

    real = shared_data / "real"
    s = _skinned(str(_files(real, "CesiumMan")[0]), "/World/CesiumMan", ())
    t = _skinned(str(_files(real, "RiggedFigure")[0]), "/World/RiggedFigure", ())
    assert hip_height_ratio(s, t) != pytest.approx(t.height() / s.height(), rel=1e-3)
    by = {(t.set, t.name): t for t in tasks if t.kind == "ret"}
    a, b = by[("real", "CesiumMan→RiggedFigure")], by[("real-height", "CesiumMan→RiggedFigure")]
    times = np.array([1.0, 20.0, 40.0])
    target = a.target_character()
    ga, gb = a.ground_truth(times, target), b.ground_truth(times, target)
    assert ga.shape == gb.shape and np.abs(ga - gb).max() > 1e-4
