"""Barrier rows for the executed (lagged) velocity and the noise tube (blct.lower.robust)."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from bilevel import QPLayer
from blct import scenarios
from blct.config import LowerParams, SimParams
from blct.lower.qp import DQCTLowerLevel, constraint_rows
from blct.lower.robust import adjust_context, barrier_rate, lag_map, nominal_gains, tube_margin
from blct.lower.rows import H_CAP
from blct.model.kinematics import (
    payload_frame_velocities,
    payload_twist_from_robots,
    robot_frame_velocities,
)
from blct.model.locomotion import LocomotionParams, preset
from blct.sim.simulator import DQCTSim

LAG = LocomotionParams(tau=(0.25, 0.3, 0.25))


def _params(loco=LAG, **lower) -> SimParams:
    """Both options off unless asked (the defaults turn them on)."""
    lower = {"predict_lag": False, "tube": 0.0, **lower}
    return SimParams(locomotion=loco, lower=LowerParams(**lower))


def _poses(n: int = 64, seed: int = 0):
    """Random poses near walls of left-scenario instances, with their walls."""
    pool = scenarios.stack(scenarios.training_pool("left", 8))
    sim = DQCTSim(pool, n, SimParams(), seed=seed, dtype=torch.float64)
    sim.reset(seed=seed)
    g = torch.Generator().manual_seed(seed)
    for _ in range(15):
        sim.step(torch.randn(n, 5, generator=g, dtype=torch.float64) * 2 * sim.action_scale)
    walls, mask = sim.walls()
    return sim._wrapped().clone(), walls, mask


def _executed(state, z, u, params):
    """Direct computation: each robot executes (1 − g)·u + g·c(z) per own-frame axis."""
    g = state.new_tensor(nominal_gains(params))
    L = params.team.link_length
    c = torch.cat([robot_frame_velocities(state, z, L), z[:, 3:5, None]], -1)
    e = (1 - g) * u + g * c
    twist = payload_twist_from_robots(payload_frame_velocities(state, e[..., :2]), L)
    return torch.cat([twist, e[..., 2]], -1)


def test_lag_map_is_the_executed_command():
    torch.manual_seed(0)
    st = torch.randn(50, 5, dtype=torch.float64)
    z, u = torch.randn(50, 5, dtype=torch.float64), torch.randn(50, 2, 3, dtype=torch.float64)
    p = _params(predict_lag=True)
    M, m = lag_map(st, u, p)
    torch.testing.assert_close(torch.einsum("nij,nj->ni", M, z) + m, _executed(st, z, u, p))


def test_predicted_rows_follow_the_formula_and_reduce_to_todays():
    st, walls, mask = _poses()
    N = st.shape[0]
    ctx = constraint_rows(st, walls, mask, _params())
    torch.manual_seed(1)
    u = 0.4 * torch.randn(N, 2, 3, dtype=torch.float64)
    z = 0.4 * torch.randn(N, 5, dtype=torch.float64)
    p = _params(predict_lag=True)
    new = adjust_context(ctx, st, u, p)
    torch.testing.assert_close(new["G"][:, :14], ctx["G"][:, :14])
    torch.testing.assert_close(new["h"][:, :14], ctx["h"][:, :14])
    # n·v_exec(z) ≥ −α(d − d_safe)/Δt, i.e. G_b z_exec ≤ h_b, written in z
    zx = _executed(st, z, u, p)
    lhs_new = torch.einsum("nrc,nc->nr", new["G"], z) - new["h"]
    lhs_old = torch.einsum("nrc,nc->nr", ctx["G"], zx) - ctx["h"]
    torch.testing.assert_close(lhs_new[:, 14:], lhs_old[:, 14:])
    # u = the command's own-frame velocities: identical rows at that command
    u_z = torch.cat([robot_frame_velocities(st, z, p.team.link_length), z[:, 3:5, None]], -1)
    same = adjust_context(ctx, st, u_z, p)
    torch.testing.assert_close(torch.einsum("nrc,nc->nr", same["G"], z) - same["h"],
                               torch.einsum("nrc,nc->nr", ctx["G"], z) - ctx["h"])
    # τ = 0 (the ideal world) or the option off: today's rows
    for q in (_params(LocomotionParams(), predict_lag=True), _params()):
        plain = adjust_context(ctx, st, u, q)
        assert torch.equal(plain["G"], ctx["G"]) and torch.equal(plain["h"], ctx["h"])


def test_zero_command_stays_feasible_when_the_lag_moves_away_from_walls():
    st, walls, mask = _poses(seed=2)
    p = _params(predict_lag=True)
    ctx = constraint_rows(st, walls, mask, p)
    hb = ctx["h"][:, 14:]
    ok = hb >= 0  # z = 0 satisfies the row today (d ≥ d_safe)
    torch.manual_seed(3)
    u = 0.5 * torch.randn(st.shape[0], 2, 3, dtype=torch.float64)
    M, m = lag_map(st, u, p)
    away = torch.einsum("nrc,nc->nr", ctx["G"][:, 14:], m) <= 0  # the lag moves away
    new = adjust_context(ctx, st, u, p)["h"][:, 14:]
    assert (ok & away).sum() > 50 and (new[ok & away] >= 0).all()  # z = 0: G·0 ≤ h
    # a lag state driving into a wall can make z = 0 infeasible (relaxed by the layer)
    assert (new[ok & ~away] < 0).any()
    # at rest (u = 0) z = 0 is feasible wherever it is today
    rest = adjust_context(ctx, st, torch.zeros_like(u), p)["h"][:, 14:]
    assert (rest[ok] >= 0).all()


def test_tube_margin_is_tied_to_the_preset_and_tightens_the_rows():
    go1 = preset("go1")
    assert tube_margin(_params(go1)) == 0.0 and tube_margin(_params(LocomotionParams(),
                                                                    tube=2.0)) == 0.0
    p = _params(go1, tube=1.0)
    g = max(nominal_gains(p)[:2])
    sigma = (1 + go1.randomize) * (max(go1.noise[:2]) + go1.sway
                                   + g * (max(go1.bias[:2]) + max(go1.drift[:2])))
    assert tube_margin(p) == pytest.approx(p.dt * sigma)
    st, walls, mask = _poses(seed=4)
    ctx = constraint_rows(st, walls, mask, p)
    new = adjust_context(ctx, st, torch.zeros(st.shape[0], 2, 3, dtype=torch.float64), p)
    binding = (ctx["G"][:, 14:] != 0).any(-1)
    shift = (ctx["h"] - new["h"])[:, 14:]
    torch.testing.assert_close(shift[binding], torch.full_like(shift[binding], barrier_rate(p)
                                                               * tube_margin(p) / p.dt))
    assert (shift[~binding] == 0).all()


def test_options_are_validated():
    with pytest.raises(ValueError, match="predict_lag"):
        LowerParams(predict_lag=1)
    with pytest.raises(ValueError, match="tube"):
        LowerParams(tube=-0.1)
    with pytest.raises(ValueError, match="tube"):
        LowerParams(tube=math.nan)
    assert SimParams.from_dict({"lower": {"predict_lag": True, "tube": 1.0}}).lower.tube == 1.0


def _rollout(params: SimParams, steps: int = 60) -> tuple[int, float]:
    """Goal-seeking commands at full speed through the QP, under go1 (same seeds): the
    simulator's plain rows, adjusted here by ``params.lower`` (whatever the wiring)."""
    layouts = scenarios.test_set("left")[:32]
    world = dataclasses.replace(params, lower=LowerParams(predict_lag=False, tube=0.0))
    sim = DQCTSim(scenarios.stack(layouts), len(layouts), world, fixed_assignment=True,
                  dtype=torch.float64)
    obs, ctx = sim.reset(seed=0)
    builder, layer = DQCTLowerLevel(params), QPLayer("native", "detached")
    collisions, clear = 0, math.inf
    done = torch.zeros(len(layouts), dtype=torch.bool)
    for _ in range(steps):
        goal = obs[:, :2].double()
        y = torch.zeros(len(layouts), 5, dtype=torch.float64)
        y[:, :2] = 0.8 * goal / goal.norm(dim=-1, keepdim=True).clamp(min=1e-9)
        ctx = adjust_context(ctx, sim._wrapped(), sim.robot_velocity(), params)
        z, _ = layer(builder(y, ctx))
        obs, _, term, trunc, ctx, info = sim.step(z)
        live = ~done
        if "episode_metrics" in info:
            collisions += int((info["episode_metrics"]["collision"].bool() & live
                               & (term | trunc)).sum())
        clear = min(clear, float(sim.clearance()[live].min()))
        done |= term | trunc
    return collisions, clear


