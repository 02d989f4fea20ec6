"""The Quality section's tables: per-task pivot and the paired comparison, against hand-made records."""

from __future__ import annotations

import pytest

from hmc_usd.eval import suite


def _rec(method, set_name, kind, name, pmd):
    return {"method": method, "set": set_name, "kind": kind, "name": name, "pmd": pmd, "jitter_ratio": 1.0,
            "frames": 10, "vertices": 100, "seconds": 0.1}


RECORDS = [
    _rec("a", "human", "ret", "c1", 0.010), _rec("b", "human", "ret", "c1", 0.020),
    _rec("a", "human", "ret", "c2", 0.030), _rec("b", "human", "ret", "c2", 0.020),
    _rec("a", "human", "ret", "c3", 0.005),  # b did not run c3: left out of the pair
    _rec("a", "real", "ret", "r1", 0.010), _rec("b", "real", "ret", "r1", 0.040),
    _rec("a", "real", "rec", "r1", 0.001), _rec("b", "real", "rec", "r1", 0.0005),
]


def test_paired_ratios_by_hand():
    pr = suite.paired_ratios(RECORDS, "a", "b")
    assert pr["human"][0] == pytest.approx((0.010 + 0.030) / (0.020 + 0.020))
    assert pr["human"][1:] == (1, 2)
    assert pr["real"] == (pytest.approx(0.25), 1, 1)
    assert suite.paired_ratios(RECORDS, "a", "b", kind="rec")["real"] == (pytest.approx(2.0), 0, 1)


def test_paired_table_rows_and_cells():
    text = suite.paired_table(RECORDS, ["a", "b"])
    lines = text.splitlines()
    assert lines[0] == "| a ret. vs | human | real |"
    assert lines[2] == "| b | 1.00× (1/2) | 0.25× (1/1) |"
    assert suite.paired_table(RECORDS, ["a"]) == ""


def test_tables_refuse_two_tasks_with_one_name():
    twice = RECORDS + [_rec("a", "human", "ret", "c1", 0.5)]
    with pytest.raises(ValueError, match="names must be unique"):
        suite.task_table(twice, ["a", "b"])
    with pytest.raises(ValueError, match="names must be unique"):
        suite.paired_ratios(twice, "a", "b")


def test_task_table_pivots_and_marks_the_best():
    lines = suite.task_table(RECORDS, ["a", "b"]).splitlines()
    assert lines[0] == "| set | task | case | frames × vertices | a | b |"
    rows = {tuple(c.strip() for c in ln.split("|")[1:4]): ln for ln in lines[2:]}
    assert rows[("human", "ret.", "c1")].endswith("| **1.000** | 2.000 |")
    assert rows[("human", "ret.", "c2")].endswith("| 3.000 | **2.000** |")
    assert rows[("human", "ret.", "c3")].endswith("| 0.500 | – |")  # alone in its row: nothing to beat
    assert rows[("real", "rec.", "r1")].endswith("| 0.100 | **0.050** |")
    assert len(lines) == 2 + 5
    # equal printed values are both bold; a lone shown method is not bold because a hidden one ran
    tie = [_rec("a", "human", "ret", "t", 0.0046501), _rec("b", "human", "ret", "t", 0.0046499)]
    assert suite.task_table(tie, ["a", "b"]).splitlines()[2].endswith("| **0.465** | **0.465** |")
    assert suite.task_table(tie, ["a"]).splitlines()[2].endswith("| 0.465 |")


def test_colour_limit_ignores_a_baseline_far_off():
    import numpy as np

    from hmc_usd.eval.figure import colour_limit, short_label

    rng = np.random.default_rng(0)
    learned = {f"m{i}": rng.uniform(0, 0.02 * (1 + i), size=(3, 100)) for i in range(3)}
    ref = float(np.percentile(np.concatenate([e.ravel() for e in learned.values()]), 99))
    assert colour_limit(learned) == pytest.approx(ref)
    assert colour_limit({**learned, "rest-pose": np.full((3, 100), 1.0)}) == pytest.approx(ref)
    assert colour_limit({"only": np.full((2, 5), 0.5)}) == pytest.approx(0.5)
    assert short_label("hmc:checkpoint=runs/hmc_fk/best.pt") == "hmc:hmc_fk"
    assert short_label("nn-transfer") == "nn-transfer"
