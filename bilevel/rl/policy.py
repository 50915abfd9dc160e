"""``BilevelPolicy``: a Gaussian actor-critic whose actions pass through a lower-level QP.

The upper network gives μ(s). A *lower level* — any callable ``lower(y, context) -> QP``
— builds the QP whose solution z*(y) is the executed action; a :class:`~bilevel.QPLayer`
solves it. Any other *layer* callable as ``z, info = layer(problem)`` with a ``gradient``
attribute works the same way, e.g. :class:`~bilevel.NLSLayer` with a builder returning a
:class:`~bilevel.NLSProblem` (a nonlinear lower level). Where the Gaussian sits, and how
∂/∂φ crosses the lower level, is the gradient mode, the ``gradient`` argument (docs/design.md §3):

=====================  ======================  ===========  ==============================
gradient               distribution            executed     ∂ log π / ∂φ through z*
=====================  ======================  ===========  ==============================
``none``               N(μ, σ)                 a            (no lower level; plain RL)
``detached``           N(μ, σ) over *desired*  z*(a)        not at all (QP = environment)
``straight_through``   N(z*(μ), σ)             z*(a)        identity Jacobian
``implicit``           N(z*(μ), σ)             z*(a)        exact Jacobian (implicit KKT)
=====================  ======================  ===========  ==============================

``a`` is the sample PPO stores and scores; the executed action is a function of it.

**Auxiliary variables.** A lower level may solve for more than the action: with
``aux_dim=k`` the layer's variable is ``z = (action, t)`` of size ``act_dim + k`` (e.g.
``t ≥ |wᵢaᵢ|`` to write Σ|wᵢaᵢ| ≤ c with 2n + 1 rows instead of 2ⁿ facets) and the
action is ``z[..., :act_dim]``; the builder still receives the ``act_dim``-sized y.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
from torch import Tensor, nn
from torch.distributions import Normal

from bilevel.info import QPInfo
from bilevel.lower_level import LowerLevel
from bilevel.qp.layer import QPLayer

PolicyGradient = Literal["none", "detached", "straight_through", "implicit"]
#: the gradient modes of :class:`BilevelPolicy` (its ``gradient`` argument)
GRADIENTS = ("none", "detached", "straight_through", "implicit")
Context = Tensor | Mapping[str, Tensor] | None
Builder = Callable[[Tensor, Any], Any]  # -> QP for a QPLayer, NLSProblem for an NLSLayer


def mlp(sizes: Sequence[int], activation: type[nn.Module] = nn.Tanh, out_gain: float = 1.0):
    """Orthogonally initialised MLP (the PPO convention of CleanRL / SB3)."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        lin = nn.Linear(sizes[i], sizes[i + 1])
        last = i == len(sizes) - 2
        nn.init.orthogonal_(lin.weight, out_gain if last else math.sqrt(2))
        nn.init.zeros_(lin.bias)
        layers.append(lin)
        if not last:
            layers.append(activation())
    return nn.Sequential(*layers)


def check_aux_dim(aux_dim: int) -> None:
    """Refuse an ``aux_dim`` (auxiliary variables of the lower level) that is not a
    non-negative integer; shared by every upper level, as :func:`check_lower`."""
    if isinstance(aux_dim, bool) or not isinstance(aux_dim, int) or aux_dim < 0:
        raise ValueError(f"aux_dim must be a non-negative integer, got {aux_dim!r}")


def check_lower(gradient: str, lower: Builder | None, layer: LowerLevel | None) -> LowerLevel:
    """Validate a gradient mode against its lower level; returns the layer to use (default
    ``QPLayer("native", "implicit")``). Shared by every upper level (PPO's policy, SAC's
    actor), so a mode means the same and is refused for the same reasons everywhere."""
    if gradient not in GRADIENTS:
        raise ValueError(f"unknown gradient mode {gradient!r}; choose one of {GRADIENTS}")
    if gradient != "none" and lower is None:
        raise ValueError(f"gradient {gradient!r} needs a lower level (lower=...)")
    layer = layer if layer is not None else QPLayer("native", "implicit")
    if gradient == "implicit" and getattr(layer, "gradient", "detached") == "detached":
        raise ValueError(
            "gradient 'implicit' needs a layer that differentiates: QPLayer with "
            "gradient='implicit' (or NLSLayer with 'implicit' / 'unrolled' / 'truncated')"
        )
    return layer


def project_action(layer: LowerLevel, lower: Builder, y: Tensor, context: Context,
                   act_dim: int, aux_dim: int) -> tuple[Tensor, QPInfo]:
    """z*(y) through ``layer`` (with its gradient); the action part of z when the lower
    level has auxiliary variables (``aux_dim``, see the module docstring)."""
    z, info = layer(lower(y, context))
    size = act_dim + aux_dim
    if z.shape[-1] != size:
        raise ValueError(
            f"the lower level returned {z.shape[-1]} variables, expected act_dim + "
            f"aux_dim = {act_dim} + {aux_dim} (set aux_dim for auxiliaries)"
        )
    if aux_dim:
        z = z[..., :act_dim]
    return z, info


@dataclass
class PolicyStep:
    """One decision of the policy for a batch (all detached)."""

    sample: Tensor  # (B, n) what PPO stores; ``log_prob`` is its log-density
    action: Tensor  # (B, n) what the environment executes
    log_prob: Tensor  # (B,)
    value: Tensor  # (B,)
    mean: Tensor  # (B, n) mean of the distribution
    info: QPInfo | None  # lower-level report of the executed action
    projection_seconds: float = 0.0  # wall time of the executed action's lower-level call


