"""Tests of blct.experiments.compare: the stored solvability tags and the Table I functions.

No planner or policy runs here: the tables are checked on hand-made EvalResults whose
numbers are known.
"""

from __future__ import annotations

import csv
import io
import math

import numpy as np
import pytest

from blct import scenarios as S
from blct.experiments.paper import PAPER_TABLE_I, SCENARIO_ORDER
from blct.experiments.solvability import load_solvability, solvable_tags, write_solvability
from blct.experiments.tables import (
    csv_table,
    latex_table,
    markdown_table,
    method_metrics,
    success_markdown,
    timing_markdown,
)
from blct.worlds import EvalResult


def _result(scenario, success, execution, length, planning, solvable, collision=None):
    success = np.array(success, bool)
    collision = np.zeros_like(success) if collision is None else np.array(collision, bool)
    return EvalResult(
        scenario=scenario, success=success, collision=collision,
        timeout=~success & ~collision,
        execution_time=np.array(execution, float), path_length=np.array(length, float),
        planning_time=np.array(planning, float), decisions=np.full(success.size, 50.0),
        solvable=np.array(solvable, bool),
    )


@pytest.fixture
def results():
    return {
        "astar": {
            # 3 of 4 succeed; instance 1 (failed, 99 s) must not enter the means
            "left": _result("left", [1, 0, 1, 1], [5.0, 99.0, 7.0, 9.0], [4.0, 50.0, 5.0, 6.0],
                            [0.2, 9.0, 0.3, 0.4], [1, 0, 1, 0]),
        },
        "blct": {
            "left": _result("left", [1, 1, 0, 0], [6.0, 8.0, 30.0, 30.0],
                            [3.0, 5.0, 1.0, 1.0], [0.01, 0.03, 0.5, 0.5], [1, 1, 1, 0],
                            collision=[0, 0, 1, 0]),
            "forward": _result("forward", [1, 1], [2.0, 4.0], [1.5, 2.5], [0.02, 0.04],
                               [1, 1]),
        },
    }


def test_solvability_json_covers_all_test_instances():
    data = load_solvability()
    assert data is not None, "blct/data/solvability.json is missing"
    assert data["config"]["cell"] > 0 and data["planner"]
    for name in S.SCENARIOS:
        tags = data["scenarios"][name]
        assert len(tags) == S.TEST_SET_SIZE
        assert all(isinstance(t, bool) for t in tags)
        assert len(data["reasons"][name]) == S.TEST_SET_SIZE


def test_solvable_tags_fall_back_to_the_geometric_tag():
    data = {"scenarios": {"left": [False, True, None]}}
    tags = solvable_tags("left", [True, False, True, False], data)
    np.testing.assert_array_equal(tags, [False, True, True, False])
    np.testing.assert_array_equal(solvable_tags("right", [True, False], data),
                                  [True, False])
    np.testing.assert_array_equal(solvable_tags("left", [True], None), [True])


def test_method_metrics_on_hand_made_results(results):
    m = method_metrics(results["astar"]["left"])
    assert m["success"] == pytest.approx(0.75)
    assert m["success_solvable"] == pytest.approx(1.0)  # instances 0 and 2, both succeed
    assert m["solvable"] == 2
    assert m["execution_s"] == pytest.approx(7.0)  # over successes only
    assert m["length_m"] == pytest.approx(5.0)
    assert m["planning_s"] == pytest.approx(0.3)
    b = method_metrics(results["blct"]["left"])
    assert b["success"] == pytest.approx(0.5)
    assert b["success_solvable"] == pytest.approx(2 / 3)
    assert b["collision"] == pytest.approx(0.25)
    assert b["execution_s"] == pytest.approx(7.0) and b["length_m"] == pytest.approx(4.0)


def test_tables_show_our_values_beside_the_papers(results):
    md = markdown_table(results)
    rows = {line.split("|")[1].strip(): line for line in md.splitlines()[2:]}
    assert set(rows) == {"A*", "BLCT"}
    assert "75% (69%)" in rows["A*"] and "7.00 (7.30)" in rows["A*"]
    assert "0.300 (0.392)" in rows["A*"] and "5.00 (4.37)" in rows["A*"]
    assert "50% (74%)" in rows["BLCT"] and "100% (72%)" in rows["BLCT"]
    assert "— (63%)" in rows["A*"]  # a scenario this method was not run on
    head = md.splitlines()[0]
    assert head.index("success L") < head.index("success F")  # the paper's L/F order

    tex = latex_table(results)
    assert "75\\% (69\\%)" in tex and "7.00 (7.30)" in tex and "0.300 (0.392)" in tex
    assert "\\begin{tabular}" in tex and tex.count("\\\\ \\hline") == 2

    succ = success_markdown(results)
    assert "100% (of 2)" in succ and "67% (of 3)" in succ and "25%" in succ

    rows = list(csv.DictReader(io.StringIO(csv_table(results))))
    get = {(r["method"], r["scenario"], r["metric"]): r for r in rows}
    assert float(get["astar", "left", "success"]["ours"]) == pytest.approx(0.75)
    assert float(get["astar", "left", "success"]["paper"]) == pytest.approx(0.69)
    assert float(get["blct", "forward", "execution_s"]["ours"]) == pytest.approx(3.0)
    assert get["blct", "left", "success_solvable"]["paper"] == ""


def test_timing_table_averages_alone_times_over_successes(results):
    batch1 = {"astar": {"left": np.array([0.5, 100.0, 0.7, 0.9])}}
    md = timing_markdown(results, batch1, ["left"])
    rows = {line.split("|")[1].strip(): line for line in md.splitlines()[2:]}
    assert "| 0.300 | 0.700 |" in rows["A*"]  # batched, then alone (0.5, 0.7, 0.9)
    assert "ms" in rows["A*"] and "— | —" in rows["BLCT"]


def test_all_failed_instances_give_empty_means(results):
    r = _result("right", [0, 0], [30.0, 30.0], [1.0, 2.0], [0.1, 0.1], [1, 1])
    m = method_metrics(r)
    assert m["success"] == 0 and math.isnan(m["execution_s"])
    md = markdown_table({"rl": {"right": r}})
    assert "0% (40%)" in md and "— (9.64)" in md


def test_paper_table_matches_design():
    p = PAPER_TABLE_I
    assert p["blct"]["forward"]["planning_s"] == pytest.approx(0.0624)
    assert p["rrtstar"]["left"]["execution_s"] == pytest.approx(11.5545)
    assert [p["rl"][s]["success"] for s in SCENARIO_ORDER] == [0.34, 0.41, 0.40]


def test_write_solvability_writes_only_where_told(tmp_path):
    path = write_solvability({"scenarios": {"left": [True]}, "config": {"a": 1}},
                                     tmp_path / "tags.json")
    assert load_solvability(path)["scenarios"] == {"left": [True]}
    write_solvability({"scenarios": {"right": [False]}}, path)  # merged per scenario
    assert load_solvability(path)["scenarios"] == {"left": [True], "right": [False]}
    with pytest.raises(TypeError):
        write_solvability({})  # no default path: never into the installed package
