"""``ConstraintMonitor``: counts the executed actions that leave a task's constraint set.

Why a wrapper: the violation must be judged on what the environment actually receives
(after the adapter's box clip, when it clips) against the state the action was chosen in,
and reported per episode next to the return, so that PPO's training statistics and its
evaluation (both read ``info["episode_metrics"]``) carry it without knowing about it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from bilevel.rl.envs import GymVectorAdapter
from bilevel.rl.policy import Context

from .tasks import VIOLATION_TOL


class ConstraintMonitor:
    """A :class:`~bilevel.rl.envs.BatchedEnv` around a :class:`GymVectorAdapter` that adds
    ``violations`` (steps whose sent action violated the set by > ``tol``), ``excess``
    (the largest violation of the episode, ≤ 0 when none) and ``clipped`` (steps the
    adapter clipped) to ``info["episode_metrics"]``."""

    def __init__(self, env: GymVectorAdapter, violation: Callable[[Tensor, Any], Tensor],
                 tol: float = VIOLATION_TOL) -> None:
        self.env, self.violation, self.tol = env, violation, tol
        self.num_envs, self.obs_dim, self.act_dim = env.num_envs, env.obs_dim, env.act_dim
        self.device = env.device
        self._context: Context = None
        self._count = torch.zeros(self.num_envs, dtype=torch.float64)
        self._clipped = torch.zeros(self.num_envs, dtype=torch.float64)
        self._excess = torch.full((self.num_envs,), -float("inf"), dtype=torch.float64)

    def _reset_stats(self, mask: Tensor | None = None) -> None:
        if mask is None:
            mask = torch.ones(self.num_envs, dtype=torch.bool)
        self._count[mask] = 0.0
        self._clipped[mask] = 0.0
        self._excess[mask] = -float("inf")

    def reset(self, seed: int | None = None) -> tuple[Tensor, Context]:
        obs, context = self.env.reset(seed=seed)
        self._context = context
        self._reset_stats()
        return obs, context

    def step(self, action: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Context, dict]:
        sent = action.detach().to("cpu", torch.float64)
        if self.env.clip_actions:
            low = self.env.action_low.to(torch.float64)
            high = self.env.action_high.to(torch.float64)
            sent = torch.minimum(torch.maximum(sent, low), high)
        # the adapter sends the action in the action space's dtype (float32 for MuJoCo)
        sent = sent.to(torch.float32).to(torch.float64)
        context = self._context
        ctx = None if context is None else context.to("cpu") if isinstance(context, Tensor) \
            else {k: v.to("cpu") for k, v in context.items()}
        excess = self.violation(sent, ctx).to(torch.float64)
        obs, reward, terminated, truncated, next_context, info = self.env.step(action)
        self._count += (excess > self.tol).to(torch.float64)
        self._clipped += info["action_clipped"].to("cpu", torch.float64)
        self._excess = torch.maximum(self._excess, excess)
        metrics = info["episode_metrics"]
        metrics["violations"] = self._count.clone().to(metrics["return"].dtype)
        metrics["excess"] = self._excess.clone().to(metrics["return"].dtype)
        metrics["clipped"] = self._clipped.clone().to(metrics["return"].dtype)
        self._reset_stats((terminated | truncated).to("cpu"))
        self._context = next_context
        return obs, reward, terminated, truncated, next_context, info

    def close(self) -> None:
        self.env.close()
