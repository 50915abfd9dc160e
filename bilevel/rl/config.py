"""``PPOConfig``: the hyperparameters of :class:`~bilevel.rl.ppo.PPO`, validated on construction."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class PPOConfig:
    """Hyperparameters of :class:`PPO`. Defaults follow CleanRL's ``ppo_continuous_action``."""

    num_steps: int = 2048
    """Steps per environment per rollout; a rollout holds ``num_steps × num_envs`` steps."""
    gamma: float = 0.99
    """Discount factor, in [0, 1]."""
    gae_lambda: float = 0.95
    """λ of generalised advantage estimation, in [0, 1]."""
    num_minibatches: int = 32
    """Minibatches per epoch; the rollout is split into this many (nearly) equal parts."""
    update_epochs: int = 10
    """Passes over the rollout per update."""
    clip_coef: float = 0.2
    """Surrogate clipping: the ratio is clipped to [1 − clip_coef, 1 + clip_coef]."""
    clip_vloss: bool = True
    """Clip the value update around the old value estimate (same ``clip_coef``)."""
    ent_coef: float = 0.0
    """Weight of the entropy bonus."""
    vf_coef: float = 0.5
    """Weight of the value loss."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clipping threshold."""
    target_kl: float | None = None
    """Stop the update early once a minibatch's approximate KL exceeds 1.5 × target_kl
    (as Stable-Baselines3); ``None`` disables it."""
    learning_rate: float = 3e-4
    """Adam learning rate (the initial one when ``anneal_lr``)."""
    anneal_lr: bool = True
    """Decay the learning rate linearly to 0 over the ``total_steps`` given to
    :meth:`PPO.train` (no effect when :meth:`PPO.iterate` is called directly)."""
    adam_eps: float = 1e-5
    """ε of Adam."""
    norm_obs: bool = True
    """Normalise observations by a running mean / std."""
    clip_obs: float = 10.0
    """Normalised observations are clipped to [−clip_obs, clip_obs]."""
    norm_reward: bool = True
    """Divide rewards by the running std of the discounted return (SB3 ``VecNormalize``)."""
    clip_reward: float = 10.0
    """Scaled rewards are clipped to [−clip_reward, clip_reward]."""
    norm_adv: bool = True
    """Normalise advantages per minibatch."""
    projection_coef: float = 0.0
    """Weight of the projection-residual penalty ‖z*(μ) − μ‖² (``BilevelPolicy.evaluate(
    ..., projection_residual=True)``); 0 disables it. Ignored in mode ``none``."""
    seed: int = 0
    """Seed of torch's global generator and of the first environment reset."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first field with a bad value."""
        def bad(name: str, why: str) -> ValueError:
            return ValueError(f"PPOConfig.{name} {why}, got {getattr(self, name)!r}")

        for name in ("num_steps", "num_minibatches", "update_epochs"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise bad(name, "must be a positive integer")
        def number(value: object) -> bool:  # a bool is not a number here (True == 1)
            return (not isinstance(value, bool) and isinstance(value, int | float)
                    and math.isfinite(value))

        for name in ("gamma", "gae_lambda"):
            value = getattr(self, name)
            if not (number(value) and 0.0 <= value <= 1.0):
                raise bad(name, "must lie in [0, 1]")
        for name in ("clip_coef", "max_grad_norm", "learning_rate", "adam_eps",
                     "clip_obs", "clip_reward"):
            value = getattr(self, name)
            if not (number(value) and value > 0):
                raise bad(name, "must be a positive finite number")
        for name in ("ent_coef", "vf_coef", "projection_coef"):
            value = getattr(self, name)
            if not (number(value) and value >= 0):
                raise bad(name, "must be a non-negative finite number")
        if self.target_kl is not None and not (
            number(self.target_kl) and self.target_kl > 0
        ):
            raise bad("target_kl", "must be None or a positive number")
        for name in ("clip_vloss", "anneal_lr", "norm_obs", "norm_reward", "norm_adv"):
            if not isinstance(getattr(self, name), bool):
                raise bad(name, "must be a bool")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise bad("seed", "must be an integer")


__all__ = ["PPOConfig"]
