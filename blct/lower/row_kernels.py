"""Compiled CPU kernels (numba) for the lower level's context rows.

Why: every step the simulator builds the lower level's collision-barrier rows (the
vertex-box distances of each body and the walls near it, the closest pairs' witnesses)
and its velocity rows; batched in torch that is memory-bound work on ``(N, 3, W, 8)``
intermediates. Here each environment runs the *same formulas* as
:func:`blct.lower.qp.collision_rows` / :func:`blct.lower.qp.velocity_rows` in scalar
float64 code, on the box frames and corners of :mod:`blct.model.box_kernels`. The torch
builders stay the reference (``tests/test_sim_kernels.py``). Ties (equal distances) are
broken towards the lower index, like a stable sort.

``_barrier_rows_env`` and ``_velocity_rows_env`` are the per-environment helpers
:mod:`blct.sim.step_kernels` and the onboard controller call into (numba inlines them).
"""

from __future__ import annotations

import math

import numpy as np

from bilevel._numba import njit
from blct.model.box_kernels import FAST, _corners, _frames, _point_box, _sat_depth
from blct.model.kernel_cache import drop_stale_cache

__all__ = [
    "DUPLICATE_TOL", "OPPOSED", "SPARE_ROWS", "SQUEEZE_SLACK", "WITNESS_SPEED",
    "collision_rows_batch", "velocity_rows_batch",
]

DUPLICATE_TOL = 1e-6  # barrier rows equal to this (relative) are one witness
OPPOSED = 0.5  # witnesses with normals n·n' < −OPPOSED push the team in opposed directions
SQUEEZE_SLACK = 2e-4  # m of slack left between a squeeze's two targets (an interior)
SPARE_ROWS = 6  # candidates kept beyond the rows, for rows that repeat earlier ones
WITNESS_SPEED = 2.5  # m/s: pairs whose barrier allows a faster approach get no row


@njit(cache=True, fastmath=FAST)
def _pair_key(px, py, f):
    """``d·|d|`` of the signed point-box distance d: the same order, without the root."""
    dx, dy = px - f[0], py - f[1]
    qx, qy = abs(f[2] * dx + f[3] * dy), abs(-f[3] * dx + f[2] * dy)
    rx, ry = max(qx - f[4], 0.0), max(qy - f[5], 0.0)
    if rx > 0.0 or ry > 0.0:
        return rx * rx + ry * ry
    depth = min(f[4] - qx, f[5] - qy)
    return -depth * depth


@njit(cache=True, fastmath=FAST)
def _barrier_rows_env(bf, bc, wf, wcn, wmask, K, c, s, half_link, alpha, d_safe, dt,
                      h_cap, far, G, h, dist, d_bw, exact, known, chosen, cd):
    """Collision-barrier rows of one environment into ``G (R, 5)``, ``h``, ``dist`` (R =
    3·3K, pre-filled with 0, ``h_cap``, ``far``), from body frames/corners ``bf``/``bc``,
    wall frames/corners ``wf``/``wcn`` and the payload heading's ``(c, s)``: the team's
    R closest vertex-box pairs over all bodies and walls, each row once
    (:func:`blct.lower.qp.collision_rows`). ``cd`` is scratch; ``d_bw``, ``exact``,
    ``known``, ``chosen`` are unused (the callers' signature).
    """
    W = wf.shape[0]
    R = dist.shape[0]
    if R == 0 or W == 0:
        return
    # The L = R + SPARE_ROWS closest pairs within reach (keys d·|d|, codes
    # (body·W + wall)·8 + pair), ascending by (key, code) like the reference's stable
    # sort; the spares stand in for rows that repeat an earlier one. A pair of boxes is
    # skipped when its SAT gap, which bounds each of its vertex-box distances from below
    # (separated: at most their distance; penetrating: minus the depth, the minimum
    # translation, which takes any vertex out), exceeds the reach or the L-th key.
    L = R + SPARE_ROWS
    buf = cd.ravel() if cd.size >= 2 * L else np.empty(2 * L)
    key, code = buf[:L], buf[L:2 * L]
    reach = d_safe + WITNESS_SPEED * dt / alpha  # further pairs never bind (check_reach)
    n = 0
    for k in range(3):
        for w in range(W):
            if not wmask[w]:
                continue
            gap = -_sat_depth(bf[k], wf[w])
            if gap >= reach or (n == L and gap > 0.0 and gap * gap > key[L - 1]):
                continue
            kw = k * W + w
            for i in range(8):
                if i < 4:
                    x = _pair_key(bc[k, i, 0], bc[k, i, 1], wf[w])
                else:
                    x = _pair_key(wcn[w, i - 4, 0], wcn[w, i - 4, 1], bf[k])
                if x >= reach * reach or (n == L and not x < key[L - 1]):
                    continue  # (visited in code order: a tie keeps the lower code)
                j = n if n < L else L - 1
                while j > 0 and key[j - 1] > x:
                    key[j], code[j] = key[j - 1], code[j - 1]
                    j -= 1
                key[j], code[j] = x, kw * 8 + i
                if n < L:
                    n += 1
    # Rows in that order, skipping any that repeats one already written.
    j = 0
    for t in range(n):
        if j == R:
            break
        cx = int(code[t])
        bk, bw, bi = cx // (8 * W), (cx // 8) % W, cx % 8
        body, wall = bf[bk], wf[bw]
        if bi < 4:  # a body corner against the wall
            px, py = bc[bk, bi, 0], bc[bk, bi, 1]
            d, _, _, nx, ny = _point_box(px, py, wall)
        else:  # a wall corner against the body, at its closest point on the body
            d, px, py, nx, ny = _point_box(wcn[bw, bi - 4, 0], wcn[bw, bi - 4, 1], body)
            nx, ny = -nx, -ny
        _write_row(G, h, dist, j, bk, d, px, py, nx, ny,
                   body, c, s, half_link, alpha, d_safe, dt, h_cap)
        if _repeats(G, dist, j, 0):
            for i in range(5):
                G[j, i] = 0.0
            h[j] = h_cap
        else:
            j += 1
    for r in range(j, R):
        dist[r] = far
    _squeeze_targets(G, h, dist, alpha, d_safe, dt, h_cap, far)


