"""Command-rate rows (``lower.rate_rows``, blct.lower.robust): each robot's own-frame command
within δ = a·Δt/g of the team command its lag state amounts to; torch and compiled
builders alike; the QP with them against Clarabel; the executed velocity's rate."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from bilevel import QPLayer
from blct import scenarios
from blct.config import RATE_ROWS_WALLS, LowerParams, SimParams
from blct.lower.qp import DQCTLowerLevel, constraint_rows
from blct.lower.robust import (
    adjust_context,
    barrier_rate,
    brake_rate,
    lag_command,
    nominal_gains,
    rate_bounds,
    rate_limits,
    rate_reference,
    rate_rows_on,
    rate_steps,
    stopping_deceleration,
)
from blct.lower.robust_kernels import rate_rows_batch
from blct.lower.rows import N_VELOCITY_ROWS as V
from blct.model.kinematics import (
    payload_frame_velocities,
    payload_twist_from_robots,
    robot_frame_velocities,
    saturate,
)
from blct.model.locomotion import preset
from blct.sim.simulator import DQCTSim
from tests.qp_cases import clarabel_solve

WALKING = preset("go1_walking")


def _params(loco=WALKING, **lower) -> SimParams:
    lower = {"rate_rows": True, "walls_per_body": RATE_ROWS_WALLS, **lower}
    return SimParams(locomotion=loco, lower=LowerParams(**lower))


def _poses(n: int = 96, seed: int = 0, scenario: str = "forward"):
    """Random poses (many near walls) of training instances, their walls, and random lag
    states: own-frame shares of random commands in the box, plus an inconsistent part."""
    pool = scenarios.stack(scenarios.training_pool(scenario, 8))
    sim = DQCTSim(pool, n, SimParams(), seed=seed, dtype=torch.float64)
    sim.reset(seed=seed)
    g = torch.Generator().manual_seed(seed)
    for _ in range(15):
        sim.step(torch.randn(n, 5, generator=g, dtype=torch.float64) * 2 * sim.action_scale)
    walls, mask = sim.walls()
    st = sim._wrapped().clone()
    p = SimParams()
    z0 = saturate(st, torch.randn(n, 5, generator=g, dtype=torch.float64) * sim.action_scale,
                  p.team, p.lower.omega_payload_max)
    u = _own(st, z0) + 0.05 * torch.randn(n, 2, 3, generator=g, dtype=torch.float64)
    return st, walls, mask, u, g


def _own(st, z):
    """Each robot's own-frame (v_x, v_y, ω) share of team commands z (independent of the
    rows: blct.model.kinematics)."""
    L = SimParams().team.link_length
    return torch.cat([robot_frame_velocities(st, z, L), z[:, 3:5, None]], -1)


def test_lag_command_is_the_simulators_fit():
    st, walls, mask, u, _ = _poses()
    p = _params()
    ctx = constraint_rows(st, walls, mask, p)
    r = lag_command(ctx["G"][:, :V], u, p.team.link_length)
    twist = payload_twist_from_robots(payload_frame_velocities(st, u[..., :2]), p.team.link_length)
    torch.testing.assert_close(r, torch.cat([twist, u[..., 2]], -1))


def test_rate_rows_bound_each_robots_command_around_the_lag_command():
    """Velocity rows hold for z ⇔ the box holds and |c_k(z) − c_k(r̄)| ≤ δ per own-frame
    axis, r̄ the lag states' team command scaled into the box (checked on random z with
    the independent own-frame map); r̄ itself satisfies every velocity row; the payload
    turn-rate rows, the barrier rows' G and the row count are unchanged."""
    st, walls, mask, u, g = _poses()
    p = _params()
    plain = constraint_rows(st, walls, mask, p)
    new = adjust_context(plain, st, u, p)
    assert new["G"].shape == plain["G"].shape
    torch.testing.assert_close(new["G"][:, :V], plain["G"][:, :V], rtol=0, atol=0)
    torch.testing.assert_close(new["h"][:, 12:V], plain["h"][:, 12:V], rtol=0, atol=0)
    r = lag_command(plain["G"][:, :V], u, p.team.link_length)
    Gr = torch.einsum("nic,nc->ni", plain["G"][:, :V], r)
    mu = (plain["h"][:, :V] / Gr.abs()).clamp(max=1.0).amin(-1)
    r_bar = mu[:, None] * r
    torch.testing.assert_close(r_bar, rate_reference(plain["G"][:, :V], plain["h"][:, :V], u, p))
    assert bool((torch.einsum("nic,nc->ni", new["G"][:, :V], r_bar)
                 <= new["h"][:, :V] + 1e-12).all())
    delta = torch.tensor(rate_steps(p), dtype=torch.float64)
    limits = torch.tensor([p.team.vx_max, p.team.vy_max, p.team.omega_max], dtype=torch.float64)
    N = st.shape[0]
    for _ in range(20):
        z = r_bar + 0.4 * torch.randn(N, 5, generator=g, dtype=torch.float64)
        c, c_ref = _own(st, z), _own(st, r_bar)
        in_rows = (torch.einsum("nic,nc->ni", new["G"][:, :V], z) <= new["h"][:, :V]).all(-1)
        want = (((c - c_ref).abs() <= delta).all(-1).all(-1) & (c.abs() <= limits).all(-1).all(-1)
                & (z[:, 2].abs() <= p.lower.omega_payload_max))
        # equal up to points within 1e-9 of a face (two roundings of one number)
        near = ((c - c_ref).abs() - delta).abs().amin(-1).amin(-1) < 1e-9
        assert bool((in_rows == want)[~near].all())
    # some rows really bind tighter than the box (the test can see a difference)
    assert bool((new["h"][:, :12] < plain["h"][:, :12] - 1e-3).any())


