"""The controller's compiled decision kernels: observation and lower-level rows
(:func:`prepare_batch`), the actor's MLP, and the QP projection (:func:`project_batch`), or
all three in one call (:func:`decide_batch`). See :mod:`blct.controller.controller` for what
a decision is; here only the arithmetic, in the training path's float32 roundings.

The kernels call the simulator's and the solver's kernels and read constants of other
modules, which numba's on-disk cache does not notice changing (its documented limitation):
:func:`_drop_stale_cache`, run at the end of this module (before anything is compiled or
loaded), removes this module's cached code (``blct/controller/__pycache__/kernels.*``)
whenever one of those files changed since it was compiled. The files are found, not listed
(:func:`blct.model.kernel_cache.kernel_sources`), so moving a kernel or a constant to
another module keeps the cache correct.
"""

from __future__ import annotations

import math

import numpy as np

from bilevel._numba import njit
from bilevel.qp import active_set
from blct.lower.robust_kernels import rate_rows_env, robust_rows_env
from blct.lower.rows import FAR, H_CAP
from blct.model.box_kernels import FAST
from blct.model.kernel_cache import drop_stale_cache
from blct.sim.base import STATE_LIMIT
from blct.sim.world_kernels import _observe_context_range

# Layout of the float parameter vector ``fp`` of the kernels (offsets).
_F_HALF_LINK, _F_HALF_PAYLOAD, _F_HALF_ROBOT, _F_ACTION_SCALE = 0, 1, 3, 5
_F_RAY_RANGE, _F_LIMITS, _F_ALPHA, _F_D_SAFE, _F_DT = 10, 11, 15, 16, 17
_F_GAINS, _F_MARGIN_RHS, _F_LINK, _F_CLIP, _F_Q = 18, 21, 22, 23, 24  # Q: 25 entries
_F_FEAS_TOL, _F_CERT_TOL, _F_W = 49, 50, 51  # W: 30 entries (6 × 5)
_F_POLICY_SCALE = 81  # the policy's action_scale buffer (float32 values): 5 entries
_F_RATE = 86  # the command-rate rows' steps δ (v_x, v_y, ω): 3 entries
_F_STOP = 89  # the stopping cap's deceleration (blct.lower.robust.stopping_deceleration)
_F_SIZE = 90
# ... and of the integer vector ``ip``.
_I_K, _I_PREDICT, _I_NORM, _I_QP, _I_LAYERS, _I_MAX_STEPS, _I_RATE = 0, 1, 2, 3, 4, 5, 6
_I_SIZES = 7


@njit(cache=True)
def _f32(x):
    return np.float64(np.float32(x))


@njit(cache=True)
def _valid(x):
    """``x`` finite and within ±STATE_LIMIT, the simulator's valid states (no fastmath: the
    NaN test must stay)."""
    return math.isfinite(x) and abs(x) <= STATE_LIMIT