@njit(cache=True, fastmath=FAST)
def _squeeze_targets(G, h, dist, alpha, d_safe, dt, h_cap, far):
    """Clearance targets of witnesses squeezed by an opposed one (translation normals
    more than 120° apart, clearances summing to less than 2·d_safe) and their rows'
    ``h`` (:func:`blct.lower.qp.squeeze_targets`)."""
    R = dist.shape[0]
    for i in range(R):
        if not dist[i] < 2.0 * d_safe:  # (a squeeze needs d + d' < 2·d_safe)
            continue
        m = math.inf
        for j in range(R):
            if j != i and dist[j] < 2.0 * d_safe:
                if G[i, 0] * G[j, 0] + G[i, 1] * G[j, 1] < -OPPOSED:
                    m = min(m, dist[j])
        di = dist[i]
        deficit = 2.0 * d_safe - di - m
        if deficit > 0.0:
            if di <= m:
                target = min(d_safe, di + (m - di) / (2.0 * alpha))
            else:
                target = di + m - min(d_safe, m + (di - m) / (2.0 * alpha))
            target -= 0.5 * min(SQUEEZE_SLACK, deficit)
            h[i] = min(alpha * (di - target) / dt, h_cap)


@njit(cache=True, fastmath=FAST)
def _repeats(G, dist, row, first):
    """Whether row ``row`` equals (to ``DUPLICATE_TOL``) one of rows ``first..row−1``: a wall
    corner shared by two walls, a body corner whose closest point is that corner on both,
    or a corner-corner pair found from both sides. Rows come in ascending distance, so
    only the last few, as close as it, can be equal."""
    d = dist[row]
    for r in range(row - 1, first - 1, -1):
        if d - dist[r] > DUPLICATE_TOL * (1.0 + abs(dist[r])):
            return False
        same = abs(d - dist[r]) <= DUPLICATE_TOL * (1.0 + abs(dist[r]))
        for i in range(5):
            same = same and abs(G[row, i] - G[r, i]) <= DUPLICATE_TOL * (1.0 + abs(G[r, i]))
        if same:
            return True
    return False


