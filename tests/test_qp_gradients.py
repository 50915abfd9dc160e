"""Gradients of the native QP layer: gradcheck, broadcasting, cvxpylayers, relaxed instances.

Away from degenerate points (every row either clearly slack or clearly binding with a
clearly positive multiplier) the solution map is smooth, so its implicit-differentiation
Jacobian must match finite differences and any independent differentiable solver.
"""

from __future__ import annotations

import pytest
import torch
from torch import Tensor

from bilevel import QP, RELAXED, SOLVED, QPLayer
from tests.qp_cases import random_qp

torch.set_num_threads(1)

# cvxpylayers 1.2 accepts only DIFFCP / MOREAU / CUCLARABEL / MPAX as ``solver`` strings
# ("CLARABEL" raises "Unknown solver"); Clarabel is reached through diffcp's
# ``solve_method``. ``mode="dense"`` makes diffcp's derivative an exact linear solve (its
# default LSQR is only accurate to ≈5e-4 on these problems). The n_jobs keys are for the
# differentiating path only: diffcp passes unknown keys on to Clarabel's settings in its
# solve-only path, which then fails, so they must not be used under no_grad.
CLARABEL_ARGS = dict(
    solve_method="Clarabel", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12,
    max_iter=500, mode="dense", n_jobs_forward=1, n_jobs_backward=1,
)


def _margin(qp: QP, z: Tensor, duals: Tensor) -> Tensor:
    """Per instance, the smallest max(slack, λ) over the rows: 0 at a degenerate point."""
    slack = qp.h - (qp.G @ z.unsqueeze(-1)).squeeze(-1)
    return torch.maximum(slack, duals).amin(-1)


def _well_posed(qp: QP, count: int, margin: float = 1e-4) -> Tensor:
    """Indices of the first ``count`` strictly complementary instances with a binding row."""
    qp = qp.expanded()
    z, info = QPLayer("native")(qp)
    ok = (info.status == SOLVED) & (_margin(qp, z, info.duals) > margin)
    ok = ok & info.active.any(-1)
    idx = ok.nonzero().squeeze(-1)[:count]
    assert idx.numel() == count, "not enough well-posed instances; change the seed"
    return idx


def _subset(qp: QP, idx: Tensor) -> QP:
    qp = qp.expanded()
    A = None if qp.A is None else qp.A[idx]
    b = None if qp.b is None else qp.b[idx]
    return QP(qp.Q[idx], qp.q[idx], qp.G[idx], qp.h[idx], A, b)


# ====================================================================== (a) gradcheck
@pytest.mark.parametrize("method", ["auto", "interior_point"])
@pytest.mark.parametrize("p", [0, 1])
def test_gradcheck_all_fields(p, method):
    """z*(q, h, G, Q = MMᵀ + I, A, b) against central finite differences, float64.

    Q is parametrised through M so that every perturbation keeps it symmetric PD.
    Margins > 1e-4 ≫ eps keep the binding set fixed under the perturbations.
    """
    B, n, m = 40, 4, 10
    base = random_qp(B, n, m, p, seed=21 + p, active_fraction=0.0).expanded()
    g = torch.Generator().manual_seed(p)
    M = torch.randn(B, n, n, generator=g, dtype=torch.float64) / n**0.5
    eye = torch.eye(n, dtype=torch.float64)
    cand = QP(M @ M.mT + eye, base.q, base.G, base.h, base.A, base.b)
    idx = _well_posed(cand, count=2 - p)  # 2 instances without A, 1 with
    qp = _subset(cand, idx)
    inputs = [qp.q, qp.h, qp.G, M[idx]] + ([qp.A, qp.b] if p else [])
    inputs = tuple(x.detach().clone().requires_grad_(True) for x in inputs)
    layer = QPLayer("native", "implicit", method=method)

    def solve(q, h, G, M, A=None, b=None):
        z, info = layer(QP(M @ M.mT + eye, q, G, h, A, b))
        assert bool((info.status == SOLVED).all())
        return z

    assert torch.autograd.gradcheck(solve, inputs, eps=1e-6, atol=1e-8, rtol=1e-6)