def test_off_changes_nothing_and_proportional_caps_the_barrier_rate():
    """Off (the default), the context is the plain adjusted one, bit for bit; on with
    ``rate_barrier="proportional"``, the barrier rows are today's written with
    α = min(α, g_min, Δt/N_max)."""
    st, walls, mask, u, _ = _poses()
    off, on = _params(rate_rows=False), _params(rate_barrier="proportional")
    assert LowerParams().rate_rows is False
    a_lin, a_yaw = WALKING.accel_max
    team = on.team
    n_max = max(float(np.hypot(team.vx_max, team.vy_max)) / a_lin, team.omega_max / a_yaw)
    assert brake_rate(on) == pytest.approx(on.dt / n_max)
    assert barrier_rate(on) == pytest.approx(min(on.lower.alpha, *nominal_gains(on),
                                                 on.dt / n_max))
    assert barrier_rate(off) == min(off.lower.alpha, *nominal_gains(off))
    assert stopping_deceleration(on) == 0.0
    # the barrier rows of "on" are those of "off" with the brake's α
    same_alpha = dataclasses.replace(off, lower=dataclasses.replace(off.lower,
                                                                    alpha=brake_rate(on)))
    got = adjust_context(constraint_rows(st, walls, mask, on), st, u, on)
    want = adjust_context(constraint_rows(st, walls, mask, same_alpha), st, u, same_alpha)
    torch.testing.assert_close(got["G"], want["G"], rtol=0, atol=0)
    torch.testing.assert_close(got["h"][:, V:], want["h"][:, V:], rtol=0, atol=0)


