"""PPO checkpoints: everything needed to resume training exactly, as plain tensors and
numbers (loadable with ``torch.load(weights_only=True)``)."""

from __future__ import annotations

from dataclasses import fields
from typing import Any, Protocol

import torch
from torch import Tensor, nn

from bilevel.rl.adam import Adam
from bilevel.rl.config import PPOConfig
from bilevel.rl.normalize import RewardScaler, RunningMeanStd
from bilevel.rl.policy import Context


class Trainer(Protocol):
    """The training state a checkpoint holds (:class:`bilevel.rl.ppo.PPO` is one; named by
    what is read here, so this module needs nothing of the algorithm's)."""

    global_step: int
    iteration: int
    total_steps: int | None
    _next_obs: Tensor | None
    _next_context: Context

    @property
    def policy(self) -> nn.Module: ...
    @property
    def env(self) -> Any: ...
    @property
    def optimizer(self) -> Adam: ...
    @property
    def obs_rms(self) -> RunningMeanStd | None: ...
    @property
    def reward_scaler(self) -> RewardScaler | None: ...
    @property
    def config(self) -> PPOConfig: ...
    @property
    def device(self) -> torch.device: ...
    def _to_device(self, context: Context) -> Context: ...


def state_dict(ppo: Trainer) -> dict[str, Any]:
    """Everything needed to resume exactly; loadable with ``torch.load(weights_only=True)``."""
    rng: dict[str, Tensor] = {"torch": torch.get_rng_state()}
    if ppo.device.type == "cuda":
        rng["cuda"] = torch.cuda.get_rng_state(ppo.device)
    env_state = None
    if hasattr(ppo.env, "state_dict") and hasattr(ppo.env, "load_state_dict"):
        env_state = ppo.env.state_dict()
    state: dict[str, Any] = {
        "policy": ppo.policy.state_dict(),
        "optimizer": ppo.optimizer.state_dict(),
        "obs_rms": ppo.obs_rms.state_dict() if ppo.obs_rms is not None else None,
        "reward_scaler": (
            ppo.reward_scaler.state_dict() if ppo.reward_scaler is not None else None
        ),
        "global_step": ppo.global_step,
        "iteration": ppo.iteration,
        "total_steps": ppo.total_steps,
        "rng": rng,
        "config": {f.name: getattr(ppo.config, f.name) for f in fields(ppo.config)},
        "env": env_state,
        # The observation / context to act on next are only meaningful with the env.
        "next_obs": ppo._next_obs if env_state is not None else None,
        "next_context": ppo._next_context if env_state is not None else None,
    }
    return state


def load_state_dict(ppo: Trainer, state: dict[str, Any]) -> None:
    """Restore a :func:`state_dict` (the config is kept as constructed)."""
    ppo.policy.load_state_dict(state["policy"])
    ppo.optimizer.load_state_dict(state["optimizer"])
    if ppo.obs_rms is not None and state.get("obs_rms") is not None:
        ppo.obs_rms.load_state_dict(state["obs_rms"])
    if ppo.reward_scaler is not None and state.get("reward_scaler") is not None:
        ppo.reward_scaler.load_state_dict(state["reward_scaler"])
    ppo.global_step = int(state["global_step"])
    ppo.iteration = int(state["iteration"])
    ppo.total_steps = state.get("total_steps")
    torch.set_rng_state(state["rng"]["torch"].cpu())
    if ppo.device.type == "cuda" and "cuda" in state["rng"]:
        torch.cuda.set_rng_state(state["rng"]["cuda"].cpu(), ppo.device)
    env_state = state.get("env")
    if env_state is not None and hasattr(ppo.env, "load_state_dict"):
        ppo.env.load_state_dict(env_state)
        ppo._next_obs = state["next_obs"].to(ppo.device)
        ppo._next_context = ppo._to_device(state["next_context"])
    else:
        ppo._next_obs, ppo._next_context = None, None  # reset on the next collect
