"""Compiled dual active-set QP solver and KKT adjoint for batches of tiny dense QPs (numba).

Why hand-written: the lower levels here have ≈5 variables and ≈30 rows of which 0–3 bind.
A *dual* active-set method (Goldfarb & Idnani, 1983) starts at the unconstrained
minimiser and adds one violated row at a time, so its work grows with the number of
binding rows, not with the number of rows; an interior point pays for every row in every
one of its ≈10 iterations. Per instance this is a few hundred flops of scalar code —
about a microsecond — where batched tensor operations would pay their call overhead.

Formulation. With ``Q = LLᵀ``, ``u = Lᵀz``, ``c = L⁻¹q`` and ``w_j = L⁻¹g_j`` the QP is the
projection ``min ½‖u‖² + cᵀu s.t. w_jᵀu ≤ h_j``. The working set ``A`` is kept linearly
independent and its Gram matrix ``M = W_AᵀW_A`` is refactorised whenever ``A`` changes
(k ≤ n is tiny, so this is cheaper and more robust than updating factors).

Exactness. Each time a row joins the working set, the point and multipliers are
recomputed from the equality-constrained KKT system on ``A`` (not accumulated from
steps), so the result is exact to rounding. An instance is *certified* when no row is
violated beyond ``feas_tol · (1 + |h_j| + Σ_i |g_ji z_i|)``, every multiplier is
non-negative, and the returned point passes the scale-free KKT certificate of
:func:`bilevel.qp.certify.certify` to ``cert_tol`` (the floors of the first two tests are
right at unit scale only; far from it the certificate decides). Instances the method
finds infeasible, or that hit the step cap, or whose data are not positive definite, or
that fail the certificate, are flagged and handed back to the interior point and its
elastic relaxation (:mod:`bilevel.qp.native`), so nothing is decided here on a guess.

The adjoint kernel solves the binding-set KKT system ``[Q Cᵀ; C −δI]`` of any solution
(this solver's or the interior point's) by the same range-space reduction
``(CQ⁻¹Cᵀ + δI) w = CQ⁻¹g``, with one step of iterative refinement against ``δ = 0``,
and writes the gradients with respect to (Q, q, G, h) directly.

Compiled with the fast-math flags that only reassociate and contract (no ``nnan`` /
``ninf``), so the finiteness and infinity tests stay exact, and with numpy's error model
(a division by zero gives inf/NaN, never an exception out of the batch).

Why one module of ≈ 650 lines: the solver and the adjoint share ``_cholesky_*``,
``_forward`` / ``_backward`` and ``_gram``, and numba inlines and optimises such calls
only within one compilation; its on-disk cache (``cache=True``) also keys a kernel on its
own file only, so a helper moved to another module could change without invalidating the
cached callers. The one large piece, ``_solve_range``, is a single loop over the batch's
instances that keeps its working set in locals; cutting it up would move that state into
arrays passed around. The self-contained kernels of the interior-point path (scaling and
certificate) live in :mod:`bilevel.qp.certify_kernels`; :mod:`bilevel.qp.native` is the
readable entry point.
"""

from __future__ import annotations

import math

import numpy as np

from bilevel._numba import njit, prange

FAST = {"nsz", "arcp", "contract", "reassoc"}  # no nnan/ninf: inf and NaN tests stay exact

# Statuses of the forward kernel, per instance.
CERTIFIED = 0
INFEASIBLE = 1  # a violated row that no step can repair (or a numerical dead end)
STEP_CAP = 2
NOT_PD = 3
UNCERTIFIED = 4  # converged, but the returned point fails the final KKT certificate


