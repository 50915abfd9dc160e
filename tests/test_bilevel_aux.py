"""BilevelPolicy with auxiliary lower-level variables: the action is a slice of z."""

from __future__ import annotations

import itertools

import pytest
import torch

from bilevel import QP, BilevelPolicy, QPLayer

torch.set_num_threads(1)
R = 1.0  # ‖a‖₁ ≤ R


def l1_auxiliary(y: torch.Tensor, context: object, eps: float = 1e-7) -> QP:
    """‖a‖₁ ≤ R with t ≥ ±a, Σt ≤ R; z = (a, t); ε‖t − |y|‖² keeps Q definite."""
    B, n = y.shape
    y = y.double()
    Q = torch.diag(torch.cat([torch.ones(n), torch.full((n,), eps)])).double()
    q = torch.cat([-y, -eps * y.abs()], 1)
    eye = torch.eye(n).double()
    G = torch.cat([torch.cat([eye, -eye], 1), torch.cat([-eye, -eye], 1),
                   torch.cat([torch.zeros(1, n), torch.ones(1, n)], 1)]).double()
    h = torch.cat([torch.zeros(2 * n), torch.full((1,), R)]).double()
    return QP(Q, q, G, h)


def l1_facets(y: torch.Tensor, context: object) -> QP:
    n = y.shape[1]
    G = torch.tensor(list(itertools.product((1.0, -1.0), repeat=n))).double()
    return QP(torch.eye(n).double(), -y.double(), G, torch.full((G.shape[0],), R).double())


def test_action_is_the_first_act_dim_entries_and_matches_the_exact_projection():
    torch.manual_seed(0)
    y = 2 * torch.randn(64, 3)
    layer = QPLayer("native", "detached")
    aux = BilevelPolicy(5, 3, l1_auxiliary, gradient="detached", layer=layer, aux_dim=3)
    exact = BilevelPolicy(5, 3, l1_facets, gradient="detached", layer=layer)
    za, info = aux.project(y, None)
    zf, _ = exact.project(y, None)
    assert za.shape == (64, 3) and bool((info.status == 0).all())
    torch.testing.assert_close(za, zf, atol=1e-5, rtol=0)
    assert float(za.abs().sum(-1).max()) <= R + 1e-9


def test_act_and_evaluate_with_auxiliaries_in_implicit_mode():
    torch.manual_seed(1)
    policy = BilevelPolicy(5, 3, l1_auxiliary, gradient="implicit", aux_dim=3,
                           action_scale=3.0)
    obs = torch.randn(16, 5)
    step = policy.act(obs, None)
    assert step.action.shape == (16, 3) and step.projection_seconds > 0
    ev = policy.evaluate(obs, None, step.sample, projection_residual=True)
    (ev.log_prob.sum() + ev.projection_residual.sum()).backward()
    grads = [p.grad for p in policy.actor.parameters()]
    assert all(g is not None and bool(torch.isfinite(g).all()) for g in grads)


def test_size_mismatch_is_refused_with_the_reason():
    policy = BilevelPolicy(5, 3, l1_auxiliary, gradient="detached",
                           layer=QPLayer("native", "detached"))
    with pytest.raises(ValueError, match="aux_dim"):
        policy.project(torch.zeros(2, 3), None)
    with pytest.raises(ValueError, match="aux_dim"):
        BilevelPolicy(5, 3, l1_auxiliary, aux_dim=-1)