def test_gradient_in_the_interior_is_the_unconstrained_one():
    """No binding row: z* = −Q⁻¹q, so dL/dq = −Q⁻¹w exactly and dL/dh = 0."""
    qp = random_qp(4, 4, 10, seed=3, active_fraction=0.0).expanded()
    q = qp.q.clone().requires_grad_(True)
    h = (qp.h + 1e3).requires_grad_(True)  # every row far from binding
    z, info = QPLayer()(QP(qp.Q, q, qp.G, h))
    assert not bool(info.active.any())
    w = torch.randn_like(z)
    gq, gh = torch.autograd.grad((w * z).sum(), (q, h))
    expected = -torch.linalg.solve(qp.Q, w.unsqueeze(-1)).squeeze(-1)
    assert torch.allclose(gq, expected, atol=1e-12, rtol=1e-10)
    assert float(gh.abs().max()) == 0.0


def test_backward_paths_agree():
    """The compiled adjoint on the active-set kernel's factors, the compiled adjoint on
    interior-point solutions, and the torch KKT backward give the same gradients —
    including relaxed (infeasible) instances."""
    qp = random_qp(120, 5, 24, seed=41, active_fraction=0.1).expanded()
    G, h = qp.G.clone(), qp.h.clone()
    G[:6, 1] = -G[:6, 0]
    h[:6, :2] = -1.0
    w = torch.randn(120, 5, generator=torch.Generator().manual_seed(2), dtype=torch.float64)

    def grads(**options):
        leaves = [x.clone().requires_grad_(True) for x in (qp.Q, qp.q, G, h)]
        z, info = QPLayer(**options)(QP(*leaves))
        (w * z).sum().backward()
        return [z.detach()] + [x.grad for x in leaves], info

    ref, info = grads(kernel="torch")
    assert int((info.status == RELAXED).sum()) == 6
    for options in ({}, {"method": "interior_point"}):
        got, got_info = grads(**options)
        # At over-determined vertices (more binding rows than variables, multipliers not
        # unique) the two methods may pick different binding sets, i.e. different
        # elements of the B-subdifferential; compare where the binding sets agree.
        same = (got_info.active == info.active).all(-1) & (info.active.sum(-1) <= 5)
        assert int(same.sum()) >= 110 and bool(same[:6].all())
        for name, a, r in zip(("z", "dQ", "dq", "dG", "dh"), got, ref):
            err = float((a - r)[same].abs().max() / (1.0 + r[same].abs().max()))
            assert err <= 1e-7, (options, name, err)


# ====================================================================== (b) broadcasting
def test_shared_fields_get_the_summed_gradient():
    """A batch-1 Q (and G, h) shared by a batched q gets the sum of per-instance grads."""
    cand = random_qp(40, 4, 10, seed=5, active_fraction=0.0)
    base = _subset(cand, _well_posed(cand, count=1))
    B = 6
    g = torch.Generator().manual_seed(0)
    q_batch = base.q + 0.05 * torch.randn(B, base.n, generator=g, dtype=torch.float64)
    w = torch.randn(B, base.n, generator=g, dtype=torch.float64)

    Q = base.Q.clone().requires_grad_(True)  # (1, n, n)
    G = base.G.clone().requires_grad_(True)  # (1, m, n)
    h = base.h.clone().requires_grad_(True)  # (1, m)
    q = q_batch.clone().requires_grad_(True)
    z, info = QPLayer()(QP(Q, q, G, h))
    assert z.shape == (B, base.n) and bool((info.status == SOLVED).all())
    (w * z).sum().backward()
    assert Q.grad.shape == Q.shape and G.grad.shape == G.shape and h.grad.shape == h.shape

    # Reference: every instance with its own copy of the shared data.
    Qe = base.Q.expand(B, -1, -1).clone().requires_grad_(True)
    Ge = base.G.expand(B, -1, -1).clone().requires_grad_(True)
    he = base.h.expand(B, -1).clone().requires_grad_(True)
    qe = q_batch.clone().requires_grad_(True)
    ze, _ = QPLayer()(QP(Qe, qe, Ge, he))
    (w * ze).sum().backward()
    assert torch.allclose(z, ze, atol=1e-14, rtol=0)
    assert torch.allclose(q.grad, qe.grad, atol=1e-13, rtol=0)
    for shared, expanded in ((Q, Qe), (G, Ge), (h, he)):
        assert torch.allclose(shared.grad, expanded.grad.sum(0, keepdim=True),
                              atol=1e-12, rtol=1e-12)


