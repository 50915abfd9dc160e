"""``QPLayer``: one differentiable interface over the QP backends.

``z, info = QPLayer(backend="native", gradient="implicit")(qp)`` solves a batch of QPs
and returns per-instance status in ``info`` (see :class:`~bilevel.info.QPInfo`); it never
raises because one instance of the batch is infeasible.

Contract (native backend): every instance comes back SOLVED with a KKT certificate,
RELAXED (infeasible, the ℓ1-elastic optimum) or FAILED (no certificate, Q not convex),
always with a finite z and the residuals of that z (:class:`~bilevel.info.QPInfo`). Bad
data never reach the solver: :class:`~bilevel.qp.problem.QP` raises a
ValueError naming the field (non-finite or overflowing values, a non-symmetric Q, mixed
dtypes or devices, shapes); with ``check_values=False`` an instance with NaN or inf data
comes back FAILED with z = 0. A batch of 0 instances returns empty tensors. Gradients: an
instance whose upstream gradient is not finite gets NaN gradients (the others are
unaffected); FAILED instances get zeros.
"""

from __future__ import annotations

from typing import Any, Literal

import torch
from torch import Tensor, nn

from bilevel.info import QPInfo
from bilevel.qp import native
from bilevel.qp.backward import implicit_backward
from bilevel.qp.options import NativeOptions
from bilevel.qp.problem import QP

Backend = Literal["native", "cvxpylayers"]
Gradient = Literal["implicit", "detached"]
BACKENDS = ("native", "cvxpylayers")
GRADIENTS = ("implicit", "detached")


def _reduce_to(grad: Tensor | None, like: Tensor | None) -> Tensor | None:
    """Sum a batch-expanded gradient back onto a broadcast (batch 1) input."""
    if grad is None or like is None:
        return None
    if like.shape[0] == 1 and grad.shape[0] != 1:
        grad = grad.sum(0, keepdim=True)
    return grad


class _NativeQPFunction(torch.autograd.Function):
    """Forward: :func:`bilevel.qp.native.solve`; backward: implicit KKT differentiation."""

    @staticmethod
    def forward(ctx: Any, options: NativeOptions, holder: list, Q, q, G, h, A, b):
        sol = native.solve(QP.trusted(Q, q, G, h, A, b), options)
        ctx.sol = sol
        ctx.options = options
        ctx.shapes = (Q, q, G, h, A, b)
        holder.append(sol.info)
        ctx.mark_non_differentiable(sol.info.status)
        return sol.z

    @staticmethod
    def backward(ctx: Any, grad_z: Tensor):
        grads = implicit_backward(ctx.sol, grad_z, ctx.options.refine_steps)
        like = ctx.shapes
        return (None, None, *(_reduce_to(g, x) for g, x in zip(grads, like)))


class QPLayer(nn.Module):
    """Solve ``min ½zᵀQz + qᵀz s.t. Gz ≤ h, Az = b`` for a batch, differentiably.

    Args:
        backend: ``"native"`` (the fast path: on CPU a compiled dual active-set method
            with a compiled implicit backward, the interior point for what it cannot
            certify; on GPU a batched torch interior point + active-set polish) or
            ``"cvxpylayers"`` (the independent reference, slow).
        gradient: ``"implicit"`` (exact Jacobian of the solution map by implicit
            differentiation of the KKT system) or ``"detached"`` (no gradient; the solve
            is treated as part of the environment).
        solver: cvxpylayers only: the solver name (``None`` = diffcp's default, or e.g.
            ``"CLARABEL"``, ``"MOREAU"`` when installed).
        solver_args: cvxpylayers only: keyword arguments for the solver.
        **native_options: fields of :class:`bilevel.qp.options.NativeOptions`.
    """

    def __init__(
        self,
        backend: Backend = "native",
        gradient: Gradient = "implicit",
        solver: str | None = None,
        solver_args: dict[str, Any] | None = None,
        **native_options: Any,
    ) -> None:
        super().__init__()
        if backend not in BACKENDS:
            raise ValueError(f"unknown QP backend {backend!r}; choose one of {BACKENDS}")
        if gradient not in GRADIENTS:
            raise ValueError(f"unknown gradient mode {gradient!r}; choose one of {GRADIENTS}")
        self.backend = backend
        self.gradient = gradient
        self.options = NativeOptions(**native_options)
        self._reference = None
        if backend == "cvxpylayers":
            from bilevel.qp.reference import CvxpyLayersQP

            self._reference = CvxpyLayersQP(solver=solver, solver_args=solver_args)
        elif solver is not None or solver_args:
            raise ValueError("solver / solver_args apply to backend='cvxpylayers' only")

    def extra_repr(self) -> str:
        return f"backend={self.backend!r}, gradient={self.gradient!r}"

    def forward(self, qp: QP) -> tuple[Tensor, QPInfo]:
        if not isinstance(qp, QP):
            raise TypeError(f"QPLayer expects a bilevel.QP, got {type(qp).__name__}")
        if self._reference is not None:
            if self.gradient == "detached":
                with torch.no_grad():
                    return self._reference(qp)
            return self._reference(qp)
        needs_grad = self.gradient == "implicit" and torch.is_grad_enabled() and any(
            x is not None and x.requires_grad for x in (qp.Q, qp.q, qp.G, qp.h, qp.A, qp.b)
        )
        if not needs_grad:
            sol = native.solve(qp, self.options)
            return sol.z, sol.info
        holder: list[QPInfo] = []
        z = _NativeQPFunction.apply(self.options, holder, qp.Q, qp.q, qp.G, qp.h, qp.A, qp.b)
        return z, holder[0]