@njit(cache=True, fastmath=FAST, error_model="numpy")
def _cholesky_strict(A, L, Li, n):
    """Lower Cholesky factor L of A (n×n) and its reciprocal diagonal Li; False if not PD."""
    for j in range(n):
        acc = A[j, j]
        for k in range(j):
            acc -= L[j, k] * L[j, k]
        if not acc > 0.0:
            return False
        L[j, j] = math.sqrt(acc)
        Li[j] = 1.0 / L[j, j]
        for i in range(j + 1, n):
            t = A[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t * Li[j]
    return True


@njit(cache=True, fastmath=FAST, error_model="numpy")
def _cholesky_ridge(A, L, Li, n):
    """Cholesky with a growing ridge where A is not numerically PD (never fails)."""
    scale = 1.0
    for i in range(n):
        scale = max(scale, abs(A[i, i]))
    ridge = 0.0
    for attempt in range(6):
        for i in range(n):
            A[i, i] += ridge
        ok = _cholesky_strict(A, L, Li, n)
        for i in range(n):
            A[i, i] -= ridge
        if ok:
            return
        ridge = scale * (1e-12 if attempt == 0 else ridge / scale * 1e4)
    for i in range(n):  # hopeless: identity (the instance is reported failed anyway)
        for j in range(n):
            L[i, j] = 1.0 if i == j else 0.0
        Li[i] = 1.0


@njit(cache=True, fastmath=FAST, error_model="numpy")
def _forward(L, Li, b, x, n):
    """x = L⁻¹ b (L lower triangular, Li its reciprocal diagonal)."""
    for i in range(n):
        t = b[i]
        for k in range(i):
            t -= L[i, k] * x[k]
        x[i] = t * Li[i]


@njit(cache=True, fastmath=FAST, error_model="numpy")
def _backward(L, Li, b, x, n):
    """x = L⁻ᵀ b."""
    for i in range(n - 1, -1, -1):
        t = b[i]
        for k in range(i + 1, n):
            t -= L[k, i] * x[k]
        x[i] = t * Li[i]


@njit(cache=True, fastmath=FAST, error_model="numpy")
def _gram(WA, k, n, shift, M):
    """M = W_A W_Aᵀ + shift·I for the first k (compact) rows of WA."""
    for a in range(k):
        for c in range(a + 1):
            acc = 0.0
            for i in range(n):
                acc += WA[a, i] * WA[c, i]
            M[a, c] = acc
            M[c, a] = acc
        M[a, a] += shift


@njit(cache=True, fastmath=FAST, error_model="numpy")
def _abs_dot(g, z, n):
    """Σ |g_i z_i|: the rounding scale of g·z."""
    acc = 0.0
    for i in range(n):
        acc += abs(g[i] * z[i])
    return acc


@njit(cache=True, fastmath=FAST, error_model="numpy")
def _row_norm(g, n):
    """‖g‖₂ without overflow (a row beyond 1e154 squares to inf): scaled by its largest
    |entry| first; 0 for a zero row. For the reported residual only (the pivoting rule
    keeps its plain norms)."""
    big = 0.0
    for i in range(n):
        big = max(big, abs(g[i]))
    if not big > 0.0 or big == math.inf:
        return big
    acc = 0.0
    for i in range(n):
        x = g[i] / big
        acc += x * x
    return big * math.sqrt(acc)


@njit(cache=True, fastmath=FAST, error_model="numpy")
def _zscale(qmax, Qmax, zmax, G, h, m, n):
    """The scale of z the certificate uses below zero: max(‖z‖∞, min(‖q‖∞ / ‖Q‖max,
    max_j |h_j| / ‖g_j‖∞)) over what is positive — what the data say z's size is (the
    smaller of the two, as ‖q‖/‖Q‖ overstates it for an ill-conditioned Q whose
    constraints bind, and far rows overstate it when none binds); see
    :class:`bilevel.qp.scaling.Scaling`, which picks σ the same way."""
    obj = qmax / Qmax
    rows = 0.0
    for j in range(m):
        gmax = 0.0
        for i in range(n):
            gmax = max(gmax, abs(G[j, i]))
        if gmax > 0.0:
            rows = max(rows, abs(h[j]) / gmax)
    if obj > 0.0 and rows > 0.0:
        return max(zmax, min(obj, rows))
    return max(zmax, obj, rows)


@njit(cache=True, fastmath=FAST, error_model="numpy")
def _solve_range(lo, hi, Q, q, G, h, feas_tol, cert_tol, max_steps, z_out, lam_out,
                 active_out, steps_out, status_out, res_out, L_out, WA_out, R_out, k_out,
                 order_out):
    """Dual active-set solve of instances ``lo..hi−1``; see the module docstring.

    Besides the solution it writes, per instance, the primal and dual residuals
    (``res_out``) and the factors the adjoint reuses: L, the k working rows W_A in
    working-set order (their row indices in ``order_out``) and R = chol(W_A W_Aᵀ).
    """
    B = G.shape[0]
    m = G.shape[1]
    n = G.shape[2]
    L = np.zeros((n, n))
    Li = np.empty(n)
    c = np.empty(n)
    u = np.empty(n)
    z = np.empty(n)
    d = np.empty(n)
    W = np.empty((m, n))  # W[j] = L⁻¹ g_j, computed when row j first enters
    wc = np.empty(m)  # w_j · c
    have_w = np.zeros(m, dtype=np.bool_)
    in_set = np.zeros(m, dtype=np.bool_)
    gnorm = np.empty(m)
    g1 = np.empty(m)
    gaps = np.empty(m)  # g_j·z − h_j of the returned point
    lam = np.zeros(m)
    act = np.zeros(n + 1, dtype=np.int64)
    R = np.zeros((n + 1, n + 1))  # chol of the working set's Gram matrix
    Ri = np.empty(n + 1)
    M = np.zeros((n + 1, n + 1))
    WA = np.zeros((n + 1, n))
    t = np.empty(n + 1)
    y = np.empty(n + 1)
    r = np.empty(n + 1)
    shared_q = Q.shape[0] == 1 and B > 1  # one Q for the batch: factorise it once
    q_pd = True
    if shared_q:
        q_pd = _cholesky_strict(Q[0], L, Li, n)
    for b in range(lo, hi):
        Qb = Q[0] if shared_q else Q[b]
        qb, Gb, hb = q[b], G[b], h[b]
        for j in range(m):
            lam[j] = 0.0
            have_w[j] = False
            in_set[j] = False
            gnorm[j] = -1.0  # row norms are computed when a row is first violated
        steps = 0
        status = CERTIFIED
        k = 0
        if not (q_pd if shared_q else _cholesky_strict(Qb, L, Li, n)):
            status = NOT_PD
        else:
            _forward(L, Li, qb, c, n)  # c = L⁻¹q, u = −c (the unconstrained minimiser)
            for i in range(n):
                u[i] = -c[i]
            p = -1
            while True:
                if p < 0:
                    # z = L⁻ᵀu, then the most violated row (in distance), or done.
                    _backward(L, Li, u, z, n)
                    zmax = 0.0
                    for i in range(n):
                        zmax = max(zmax, abs(z[i]))
                    best = 0.0
                    for j in range(m):
                        viol = -hb[j]
                        for i in range(n):
                            viol += Gb[j, i] * z[i]
                        thr = feas_tol * (1.0 + abs(hb[j]))
                        if viol > thr and not in_set[j]:
                            if gnorm[j] < 0.0:
                                s2 = 0.0
                                s1 = 0.0
                                for i in range(n):
                                    s2 += Gb[j, i] * Gb[j, i]
                                    s1 += abs(Gb[j, i])
                                gnorm[j] = math.sqrt(s2)
                                g1[j] = s1
                            if viol > thr + feas_tol * g1[j] * zmax or viol > (
                                    thr + feas_tol * _abs_dot(Gb[j], z, n)):
                                score = viol / gnorm[j] if gnorm[j] > 0.0 else math.inf
                                if score > best:
                                    best = score
                                    p = j
                    if p < 0:
                        break
                    if not have_w[p]:
                        _forward(L, Li, Gb[p], W[p], n)
                        acc_c = 0.0
                        for i in range(n):
                            acc_c += W[p, i] * c[i]
                        wc[p] = acc_c
                        have_w[p] = True
                if steps >= max_steps:
                    status = STEP_CAP
                    break
                steps += 1
                # Direction per unit of the entering multiplier: the working multipliers
                # move by −r = −M⁻¹W_A w_p, the point by −d, d = w_p − W_Aᵀr.
                for a in range(k):
                    acc = 0.0
                    for i in range(n):
                        acc += WA[a, i] * W[p, i]
                    t[a] = acc
                _forward(R, Ri, t, y, k)  # y = R⁻¹t (kept: it is R's new row on an add)
                _backward(R, Ri, y, r, k)  # r = R⁻ᵀy
                wp2 = 0.0
                dd = 0.0
                viol = -hb[p]
                for i in range(n):
                    wpi = W[p, i]
                    acc = wpi
                    for a in range(k):
                        acc -= WA[a, i] * r[a]
                    d[i] = acc
                    dd += acc * acc
                    wp2 += wpi * wpi
                    viol += wpi * u[i]
                dependent = k >= n or dd <= 1e-10 * wp2
                t_full = math.inf if dependent else max(viol, 0.0) / dd
                t_part = math.inf
                block = -1
                for a in range(k):
                    la = max(lam[act[a]], 0.0)
                    if r[a] > 1e-12 * (1.0 + la):
                        ratio = la / r[a]
                        if ratio < t_part:
                            t_part = ratio
                            block = a
                if t_full == math.inf and t_part == math.inf:
                    status = INFEASIBLE
                    break
                if t_full <= t_part:
                    # Full step: p joins the set (R gains the row [y, ‖d‖]); the point and
                    # multipliers are then recomputed exactly on the new set.
                    for e in range(k):
                        R[k, e] = y[e]
                    R[k, k] = math.sqrt(dd)
                    Ri[k] = 1.0 / R[k, k]
                    for i in range(n):
                        WA[k, i] = W[p, i]
                    act[k] = p
                    in_set[p] = True
                    k += 1
                    for a in range(k):
                        t[a] = -(hb[act[a]] + wc[act[a]])
                    _forward(R, Ri, t, y, k)
                    _backward(R, Ri, y, r, k)
                    for i in range(n):
                        acc = -c[i]
                        for a in range(k):
                            acc -= WA[a, i] * r[a]
                        u[i] = acc
                    for a in range(k):
                        lam[act[a]] = r[a]
                    p = -1
                else:
                    # Partial step: a working row's multiplier reaches zero and leaves.
                    if not dependent:
                        for i in range(n):
                            u[i] -= t_part * d[i]
                    for a in range(k):
                        lam[act[a]] -= t_part * r[a]
                    lam[p] += t_part
                    leaving = act[block]
                    lam[leaving] = 0.0
                    in_set[leaving] = False
                    for a in range(block, k - 1):
                        act[a] = act[a + 1]
                        for i in range(n):
                            WA[a, i] = WA[a + 1, i]
                    k -= 1
                    _gram(WA, k, n, 0.0, M)
                    if not _cholesky_strict(M, R, Ri, k):
                        status = INFEASIBLE
                        break
            if status == CERTIFIED and k > 0:
                # One step of iterative refinement on the working set's KKT system: u was
                # recomputed as −c − W_Aᵀμ, which loses digits when ‖c‖ is large.
                _backward(L, Li, u, z, n)
                for i in range(n):
                    acc = -qb[i]
                    for e in range(n):
                        acc -= Qb[i, e] * z[e]
                    for a in range(k):
                        acc -= Gb[act[a], i] * lam[act[a]]
                    d[i] = acc  # −(Qz + q + Cᵀμ)
                _forward(L, Li, d, d, n)  # d ← L⁻¹d (in place: row i reads d[:i] only)
                for a in range(k):  # t = W_A L⁻¹ r_top − (h_A − C z)
                    ja = act[a]
                    acc = hb[ja]
                    for i in range(n):
                        acc -= Gb[ja, i] * z[i]
                    acc = -acc
                    for i in range(n):
                        acc += WA[a, i] * d[i]
                    t[a] = acc
                _forward(R, Ri, t, y, k)
                _backward(R, Ri, y, r, k)
                for i in range(n):  # u ← u + L⁻¹r_top − W_Aᵀ dμ  (du in u-space)
                    acc = d[i]
                    for a in range(k):
                        acc -= WA[a, i] * r[a]
                    u[i] += acc
                for a in range(k):
                    lam[act[a]] += r[a]
            if status == CERTIFIED:
                _backward(L, Li, u, z, n)
                scale = 1.0
                for i in range(n):
                    scale = max(scale, abs(qb[i]))
                for j in range(m):
                    if lam[j] < -feas_tol * scale:
                        status = INFEASIBLE
                    lam[j] = max(lam[j], 0.0)
        # Residuals of what is returned, max_j (g_j·z − h_j)₊ / ‖g_j‖₂ (the distance of z
        # from row j's half-space, see bilevel.qp.certify.residuals) and ‖Qz + q + Gᵀλ‖∞,
        # and the certificate CERTIFIED requires: the scale-free KKT test of
        # bilevel.qp.certify.certify to cert_tol, with z's scale from _zscale. (The tests
        # above have absolute floors, 1 + |h_j| and 1 + ‖q‖∞, cheap and right at unit
        # scale; far from it this certificate decides, and what fails it goes to the
        # equilibrated interior point.) Lower bounds of the tolerances settle nearly
        # every instance in the passes that compute the residuals anyway. A non-finite
        # residual term (NaN or inf data, which QP(..., check_values=False) lets through:
        # max() would drop a NaN) is never certified; the interior-point path reports
        # such an instance FAILED.
        res_p = 0.0
        res_d = 0.0
        if status == CERTIFIED:
            qmax = 0.0
            Qmax = 0.0  # Q ≻ 0 here: its largest entry is on the diagonal
            zmax = 0.0
            for i in range(n):
                qmax = max(qmax, abs(qb[i]))
                Qmax = max(Qmax, Qb[i, i])
                zmax = max(zmax, abs(z[i]))
            zs = -1.0  # the exact scale of z, computed when needed
            dscale = max(qmax, Qmax * zmax)
            nonfinite = 0.0  # stays 0 unless a residual term is NaN or inf (0·inf = NaN)
            for i in range(n):
                acc = qb[i]
                for e in range(n):
                    acc += Qb[i, e] * z[e]
                for a in range(k):
                    acc += Gb[act[a], i] * lam[act[a]]
                nonfinite += acc * 0.0
                res_d = max(res_d, abs(acc))
            if nonfinite != 0.0:
                status = UNCERTIFIED
            if status == CERTIFIED and not res_d <= cert_tol * dscale:
                zs = _zscale(qmax, Qmax, zmax, Gb, hb, m, n)
                dscale = max(dscale, Qmax * zs)
                for i in range(n):
                    mag = 0.0
                    for e in range(n):
                        mag += abs(Qb[i, e] * z[e])
                    dual = 0.0
                    for a in range(k):
                        dual += abs(Gb[act[a], i]) * lam[act[a]]
                    dscale = max(dscale, mag, dual)
                if not res_d <= cert_tol * dscale:
                    status = UNCERTIFIED
            # Rows, against cert_tol·|h_j|: violation of any row, looseness of a working
            # row; the exact test only if some row exceeds that (h_j ≈ 0, or trouble).
            worst = -math.inf
            for j in range(m):
                acc = -hb[j]
                for i in range(n):
                    acc += Gb[j, i] * z[i]
                nonfinite += acc * 0.0
                gaps[j] = acc
                res_p = max(res_p, acc)
                worst = max(worst, acc - cert_tol * abs(hb[j]))
            if res_p > 0.0:  # as a distance (a pass of its own keeps the loop above lean)
                res_p = 0.0
                for j in range(m):
                    if gaps[j] > 0.0:
                        res_p = max(res_p, gaps[j] / _row_norm(Gb[j], n))  # zero row: inf
            for a in range(k):
                ja = act[a]
                acc = hb[ja]
                for i in range(n):
                    acc -= Gb[ja, i] * z[i]
                worst = max(worst, acc - cert_tol * abs(hb[ja]))
            if nonfinite != 0.0:
                status = UNCERTIFIED
            if worst > 0.0 and status == CERTIFIED:
                if zs < 0.0:
                    zs = _zscale(qmax, Qmax, zmax, Gb, hb, m, n)
                for j in range(m):
                    acc = -hb[j]
                    gmax = 0.0
                    for i in range(n):
                        acc += Gb[j, i] * z[i]
                        gmax = max(gmax, abs(Gb[j, i]))
                    # violated a little, or a working row whose multiplier matters
                    if acc > 0.0 or (in_set[j] and lam[j] * gmax > cert_tol * dscale):
                        row = abs(hb[j]) + _abs_dot(Gb[j], z, n) + gmax * zs
                        if not abs(acc) <= cert_tol * row:
                            status = UNCERTIFIED
        ok = status == CERTIFIED
        res_out[b, 0] = res_p
        res_out[b, 1] = res_d
        for i in range(n):
            z_out[b, i] = z[i] if ok else 0.0
        for j in range(m):
            lam_out[b, j] = lam[j] if ok else 0.0
            active_out[b, j] = in_set[j] and ok
        steps_out[b] = steps
        status_out[b] = status
        k_out[b] = k if ok else 0
        if ok:
            for i in range(n):
                for e in range(n):
                    L_out[b, i, e] = L[i, e]
            for a in range(k):
                order_out[b, a] = act[a]
                for i in range(n):
                    WA_out[b, a, i] = WA[a, i]
                for e in range(k):
                    R_out[b, a, e] = R[a, e] if e <= a else 0.0


@njit(cache=True, fastmath=FAST, error_model="numpy")
def _kkt_solve(L, Li, WA, k, n, R, Ri, r_top, r_bot, x_u, x_w, g_hat, t, tmp, v):
    """Solve ``[Q Cᵀ; C −δI] [x_u; x_w] = [r_top; r_bot]``: Q = LLᵀ, W_A = C L⁻ᵀ,
    R = chol(W_A W_Aᵀ + δI) (the range-space reduction of the module docstring)."""
    _forward(L, Li, r_top, g_hat, n)
    for a in range(k):
        acc = -r_bot[a]
        for i in range(n):
            acc += WA[a, i] * g_hat[i]
        t[a] = acc
    _forward(R, Ri, t, tmp, k)
    _backward(R, Ri, tmp, x_w, k)
    for i in range(n):
        acc = g_hat[i]
        for a in range(k):
            acc -= WA[a, i] * x_w[a]
        v[i] = acc
    _backward(L, Li, v, x_u, n)


@njit(cache=True, fastmath=FAST, error_model="numpy")
def _adjoint_range(lo, hi, Q, G, z, lam, binding, violated, rho, use, factored, L_f, WA_f,
                   R_f, k_f, order_f, grad_z, delta, refine, dQ, dq, dG, dh):
    """Gradients of ``Σ grad_z · z*`` w.r.t. (Q, q, G, h) for instances ``lo..hi−1``
    (outputs zero-initialised).

    Per instance: ``[u; w] = K⁻¹ [grad_z; 0]`` on the binding rows, then
    ``dq = −u``, ``dQ = −½(u zᵀ + z uᵀ)``, ``dG_j = −(λ_j u + w_j z)`` and ``dh_j = w_j`` on
    binding rows, ``dG_j = −ρ_j u`` on rows an elastic solution carries at multiplier
    ρ_j (``rho`` is (B, m), or (B, 1) for one ρ per instance).
    ``factored`` instances reuse the forward kernel's L, W_A, R (a linearly independent
    working set, so no regularisation or refinement is needed); the others (interior-
    point solutions, possibly degenerate binding sets) are factorised here with the
    ``δ`` regularisation and ``refine`` steps of iterative refinement, like the torch path.
    An instance whose upstream gradient is not finite gets NaN everywhere (whether or not
    it is used); one whose adjoint is not finite otherwise is left at zero.
    """
    m = G.shape[1]
    n = G.shape[2]
    per_row = rho.shape[1] > 1  # ρ (B, m) per row or (B, 1) per instance
    L = np.zeros((n, n))
    Li = np.empty(n)
    Qc = np.empty((n, n))
    WA = np.empty((m, n))
    act = np.zeros(m, dtype=np.int64)
    M = np.zeros((m, m))
    R = np.zeros((m, m))
    Ri = np.empty(m)
    g_hat = np.empty(n)
    v = np.empty(n)
    u = np.empty(n)
    du = np.empty(n)
    r_top = np.empty(n)
    w = np.empty(m)
    dw = np.empty(m)
    r_bot = np.zeros(m)
    t = np.empty(m)
    tmp = np.empty(m)
    for b in range(lo, hi):
        gb = grad_z[b]
        upstream_ok = True
        for i in range(n):
            if not math.isfinite(gb[i]):
                upstream_ok = False
        if not upstream_ok:  # a non-finite upstream gradient is passed on, as NaN
            for i in range(n):
                dq[b, i] = math.nan
                for e in range(n):
                    dQ[b, i, e] = math.nan
            for j in range(m):
                dh[b, j] = math.nan
                for i in range(n):
                    dG[b, j, i] = math.nan
            continue
        if not use[b]:
            continue
        Qb, Gb, zb = Q[b], G[b], z[b]
        k = 0
        if factored[b]:
            k = k_f[b]
            for a in range(k):
                act[a] = order_f[b, a]
        else:
            for j in range(m):
                if binding[b, j]:
                    act[k] = j
                    k += 1
        if factored[b]:
            Lb, WAb, Rb = L_f[b], WA_f[b], R_f[b]
            for i in range(n):
                Li[i] = 1.0 / Lb[i, i]
            for a in range(k):
                Ri[a] = 1.0 / Rb[a, a]
                r_bot[a] = 0.0
            _kkt_solve(Lb, Li, WAb, k, n, Rb, Ri, gb, r_bot, u, w, g_hat, t, tmp, v)
        else:
            for i in range(n):
                for e in range(n):
                    Qc[i, e] = Qb[i, e]
            _cholesky_ridge(Qc, L, Li, n)
            for a in range(k):
                _forward(L, Li, Gb[act[a]], WA[a], n)
                r_bot[a] = 0.0
            scale = 1.0
            for i in range(n):
                scale = max(scale, abs(Qb[i, i]))
            _gram(WA, k, n, delta * scale, M)
            _cholesky_ridge(M, R, Ri, k)
            _kkt_solve(L, Li, WA, k, n, R, Ri, gb, r_bot, u, w, g_hat, t, tmp, v)
            for _ in range(refine):
                # Residual against the unregularised system [Q Cᵀ; C 0].
                for i in range(n):
                    acc = gb[i]
                    for e in range(n):
                        acc -= Qb[i, e] * u[e]
                    for a in range(k):
                        acc -= Gb[act[a], i] * w[a]
                    r_top[i] = acc
                for a in range(k):
                    acc = 0.0
                    for i in range(n):
                        acc -= Gb[act[a], i] * u[i]
                    r_bot[a] = acc
                _kkt_solve(L, Li, WA, k, n, R, Ri, r_top, r_bot, du, dw, g_hat, t, tmp, v)
                for i in range(n):
                    u[i] += du[i]
                for a in range(k):
                    w[a] += dw[a]
        finite = True
        for i in range(n):
            if not math.isfinite(u[i]):
                finite = False
        for a in range(k):
            if not math.isfinite(w[a]):
                finite = False
        if not finite:
            continue
        for i in range(n):
            dq[b, i] = -u[i]
            for e in range(n):
                dQ[b, i, e] = -0.5 * (u[i] * zb[e] + zb[i] * u[e])
        for a in range(k):
            j = act[a]
            mu = 0.0 if violated[b, j] else lam[b, j]
            dh[b, j] = w[a]
            for i in range(n):
                dG[b, j, i] = -(mu * u[i] + w[a] * zb[i])
        for j in range(m):
            if violated[b, j]:
                rj = rho[b, j] if per_row else rho[b, 0]
                for i in range(n):
                    dG[b, j, i] -= rj * u[i]


# Entry points: the same per-instance code on one thread, or over contiguous chunks of the
# batch on ``chunks`` threads (bit-identical results; see bilevel._numba.launch).
@njit(cache=True, fastmath=FAST, error_model="numpy")
def solve_batch(Q, q, G, *args):
    """:func:`_solve_range` over the whole batch."""
    _solve_range(0, G.shape[0], Q, q, G, *args)


@njit(cache=True, fastmath=FAST, error_model="numpy", parallel=True)
def solve_batch_parallel(chunks, Q, q, G, *args):
    n = G.shape[0]
    for c in prange(chunks):
        _solve_range(c * n // chunks, (c + 1) * n // chunks, Q, q, G, *args)


@njit(cache=True, fastmath=FAST, error_model="numpy")
def adjoint_batch(Q, G, *args):
    """:func:`_adjoint_range` over the whole batch."""
    _adjoint_range(0, G.shape[0], Q, G, *args)


@njit(cache=True, fastmath=FAST, error_model="numpy", parallel=True)
def adjoint_batch_parallel(chunks, Q, G, *args):
    n = G.shape[0]
    for c in prange(chunks):
        _adjoint_range(c * n // chunks, (c + 1) * n // chunks, Q, G, *args)
