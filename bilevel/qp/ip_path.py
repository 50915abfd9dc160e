"""The interior-point path of the native backend for a whole batch: equilibrate, interior
point, polish, elastic fallback, map back, certify (see :mod:`bilevel.qp.native`)."""

from __future__ import annotations

from dataclasses import replace

import torch
from torch import Tensor

from bilevel.info import FAILED, RELAXED, SOLVED, QPInfo
from bilevel.qp._ops import _mtv, _mv
from bilevel.qp.certify import CERTIFY_TOL, _certify, _convex, _repair_duals, certify
from bilevel.qp.elastic import _elastic, _elastic_kkt
from bilevel.qp.interior_point import run_interior_point
from bilevel.qp.options import NativeOptions
from bilevel.qp.polish import _polish
from bilevel.qp.problem import QP
from bilevel.qp.scaling import Scaling
from bilevel.qp.solution import NativeSolution


def _solve_interior_point(qp: QP, opt: NativeOptions) -> NativeSolution:
    """Equilibrate (:class:`Scaling`), solve, map back, certify.

    The ℓ1 relaxation keeps its meaning in the original units: every row is weighted by
    ``ρ = elastic_penalty · (1 + ‖q‖∞)`` there, i.e. ``ρ c / (s_j σ)`` in the scaled
    problem. An instance is SOLVED only if its point passes :func:`certify` on the
    original data; otherwise it is FAILED (its point is returned but not to be trusted).
    A non-convex instance (Q not positive semidefinite) is FAILED whatever the solver did.
    """
    B, m, n = qp.G.shape
    scaled, sc = Scaling.of(qp)
    assert sc.zscale is not None  # Scaling.of always records z's natural size
    rho = opt.elastic_penalty * (1.0 + qp.q.abs().amax(-1))
    rows = rho[:, None] if sc.identity else rho[:, None] * (sc.c / sc.sigma)[:, None] / sc.s
    inner = _solve_scaled(scaled, opt, rows.expand(B, m))
    status = inner.info.status
    rho = torch.where(inner.violated.any(-1), rho, torch.zeros_like(rho))
    status = torch.where(_convex(qp.Q), status, FAILED)
    solved = status == SOLVED

    if m:
        # A zero row (0 ≤ h_j) neither binds nor has a meaningful multiplier: the
        # interior point's λ there grows without bound when h_j = 0.
        zero_row = (qp.G == 0).all(-1)
        if bool(zero_row.any()):
            inner.binding = inner.binding & ~zero_row
            inner.info = replace(inner.info, duals=torch.where(zero_row, 0.0, inner.info.duals),
                                 active=inner.info.active & ~zero_row)
            inner._factor = None

    def unscaled():
        nu = None if inner.nu is None else sc.duals(inner.nu, sc.t)
        z = inner.z if sc.identity else sc.sigma[:, None] * inner.z
        return z, sc.duals(inner.info.duals, sc.s), nu

    z, lam, nu = unscaled()
    # On the original data (the equality rows may have been transformed), with σ as the
    # scale of z; the compiled version also gives the residuals.
    ok, res = _certify(qp, z, lam, nu, inner.violated, CERTIFY_TOL, sc.zscale)
    if bool(solved.any()):
        retry = solved & ~ok
        if bool(retry.any()):
            idx = retry.nonzero().squeeze(-1)
            if _repair_duals(scaled, inner, idx):
                z, lam, nu = unscaled()
                pick = (lambda x: None if x is None else x[idx])  # noqa: E731
                sub = QP.trusted(qp.Q[idx], qp.q[idx], qp.G[idx], qp.h[idx], pick(qp.A),
                                 pick(qp.b))
                ok = ok.index_copy(0, idx, certify(sub, z[idx], lam[idx], pick(nu),
                                                   inner.violated[idx], CERTIFY_TOL,
                                                   sc.zscale[idx]))
                res = None  # the multipliers changed
        status = torch.where(solved & ~ok, FAILED, status)
    inner.info = replace(inner.info, status=status)  # FAILED: no gradient either
    if res is not None:
        primal, dual = res[:, 0], res[:, 1]
    else:
        Q, q, G, h, A, b = qp.Q, qp.q, qp.G, qp.h, qp.A, qp.b
        r_d = _mv(Q, z) + q + _mtv(G, lam)
        if A is not None:
            r_d = r_d + _mtv(A, nu)
        primal = torch.zeros(B, dtype=qp.dtype, device=qp.device)
        if m:
            primal = torch.where(inner.violated, 0.0, _mv(G, z) - h).clamp_min(0).amax(-1)
        if A is not None:
            assert b is not None
            primal = torch.maximum(primal, (_mv(A, z) - b).abs().amax(-1))
        dual = r_d.abs().amax(-1)
    info = replace(inner.info, status=status, primal_residual=primal,
                   dual_residual=dual, duals=lam, eq_duals=nu)
    return NativeSolution(z, info, qp, inner.binding, nu, inner.violated, rho,
                          inner.delta, inner=inner, scaling=sc)


