"""Compiled CPU kernels (numba) of the robust lower level's adjustment
(:mod:`blct.lower.robust`): the barrier rows for the executed command with the tube
(:func:`robust_rows_env`) and the command-rate rows (:func:`rate_rows_env`).

Why here: compiled rows live once, in :mod:`blct.lower` (beside
:mod:`blct.lower.row_kernels`); the onboard controller (:mod:`blct.controller.kernels`)
calls these per team, and the simulator's compiled path calls :func:`rate_rows_batch`
(:func:`blct.lower.robust.adjust_context` with ``kernel``). The torch reference is
:func:`blct.lower.robust.adjust_context`. The rate rows are computed in float64, each
result rounded once to the output array's dtype, so they equal the torch path's bit for
bit; the barrier part follows the training path's float32 roundings operation by
operation (its docstring). Compiled without fast-math so no product is contracted.
"""

from __future__ import annotations

import math

import numpy as np

from bilevel._numba import njit
from blct.lower.rows import N_VELOCITY_ROWS
from blct.model.kernel_cache import drop_stale_cache

__all__ = ["rate_rows_batch", "rate_rows_env", "robust_rows_env"]


@njit(cache=True)
def _f32(x):
    return np.float64(np.float32(x))


@njit(cache=True)
def robust_rows_env(st, u, G, h, link_length, gain_x, gain_y, gain_w, predict, margin_rhs,
                    stop_a, gap_scale, stop_half):
    """:func:`blct.lower.robust.adjust_context` of one team's rows (float32 arrays, in
    place): barrier rows capped at the stopping speed (``stop_a`` > 0, the deceleration of
    :func:`blct.lower.robust.stopping_deceleration`; ``gap_scale`` = Δt/α, ``stop_half`` =
    a·Δt/2), written for the executed command ``M z + m(u)`` (``predict``) and
    tightened by the tube (``margin_rhs`` = α·margin/Δt); rows that do not bind stay.
    ``link_length`` and the nominal gains ``g`` (:func:`blct.lower.robust.nominal_gains`)
    as float64 numbers; ``st (5,)``, ``u (2, 3)`` float32-rounded values.

    In float32 arithmetic, operation by operation in the training path's order (each
    float64 result rounded to float32 is the float32 operation's result: +, −, ×, ÷ of
    float32 values are exact in float64 before the rounding), so the rows agree with it to
    the last bit except where torch's vectorised cos/sin round differently (≈ 5 % of
    values, one ulp). Compiled without fast-math (no contraction, no reciprocals)."""
    f = _f32
    L = f(link_length)
    gx, gy, gw = f(gain_x), f(gain_y), f(gain_w)
    M = np.zeros((5, 5))
    m = np.zeros(5)
    if predict:
        th = st[2]
        if abs(th) > 2 * math.pi:  # (DQCTSim._wrap, in float32)
            th = f(math.atan2(f(math.sin(th)), f(math.cos(th))))
        A = np.zeros((2, 2, 5))
        bvec = np.zeros((2, 2))
        E = np.empty((2, 2))  # columns e, e⊥
        half = f(0.5 * link_length)
        one_x, one_y = f(1.0 - gx), f(1.0 - gy)
        for k in range(2):
            psi = st[3 + k]
            if abs(psi) > 2 * math.pi:
                psi = f(math.atan2(f(math.sin(psi)), f(math.cos(psi))))
            rel = f(psi - th)
            rp = f(rel + f(math.pi / 2))
            E[0, 0], E[1, 0] = f(math.cos(rel)), f(math.sin(rel))
            E[0, 1], E[1, 1] = f(math.cos(rp)), f(math.sin(rp))
            Gam = np.empty((2, 2))  # E diag(g) Eᵀ
            for i in range(2):
                for j in range(2):
                    Gam[i, j] = f(f(f(E[i, 0] * gx) * E[j, 0]) + f(f(E[i, 1] * gy) * E[j, 1]))
            dk = f(half if k == 0 else -half)  # D_k = [[1, 0, 0, 0, 0], [0, 1, ±L/2, 0, 0]]
            for i in range(2):
                A[k, i, 0] = Gam[i, 0]
                A[k, i, 1] = Gam[i, 1]
                A[k, i, 2] = f(Gam[i, 1] * dk)
            a0, a1 = f(one_x * u[k, 0]), f(one_y * u[k, 1])
            for i in range(2):
                bvec[k, i] = f(f(E[i, 0] * a0) + f(E[i, 1] * a1))
        for c in range(5):
            M[0, c] = f(0.5 * f(A[0, 0, c] + A[1, 0, c]))
            M[1, c] = f(0.5 * f(A[0, 1, c] + A[1, 1, c]))
            M[2, c] = f(f(A[0, 1, c] - A[1, 1, c]) / L)
        m[0] = f(0.5 * f(bvec[0, 0] + bvec[1, 0]))
        m[1] = f(0.5 * f(bvec[0, 1] + bvec[1, 1]))
        m[2] = f(f(bvec[0, 1] - bvec[1, 1]) / L)
        M[3, 3] = gw
        M[4, 4] = gw
        one_w = f(1.0 - gain_w)
        m[3] = f(one_w * u[0, 2])
        m[4] = f(one_w * u[1, 2])
    margin = f(margin_rhs)
    row = np.empty(5)
    for r in range(N_VELOCITY_ROWS, G.shape[0]):
        binding = False
        for c in range(5):
            binding = binding or G[r, c] != 0.0
        if not binding:
            continue
        hr = np.float64(h[r])
        if stop_a > 0.0:  # the stopping cap, in the torch path's order of float32 steps
            speed = f(hr - margin)
            gap = f(speed * f(gap_scale))
            if gap > 0.0:
                root = f(math.sqrt(f(f(stop_half * stop_half) + f(f(2.0 * stop_a) * gap))))
                speed = min(speed, f(root - f(stop_half)))
            else:  # inside the margin: a recession of at most b·Δt
                speed = max(speed, f(-2.0 * stop_half))
            hr = f(speed + margin)
        if predict:
            acc = 0.0
            for c in range(5):
                acc = f(acc + f(np.float64(G[r, c]) * m[c]))
            hr = f(hr - acc)
            for j in range(5):
                acc = 0.0
                for c in range(5):
                    acc = f(acc + f(np.float64(G[r, c]) * M[c, j]))
                row[j] = acc
            for j in range(5):
                G[r, j] = row[j]
        if margin_rhs > 0.0:
            hr = f(hr - margin)
        h[r] = hr


