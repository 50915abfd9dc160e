"""``BilevelPolicy`` on a toy lower level: Euclidean projection onto a random polytope.

``z*(y) = argmin ½‖z − y‖² s.t. Gz ≤ h`` with h > 0 (the origin is inside). Its Jacobian
on a piece where the binding rows C are fixed is the projector I − Cᵀ(CCᵀ)⁻¹C onto the
null space of C, which the gradient modes must reproduce (or, by design, not).
"""

from __future__ import annotations

import pytest
import torch
from torch import Tensor, nn
from torch.distributions import Normal

from bilevel import QP, SOLVED, BilevelPolicy, QPLayer

torch.set_num_threads(1)

OBS, ACT, M, B = 6, 3, 8, 32


def make_context(batch: int = B, seed: int = 0) -> dict[str, Tensor]:
    """M random half-spaces plus a box |z_i| ≤ 3 (so the polytope is bounded), h > 0."""
    g = torch.Generator().manual_seed(seed)
    eye = torch.eye(ACT, dtype=torch.float64).expand(batch, ACT, ACT)
    G = torch.cat([torch.randn(batch, M, ACT, generator=g, dtype=torch.float64), eye, -eye], 1)
    h = torch.cat([0.2 + torch.rand(batch, M, generator=g, dtype=torch.float64),
                   torch.full((batch, 2 * ACT), 3.0, dtype=torch.float64)], 1)
    return {"G": G, "h": h}


class Projection:
    """The lower level ``lower(y, context) -> QP``, counting its calls."""

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, y: Tensor, context: dict[str, Tensor]) -> QP:
        self.calls += 1
        eye = torch.eye(y.shape[-1], dtype=y.dtype)
        return QP.least_squares(eye, y, context["G"], context["h"])


def make_policy(mode: str, seed: int = 0, scale: float = 1.0, **kw) -> BilevelPolicy:
    torch.manual_seed(seed)
    policy = BilevelPolicy(OBS, ACT, Projection(), gradient=mode, hidden=(16,), **kw).double()
    # A larger output layer than PPO's 0.01 init, so that μ leaves the polytope.
    nn.init.normal_(policy.actor[-1].weight, std=1.0)
    policy.action_scale.fill_(scale)
    return policy


def make_obs(batch: int = B, seed: int = 1) -> Tensor:
    return torch.randn(batch, OBS, generator=torch.Generator().manual_seed(seed),
                       dtype=torch.float64)


def jacobian_wrt_mu(policy: BilevelPolicy, obs: Tensor, ctx) -> tuple[Tensor, Tensor, Tensor]:
    """d mean / d μ per instance (B, n, n), by backward through the policy's own graph."""
    mean, mu, info = policy.mean(obs, ctx)
    mu.retain_grad()
    rows = []
    for j in range(mean.shape[-1]):
        mu.grad = None
        mean[:, j].sum().backward(retain_graph=True)
        rows.append(mu.grad.clone())
    return torch.stack(rows, 1), mean.detach(), mu.detach()


def _native(y: Tensor, ctx) -> tuple[Tensor, object]:
    return QPLayer("native", "detached")(Projection()(y, ctx))


# ==================================================================== (a) straight-through
def test_straight_through_jacobian_is_the_identity():
    policy = make_policy("straight_through")
    obs, ctx = make_obs(), make_context()
    J, mean, mu = jacobian_wrt_mu(policy, obs, ctx)
    assert torch.equal(J, torch.eye(ACT, dtype=torch.float64).expand(B, ACT, ACT))
    # ... while the mean's value is the projection z*(μ), not μ.
    z, info = _native(mu, ctx)
    assert torch.allclose(mean, z, atol=1e-14, rtol=0)
    assert bool(info.active.any()), "toy too easy: no μ left the polytope"


# ========================================================================= (b) implicit
def test_implicit_jacobian_is_the_projection_jacobian():
    policy = make_policy("implicit")
    obs, ctx = make_obs(), make_context()
    J, mean, mu = jacobian_wrt_mu(policy, obs, ctx)
    z, info = _native(mu, ctx)
    assert torch.allclose(mean, z, atol=1e-14, rtol=0)

    # Non-degenerate instances: every row clearly slack or clearly binding, and at most
    # n binding rows (so the binding set, hence the Jacobian, is locally constant).
    slack = ctx["h"] - (ctx["G"] @ z.unsqueeze(-1)).squeeze(-1)
    margin = torch.maximum(slack, info.duals).amin(-1)
    good = (margin > 1e-4) & (info.active.sum(-1) <= ACT)
    assert int(good.sum()) >= B // 2
    counts = info.active[good].sum(-1)
    assert bool((counts == 0).any()) and bool((counts >= 1).any())

    # Central finite differences of the native solve.
    eps = 1e-6
    fd = torch.empty(B, ACT, ACT, dtype=torch.float64)
    for k in range(ACT):
        e = torch.zeros(ACT, dtype=torch.float64)
        e[k] = eps
        zp, _ = _native(mu + e, ctx)
        zm, _ = _native(mu - e, ctx)
        fd[:, :, k] = (zp - zm) / (2 * eps)
    assert torch.allclose(J[good], fd[good], atol=1e-7, rtol=0)

    # Analytic: I − Cᵀ(CCᵀ)⁻¹C on the binding rows.
    eye = torch.eye(ACT, dtype=torch.float64)
    for i in good.nonzero().squeeze(-1).tolist():
        C = ctx["G"][i][info.active[i]]
        P = eye - C.T @ torch.linalg.solve(C @ C.T, C) if C.shape[0] else eye
        assert torch.allclose(J[i], P, atol=1e-10, rtol=0), i