def test_predicted_lag_is_safer_in_a_go1_rollout():
    go1 = preset("go1")
    plain = _rollout(_params(go1))
    robust = _rollout(_params(go1, predict_lag=True))  # measured: 17 → 5 collisions of 32
    assert robust[0] < plain[0] or (robust[0] == plain[0] and robust[1] > plain[1]), (
        plain, robust)


@pytest.mark.skipif(not hasattr(DQCTSim, "_robust"), reason="simulator not wired yet")
def test_simulator_context_carries_the_adjustment():
    p = _params(preset("go1"), predict_lag=True, tube=1.0)
    pool = scenarios.stack(scenarios.training_pool("left", 4))
    for kernel in ("torch", "numba"):
        sim = DQCTSim(pool, 8, p, seed=1, kernel=kernel, dtype=torch.float64)
        sim.reset(seed=1)
        g = torch.Generator().manual_seed(1)
        for _ in range(5):
            _, _, _, _, ctx, _ = sim.step(torch.randn(8, 5, generator=g, dtype=torch.float64)
                                          * sim.action_scale)
        walls, mask = sim.walls()
        plain = constraint_rows(sim._wrapped(), walls, mask, p)
        want = adjust_context(plain, sim._wrapped(), sim.robot_velocity(), p)
        torch.testing.assert_close(ctx["G"], want["G"])
        torch.testing.assert_close(ctx["h"], want["h"])


