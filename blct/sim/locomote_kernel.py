"""The locomotion model as compiled per-environment code (numba): the same formulas as
:func:`blct.model.locomotion.advance`, fused with the command's saturation, for the
simulator's compiled step (:class:`blct.sim.compiled_world.CompiledWorld`)."""

from __future__ import annotations

import math

import numpy as np

from bilevel._numba import njit, prange
from blct.model.box_kernels import FAST
from blct.model.kernel_cache import drop_stale_cache
from blct.sim.world_kernels import _wrap

__all__ = ["locomote_batch", "locomote_batch_parallel"]


@njit(cache=True, fastmath=FAST)
def _locomote_range(lo, hi, state, action, half_link, limits, huge, dt, flags, vel, drift,
                    bias, yaw_error, phase, params, coef, xi_drift, xi_noise, z_out, ze_out,
                    vel_out, drift_out, phase_out):
    """Saturate the commands of environments ``lo..hi−1`` (``z_out``, as
    :func:`_step_range` does) and run the locomotion model on them
    (:func:`blct.model.locomotion.advance`, the same formulas): each robot's own-frame command
    → lag state ``vel_out``, drift ``drift_out``, phase ``phase_out`` → the executed
    command ``ze_out`` for :func:`_step_range` (the least-squares payload twist of the
    executed robot velocities, and their yaw rates). ``params`` are the robots'
    parameters, ``coef`` their per-step constants (:func:`blct.model.locomotion.coefficients`),
    ``xi_*`` this step's standard normal draws; ``flags`` = (drift, acceleration limit,
    noise, sway) on, and a draw array whose part is off may have a single row (it is not
    read). Arrays are indexed in full, not sliced per environment: a slice is a
    reference-counted view, and a dozen of them per environment cost more than the model.
    """
    ex, cmd, cs = np.empty(3), np.empty((2, 3)), np.empty((2, 2))
    use_drift, use_accel, use_noise, use_sway = flags[0], flags[1], flags[2], flags[3]
    z = np.empty(5)
    for b in range(lo, hi):
        m = 0.0
        for i in range(5):
            z[i] = action[b, i]
            m = max(m, abs(z[i]))
        if m > huge:  # (as _step_range: homogeneous limits, no overflow below)
            for i in range(5):
                z[i] = z[i] / m * huge
        ratio = max(abs(z[2]) / limits[3], max(abs(z[3]), abs(z[4])) / limits[2])
        # Headings beyond ±2π wrapped first, as the torch path does (DQCTSim._wrap): the
        # executed velocities are rotated by ψ − θ, and at |ψ| ~ 1e5 the float64 difference
        # alone is off by 1e-11 rad — times a fast robot, more than the paths may differ.
        theta = state[b, 2]
        if abs(theta) > 2 * math.pi:
            theta = _wrap(theta)
        for k in range(2):  # the own-frame velocities (_own_frame_velocity), kept
            sign = 1.0 if k == 0 else -1.0
            psi = state[b, 3 + k]
            if abs(psi) > 2 * math.pi:
                psi = _wrap(psi)
            c, s = math.cos(psi - theta), math.sin(psi - theta)
            vx, vy = z[0], z[1] + sign * half_link * z[2]
            cs[k, 0], cs[k, 1] = c, s
            cmd[k, 0], cmd[k, 1] = c * vx + s * vy, -s * vx + c * vy
            ratio = max(ratio, max(abs(cmd[k, 0]) / limits[0], abs(cmd[k, 1]) / limits[1]))
        ratio = max(ratio, 1.0)
        for i in range(5):
            z[i] = z[i] / ratio
            z_out[b, i] = z[i]
        px, py = 0.0, 0.0  # sums of the robots' payload-frame velocities
        dy = 0.0  # robot 1's payload-frame lateral velocity minus robot 2's
        bd = b if use_drift else 0
        bn = b if use_noise else 0
        for k in range(2):
            sign = 1.0 if k == 0 else -1.0
            # the saturated command's own-frame velocities (linear in z)
            cmd[k, 0], cmd[k, 1] = cmd[k, 0] / ratio, cmd[k, 1] / ratio
            cmd[k, 2] = z[3 + k] * (1.0 + yaw_error[b, k])
            for i in range(3):
                d = drift[b, k, i]
                if use_drift:
                    d = coef[b, k, 3] * d + coef[b, k, 4] * params[b, k, 8 + i] * xi_drift[bd, k, i]
                drift_out[b, k, i] = d
                ex[i] = coef[b, k, i] * (cmd[k, i] + bias[b, k, i] + d - vel[b, k, i])
            if use_accel:  # the change, limited (a limit > 0 may round to 0 · Δt: stop)
                if params[b, k, 3] > 0:
                    lim = params[b, k, 3] * dt
                    norm = math.sqrt(ex[0] * ex[0] + ex[1] * ex[1])
                    if norm > lim:
                        scale = lim / norm
                        ex[0], ex[1] = ex[0] * scale, ex[1] * scale
                if params[b, k, 4] > 0:
                    lim = params[b, k, 4] * dt
                    ex[2] = min(max(ex[2], -lim), lim)
            for i in range(3):
                v = vel[b, k, i] + ex[i]
                vel_out[b, k, i] = v
                ex[i] = v + (params[b, k, 5 + i] * xi_noise[bn, k, i] if use_noise else 0.0)
            phase_out[b, k] = phase[b, k]
            if use_sway:
                half = coef[b, k, 6]
                ex[1] += coef[b, k, 5] * math.sin(phase[b, k] + half)
                advanced = phase[b, k] + 2.0 * half
                inside = -math.pi < advanced <= math.pi  # (then atan2 would return it)
                phase_out[b, k] = advanced if inside else _wrap(advanced)
            # back to the payload frame, and the least-squares twist
            # (kinematics.payload_frame_velocities, payload_twist_from_robots)
            c, s = cs[k, 0], cs[k, 1]
            px += c * ex[0] - s * ex[1]
            fy = s * ex[0] + c * ex[1]
            py += fy
            dy += sign * fy
            ze_out[b, 3 + k] = ex[2]
        ze_out[b, 0], ze_out[b, 1] = 0.5 * px, 0.5 * py
        ze_out[b, 2] = dy / (2.0 * half_link)


# Entry points: one thread, or contiguous chunks of the batch on ``chunks`` threads.
@njit(cache=True, fastmath=FAST)
def locomote_batch(state, *args):
    _locomote_range(0, state.shape[0], state, *args)


@njit(cache=True, fastmath=FAST, parallel=True)
def locomote_batch_parallel(chunks, state, *args):
    n = state.shape[0]
    for c in prange(chunks):
        _locomote_range(c * n // chunks, (c + 1) * n // chunks, state, *args)


# numba keys a cached kernel on its own file only, and these kernels inline code and frozen
# constants of other files: drop this module's cache when one of them changed (found, not
# listed: blct.model.kernel_cache), before any kernel's first call reads it
drop_stale_cache(__file__, globals())
