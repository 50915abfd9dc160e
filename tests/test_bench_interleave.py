"""``bench/_interleave.py``: the order of the cells (A B, B A, …) and the ratio of medians
over shared rounds. A fake clock, no timing."""

from __future__ import annotations

import itertools
import os

import pytest
from test_bench_studies import ROOT
from test_bench_studies import load as _load

iv = _load("_interleave")


def load(name: str):
    """The bench script as a module, the environment left as it was: the scripts set
    ``OMP_NUM_THREADS``/``NUMBA_NUM_THREADS``… at import, which numba re-reads later."""
    saved = dict(os.environ)
    try:
        return _load(name)
    finally:
        os.environ.clear()
        os.environ.update(saved)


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


def test_the_interleaved_benches_keep_their_command_lines():
    qp = load("qp").make_parser()
    a = qp.parse_args(["--small", "--full", "--repeats", "7", "--peer-repeats", "2",
                       "--peers", "native", "moreau", "--sizes", "64"])
    assert (a.repeats, a.peer_repeats, a.peers, a.sizes) == (7, 2, ["native", "moreau"], [64])
    assert qp.parse_args(["--rounds", "3"]).repeats == 3
    env = load("env").make_parser()
    assert env.parse_args([]).locomotion == ["ideal", "go1"]
    b = env.parse_args(["--sizes", "1024", "--threads", "1", "--no-vmas", "--min-time", "3",
                        "--locomotion", "go1"])
    assert (b.sizes, b.threads, b.no_vmas, b.locomotion) == ([1024], [1], True, ["go1"])
    paced = load("deploy_paced").parser().parse_args([])
    assert (paced.hz, paced.backend, paced.blocks[:2]) == (10.0, "numpy", ["hot", "paced"])
    assert load("train").parser().parse_args([]).steps == 50_000


def test_train_bench_reads_the_time_to_success_of_a_record(tmp_path):
    train = load("train")
    got = train.time_to_success(ROOT / "results" / "blct" / "left", 0.98)
    assert got["steps"] == 245760.0 and got["wall_s_recorded"] is None  # no timing.csv there
    (tmp_path / "metrics.csv").write_text("iteration,steps,val/success_rate\n1,10,\n"
                                          "2,20,0.5\n3,30,0.99\n")
    (tmp_path / "timing.csv").write_text("iteration,steps,wall_time_s\n1,10,1.0\n2,20,2.5\n"
                                         "3,30,3.25\n")
    got = train.time_to_success(tmp_path, 0.98)
    assert (got["steps"], got["iteration"], got["wall_s_recorded"]) == (30.0, 3.0, 3.25)
    # iterations 1 (warm-up) and 3 (after the validation at 2) left out: iteration 2's 1.5 s
    timing = train.read_metrics(tmp_path / "timing.csv")
    assert train.iteration_time(timing, eval_every=2) == 1.5