def test_the_stopping_barrier_caps_each_row_at_its_stopping_speed():
    """With ``rate_barrier="stopping"`` (the default) α stays min(α, g_min) and each
    binding row's approach speed is capped at f(x) = √((aΔt/2)² + 2a·x) − aΔt/2, x its
    gap beyond d_safe + tube: rebuilt here from the plain rows, independently of the code's
    order of operations (float64). f is the discrete stopping speed: f(x − f(x)·Δt) =
    f(x) − a·Δt, so shedding a·Δt a step keeps a row that held."""
    st, walls, mask, u, _ = _poses()
    on = _params()
    assert on.lower.rate_barrier == "stopping"
    alpha = min(on.lower.alpha, *nominal_gains(on))
    assert barrier_rate(on) == alpha
    assert rate_limits(on)[0] == WALKING.accel_max[0]
    a = stopping_deceleration(on)
    assert a == 0.5 * WALKING.accel_max[0]  # stop_share ½ ≤ 1/(2 − α)
    # no lag prediction, no tube: h of a binding row is the approach speed it allows
    bare = dataclasses.replace(on, lower=dataclasses.replace(on.lower, predict_lag=False,
                                                             tube=0.0))
    plain = constraint_rows(st.double(), walls.double(), mask, bare)
    got = adjust_context(plain, st.double(), u.double(), bare)
    hb = plain["h"][:, V:]
    binding = (plain["G"][:, V:] != 0).any(-1)
    x = hb * on.dt / alpha
    half = 0.5 * a * on.dt  # a: the cap's deceleration
    f = torch.sqrt(half ** 2 + 2 * a * x.clamp_min(0)) - half
    want = torch.where(binding & (x > 0), torch.minimum(hb, f),
                       torch.where(binding, hb.clamp_min(-a * on.dt), hb))
    torch.testing.assert_close(got["h"][:, V:], want, rtol=1e-12, atol=1e-12)
    assert bool((want < hb - 0.05).any())  # the cap binds on some rows far from walls
    assert bool((want == hb)[binding & (x > 0) & (x < 0.07)].all())  # near walls: the rate α
    xs = torch.linspace(0.01, 3.0, 200, dtype=torch.float64)
    fx = torch.sqrt(half ** 2 + 2 * a * xs) - half
    fnext = torch.sqrt(half ** 2 + 2 * a * (xs - fx * on.dt)) - half
    torch.testing.assert_close(fnext, fx - a * on.dt, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="rate_barrier"):
        LowerParams(rate_barrier="linear")
    for bad in (0.0, 1.5, True, float("nan")):
        with pytest.raises(ValueError, match="stop_share"):
            LowerParams(stop_share=bad)


def _row_cap(x, alpha, b, dt):
    """A barrier row's allowed approach speed with the stopping cap: min(α·x/Δt, f_b(x))
    beyond the margin, max(α·x/Δt, −b·Δt) inside it (a recession demand)."""
    half = 0.5 * b * dt
    out = np.minimum(alpha * x / dt, np.sqrt(half ** 2 + 2 * b * np.maximum(x, 0)) - half)
    return np.where(x > 0, out, np.maximum(alpha * x / dt, -b * dt))


@pytest.mark.parametrize("alpha", [0.1, 0.283, 0.5, 1.0])
def test_a_row_that_holds_holds_a_step_later_for_a_rate_limited_brake(alpha):
    """Per row: for every gap x and approach speed s ≤ h(x), shedding a·Δt (the rate
    limit) keeps s − a·Δt ≤ h(x − s·Δt), h the capped row, when the cap plans with
    κ = min(½, 1/(2 − α)) of a (stopping_deceleration); planning with all of a (κ = 1)
    fails near the wall, where the linear part asks for more than a·Δt."""
    dt, a = 0.1, 0.75
    x = np.linspace(1e-4, 2.0, 4001)[:, None]
    share = np.linspace(0.0, 1.0, 101)[None, :]

    def worst(kappa: float) -> float:
        h = _row_cap(x, alpha, kappa * a, dt)
        s = share * h
        nxt = _row_cap(x - s * dt, alpha, kappa * a, dt)
        return float(((s - a * dt) - nxt).max())

    p = _params(alpha=alpha, lag_rate=False)
    assert barrier_rate(p) == alpha
    assert worst(stopping_deceleration(p) / a) <= 1e-12
    if alpha < 0.9:
        assert worst(1.0) > 1e-3
    # inside the margin a robot at rest meets the row after one step of a·Δt, anywhere
    inside = np.linspace(-0.2, 0.0, 201)
    assert bool((_row_cap(inside, alpha, stopping_deceleration(p), dt) >= -a * dt).all())
    assert bool((alpha * inside / dt < -a * dt).any())  # the plain linear demand would not


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_torch_and_compiled_rate_rows_agree(dtype):
    from bilevel._numba import AVAILABLE

    if not AVAILABLE:
        pytest.skip("numba is not installed")
    st, walls, mask, u, _ = _poses()
    p = _params()
    ctx = constraint_rows(st.to(dtype), walls.to(dtype), mask, p)
    Gv, hv = ctx["G"][:, :V].contiguous(), ctx["h"][:, :V].contiguous()
    want = rate_bounds(Gv, hv, u.to(dtype), p)
    got = hv.numpy().copy()
    rate_rows_batch(Gv.numpy(), got, u.to(dtype).numpy(), p.team.link_length, *rate_steps(p))
    np.testing.assert_array_equal(got, want.numpy())


