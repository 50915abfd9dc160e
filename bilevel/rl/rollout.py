"""A PPO rollout: its storage, GAE(λ) over it, and the tally of what the lower level did."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from bilevel.info import FAILED, RELAXED, SOLVED
from bilevel.rl.policy import Context


def compute_gae(
    rewards: Tensor,
    values: Tensor,
    next_values: Tensor,
    terminated: Tensor,
    dones: Tensor,
    gamma: float,
    gae_lambda: float,
) -> tuple[Tensor, Tensor]:
    """Generalised advantage estimation over a ``(T, N)`` rollout.

    Args:
        rewards: r_t.
        values: V(s_t).
        next_values: V of the *true* successor of step t: V(s_{t+1}) inside an episode,
            V(final_obs) where the episode was truncated (ignored where terminated).
        terminated: the episode ended in a terminal state at t (no bootstrap).
        dones: the episode ended at t for any reason (terminated or truncated); the
            advantage recursion does not cross it.
        gamma, gae_lambda: discount and λ.

    Returns:
        ``(advantages, returns)`` with ``returns = advantages + values``.
    """
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    nonterminal = 1.0 - terminated.to(rewards.dtype)
    not_done = 1.0 - dones.to(rewards.dtype)
    for t in reversed(range(rewards.shape[0])):
        delta = rewards[t] + gamma * next_values[t] * nonterminal[t] - values[t]
        last = delta + gamma * gae_lambda * not_done[t] * last
        advantages[t] = last
    return advantages, advantages + values


def explained_variance(pred: Tensor, target: Tensor) -> float:
    """1 − Var(target − pred) / Var(target) (nan when the target is constant)."""
    var = target.var(unbiased=False)
    if float(var) == 0.0:
        return float("nan")
    return float(1.0 - (target - pred).var(unbiased=False) / var)


# =========================================================================== rollout
@dataclass
class Rollout:
    """One rollout, every tensor leading with ``(T, N)`` = (num_steps, num_envs)."""

    obs: Tensor  # (T, N, obs_dim), normalised as the policy saw them
    contexts: Context  # stacked: (T, N, ...) per tensor
    samples: Tensor  # (T, N, act_dim), PolicyStep.sample
    log_probs: Tensor  # (T, N)
    values: Tensor  # (T, N)
    rewards: Tensor  # (T, N), scaled when norm_reward
    terminated: Tensor  # (T, N) bool
    dones: Tensor  # (T, N) bool, terminated | truncated
    next_values: Tensor  # (T, N), V of the true successor (see compute_gae)
    advantages: Tensor  # (T, N)
    returns: Tensor  # (T, N)
    episode_metrics: dict[str, Tensor]  # key -> (E,) over the E episodes that finished
    lower_stats: dict[str, float]  # lower-level statistics of the executed actions
    projection_stats: dict[str, float] | None = None  # PPO(..., projection_metrics=True)


# =========================================================================== projection tally
class _ProjectionTally:
    """How the lower level changed the executed actions during one rollout."""

    def __init__(self) -> None:
        self.calls = self.actions = self.changed = 0
        self.solved = self.relaxed = self.failed = 0
        self.dist_sum = self.dist_max = self.seconds = 0.0

    def add(self, step: Any) -> None:
        diff = (step.action - step.sample).detach().to(torch.float64)
        dist = diff.norm(dim=-1)
        tol = 1e-5 * (1.0 + step.sample.detach().abs().amax(-1).to(torch.float64))
        status = step.info.status
        self.calls += 1
        self.actions += int(dist.numel())
        self.changed += int((diff.abs().amax(-1) > tol).sum())
        self.dist_sum += float(dist.sum())
        self.dist_max = max(self.dist_max, float(dist.max())) if dist.numel() else self.dist_max
        self.solved += int((status == SOLVED).sum())
        self.relaxed += int((status == RELAXED).sum())
        self.failed += int((status == FAILED).sum())
        self.seconds += float(step.projection_seconds)

    def stats(self) -> dict[str, float]:
        n = max(self.actions, 1)
        return {
            "projection/changed_frac": self.changed / n,
            "projection/distance_mean": self.dist_sum / n,
            "projection/distance_max": self.dist_max,
            "projection/solved": float(self.solved),
            "projection/relaxed": float(self.relaxed),
            "projection/failed": float(self.failed),
            "projection/calls": float(self.calls),
            "projection/us_per_call": 1e6 * self.seconds / max(self.calls, 1),
            "projection/us_per_action": 1e6 * self.seconds / n,
        }


__all__ = ["Rollout", "compute_gae", "explained_variance"]
