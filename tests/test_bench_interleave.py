"""``bench/_interleave.py``: the order of the cells (A B, B A, …) and the ratio of medians
over shared rounds. A fake clock, no timing."""

from __future__ import annotations

import itertools

import pytest
from test_bench_studies import load

iv = load("_interleave")


def test_two_cells_run_a_b_b_a():
    names = [n for _, n in iv.order(["A", "B"], 4)]
    assert names == ["A", "B", "B", "A", "A", "B", "B", "A"]
    assert [r for r, _ in iv.order(["A", "B"], 2)] == [0, 0, 1, 1]


def test_more_cells_go_forward_then_back_and_slow_cells_stop_early():
    assert [n for _, n in iv.order(["A", "B", "C"], 2)] == ["A", "B", "C", "C", "B", "A"]
    got = iv.order(["A", "B", "C"], 3, rounds_of={"C": 1})
    assert got == [(0, "A"), (0, "B"), (0, "C"), (1, "B"), (1, "A"), (2, "A"), (2, "B")]


def test_interleave_calls_in_order_and_ratio_of_medians():
    calls = []
    walls = {"A": itertools.cycle([1.0, 3.0, 2.0]), "B": itertools.cycle([4.0, 8.0, 6.0])}

    def clock(fn):
        name = fn()
        calls.append(name)
        return next(walls[name]), 0.5, 2  # 2 units of work per call

    out = iv.interleave({"A": lambda: "A", "B": lambda: "B"}, 3, clock=clock)
    assert calls == ["A", "B", "B", "A", "A", "B"]
    assert [s.round for s in out["A"]] == [0, 1, 2]
    # per unit: A 0.5, 1.5, 1.0 (median 1.0); B 2, 4, 3 (median 3)
    assert iv.ratio_of_medians(out["A"], out["B"]) == pytest.approx(1 / 3)
    assert iv.ratio_of_medians(out["B"], out["A"], value=iv.rate) == pytest.approx(1 / 3)
    assert iv.ratio_of_medians(out["A"], out["B"], what="cpu") == pytest.approx(1.0)
    s = iv.stat(iv.per_unit(out["B"]))
    assert (s.median, s.min, s.max, s.n) == (3.0, 2.0, 4.0, 3)
    assert s.fmt(".1f") == "3.0 [2.0–4.0]"


def test_ratio_uses_only_the_rounds_both_cells_ran():
    S = iv.Sample
    a = [S(0, 1.0, 1.0), S(1, 2.0, 2.0), S(2, 100.0, 100.0)]
    b = [S(0, 2.0, 2.0), S(1, 4.0, 4.0)]
    assert iv.ratio_of_medians(a, b) == pytest.approx(1.5 / 3.0)
    with pytest.raises(ValueError):
        iv.ratio_of_medians(a, [S(5, 1.0, 1.0)])


def test_load_line_names_the_cores():
    load_ = iv.Load().stop()
    assert f"on {load_.cores} cores" in str(load_) and len(load_.as_dict()["after"]) == 3
