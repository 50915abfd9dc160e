"""Episode evaluation of a trained upper level, shared by PPO and SAC (one loop, so their
evaluation figures are counted the same way)."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from bilevel.rl.envs import BatchedEnv
from bilevel.rl.policy import Context


@torch.no_grad()
def evaluate_episodes(
    predict: Callable[[Tensor, Context], Tensor],
    env: BatchedEnv,
    num_episodes: int = 10,
    seed: int | None = None,
    who: str = "evaluate",
) -> dict[str, float]:
    """Mean episode metrics of ``predict(obs, context) -> action`` on ``env``.

    Each of the env's N copies runs its first ``ceil(num_episodes / N)`` episodes (so short
    episodes are not over-represented). Needs the env to report ``info["episode_metrics"]``
    (``who`` names the caller in the error otherwise).
    """
    per_env = math.ceil(num_episodes / env.num_envs)
    obs, context = env.reset(seed=seed)
    counts = torch.zeros(env.num_envs, dtype=torch.long)
    sums: dict[str, Tensor] = {}
    while bool((counts < per_env).any()):
        action = predict(obs, context)
        obs, _, terminated, truncated, context, info = env.step(action.to(env.device))
        done = (terminated | truncated).cpu()
        take = done & (counts < per_env)
        if bool(take.any()):
            if "episode_metrics" not in info:
                raise ValueError(f"{who} needs an env reporting info['episode_metrics']")
            for key, value in info["episode_metrics"].items():
                value = value.detach().cpu().to(torch.float64)
                sums[key] = sums.get(key, torch.zeros(env.num_envs, dtype=torch.float64))
                sums[key] += torch.where(take, value, torch.zeros_like(value))
        counts += done.long()
    total = per_env * env.num_envs
    result = {key: float(value.sum() / total) for key, value in sums.items()}
    result["episodes"] = float(total)
    return result


__all__ = ["evaluate_episodes"]
