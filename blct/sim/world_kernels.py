"""The simulator's step, observation and context as compiled per-environment code (numba).

Each environment runs the *same formulas* as :mod:`blct.model.kinematics`,
:meth:`DQCTSim.step <blct.sim.simulator.DQCTSim.step>`, :meth:`DQCTSim.observe
<blct.sim.simulator.DQCTSim.observe>` and :func:`blct.lower.qp.constraint_rows` in scalar
float64 code, reading its instance's walls (frames and corners precomputed once per pool)
and geodesic grid by index; :class:`blct.sim.compiled_world.CompiledWorld` calls them. The
observation is written in the layout of :mod:`blct.sim.observation`, the context in that
of :mod:`blct.lower.rows` (module-level ints: numba compile-time constants).

Why one module: ``_step_range`` and ``_observe_context_range`` share the frame and lookup
helpers below and numba inlines them; the onboard controller calls
``_observe_context_range`` directly.
"""

from __future__ import annotations

import math

import numpy as np

from bilevel._numba import njit, prange
from blct.lower.row_kernels import _barrier_rows_env, _velocity_rows_env
from blct.lower.rows import N_VELOCITY_ROWS
from blct.model.box_kernels import FAST, _any_overlap_env, _box_ray_starts, _cast_rays_env, _corners
from blct.model.kernel_cache import drop_stale_cache
from blct.sim.observation import (
    DESCENT_AT,
    DIST_AT,
    GEODESIC_EPS,
    GEODESIC_FLAT,
    GOAL_AT,
    GOAL_OBS_MAX,
    GOAL_SCALE,
    HEADING_AT,
    LAST_CMD_AT,
    RAYS_AT,
    REL_COS_AT,
    REL_SIN_AT,
)

__all__ = [
    "observe_context_batch", "observe_context_parallel", "step_batch", "step_batch_parallel",
]


@njit(cache=True, fastmath=FAST)
def _geodesic(field, ox, oy, resolution, x, y):
    """Bilinear lookup of one grid, clamped to it (``scenarios.geodesic.geodesic_distance``)."""
    h, w = field.shape
    u = min(max((x - ox) / resolution, 0.0), w - 1.0)
    v = min(max((y - oy) / resolution, 0.0), h - 1.0)
    j0 = min(int(math.floor(u)), max(w - 2, 0))
    i0 = min(int(math.floor(v)), max(h - 2, 0))
    j1, i1 = min(j0 + 1, w - 1), min(i0 + 1, h - 1)
    fu, fv = u - j0, v - i0
    return (field[i0, j0] * (1.0 - fu) * (1.0 - fv) + field[i0, j1] * fu * (1.0 - fv)
            + field[i1, j0] * (1.0 - fu) * fv + field[i1, j1] * fu * fv)


@njit(cache=True, fastmath=FAST)
def _team_frames(st, half_link, half_payload, half_robot, bf):
    """Frames (cx, cy, cos, sin, hx, hy) of payload, robot 1, robot 2
    (``kinematics.team_boxes``: robots at ``x_p ± (L/2) e(θ_p)``)."""
    c, s = math.cos(st[2]), math.sin(st[2])
    for k in range(3):
        sign = 0.0 if k == 0 else (1.0 if k == 1 else -1.0)
        heading = st[2] if k == 0 else st[2 + k]
        bf[k, 0] = st[0] + sign * half_link * c
        bf[k, 1] = st[1] + sign * half_link * s
        bf[k, 2] = c if k == 0 else math.cos(heading)
        bf[k, 3] = s if k == 0 else math.sin(heading)
        half = half_payload if k == 0 else half_robot
        bf[k, 4], bf[k, 5] = half[0], half[1]


@njit(cache=True, fastmath=FAST)
def _own_frame_velocity(st, z, k, half_link):
    """Robot k's (forward, lateral) velocity in its own frame for command ``z``
    (``kinematics.robot_frame_velocities``)."""
    sign = 1.0 if k == 0 else -1.0
    vx, vy = z[0], z[1] + sign * half_link * z[2]
    rel = st[3 + k] - st[2]
    c, s = math.cos(rel), math.sin(rel)
    return c * vx + s * vy, -s * vx + c * vy


@njit(cache=True, fastmath=FAST)
def _wrap(a):
    return math.atan2(math.sin(a), math.cos(a))