def test_fixed_W_least_squares_broadcasts():
    """``QP.least_squares`` with one W for the batch: gradients reach W and the targets."""
    n, B = 3, 5
    W = (torch.eye(n, dtype=torch.float64) + 0.1 * torch.ones(n, n, dtype=torch.float64))
    W = W.requires_grad_(True)
    y = (2.0 * torch.randn(B, n, dtype=torch.float64)).requires_grad_(True)
    G = torch.cat([torch.eye(n), -torch.eye(n)]).double()
    h = torch.ones(2 * n, dtype=torch.float64)
    z, info = QPLayer()(QP.least_squares(W, y, G, h))
    z.sum().backward()
    assert W.grad.shape == (n, n) and y.grad.shape == (B, n)
    assert torch.isfinite(W.grad).all() and torch.isfinite(y.grad).all()


# ====================================================================== (c) cvxpylayers
def _grads(layer: QPLayer, qp: QP, w: Tensor) -> tuple[Tensor, ...]:
    q = qp.q.clone().requires_grad_(True)
    h = qp.h.clone().requires_grad_(True)
    G = qp.G.clone().requires_grad_(True)
    z, info = layer(QP(qp.Q, q, G, h))
    (w * z).sum().backward()
    return z.detach(), q.grad, h.grad, G.grad, info.status


