"""The native QP backend against an independent reference (cvxpy + Clarabel).

Both native methods are checked: the default (compiled dual active set on CPU, handing
what it cannot certify to the interior point) and the interior point alone.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bilevel import QP, RELAXED, SOLVED, QPLayer
from bilevel._numba import AVAILABLE
from bilevel.qp.options import NativeOptions
from tests.qp_cases import clarabel_solve, random_qp

# (batch, n, m, p): the DQCT size first, then larger ones; 1200 instances in all.
SIZES = [(600, 5, 24, 0), (200, 5, 30, 0), (200, 12, 40, 2), (200, 20, 60, 4)]
METHODS = ["auto", "interior_point"]
_REFERENCE: dict[tuple, np.ndarray] = {}


def _reference(qp: QP, key: tuple) -> np.ndarray:
    """Clarabel solutions of every instance, computed once per problem set."""
    if key not in _REFERENCE:
        sols = []
        for i in range(qp.batch_size):
            zr, _, status = clarabel_solve(qp, i)
            assert status == "optimal"
            sols.append(zr)
        _REFERENCE[key] = np.stack(sols)
    return _REFERENCE[key]


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("batch,n,m,p", SIZES)
def test_matches_clarabel_instance_by_instance(batch, n, m, p, method):
    qp = random_qp(batch, n, m, p, seed=n * 100 + m, active_fraction=0.1)
    z, info = QPLayer("native", method=method)(qp)
    assert bool((info.status == SOLVED).all())
    worst = float(np.abs(_reference(qp, (batch, n, m, p)) - z.numpy()).max())
    assert worst <= 1e-8, worst
    assert float(info.primal_residual.max()) <= 1e-10
    # Stationarity is exact where the binding set is non-degenerate; at over-determined
    # vertices the multipliers (not unique there) come from the interior point.
    assert float(info.dual_residual.median()) <= 1e-12
    assert float(info.dual_residual.max()) <= 1e-4
    # Complementarity and dual feasibility of the reported multipliers.
    slack = (qp.h - (qp.G @ z.unsqueeze(-1)).squeeze(-1))
    assert float(info.duals.min()) >= 0.0
    assert float((info.duals * slack).abs().max()) <= 1e-8


@pytest.mark.parametrize("method", METHODS)
def test_heavily_degenerate_vertices(method):
    """A third of the rows pass through one vertex: multipliers are far from unique."""
    qp = random_qp(300, 5, 24, seed=11, active_fraction=0.3)
    z, info = QPLayer("native", method=method)(qp)
    assert bool((info.status == SOLVED).all())
    worst = float(np.abs(_reference(qp, ("degenerate",)) - z.numpy()).max())
    # The interior point's binding guess at these vertices limits it to ≈1e-6; the
    # active-set method keeps a linearly independent working set and is exact.
    assert worst <= (1e-6 if method == "interior_point" else 1e-8), worst
    assert float(info.primal_residual.max()) <= 1e-9


def _box_projection(y: torch.Tensor, lo: float, hi: float) -> QP:
    n = y.shape[-1]
    eye = torch.eye(n, dtype=y.dtype)
    G = torch.cat([eye, -eye])
    h = torch.cat([torch.full((n,), hi), torch.full((n,), -lo)]).to(y.dtype)
    return QP.least_squares(eye, y, G, h)


@pytest.mark.parametrize("method", METHODS)
def test_weakly_active_and_degenerate_rows(method):
    """Targets exactly on a face (tight with λ = 0), duplicated rows, over-determined vertex."""
    y = torch.tensor([[1.0, 0.2, -3.0], [1.0, 1.0, 1.0], [0.5, -1.0, 2.0]], dtype=torch.float64)
    z, info = QPLayer(method=method)(_box_projection(y, -1.0, 1.0))
    assert torch.allclose(z, y.clamp(-1, 1), atol=1e-12, rtol=0)
    assert bool((info.status == SOLVED).all())
    # Duplicated and redundant rows: three constraints through the optimum in 2D.
    G = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]], dtype=torch.float64)
    h = torch.tensor([0.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    target = torch.tensor([[2.0, 3.0], [-1.0, 2.0], [1.0, -5.0]], dtype=torch.float64)
    qp = QP.least_squares(torch.eye(2, dtype=torch.float64), target, G, h)
    z, info = QPLayer(method=method)(qp)
    for i in range(3):
        zr, _, _ = clarabel_solve(qp, i)
        assert np.abs(zr - z[i].numpy()).max() <= 1e-8
    assert bool((info.status == SOLVED).all())


def test_float32_is_accurate_to_single_precision():
    qp64 = random_qp(256, 5, 24, seed=3, active_fraction=0.1)
    qp32 = QP(*(x.float() for x in (qp64.Q, qp64.q, qp64.G, qp64.h)))
    z64, _ = QPLayer()(qp64)
    z32, info = QPLayer()(qp32)
    assert z32.dtype == torch.float32
    ok = info.status == SOLVED
    assert float(ok.double().mean()) >= 0.98
    assert float((z32.double() - z64)[ok].abs().max()) <= 1e-4


@pytest.mark.parametrize("method", METHODS)
def test_infeasible_instances_are_relaxed_and_do_not_poison_the_batch(method):
    qp = random_qp(64, 5, 24, seed=7).expanded()
    G, h = qp.G.clone(), qp.h.clone()
    bad = torch.tensor([3, 10, 50])
    # Rows 0 and 1 become  g·z ≤ -1  and  -g·z ≤ -1: contradictory.
    G[bad, 1] = -G[bad, 0]
    h[bad, 0] = -1.0
    h[bad, 1] = -1.0
    broken = QP(qp.Q, qp.q, G, h)
    z, info = QPLayer(method=method)(broken)
    z_ok, _ = QPLayer(method=method)(qp)
    good = torch.ones(64, dtype=torch.bool)
    good[bad] = False
    assert bool((info.status[bad] == RELAXED).all())
    assert bool((info.status[good] == SOLVED).all())
    assert torch.isfinite(z).all()
    # Untouched instances are exactly what they are alone.
    keep = good.nonzero().squeeze(-1)
    untouched = keep[~torch.isin(keep, bad)]
    zi, _ = QPLayer(method=method)(
        QP(qp.Q[untouched], qp.q[untouched], G[untouched], h[untouched]))
    assert torch.allclose(zi, z[untouched], atol=1e-10, rtol=0)
    del z_ok
    # The relaxed point solves the elastic problem  min f(z) + rho * sum(max(0, Gz - h)).
    import cvxpy as cp

    rho_scale = NativeOptions().elastic_penalty
    for i in bad.tolist():
        Q, q, Gi, hi = (x[i].numpy() for x in (qp.Q, qp.q, G, h))
        rho = rho_scale * (1 + np.abs(q).max())
        v = cp.Variable(5)
        obj = 0.5 * cp.quad_form(v, cp.psd_wrap(Q)) + q @ v + rho * cp.sum(cp.pos(Gi @ v - hi))
        cp.Problem(cp.Minimize(obj)).solve(solver="CLARABEL", tol_gap_abs=1e-12,
                                           tol_gap_rel=1e-12, tol_feas=1e-12)
        assert np.abs(v.value - z[i].numpy()).max() <= 1e-6


def test_gradients_are_finite_for_relaxed_instances():
    qp = random_qp(8, 5, 24, seed=9).expanded()
    G, h = qp.G.clone(), qp.h.clone()
    G[0, 1] = -G[0, 0]
    h[0, :2] = -1.0
    q = qp.q.clone().requires_grad_(True)
    z, info = QPLayer()(QP(qp.Q, q, G, h))
    z.sum().backward()
    assert info.status[0] == RELAXED
    assert torch.isfinite(q.grad).all()


def test_equality_only_and_unconstrained():
    Q = torch.eye(3, dtype=torch.float64) * 2
    q = torch.tensor([[2.0, -4.0, 0.0]], dtype=torch.float64)
    G = torch.zeros(1, 0, 3, dtype=torch.float64)
    h = torch.zeros(1, 0, dtype=torch.float64)
    z, info = QPLayer()(QP(Q, q, G, h))
    assert torch.allclose(z, torch.tensor([[-1.0, 2.0, 0.0]], dtype=torch.float64))
    A = torch.tensor([[[1.0, 1.0, 1.0]]], dtype=torch.float64)
    b = torch.tensor([[3.0]], dtype=torch.float64)
    z, info = QPLayer()(QP(Q, q, G, h, A, b))
    assert abs(float(z.sum()) - 3.0) <= 1e-12
    assert bool((info.status == SOLVED).all())


def test_compiled_kernel_matches_the_torch_interior_point():
    """The numba interior point is the same algorithm: identical solutions after polish."""
    if not AVAILABLE:
        pytest.skip("numba not importable")
    qp = random_qp(300, 5, 24, seed=21, active_fraction=0.1).expanded()
    G, h = qp.G.clone(), qp.h.clone()
    G[:5, 1] = -G[:5, 0]  # five infeasible instances: the elastic path runs too
    h[:5, :2] = -1.0
    qp = QP(qp.Q, qp.q, G, h)
    zt, it = QPLayer(kernel="torch")(qp)
    zn, inn = QPLayer(kernel="numba", method="interior_point")(qp)
    assert torch.equal(it.status, inn.status)
    assert bool((inn.status[:5] == RELAXED).all())
    assert float((zt - zn).abs().max()) <= 1e-9
    assert torch.equal(it.iterations[5:], inn.iterations[5:])


def test_kernel_option_is_validated():
    with pytest.raises(ValueError, match="kernel"):
        QPLayer(kernel="cuda-magic")
    with pytest.raises(ValueError, match="method"):
        QPLayer(method="simplex")


def test_active_set_certifies_feasible_instances_and_hands_off_the_rest():
    """Feasible instances stay in the compiled active-set path (its factors are kept for
    the backward pass); infeasible ones go to the interior point's elastic relaxation and
    come back identical to what the interior point alone returns."""
    from bilevel.qp import native

    if not AVAILABLE:
        pytest.skip("numba not importable")
    qp = random_qp(200, 5, 24, seed=31, active_fraction=0.1).expanded()
    G, h = qp.G.clone(), qp.h.clone()
    G[:7, 1] = -G[:7, 0]
    h[:7, :2] = -1.0
    qp = QP(qp.Q, qp.q, G, h)
    sol = native.solve(qp, NativeOptions())
    assert sol.compiled and sol.factors is not None
    assert not sol.factors.valid[:7].any() and sol.factors.valid[7:].all()
    assert bool((sol.info.status[:7] == RELAXED).all())
    ipm = native.solve(qp, NativeOptions(method="interior_point"))
    assert torch.equal(sol.info.status, ipm.info.status)
    assert float((sol.z[:7] - ipm.z[:7]).abs().max()) == 0.0
    assert float((sol.z - ipm.z).abs().max()) <= 1e-8
    # The reported residuals are those of the returned points (distances from the rows).
    slack = (qp.G @ sol.z.unsqueeze(-1)).squeeze(-1) - qp.h
    distance = (slack.clamp_min(0) / qp.G.norm(dim=-1)).amax(-1)
    assert torch.allclose(sol.info.primal_residual, distance, atol=1e-14, rtol=1e-12)
    assert bool((sol.info.primal_residual[:7] > 0.1).all())  # the relaxed ones
    assert float(sol.info.dual_residual[7:].max()) <= 1e-12
