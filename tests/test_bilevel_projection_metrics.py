"""PPO(..., projection_metrics=True) reports how the lower level changed the actions;
off by default, so existing records (DQCT's metrics.csv) keep their columns."""

from __future__ import annotations

import pytest
import torch

from bilevel import BilevelPolicy
from bilevel.rl.config import PPOConfig
from bilevel.rl.ppo import PPO
from tests.test_ppo import PointEnv, point_lower

torch.set_num_threads(1)
KEYS = ("projection/changed_frac", "projection/distance_mean", "projection/distance_max",
        "projection/solved", "projection/relaxed", "projection/failed", "projection/calls",
        "projection/us_per_call", "projection/us_per_action")


def make(mode: str, metrics: bool) -> PPO:
    torch.manual_seed(0)
    env = PointEnv(8, seed=0)
    policy = BilevelPolicy(4, 2, None if mode == "none" else point_lower, gradient=mode,
                           hidden=(16,), init_log_std=0.5)
    config = PPOConfig(num_steps=8, num_minibatches=2, update_epochs=1, seed=0)
    return PPO(policy, env, config, projection_metrics=metrics)


@pytest.mark.parametrize("mode", ["detached", "straight_through", "implicit"])
def test_metrics_are_reported_and_consistent(mode: str):
    stats = make(mode, True).iterate()
    assert all(k in stats for k in KEYS)
    assert stats["projection/calls"] == 8
    assert stats["projection/solved"] + stats["projection/relaxed"] + \
        stats["projection/failed"] == 64
    assert 0 < stats["projection/changed_frac"] <= 1  # std e^0.5 leaves the box often
    assert 0 < stats["projection/distance_mean"] <= stats["projection/distance_max"]
    assert stats["projection/us_per_call"] > 0
    assert stats["projection/us_per_action"] == pytest.approx(
        stats["projection/us_per_call"] / 8)


def test_changed_share_matches_a_hand_count():
    ppo = make("detached", True)
    rollout = ppo.collect()
    # in mode detached the executed action is the projection of the stored sample
    a = rollout.samples.reshape(-1, 2)
    ctx = {k: v.reshape(-1, *v.shape[2:]) for k, v in rollout.contexts.items()}
    z, _ = ppo.policy.project(a, ctx)
    changed = int(((z - a).abs().amax(-1) > 1e-5 * (1 + a.abs().amax(-1))).sum())
    stats = rollout.projection_stats
    assert stats["projection/changed_frac"] == pytest.approx(changed / a.shape[0])
    assert stats["projection/distance_mean"] == pytest.approx(
        float((z - a).double().norm(dim=-1).mean()), rel=1e-5)


def test_off_by_default_and_absent_without_a_lower_level():
    assert not any(k.startswith("projection/") for k in make("implicit", False).iterate())
    assert not any(k.startswith("projection/") for k in make("none", True).iterate())