@dataclass
class Evaluation:
    """Differentiable quantities PPO's loss needs for stored samples."""

    log_prob: Tensor  # (B,)
    entropy: Tensor  # (B,)
    value: Tensor  # (B,)
    projection_residual: Tensor  # (B,) ‖z*(μ) − μ‖² (0 without a lower level)


class BilevelPolicy(nn.Module):
    """Upper network + lower-level QP + value head.

    Args:
        obs_dim: observation size.
        act_dim: size of the command (the QP's variable).
        lower: builder ``lower(y, context) -> QP`` of the lower level (or of the problem
            type ``layer`` solves); required unless ``gradient == "none"``.
        gradient: the gradient mode, see the module docstring.
        layer: the layer solving the lower level (default ``QPLayer("native",
            "implicit")``); any :class:`~bilevel.lower_level.LowerLevel`: a callable
            ``z, info = layer(problem)`` with a ``gradient`` attribute, ``"detached"``
            meaning it does not differentiate.
        hidden: hidden sizes of the actor and the critic.
        init_log_std: initial log standard deviation (state independent, learned).
        action_scale: per-dimension scale of the actor's output (μ = scale · net(s)), so
            the network works in normalised units.
        aux_dim: auxiliary variables of the lower level (see the module docstring): the
            layer returns ``act_dim + aux_dim`` values, the action is the first ``act_dim``.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        lower: Builder | None = None,
        gradient: PolicyGradient = "implicit",
        layer: LowerLevel | None = None,
        hidden: Sequence[int] = (64, 64),
        init_log_std: float = -0.5,
        action_scale: Tensor | Sequence[float] | float = 1.0,
        activation: type[nn.Module] = nn.Tanh,
        aux_dim: int = 0,
    ) -> None:
        super().__init__()
        check_aux_dim(aux_dim)
        layer = check_lower(gradient, lower, layer)
        self.gradient = gradient
        self.lower = lower
        self.layer = layer
        self.obs_dim, self.act_dim, self.aux_dim = obs_dim, act_dim, aux_dim
        self.actor = mlp([obs_dim, *hidden, act_dim], activation, out_gain=0.01)
        self.critic = mlp([obs_dim, *hidden, 1], activation, out_gain=1.0)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(init_log_std)))
        scale = torch.as_tensor(action_scale, dtype=torch.float32).expand(act_dim).clone()
        self.register_buffer("action_scale", scale)

    # ----------------------------------------------------------------- pieces
    def upper(self, obs: Tensor) -> Tensor:
        """μ(s): the upper level's desired command."""
        return self.actor(obs) * self.action_scale

    def value(self, obs: Tensor) -> Tensor:
        return self.critic(obs).squeeze(-1)

    def project(self, y: Tensor, context: Context) -> tuple[Tensor, QPInfo]:
        """z*(y) through the lower level (with the layer's gradient); the action part of z
        when the lower level has auxiliary variables."""
        assert self.lower is not None  # required unless gradient == "none" (never projects)
        return project_action(self.layer, self.lower, y, context, self.act_dim, self.aux_dim)

    def mean(self, obs: Tensor, context: Context) -> tuple[Tensor, Tensor, QPInfo | None]:
        """Mean of the Gaussian per the gradient mode, the raw μ, and the mean projection's info."""
        mu = self.upper(obs)
        if self.gradient in ("none", "detached"):
            return mu, mu, None
        if self.gradient == "straight_through":
            with torch.no_grad():
                z, info = self.project(mu.detach(), context)
            return mu + (z - mu).detach(), mu, info
        z, info = self.project(mu, context)
        return z, mu, info

    def distribution(self, mean: Tensor) -> Normal:
        return Normal(mean, self.log_std.exp().expand_as(mean))

    # ----------------------------------------------------------------- API
    @torch.no_grad()
    def act(self, obs: Tensor, context: Context = None, deterministic: bool = False) -> PolicyStep:
        """Sample (or take the mean), and return what to execute with its log-prob."""
        mean, _, mean_info = self.mean(obs, context)
        dist = self.distribution(mean)
        sample = mean if deterministic else dist.sample()
        info = None
        seconds = 0.0
        if self.gradient == "none":
            action = sample
        elif deterministic and self.gradient != "detached":
            action, info = mean, mean_info
        else:
            start = time.perf_counter()
            action, info = self.project(sample, context)
            seconds = time.perf_counter() - start
        return PolicyStep(
            sample=sample,
            action=action,
            log_prob=dist.log_prob(sample).sum(-1),
            value=self.value(obs),
            mean=mean,
            info=info,
            projection_seconds=seconds,
        )

    def evaluate(
        self, obs: Tensor, context: Context, sample: Tensor, projection_residual: bool = False
    ) -> Evaluation:
        """Log-prob, entropy and value of stored samples, differentiable w.r.t. φ.

        With ``projection_residual`` the penalty ‖z*(μ) − μ‖² is returned too: through
        the exact Jacobian in ``implicit`` mode, with z*(μ) held fixed otherwise (so it
        pulls μ towards the feasible set).
        """
        mean, mu, _ = self.mean(obs, context)
        dist = self.distribution(mean)
        residual = torch.zeros_like(mu[..., 0])
        if projection_residual and self.gradient != "none":
            if self.gradient == "implicit":
                z = mean
            else:
                with torch.no_grad():
                    z, _ = self.project(mu.detach(), context)
            residual = ((z - mu) ** 2).sum(-1)
        return Evaluation(
            log_prob=dist.log_prob(sample).sum(-1),
            entropy=dist.entropy().sum(-1),
            value=self.value(obs),
            projection_residual=residual,
        )
