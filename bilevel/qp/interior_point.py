"""The native backend's batched Mehrotra predictor–corrector interior point (in torch, or on
the compiled CPU kernel of :mod:`bilevel.qp.kernels` where it applies).

Step 1 of the interior-point path (see :mod:`bilevel.qp.native`): ``Gz + s = h, s ≥ 0,
Az = b`` with the normal equations reduced to the n×n matrix ``Q + Gᵀ diag(λ/s) G``
(batched Cholesky; a p×p Schur complement for equality rows); converged instances freeze.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from bilevel._numba import AVAILABLE
from bilevel.qp._ops import _mtv, _mv


def _safe_cholesky(H: Tensor) -> Tensor:
    """Batched Cholesky that never raises: failing instances get a growing ridge."""
    L, info = torch.linalg.cholesky_ex(H)
    if bool((info != 0).any()):
        scale = H.diagonal(dim1=-2, dim2=-1).abs().amax(-1).clamp_min(1.0)
        eye = torch.eye(H.shape[-1], dtype=H.dtype, device=H.device)
        for ridge in (1e-12, 1e-8, 1e-4, 1.0):
            bad = info != 0
            H = torch.where(bad[:, None, None], H + (ridge * scale)[:, None, None] * eye, H)
            L, info = torch.linalg.cholesky_ex(H)
            if not bool((info != 0).any()):
                break
        L = torch.where((info != 0)[:, None, None], eye.expand_as(L), L)
    return L


class _Newton:
    """Factorised reduced KKT system ``[H Aᵀ; A 0]`` for one interior-point iteration."""

    def __init__(self, H: Tensor, A: Tensor | None) -> None:
        self.L = _safe_cholesky(H)
        self.A = A
        if A is not None:
            self.HAt = torch.cholesky_solve(A.transpose(-1, -2), self.L)  # (B, n, p)
            # A zero row (a redundant equality removed by Scaling) is inert: 1 on its
            # diagonal keeps the Schur complement definite and its dν at 0. A relative
            # ridge keeps ν bounded where binding and equality rows over-determine a
            # degenerate vertex (S then tends to singular and ν diverged).
            zero = (A == 0).all(-1).to(A.dtype)
            S = A @ self.HAt
            ridge = 1e-12 * S.diagonal(dim1=-2, dim2=-1).amax(-1, keepdim=True)
            self.SL = _safe_cholesky(S + torch.diag_embed(zero + ridge))

    def solve(self, r1: Tensor, r2: Tensor | None) -> tuple[Tensor, Tensor | None]:
        """Solve ``H dz + Aᵀ dν = r1, A dz = r2``."""
        Hr = torch.cholesky_solve(r1.unsqueeze(-1), self.L).squeeze(-1)
        if self.A is None:
            return Hr, None
        assert r2 is not None  # equality rows have a right-hand side
        dnu = torch.cholesky_solve((_mv(self.A, Hr) - r2).unsqueeze(-1), self.SL).squeeze(-1)
        return Hr - _mv(self.HAt, dnu), dnu


def _max_step(x: Tensor, dx: Tensor) -> Tensor:
    """Largest α ∈ (0, 1] with x + α dx ≥ 0 (per instance)."""
    ratio = torch.where(dx < 0, -x / dx.clamp(max=-1e-300), torch.full_like(x, float("inf")))
    return ratio.amin(-1).clamp(max=1.0)


def _direction(
    newton: _Newton, G: Tensor, r_d: Tensor, r_in: Tensor, w: Tensor, s: Tensor,
    r2: Tensor | None, r_c: Tensor,
) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """Newton direction for complementarity target ``s∘λ = s∘λ − r_c`` (reduced form)."""
    rhs = -r_d - _mtv(G, w * r_in - r_c / s)
    dz, dnu = newton.solve(rhs, r2)
    Gdz = _mv(G, dz)
    dlam = w * (r_in + Gdz) - r_c / s
    ds = -r_in - Gdz
    return dz, ds, dlam, dnu


@dataclass
class _IPMResult:
    z: Tensor
    s: Tensor
    lam: Tensor
    nu: Tensor | None
    iterations: Tensor
    converged: Tensor


def interior_point(
    Q: Tensor, q: Tensor, G: Tensor, h: Tensor, A: Tensor | None, b: Tensor | None,
    tol: float, max_iter: int,
) -> _IPMResult:
    """Mehrotra predictor–corrector on fully expanded (B, …) data; never raises.

    An instance that does not converge returns its best iterate (smallest of its relative
    residuals), not its last: near a degenerate solution the reduced Newton systems get
    ill-conditioned and later iterates can wander off in λ, ν while z stays put, so the
    best one still tells the polish which rows bind.
    """
    B, m = h.shape
    eta = 0.99
    scale_d = 1.0 + q.abs().amax(-1)
    scale_p = 1.0 + h.abs().amax(-1)
    if b is not None:
        scale_p = torch.maximum(scale_p, 1.0 + b.abs().amax(-1))
    # Start: the minimiser of the objective plus ½‖Gz − h‖², slacks pushed inside.
    newton = _Newton(Q + G.transpose(-1, -2) @ G, A)
    z, nu = newton.solve(-q + _mtv(G, h), None if b is None else b)
    s = (h - _mv(G, z)).clamp_min(1.0)
    lam = torch.ones_like(s)
    if nu is None and b is not None:
        nu = torch.zeros_like(b)
    done = torch.zeros(B, dtype=torch.bool, device=h.device)
    iters = torch.zeros(B, dtype=torch.long, device=h.device)
    # The batch runs until its slowest instance converges (often 2-3x the mean count), so
    # once most are done the finished ones are written out and the rest continue alone.
    out = _IPMResult(z.clone(), s.clone(), lam.clone(), None if nu is None else nu.clone(),
                     iters.clone(), done.clone())
    work = torch.arange(B, device=h.device)
    best: list[Any] = [z, s, lam, nu]  # (ν is None without equality rows)
    best_merit = torch.full((B,), float("inf"), dtype=h.dtype, device=h.device)
    # max_iter steps, with a convergence test before each and one after the last.
    for it in range(max_iter + 1):
        r_d = _mv(Q, z) + q + _mtv(G, lam)
        if A is not None:
            assert b is not None and nu is not None
            r_d = r_d + _mtv(A, nu)
            r_eq = _mv(A, z) - b
        r_in = _mv(G, z) + s - h
        mu = (s * lam).sum(-1) / m
        res_p = r_in.abs().amax(-1)
        if A is not None:
            res_p = torch.maximum(res_p, r_eq.abs().amax(-1))
        ok = (
            (r_d.abs().amax(-1) <= tol * scale_d)
            & (res_p <= tol * scale_p)
            & ((s * lam).amax(-1) <= tol * torch.maximum(scale_d, scale_p))
        )
        ok = ok & torch.isfinite(z).all(-1)
        done = done | ok
        merit = torch.maximum(torch.maximum(r_d.abs().amax(-1) / scale_d, res_p / scale_p),
                              (s * lam).amax(-1) / torch.maximum(scale_d, scale_p))
        better = (merit < best_merit) & torch.isfinite(z).all(-1)
        best_merit = torch.where(better, merit, best_merit)
        best = [None if x is None else torch.where(better.view(-1, *[1] * (x.ndim - 1)), x, y)
                for x, y in zip((z, s, lam, nu), best)]
        if it == max_iter or bool(done.all()):
            break
        pending = ~done
        n_pending = int(pending.sum())
        if work.numel() >= 64 and n_pending <= work.numel() // 2:
            _write_back(out, work, z, s, lam, nu, iters, done)
            keep = pending.nonzero().squeeze(-1)
            work = work[keep]
            Q, q, G, h = Q[keep], q[keep], G[keep], h[keep]
            z, s, lam, iters, done = z[keep], s[keep], lam[keep], iters[keep], done[keep]
            scale_d, scale_p = scale_d[keep], scale_p[keep]
            best = [None if x is None else x[keep] for x in best]
            best_merit = best_merit[keep]
            r_d, r_in, mu = r_d[keep], r_in[keep], mu[keep]
            if A is not None:
                assert b is not None and nu is not None
                A, b, nu, r_eq = A[keep], b[keep], nu[keep], r_eq[keep]
        iters = iters + (~done).long()
        w = lam / s
        newton = _Newton(Q + G.transpose(-1, -2) @ (w.unsqueeze(-1) * G), A)
        r2 = None if A is None else -r_eq

        # Predictor (affine scaling), then corrector with Mehrotra's centring.
        dz, ds, dlam, dnu = _direction(newton, G, r_d, r_in, w, s, r2, s * lam)
        a_aff = torch.minimum(_max_step(s, ds), _max_step(lam, dlam))
        mu_aff = ((s + a_aff[:, None] * ds) * (lam + a_aff[:, None] * dlam)).sum(-1) / m
        sigma = (mu_aff / mu.clamp_min(1e-300)).clamp(0.0, 1.0) ** 3
        r_c = s * lam + ds * dlam - (sigma * mu)[:, None]
        dz, ds, dlam, dnu = _direction(newton, G, r_d, r_in, w, s, r2, r_c)
        alpha = eta * torch.minimum(_max_step(s, ds), _max_step(lam, dlam))
        alpha = torch.where(done, torch.zeros_like(alpha), alpha)
        # Frozen (converged) instances keep their iterate even if the step went bad.
        step_ok = torch.isfinite(dz).all(-1) & torch.isfinite(ds).all(-1)
        step_ok = step_ok & torch.isfinite(dlam).all(-1)
        alpha = torch.where(step_ok, alpha, torch.zeros_like(alpha))
        a = alpha[:, None]
        z = z + a * torch.nan_to_num(dz)
        s = s + a * torch.nan_to_num(ds)
        lam = lam + a * torch.nan_to_num(dlam)
        if A is not None:
            assert nu is not None and dnu is not None
            nu = nu + a * torch.nan_to_num(dnu)
        s = s.clamp_min(1e-300)
        lam = lam.clamp_min(1e-300)
    final: list[Any] = [None if x is None else torch.where(
        done.view(-1, *[1] * (x.ndim - 1)), x, y) for x, y in zip((z, s, lam, nu), best)]
    z, s, lam, nu = final
    _write_back(out, work, z, s, lam, nu, iters, done)
    return out


def _write_back(
    out: _IPMResult, work: Tensor, z: Tensor, s: Tensor, lam: Tensor, nu: Tensor | None,
    iters: Tensor, done: Tensor,
) -> None:
    """Store the working subset's iterates into the full-batch result."""
    out.z[work], out.s[work], out.lam[work] = z, s, lam
    out.iterations[work], out.converged[work] = iters, done
    if nu is not None:
        assert out.nu is not None
        out.nu[work] = nu