def test_simulator_contexts_carry_the_rate_rows_in_both_paths():
    """The simulator's torch and compiled paths hand the policy the same rows with the
    rate rows on (go1_walking), and they are adjust_context's; the compiled path writes the
    rate rows with the compiled kernel, bit for bit the torch reference's."""
    p = _params()
    pool = scenarios.stack(scenarios.training_pool("left", 4))
    ctxs = []
    for kernel in ("torch", "numba"):
        sim = DQCTSim(pool, 8, p, seed=1, kernel=kernel, dtype=torch.float64)
        sim.reset(seed=1)
        g = torch.Generator().manual_seed(1)
        for _ in range(6):
            _, _, _, _, ctx, _ = sim.step(torch.randn(8, 5, generator=g, dtype=torch.float64)
                                          * sim.action_scale)
        walls, mask = sim.walls()
        want = adjust_context(constraint_rows(sim._wrapped(), walls, mask, p, kernel="torch"),
                              sim._wrapped(), sim.robot_velocity(), p)
        torch.testing.assert_close(ctx["h"], want["h"])
        torch.testing.assert_close(ctx["G"], want["G"])
        # the rate rows of these very rows, compiled and torch: equal to the bit
        st, u = sim._wrapped(), sim.robot_velocity()
        plain = constraint_rows(st, walls, mask, p, kernel=kernel)
        by_kernel = adjust_context(plain, st, u, p, kernel=kernel)
        by_torch = adjust_context(plain, st, u, p, kernel="torch")
        assert torch.equal(by_kernel["h"], by_torch["h"])
        assert bool((by_torch["h"][:, :12] < plain["h"][:, :12]).any())
        ctxs.append(ctx)
    torch.testing.assert_close(ctxs[0]["h"], ctxs[1]["h"])


def test_the_qp_with_rate_rows_is_clarabels_and_keeps_the_rate():
    """The native layer's solution with the rate rows equals Clarabel's (refined on its
    active set) and bounds each robot's command to δ of the lag command's."""
    st, walls, mask, u, g = _poses(48)
    u = 0.3 * u  # slower lag states: most instances feasible (full speed at a wall is not)
    p = _params()
    ctx = adjust_context(constraint_rows(st, walls, mask, p), st, u, p)
    y = torch.randn(st.shape[0], 5, generator=g, dtype=torch.float64) * 0.8
    qp = DQCTLowerLevel(p)(y, ctx)
    z, info = QPLayer("native", "detached")(qp)
    solved = (info.status == 0).nonzero()[:, 0].tolist()
    assert len(solved) > 0.6 * st.shape[0]
    for i in solved:
        zr, _, _ = clarabel_solve(qp, i)
        np.testing.assert_allclose(z[i].numpy(), zr, atol=1e-6)
    box = constraint_rows(st, walls, mask, p)["h"][:, :V]
    gap = (_own(st, z) - _own(st, rate_reference(ctx["G"][:, :V], box, u, p))).abs()[solved]
    assert bool((gap <= torch.tensor(rate_steps(p), dtype=torch.float64) + 1e-7).all())


