"""The ``LowerLevel`` protocol: the shipped layers satisfy it, and a user-written one trains."""

from __future__ import annotations

import math

import pytest
import torch
from torch import Tensor, nn

from bilevel import BallLayer, BilevelPolicy, LowerLevel, QPLayer
from bilevel.info import SOLVED, QPInfo
from bilevel.nls.theseus_extra import theseus_available
from bilevel.rl.config import PPOConfig
from bilevel.rl.ppo import PPO
from tests.test_ppo import PointEnv

torch.set_num_threads(1)


def test_qp_layer_is_a_lower_level():
    assert isinstance(QPLayer("native", "implicit"), LowerLevel)
    assert isinstance(QPLayer("native", "detached"), LowerLevel)


def test_ball_layer_is_a_lower_level():
    assert isinstance(BallLayer(), LowerLevel)


@pytest.mark.skipif(not theseus_available(), reason="theseus-ai not installed")
def test_nls_layer_is_a_lower_level():
    from bilevel import NLSLayer

    assert isinstance(NLSLayer("gauss_newton", gradient="implicit"), LowerLevel)


def test_objects_without_gradient_or_call_are_not_lower_levels():
    assert not isinstance(lambda problem: problem, LowerLevel)  # no ``gradient``
    assert not isinstance(object(), LowerLevel)


class BoxClamp(nn.Module):
    """A user-written lower level: clamp the desired command into a per-instance box."""

    gradient = "implicit"  # autograd of clamp: identity inside the box, zero outside

    def forward(self, problem: tuple[Tensor, Tensor]) -> tuple[Tensor, QPInfo]:
        y, vmax = problem
        z = torch.maximum(torch.minimum(y, vmax.unsqueeze(-1)), -vmax.unsqueeze(-1))
        with torch.no_grad():
            B, n = y.shape
            active = torch.cat([y > vmax.unsqueeze(-1), y < -vmax.unsqueeze(-1)], -1)
            info = QPInfo(
                status=torch.full((B,), SOLVED, dtype=torch.long, device=y.device),
                iterations=torch.zeros(B, dtype=torch.long, device=y.device),
                primal_residual=torch.zeros(B, dtype=y.dtype, device=y.device),
                dual_residual=torch.zeros(B, dtype=y.dtype, device=y.device),
                active=active,
                duals=torch.zeros(B, 2 * n, dtype=y.dtype, device=y.device),
            )
        return z, info


def box_builder(y: Tensor, context: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
    return y, context["h"][:, 0]  # PointEnv's speed box |v_i| ≤ vmax


def test_user_lower_level_plugs_into_policy_and_ppo():
    layer = BoxClamp()
    assert isinstance(layer, LowerLevel)
    torch.manual_seed(0)
    env = PointEnv(8, seed=0)
    policy = BilevelPolicy(env.obs_dim, env.act_dim, lower=box_builder, gradient="implicit",
                           layer=layer, hidden=(16, 16))
    ppo = PPO(policy, env, PPOConfig(num_steps=8, num_minibatches=4, update_epochs=2,
                                     anneal_lr=False, seed=0))
    before = [p.detach().clone() for p in policy.parameters()]
    stats = ppo.iterate()
    assert stats["steps"] == 64
    assert stats["lower/unsolved_frac"] == 0.0
    assert 0.0 <= stats["lower/active_mean"] <= 4.0
    for key in ("loss/policy", "loss/value", "approx_kl"):
        assert math.isfinite(stats[key]), key
    assert all(not torch.equal(a, b) for a, b in zip(before, policy.parameters()))
    obs, ctx = env.reset(seed=3)
    step = policy.act(obs, ctx)
    vmax = ctx["h"][:, :1]
    assert bool((step.action.abs() <= vmax + 1e-6).all())


def test_implicit_mode_refuses_a_detached_user_layer():
    class Detached(BoxClamp):
        gradient = "detached"

    with pytest.raises(ValueError, match="implicit"):
        BilevelPolicy(4, 2, lower=box_builder, gradient="implicit", layer=Detached())
