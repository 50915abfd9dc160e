"""The interior-point path of the native backend for a whole batch: equilibrate, interior
point, polish, elastic fallback, map back, certify (see :mod:`bilevel.qp.native`)."""

from __future__ import annotations

from dataclasses import replace

import torch
from torch import Tensor

from bilevel.info import FAILED, RELAXED, SOLVED, QPInfo
from bilevel.qp._ops import _mtv, _mv
from bilevel.qp.certify import (
    CERTIFY_TOL,
    _certify,
    _convex,
    _repair_duals,
    _row_norm,
    certify,
    residuals,
)
from bilevel.qp.elastic import _elastic, _elastic_kkt
from bilevel.qp.interior_point import run_interior_point
from bilevel.qp.options import NativeOptions
from bilevel.qp.polish import _polish
from bilevel.qp.problem import QP, _all_finite
from bilevel.qp.scaling import Scaling
from bilevel.qp.solution import NativeSolution


def _solve_interior_point(qp: QP, opt: NativeOptions) -> NativeSolution:
    """Equilibrate (:class:`Scaling`), solve, map back, certify.

    The ℓ1 relaxation keeps its meaning in the original units: every row is weighted by
    ``ρ = elastic_penalty · (1 + ‖q‖∞)`` there, i.e. ``ρ c / (s_j σ)`` in the scaled
    problem. An instance is SOLVED only if its point passes :func:`certify` on the
    original data; otherwise it is FAILED (its point is returned but not to be trusted).
    A non-convex instance (Q not positive semidefinite) is FAILED whatever the solver did,
    and so is an instance whose data hold a NaN or inf (:func:`_solve_finite`). A solved
    point that violates a row by more than rounding in that row's own units is first moved
    onto its tight rows (:func:`_refine_feasibility`).
    """
    bad = _non_finite(qp)
    if bad is not None:
        return _solve_finite(qp, opt, bad)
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
    # scale of z; the compiled version also gives the residuals and each instance's worst
    # row violation relative to the row's own terms.
    ok, res = _certify(qp, z, lam, nu, inner.violated, CERTIFY_TOL, sc.zscale)
    if bool(solved.any()):
        refined = _refine_feasibility(qp, z, solved, None if res is None else res[:, 2])
        if refined is not None:
            z = refined
            inner.z = z if sc.identity else z / sc.sigma[:, None]  # σ: a power of two
            inner._factor = None
            ok, res = _certify(qp, z, lam, nu, inner.violated, CERTIFY_TOL, sc.zscale)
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
    # The residuals of what is returned, every row counted (see residuals()).
    primal, dual = (res[:, 0], res[:, 1]) if res is not None else residuals(qp, z, lam, nu)
    info = replace(inner.info, status=status, primal_residual=primal,
                   dual_residual=dual, duals=lam, eq_duals=nu)
    return NativeSolution(z, info, qp, inner.binding, nu, inner.violated, rho,
                          inner.delta, inner=inner, scaling=sc)


def _non_finite(qp: QP) -> Tensor | None:
    """(B,) bool: the instances whose data hold a NaN or inf, or None if none does (one
    reduction per field settles that, :func:`~bilevel.qp.problem._all_finite`; the fields
    are batched to B here)."""
    fields = [x for x in (qp.Q, qp.q, qp.G, qp.h, qp.A, qp.b) if x is not None]
    if all(_all_finite(x) for x in fields):
        return None
    bad = torch.zeros(qp.G.shape[0], dtype=torch.bool, device=qp.G.device)
    for x in fields:
        bad = bad | ~torch.isfinite(x).flatten(1).all(-1)
    return bad if bool(bad.any()) else None


def _solve_finite(qp: QP, opt: NativeOptions, bad: Tensor) -> NativeSolution:
    """The batch with its instances ``bad`` (NaN or inf data, which only
    ``QP(..., check_values=False)`` lets through) reported FAILED with z = 0, λ = 0 and the
    residuals of that z on their data as they are (NaN or inf where the data make them
    so); nothing non-finite reaches the solvers, which see the trivial problem
    ``min ½‖z‖²`` (no binding row) in their place. The other instances are solved as
    usual, and the FAILED ones get no gradient."""
    B, m, n = qp.G.shape

    def put(x: Tensor, fill: Tensor | float) -> Tensor:
        return torch.where(bad.view(-1, *[1] * (x.ndim - 1)), fill, x)

    eye = torch.eye(n, dtype=qp.dtype, device=qp.device)
    clean = QP.trusted(put(qp.Q, eye), put(qp.q, 0.0), put(qp.G, 0.0), put(qp.h, 1.0),
                       None if qp.A is None else put(qp.A, 0.0),
                       None if qp.b is None else put(qp.b, 0.0))
    sol = _solve_interior_point(clean, opt)
    keep = ~bad[:, None]
    z = torch.where(keep, sol.z, 0.0)
    lam = torch.where(keep, sol.info.duals, 0.0)
    nu = None if sol.nu is None else torch.where(keep, sol.nu, 0.0)
    idx = bad.nonzero().squeeze(-1)
    sub = QP.trusted(qp.Q[idx], qp.q[idx], qp.G[idx], qp.h[idx],
                     None if qp.A is None else qp.A[idx], None if qp.b is None else qp.b[idx])
    primal, dual = residuals(sub, z[idx], lam[idx], None if nu is None else nu[idx])
    status = torch.where(bad, FAILED, sol.info.status)
    info = replace(sol.info, status=status, duals=lam, eq_duals=nu,
                   active=sol.info.active & keep,
                   primal_residual=sol.info.primal_residual.index_copy(0, idx, primal),
                   dual_residual=sol.info.dual_residual.index_copy(0, idx, dual))
    inner = sol.inner
    assert inner is not None  # the interior-point path keeps its scaled solution
    inner.info = replace(inner.info, status=torch.where(bad, FAILED, inner.info.status))
    return NativeSolution(z, info, qp, sol.binding & keep, nu, sol.violated & keep,
                          sol.rho * ~bad, sol.delta, inner=inner, scaling=sol.scaling)


