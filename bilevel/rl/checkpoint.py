"""Training checkpoints: everything needed to resume training exactly, as plain tensors and
numbers (loadable with ``torch.load(weights_only=True)``).

:func:`state_dict` / :func:`load_state_dict` are PPO's; the pieces every trainer shares —
the random generators (:func:`rng_state`, :func:`load_rng_state`) and the environment with
the observation to act on next (:func:`env_state`, :func:`load_env_state`) — are used by
:class:`~bilevel.rl.sac.SAC` too."""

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
    env = env_state(ppo)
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
        "rng": rng_state(ppo.device),
        "config": {f.name: getattr(ppo.config, f.name) for f in fields(ppo.config)},
        **env,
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
    load_rng_state(state["rng"], ppo.device)
    load_env_state(ppo, state)


class _Acting(Protocol):
    """A trainer that steps an environment: what :func:`env_state` reads and writes."""

    _next_obs: Tensor | None
    _next_context: Context

    @property
    def env(self) -> Any: ...
    @property
    def device(self) -> torch.device: ...
    def _to_device(self, context: Context) -> Context: ...


def rng_state(device: torch.device) -> dict[str, Tensor]:
    """The states of torch's global generators (the CUDA one of ``device`` too)."""
    rng: dict[str, Tensor] = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        rng["cuda"] = torch.cuda.get_rng_state(device)
    return rng


def load_rng_state(rng: dict[str, Tensor], device: torch.device) -> None:
    """Restore :func:`rng_state`."""
    torch.set_rng_state(rng["torch"].cpu())
    if device.type == "cuda" and "cuda" in rng:
        torch.cuda.set_rng_state(rng["cuda"].cpu(), device)


def env_state(trainer: _Acting) -> dict[str, Any]:
    """``{"env", "next_obs", "next_context"}``: the environment's own state when it offers
    ``state_dict`` / ``load_state_dict`` (else ``None``), and the observation / context to
    act on next (only meaningful with the env's state, so ``None`` without it)."""
    env = None
    if hasattr(trainer.env, "state_dict") and hasattr(trainer.env, "load_state_dict"):
        env = trainer.env.state_dict()
    return {
        "env": env,
        "next_obs": trainer._next_obs if env is not None else None,
        "next_context": trainer._next_context if env is not None else None,
    }


def load_env_state(trainer: _Acting, state: dict[str, Any]) -> None:
    """Restore :func:`env_state`; without a stored env state the env is reset on the next
    step the trainer takes."""
    env = state.get("env")
    if env is not None and hasattr(trainer.env, "load_state_dict"):
        trainer.env.load_state_dict(env)
        trainer._next_obs = state["next_obs"].to(trainer.device)
        trainer._next_context = trainer._to_device(state["next_context"])
    else:
        trainer._next_obs, trainer._next_context = None, None