def test_the_executed_velocity_changes_at_most_a_dt_a_step():
    """Through the QP in a lagged world without an acceleration limit of its own (noise
    free), the rate rows alone bound each robot's lag-state change per own-frame axis by
    ``a·Δt + g·|c_k(r̄) − u_k|``: the rate limit, plus the lag's share of how far the lag
    states have drifted from one rigid team command (per-axis lags; a few cm/s here);
    without the rows it changes by several times ``a·Δt``."""
    from blct.lower.qp import velocity_rows

    loco = dataclasses.replace(WALKING, accel_max=(0.0, 0.0), noise=(0.0, 0.0, 0.0),
                               drift=(0.0, 0.0, 0.0), bias=(0.0, 0.0, 0.0), sway=0.0,
                               yaw_scale_error=0.0)
    a_lin, a_yaw = WALKING.accel_max
    on = _params(loco, rate_linear=a_lin, rate_yaw=a_yaw)
    off = _params(loco, rate_rows=False)
    limit = torch.tensor([a_lin, a_lin, a_yaw], dtype=torch.float64) * on.dt
    gain = torch.tensor(nominal_gains(on), dtype=torch.float64)
    worst, drift = {}, 0.0
    for name, p in (("on", on), ("off", off)):
        pool = scenarios.stack(scenarios.test_set("left")[:16])
        sim = DQCTSim(pool, 16, p, seed=2, fixed_assignment=True, dtype=torch.float64)
        _, ctx = sim.reset(seed=2)
        builder, layer = DQCTLowerLevel(p), QPLayer("native", "detached")
        g = torch.Generator().manual_seed(2)
        excess = -1.0
        for _ in range(40):
            u, st = sim.robot_velocity(), sim._wrapped().clone()
            Gv, hv = velocity_rows(st, p)
            off_rigid = (_own(st, rate_reference(Gv, hv, u, p)) - u).abs()
            y = torch.randn(16, 5, generator=g, dtype=torch.float64) * 1.5 * sim.action_scale
            z, info = layer(builder(y, ctx))
            _, _, term, trunc, ctx, _ = sim.step(z)
            keep = ~(term | trunc) & (info.status == 0)
            change = (sim.robot_velocity() - u).abs()
            excess = max(excess, float((change - limit - gain * off_rigid)[keep].max()))
            if name == "on":
                drift = max(drift, float(off_rigid[keep].max()))
        worst[name] = excess
    assert worst["on"] <= 1e-9, worst
    assert worst["off"] > 2 * float(limit.max()), worst
    assert 0 < drift < 0.1  # the rigid-link departure is small, but there


def test_bad_values_are_refused_by_name():
    with pytest.raises(ValueError, match="rate_linear"):
        LowerParams(rate_linear=-0.5)
    with pytest.raises(ValueError, match="rate_yaw"):
        LowerParams(rate_yaw=float("nan"))
    with pytest.raises(ValueError, match="rate_rows"):
        LowerParams(rate_rows=1)
    with pytest.raises(ValueError, match="rate_rows needs walls_per_body"):
        LowerParams(rate_rows=True)
    # the ideal world has no acceleration limit to take: no rows (bit for bit the plain
    # context, α unchanged) unless limits are given; one axis given limits that one only
    st, walls, mask, u, _ = _poses(32)
    ideal = _params(preset("ideal"))
    assert rate_limits(ideal) == (0.0, 0.0) and not rate_rows_on(ideal)
    assert barrier_rate(ideal) == ideal.lower.alpha
    plain = constraint_rows(st, walls, mask, ideal)
    got = adjust_context(plain, st, u, ideal)
    assert torch.equal(got["h"], plain["h"]) and torch.equal(got["G"], plain["G"])
    given = _params(preset("ideal"), rate_linear=1.0, rate_yaw=1.5)
    assert rate_limits(given) == (1.0, 1.5)
    assert rate_steps(given) == pytest.approx((0.1, 0.1, 0.15))  # no lag: δ = a·Δt
    yaw_only = _params(preset("ideal"), rate_yaw=1.5)
    assert rate_steps(yaw_only)[:2] == (float("inf"), float("inf"))
    assert brake_rate(yaw_only) == pytest.approx(yaw_only.dt * 1.5 / yaw_only.team.omega_max)
    h = adjust_context(plain, st, u, yaw_only)["h"]
    assert torch.equal(h[:, :8], plain["h"][:, :8]) and bool((h[:, 8:12] < 1.0).any())
    # a randomised preset takes its gentlest draw
    go1 = _params(preset("go1"))
    r = preset("go1").randomize
    assert rate_limits(go1) == pytest.approx(tuple(a * (1 - r) for a in preset("go1").accel_max))
