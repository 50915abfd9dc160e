"""The native backend: a batched QP solver in torch for many tiny dense QPs.

Why hand-written: the lower levels here have ≈5 variables and ≈20–30 rows, solved for
thousands of environments per step. General solvers (and cvxpylayers around them) pay a
per-instance Python/C boundary cost that dwarfs the arithmetic; here every instance of
the batch advances together through the same small tensor operations.

On CPU batches without equality rows the default is the compiled **dual active-set**
method of :mod:`bilevel.qp.active_set` (exact, and several times faster for these sizes);
the instances it cannot certify (infeasible ones, step cap, Q not PD) come here. The
implicit backward then runs in its compiled adjoint kernel as well. ``method=
"interior_point"`` (or ``kernel="torch"``, or a GPU, or equality rows) selects the path
below for the whole batch.

Algorithm of the interior-point path, per batch:

1. **Mehrotra predictor–corrector interior point** on ``Gz + s = h, s ≥ 0, Az = b`` with
   the normal equations reduced to the n×n matrix ``Q + Gᵀ diag(λ/s) G`` (batched
   Cholesky; a p×p Schur complement for equality rows). Converged instances are frozen.
2. **Active-set polish**: rows with ``λ > s`` are taken as binding and the equality-
   constrained KKT system on those rows is solved directly (LU, small regularisation
   plus iterative refinement so degenerate active sets still solve). The polished point
   is accepted when it is primal feasible and its multipliers are non-negative; it is
   then exact to rounding, not just to the interior-point tolerance.
3. **Elastic fallback**: instances the interior point could not solve are re-solved as
   ``min ½zᵀQz + qᵀz + ρ·Σ max(0, Gz − h)`` (ℓ1 slacks), and flagged ``RELAXED`` when
   the slacks are non-zero. Rows carried at the fixed multiplier ρ must stay violated
   at the polished point and binding multipliers may not exceed ρ; an elastic solve that
   hit ``max_iter`` is kept only if its polished point passes the elastic KKT conditions.
   Nothing raises for the batch; hopeless instances are flagged ``FAILED`` and get zero
   gradients.

This path runs on an equilibrated copy of the batch
(:class:`~bilevel.qp.scaling.Scaling`: objective, rows and variables rescaled by powers of
two, redundant equality rows made inert), because its tolerances have absolute floors that
are only meaningful at unit scale. Whatever either path returns is SOLVED only if it passes
:func:`~bilevel.qp.certify.certify`, a scale-free KKT test on the original data (at
over-determined vertices after non-negative least-squares multipliers,
:func:`~bilevel.qp.certify._repair_duals`); a non-convex Q is FAILED.

Backward (implicit differentiation): the KKT system of step 2 at the solution,
``[Q Aᵀ Cᵀ; A 0 0; C 0 0] [z; ν; μ] = [−q′; b; d]`` with C the binding rows, is
differentiated; one adjoint solve with the same factorisation gives every gradient.
A non-finite upstream gradient is passed on: that instance's gradients are all NaN
(zeroing them would hide the upstream bug); the other instances are exact as always.

Convention at degenerate points: a *weakly active* row (tight, λ = 0) is classified by
the interior point's ``λ > s`` test at its final iterate and then treated as either fully
binding or free. Both choices give the Jacobian of one of the adjacent smooth pieces of
the solution map, i.e. an element of its B-subdifferential; which one is not specified.
For an elastic solution, violated rows enter with their fixed multiplier ρ (through
``q′ = q + ρ Σ_viol Gᵢ``) and exactly tight rows as binding rows.

Layout: this module holds the dispatch (:func:`solve`, the active-set path); the options
are :class:`~bilevel.qp.options.NativeOptions`; the interior-point path lives in
:mod:`~bilevel.qp.ip_path` (driver),
:mod:`~bilevel.qp.interior_point` (step 1), :mod:`~bilevel.qp.polish` (step 2),
:mod:`~bilevel.qp.elastic` (step 3), :mod:`~bilevel.qp.scaling` and
:mod:`~bilevel.qp.certify`; the KKT factorisation in :mod:`~bilevel.qp.kkt`, the result in
:mod:`~bilevel.qp.solution` and the backward pass in :mod:`~bilevel.qp.backward`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from bilevel._numba import AVAILABLE, launch
from bilevel.info import SOLVED, QPInfo
from bilevel.qp._ops import _contiguous, _numpy, _view
from bilevel.qp.certify import CERTIFY_TOL
from bilevel.qp.ip_path import _solve_interior_point
from bilevel.qp.options import NativeOptions
from bilevel.qp.problem import QP
from bilevel.qp.solution import CompiledFactors, NativeSolution


def solve(qp: QP, options: NativeOptions = NativeOptions()) -> NativeSolution:
    """Solve a batch; see the module docstring. Runs without autograd.

    float32 problems are solved in float64 and the results cast back: the systems are
    tiny, so the cost is small, and single precision is too coarse for the active-set
    polish to certify points reliably (seen on degenerate instances).
    """
    if torch.is_grad_enabled():
        with torch.no_grad():
            return _solve_wide(qp, options)
    return _solve_wide(qp, options)  # already without autograd: no context to enter


def _solve_wide(qp: QP, options: NativeOptions) -> NativeSolution:
    if qp.dtype == torch.float64:
        return _solve(qp.expanded(), options)
    wide = QP.trusted(qp.Q.double(), qp.q.double(), qp.G.double(), qp.h.double(),
                      None if qp.A is None else qp.A.double(),
                      None if qp.b is None else qp.b.double())
    return _solve(wide.expanded(), options).to(qp.dtype)


def _compiled_applies(qp: QP, opt: NativeOptions) -> bool:
    return (AVAILABLE and opt.kernel != "torch" and qp.A is None
            and qp.G.is_cpu)


def _solve(qp: QP, opt: NativeOptions) -> NativeSolution:
    """Dispatch: compiled dual active set where it applies, else the interior point."""
    if qp.batch_size == 0:
        return _empty_solution(qp, opt)
    if opt.method == "auto" and _compiled_applies(qp, opt) and qp.G.shape[-2] > 0:
        return _solve_active_set(qp, opt)
    sol = _solve_interior_point(qp, opt)
    assert sol.inner is not None  # the interior-point path keeps its scaled solution
    sol.inner.compiled = _compiled_applies(qp, opt)
    return sol


def _empty_solution(qp: QP, opt: NativeOptions) -> NativeSolution:
    """A batch of 0 instances: empty results of the right shapes (nothing to solve, and
    the batched reductions of the solvers have no identity on an empty batch)."""
    B, m, n = qp.G.shape
    kw: dict[str, Any] = dict(dtype=qp.dtype, device=qp.device)
    info = QPInfo.empty_like(0, m, qp.device, qp.dtype)
    info.polished = torch.zeros(0, dtype=torch.bool, device=qp.device)
    nu = None if qp.A is None else torch.zeros(0, qp.A.shape[1], **kw)
    info.eq_duals = nu
    binding = torch.zeros(0, m, dtype=torch.bool, device=qp.device)
    return NativeSolution(torch.zeros(0, n, **kw), info, qp, binding, nu, binding.clone(),
                          torch.zeros(0, **kw), opt.resolved_delta(qp.dtype))


def _solve_active_set(qp: QP, opt: NativeOptions) -> NativeSolution:
    """The compiled dual active-set method; uncertified instances go to the interior point."""
    from bilevel.qp import active_set

    Q, q, G, h = qp.Q, qp.q, qp.G, qp.h
    B, m, n = G.shape
    z, lam = np.empty((B, n)), np.empty((B, m))
    act = np.empty((B, m), dtype=np.bool_)
    # Arrays of one shape and dtype share an allocation (each a C-contiguous slice).
    steps, code, k = np.empty((3, B), dtype=np.int64)
    res = np.empty((B, 2))
    L, WA, R = np.empty((3, B, n, n))
    factors = CompiledFactors(L, WA, R, k, np.empty((B, n), dtype=np.int64),
                              np.empty(B, dtype=np.bool_))
    # A Q shared by the batch (an expanded view) is passed once and factorised once.
    Q_np = _view(Q)
    Q_np = np.ascontiguousarray(Q_np[:1]) if B > 1 and Q_np.strides[0] == 0 else _contiguous(Q_np)
    launch(active_set.solve_batch, active_set.solve_batch_parallel, B, Q_np, _numpy(q),
           _numpy(G), _numpy(h), opt.active_set_tol, CERTIFY_TOL, 3 * (m + n), z, lam, act,
           steps, code, res, L, WA, R, k, factors.order)
    certified = np.equal(code, active_set.CERTIFIED, out=factors.valid)
    zt, lamt = torch.from_numpy(z), torch.from_numpy(lam)
    active, iters = torch.from_numpy(act), torch.from_numpy(steps)
    primal, dual = torch.from_numpy(res[:, 0]), torch.from_numpy(res[:, 1])
    # The constant reports through numpy: ≈ 1 µs each instead of a torch factory's ≈ 3–4.
    status = torch.from_numpy(np.full(B, SOLVED, dtype=np.int64))
    violated = torch.from_numpy(np.zeros((B, m), dtype=np.bool_))
    rho = torch.from_numpy(np.zeros(B))  # float64, as G on this path
    polished = torch.from_numpy(np.ones(B, dtype=np.bool_))
    if np.count_nonzero(certified) < B:  # (ndarray.all() goes through numpy's Python layer)
        idx = torch.from_numpy(~certified).nonzero().squeeze(-1)
        sub = _solve_interior_point(QP.trusted(Q[idx], q[idx], G[idx], h[idx]), opt)
        zt, lamt = zt.index_copy(0, idx, sub.z), lamt.index_copy(0, idx, sub.info.duals)
        active = active.index_copy(0, idx, sub.binding)
        iters = iters.index_add(0, idx, sub.info.iterations)
        status = status.index_copy(0, idx, sub.info.status)
        violated = violated.index_copy(0, idx, sub.violated)
        rho = rho.index_copy(0, idx, sub.rho)
        assert sub.info.polished is not None  # the interior-point path reports it
        polished = polished.index_copy(0, idx, sub.info.polished)
        primal = primal.index_copy(0, idx, sub.info.primal_residual)
        dual = dual.index_copy(0, idx, sub.info.dual_residual)
    info = QPInfo(status=status, iterations=iters, primal_residual=primal,
                  dual_residual=dual, active=active, duals=lamt, eq_duals=None,
                  polished=polished)
    return NativeSolution(zt, info, qp, active, None, violated, rho,
                          opt.resolved_delta(G.dtype), None, compiled=True, factors=factors)

