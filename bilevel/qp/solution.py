"""What the native backend returns for a batch: the point, its report, and what the backward
pass needs (binding rows, elastic rows, the KKT factors built on first use)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from bilevel.info import FAILED, QPInfo
from bilevel.qp.certify import residuals
from bilevel.qp.kkt import KKTFactor, binding_kkt
from bilevel.qp.problem import QP

if TYPE_CHECKING:
    from bilevel.qp.scaling import Scaling


@dataclass
class CompiledFactors:
    """Per-instance factors of the active-set kernel's working set (numpy, float64)."""

    L: np.ndarray  # (B, n, n) chol(Q)
    WA: np.ndarray  # (B, n, n) first k rows: working rows of G·L⁻ᵀ
    R: np.ndarray  # (B, n, n) chol(W_A W_Aᵀ), k×k
    k: np.ndarray  # (B,) working-set size
    order: np.ndarray  # (B, n) working rows' indices
    valid: np.ndarray  # (B,) instances these factors describe


@dataclass
class NativeSolution:
    """A solved batch; the binding-set KKT factorisation is built on first use.

    Rollouts (no gradient) never pay for it; the backward pass builds it once.
    """

    z: Tensor
    info: QPInfo
    qp: QP  # the expanded float64 problem that was solved
    binding: Tensor  # (B, m) final binding rows
    nu: Tensor | None
    violated: Tensor  # (B, m) rows carried at fixed multiplier rho (elastic)
    rho: Tensor  # (B,)
    delta: float
    _factor: KKTFactor | None = None
    compiled: bool = False  # backward through the compiled adjoint (CPU, no equality rows)
    factors: CompiledFactors | None = None  # the active-set kernel's, reused by the adjoint
    # The interior-point path solves an equilibrated copy; its backward runs there.
    inner: NativeSolution | None = None
    scaling: Scaling | None = None

    @property
    def factor(self) -> KKTFactor:
        if self._factor is None:
            self._factor = binding_kkt(self.qp.Q, self.qp.G, self.qp.A, self.binding,
                                       self.delta)
        return self._factor

    @property
    def mu(self) -> Tensor:
        """Multipliers of the binding rows in the factor's compact order (B, k)."""
        lam = self.info.duals.to(self.qp.dtype)
        lam = torch.where(self.violated, torch.zeros_like(lam), lam)
        f = self.factor
        return torch.gather(lam, 1, f.idx) * f.mask

    def to(self, dtype: torch.dtype) -> NativeSolution:
        """The solution in another dtype (the problem and factorisation stay float64).

        A point the dtype cannot hold (|z| or a multiplier beyond float32's range: seen
        for FAILED instances, e.g. unbounded directions of a singular Q) is returned as
        0, FAILED, so that the output stays finite, with the residuals of that 0.
        """
        info = self.info
        z = self.z.to(dtype)
        over = ~torch.isfinite(z).all(-1)
        cast = {f: getattr(info, f).to(dtype) for f in (
            "primal_residual", "dual_residual", "duals")}
        if info.eq_duals is not None:
            cast["eq_duals"] = info.eq_duals.to(dtype)
        nu = None if self.nu is None else self.nu.to(dtype)
        for f in ("duals", "eq_duals"):  # multipliers beyond the range: not SOLVED either
            if f in cast:
                over = over | ~torch.isfinite(cast[f]).all(-1)
        if bool(over.any()):
            z = torch.where(over[:, None], 0.0, z)
            cast["status"] = torch.where(over, FAILED, info.status)
            for f in ("duals", "eq_duals"):
                if f in cast:
                    cast[f] = torch.where(over[:, None], 0.0, cast[f])
            nu = cast.get("eq_duals", nu)
            idx = over.nonzero().squeeze(-1)
            qp = self.qp
            sub = QP.trusted(qp.Q[idx], qp.q[idx], qp.G[idx], qp.h[idx],
                             None if qp.A is None else qp.A[idx],
                             None if qp.b is None else qp.b[idx])
            zero_nu = None if qp.A is None else qp.A.new_zeros(idx.numel(), qp.A.shape[1])
            primal, dual = residuals(sub, qp.q.new_zeros(idx.numel(), qp.Q.shape[-1]),
                                     qp.G.new_zeros(idx.numel(), qp.G.shape[1]), zero_nu)
            for f, value in (("primal_residual", primal), ("dual_residual", dual)):
                cast[f] = cast[f].index_copy(0, idx, value.to(dtype))
            if self.inner is not None:  # FAILED: no gradient (the backward runs there)
                self.inner.info = replace(self.inner.info, status=cast["status"])
        info = replace(info, **cast)
        return replace(self, z=z, info=info, nu=nu)