@njit(cache=True, fastmath=FAST)
def collision_rows_batch(bodies, theta, walls, mask, K, half_link, alpha, d_safe, dt, h_cap,
                         far, G, h, dist):
    """:func:`blct.lower.qp.collision_rows` per environment.

    ``bodies`` (B, 3, 5) payload then robots; outputs G (B, 3·K·3, 5), h and dist
    (B, 3·K·3), pre-filled by the caller with 0, ``h_cap`` and ``far``.
    """
    B, W = bodies.shape[0], walls.shape[1]
    d_bw, exact, known = np.empty(W), np.empty(W, np.bool_), np.empty(W, np.bool_)
    chosen, cd = np.empty(K, dtype=np.int64), np.empty((W, 8))
    bf, wf = np.empty((3, 6)), np.empty((W, 6))
    bc, wcn = np.empty((3, 4, 2)), np.empty((W, 4, 2))  # corners, once per box
    for b in range(B):
        _frames(bodies[b], None, bf)
        _frames(walls[b], mask[b], wf)
        for k in range(3):
            _corners(bf[k], bc[k])
        for w in range(W):
            if mask[b, w]:
                _corners(wf[w], wcn[w])
        _barrier_rows_env(bf, bc, wf, wcn, mask[b], K, math.cos(theta[b]),
                          math.sin(theta[b]), half_link, alpha, d_safe, dt, h_cap, far,
                          G[b], h[b], dist[b], d_bw, exact, known, chosen, cd)


@njit(cache=True, fastmath=FAST)
def _write_row(G, h, dist, row, k, d, px, py, nx, ny, body, c, s, half_link, alpha,
               d_safe, dt, h_cap):
    """One barrier row ``−coeff·z ≤ min(rate(d − d_safe)/Δt, h_cap)`` in the payload frame
    (:func:`blct.lower.qp.barrier_rhs`)."""
    npx, npy = c * nx + s * ny, -s * nx + c * ny
    wx, wy = px - body[0], py - body[1]
    rx, ry = c * wx + s * wy, -s * wx + c * wy
    spin = -npx * ry + npy * rx
    G[row, 0] = -npx
    G[row, 1] = -npy
    if k == 0:
        G[row, 2] = -spin
    else:
        sign = 1.0 if k == 1 else -1.0
        G[row, 2] = -npy * sign * half_link
        G[row, 2 + k] = -spin
    gap = d - d_safe
    h[row] = min(alpha * gap / dt, h_cap)
    dist[row] = d


@njit(cache=True, fastmath=FAST)
def _velocity_rows_env(st, half_link, vx_max, vy_max, omega_max, omega_p_max, G, h):
    """:func:`blct.lower.qp.velocity_rows` of one state ``st (5,)`` into its rows
    0..N_VELOCITY_ROWS−1 (:mod:`blct.lower.rows`): robot k's four box rows at 4k, the yaw
    and turn rates' after them.

    Robot k's own-frame forward/lateral velocity is ``e(ψ_k − θ)·D_k z`` /
    ``e⊥(ψ_k − θ)·D_k z`` with ``D_k z = (v_x, v_y + s_k (L/2) ω_p)``.
    """
    th = st[2]
    for k in range(2):
        sign = 1.0 if k == 0 else -1.0
        rel = st[3 + k] - th
        c, s = math.cos(rel), math.sin(rel)
        row = 4 * k
        for j, (ex, ey, lim) in enumerate(((c, s, vx_max), (-s, c, vy_max))):
            for flip in range(2):
                sg = 1.0 if flip == 0 else -1.0
                r = row + 2 * j + flip
                G[r, 0] = sg * ex
                G[r, 1] = sg * ey
                G[r, 2] = sg * ey * sign * half_link
                G[r, 3] = 0.0
                G[r, 4] = 0.0
                h[r] = lim
    for j in range(3):
        col = 3 + j if j < 2 else 2
        for flip in range(2):
            r = 8 + 2 * j + flip
            for i in range(5):
                G[r, i] = 0.0
            G[r, col] = 1.0 if flip == 0 else -1.0
            h[r] = omega_max if j < 2 else omega_p_max


@njit(cache=True, fastmath=FAST)
def velocity_rows_batch(state, half_link, vx_max, vy_max, omega_max, omega_p_max, G, h):
    """:func:`blct.lower.qp.velocity_rows` into rows 0..N_VELOCITY_ROWS−1 of ``G (B, m, 5)``,
    ``h``."""
    for b in range(state.shape[0]):
        _velocity_rows_env(state[b], half_link, vx_max, vy_max, omega_max, omega_p_max,
                           G[b], h[b])


# numba keys a cached kernel on its own file only, and these kernels inline code and frozen
# constants of other files: drop this module's cache when one of them changed (found, not
# listed: blct.model.kernel_cache), before any kernel's first call reads it
drop_stale_cache(__file__, globals())