def test_implicit_gradient_reaches_the_actor():
    """∂ log π / ∂φ through z*: zero for directions the binding rows block."""
    policy = make_policy("implicit")
    obs, ctx = make_obs(), make_context()
    step = policy.act(obs, ctx)
    ev = policy.evaluate(obs, ctx, step.sample)
    ev.log_prob.sum().backward()
    grads = [p.grad for p in policy.actor.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert any(float(g.abs().max()) > 0 for g in grads)


# =============================================================== (c) detached and none
def test_detached_mean_is_mu_and_the_qp_is_the_environment():
    policy = make_policy("detached")
    obs, ctx = make_obs(), make_context()
    mean, mu, info = policy.mean(obs, ctx)
    assert mean is mu and info is None
    assert policy.lower.calls == 0  # the distribution does not see the lower level

    step = policy.act(obs, ctx)
    assert policy.lower.calls == 1  # only the executed action is projected
    assert not step.action.requires_grad and step.action.grad_fn is None
    z, _ = _native(step.sample, ctx)
    assert torch.allclose(step.action, z, atol=1e-14, rtol=0)
    assert step.info is not None and bool((step.info.status == SOLVED).all())

    # The score function is that of N(μ, σ): no gradient crosses the QP.
    ev = policy.evaluate(obs, ctx, step.sample)
    assert policy.lower.calls == 1
    mu2 = policy.upper(obs)
    ref = Normal(mu2, policy.log_std.exp()).log_prob(step.sample).sum(-1)
    assert torch.allclose(ev.log_prob, ref, atol=1e-12, rtol=0)
    # With the projection residual, z*(μ) is held fixed: d‖z − μ‖²/dμ = 2(μ − z).
    mu_leaf = mu.detach().requires_grad_(True)
    policy.upper = lambda obs: mu_leaf  # type: ignore[method-assign]
    ev = policy.evaluate(obs, ctx, step.sample, projection_residual=True)
    (grad,) = torch.autograd.grad(ev.projection_residual.sum(), mu_leaf)
    zmu, _ = _native(mu.detach(), ctx)
    assert torch.allclose(grad, 2 * (mu.detach() - zmu), atol=1e-12, rtol=0)


def test_none_never_calls_the_lower_level():
    policy = make_policy("none")
    obs, ctx = make_obs(), make_context()
    mean, mu, info = policy.mean(obs, ctx)
    assert mean is mu and info is None
    step = policy.act(obs, ctx)
    assert torch.equal(step.action, step.sample) and step.info is None
    ev = policy.evaluate(obs, ctx, step.sample, projection_residual=True)
    assert float(ev.projection_residual.abs().max()) == 0.0
    policy.act(obs, ctx, deterministic=True)
    assert policy.lower.calls == 0
    # And it needs no lower level at all.
    plain = BilevelPolicy(OBS, ACT, lower=None, gradient="none")
    assert plain.act(make_obs().float()).action.shape == (B, ACT)


# ========================================================================= (d) feasible
@pytest.mark.parametrize("mode", ["detached", "straight_through", "implicit"])
@pytest.mark.parametrize("deterministic", [False, True])
def test_executed_actions_are_feasible_even_for_huge_mu(mode, deterministic):
    ctx = make_context(seed=3)
    for scale in (1.0, 1e3, 1e6):
        policy = make_policy(mode, scale=scale)
        obs = make_obs(seed=4)
        step = policy.act(obs, ctx, deterministic=deterministic)
        viol = (ctx["G"] @ step.action.unsqueeze(-1)).squeeze(-1) - ctx["h"]
        assert float(viol.max()) <= 1e-9, (scale, float(viol.max()))
        assert bool((step.info.status == SOLVED).all())
        assert float(step.action.abs().max()) <= 3.0 + 1e-9
        if scale > 1:
            with torch.no_grad():
                assert float(policy.upper(obs).abs().max()) > scale


# ==================================================================== (e) act / evaluate
@pytest.mark.parametrize("mode", ["none", "detached", "straight_through", "implicit"])
def test_act_then_evaluate_give_the_same_log_prob(mode):
    policy = make_policy(mode)
    obs, ctx = make_obs(), make_context()
    step = policy.act(obs, ctx)
    ev = policy.evaluate(obs, ctx, step.sample)
    assert torch.allclose(ev.log_prob, step.log_prob, atol=1e-12, rtol=0)
    assert torch.allclose(ev.value, step.value, atol=1e-12, rtol=0)
    # Deterministic: the sample is the mean, and the log-prob its density there.
    det = policy.act(obs, ctx, deterministic=True)
    ev = policy.evaluate(obs, ctx, det.sample)
    assert torch.allclose(ev.log_prob, det.log_prob, atol=1e-12, rtol=0)
    assert torch.equal(det.sample, det.mean)


# ============================================================================ (f) errors
def test_unknown_mode_is_rejected():
    with pytest.raises(ValueError, match="unknown gradient mode") as err:
        BilevelPolicy(OBS, ACT, Projection(), gradient="reinforce")
    for mode in ("none", "detached", "straight_through", "implicit"):
        assert mode in str(err.value)


def test_implicit_needs_an_implicit_layer():
    with pytest.raises(ValueError, match="implicit"):
        BilevelPolicy(OBS, ACT, Projection(), gradient="implicit",
                      layer=QPLayer("native", "detached"))
    # Other QP modes accept a detached layer.
    for mode in ("detached", "straight_through"):
        BilevelPolicy(OBS, ACT, Projection(), gradient=mode, layer=QPLayer("native", "detached"))


def test_qp_modes_need_a_lower_level():
    for mode in ("detached", "straight_through", "implicit"):
        with pytest.raises(ValueError, match="lower"):
            BilevelPolicy(OBS, ACT, lower=None, gradient=mode)
