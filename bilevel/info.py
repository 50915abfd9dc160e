"""Per-instance report of a batched QP solve, shared by every backend."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

SOLVED = 0
"""Solved to tolerance. For the native backend the point and multipliers carry a
scale-free KKT certificate (:func:`bilevel.qp.certify.certify`: feasibility, λ ≥ 0,
complementarity and stationarity, each relative to the magnitudes of its terms)."""
RELAXED = 1
"""Infeasible: the returned point minimises the elastic (ℓ1-slack) relaxation."""
FAILED = 2
"""No reliable solution (no certificate; Q not convex; data beyond the dtype's range):
the returned point is finite (0 where the dtype cannot hold it) but must not be trusted,
and it gets zero gradients unless its upstream gradient is not finite (then NaN)."""
STATUS_NAMES = {SOLVED: "solved", RELAXED: "infeasible_relaxed", FAILED: "failed"}


@dataclass
class QPInfo:
    """What a :class:`~bilevel.QPLayer` reports per instance (all tensors lead with B).

    ``active`` marks inequality rows treated as binding (strongly active rows, plus the
    rows an elastic solution holds exactly tight); ``duals`` are their multipliers λ ≥ 0.

    The residuals are those of the returned z and multipliers, whatever the status
    (native backend: :func:`bilevel.qp.certify.residuals`). ``primal_residual`` is the
    largest distance of z from a constraint, in z's units: ``(g_j·z − h_j)₊ / ‖g_j‖₂``
    over every row (for a RELAXED instance the rows it violates included) and
    ``|a_k·z − b_k| / ‖a_k‖₂``, so a row's scale does not change it; for a ball, the
    distance from the ball. ``dual_residual`` is ``‖Qz + q + Gᵀλ + Aᵀν‖∞`` (RELAXED: of
    the elastic problem, whose violated rows carry λ = ρ).
    """

    status: Tensor  # (B,) int64, SOLVED / RELAXED / FAILED
    iterations: Tensor  # (B,) int64
    primal_residual: Tensor  # (B,) largest distance of the returned z from a row (z's units)
    dual_residual: Tensor  # (B,) ‖Qz + q + Gᵀλ + Aᵀν‖∞
    active: Tensor  # (B, m) bool
    duals: Tensor  # (B, m) λ
    eq_duals: Tensor | None = None  # (B, p) ν
    polished: Tensor | None = None  # (B,) bool, native backend only

    @property
    def solved(self) -> Tensor:
        return self.status == SOLVED

    def counts(self) -> dict[str, int]:
        """Number of instances per status name, for logs."""
        return {name: int((self.status == code).sum()) for code, name in STATUS_NAMES.items()}

    def index(self, idx: Tensor) -> QPInfo:
        """The report restricted to a subset of the batch."""
        def pick(x: Tensor | None) -> Any:  # None only for the optional fields
            return None if x is None else x[idx]

        return QPInfo(
            *(pick(getattr(self, f)) for f in (
                "status", "iterations", "primal_residual", "dual_residual", "active", "duals",
                "eq_duals", "polished",
            ))
        )

    @staticmethod
    def empty_like(batch: int, m: int, device: torch.device, dtype: torch.dtype) -> QPInfo:
        zeros = torch.zeros(batch, dtype=dtype, device=device)
        return QPInfo(
            status=torch.zeros(batch, dtype=torch.long, device=device),
            iterations=torch.zeros(batch, dtype=torch.long, device=device),
            primal_residual=zeros,
            dual_residual=zeros.clone(),
            active=torch.zeros(batch, m, dtype=torch.bool, device=device),
            duals=torch.zeros(batch, m, dtype=dtype, device=device),
        )
