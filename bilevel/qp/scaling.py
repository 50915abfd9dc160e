"""Equilibration of a batch (:class:`Scaling`) for the interior-point path: objective, rows
and variables rescaled by powers of two (exact), redundant equality rows made inert."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from bilevel._numba import AVAILABLE
from bilevel.qp._ops import _mtv, _mv, _numpy
from bilevel.qp.problem import QP


def _pow2(x: Tensor) -> Tensor:
    """The power of two nearest to x (> 0): scaling by it is exact in floating point."""
    return torch.exp2(torch.round(torch.log2(x)))


def _inverse_scale(x: Tensor, fallback: Tensor) -> Tensor:
    """1 / max |x| over the last dim, as a power of two; ``fallback`` where x is 0."""
    big = x.abs().amax(-1)
    return torch.where(big > 0, _pow2(1.0 / big.clamp_min(1e-300)), fallback)


@dataclass
class Scaling:
    """Equilibration of a batch: the solvers see ``c·Q, c·q/σ, s∘G, s∘h/σ, t∘A, t∘b/σ``
    and ``z = σ z̃`` (factors per instance or per row, powers of two, so exact).

    Why: the interior point, the polish and the elastic fallback test convergence and
    feasibility against tolerances with an absolute floor (``1 + |h|``, ``1 + |q|``); on
    data far from unit scale (rows at 1e-8, an objective at 1e8) those tests pass points
    that are far from the solution in relative terms. After scaling, Q and every row
    have max-entry 1 and z is ≈ 1 (σ: the smaller of ‖q‖∞/‖Q‖max and the largest row
    offset |h_j|/‖g_j‖∞, |b_k|/‖a_k‖∞). The solution map is equivariant
    under these scalings: multipliers map back as ``λ = s λ̃ σ / c`` (``ν`` likewise) and
    gradients by the chain rule with the factors held fixed (exact: z*(data) = σ z*(scaled
    data) for every choice of them). Data whose factors are all within 2^±4 of 1 (without
    equality rows) are used as they are (``identity``): no copy, nothing to map back.
    """

    c: Tensor  # (B,) objective
    sigma: Tensor  # (B,) variables
    s: Tensor  # (B, m) inequality rows
    t: Tensor | None  # (B, p) equality rows
    U: Tensor | None = None  # (B, p, p): the equality rows solved are UᵀA z = Uᵀb
    zscale: Tensor | None = None  # (B,) the natural size of z (σ, also when not applied)
    identity: bool = False  # every factor within 2^±4 of 1: the data are used as they are

    @staticmethod
    def of(qp: QP) -> tuple[QP, Scaling]:
        Q, q, G, h, A, b = qp.Q, qp.q, qp.G, qp.h, qp.A, qp.b
        if (AVAILABLE and A is None and G.device.type == "cpu"
                and G.dtype == torch.float64 and G.shape[0] > 0):
            from bilevel.qp import certify_kernels

            B, m = h.shape
            c_np, s_np, sigma_np = np.empty(B), np.empty((B, m)), np.empty(B)
            Qn = _numpy(Q[:1]) if B > 1 and Q.stride(0) == 0 else _numpy(Q)
            near = certify_kernels.scaling_batch(Qn, _numpy(q), _numpy(G), _numpy(h), c_np,
                                                 s_np, sigma_np)
            c, s = torch.from_numpy(c_np), torch.from_numpy(s_np)
            sigma = torch.from_numpy(sigma_np)
            if near:
                ones = torch.ones_like(c)
                return qp, Scaling(ones, ones, torch.ones_like(s), None, None, sigma, True)
            inv = (1.0 / sigma)[:, None]
            scaled = QP.trusted(c[:, None, None] * Q, (c[:, None] * inv) * q,
                                s[..., None] * G, (s * inv) * h, None, None)
            return scaled, Scaling(c, sigma, s, None, None, sigma)
        one = torch.ones(Q.shape[0], dtype=Q.dtype, device=Q.device)
        c = _inverse_scale(Q.flatten(1), _inverse_scale(q, one))
        gmax = G.abs().amax(-1)
        zero_row = gmax == 0
        s = torch.where(zero_row, 1.0, _pow2(1.0 / gmax.clamp_min(1e-300)))
        sig_q = (c[:, None] * q).abs().amax(-1)
        sig = torch.zeros_like(sig_q)
        if h.shape[1]:
            sig = torch.maximum(sig, torch.where(zero_row, 0.0, s * h).abs().amax(-1))
        t: Tensor | None = None
        U: Tensor | None = None
        zero_eq: Tensor | None = None
        if A is not None:
            assert b is not None  # a QP holds A and b together
            A, b, U = _row_space(A, b)
            amax = A.abs().amax(-1)
            zero_eq = amax == 0
            t = torch.where(zero_eq, 1.0, _pow2(1.0 / amax.clamp_min(1e-300)))
            sig = torch.maximum(sig, torch.where(zero_eq, 0.0, t * b).abs().amax(-1))
        # σ: the smaller of ‖q‖/‖Q‖ and the rows' offsets |h_j|/‖g_j‖ (‖q‖/‖Q‖ overstates
        # z for an ill-conditioned Q whose rows bind; far rows overstate it otherwise).
        sig = torch.where((sig_q > 0) & (sig > 0), torch.minimum(sig_q, sig),
                          torch.maximum(sig_q, sig))
        sigma = torch.where(sig > 0, _pow2(sig.clamp_min(1e-300)), one)
        # A zero row says 0 ≤ h_j: scaled to 0 ≤ ±1 (or 0 ≤ 0), whatever σ is.
        s = torch.where(zero_row & (h != 0), _pow2(sigma[:, None] / h.abs().clamp_min(1e-300)), s)
        if A is not None:
            assert b is not None and t is not None and zero_eq is not None
            t = torch.where(zero_eq & (b != 0),
                            _pow2(sigma[:, None] / b.abs().clamp_min(1e-300)), t)
        if A is None:
            # Near unit scale already (the usual case): no copy, nothing to map back. The
            # tolerances' floors are harmless within a factor 16 of 1.
            logs = torch.cat([c, sigma, s.flatten()]).log2().abs()
            if logs.numel() == 0 or float(logs.amax()) <= 4:
                ones = torch.ones_like(c)
                return qp, Scaling(ones, ones, torch.ones_like(s), None, None, sigma, True)
        inv = (1.0 / sigma)[:, None]
        A_s = b_s = None
        if A is not None:
            assert b is not None and t is not None
            A_s, b_s = t[..., None] * A, (t * inv) * b
        scaled = QP.trusted(
            c[:, None, None] * Q, (c[:, None] * inv) * q, s[..., None] * G, (s * inv) * h,
            A_s, b_s)
        return scaled, Scaling(c, sigma, s, t, U, sigma)

    def duals(self, lam: Tensor, rows: Tensor) -> Tensor:
        """Multipliers of the scaled problem → those of the original one (inequalities:
        ``rows = s``; equalities: ``rows = t``, then back through U)."""
        if self.identity:
            return lam
        out = lam * rows * (self.sigma / self.c)[:, None]
        if rows is self.t and self.U is not None:
            out = _mv(self.U, out)
        return out

    def gradients(self, grads: tuple) -> tuple:
        """Gradients w.r.t. the scaled data → w.r.t. the original data (factors fixed)."""
        if self.identity:
            return grads
        dQ, dq, dG, dh, dA, db = grads
        c, inv = self.c, 1.0 / self.sigma
        out = (c[:, None, None] * dQ, (c * inv)[:, None] * dq, self.s[..., None] * dG,
               self.s * inv[:, None] * dh)
        if dA is None:
            return (*out, None, None)
        assert self.t is not None and self.U is not None  # equality rows were scaled
        dA, db = self.t[..., None] * dA, self.t * inv[:, None] * db
        return (*out, self.U @ dA, _mv(self.U, db))


def _row_space(A: Tensor, b: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``(UᵀDA, UᵀDb, DU)``, D = 1/‖a_k‖∞ (rows at unit scale first, so that ranks are
    not decided by the rows' units) and U from the SVD of DA, with rows beyond the
    numerical rank set to exactly 0 (``0 = 0``): the same equality constraints, the
    redundant rows made inert. Why: the interior point's Schur complement A H⁻¹ Aᵀ is
    singular for a rank-deficient A (a repeated or dependent equality row) and it did not
    converge. An inconsistent system keeps a non-zero right-hand side there, which the
    certificate on the original data then reports (FAILED)."""
    d = _inverse_scale(A, torch.ones_like(b))
    An, bn = d[..., None] * A, d * b
    U, S, _ = torch.linalg.svd(An, full_matrices=True)
    A1, b1 = U.mT @ An, _mtv(U, bn)
    k = S.shape[-1]
    tol = S.amax(-1, keepdim=True) * max(A.shape[-2:]) * torch.finfo(A.dtype).eps * 1e3
    dead = torch.ones(b.shape, dtype=torch.bool, device=b.device)
    dead[:, :k] = S <= tol
    scale = An.abs().sum(-1).amax(-1, keepdim=True) + bn.abs().amax(-1, keepdim=True)
    consistent = b1.abs() <= 1e-9 * scale
    A1 = torch.where(dead[..., None], 0.0, A1)
    b1 = torch.where(dead & consistent, 0.0, b1)
    return A1, b1, d[..., None] * U