# Rounds of _refine_feasibility: each gains ≈ 16 digits (float64's), so this reaches a row
# whose scale is float64's whole range away from z's.
REFINE_ROUNDS = 24
REFINE_TARGET = 1e-12  # the row violation, relative to the row's own terms, it stops at


def _refine_feasibility(qp: QP, z: Tensor, candidates: Tensor, strict: Tensor | None = None
                        ) -> Tensor | None:
    """Solved points (``candidates``, (B,) bool) moved onto their tight rows where they
    violate a row by more than :data:`CERTIFY_TOL` of that row's own terms
    ``Σ_i |g_ji z_i| + |h_j|``; None if no point needs it. ``strict``: that worst relative
    violation per instance where the compiled certificate computed it already.

    Why: the certificate allows each row ``CERTIFY_TOL · ‖g_j‖∞ · zscale`` besides its own
    terms (so that a point at z ≈ 0 is judged by the problem's scale, not by rounding
    noise), which in a row's own units is huge when its norm is far above the rest of
    the problem's: a row scaled by 1e100, or acrl's HC+O facets Σ|wᵢaᵢ| ≤ 20 at |w| ≈ 1e20,
    whose solved points violated the bound by 0.5–3.5 times. The solvers' z carries
    rounding noise of ≈ 1e-16 · zscale in every direction; each round removes most of it
    from the rows that are tight or violated (T) by the least-norm step onto them,
    ``dz = C⁺ (h_T − C z)`` with C the rows of T at unit norm (the equality rows always
    included). That moves z by no more than the noise (so stationarity is unaffected; the
    certificate still decides) and gains up to float64's precision per round. A round is
    kept only where it brings z closer to the rows it violates (the distance
    ``(g_j·z − h_j)₊ / ‖g_j‖₂``); an instance stops when its violations are within
    :data:`REFINE_TARGET` of the rows' own terms or a round no longer helps.
    """
    G, h, A, b = qp.G, qp.h, qp.A, qp.b
    m = G.shape[1]
    if m == 0 and A is None:
        return None  # unconstrained: no row to violate

    def measure(zz: Tensor, G: Tensor, h: Tensor, A: Tensor | None, b: Tensor | None
                ) -> tuple[Tensor, Tensor, Tensor | None]:
        """Per instance: the worst violation relative to the row's own terms, the worst
        distance from a violated row, and the rows of T."""
        gaps, owns, mats = [], [], []
        tight = None
        if m:
            gaps.append(_mv(G, zz) - h)
            owns.append(_mv(G.abs(), zz.abs()) + h.abs())
            mats.append(G)
            tight = gaps[0] >= -CERTIFY_TOL * owns[0]
        if A is not None:
            assert b is not None
            gaps.append((_mv(A, zz) - b).abs())
            owns.append(_mv(A.abs(), zz.abs()) + b.abs())
            mats.append(A)
        gap, own = torch.cat(gaps, 1), torch.cat(owns, 1)
        norm = _row_norm(torch.cat(mats, 1))
        over = gap > 0
        ratio = torch.where(over, gap / own, 0.0).amax(-1)
        dist = torch.where(over, gap / norm, 0.0).amax(-1)
        return ratio, dist, tight

    ratio = measure(z, G, h, A, b)[0] if strict is None else strict
    todo = candidates & (ratio > CERTIFY_TOL)
    if not bool(todo.any()):
        return None
    idx = todo.nonzero().squeeze(-1)
    Gs, hs = G[idx], h[idx]
    As = None if A is None else A[idx]
    bs = None if b is None else b[idx]
    zz = z[idx]
    C_full = Gs if As is None else torch.cat([Gs, As], 1)
    d_full = hs if bs is None else torch.cat([hs, bs], 1)
    norm = _row_norm(C_full)
    unit = norm > 0
    norm = torch.where(unit, norm, 1.0)
    C_unit = C_full / norm[..., None]
    ratio, dist, tight = measure(zz, Gs, hs, As, bs)
    live = ratio > REFINE_TARGET
    for _ in range(REFINE_ROUNDS):
        if not bool(live.any()):
            break
        use = unit if tight is None else unit & torch.cat(
            [tight, torch.ones_like(unit[:, m:])], 1)
        r = (d_full - _mv(C_full, zz)) / norm * use
        cand = zz + _mv(torch.linalg.pinv(C_unit * use[..., None]), r)
        ratio_new, dist_new, tight_new = measure(cand, Gs, hs, As, bs)
        better = live & (dist_new < dist)
        zz = torch.where(better[:, None], cand, zz)
        ratio = torch.where(better, ratio_new, ratio)
        dist = torch.where(better, dist_new, dist)
        if tight is not None and tight_new is not None:
            tight = torch.where(better[:, None], tight_new, tight)
        live = better & (ratio > REFINE_TARGET)
    return z.index_copy(0, idx, zz)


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
