"""Compiled CPU kernel for the native backend's interior point (numba).

Why: on a CPU the batched torch interior point is a loop of ≈60 small tensor operations
per iteration whose per-call overhead dominates for the tiny QPs of this library (5
variables, ≈30 rows). Here each instance runs the *same* Mehrotra predictor–corrector as
:func:`bilevel.qp.interior_point.interior_point` in compiled scalar code, one instance
after another, with a hand-written Cholesky of the n×n reduced system. Compiled with numpy's error
model: a division by zero gives inf/NaN (caught by the finiteness tests) rather than
raising out of the batch. The active-set polish and the
elastic fallback stay in torch (they run on the kernel's iterates), so results are the
same to rounding. Used for CPU tensors without equality rows when numba is importable
(with ``method="interior_point"``, or for the instances the default dual active-set
method of :mod:`bilevel.qp.active_set` hands over); otherwise the torch path runs.
"""

from __future__ import annotations

import math

import numpy as np

from bilevel._numba import njit


@njit(cache=True, error_model="numpy")
def _cholesky(H, L, n):
    """In-place lower Cholesky factor; a growing ridge when H is not numerically PD."""
    ridge = 0.0
    scale = 1.0
    for i in range(n):
        scale = max(scale, abs(H[i, i]))
    for attempt in range(5):
        ok = True
        for j in range(n):
            acc = H[j, j] + ridge
            for k in range(j):
                acc -= L[j, k] * L[j, k]
            if not acc > 0.0:
                ok = False
                break
            L[j, j] = math.sqrt(acc)
            for i in range(j + 1, n):
                t = H[i, j]
                for k in range(j):
                    t -= L[i, k] * L[j, k]
                L[i, j] = t / L[j, j]
        if ok:
            return True
        ridge = scale * (1e-12 if attempt == 0 else ridge / scale * 1e4)
    return False


@njit(cache=True, error_model="numpy")
def _solve(L, b, x, n):
    """x = (LLᵀ)⁻¹ b."""
    for i in range(n):
        t = b[i]
        for k in range(i):
            t -= L[i, k] * x[k]
        x[i] = t / L[i, i]
    for i in range(n - 1, -1, -1):
        t = x[i]
        for k in range(i + 1, n):
            t -= L[k, i] * x[k]
        x[i] = t / L[i, i]


@njit(cache=True, error_model="numpy")
def _max_step(x, dx, m):
    a = 1.0
    for i in range(m):
        if dx[i] < 0.0:
            a = min(a, -x[i] / dx[i])
    return a


@njit(cache=True, error_model="numpy")
def _direction(G, H_L, r_d, r_in, w, s, r_c, dz, ds, dlam, rhs, Gdz, m, n):
    for j in range(n):
        acc = -r_d[j]
        for i in range(m):
            acc -= G[i, j] * (w[i] * r_in[i] - r_c[i] / s[i])
        rhs[j] = acc
    _solve(H_L, rhs, dz, n)
    for i in range(m):
        acc = 0.0
        for j in range(n):
            acc += G[i, j] * dz[j]
        Gdz[i] = acc
        dlam[i] = w[i] * (r_in[i] + acc) - r_c[i] / s[i]
        ds[i] = -r_in[i] - acc