@njit(cache=True, fastmath=FAST)
def _step_range(lo, hi, state, action, z_exec, saturate, index, prev_dist,
                frames, wall_mask, goal, fields, origins, resolution,
                half_link, half_payload, half_robot, limits, huge, dt, goal_tolerance, weights,
                new_state, z_out, moved, dist, success, collision, reward):
    """One step of environments ``lo..hi−1`` (:meth:`DQCTSim.step` before its bookkeeping).

    ``saturate``: scale ``action`` uniformly into the limits (``kinematics.saturate``) and
    execute it; otherwise ``action`` is the (already saturated) command and ``z_exec`` the
    executed one (a locomotion model ran in between). ``limits`` = (v_x,max, v_y,max,
    ω_max, ω_p,max), ``huge`` the command magnitude above which saturation rescales first
    (:func:`saturation_rescale`); ``weights`` = (time, progress, forward motion, success,
    collision).
    """
    bf = np.empty((3, 6))
    ze = np.empty(5)
    for b in range(lo, hi):
        st, p = state[b], index[b]
        z = z_out[b]
        for i in range(5):
            z[i] = action[b, i]
        if saturate:
            # The limits are homogeneous in z: a huge command is first scaled down to
            # `huge` (where they still bind) so that nothing below overflows (0·inf).
            m = 0.0
            for i in range(5):
                m = max(m, abs(z[i]))
            if m > huge:
                for i in range(5):
                    z[i] = z[i] / m * huge
            ratio = max(abs(z[2]) / limits[3], max(abs(z[3]), abs(z[4])) / limits[2])
            for k in range(2):
                fwd, lat = _own_frame_velocity(st, z, k, half_link)
                ratio = max(ratio, max(abs(fwd) / limits[0], abs(lat) / limits[1]))
            ratio = max(ratio, 1.0)
            for i in range(5):
                z[i] = z[i] / ratio
                ze[i] = z[i]
        else:
            for i in range(5):
                ze[i] = z_exec[b, i]
        # exact SE(2) integration of the payload twist, headings Euler (kinematics.integrate)
        a = ze[2] * dt
        if abs(a) < 1e-6:
            s_over, c_over = 1.0 - a * a / 6.0, a / 2.0 - a * a * a / 24.0
        else:
            s_over, c_over = math.sin(a) / a, (1.0 - math.cos(a)) / a
        dxb = dt * (s_over * ze[0] - c_over * ze[1])
        dyb = dt * (c_over * ze[0] + s_over * ze[1])
        c, s = math.cos(st[2]), math.sin(st[2])
        ns = new_state[b]
        ns[0] = st[0] + c * dxb - s * dyb
        ns[1] = st[1] + s * dxb + c * dyb
        ns[2] = _wrap(st[2] + a)
        ns[3] = _wrap(st[3] + ze[3] * dt)
        ns[4] = _wrap(st[4] + ze[4] * dt)
        moved[b] = math.sqrt((ns[0] - st[0]) ** 2 + (ns[1] - st[1]) ** 2)
        dist[b] = _geodesic(fields[p], origins[p, 0], origins[p, 1], resolution, ns[0], ns[1])
        gx, gy = goal[p, 0] - ns[0], goal[p, 1] - ns[1]
        success[b] = math.sqrt(gx * gx + gy * gy) <= goal_tolerance
        _team_frames(ns, half_link, half_payload, half_robot, bf)
        collision[b] = (not success[b]) and _any_overlap_env(bf, frames[p], wall_mask[p])
        forward = 0.0
        for k in range(2):
            fwd, lat = _own_frame_velocity(ns, z, k, half_link)
            forward += fwd - abs(lat)
        reward[b] = (-weights[0] + weights[1] * (prev_dist[b] - dist[b]) + weights[2] * forward
                     + (weights[3] if success[b] else 0.0)
                     - (weights[4] if collision[b] else 0.0))


