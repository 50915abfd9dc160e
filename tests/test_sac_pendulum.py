"""SAC learns Pendulum-v1 under a state-dependent power limit |τ·ω| ≤ 2 (on top of |τ| ≤ 2),
every executed torque projected by the QP; a uniformly random (projected) policy stays far
below the threshold."""

from __future__ import annotations

import time

import pytest
import torch

from bilevel import QP
from bilevel.rl.envs import GymVectorAdapter
from bilevel.rl.evaluation import evaluate_episodes
from bilevel.rl.sac import SAC
from bilevel.rl.sac_config import SACConfig
from bilevel.rl.sac_policy import BilevelActor

pytest.importorskip("gymnasium")
torch.set_num_threads(1)

P, T_MAX = 2.0, 2.0
THRESHOLD = -800.0  # mean deterministic return over 5 episodes (uniform random: −1,374)


def power_limit(y: torch.Tensor, omega: torch.Tensor) -> QP:
    """z* = argmin ½(z − y)² s.t. ±ωz ≤ P, |z| ≤ T_MAX."""
    w = omega.to(y.dtype)
    G = torch.stack([w, -w, torch.ones_like(w), -torch.ones_like(w)], dim=1)
    return QP(torch.eye(1, dtype=y.dtype), -y, G, torch.tensor([P, P, T_MAX, T_MAX],
                                                                dtype=y.dtype))


def omega(obs, info) -> torch.Tensor:  # the raw angular velocity, obs[2]
    return torch.as_tensor(obs[:, 2:3])


def make_env(num_envs: int) -> GymVectorAdapter:
    return GymVectorAdapter.make("Pendulum-v1", num_envs, clip_actions=False, context_fn=omega)


def train(mode: str, steps: int, seed: int = 0) -> tuple[SAC, float]:
    torch.manual_seed(seed)
    actor = BilevelActor(3, 1, power_limit, gradient=mode, hidden=(64, 64),
                         action_scale=T_MAX)
    sac = SAC(actor, make_env(1), SACConfig(learning_starts=1000, batch_size=128, seed=seed))
    start = time.perf_counter()
    sac.train(steps)
    return sac, time.perf_counter() - start


def evaluate(predict, episodes: int = 5) -> float:
    env = make_env(episodes)
    result = evaluate_episodes(predict, env, episodes, seed=7)
    env.close()
    return result["return"]


def test_random_projected_policy_is_below_the_threshold():
    gen = torch.Generator().manual_seed(0)
    actor = BilevelActor(3, 1, power_limit, gradient="implicit", action_scale=T_MAX)

    def random_policy(obs: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        sample = (torch.rand(obs.shape[0], 1, generator=gen) * 2 - 1) * T_MAX
        return actor.execute(sample, context).action

    assert evaluate(random_policy) < THRESHOLD - 200


def test_sac_implicit_learns_pendulum_under_a_power_limit():
    """6k steps (17–19 s on one core): −534 at seed 0, −1,165 untrained (same episodes);
    at 10k steps (the slow test) detached −437, straight-through −446, implicit −451."""
    sac, _ = train("implicit", 6000)
    executed = []

    def predict(obs: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        action = sac.predict(obs, context)
        executed.append((action.double() * context.double()).abs().max())
        return action

    assert evaluate(predict) > THRESHOLD
    assert float(torch.stack(executed).max()) <= P + 1e-6  # every torque within the limit
    changed = (sac.buffer.action - sac.buffer.sample).abs() > 1e-6
    assert float(changed[: len(sac.buffer)].float().mean()) > 0.1  # the limit binds


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["detached", "straight_through", "implicit"])
def test_sac_learns_pendulum_under_a_power_limit_in_every_projected_mode(mode: str):
    sac, _ = train(mode, 10_000)
    assert evaluate(sac.predict) > THRESHOLD
