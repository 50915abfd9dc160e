"""Lag compensation in the lower level's objective (``sim.lower.lag_objective``,
blct.lower.robust): the QP picks the command whose executed (lagged) velocity is nearest
the desired one, checked against cvxpy + Clarabel and the direct lag response."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from bilevel import QPLayer
from blct import scenarios
from blct.config import LowerParams, SimParams
from blct.lower.qp import DQCTLowerLevel, constraint_rows, objective_matrix
from blct.lower.robust import adjust_context, lag_map
from blct.model.locomotion import preset
from blct.sim.simulator import DQCTSim

GO1 = preset("go1")


def _params(loco=GO1, **lower) -> SimParams:
    return SimParams(locomotion=loco, lower=LowerParams(**{"lag_objective": True, **lower}))


def _states(params: SimParams, n: int = 32, seed: int = 0):
    """Poses near walls after random commands, with the robots' lag states and contexts."""
    pool = scenarios.stack(scenarios.training_pool("left", 8))
    sim = DQCTSim(pool, n, params, seed=seed, dtype=torch.float64)
    sim.reset(seed=seed)
    g = torch.Generator().manual_seed(seed)
    for _ in range(12):
        _, _, _, _, ctx, _ = sim.step(torch.randn(n, 5, generator=g, dtype=torch.float64)
                                      * sim.action_scale)
    return sim, ctx


def test_context_carries_the_lag_map_only_where_asked():
    sim, ctx = _states(_params())
    st, u = sim._wrapped(), sim.robot_velocity()
    M, m = lag_map(st, u, sim.params)
    torch.testing.assert_close(ctx["M"], M)
    torch.testing.assert_close(ctx["m"], m)
    walls, mask = sim.walls()
    plain = constraint_rows(st, walls, mask, sim.params)
    assert "M" not in adjust_context(plain, st, u, dataclasses.replace(
        sim.params, lower=dataclasses.replace(sim.params.lower, lag_objective=False)))
    # the ideal world has no lag: nothing to compensate, the context is today's
    ideal = _params(preset("ideal"))
    assert "M" not in adjust_context(plain, st, u, ideal)


def test_solution_matches_cvxpy_on_the_executed_objective():
    cp = pytest.importorskip("cvxpy")
    sim, ctx = _states(_params(), n=24, seed=3)
    p = sim.params
    torch.manual_seed(0)
    y = 0.6 * torch.randn(24, 5, dtype=torch.float64)
    qp = DQCTLowerLevel(p)(y, ctx)
    z, info = QPLayer()(qp)
    z = z.detach().numpy()
    W = objective_matrix(p).numpy()
    solved = info.solved.nonzero().squeeze(-1).tolist()
    assert len(solved) >= 20  # the rest are lag states driving into a wall: relaxed
    for i in solved:
        M, m = ctx["M"][i].numpy(), ctx["m"][i].numpy()
        G, h = ctx["G"][i].numpy(), ctx["h"][i].numpy()
        v = cp.Variable(5)
        prob = cp.Problem(cp.Minimize(cp.sum_squares(W @ (M @ v + m - y[i].numpy()))),
                          [G @ v <= h])
        prob.solve(solver="CLARABEL")
        assert prob.status == "optimal"
        np.testing.assert_allclose(z[i], v.value, atol=2e-5)


def test_unconstrained_command_executes_the_desired_velocity():
    """With the rows out of reach, the executed velocity M z + m is the desired y itself
    (the compensated command stays inside the velocity limits), where the plain
    objective's z = y executes only (1 − g)·u + g·y."""
    sim, ctx = _states(_params(), n=16, seed=5)
    M, m = ctx["M"], ctx["m"]
    free = {"G": torch.zeros_like(ctx["G"]), "h": torch.ones_like(ctx["h"]), "M": M, "m": m}
    y = (torch.einsum("nij,nj->ni", M, 0.05 * torch.randn(16, 5, dtype=torch.float64)) + m)
    z = QPLayer()(DQCTLowerLevel(sim.params)(y, free))[0]
    torch.testing.assert_close(torch.einsum("nij,nj->ni", M, z) + m, y, atol=1e-7, rtol=0)
    plain = {"G": free["G"], "h": free["h"]}
    z0 = QPLayer()(DQCTLowerLevel(sim.params)(y, plain))[0]
    torch.testing.assert_close(z0, y, atol=1e-7, rtol=0)
    assert (torch.einsum("nij,nj->ni", M, z0) + m - y).abs().max() > 1e-2


def test_gradient_through_the_compensated_qp_matches_finite_differences():
    sim, ctx = _states(_params(), n=4, seed=7)
    y = (0.3 * torch.randn(4, 5, dtype=torch.float64)).requires_grad_(True)
    layer = QPLayer()
    z = layer(DQCTLowerLevel(sim.params)(y, ctx))[0]
    w = torch.randn(4, 5, dtype=torch.float64)
    (g,) = torch.autograd.grad((z * w).sum(), y)
    eps = 1e-6
    for i, j in [(0, 0), (1, 2), (2, 3), (3, 1)]:
        d = torch.zeros_like(y)
        d[i, j] = eps
        with torch.no_grad():
            up = layer(DQCTLowerLevel(sim.params)(y + d, ctx))[0]
            dn = layer(DQCTLowerLevel(sim.params)(y - d, ctx))[0]
        fd = ((up - dn) * w).sum() / (2 * eps)
        assert abs(float(fd) - float(g[i, j])) < 1e-4 * max(1.0, abs(float(fd)))


def test_option_is_validated_and_refused_by_the_onboard_controller():
    from blct.controller.controller import _check_lower_supported
    from blct.controller.errors import ControllerError

    with pytest.raises(ValueError, match="lag_objective"):
        LowerParams(lag_objective=1)  # type: ignore[arg-type]
    with pytest.raises(ControllerError, match="sim.lower.lag_objective=True is not implemented"):
        _check_lower_supported(_params())