def test_native_gradients_match_cvxpylayers():
    """DQCT size (n=5, m=24): z, dL/dq, dL/dh, dL/dG for a random linear loss.

    The reference's accuracy is the limit here: cvxpylayers writes the objective as a
    second-order cone, where Clarabel stalls at ≈1e-8 feasibility ("AlmostSolved"), so
    z agrees to ≈1e-6 and gradients of strictly complementary instances to ≈1e-5.
    """
    pytest.importorskip("cvxpylayers")
    qp = random_qp(64, 5, 24, seed=0, active_fraction=0.0).expanded()
    z, info = QPLayer("native")(qp)
    keep = (_margin(qp, z, info.duals) > 1e-2).nonzero().squeeze(-1)[:50]
    assert keep.numel() == 50
    qp = QP(qp.Q[keep], qp.q[keep], qp.G[keep], qp.h[keep])
    w = torch.randn(50, 5, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    nat = _grads(QPLayer("native"), qp, w)
    ref = _grads(QPLayer("cvxpylayers", solver_args=CLARABEL_ARGS), qp, w)
    assert bool((nat[4] == SOLVED).all()) and bool((ref[4] == SOLVED).all())
    assert float((nat[0] - ref[0]).abs().max()) <= 1e-5
    for name, a, r in zip(("z", "dq", "dh", "dG"), nat[:4], ref[:4]):
        err = (a - r).flatten(1).norm(dim=1) / (1e-3 + r.flatten(1).norm(dim=1))
        assert float(err.max()) <= 2e-5, (name, float(err.max()))
        assert float(err.median()) <= 1e-6, (name, float(err.median()))


# ====================================================================== (d) relaxed
def _infeasible(seed: int) -> QP:
    """n=4, m=10 with rows 0 and 1 contradictory (g·z ≤ −1 and −g·z ≤ −1)."""
    qp = random_qp(1, 4, 10, seed=seed, active_fraction=0.0).expanded()
    G, h = qp.G.clone(), qp.h.clone()
    G[:, 1] = -G[:, 0]
    h[:, :2] = -1.0
    return QP(qp.Q, qp.q, G, h)


@pytest.mark.parametrize("seed", [0, 1])
def test_relaxed_gradient_matches_finite_differences(seed):
    """The elastic solution is smooth in q; its implicit gradient is its derivative.

    (The ℓ1 weight ρ scales with ‖q‖∞, but z does not depend on ρ here: the two
    contradictory rows' penalties cancel, or one of them binds and absorbs it.)
    """
    qp = _infeasible(seed)
    q = qp.q.clone().requires_grad_(True)
    z, info = QPLayer()(QP(qp.Q, q, qp.G, qp.h))
    assert int(info.status[0]) == RELAXED
    jac = torch.stack([torch.autograd.grad(z[0, j], q, retain_graph=True)[0][0]
                       for j in range(qp.n)])
    assert torch.isfinite(jac).all()
    eps = 1e-6
    fd = torch.empty(qp.n, qp.n, dtype=torch.float64)
    for k in range(qp.n):
        dq = torch.zeros_like(qp.q)
        dq[0, k] = eps
        zp, ip = QPLayer()(QP(qp.Q, qp.q + dq, qp.G, qp.h))
        zm, im = QPLayer()(QP(qp.Q, qp.q - dq, qp.G, qp.h))
        assert int(ip.status[0]) == RELAXED and int(im.status[0]) == RELAXED
        fd[:, k] = (zp[0] - zm[0]) / (2 * eps)
    assert torch.allclose(jac, fd, atol=1e-6, rtol=1e-5), (jac - fd).abs().max()


def test_relaxed_gradcheck_q_h_G():
    """gradcheck on the elastic solution w.r.t. q, h and G (ρ held at its value)."""
    qp = _infeasible(0)
    layer = QPLayer()

    def solve(q, G, h):
        z, info = layer(QP(qp.Q, q, G, h))
        assert int(info.status[0]) == RELAXED
        return z

    inputs = tuple(x.clone().requires_grad_(True) for x in (qp.q, qp.G, qp.h))
    # fast_mode: one random direction per input instead of every coordinate.
    assert torch.autograd.gradcheck(solve, inputs, eps=1e-6, atol=1e-8, rtol=1e-6,
                                    fast_mode=True)


def test_relaxed_solutions_are_the_elastic_optima():
    """Regression: relaxed points minimise f + ρ·Σ max(0, Gz − h), none spuriously FAILED.

    Two native bugs showed here: a row the elastic solution holds exactly tight
    (t ≈ 1e-7 > tolerance, multiplier < ρ) was carried as violated, and the polish then
    accepted a point far from the optimum (objective up to 7× too high); and elastic
    solves whose last iterate had converged were flagged FAILED (the final iterate was
    never tested), as were ones that stalled with a correct active set.
    """
    cp = pytest.importorskip("cvxpy")
    import numpy as np

    B = 120
    qp = random_qp(B, 4, 10, seed=123, active_fraction=0.0).expanded()
    G, h = qp.G.clone(), qp.h.clone()
    G[:, 1] = -G[:, 0]
    h[:, :2] = -1.0
    z, info = QPLayer()(QP(qp.Q, qp.q, G, h))
    assert int((info.status == RELAXED).sum()) >= B - 2
    rho_scale = QPLayer().options.elastic_penalty
    for i in (info.status == RELAXED).nonzero().squeeze(-1).tolist():
        Q, q, Gi, hi = (x[i].numpy() for x in (qp.Q, qp.q, G, h))
        rho = rho_scale * (1 + np.abs(q).max())

        def F(x, Q=Q, q=q, Gi=Gi, hi=hi, rho=rho):
            return 0.5 * x @ Q @ x + q @ x + rho * np.maximum(Gi @ x - hi, 0).sum()

        v = cp.Variable(4)
        obj = 0.5 * cp.quad_form(v, cp.psd_wrap(Q)) + q @ v + rho * cp.sum(cp.pos(Gi @ v - hi))
        cp.Problem(cp.Minimize(obj)).solve(solver="CLARABEL", tol_gap_abs=1e-12,
                                           tol_gap_rel=1e-12, tol_feas=1e-12)
        # Clarabel is the less accurate of the two here (the native point is polished):
        # the native objective is never worse, and the points agree to Clarabel's accuracy.
        zi = z[i].numpy()
        assert F(zi) <= F(v.value) + 1e-8 * (1 + abs(F(v.value))), i
        assert np.abs(v.value - zi).max() <= 1e-5, i