@njit(cache=True)
def rate_rows_env(G, h, u, link_length, dx, dy, dw):
    """:func:`blct.lower.robust.rate_bounds` of one team, in place: the velocity rows
    ``G[:14]``, ``h[:14]`` (any float dtype) and the robots' lag states ``u (2, 3)``;
    ``h_i ← min(h_i, G_i·(μ·r) + δ_i)`` for the 12 own-frame rows, ``r`` the lag states'
    team command read through the rows' own unit vectors, ``μ`` its scale into the box."""
    f = np.float64
    r = np.empty(5)
    vy = np.empty(2)
    r[0] = 0.0
    r[1] = 0.0
    for k in range(2):
        ex, ey = f(G[4 * k, 0]), f(G[4 * k, 1])
        px, py = f(G[4 * k + 2, 0]), f(G[4 * k + 2, 1])
        ux, uy = f(u[k, 0]), f(u[k, 1])
        r[0] += ex * ux + px * uy
        vy[k] = ey * ux + py * uy
        r[1] += vy[k]
    r[0] *= 0.5
    r[1] *= 0.5
    r[2] = (vy[0] - vy[1]) / link_length
    r[3], r[4] = f(u[0, 2]), f(u[1, 2])
    mu = 1.0
    for i in range(14):
        acc = 0.0
        for c in range(5):
            acc += f(G[i, c]) * r[c]
        hi = f(h[i])
        if abs(acc) > hi:
            mu = min(mu, hi / abs(acc))
    for c in range(5):
        r[c] *= mu  # r̄, the rows' centre (blct.lower.robust.rate_reference)
    for i in range(12):
        acc = 0.0
        for c in range(5):
            acc += f(G[i, c]) * r[c]
        delta = dw if i >= 8 else (dx if i % 4 < 2 else dy)
        h[i] = min(f(h[i]), acc + delta)

@njit(cache=True)
def rate_rows_batch(G, h, u, link_length, dx, dy, dw):
    """:func:`rate_rows_env` for every team: ``G (B, m, 5)``, ``h (B, m)``, ``u (B, 2, 3)``."""
    for b in range(G.shape[0]):
        rate_rows_env(G[b], h[b], u[b], link_length, dx, dy, dw)


# numba keys a cached kernel on its own file only: drop this module's cache when a file
# its kernels read changed (blct.model.kernel_cache)
drop_stale_cache(__file__, globals())