@njit(cache=True, fastmath=FAST)
def _prepare(state, last_cmd, velocity, index, frames, corners, wall_mask, goal, fields,
             origins, resolution, rays, ray_box, fp, ip, norm, obs, G, h):
    """Observation (normalised, float32-rounded), and the lower level's rows (robust
    adjustment and command-rate rows applied) of every team, into ``obs (B, D)``,
    ``G (B, m, 5)``, ``h (B, m)`` (float32, as the simulator writes them)."""
    B = state.shape[0]
    rows = np.arange(B)
    for b in range(B):  # inputs within the simulator's ±STATE_LIMIT only (else False)
        ok = True
        for i in range(5):
            ok = ok and _valid(state[b, i]) and _valid(last_cmd[b, i])
        for k in range(2):
            for i in range(3):
                ok = ok and _valid(velocity[b, k, i])
        if not ok:
            return False
    # the simulator's float32 state, command and lag state (inputs are rounded as it does)
    state = state.astype(np.float32).astype(np.float64)
    last_cmd = last_cmd.astype(np.float32).astype(np.float64)
    velocity = velocity.astype(np.float32).astype(np.float64)
    want_ctx = ip[_I_QP] != 0
    Gk = G if want_ctx else G[:0]
    hk = h if want_ctx else h[:0]
    _observe_context_range(
        0, B, rows, state, last_cmd, index, frames, corners, wall_mask, goal, fields,
        origins, resolution, fp[_F_HALF_LINK], fp[_F_HALF_PAYLOAD:_F_HALF_PAYLOAD + 2],
        fp[_F_HALF_ROBOT:_F_HALF_ROBOT + 2], fp[_F_ACTION_SCALE:_F_ACTION_SCALE + 5],
        ray_box, rays[0], rays[1], fp[_F_RAY_RANGE], fp[_F_LIMITS:_F_LIMITS + 4], ip[_I_K],
        fp[_F_ALPHA], fp[_F_D_SAFE], fp[_F_DT], H_CAP, FAR, obs, Gk, hk)
    predict = ip[_I_PREDICT] != 0
    margin_rhs = fp[_F_MARGIN_RHS]
    stop_a = fp[_F_STOP]
    if want_ctx and (predict or margin_rhs > 0.0 or stop_a > 0.0):
        for b in range(B):
            robust_rows_env(state[b], velocity[b], G[b], h[b], fp[_F_LINK], fp[_F_GAINS],
                            fp[_F_GAINS + 1], fp[_F_GAINS + 2], predict, margin_rhs,
                            stop_a, fp[_F_DT] / fp[_F_ALPHA], 0.5 * stop_a * fp[_F_DT])
    if want_ctx and ip[_I_RATE] != 0:  # command-rate rows (blct.lower.robust_kernels)
        for b in range(B):
            rate_rows_env(G[b], h[b], velocity[b], fp[_F_LINK], fp[_F_RATE],
                          fp[_F_RATE + 1], fp[_F_RATE + 2])
    if ip[_I_NORM] != 0:  # PPO.normalize_obs: float64 arithmetic, float32 result, clipped
        clip = fp[_F_CLIP]
        D = obs.shape[1]
        for b in range(B):
            for i in range(D):
                x = np.float32((np.float64(obs[b, i]) - norm[0, i]) / norm[1, i])
                obs[b, i] = min(max(x, -clip), clip)
    return True


@njit(cache=True, fastmath=True)
def _layer(W, bias, a, acc, n_in, n_out):
    """``acc[:n_out] = bias + Wᵀ a[:n_in]`` for the transposed matrix ``W (in, out)``."""
    for o in range(n_out):
        acc[o] = bias[o]
    for i in range(n_in):
        x = a[i]
        row = W[i]
        for o in range(n_out):
            acc[o] += row[o] * x


@njit(cache=True, fastmath=True)
def _mlp(obs, weights, biases, ip, fp, y):
    """The actor's mean ``y = actor(obs) · action_scale`` (tanh MLP, float64 arithmetic on
    the float32 weights). ``weights (L, in, out)`` float32: each layer's matrix transposed (zero
    padded to the widest layer), so the inner loop runs over outputs — independent lanes,
    vectorised without reassociating a sum; ``biases (L, out)``. ``fastmath`` and the
    tanh formula only change roundings at 1e-16, far below the float32 inputs'."""
    n_layers = ip[_I_LAYERS]
    width = weights.shape[2]
    a = np.zeros(max(width, weights.shape[1]))
    acc = np.empty(width)
    for b in range(obs.shape[0]):
        n_in = ip[_I_SIZES]
        for i in range(n_in):
            a[i] = obs[b, i]
        for layer in range(n_layers):
            n_out = ip[_I_SIZES + layer + 1]
            _layer(weights[layer], biases[layer], a, acc, n_in, n_out)
            if layer < n_layers - 1:  # tanh = expm1(2x) / (expm1(2x) + 2): 2.5x libm's
                for o in range(n_out):  # tanh here, within 4e-16 of it (x ≤ 20: no overflow)
                    e = math.expm1(2.0 * min(acc[o], 20.0))
                    a[o] = e / (e + 2.0)
            else:
                for o in range(n_out):
                    a[o] = acc[o]
            n_in = n_out
        for i in range(5):
            y[b, i] = _f32(_f32(a[i]) * fp[_F_POLICY_SCALE + i])


