"""Compiled scaling and KKT certificate for batches without equality rows (numba): the
kernels behind :class:`bilevel.qp.scaling.Scaling` and :func:`bilevel.qp.certify.certify`
on CPU float64 batches. Self-contained (they call nothing of the active-set solver), hence
their own module; same compilation flags as :mod:`bilevel.qp.active_set`.
"""

from __future__ import annotations

import math

import numpy as np

from bilevel._numba import njit

FAST = {"nsz", "arcp", "contract", "reassoc"}  # as bilevel.qp.active_set.FAST


@njit(cache=True, fastmath=FAST, error_model="numpy")
def _log2_near(x):
    """The exponent k of the power of two nearest to x > 0 (round(log2 x), as
    bilevel.qp.scaling._pow2; x = m·2^e with m in [0.5, 1), and log2 m ≥ −½ iff m ≥ √½)."""
    m, e = math.frexp(x)
    return e if m >= 0.7071067811865476 else e - 1


@njit(cache=True, fastmath=FAST, error_model="numpy")
def scaling_batch(Q, q, G, h, c_out, s_out, sigma_out):
    """The factors of :class:`bilevel.qp.scaling.Scaling` for problems without equality rows,
    in one pass (the torch version is ≈ 25 small ops, most of the path's overhead for
    small batches). Returns whether every factor is within 2^±4 of 1."""
    B = G.shape[0]
    m = G.shape[1]
    n = G.shape[2]
    near = True
    for b in range(B):
        Qb = Q[0] if Q.shape[0] == 1 else Q[b]
        qmax = 0.0
        Qmax = 0.0
        for i in range(n):
            qmax = max(qmax, abs(q[b, i]))
            for e in range(n):
                Qmax = max(Qmax, abs(Qb[i, e]))
        kc = -_log2_near(Qmax) if Qmax > 0.0 else (-_log2_near(qmax) if qmax > 0.0 else 0)
        c = math.ldexp(1.0, kc)
        sig_q = c * qmax
        sig_h = 0.0
        for j in range(m):
            gmax = 0.0
            for i in range(n):
                gmax = max(gmax, abs(G[b, j, i]))
            if gmax > 0.0:
                k = -_log2_near(gmax)
                s_out[b, j] = math.ldexp(1.0, k)
                sig_h = max(sig_h, abs(s_out[b, j] * h[b, j]))
                if abs(k) > 4:
                    near = False
            else:
                s_out[b, j] = -1.0  # a zero row: below, once σ is known
        if sig_q > 0.0 and sig_h > 0.0:
            sig = min(sig_q, sig_h)
        else:
            sig = max(sig_q, sig_h)
        ks = _log2_near(sig) if sig > 0.0 else 0
        sigma = math.ldexp(1.0, ks)
        for j in range(m):
            if s_out[b, j] < 0.0:
                k = _log2_near(sigma / abs(h[b, j])) if h[b, j] != 0.0 else 0
                s_out[b, j] = math.ldexp(1.0, k)
                if abs(k) > 4:
                    near = False
        if abs(kc) > 4 or abs(ks) > 4:
            near = False
        c_out[b] = c
        sigma_out[b] = sigma
    return near


@njit(cache=True, fastmath=FAST, error_model="numpy")
def _max_nan(a, b):
    """max(a, b) that keeps a NaN from either side (the builtin drops a NaN ``b``)."""
    if a != a or b != b:
        return math.nan
    return max(a, b)


@njit(cache=True, fastmath=FAST, error_model="numpy")
def _row_norm(g, gmax, n):
    """‖g‖₂ of a row whose largest |entry| is gmax, without overflow (as
    bilevel.qp.certify._row_norm); 0 for a zero row."""
    if not gmax > 0.0 or gmax == math.inf:
        return gmax
    acc = 0.0
    for i in range(n):
        x = g[i] / gmax
        acc += x * x
    return gmax * math.sqrt(acc)


@njit(cache=True, fastmath=FAST, error_model="numpy")
def certify_batch(Q, q, G, h, z, lam, violated, tol, zs, ok_out, res_out):
    """:func:`bilevel.qp.certify.certify` for problems without equality rows, compiled (the
    torch version's passes over G cost more than the rest of the interior-point path's
    bookkeeping), plus the residuals QPInfo reports (:func:`bilevel.qp.certify.residuals`):
    ``res_out[b, :2] = (max_j (g_j·z − h_j)₊ / ‖g_j‖₂ over every row, ‖Qz + q + Gᵀλ‖∞)``,
    NaN where a term is NaN, and ``res_out[b, 2]``, the worst violation of a row not
    carried as violated relative to its own terms, ``(g_j·z − h_j)₊ / (Σ|g_ji z_i| + |h_j|)``
    (what :func:`bilevel.qp.ip_path._refine_feasibility` tests). Q may be shared (1, n, n).
    """
    B = G.shape[0]
    m = G.shape[1]
    n = G.shape[2]
    r = np.empty(n)
    for b in range(B):
        Qb = Q[0] if Q.shape[0] == 1 else Q[b]
        qb, Gb, hb, zb, lb = q[b], G[b], h[b], z[b], lam[b]
        ok = True
        dscale = 0.0
        Qmax = 0.0
        for i in range(n):
            if not math.isfinite(zb[i]):
                ok = False
            acc = qb[i]
            mag = 0.0
            for e in range(n):
                acc += Qb[i, e] * zb[e]
                mag += abs(Qb[i, e] * zb[e])
                Qmax = max(Qmax, abs(Qb[i, e]))
            r[i] = acc
            dscale = max(dscale, mag, abs(qb[i]))
        dscale = max(dscale, Qmax * zs[b])
        for i in range(n):
            dual = 0.0
            for j in range(m):
                r[i] += Gb[j, i] * lb[j]
                dual += abs(Gb[j, i] * lb[j])
            dscale = max(dscale, dual)
        res_d = 0.0
        for i in range(n):
            res_d = _max_nan(res_d, abs(r[i]))
        if not res_d <= tol * dscale:
            ok = False
        res_p = 0.0
        strict = 0.0
        for j in range(m):
            gap = -hb[j]
            absdot = 0.0
            gmax = 0.0
            for i in range(n):
                gap += Gb[j, i] * zb[i]
                absdot += abs(Gb[j, i] * zb[i])
                gmax = max(gmax, abs(Gb[j, i]))
            if not gap <= 0.0:  # violated (a zero row: inf), or NaN
                res_p = _max_nan(res_p, gap / _row_norm(Gb[j], gmax, n))
            if violated[b, j]:
                continue
            if gap > 0.0:
                strict = max(strict, gap / (absdot + abs(hb[j])))
            row = tol * (absdot + abs(hb[j]) + gmax * zs[b])
            if not gap <= row:
                ok = False
            if not lb[j] >= 0.0:
                ok = False
            if lb[j] * gmax > tol * dscale and -gap > row:
                ok = False  # a multiplier that matters on a loose row
        ok_out[b] = ok
        res_out[b, 0] = res_p
        res_out[b, 1] = res_d
        res_out[b, 2] = strict
