"""BallLayer: the closed-form ball projection is exact (against cvxpy) and its Jacobian
is the true one (against finite differences)."""

from __future__ import annotations

import pytest
import torch

from bilevel import BallLayer, BallProblem, BilevelPolicy

torch.set_num_threads(1)


def test_matches_cvxpy_and_leaves_interior_points_unchanged():
    cp = pytest.importorskip("cvxpy")
    torch.manual_seed(0)
    y = torch.randn(40, 3, dtype=torch.float64)
    center = 0.3 * torch.randn(40, 3, dtype=torch.float64)
    radius = 0.2 + torch.rand(40, dtype=torch.float64)
    y[:20] = center[:20] + 0.05 * y[:20]  # half of them inside
    z, info = BallLayer()(BallProblem(y, radius, center))
    for i in range(40):
        x = cp.Variable(3)
        cp.Problem(cp.Minimize(cp.sum_squares(x - y[i].numpy())),
                   [cp.norm(x - center[i].numpy()) <= float(radius[i])]).solve("CLARABEL")
        torch.testing.assert_close(z[i], torch.as_tensor(x.value), atol=1e-6, rtol=0)
    inside = (y - center).norm(dim=-1) <= radius
    assert bool(inside.any()) and bool((~inside).any())
    assert torch.equal(z[inside], y[inside])
    assert torch.equal(info.active[:, 0], ~inside) and bool((info.status == 0).all())
    assert float(info.primal_residual.max()) < 1e-12


def test_jacobian_is_exact():
    torch.manual_seed(1)
    y = torch.randn(6, 2, dtype=torch.float64, requires_grad=True)
    c = torch.randn(6, 2, dtype=torch.float64, requires_grad=True)
    r = (0.5 + torch.rand(6, dtype=torch.float64)).requires_grad_()
    layer = BallLayer("implicit")
    assert torch.autograd.gradcheck(lambda y, c, r: layer(BallProblem(y, r, c))[0], (y, c, r))


def test_dims_detached_and_zero_offset():
    y = torch.tensor([[3.0, 4.0, 7.0], [0.0, 0.0, -2.0]], requires_grad=True)
    z, _ = BallLayer("detached")(BallProblem(y, 1.0, dims=[0, 1]))
    torch.testing.assert_close(z, torch.tensor([[0.6, 0.8, 7.0], [0.0, 0.0, -2.0]]))
    assert not z.requires_grad
    z, _ = BallLayer()(BallProblem(y, 1.0))
    z.sum().backward()  # the point at the centre's direction is finite too
    assert bool(torch.isfinite(y.grad).all())
    with pytest.raises(ValueError, match="radius"):
        BallProblem(y, -1.0)
    with pytest.raises(ValueError, match="implicit or detached"):
        BallLayer("unrolled")


def test_policy_executes_feasible_actions_in_every_mode():
    torch.manual_seed(2)
    obs = torch.randn(32, 4)
    for mode in ("detached", "straight_through", "implicit"):
        layer = BallLayer("implicit" if mode == "implicit" else "detached")
        policy = BilevelPolicy(4, 2, lambda y, ctx: BallProblem(y, 0.05**0.5), gradient=mode,
                               layer=layer, init_log_std=0.0)
        step = policy.act(obs, None)
        assert float((step.action**2).sum(-1).max()) <= 0.05 + 1e-7, mode
