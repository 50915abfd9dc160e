"""Compiled CPU kernels (numba) of the robust lower level's adjustment
(:mod:`blct.lower.robust`): the command-rate rows.

Why here: compiled rows live once, in :mod:`blct.lower`; the onboard controller
(:mod:`blct.controller.kernels`) calls these per team, and :func:`rate_rows_batch` is
the batched entry point the tests hold against the torch reference
(:func:`blct.lower.robust.rate_bounds`). Same formulas, in float64, each result rounded
once to the output array's dtype (float32 in the controller, as the simulator's torch
path rounds), compiled without fast-math so no product is contracted.
"""

from __future__ import annotations

import numpy as np

from bilevel._numba import njit
from blct.model.kernel_cache import drop_stale_cache

__all__ = ["rate_rows_batch", "rate_rows_env"]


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