def run_interior_point(
    Q: Tensor, q: Tensor, G: Tensor, h: Tensor, A: Tensor | None, b: Tensor | None,
    tol: float, max_iter: int, kernel: str = "auto",
) -> _IPMResult:
    """The interior point on the compiled CPU kernel where it applies, else in torch."""
    from bilevel.qp import kernels

    usable = A is None and G.device.type == "cpu" and AVAILABLE
    if kernel == "numba" and not usable:
        raise ValueError("kernel='numba' needs numba, CPU tensors and no equality rows")
    if kernel == "torch" or not usable:
        return interior_point(Q, q, G, h, A, b, tol, max_iter)
    B, m, n = G.shape
    Qa, qa, Ga, ha = (np.ascontiguousarray(x.detach().to(torch.float64).numpy())
                      for x in (Q, q, G, h))
    z, s = np.empty((B, n)), np.empty((B, m))
    lam = np.empty((B, m))
    iters = np.empty(B, dtype=np.int64)
    conv = np.empty(B, dtype=np.bool_)
    kernels.interior_point_batch(Qa, qa, Ga, ha, tol, max_iter, z, s, lam, iters, conv)
    t = lambda x: torch.from_numpy(x).to(G.dtype)  # noqa: E731
    return _IPMResult(t(z), t(s), t(lam), None, torch.from_numpy(iters), torch.from_numpy(conv))