def test_brake_caps_approach_speed_at_the_braking_distance():
    """lower.brake: a row's allowed approach speed h = α·gap/Δt (after the tube) becomes
    min(h, √(2·a·gap)), a the preset's accel. limit at its gentlest draw; rows inside the
    tube (gap ≤ 0) and rows that do not bind are untouched; off, nothing changes."""
    loco = dataclasses.replace(preset("go1"), noise=(0.0, 0.0, 0.0))
    st, walls, mask = _poses()
    off = _params(loco, tube=1.0)
    on = _params(loco, tube=1.0, brake=True)
    a = loco.accel_max[0] * (1 - loco.randomize)
    from blct.lower.robust import braking_deceleration

    assert braking_deceleration(on) == pytest.approx(a) and braking_deceleration(off) == 0
    ctx = constraint_rows(st, walls, mask, off)
    u = torch.zeros(st.shape[0], 2, 3, dtype=torch.float64)
    h_off, h_on = (adjust_context(ctx, st, u, p)["h"][:, 14:] for p in (off, on))
    binding = (ctx["G"][:, 14:] != 0).any(-1)
    gap = h_off * on.dt / barrier_rate(on)  # h_off is α·gap/Δt, the tube already applied
    expect = torch.where(gap > 0, torch.minimum(h_off, torch.sqrt(2 * a * gap.clamp_min(0))),
                         h_off)
    torch.testing.assert_close(h_on[binding], expect[binding])
    assert bool((h_on[~binding] == h_off[~binding]).all())
    capped = binding & (h_on < h_off - 1e-9)
    assert int(capped.sum()) > 0 and bool((gap[capped] > 2 * a * on.dt ** 2
                                           / barrier_rate(on) ** 2 - 1e-12).all())
    # without an acceleration limit in the world there is nothing to cap
    free = _params(dataclasses.replace(loco, accel_max=(0.0, 0.0)), tube=1.0, brake=True)
    assert braking_deceleration(free) == 0.0
    with pytest.raises(ValueError, match="brake"):
        LowerParams(brake=1)


def test_barrier_rate_is_capped_at_the_lag_response():
    """lower.lag_rate: α_eff = min(α, g_min), g = 1 − exp(−Δt/τ) of the world's nominal
    preset; the ideal world and the option off keep α; the rows are written with α_eff
    (h = α_eff·(d − d_safe)/Δt on binding rows, compiled and torch builders alike)."""
    import math

    ideal, go1 = preset("ideal"), preset("go1")
    assert barrier_rate(_params(ideal)) == 0.5
    g_min = min(1 - math.exp(-0.1 / t) for t in go1.tau)
    assert barrier_rate(_params(go1)) == pytest.approx(g_min) and g_min < 0.5
    assert barrier_rate(_params(go1, lag_rate=False)) == 0.5
    assert barrier_rate(_params(go1, alpha=0.1)) == 0.1  # a smaller α is kept
    plain = SimParams(tracking_tau=0.2, lower=LowerParams(predict_lag=False, tube=0.0))
    assert barrier_rate(plain) == pytest.approx(1 - math.exp(-0.5))
    with pytest.raises(ValueError, match="lag_rate"):
        LowerParams(lag_rate=1)
    st, walls, mask = _poses()
    on, off = _params(go1), _params(go1, lag_rate=False)
    h_on, h_off = (constraint_rows(st, walls, mask, p)["h"][:, 14:] for p in (on, off))
    G = constraint_rows(st, walls, mask, off)["G"][:, 14:]
    binding = (G != 0).any(-1) & (h_off < 0.9 * H_CAP)
    assert int(binding.sum()) > 50
    torch.testing.assert_close(h_on[binding], h_off[binding] * g_min / 0.5)


def test_lag_rate_keeps_a_lagged_approach_feasible():
    """Why α ≤ g: one robot drives straight at a wall through a first-order lag, the rows
    asking its executed approach speed s' ≤ α·gap/Δt each step. Starting on the row's
    boundary at full speed, a stop command keeps every later row satisfiable when α ≤ g;
    with α = 0.5 > g the row the lag state alone breaks is reached within a few steps."""
    import math

    dt, tau = 0.1, 0.4
    g = 1 - math.exp(-dt / tau)

    def first_infeasible(alpha: float, steps: int = 60) -> int | None:
        gap, s = 1.0, alpha * 1.0 / dt  # on the boundary of the first row
        for k in range(steps):
            gap -= s * dt
            s_stop = (1 - g) * s  # the smallest approach speed a stop command executes
            if s_stop > alpha * gap / dt + 1e-12:
                return k
            s = s_stop if s_stop > alpha * gap / dt - 1e-12 else min(alpha * gap / dt, s)
        return None

    assert first_infeasible(g) is None and first_infeasible(0.9 * g) is None
    assert first_infeasible(0.5) is not None
