"""How well a walking Go1 tracks its velocity command, in the terms of :mod:`blct.model.locomotion`.

The kinematic world's locomotion model says what a robot makes of a command at 10 Hz:
a first-order lag (time constant τ per own-frame axis) with acceleration limits, a slow
drift and a constant bias, white noise, and a lateral sway at the gait frequency. This
module measures the same quantities on the walking robot so that the presets can be set
from it: :func:`record` runs a command sequence and takes, per 0.1 s step, the velocity the
robot executed (its displacement over the step in its own frame at the step's start, as
the kinematic simulator integrates it); :func:`fit_lag` fits the model's exact discrete
lag law to it; :func:`decompose` splits what the lag does not explain into bias, drift,
sway and noise. :func:`square_wave` and :func:`rate_limited` are the trot's stress test:
command reversals faster than its rate limit, and what that limit makes of them (the
reference its tracking error is measured against).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from blct.physics import require_mujoco
from blct.physics.walking.trot import limit_rate
from blct.physics.walking.world import WalkingWorld


@dataclass
class Recording:
    """What :func:`record` measured, per 10 Hz step ``n`` (arrays of length ``N``).

    ``command (N, 3)`` and ``executed (N, 3)`` are own-frame (v_x, v_y, ω); ``fine_lateral``
    is the lateral velocity at the control rate (``fine_dt``); ``height`` and ``tilt`` the
    trunk's lowest height and largest tilt over each step; ``slip`` the mean horizontal
    speed of the feet in ground contact over each step (m/s); ``swept (N, 3)`` the largest
    |body twist| the trot swept its stance feet at over each step, per axis
    (:attr:`~.trot.TrotController.twist`: command and integral loop together).
    """

    dt: float
    command: np.ndarray
    executed: np.ndarray
    fine_dt: float
    fine_lateral: np.ndarray
    height: np.ndarray
    tilt: np.ndarray
    slip: np.ndarray
    swept: np.ndarray


def record(world: WalkingWorld, commands: np.ndarray, dt: float = 0.1,
           robot: int = 0) -> Recording:
    """Drive robot ``robot`` of ``world`` by ``commands (N, 3)``, one per ``dt`` step (the
    others get zeros), and measure each step (see :class:`Recording`)."""
    mujoco = require_mujoco()
    model, data = world.model, world.data
    ticks = max(1, round(dt / world.control_dt))
    h = world.handles[robot]
    feet = [model.geom(f"{h.prefix}{leg}").id for leg in ("FL", "FR", "RL", "RR")]
    floor = model.geom("floor").id if _has_geom(model, "floor") else -1
    n = len(commands)
    executed = np.zeros((n, 3))
    height = np.zeros(n)
    tilt = np.zeros(n)
    slip = np.zeros(n)
    swept = np.zeros((n, 3))
    trot = world.trots[robot]
    fine = []
    cmds = np.zeros((len(world.handles), 3))
    vel6 = np.zeros(6)
    for i, c in enumerate(np.asarray(commands, dtype=float)):
        s0 = world.states()[robot]
        cmds[robot] = c
        lo, hi, slips = math.inf, 0.0, []
        for _ in range(ticks):
            world.tick(cmds)
            swept[i] = np.maximum(swept[i], np.abs(trot.twist))
            s = world.states()[robot]
            fine.append(s.velocity[1])
            lo, hi = min(lo, s.pos[2]), max(hi, s.tilt)
            for con in data.contact[:data.ncon]:
                for f in feet:
                    if (con.geom1 == f and con.geom2 == floor) or (con.geom2 == f
                                                                   and con.geom1 == floor):
                        mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_GEOM, f,
                                                 vel6, 0)
                        slips.append(math.hypot(vel6[3], vel6[4]))
        s1 = world.states()[robot]
        d = s1.pos[:2] - s0.pos[:2]
        cy, sy = math.cos(s0.yaw), math.sin(s0.yaw)
        dyaw = (s1.yaw - s0.yaw + math.pi) % (2 * math.pi) - math.pi
        executed[i] = ((cy * d[0] + sy * d[1]) / dt, (-sy * d[0] + cy * d[1]) / dt, dyaw / dt)
        height[i], tilt[i] = lo, hi
        slip[i] = float(np.mean(slips)) if slips else 0.0
    return Recording(dt=dt, command=np.asarray(commands, dtype=float), executed=executed,
                     fine_dt=world.control_dt, fine_lateral=np.array(fine), height=height,
                     tilt=tilt, slip=slip, swept=swept)


def _has_geom(model, name: str) -> bool:
    try:
        model.geom(name)
    except KeyError:
        return False
    return True


def lag_response(command: np.ndarray, tau: float, accel: float, dt: float,
                 u0: float = 0.0) -> np.ndarray:
    """The locomotion model's executed velocity on one axis: ``u ← u + (1 − e^{−Δt/τ})(c − u)``
    with the change limited to ``accel·Δt`` (``inf``: unlimited), executed = new ``u``."""
    g = 1.0 - math.exp(-dt / tau) if tau > 0 else 1.0
    lim = accel * dt
    u, out = u0, np.empty(len(command))
    for i, c in enumerate(command):
        u += max(-lim, min(lim, g * (c - u)))
        out[i] = u
    return out


@dataclass(frozen=True)
class LagFit:
    """A fitted lag on one axis: ``tau`` (s), ``accel`` (inf: none fitted) and the rms
    residual of the fit (axis units)."""

    tau: float
    accel: float
    rms: float


def fit_lag(command: np.ndarray, executed: np.ndarray, dt: float,
            with_accel: bool = False) -> LagFit:
    """Least-squares fit of :func:`lag_response` to one axis (grid search: τ by 0.01 s up
    to 2 s; with ``with_accel`` also the acceleration limit)."""
    taus = np.arange(0.0, 2.0001, 0.01)
    accels = [math.inf] + ([0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0]
                           if with_accel else [])
    best = LagFit(math.nan, math.inf, math.inf)
    for a in accels:
        for t in taus:
            r = executed - lag_response(command, float(t), a, dt)
            rms = float(np.sqrt(np.mean(r * r)))
            if rms < best.rms:
                best = LagFit(float(t), a, rms)
    return best


@dataclass(frozen=True)
class Residual:
    """What a lag does not explain, on one axis: ``bias`` (mean), ``drift`` (std of the
    residual smoothed over ``window`` s, less the bias), ``sway`` (amplitude of its
    component at the gait frequency), ``noise`` (std of the rest)."""

    bias: float
    drift: float
    sway: float
    noise: float


def decompose(residual: np.ndarray, dt: float, gait_freq: float,
              window: float = 2.0) -> Residual:
    """Split a 10 Hz residual into bias, drift, sway at ``gait_freq`` and white noise."""
    r = np.asarray(residual, dtype=float)
    t = np.arange(len(r)) * dt
    bias = float(r.mean())
    r = r - bias
    basis = np.stack([np.sin(2 * np.pi * gait_freq * t), np.cos(2 * np.pi * gait_freq * t)],
                     -1)
    coef, *_ = np.linalg.lstsq(basis, r, rcond=None)
    # a step mean of A sin(2πft) has amplitude A·sinc(fΔt): undo it to report A itself
    attenuation = np.sinc(gait_freq * dt)
    sway = float(np.hypot(*coef) / attenuation) if attenuation > 0 else 0.0
    r = r - basis @ coef
    k = max(1, round(window / dt))
    smooth = np.convolve(r, np.ones(k) / k, mode="same")
    drift = float(smooth[k:-k].std()) if len(r) > 3 * k else float(smooth.std())
    noise = float((r - smooth).std())
    return Residual(bias=bias, drift=drift, sway=sway, noise=noise)


def dominant_frequency(signal: np.ndarray, dt: float) -> tuple[float, float]:
    """(frequency Hz, amplitude) of the strongest non-zero spectral line of ``signal``."""
    x = np.asarray(signal, dtype=float) - np.mean(signal)
    spec = np.abs(np.fft.rfft(x * np.hanning(len(x))))
    freqs = np.fft.rfftfreq(len(x), dt)
    i = 1 + int(np.argmax(spec[1:]))
    amp = 2.0 * spec[i] / np.hanning(len(x)).sum()
    return float(freqs[i]), float(amp)


def square_wave(axis: int, amplitude: float, half_period: float, duration: float,
                forward: float = 0.0, dt: float = 0.1) -> np.ndarray:
    """Commands ``(N, 3)`` at ``dt``: ``forward`` on v_x, and on ``axis`` ``+amplitude``
    and ``−amplitude`` in turn, each held ``half_period`` seconds (``axis`` 0 replaces
    ``forward``)."""
    n = round(duration / dt)
    c = np.zeros((n, 3))
    c[:, 0] = forward
    flips = np.arange(n) // max(1, round(half_period / dt))
    c[:, axis] = amplitude * np.where(flips % 2 == 0, 1.0, -1.0)
    return c


def rate_limited(commands: np.ndarray, accel_limit: tuple[float, float],
                 vel_limits: tuple[float, float, float], control_dt: float,
                 dt: float = 0.1) -> np.ndarray:
    """What the trot's saturation and rate limit (:func:`~.trot.limit_rate`, from rest)
    make of ``commands (N, 3)`` held ``dt`` each: the mean over each step of the command
    it follows, ``(N, 3)``, comparable with :attr:`Recording.executed`."""
    ticks = max(1, round(dt / control_dt))
    box = np.asarray(vel_limits, dtype=float)
    c = np.zeros(3)
    out = np.empty((len(commands), 3))
    for i, goal in enumerate(np.clip(np.asarray(commands, dtype=float), -box, box)):
        acc = np.zeros(3)
        for _ in range(ticks):
            c = limit_rate(c, goal, accel_limit, control_dt)
            acc += c
        out[i] = acc / ticks
    return out
