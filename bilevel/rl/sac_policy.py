"""``BilevelActor`` and ``TwinCritic``: SAC's networks, the actor's actions passing through a
lower level.

The actor is a tanh-squashed Gaussian (Haarnoja et al. 2018): u ~ N(m(s), σ(s)), the
policy's *sample* a = scale · tanh(u), reparameterised so that ∂a/∂φ exists. The executed
action is z*(a), the lower level's solution for the desired command a, in every mode but
``none``. Unlike PPO's score-function gradient, SAC's actor gradient is the critic's
∂Q/∂(action) carried back to φ, so it *does* cross the lower level — how is the gradient
mode (the ``gradient`` argument, the same four names and checks as
:class:`~bilevel.BilevelPolicy`; docs/design.md §3.1):

=====================  ===================  ============================================
gradient               critic's action      actor's action in ``α log π(a|s) − Q(s, ·)``
=====================  ===================  ============================================
``none``               a (= executed)       a (no lower level; plain SAC)
``detached``           a (the sample)       a: the lower level is part of the environment
``straight_through``   z*(a) (executed)     a + (z*(a) − a) held fixed: identity Jacobian
``implicit``           z*(a) (executed)     z*(a): the exact Jacobian (implicit KKT)
=====================  ===================  ============================================

In ``detached`` the critic learns Q(s, a) of the desired command, the projection being
part of the dynamics it learns (the "SAC + projection" baseline of the action-constrained
RL literature); where ∂/∂φ crosses the lower level it learns Q(s, z) of the executed one.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from bilevel.info import QPInfo
from bilevel.lower_level import LowerLevel
from bilevel.rl.policy import (
    Builder,
    Context,
    PolicyGradient,
    check_aux_dim,
    check_lower,
    mlp,
    project_action,
)

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0  # CleanRL's bounds of the actor's log σ(s)


@dataclass
class ActorStep:
    """One decision of the actor for a batch (all detached)."""

    sample: Tensor  # (B, n) the policy's action a
    action: Tensor  # (B, n) what the environment executes, z*(a) (a in mode none)
    info: QPInfo | None  # lower-level report of the executed action
    projection_seconds: float = 0.0  # wall time of the executed action's lower-level call


class BilevelActor(nn.Module):
    """Squashed-Gaussian actor + lower level (see the module docstring).

    Args:
        obs_dim: observation size.
        act_dim: size of the command (the lower level's action variable).
        lower: builder ``lower(y, context)`` of the lower level's problem; required
            unless ``gradient == "none"``.
        gradient: the gradient mode, see the module docstring.
        layer: the :class:`~bilevel.lower_level.LowerLevel` solving it (default
            ``QPLayer("native", "implicit")``); ``implicit`` needs one that differentiates.
        hidden: hidden sizes of the actor (and, by default, of SAC's critics).
        action_scale: per-dimension half-range of a = scale · tanh(u): the box the
            Gaussian is squashed into (the environment's action bounds, symmetric).
        aux_dim: auxiliary variables of the lower level (as :class:`~bilevel.BilevelPolicy`).
    """

    action_scale: Tensor  # a buffer (moves with the module)

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        lower: Builder | None = None,
        gradient: PolicyGradient = "implicit",
        layer: LowerLevel | None = None,
        hidden: Sequence[int] = (256, 256),
        action_scale: Tensor | Sequence[float] | float = 1.0,
        activation: type[nn.Module] = nn.ReLU,
        aux_dim: int = 0,
    ) -> None:
        super().__init__()
        if not hidden:
            raise ValueError("hidden must name at least one hidden layer")
        check_aux_dim(aux_dim)
        self.layer = check_lower(gradient, lower, layer)
        self.gradient, self.lower = gradient, lower
        self.obs_dim, self.act_dim, self.aux_dim = obs_dim, act_dim, aux_dim
        self.hidden = tuple(hidden)
        self.trunk = mlp([obs_dim, *hidden], activation)
        self.trunk.append(activation())
        self.mean_head = nn.Linear(self.hidden[-1], act_dim)
        self.log_std_head = nn.Linear(self.hidden[-1], act_dim)
        scale = torch.as_tensor(action_scale, dtype=torch.float32).expand(act_dim).clone()
        if not bool((scale > 0).all()):
            raise ValueError(f"action_scale must be positive, got {scale.tolist()}")
        self.register_buffer("action_scale", scale)

    # ----------------------------------------------------------------- pieces
    def forward(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """Mean and log σ of the pre-squash Gaussian (log σ smoothly bounded)."""
        h = self.trunk(obs)
        log_std = torch.tanh(self.log_std_head(h))
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)
        return self.mean_head(h), log_std

    def sample(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """A reparameterised sample a = scale · tanh(u) and its log-density log π(a|s)."""
        mean, log_std = self(obs)
        std = log_std.exp()
        u = mean + std * torch.randn_like(mean)
        t = torch.tanh(u)
        normal = -0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
        # change of variables through scale · tanh (CleanRL's 1e-6 keeps the log finite)
        log_prob = normal - torch.log(self.action_scale * (1 - t.pow(2)) + 1e-6)
        return t * self.action_scale, log_prob.sum(-1)

    def deterministic(self, obs: Tensor) -> Tensor:
        """The squashed mean, scale · tanh(m(s)): the action evaluated deterministically."""
        mean, _ = self(obs)
        return torch.tanh(mean) * self.action_scale

    def project(self, y: Tensor, context: Context) -> tuple[Tensor, QPInfo]:
        """z*(y) through the lower level (with the layer's gradient), in y's dtype."""
        assert self.lower is not None  # required unless gradient == "none" (never projects)
        z, info = project_action(self.layer, self.lower, y, context, self.act_dim, self.aux_dim)
        return z.to(y.dtype), info

    def critic_action(self, sample: Tensor, executed: Tensor) -> Tensor:
        """The action the critic learns Q of: the executed one where ∂/∂φ crosses the lower
        level, the policy's sample in ``none`` / ``detached`` (module docstring)."""
        return executed if self.gradient in ("straight_through", "implicit") else sample

    def actor_action(self, sample: Tensor, context: Context) -> Tensor:
        """The action whose Q the actor maximises, differentiable w.r.t. φ per the mode."""
        if self.gradient in ("none", "detached"):
            return sample
        if self.gradient == "straight_through":
            with torch.no_grad():
                z, _ = self.project(sample.detach(), context)
            return sample + (z - sample).detach()
        z, _ = self.project(sample, context)
        return z

    @torch.no_grad()
    def target_action(self, sample: Tensor, context: Context) -> Tensor:
        """The critic's action for a bootstrap sample (no gradient)."""
        if self.gradient in ("none", "detached"):
            return sample
        return self.project(sample, context)[0]

    # ----------------------------------------------------------------- API
    @torch.no_grad()
    def execute(self, sample: Tensor, context: Context) -> ActorStep:
        """What the environment executes for given samples (z*(a); a in mode ``none``)."""
        if self.gradient == "none":
            return ActorStep(sample=sample, action=sample, info=None)
        start = time.perf_counter()
        action, info = self.project(sample, context)
        return ActorStep(sample=sample, action=action, info=info,
                         projection_seconds=time.perf_counter() - start)

    @torch.no_grad()
    def act(self, obs: Tensor, context: Context = None, deterministic: bool = False) -> ActorStep:
        """Sample (or take the squashed mean) and return it with what to execute."""
        sample = self.deterministic(obs) if deterministic else self.sample(obs)[0]
        return self.execute(sample, context)


class TwinCritic(nn.Module):
    """Two Q networks Q₁, Q₂(s, action) (clipped double Q: the target takes their minimum)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (256, 256),
                 activation: type[nn.Module] = nn.ReLU) -> None:
        super().__init__()
        self.q1 = mlp([obs_dim + act_dim, *hidden, 1], activation)
        self.q2 = mlp([obs_dim + act_dim, *hidden, 1], activation)

    def forward(self, obs: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        x = torch.cat([obs, action], -1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)


__all__ = ["ActorStep", "BilevelActor", "TwinCritic"]