@njit(cache=True, error_model="numpy")
def interior_point_batch(Q, q, G, h, tol, max_iter, z_out, s_out, lam_out, iters_out, conv_out):
    """Mehrotra predictor–corrector per instance (see bilevel.qp.interior_point.interior_point)."""
    B = G.shape[0]
    m = G.shape[1]
    n = G.shape[2]
    H = np.empty((n, n))
    L = np.zeros((n, n))
    z = np.empty(n)
    r_d = np.empty(n)
    rhs = np.empty(n)
    dz = np.empty(n)
    s = np.empty(m)
    lam = np.empty(m)
    r_in = np.empty(m)
    w = np.empty(m)
    r_c = np.empty(m)
    ds = np.empty(m)
    dlam = np.empty(m)
    Gdz = np.empty(m)
    z_best = np.empty(n)
    s_best = np.empty(m)
    lam_best = np.empty(m)
    for b in range(B):
        Qb, qb, Gb, hb = Q[b], q[b], G[b], h[b]
        scale_d = 1.0
        scale_p = 1.0
        for j in range(n):
            scale_d = max(scale_d, 1.0 + abs(qb[j]))
        for i in range(m):
            scale_p = max(scale_p, 1.0 + abs(hb[i]))
        # Start: minimiser of the objective plus ½‖Gz − h‖², slacks pushed inside.
        for a in range(n):
            for c in range(n):
                acc = Qb[a, c]
                for i in range(m):
                    acc += Gb[i, a] * Gb[i, c]
                H[a, c] = acc
            acc = -qb[a]
            for i in range(m):
                acc += Gb[i, a] * hb[i]
            rhs[a] = acc
        if not _cholesky(H, L, n):  # not even with a ridge (NaN/inf data): give up
            z_out[b, :] = 0.0
            s_out[b, :] = 1.0
            lam_out[b, :] = 1.0
            iters_out[b] = 0
            conv_out[b] = False
            continue
        _solve(L, rhs, z, n)
        for i in range(m):
            acc = hb[i]
            for j in range(n):
                acc -= Gb[i, j] * z[j]
            s[i] = max(acc, 1.0)
            lam[i] = 1.0
        converged = False
        it = 0
        best = math.inf  # the best iterate is returned if none converges (see torch)
        for step in range(max_iter + 1):
            finite = True
            res_d = 0.0
            for a in range(n):
                acc = qb[a]
                for c in range(n):
                    acc += Qb[a, c] * z[c]
                for i in range(m):
                    acc += Gb[i, a] * lam[i]
                r_d[a] = acc
                res_d = max(res_d, abs(acc))
                if not math.isfinite(z[a]):
                    finite = False
            res_p = 0.0
            comp = 0.0
            mu = 0.0
            for i in range(m):
                acc = s[i] - hb[i]
                for j in range(n):
                    acc += Gb[i, j] * z[j]
                r_in[i] = acc
                res_p = max(res_p, abs(acc))
                comp = max(comp, s[i] * lam[i])
                mu += s[i] * lam[i]
            mu /= m
            if (finite and res_d <= tol * scale_d and res_p <= tol * scale_p
                    and comp <= tol * max(scale_d, scale_p)):
                converged = True
                break
            merit = max(res_d / scale_d, res_p / scale_p, comp / max(scale_d, scale_p))
            if finite and merit < best:
                best = merit
                z_best[:] = z
                s_best[:] = s
                lam_best[:] = lam
            if step == max_iter:
                break
            it += 1
            for i in range(m):
                w[i] = lam[i] / s[i]
            for a in range(n):
                for c in range(a + 1):
                    acc = Qb[a, c]
                    for i in range(m):
                        acc += Gb[i, a] * w[i] * Gb[i, c]
                    H[a, c] = acc
                    H[c, a] = acc
            if not _cholesky(H, L, n):  # the iterate blew up (e.g. Q not convex)
                break
            for i in range(m):
                r_c[i] = s[i] * lam[i]
            _direction(Gb, L, r_d, r_in, w, s, r_c, dz, ds, dlam, rhs, Gdz, m, n)
            a_aff = min(_max_step(s, ds, m), _max_step(lam, dlam, m))
            mu_aff = 0.0
            for i in range(m):
                mu_aff += (s[i] + a_aff * ds[i]) * (lam[i] + a_aff * dlam[i])
            mu_aff /= m
            sigma = min(max(mu_aff / max(mu, 1e-300), 0.0), 1.0) ** 3
            for i in range(m):
                r_c[i] = s[i] * lam[i] + ds[i] * dlam[i] - sigma * mu
            _direction(Gb, L, r_d, r_in, w, s, r_c, dz, ds, dlam, rhs, Gdz, m, n)
            alpha = 0.99 * min(_max_step(s, ds, m), _max_step(lam, dlam, m))
            ok = True
            for j in range(n):
                if not math.isfinite(dz[j]):
                    ok = False
            for i in range(m):
                if not (math.isfinite(ds[i]) and math.isfinite(dlam[i])):
                    ok = False
            if not ok:
                break
            for j in range(n):
                z[j] += alpha * dz[j]
            for i in range(m):
                s[i] = max(s[i] + alpha * ds[i], 1e-300)
                lam[i] = max(lam[i] + alpha * dlam[i], 1e-300)
        if not converged and best < math.inf:
            z[:] = z_best
            s[:] = s_best
            lam[:] = lam_best
        z_out[b, :] = z
        s_out[b, :] = s
        lam_out[b, :] = lam
        iters_out[b] = it
        conv_out[b] = converged
