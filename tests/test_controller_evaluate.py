"""The onboard controller inside blct.experiments.evaluate (measured-state protocol) and Table I's
planning
column (blct.experiments.compare: planning per episode at batch one, through the controller)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from blct import scenarios
from blct.checkpoint import load_checkpoint
from blct.controller.controller import Controller
from blct.controller.evaluation import EvaluateController, evaluate_controller
from blct.experiments import compare
from blct.experiments.build import evaluation_ppo
from blct.experiments.evaluate import evaluate, policy_controller
from blct.run_config import RunConfig
from tests.controller_cases import GO1_ROBUST, make_checkpoint


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    # 6 s episodes (60 decisions): the test is about the protocol, not about reaching goals
    return make_checkpoint(tmp_path_factory.mktemp("ev") / "best.pt",
                           [*GO1_ROBUST, "sim.time_limit=6.0"], seed=11, gain=30.0)


def test_evaluate_drives_the_onboard_controller_with_measured_state(ckpt, monkeypatch):
    """evaluate() hands an onboard controller the measured state (start / measure /
    decide); its episodes are the training-time path's (same outcomes, same paths)."""
    blob = load_checkpoint(ckpt)
    cfg = RunConfig.from_dict({**blob["config"], "device": "cpu"})
    ppo, params = evaluation_ppo(cfg, blob), cfg.sim
    layouts = scenarios.test_set("left")[:4]
    seen = []
    real = Controller.batch

    def spy(self, state, *args, **kwargs):
        seen.append(np.asarray(state).shape)
        return real(self, state, *args, **kwargs)

    monkeypatch.setattr(Controller, "batch", spy)
    onboard = evaluate_controller(ckpt, fallback="solver")
    got = evaluate(onboard, "left", params, instances=layouts, seed=2)
    want = evaluate(policy_controller(ppo), "left", params, instances=layouts, seed=2)
    assert seen and all(s[1:] == (5,) and s[0] <= len(layouts) for s in seen)
    np.testing.assert_array_equal(got.success, want.success)
    np.testing.assert_array_equal(got.collision, want.collision)
    np.testing.assert_array_equal(got.decisions, want.decisions)
    np.testing.assert_allclose(got.path_length, want.path_length, atol=1e-4)
    assert (got.planning_time > 0).all()
    with pytest.raises(TypeError, match="measured state"):
        onboard(None, None)
    assert isinstance(onboard, EvaluateController)


def test_table_one_planning_is_batch_one_through_the_controller(ckpt, tmp_path, monkeypatch):
    sizes = []
    real = Controller.batch

    def spy(self, state, *args, **kwargs):
        sizes.append(np.asarray(state).shape[0])
        return real(self, state, *args, **kwargs)

    monkeypatch.setattr(Controller, "batch", spy)
    summary = compare.run_comparison(["left"], ["blct"], {"blct": {"left": ckpt}},
                                     out=tmp_path, instances=2, gifs=False,
                                     train_missing=False, alone=True, log=lambda _: None)
    assert sizes and set(sizes) == {1}  # every onboard decision at batch one
    r = summary["results"]["blct"]["left"]
    alone = np.array(r["per_instance"]["planning_alone_s"])
    ok = np.array(r["per_instance"]["success"], bool)
    assert (alone > 0).all() and "planning_batched_s" in r
    decisions = np.array(r["per_instance"]["decisions"], float)
    assert r["planning_per_decision_s"] == pytest.approx((alone / decisions).mean(), rel=1e-3)
    if ok.any():
        assert r["planning_s"] == pytest.approx(alone[ok].mean(), rel=1e-3)
    else:
        assert r["planning_s"] is None
    md = (tmp_path / "table1.md").read_text()
    assert "each instance alone (batch one" in md and "onboard controller" in md


def test_run_evaluation_goes_through_the_onboard_controller(ckpt, tmp_path, monkeypatch):
    """The command's evaluation, its robustness worlds and its GIF are driven by the onboard
    controller (one per world, with that world's parameters); the outcomes are the
    training-time path's."""
    from blct.controller.evaluation import OnboardEvaluation, onboard_evaluation
    from blct.experiments.run_eval import run_evaluation

    blob = load_checkpoint(ckpt)
    cfg = RunConfig.from_dict({**blob["config"], "device": "cpu",
                               "eval": {"instances": 3, "gif": True, "worlds": ["ideal", "go1"],
                                        "splits": ["standard"], "noise_seeds": 1}})
    ppo = evaluation_ppo(cfg, blob)
    made = []
    real = OnboardEvaluation.__call__

    def spy(self, params=None):
        made.append(params)
        return real(self, params)

    monkeypatch.setattr(OnboardEvaluation, "__call__", spy)
    summary = run_evaluation(ppo, cfg, tmp_path)
    assert summary["controller"] == "onboard"
    distinct = []
    for p in made:
        if p not in distinct:
            distinct.append(p)
    assert len(made) >= 4 and len(distinct) >= 2  # main, the two worlds, the GIF
    assert (tmp_path / "episode.gif").stat().st_size > 0
    want = evaluate(policy_controller(ppo), "left", cfg.sim,
                    instances=scenarios.test_set("left")[:3])
    assert summary["per_instance"]["success"] == want.success.tolist()
    assert summary["per_instance"]["collision"] == want.collision.tolist()
    # no compiled controller for the NLS lower level: the PPO policy
    assert onboard_evaluation(ppo, cfg.sim, {"name": "nls"}) is None
