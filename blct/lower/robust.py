"""Barrier rows that are safe under the locomotion controller's lag (issue 11, item 2).

The DQCT lower level (:mod:`blct.lower.qp`) writes its barrier rows for the command
``z``: ``n·v(z) ≥ −α (d − d_safe)/Δt``. Under a locomotion model (:mod:`blct.model.locomotion`)
the robots do not execute ``z``: robot ``k`` executes, per axis of its own frame,

    e_k = (1 − g) ⊙ u_k + g ⊙ c_k(z),     g = 1 − exp(−Δt/τ)   (τ = 0: g = 1),

with ``u_k`` its lag state (which the robot knows:
:meth:`blct.sim.simulator.DQCTSim.robot_velocity`)
and ``c_k(z)`` its own-frame share of ``z``; the simulator fits the payload twist to the
robots' executed velocities by least squares and turns each robot by its executed yaw
rate. All of that is linear, so the executed team command is ``z_exec = M z + m(u)``
(:func:`lag_map`), and the barrier rows written for it,

    G_b (M z + m) ≤ h_b   ⇔   (G_b M) z ≤ h_b − G_b m,

are still linear in ``z``: the lower level stays a QP (``predict_lag``). The velocity rows
(the command limits) stay on ``z``. ``g`` is the *nominal* gain of the world's preset
(``SimParams.locomotion.tau``, or ``tracking_tau`` for the plain tracking model); the
randomised per-episode draw is not known to the lower level. When the lag state already
satisfies a row, the row also holds for every velocity between ``u`` and the prediction,
so an acceleration limit that shortens the step towards the target (which the rows do not
model) keeps the row satisfied.

What the lag state does not carry — white noise, gait sway, this step's share of bias and
drift — is covered by a tube (``tube = k ≥ 0``): the rows keep ``d_safe + k·Δt·σ_v`` from
walls instead of ``d_safe``, with (:func:`tube_margin`)

    σ_v = (1 + r)·(max(noise_x, noise_y) + sway + g_max·(max(bias_x,y) + max(drift_x,y))),

``r`` the preset's randomisation range. In the ideal world both adjustments vanish.

The rate: a row lets the gap shrink by the share α per step, and a lagged robot sheds
only the share ``g`` of its approach speed per step, so ``lower.lag_rate`` (on by
default) writes every barrier row with ``α_eff = min(α, g_min)`` (:func:`barrier_rate`):
the rows stay satisfiable a step later (recursive feasibility). It is applied where the
rows are written (torch and compiled builders, the onboard controller), not here.

The adjustment is applied to the context the simulator hands the policy (after either the
torch or the compiled builder wrote the rows, so the kernels are unchanged); the context
keeps its keys ``G``, ``h``. Rows that do not bind (``G`` = 0, ``h`` = H_CAP) stay as
they are. Infeasible instances (a lag state driving into a wall faster than the limits
can undo) are relaxed and flagged by the QP layer as before.

Command-rate rows (``lower.rate_rows``, off by default): robot ``k``'s own-frame command
``c_k(z)`` (linear in ``z``: the velocity rows' own coefficients) stays within
``δ = a·Δt/g`` per axis of ``c_k(r)``, ``r`` the team command the lag states amount to
(:func:`lag_command`, scaled into the velocity box), ``a`` the rate limit
(:func:`rate_limits`). Under the lag the executed velocity then changes by at most
``g·δ = a·Δt`` a step: the walker's measured acceleration limit, which the lag
prediction above does not model, is never exceeded (a bound of ``a·Δt`` on the command
itself would let the team accelerate at only ``g·a``). They are 12 rows (2 robots × 3
axes × 2 signs) with the normals of the 12 own-frame box rows, so they are written as a
tightening of those rows' ``h`` (the intersection of two parallel half-spaces is the
tighter one): a context keeps its shape. With them the barrier rows are made
braking-aware (``lower.rate_barrier``): by default every row's approach speed is capped at
the speed from which a brake at part of the rate limit stops before the margin
(:func:`stopping_deceleration`); ``"proportional"`` caps the barrier rate at a braking
team's per-step share instead (:func:`barrier_rate`, :func:`brake_rate`). Recursive
feasibility: docs/design.md §7, "Command-rate rows and the braking barrier"; they need
``walls_per_body`` ≥ 6 (:data:`blct.config.RATE_ROWS_WALLS`).
An axis without a limit (every axis of the ideal world, unless given) gets no row. The
compiled twin is :func:`blct.lower.robust_kernels.rate_rows_env`, which the onboard
controller and the simulator's compiled path call (bit for bit this module's
:func:`rate_bounds`); the controller's barrier part is
:func:`blct.lower.robust_kernels.robust_rows_env` (the simulator keeps this module's torch
code for it: its results stay those of before, bit for bit).

Both options are on by default; what each does to success and collisions, per world and
split, is measured in docs/robustness.md ("Robust lower level"). About 1 % of a trained
policy's QPs under go1 are infeasible (relaxed); the layer's elastic fallback runs on the
compiled interior point.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from torch import Tensor

from bilevel._numba import Kernel
from blct.config import SimParams
from blct.lower.rows import N_VELOCITY_ROWS
from blct.model.compiled import kernel_applies
from blct.model.kinematics import robot_velocity_matrix, unit


def active(params: SimParams) -> bool:
    """Whether :func:`adjust_context` changes anything for these parameters."""
    low = params.lower
    return bool((low.predict_lag and _has_lag(params)) or rate_rows_on(params)
                or tube_margin(params) > 0 or braking_deceleration(params) > 0)


def _has_lag(params: SimParams) -> bool:
    return params.tracking_tau > 0 or max(params.locomotion.tau) > 0


def nominal_gains(params: SimParams) -> tuple[float, float, float]:
    """``g = 1 − exp(−Δt/τ)`` per own-frame axis (v_x, v_y, ω) of the world's nominal
    preset (τ = 0: 1, no lag). The plain tracking model lags both linear axes by
    ``tracking_tau`` and executes yaw rates exactly."""
    dt = params.dt
    if params.tracking_tau > 0:
        g = 1.0 - math.exp(-dt / params.tracking_tau)
        return (g, g, 1.0)
    return tuple(1.0 - math.exp(-dt / t) if t > 0 else 1.0
                 for t in params.locomotion.tau)  # type: ignore[return-value]


def barrier_rate(params: SimParams) -> float:
    """The barrier rate α the rows are written with: ``lower.alpha``, capped with
    ``lower.lag_rate`` at ``g_min``, the smallest per-step lag response ``1 − exp(−Δt/τ)``
    of the world's nominal preset (:func:`nominal_gains`).

    Why: a row lets the gap to a wall shrink by the share α per step (``n·e ≥ −α·gap/Δt``
    for the executed velocity ``e``), so the next step's row asks the approach speed to
    fall by the share α too. Under a first-order lag a zero command sheds only the share
    ``g`` of it (``e' = (1 − g)·e``): with α ≤ g the rows that hold now still hold for a
    stop command next step (recursive feasibility, per row, noise and acceleration limits
    aside); with α > g they can turn infeasible and the relaxed QP lets the team into the
    wall. Measured on left's go1-trained checkpoint, eval only: go1_rough (g_min = 0.20)
    standard 84.3 → 96.3 %, hard 17.0 → 46.7 % success; go1 (g_min = 0.28) hard 96.7 →
    98.0 %. In the ideal world (g = 1) α is unchanged.

    With ``lower.rate_rows`` and ``lower.rate_barrier="proportional"`` α is also capped at
    :func:`brake_rate`, the share of its approach speed a braking team sheds per step under
    the rate limits (with ``"stopping"``, the default, the rows get the stopping cap of
    :func:`stopping_deceleration` instead and α stays).
    """
    alpha = params.lower.alpha
    if params.lower.lag_rate and _has_lag(params):
        alpha = min(alpha, *nominal_gains(params))
    if rate_rows_on(params) and params.lower.rate_barrier == "proportional":
        alpha = min(alpha, brake_rate(params))
    return alpha


def rate_rows_on(params: SimParams) -> bool:
    """Whether the command-rate rows are written: ``lower.rate_rows`` and a rate limit on
    some axis (:func:`rate_limits`; in the ideal world, without limits given, none: the
    rows are a no-op there, like the rest of the robust lower level)."""
    return params.lower.rate_rows and max(rate_limits(params)) > 0


def rate_limits(params: SimParams) -> tuple[float, float]:
    """``(a_lin, a_yaw)`` (m/s² per own-frame linear axis, rad/s²) of the command-rate rows:
    ``lower.rate_linear`` / ``lower.rate_yaw``, each 0 meaning the world preset's
    ``locomotion.accel_max`` at its gentlest randomised draw ``a·(1 − r)``; 0 in the end
    means that axis is not rate-limited (the ideal preset has no limits: the rows vanish
    there unless given, so a policy judged in the ideal world is judged without them)."""
    low, loco = params.lower, params.locomotion
    shrink = 1.0 - loco.randomize
    a_lin = low.rate_linear if low.rate_linear > 0 else loco.accel_max[0] * shrink
    a_yaw = low.rate_yaw if low.rate_yaw > 0 else loco.accel_max[1] * shrink
    return a_lin, a_yaw


def rate_steps(params: SimParams) -> tuple[float, float, float]:
    """``δ = a·Δt/g`` per own-frame axis (v_x, v_y, ω): how far a robot's command may lead
    the team command of its lag state so that the executed velocity, which closes the
    share ``g`` of the gap a step (:func:`nominal_gains`), changes by at most ``a·Δt``;
    ``inf`` on an axis without a limit."""
    a_lin, a_yaw = rate_limits(params)
    gx, gy, gw = nominal_gains(params) if _has_lag(params) else (1.0, 1.0, 1.0)
    dt = params.dt

    def step(a: float, g: float) -> float:
        return a * dt / g if a > 0 else math.inf

    return step(a_lin, gx), step(a_lin, gy), step(a_yaw, gw)


def brake_rate(params: SimParams) -> float:
    """``Δt / N_max``: the share of every velocity a proportional brake sheds per step
    under the rate limits, ``N_max = max(hypot(v_x,max, v_y,max)/a_lin, ω_max/a_yaw)`` the
    longest a robot inside the velocity box takes to stop.

    Why: scaling the whole executed team command by ``1 − Δt/N_max`` changes each robot's
    linear velocity by at most ``a_lin·Δt`` (in norm, as the locomotion model limits it)
    and its yaw rate by ``a_yaw·Δt``, so the rate rows admit it, and it scales every
    witness's approach speed by the same factor. A barrier row written with α ≤ Δt/N_max
    then holds for that brake a step later (docs/design.md §7): the QP stays feasible.
    0.084 in go1_walking (a 0.75 m/s², 2 rad/s²; N_max = 1.19 s, the forward axis)."""
    a_lin, a_yaw = rate_limits(params)
    team = params.team
    n_max = max(math.hypot(team.vx_max, team.vy_max) / a_lin if a_lin > 0 else 0.0,
                team.omega_max / a_yaw if a_yaw > 0 else 0.0)  # (an unlimited axis: 0)
    return min(1.0, params.dt / n_max) if n_max > 0 else 1.0


def tube_margin(params: SimParams) -> float:
    """The tube's extra distance (m) kept from walls: ``tube·Δt·σ_v`` (module docstring)."""
    k = params.lower.tube
    if k <= 0:
        return 0.0
    loco = params.locomotion
    g_max = max(nominal_gains(params)[:2])
    sigma = (max(loco.noise[:2]) + loco.sway
             + g_max * (max(loco.bias[:2]) + max(loco.drift[:2])))
    sigma = (1.0 + loco.randomize) * sigma + params.tracking_noise
    return k * params.dt * sigma


def braking_deceleration(params: SimParams) -> float:
    """The deceleration (m/s²) the braking cap of ``lower.brake`` assumes: the world
    preset's linear acceleration limit at its gentlest randomised draw, ``a·(1 − r)``;
    0 (no cap) when the option is off or the preset has no limit."""
    loco = params.locomotion
    if not params.lower.brake or loco.accel_max[0] <= 0:
        return 0.0
    return loco.accel_max[0] * (1.0 - loco.randomize)


def stopping_deceleration(params: SimParams) -> float:
    """The deceleration ``b`` (m/s²) of the stopping cap the command-rate rows put on every
    barrier row (``lower.rate_rows`` with ``lower.rate_barrier="stopping"``): the share
    ``κ = min(lower.stop_share, 1/(2 − α))`` of the rate rows' linear limit ``a``
    (:func:`rate_limits`), α the rows' rate (:func:`barrier_rate`); 0 (no cap) otherwise.

    The cap: a row that lets its witness approach at speed ``s`` with ``x = d − d*`` left
    (``d*`` = d_safe + tube) asks ``s ≤ f(x) = √((bΔt/2)² + 2b·x) − bΔt/2``, i.e.
    ``x ≥ s²/(2b) + s·Δt/2``: the distance that speed covers this step and then while the
    robot sheds ``b·Δt`` of it per step. Why this ``f``: it is the exact discrete stopping
    speed, ``f(x − f(x)·Δt) = f(x) − b·Δt``. Why ``κ ≤ 1/(2 − α)``: near the wall the
    row's linear part ``α·x/Δt`` is the smaller, and asks the approach speed to fall by the
    share α a step; up to the speed where the two meet that is at most ``a·Δt`` exactly
    when ``κ ≤ 1/(2 − α)`` (κ = ½ satisfies it for every α). Then a row that holds now
    holds a step later for a brake that sheds ``a·Δt`` of that witness's approach speed
    (recursive feasibility per row, docs/design.md §7), while the team may approach a wall
    at a speed it can still stop from — where the proportional barrier rate ``Δt/N_max``
    (0.084 in go1_walking) lets the gap shrink by only 8 % a step. The share left over,
    ``(1 − κ)·a·Δt`` a step, absorbs what the rows do not predict (noise, turning, several
    rows binding at once). Inside the margin (``x < 0``) the row asks for a recession of
    ``min(α·|x|/Δt, b·Δt)``, which a robot at rest reaches in one step under the rate rows
    (the plain ``α·|x|/Δt`` alone would ask more than ``a·Δt`` of it from 1.5 cm inside
    the margin at α = ½, and such QPs were relaxed: 119 of 3072 steps of the free-pose
    safety test started inside ``d_safe``)."""
    if not rate_rows_on(params) or params.lower.rate_barrier != "stopping":
        return 0.0
    share = min(params.lower.stop_share, 1.0 / (2.0 - barrier_rate(params)))
    return share * rate_limits(params)[0]


def lag_map(state: Tensor, u: Tensor, params: SimParams) -> tuple[Tensor, Tensor]:
    """``(M (N, 5, 5), m (N, 5))`` with ``z_exec = M z + m`` the team command the robots
    execute for a command ``z`` from lag state ``u (N, 2, 3)`` (own frames), noise-free
    and without acceleration limits, in the payload frame of ``state (N, 5)``."""
    gx, gy, gw = nominal_gains(params)
    dtype, device = state.dtype, state.device
    u = u.to(dtype)
    N, L = state.shape[0], params.team.link_length
    D = robot_velocity_matrix(L, dtype, device)  # (2, 2, 5)
    rel = state[:, 3:5] - state[:, 2:3]
    E = torch.stack([unit(rel), unit(rel + math.pi / 2)], -1)  # (N, 2, 2, 2): columns e, e⊥
    g_lin = state.new_tensor([gx, gy])
    Gam = torch.einsum("nkia,a,nkja->nkij", E, g_lin, E)  # E diag(g) Eᵀ
    A = torch.einsum("nkij,kjc->nkic", Gam, D)  # (N, 2, 2, 5): robot k's velocity of z
    b = torch.einsum("nkia,nka->nki", E, (1.0 - g_lin) * u[..., :2])  # (N, 2, 2)
    M = torch.zeros(N, 5, 5, dtype=dtype, device=device)
    m = torch.zeros(N, 5, dtype=dtype, device=device)
    M[:, :2] = 0.5 * (A[:, 0] + A[:, 1])
    M[:, 2] = (A[:, 0, 1] - A[:, 1, 1]) / L  # payload_twist_from_robots, linear
    m[:, :2] = 0.5 * (b[:, 0] + b[:, 1])
    m[:, 2] = (b[:, 0, 1] - b[:, 1, 1]) / L
    M[:, 3, 3] = M[:, 4, 4] = gw
    m[:, 3:5] = (1.0 - gw) * u[..., 2]
    return M, m


def lag_command(Gv: Tensor, u: Tensor, link_length: float) -> Tensor:
    """``r (N, 5)``: the team command the robots' lag states ``u (N, 2, 3)`` amount to — the
    payload twist fitted to their velocities by least squares, as the simulator fits it
    (:func:`blct.model.kinematics.payload_twist_from_robots`), and their yaw rates. Each
    robot's forward / lateral unit vectors in the payload frame are read from its velocity
    rows ``Gv (N, 14, 5)`` (rows 4k and 4k + 2), so the rate rows and the box rows use the
    same numbers in every path. In ``Gv``'s dtype."""
    u = u.to(Gv.dtype)
    e, e_perp = Gv[:, [0, 4], :2], Gv[:, [2, 6], :2]  # (N, 2, 2)
    v = e * u[..., 0:1] + e_perp * u[..., 1:2]  # payload-frame linear velocities
    r = torch.empty(Gv.shape[0], 5, dtype=Gv.dtype, device=Gv.device)
    r[:, :2] = 0.5 * (v[:, 0] + v[:, 1])
    r[:, 2] = (v[:, 0, 1] - v[:, 1, 1]) / link_length
    r[:, 3:5] = u[..., 2]
    return r


def rate_reference(Gv: Tensor, hv: Tensor, u: Tensor, params: SimParams) -> Tensor:
    """``r̄ = μ·r (N, 5)``, float64: the lag states' team command (:func:`lag_command`)
    scaled into the velocity box of the rows ``Gv (N, 14, 5)``, ``hv (N, 14)``, ``μ = min(1,
    min_i h_i/|G_i r|)``: the centre of the command-rate rows, a command that satisfies
    every velocity row (so the rate rows and the box are never infeasible together)."""
    G64, h64 = Gv.double(), hv.double()
    r = lag_command(G64, u.double(), params.team.link_length)
    Gr = torch.einsum("nic,nc->ni", G64, r)
    over = Gr.abs() > h64
    mu = torch.where(over, h64 / Gr.abs().clamp_min(1e-300), torch.ones_like(h64)).amin(-1)
    return mu[:, None] * r


def rate_bounds(Gv: Tensor, hv: Tensor, u: Tensor, params: SimParams) -> Tensor:
    """The velocity rows' ``h (N, 14)`` tightened by the command-rate rows: for the 12
    own-frame rows ``i`` (robot k's ±forward, ±lateral at 4k.., the yaw rates at 8..11),
    ``h_i ← min(h_i, G_i·r̄ + δ_i)``, ``r̄`` the box-scaled lag command
    (:func:`rate_reference`) and ``δ`` of :func:`rate_steps`: ``|c_k(z) − c_k(r̄)| ≤ δ``
    per axis, so ``|c_k(z) − u_k| ≤ δ + |c_k(r̄) − u_k|``, the last term the lag states'
    departure from one rigid team command (per-axis lags, bias, drift) and the scaling.
    Computed in float64, rounded to ``hv``'s dtype once (the compiled twin does the same)."""
    G64, h64 = Gv.double(), hv.double()
    ref = torch.einsum("nic,nc->ni", G64[:, :12], rate_reference(Gv, hv, u, params))
    dx, dy, dw = rate_steps(params)
    delta = h64.new_tensor([dx, dx, dy, dy] * 2 + [dw] * 4)
    tight = torch.minimum(h64[:, :12], ref + delta)
    return torch.cat([tight, h64[:, 12:]], 1).to(hv.dtype)


def _rate_bounds(Gv: Tensor, hv: Tensor, u: Tensor, params: SimParams,
                 kernel: Kernel) -> Tensor:
    if not kernel_applies(kernel, Gv, hv, u):
        return rate_bounds(Gv, hv, u, params)
    from blct.lower.robust_kernels import rate_rows_batch

    out = hv.detach().clone().contiguous()
    rate_rows_batch(Gv.detach().contiguous().numpy(), out.numpy(),
                    u.detach().to(hv.dtype).contiguous().numpy(), params.team.link_length,
                    *rate_steps(params))
    return out


def adjust_context(context: Mapping[str, Tensor], state: Tensor, u: Tensor,
                   params: SimParams, kernel: Kernel = "torch") -> dict[str, Tensor]:
    """The context with its barrier rows (``G``, ``h`` from ``N_VELOCITY_ROWS``) written for the
    executed command (``lower.predict_lag``) and tightened by the tube (``lower.tube``), and
    its velocity rows tightened by the command-rate rows (``lower.rate_rows``);
    ``state (N, 5)`` the poses the rows are for, ``u (N, 2, 3)`` the robots' lag states.
    Returns a copy of ``context`` when none applies. ``kernel``: the rate rows by the
    compiled kernel (:func:`blct.lower.robust_kernels.rate_rows_batch`, equal bit for bit;
    the simulator's compiled path) where :func:`blct.model.compiled.kernel_applies`."""
    if not active(params):
        return dict(context)
    G, h = context["G"], context["h"]
    Gb, hb = G[:, N_VELOCITY_ROWS:], h[:, N_VELOCITY_ROWS:]
    binding = (Gb != 0).any(-1)
    margin = tube_margin(params)
    alpha = barrier_rate(params)
    tube_rhs = alpha * margin / params.dt
    a_brake, a_stop = braking_deceleration(params), stopping_deceleration(params)
    if a_brake > 0 or a_stop > 0:
        # a row's h is the approach speed it allows, α·(d − d_safe − margin)/Δt after the
        # tube; past the distance a robot needs to stop from that speed, cap it at
        # √(2·a·(d − d_safe − margin)) (brake) or at the discrete stopping speed of
        # stopping_deceleration (rate rows); the tube is subtracted again below
        speed = hb - tube_rhs
        gap = speed * (params.dt / alpha)
        capped = speed
        if a_brake > 0:
            capped = torch.minimum(capped, torch.sqrt(2.0 * a_brake * gap.clamp_min(0)))
        recover = speed
        if a_stop > 0:
            half = 0.5 * a_stop * params.dt
            cap = torch.sqrt(half * half + 2.0 * a_stop * gap.clamp_min(0)) - half
            capped = torch.minimum(capped, cap)
            # inside the margin, ask for no faster a recession than b·Δt: what a robot at
            # rest reaches in one step under the rate rows, with slack (stopping_deceleration)
            recover = speed.clamp_min(-2.0 * half)
        hb = torch.where(gap > 0, capped, recover) + tube_rhs
    if params.lower.predict_lag and _has_lag(params):
        M, m = lag_map(state.to(G.dtype), u, params)
        hb = hb - torch.einsum("nrc,nc->nr", Gb, m)
        Gb = torch.einsum("nrc,ncj->nrj", Gb, M)
    if margin > 0:
        hb = hb - tube_rhs
    hb = torch.where(binding, hb, h[:, N_VELOCITY_ROWS:])
    hv = h[:, :N_VELOCITY_ROWS]
    if rate_rows_on(params):
        hv = _rate_bounds(G[:, :N_VELOCITY_ROWS], hv, u, params, kernel)
    out = dict(context)
    out["G"] = torch.cat([G[:, :N_VELOCITY_ROWS], Gb], 1)
    out["h"] = torch.cat([hv, hb], 1)
    return out
