"""Recursive feasibility with the command-rate rows (docs/design.md §7, "Command-rate rows
and the braking barrier"): from random poses and lag states where the QP was feasible at
t, a step of the nominal (noise-free) walking world later the QP is feasible again.
Proportional barrier: the brake — the executed team command scaled by ``1 − α``, α the
rows' rate — satisfies the rows, exactly per row for a translating team (up to
witnesses the step brings in); turning (a robot carries its lag state around with it) is
the argument's error term, measured here. Stopping barrier (the default): each row is
feasible a step later for a brake along its own normal; with several rows binding there
is no one brake for all of them, so the QP's feasibility at t + 1 is what is measured."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from bilevel import QPLayer
from blct import scenarios
from blct.config import RATE_ROWS_WALLS, LowerParams, SimParams, TeamParams
from blct.lower.qp import DQCTLowerLevel, constraint_rows
from blct.lower.robust import adjust_context, barrier_rate, lag_command, lag_map, nominal_gains
from blct.lower.rows import N_VELOCITY_ROWS as V
from blct.model.kinematics import (
    integrate,
    payload_frame_velocities,
    payload_twist_from_robots,
    robot_frame_velocities,
    saturate,
    wrap,
)
from blct.model.locomotion import preset

NOMINAL = dataclasses.replace(preset("go1_walking"), noise=(0.0, 0.0, 0.0),
                              drift=(0.0, 0.0, 0.0), bias=(0.0, 0.0, 0.0), sway=0.0,
                              yaw_scale_error=0.0)


def _world(translating: bool, barrier: str = "proportional") -> SimParams:
    """go1_walking, noise free, rate rows on; ``translating``: the argument's own setting —
    yaw-rate limits ~0 and one lag on both linear axes (frames do not turn, lag states
    stay one rigid team command), and the locomotion model without its norm limit on the
    linear change (the rate rows bound each axis by a·Δt, a diagonal change up to √2·a·Δt
    in norm, which that limit would shorten: the step then differs from the predicted),
    the rows' limits given as go1_walking's. ``barrier``: ``lower.rate_barrier``."""
    lower = {"rate_rows": True, "walls_per_body": RATE_ROWS_WALLS, "rate_barrier": barrier}
    if not translating:
        return SimParams(locomotion=NOMINAL, lower=LowerParams(**lower))
    a_lin, a_yaw = NOMINAL.accel_max
    loco = dataclasses.replace(NOMINAL, tau=(0.30, 0.30, 0.08), accel_max=(0.0, 0.0))
    return SimParams(locomotion=loco, team=TeamParams(omega_max=1e-6),
                     lower=LowerParams(**lower, omega_payload_max=1e-6, rate_linear=a_lin,
                                       rate_yaw=a_yaw))


def _own(st, z, L):
    return torch.cat([robot_frame_velocities(st, z, L), z[:, 3:5, None]], -1)


def _step(st, u, z, p):
    """One nominal step of the locomotion model (blct.model.locomotion): the lag closes
    the share g per own-frame axis, the linear change limited to a_lin·Δt in norm, the
    yaw rate's to a_yaw·Δt (0: unlimited); the payload twist fitted to the robots'
    velocities."""
    L = p.team.link_length
    a_lin, a_yaw = (a if a > 0 else float("inf") for a in p.locomotion.accel_max)
    d = st.new_tensor(nominal_gains(p)) * (_own(st, z, L) - u)
    norm = d[..., :2].norm(dim=-1, keepdim=True).clamp_min(1e-12)
    d = torch.cat([d[..., :2] * (a_lin * p.dt / norm).clamp(max=1.0),
                   d[..., 2:].clamp(-a_yaw * p.dt, a_yaw * p.dt)], -1)
    u2 = u + d
    twist = payload_twist_from_robots(payload_frame_velocities(st, u2[..., :2]), L)
    return wrap(integrate(st, torch.cat([twist, u2[..., 2]], -1), p.dt)), u2


def _brake(st, u, ctx, p):
    """The brake at (st, u): the executed team command scaled by ``1 − α`` (α the rows'
    rate, ≤ min(g_min, Δt/N_max): the rate rows and the box admit it), as a command
    through the lag map (``z_exec = M z + m``)."""
    r = lag_command(ctx["G"][:, :V], u, p.team.link_length)
    M, m = lag_map(st, u, p)
    target = (1 - barrier_rate(p)) * r - m
    return torch.linalg.solve(M, target.unsqueeze(-1)).squeeze(-1)


def _run(p: SimParams, n: int = 256, steps: int = 4, seed: int = 0) -> dict[str, float]:
    pool = scenarios.stack(scenarios.training_pool("forward", 8))
    from blct.sim.simulator import DQCTSim

    sim = DQCTSim(pool, n, SimParams(), seed=seed, dtype=torch.float64)
    sim.reset(seed=seed)
    g = torch.Generator().manual_seed(seed)
    for _ in range(15):  # poses spread over the corridor, many near walls
        sim.step(torch.randn(n, 5, generator=g, dtype=torch.float64) * 2 * sim.action_scale)
    st, (walls, mask) = sim._wrapped().clone(), sim.walls()
    scale = sim.action_scale.to(torch.float64)
    z0 = saturate(st, torch.randn(n, 5, generator=g, dtype=torch.float64) * scale, p.team,
                  p.lower.omega_payload_max)
    u = _own(st, z0, p.team.link_length)  # a lag state: a rigid team command in the box
    builder, layer = DQCTLowerLevel(p), QPLayer("native", "detached")

    def rows(st, u):
        return adjust_context(constraint_rows(st, walls, mask, p), st, u, p)

    out = {"feasible": 0, "brake_ok": 0, "brake_worst": 0.0, "next_relaxed": 0}
    ctx = rows(st, u)
    for _ in range(steps):
        y = torch.randn(n, 5, generator=g, dtype=torch.float64) * 1.5 * scale
        z, info = layer(builder(y, ctx))
        feasible = info.status == 0
        st, u = _step(st, u, z, p)
        ctx = rows(st, u)
        zb = _brake(st, u, ctx, p)
        excess = (torch.einsum("nrc,nc->nr", ctx["G"], zb) - ctx["h"]).amax(-1)
        _, info2 = layer(builder(y, ctx))
        out["feasible"] += int(feasible.sum())
        out["brake_ok"] += int((feasible & (excess <= 1e-6)).sum())
        out["brake_worst"] = max(out["brake_worst"], float(excess[feasible].max()))
        out["next_relaxed"] += int((feasible & (info2.status != 0)).sum())
    return out


def test_the_brake_stays_feasible_for_a_translating_team():
    """The argument's own setting: each row holds at t ⇒ the brake holds every row at
    t + 1 (to rounding), and the QP is never relaxed at t + 1. (With the model's norm
    limit on, the brake misses 23 of 1024 instances by ≤ 2 mm/s, docs/design.md §7.)"""
    p = _world(translating=True)
    assert barrier_rate(p) < min(nominal_gains(p))  # the brake's share binds, not the lag
    out = _run(p)
    assert out["feasible"] > 500, out
    assert out["next_relaxed"] == 0, out
    assert out["brake_ok"] == out["feasible"], out
    assert out["brake_worst"] < 1e-6, out


def test_turning_is_the_error_term_and_relaxed_solves_stay_rare():
    """go1_walking as fitted (per-axis lags, turning robots, the model's norm limit): the
    brake alone misses where a turn carries a velocity towards a wall (measured: 476 of
    698 instances hold, worst 4.6 cm/s), the QP (which can steer as well as brake) stays
    feasible at t + 1 (measured: all 698); relaxed solves would be counted here
    (docs/design.md §7)."""
    out = _run(_world(translating=False))
    assert out["feasible"] > 500, out
    assert out["next_relaxed"] <= 0.005 * out["feasible"], out
    assert out["brake_ok"] >= 0.6 * out["feasible"], out
    assert out["brake_worst"] < 0.1, out


@pytest.mark.parametrize("translating", [True, False])
def test_the_stopping_barrier_stays_feasible(translating):
    """The default barrier (per-row stopping cap at half the rate limit, α = min(α, g_min)):
    a QP feasible at t is feasible at t + 1 (measured: 0 of 1024 translating; turning, where
    no per-row argument covers the turn, 1 of 915 relaxed); it admits more of the turning
    team's random starts than the proportional barrier (915 against 698 feasible at t)."""
    p = _world(translating, "stopping")
    assert barrier_rate(p) == min(p.lower.alpha, *nominal_gains(p))
    out = _run(p)
    assert out["feasible"] > 850, out
    if translating:
        assert out["next_relaxed"] == 0, out
    else:
        assert out["next_relaxed"] <= 0.005 * out["feasible"], out