@njit(cache=True, fastmath=FAST)
def _observe_context_range(lo, hi, rows, state, last_cmd, index,
                           frames, corners, wall_mask, goal, fields, origins, resolution,
                           half_link, half_payload, half_robot, action_scale,
                           ray_box, ray_cos, ray_sin, ray_range,
                           limits, K, alpha, d_safe, dt, h_cap, far,
                           obs, G, h):
    """Observation row ``obs[j]`` (:meth:`DQCTSim.observe`) and lower-level context
    ``G[j], h[j]`` (:func:`blct.lower.qp.constraint_rows`) of environment ``rows[j]``,
    for ``j`` in ``lo..hi−1``. An empty ``obs`` (0 rows) or ``G`` skips that part."""
    want_obs, want_ctx = obs.shape[0] > 0, G.shape[0] > 0
    W, R = frames.shape[1], ray_box.shape[0]
    bf, bc = np.empty((3, 6)), np.empty((3, 4, 2))
    ox, oy, dx, dy, ranges = np.empty(R), np.empty(R), np.empty(R), np.empty(R), np.empty(R)
    d_bw, exact, known = np.empty(W), np.empty(W, np.bool_), np.empty(W, np.bool_)
    chosen, cd = np.empty(K, dtype=np.int64), np.empty((W, 8))
    dist_rows = np.empty(3 * K * 3)
    look = np.empty(5)
    for j in range(lo, hi):
        b = rows[j]
        st, p = state[b], index[b]
        _team_frames(st, half_link, half_payload, half_robot, bf)
        c, s = bf[0, 2], bf[0, 3]
        if want_obs:
            o = obs[j]
            gx, gy = goal[p, 0] - st[0], goal[p, 1] - st[1]
            o[GOAL_AT] = (c * gx + s * gy) / GOAL_SCALE
            o[GOAL_AT + 1] = (-s * gx + c * gy) / GOAL_SCALE
            m = max(abs(o[GOAL_AT]), abs(o[GOAL_AT + 1]))
            if m > GOAL_OBS_MAX:  # saturate, keeping the direction (DQCTSim.observe)
                o[GOAL_AT] = o[GOAL_AT] / m * GOAL_OBS_MAX
                o[GOAL_AT + 1] = o[GOAL_AT + 1] / m * GOAL_OBS_MAX
            for i in range(5):  # the point and its four neighbours (central differences)
                ex = GEODESIC_EPS if i == 1 else (-GEODESIC_EPS if i == 2 else 0.0)
                ey = GEODESIC_EPS if i == 3 else (-GEODESIC_EPS if i == 4 else 0.0)
                look[i] = _geodesic(fields[p], origins[p, 0], origins[p, 1], resolution,
                                    st[0] + ex, st[1] + ey)
            o[DIST_AT] = look[0] / GOAL_SCALE
            o[HEADING_AT], o[HEADING_AT + 1] = c, s
            g0, g1 = -(look[1] - look[2]), -(look[3] - look[4])
            norm = math.sqrt(g0 * g0 + g1 * g1)
            if norm <= GEODESIC_FLAT:  # a flat field: no direction (DQCTSim.observe)
                g0, g1 = 0.0, 0.0
            else:
                norm = max(norm, 1e-6)
                g0, g1 = g0 / norm, g1 / norm
            o[DESCENT_AT], o[DESCENT_AT + 1] = c * g0 + s * g1, -s * g0 + c * g1
            for k in range(2):
                rel = st[3 + k] - st[2]
                o[REL_COS_AT + k], o[REL_SIN_AT + k] = math.cos(rel), math.sin(rel)
            for i in range(5):
                o[LAST_CMD_AT + i] = last_cmd[b, i] / action_scale[i]
            _box_ray_starts(bf, ray_box, ray_cos, ray_sin, ox, oy, dx, dy)
            _cast_rays_env(ox, oy, dx, dy, frames[p], wall_mask[p], ray_range, ranges)
            for r in range(R):
                o[RAYS_AT + r] = ranges[r] / ray_range
        if want_ctx:
            Gj, hj = G[j], h[j]
            _velocity_rows_env(st, half_link, limits[0], limits[1], limits[2], limits[3],
                               Gj, hj)
            for r in range(N_VELOCITY_ROWS, Gj.shape[0]):
                for i in range(5):
                    Gj[r, i] = 0.0
                hj[r] = h_cap
            for k in range(3):
                _corners(bf[k], bc[k])
            _barrier_rows_env(bf, bc, frames[p], corners[p], wall_mask[p], K, c, s,
                              half_link, alpha, d_safe, dt, h_cap, far,
                              Gj[N_VELOCITY_ROWS:], hj[N_VELOCITY_ROWS:],
                              dist_rows, d_bw, exact, known, chosen, cd)


# Entry points: the same per-environment code on one thread, or over contiguous chunks of
# the batch on ``chunks`` threads (bit-identical results; see bilevel._numba.launch).
@njit(cache=True, fastmath=FAST)
def step_batch(state, *args):
    _step_range(0, state.shape[0], state, *args)


@njit(cache=True, fastmath=FAST, parallel=True)
def step_batch_parallel(chunks, state, *args):
    n = state.shape[0]
    for c in prange(chunks):
        _step_range(c * n // chunks, (c + 1) * n // chunks, state, *args)


@njit(cache=True, fastmath=FAST)
def observe_context_batch(rows, *args):
    _observe_context_range(0, rows.shape[0], rows, *args)


@njit(cache=True, fastmath=FAST, parallel=True)
def observe_context_parallel(chunks, rows, *args):
    n = rows.shape[0]
    for c in prange(chunks):
        _observe_context_range(c * n // chunks, (c + 1) * n // chunks, rows, *args)


# numba keys a cached kernel on its own file only, and these kernels inline code and frozen
# constants of other files: drop this module's cache when one of them changed (found, not
# listed: blct.model.kernel_cache), before any kernel's first call reads it
drop_stale_cache(__file__, globals())
