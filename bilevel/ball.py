"""``BallLayer``: exact, differentiable Euclidean projection onto a ball (a second-order cone).

Why closed form rather than cone rows in the native QP solver: the projection of y onto
{z : ‖z − c‖ ≤ r} is ``c + (y − c)·min(1, r/‖y − c‖)`` — one norm per instance, exact to
rounding, and its Jacobian, ``I`` inside and ``(r/‖d‖)(I − d̂d̂ᵀ)`` outside (d = y − c),
is what autograd computes from that formula. An interior-point cone solver would be an
approximation of this at a thousand times the cost; the theseus NLS path (a hinge penalty)
is neither exact nor fast. The ball is the set an action-constrained task such as
Reacher + L2 (a₁² + a₂² ≤ 0.05) needs; a ball on some coordinates only is the ball on
those coordinates (pass ``dims``) with the others left as they are, which is still exact.

The layer plugs into :class:`~bilevel.BilevelPolicy` like a :class:`~bilevel.QPLayer`:
``z, info = layer(problem)`` with a :class:`BallProblem` from the builder, a ``gradient``
attribute, and a :class:`~bilevel.info.QPInfo` report (every instance SOLVED; ``active``
marks a projected instance, ``duals`` its multiplier λ = ‖d‖/r − 1 of ½‖z − y‖² +
λ/2·(‖z − c‖² − r²)).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor, nn

from bilevel.info import SOLVED, QPInfo
from bilevel.qp.problem import check_field

Gradient = Literal["implicit", "detached"]


@dataclass
class BallProblem:
    """Project ``y`` onto ``{z : ‖z[dims] − center‖₂ ≤ radius}``, per instance.

    Args:
        y: (B, n) points to project.
        radius: (B,) or a scalar, > 0.
        center: (B, k) or (k,) or ``None`` (the origin), k = the number of ``dims``.
        dims: the coordinates the ball constrains (``None``: all n).

    y and the center must be finite: a NaN or inf is a ValueError naming the field (as for
    a :class:`~bilevel.QP`), not a NaN z reported SOLVED.
    """

    y: Tensor
    radius: Tensor | float
    center: Tensor | None = None
    dims: Sequence[int] | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.y, Tensor) or self.y.ndim != 2:
            shape = getattr(self.y, "shape", type(self.y).__name__)
            raise ValueError(f"BallProblem.y must be a (B, n) tensor, got {shape}")
        check_field("y", self.y, 1, owner="BallProblem")
        radius = torch.as_tensor(self.radius, dtype=self.y.dtype, device=self.y.device)
        radius = radius.expand(self.y.shape[0]) if radius.ndim == 0 else radius
        if radius.shape != (self.y.shape[0],):
            raise ValueError(f"BallProblem.radius must be a scalar or ({self.y.shape[0]},), "
                             f"got shape {tuple(radius.shape)}")
        if not bool(torch.isfinite(radius).all()) or bool((radius <= 0).any()):
            raise ValueError("BallProblem.radius must be finite and > 0")
        self.radius = radius
        k = self.y.shape[1] if self.dims is None else len(self.dims)
        if self.center is not None:
            if not isinstance(self.center, Tensor):
                raise TypeError("BallProblem.center must be a torch.Tensor or None, got "
                                f"{type(self.center).__name__}")
            check_field("center", self.center, 1, owner="BallProblem")  # dims, finite
            if self.center.shape[-1] != k:
                raise ValueError(f"BallProblem.center must have {k} entries per instance, "
                                 f"got shape {tuple(self.center.shape)}")


class BallLayer(nn.Module):
    """Closed-form projection onto a ball; see the module docstring.

    Args:
        gradient: ``"implicit"`` (the exact Jacobian of the projection, through autograd
            of the closed form) or ``"detached"`` (no gradient).
    """

    def __init__(self, gradient: Gradient = "implicit") -> None:
        super().__init__()
        if gradient not in ("implicit", "detached"):
            raise ValueError(f"unknown gradient mode {gradient!r}; choose implicit or detached")
        self.gradient = gradient

    def extra_repr(self) -> str:
        return f"gradient={self.gradient!r}"

    def forward(self, problem: BallProblem) -> tuple[Tensor, QPInfo]:
        if not isinstance(problem, BallProblem):
            raise TypeError(f"BallLayer expects a BallProblem, got {type(problem).__name__}")
        if self.gradient == "detached":
            with torch.no_grad():
                return _project(problem)
        return _project(problem)


def _project(p: BallProblem) -> tuple[Tensor, QPInfo]:
    y = p.y
    sub = y if p.dims is None else y[:, list(p.dims)]
    center = torch.zeros_like(sub) if p.center is None else p.center.to(sub).expand_as(sub)
    d = sub - center
    # sqrt of a clamped square norm: finite gradients at d = 0 (where the scale is 1).
    norm = (d * d).sum(-1).clamp_min(torch.finfo(y.dtype).tiny).sqrt()
    radius = p.radius
    assert isinstance(radius, Tensor)  # made a (B,) tensor by __post_init__
    scale = radius / torch.maximum(norm, radius)  # min(1, r/‖d‖), exactly 1 inside
    projected = center + d * scale.unsqueeze(-1)
    if p.dims is None:
        z = projected
    else:
        z = y.clone()
        z[:, list(p.dims)] = projected
    with torch.no_grad():
        outside = norm > radius
        B = y.shape[0]
        excess = ((projected - center).norm(dim=-1) - radius).clamp_min(0)
        info = QPInfo(
            status=torch.full((B,), SOLVED, dtype=torch.long, device=y.device),
            iterations=torch.zeros(B, dtype=torch.long, device=y.device),
            primal_residual=excess.detach(),
            dual_residual=torch.zeros(B, dtype=y.dtype, device=y.device),
            active=outside.unsqueeze(-1),
            duals=torch.where(outside, norm / radius - 1, torch.zeros_like(norm)).unsqueeze(-1),
        )
    return z, info


__all__ = ["BallLayer", "BallProblem"]
