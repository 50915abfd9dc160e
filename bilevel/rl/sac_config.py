"""``SACConfig``: the hyperparameters of :class:`~bilevel.rl.sac.SAC`, validated on construction."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class SACConfig:
    """Hyperparameters of :class:`SAC`. Defaults follow CleanRL's ``sac_continuous_action``
    (Haarnoja et al. 2018's twin critics and automatic entropy tuning)."""

    buffer_size: int = 1_000_000
    """Transitions the replay buffer holds."""
    batch_size: int = 256
    """Transitions per gradient step."""
    learning_starts: int = 5_000
    """Environment steps (over all envs) of uniformly random samples before learning starts."""
    train_freq: int = 1
    """Steps per environment between updates (one :meth:`SAC.iterate` collects
    ``train_freq × num_envs`` transitions)."""
    gradient_steps: int = 1
    """Critic updates per :meth:`SAC.iterate`."""
    policy_frequency: int = 2
    """The actor (and α) are updated every ``policy_frequency`` critic updates, that many
    times at once (CleanRL's delayed update, as TD3)."""
    target_frequency: int = 1
    """Critic updates between Polyak updates of the target critics."""
    gamma: float = 0.99
    """Discount factor, in [0, 1]."""
    tau: float = 0.005
    """Polyak coefficient of the target critics, in (0, 1]."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 1e-3
    """Adam learning rate of the twin critics."""
    alpha: float = 0.2
    """Entropy temperature (the initial one when ``autotune``)."""
    autotune: bool = True
    """Learn α so that the policy's entropy tracks ``target_entropy``."""
    alpha_lr: float = 1e-3
    """Adam learning rate of log α (``autotune`` only)."""
    target_entropy: float | None = None
    """Entropy target of ``autotune``; ``None`` is −act_dim."""
    adam_eps: float = 1e-8
    """ε of the three Adam optimisers."""
    max_grad_norm: float | None = None
    """Global gradient-norm clipping of the actor and of the critics; ``None`` disables it."""
    seed: int = 0
    """Seed of torch's global generator and of the first environment reset."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first field with a bad value."""
        def bad(name: str, why: str) -> ValueError:
            return ValueError(f"SACConfig.{name} {why}, got {getattr(self, name)!r}")

        def integer(value: object) -> bool:  # a bool is not an integer here (True == 1)
            return not isinstance(value, bool) and isinstance(value, int)

        def number(value: object) -> bool:
            return (not isinstance(value, bool) and isinstance(value, int | float)
                    and math.isfinite(value))

        for name in ("buffer_size", "batch_size", "train_freq", "gradient_steps",
                     "policy_frequency", "target_frequency"):
            value = getattr(self, name)
            if not (integer(value) and value >= 1):
                raise bad(name, "must be a positive integer")
        if not (integer(self.learning_starts) and self.learning_starts >= 0):
            raise bad("learning_starts", "must be a non-negative integer")
        if not (number(self.gamma) and 0.0 <= self.gamma <= 1.0):
            raise bad("gamma", "must lie in [0, 1]")
        if not (number(self.tau) and 0.0 < self.tau <= 1.0):
            raise bad("tau", "must lie in (0, 1]")
        for name in ("actor_lr", "critic_lr", "alpha_lr", "adam_eps"):
            value = getattr(self, name)
            if not (number(value) and value > 0):
                raise bad(name, "must be a positive finite number")
        if not isinstance(self.autotune, bool):
            raise bad("autotune", "must be a bool")
        if not (number(self.alpha) and self.alpha >= 0 and (self.alpha > 0 or not self.autotune)):
            raise bad("alpha", "must be a non-negative finite number (positive with autotune)")
        if self.target_entropy is not None and not number(self.target_entropy):
            raise bad("target_entropy", "must be None or a finite number")
        if self.max_grad_norm is not None and not (
            number(self.max_grad_norm) and self.max_grad_norm > 0
        ):
            raise bad("max_grad_norm", "must be None or a positive number")
        if not integer(self.seed):
            raise bad("seed", "must be an integer")


__all__ = ["SACConfig"]