def _solve_scaled(qp: QP, opt: NativeOptions, rho_rows: Tensor) -> NativeSolution:
    """Interior point, elastic fallback and polish on an equilibrated batch.

    ``rho_rows`` (B, m) is the ℓ1 weight of each row in these units (see
    :func:`_solve_interior_point`); the solution's ``rho`` is per row too.
    """
    Q, q, G, h, A, b = qp.Q, qp.q, qp.G, qp.h, qp.A, qp.b
    B, m, n = G.shape
    dtype, device = G.dtype, G.device
    tol = opt.resolved_tol(dtype)
    delta = opt.resolved_delta(dtype)
    status = torch.full((B,), SOLVED, dtype=torch.long, device=device)
    violated = torch.zeros(B, m, dtype=torch.bool, device=device)
    uncertain = torch.zeros(B, dtype=torch.bool, device=device)
    rho = torch.zeros(B, m, dtype=dtype, device=device)
    if m > 0:
        res = run_interior_point(Q, q, G, h, A, b, tol, opt.max_iter, opt.kernel)
        z, s, lam, nu_ipm, iters = res.z, res.s, res.lam, res.nu, res.iterations
        active = lam > s
        strong = lam > 100 * s  # round 3 of the polish
        bad = ~res.converged
        if bool(bad.any()) and opt.polish:
            # An interior point that did not converge may still have the right binding
            # set: its reduced Newton systems get ill-conditioned near a degenerate
            # solution (seen with equality rows) and the iterate wanders off in λ, ν
            # while z stays put. A polished point is feasible and exact on its binding
            # set (the certificate in _solve_interior_point still decides); only the
            # rest are taken to be infeasible and go to the elastic relaxation.
            idx = bad.nonzero().squeeze(-1)
            pick = (lambda x: None if x is None else x[idx])  # noqa: E731
            zp, lp, nup, okp, actp, _ = _polish(
                Q[idx], q[idx], G[idx], h[idx], pick(A), pick(b), z[idx], lam[idx],
                pick(nu_ipm), active[idx], violated[idx], rho[idx], status[idx], tol,
                delta, opt, strong[idx])
            keep = idx[okp]
            z, lam = z.index_copy(0, keep, zp[okp]), lam.index_copy(0, keep, lp[okp])
            active = active.index_copy(0, keep, actp[okp])
            strong = strong.index_copy(0, keep, actp[okp])
            if nu_ipm is not None:
                assert nup is not None
                nu_ipm = nu_ipm.index_copy(0, keep, nup[okp])
            bad = bad.index_fill(0, keep, False)
        if bool(bad.any()):
            idx = bad.nonzero().squeeze(-1)
            rho_sub = rho_rows[idx]
            # Twice the iterations: n + m variables, 2m rows and ρ ≫ |q| make the
            # relaxed problem slower to converge than the QP (≈ 40 steps were seen).
            eres, slack = _elastic(qp, idx, tol, 2 * opt.max_iter, rho_sub, opt.kernel)
            ez = eres.z[:, :n]
            resid = _mv(G[idx], ez) - h[idx]
            feas_tol = 10 * tol * (1.0 + h[idx].abs().amax(-1, keepdim=True))
            # Violated: the slack variable t is clearly positive *and* its row t ≥ 0 is
            # not binding (t > its multiplier ρ − λ, the same test as λ > s for the
            # other rows); a row the elastic solution holds tight (t ≈ 0, λ < ρ) is not.
            viol_sub = (slack > feas_tol) & (slack > eres.lam[:, m:])
            tight_sub = (~viol_sub) & (eres.lam[:, :m] > eres.s[:, :m])
            z = z.index_copy(0, idx, ez)
            lam = lam.index_copy(0, idx, torch.minimum(eres.lam[:, :m], rho_sub))
            s = s.index_copy(0, idx, (-resid).clamp_min(0))
            if nu_ipm is not None:
                assert eres.nu is not None
                nu_ipm = nu_ipm.index_copy(0, idx, eres.nu)
            iters = iters.index_add(0, idx, eres.iterations)
            active = active.index_copy(0, idx, tight_sub)
            strong = strong.index_copy(0, idx, tight_sub)
            relaxed = viol_sub.any(-1)
            violated = violated.index_copy(0, idx, viol_sub & relaxed[:, None])
            rho = rho.index_copy(0, idx, torch.where(relaxed[:, None], rho_sub, 0.0))
            # Unconverged elastic solves are kept only if their polished point passes
            # the KKT check below (the interior point can stall on these badly scaled
            # problems while its active-set guess is already right).
            sub_status = torch.where(relaxed, RELAXED, SOLVED)
            status = status.index_copy(0, idx, sub_status.long())
            uncertain = uncertain.index_copy(0, idx, ~eres.converged)
    else:
        z = torch.zeros(B, n, dtype=dtype, device=device)
        lam = torch.zeros(B, 0, dtype=dtype, device=device)
        nu_ipm = None if b is None else torch.zeros_like(b)
        iters = torch.zeros(B, dtype=torch.long, device=device)
        active = torch.zeros(B, 0, dtype=torch.bool, device=device)
        strong = active

    z, lam, nu, polished, active, factor = _polish(
        Q, q, G, h, A, b, z, lam, nu_ipm, active, violated, rho, status, tol, delta, opt,
        strong,
    )
    if m == 0:
        # Equality-only (or unconstrained) QP: the KKT solve is the solution.
        status = torch.where(torch.isfinite(z).all(-1), status, FAILED)
    z = torch.nan_to_num(z)
    # Report residuals of what is returned.
    r_d = _mv(Q, z) + q + _mtv(G, lam)
    if A is not None:
        assert b is not None and nu is not None
        r_d = r_d + _mtv(A, nu)
    viol = (_mv(G, z) - h) if m else torch.zeros(B, 0, dtype=dtype, device=device)
    viol = torch.where(violated, torch.zeros_like(viol), viol)
    primal = viol.clamp_min(0).amax(-1) if m else torch.zeros(B, dtype=dtype, device=device)
    if A is not None:
        assert b is not None
        primal = torch.maximum(primal, (_mv(A, z) - b).abs().amax(-1))
    # Certify what is returned: a "solved" point must be feasible.
    feas_scale = 1.0 + (h.abs().amax(-1) if m else torch.zeros_like(primal))
    status = torch.where((status == SOLVED) & (primal > 1e2 * tol * feas_scale), FAILED, status)
    if bool(uncertain.any()):
        ok = polished & _elastic_kkt(G, h, z, lam, r_d, primal, violated, rho, q, tol)
        status = torch.where(uncertain & ~ok, FAILED, status)
    info = QPInfo(
        status=status,
        iterations=iters,
        primal_residual=primal,
        dual_residual=r_d.abs().amax(-1),
        active=active,
        duals=lam,
        eq_duals=nu,
        polished=polished,
    )
    return NativeSolution(z, info, qp, active, nu, violated, rho, delta, factor)