@njit(cache=True, fastmath=FAST)
def _project(y, G, h, fp, ip, z, status):
    """The lower-level QP ``min ‖W(z − y)‖²`` s.t. ``G z ≤ h`` of every team, solved by the
    compiled dual active-set kernel; ``status`` 0 where certified (``z`` its solution),
    1 elsewhere (``z`` = 0, stop). Without a lower level ``z = y``."""
    B = y.shape[0]
    if ip[_I_QP] == 0:
        for b in range(B):
            for i in range(5):
                z[b, i] = y[b, i]
            status[b] = 0
        return
    m, n = G.shape[1], 5
    Q = np.empty((1, n, n))
    for a in range(n):
        for c in range(n):
            Q[0, a, c] = fp[_F_Q + a * n + c]
    q = np.empty((B, n))
    G64 = np.empty((B, m, n))
    h64 = np.empty((B, m))
    r = np.empty(6)
    for b in range(B):
        # QP.least_squares(W, y Wᵀ, G, h) in float32: r = W y, q = −Wᵀ r
        for k in range(6):
            acc = 0.0
            for c in range(n):
                acc += fp[_F_W + k * n + c] * y[b, c]
            r[k] = _f32(acc)
        for c in range(n):
            acc = 0.0
            for k in range(6):
                acc += fp[_F_W + k * n + c] * r[k]
            q[b, c] = -_f32(acc)
        for j in range(m):
            h64[b, j] = h[b, j]
            for c in range(n):
                G64[b, j, c] = G[b, j, c]
    lam = np.empty((B, m))
    act = np.empty((B, m), dtype=np.bool_)
    steps = np.empty(B, dtype=np.int64)
    code = np.empty(B, dtype=np.int64)
    res = np.empty((B, 2))
    Lf, WAf, Rf = np.empty((B, n, n)), np.empty((B, n, n)), np.empty((B, n, n))
    kf, order = np.empty(B, dtype=np.int64), np.empty((B, n), dtype=np.int64)
    zq = np.empty((B, n))
    active_set._solve_range(0, B, Q, q, G64, h64, fp[_F_FEAS_TOL], fp[_F_CERT_TOL],
                            ip[_I_MAX_STEPS], zq, lam, act, steps, code, res, Lf, WAf, Rf,
                            kf, order)
    for b in range(B):
        ok = code[b] == active_set.CERTIFIED
        for i in range(n):
            ok = ok and math.isfinite(zq[b, i])
        status[b] = 0 if ok else 1
        for i in range(n):
            z[b, i] = zq[b, i] if ok else 0.0


@njit(cache=True, fastmath=FAST)
def decide_batch(state, last_cmd, velocity, index, frames, corners, wall_mask, goal, fields,
                 origins, resolution, rays, ray_box, fp, ip, norm, weights, biases, obs, G, h,
                 y, z, status):
    """One decision for every team in one compiled call: :func:`_prepare`, :func:`_mlp`,
    :func:`_project`. False (nothing computed) if an input is not finite or beyond
    ±STATE_LIMIT."""
    if not _prepare(state, last_cmd, velocity, index, frames, corners, wall_mask, goal,
                    fields, origins, resolution, rays, ray_box, fp, ip, norm, obs, G, h):
        return False
    _mlp(obs, weights, biases, ip, fp, y)
    _project(y, G, h, fp, ip, z, status)
    return True


@njit(cache=True, fastmath=FAST)
def prepare_batch(state, last_cmd, velocity, index, frames, corners, wall_mask, goal, fields,
                  origins, resolution, rays, ray_box, fp, ip, norm, obs, G, h):
    """:func:`_prepare` alone (for an actor run outside: ONNX Runtime, torch)."""
    return _prepare(state, last_cmd, velocity, index, frames, corners, wall_mask, goal, fields,
             origins, resolution, rays, ray_box, fp, ip, norm, obs, G, h)


@njit(cache=True, fastmath=FAST)
def project_batch(y, G, h, fp, ip, z, status):
    """:func:`_project` of float32-rounded desired commands ``y``."""
    for b in range(y.shape[0]):
        for i in range(5):
            y[b, i] = _f32(y[b, i])
    _project(y, G, h, fp, ip, z, status)


def _drop_stale_cache() -> None:
    """Delete this module's numba cache files when a file its compiled code depends on
    changed (:func:`blct.model.kernel_cache.drop_stale_cache`). numba reads its cache
    lazily (at a kernel's first call), so this runs after the kernels are defined."""
    drop_stale_cache(__file__, globals())


_drop_stale_cache()
