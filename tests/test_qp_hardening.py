"""Hardening of the QP layer: each test pins a defect that existed (wrong answers marked
SOLVED, NaN gradients zeroed, unclear errors, crashes on empty batches) and its fix.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bilevel import FAILED, QP, RELAXED, SOLVED, QPLayer
from bilevel.qp import problem as qp_module
from tests.qp_cases import clarabel_solve, random_qp

torch.set_num_threads(1)
F64 = torch.float64

# Every native configuration: the compiled active set (+ interior point for what it cannot
# certify), the compiled interior point alone, the batched torch interior point.
NATIVE = [dict(), dict(method="interior_point"), dict(kernel="torch")]


def box(dtype=torch.float32):
    """−10 ≤ z ≤ 10 in 2D."""
    return torch.cat([torch.eye(2), -torch.eye(2)]).to(dtype), 10 * torch.ones(4, dtype=dtype)


# ================================================================= 1. non-symmetric Q
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_non_symmetric_Q_is_rejected(dtype):
    """It was solved as its lower triangle, (−0.5, 0.5), and reported SOLVED; the optimum of
    its symmetric part is (−2/3, 2/3)."""
    G, h = box(dtype)
    Q = torch.tensor([[2.0, 1.0], [0.0, 2.0]], dtype=dtype)
    with pytest.raises(ValueError, match=r"QP\.Q must be symmetric: instance 0"):
        QP(Q, torch.tensor([1.0, -1.0], dtype=dtype), G, h)
    z, info = QPLayer()(QP(0.5 * (Q + Q.T), torch.tensor([1.0, -1.0], dtype=dtype), G, h))
    assert torch.allclose(z, torch.tensor([[-2 / 3, 2 / 3]], dtype=dtype), atol=1e-6)


def test_symmetry_tolerance_is_per_instance_and_relative():
    """A large instance does not hide a small asymmetric one; rounding-level asymmetry (the
    result of computing MMᵀ or WᵀW) passes at any scale."""
    G, h = box(F64)
    bad = torch.tensor([[2.0, 1.0], [0.0, 2.0]], dtype=F64)
    Q = torch.stack([1e8 * torch.eye(2, dtype=F64), bad])
    with pytest.raises(ValueError, match="instance 1"):
        QP(Q, torch.zeros(2, 2, dtype=F64), G, h)
    for scale in (1e-8, 1.0, 1e8):
        M = torch.randn(3, 4, 4, dtype=F64, generator=torch.Generator().manual_seed(0))
        Qs = scale * (M @ M.mT + torch.eye(4, dtype=F64))
        noise = 1e-12 * scale * torch.randn(3, 4, 4, dtype=F64)
        QP(Qs + noise, torch.zeros(3, 4, dtype=F64), torch.zeros(3, 0, 4, dtype=F64),
           torch.zeros(3, 0, dtype=F64))
        Q32 = Qs.float() @ torch.eye(4)  # float32 rounding
        QP(Q32 + 1e-7 * float(Q32.abs().max()) * torch.randn(3, 4, 4),
           torch.zeros(3, 4), torch.zeros(3, 0, 4), torch.zeros(3, 0))


def test_symmetry_check_without_the_compiled_path(monkeypatch):
    """The torch fallback (GPU tensors, no numba) applies the same test."""
    monkeypatch.setattr(qp_module, "AVAILABLE", False)
    G, h = box(F64)
    Q = torch.stack([torch.eye(2, dtype=F64), torch.tensor([[2.0, 1.0], [0.0, 2.0]], dtype=F64)])
    with pytest.raises(ValueError, match=r"QP\.Q must be symmetric: instance 1"):
        QP(Q, torch.zeros(2, 2, dtype=F64), G, h)
    QP(Q[:1], torch.zeros(2, dtype=F64), G, h)


# ============================================================= 2. NaN upstream gradients
def _leaves(qp: QP) -> list[torch.Tensor]:
    fields = [qp.Q, qp.q, qp.G, qp.h] + ([qp.A, qp.b] if qp.A is not None else [])
    return [x.detach().clone().requires_grad_(True) for x in fields]


def _grads(qp: QP, w: torch.Tensor, **options) -> tuple[list, object]:
    leaves = _leaves(qp)
    z, info = QPLayer(**options)(QP(*leaves))
    return list(torch.autograd.grad(z, leaves, w)), info


@pytest.mark.parametrize("options", NATIVE)
@pytest.mark.parametrize("p", [0, 1])
def test_nan_upstream_gradient_propagates_to_its_instance_only(options, p):
    """A NaN in one instance's upstream gradient used to give that instance zero gradients
    (silently); now they are NaN, and every other instance's are exactly as before."""
    qp = random_qp(5, 4, 8, p, seed=3).expanded()
    w = torch.randn(5, 4, dtype=F64, generator=torch.Generator().manual_seed(1))
    clean, _ = _grads(qp, torch.where(torch.arange(5)[:, None] == 2, 0.0, w), **options)
    w_nan = w.clone()
    w_nan[2, 1] = float("nan")
    got, info = _grads(qp, w_nan, **options)
    assert bool((info.status == SOLVED).all())
    for g, c in zip(got, clean):
        assert bool(torch.isnan(g[2]).all())
        keep = torch.arange(5) != 2
        assert torch.equal(g[keep], c[keep])


def test_nan_upstream_reaches_a_shared_field():
    """A field shared by the batch gets the sum over instances: NaN if any is NaN."""
    qp = random_qp(4, 3, 6, seed=5)
    Q = qp.Q[:1].clone().requires_grad_(True)
    q = qp.q.clone().requires_grad_(True)
    z, _ = QPLayer()(QP(Q, q, qp.G, qp.h))
    w = torch.ones_like(z)
    w[3, 0] = float("nan")
    gQ, gq = torch.autograd.grad(z, (Q, q), w)
    assert bool(torch.isnan(gQ).all()) and bool(torch.isnan(gq[3]).all())
    assert bool(torch.isfinite(gq[:3]).all())


def test_failed_instance_keeps_zero_gradient_unless_upstream_is_nan():
    """A FAILED instance (here: Q not convex) gets no gradient — documented — but a NaN
    upstream is still passed on, not hidden."""
    qp = random_qp(3, 3, 6, seed=2).expanded()
    Q = qp.Q.clone()
    Q[1] = -Q[1]
    bad = QP(Q, qp.q, qp.G, qp.h)
    for options in NATIVE:
        w = torch.ones(3, 3, dtype=F64)
        (gQ, gq, gG, gh), info = _grads(bad, w, **options)
        assert info.status.tolist() == [SOLVED, FAILED, SOLVED], options
        assert all(float(g[1].abs().max()) == 0.0 for g in (gQ, gq, gG, gh))
        w[1, 0] = float("nan")
        (gQ, gq, gG, gh), _ = _grads(bad, w, **options)
        assert all(bool(torch.isnan(g[1]).all()) for g in (gQ, gq, gG, gh))
        assert all(bool(torch.isfinite(g[[0, 2]]).all()) for g in (gQ, gq, gG, gh))


# ========================================================================= 3. messages
def test_float32_overflow_is_named_in_the_users_terms():
    """An action beyond float32's range: the message was 'QP.r contains NaN or inf' (a QP
    has no field r); it now names QP.least_squares' argument and says it overflowed."""
    G, h = box()
    with pytest.raises(ValueError) as err:
        QP.least_squares(torch.eye(2), torch.tensor([3.5e38, 0.0]), G, h)
    msg = str(err.value)
    assert "QP.least_squares.r contains NaN or inf (not finite)" in msg, msg
    assert "torch.float32 overflows to inf beyond ±3.4e+38" in msg, msg
    assert "index (0,)" in msg, msg
    # W and r finite, their product is not: named as the product of what was passed.
    with pytest.raises(ValueError, match=r"QP\.least_squares: q = −Wᵀr overflows torch\.float32"
                       r".*max \|W\| = 10, max \|r\| = 1e\+38"):
        QP.least_squares(10 * torch.eye(2), torch.tensor([1e38, 0.0]), G, h)
    # A float64 value cast to float32 in a QP field.
    with pytest.raises(ValueError, match=r"QP\.q contains NaN or inf .* overflows"):
        QP(torch.eye(2), torch.tensor([1e39, 0.0], dtype=F64).float(), G, h)


@pytest.mark.parametrize("options", NATIVE)
@pytest.mark.parametrize("gradient", ["implicit", "detached"])
@pytest.mark.parametrize("p", [0, 1])
def test_empty_batch(options, gradient, p):
    """B = 0 used to fail in the interior point (max() of an empty tensor)."""
    qp = random_qp(0, 4, 6, p)
    leaves = _leaves(qp)
    z, info = QPLayer(gradient=gradient, **options)(QP(*leaves))
    assert z.shape == (0, 4) and z.dtype == F64
    assert info.status.shape == (0,) and info.duals.shape == (0, 6)
    assert info.active.shape == (0, 6) and info.counts() == {
        "solved": 0, "infeasible_relaxed": 0, "failed": 0}
    if gradient == "implicit":
        grads = torch.autograd.grad(z.sum(), leaves)
        assert all(g.shape == x.shape and float(g.abs().sum()) == 0 for g, x in
                   zip(grads, leaves))


def test_empty_batch_with_shared_fields():
    """An unbatched Q with a batch of 0 targets: the batch size is 0 (it was computed as
    max(sizes) = 1, and expanding a batch of 0 to 1 raised)."""
    G, h = box(F64)
    Q = torch.eye(2, dtype=F64).requires_grad_(True)
    q = torch.zeros(0, 2, dtype=F64)
    qp = QP(Q, q, G, h)
    assert qp.batch_size == 0
    z, info = QPLayer()(qp)
    assert z.shape == (0, 2)
    (gQ,) = torch.autograd.grad(z.sum(), Q)
    assert gQ.shape == (2, 2) and float(gQ.abs().sum()) == 0.0


@pytest.mark.parametrize("gradient", ["implicit", "detached"])
def test_empty_batch_cvxpylayers(gradient):
    pytest.importorskip("cvxpylayers")
    qp = random_qp(0, 3, 5)
    q = qp.q.clone().requires_grad_(True)
    z, info = QPLayer("cvxpylayers", gradient)(QP(qp.Q, q, qp.G, qp.h))
    assert z.shape == (0, 3) and info.status.shape == (0,)
    if gradient == "implicit":
        (gq,) = torch.autograd.grad(z.sum(), q)
        assert gq.shape == (0, 3)


def test_mixed_dtypes_are_a_value_error_naming_fields_and_dtypes():
    """Rejected, not promoted (promotion would change the output and gradient dtypes
    silently); still a TypeError too, as before."""
    G, h = box()
    with pytest.raises(ValueError) as err:
        QP(torch.eye(2), torch.zeros(2, dtype=F64), G, h)
    assert isinstance(err.value, TypeError)
    msg = str(err.value)
    assert "Q, G, h: torch.float32" in msg and "q: torch.float64" in msg, msg
    with pytest.raises(ValueError, match=r"QP\.least_squares fields must share one dtype.*"
                                         r"r: torch\.float64"):
        QP.least_squares(torch.eye(2), torch.zeros(2, dtype=F64), G, h)


def test_mixed_devices_are_a_value_error_naming_fields_and_devices():
    """Checked before any pass over the data (a 'meta' tensor stands in for a GPU one)."""
    G, h = box()
    with pytest.raises(ValueError, match=r"QP fields must share one device, got Q, q, G: cpu; "
                                         r"h: meta"):
        QP(torch.eye(2), torch.zeros(2), G, torch.empty(4, device="meta"))


def test_no_variables_is_a_value_error():
    with pytest.raises(ValueError, match="at least one variable"):
        QP(torch.zeros(0, 0), torch.zeros(0), torch.zeros(3, 0), torch.zeros(3))


# ================================================ 4. what the fuzzer found (tests/test_qp_fuzz.py)
def _scaled(qp: QP, obj: float, rows: float, var: float) -> QP:
    """The same QP in other units: objective × obj, rows × rows, z = var · z'."""
    e = qp.expanded()
    return QP(e.Q * obj / var**2, e.q * obj / var, e.G * rows / var, e.h * rows)


@pytest.mark.parametrize("options", NATIVE)
@pytest.mark.parametrize("units", [(1e8, 1e-8, 1.0), (1e-8, 1.0, 1e-4), (1.0, 1e8, 1e4)])
def test_answers_do_not_depend_on_units(options, units):
    """Tolerances with an absolute floor (1 + |h|, 1 + |q|) passed points that are far from
    the solution at other scales: rows at 1e-8 were violated by ~100 % of their size and
    reported SOLVED, and contradictory rows were SOLVED. (The ℓ1 relaxation itself is not
    unit-free — ρ = elastic_penalty · (1 + ‖q‖∞) — so infeasible instances are RELAXED at
    unit scale and RELAXED or FAILED in other units, never SOLVED.)"""
    qp = random_qp(40, 5, 12, seed=8).expanded()
    G, h = qp.G.clone(), qp.h.clone()
    G[:4, 1] = -G[:4, 0]  # four infeasible instances
    h[:4, :2] = -1.0
    qp = QP(qp.Q, qp.q, G, h)
    z0, info0 = QPLayer(**options)(qp)
    obj, rows, var = units
    z, info = QPLayer(**options)(_scaled(qp, obj, rows, var))
    assert bool((info0.status[:4] == RELAXED).all()) and not bool((info.status[:4] == SOLVED).any())
    assert bool((info.status[4:] == SOLVED).all()), info.status[4:]
    err = ((z[4:] / var - z0[4:]).abs().amax(-1) / (1 + z0[4:].abs().amax(-1))).max()
    assert float(err) <= 1e-8, float(err)


@pytest.mark.parametrize("options", NATIVE)
def test_non_convex_Q_is_failed_not_solved(options):
    """The interior point converged to a KKT point of a non-convex instance (a saddle, not
    a minimiser) and it was reported SOLVED."""
    G, h = box(F64)
    Q = torch.tensor([[[2.0, 0.0], [0.0, 1.0]], [[1.0, 0.0], [0.0, -1.0]]], dtype=F64)
    z, info = QPLayer(**options)(QP(Q, torch.tensor([[1.0, 1.0], [0.5, 0.0]], dtype=F64),
                                    G, h))
    assert info.status.tolist() == [SOLVED, FAILED]
    assert bool(torch.isfinite(z).all())


def test_redundant_equality_rows_are_solved():
    """A repeated equality row made the interior point's Schur complement singular."""
    qp = random_qp(20, 5, 10, 2, seed=4).expanded()
    A = torch.cat([qp.A, 2 * qp.A[:, :1]], 1)  # row 0 again, doubled
    b = torch.cat([qp.b, 2 * qp.b[:, :1]], 1)
    z, info = QPLayer()(QP(qp.Q, qp.q, qp.G, qp.h, A, b))
    assert bool((info.status == SOLVED).all())
    z0, _ = QPLayer()(qp)
    assert torch.allclose(z, z0, atol=1e-8, rtol=0)
    # and an inconsistent copy (a·z = b, a·z = b + 1) is not SOLVED
    b_bad = torch.cat([qp.b, qp.b[:, :1] + 1], 1)
    A_bad = torch.cat([qp.A, qp.A[:, :1]], 1)
    _, info = QPLayer()(QP(qp.Q, qp.q, qp.G, qp.h, A_bad, b_bad))
    assert not bool((info.status == SOLVED).any())


def test_degenerate_vertex_multipliers_certify():
    """At over-determined vertices the interior point's multipliers missed stationarity by
    up to 2e-6 relative while the instance was SOLVED; they are now the NNLS multipliers
    of the polished point, and SOLVED means a KKT certificate."""
    qp = random_qp(300, 5, 24, seed=11, active_fraction=0.3)
    z, info = QPLayer(method="interior_point")(qp)
    assert bool((info.status == SOLVED).all())
    e = qp.expanded()
    r = (e.Q @ z[..., None])[..., 0] + e.q + (e.G.mT @ info.duals[..., None])[..., 0]
    scale = (e.G.abs().mT @ info.duals[..., None])[..., 0].amax(-1) + e.q.abs().amax(-1)
    assert float((r.abs().amax(-1) / scale).max()) <= 1e-8
    for i in range(0, 300, 60):
        zr, _, _ = clarabel_solve(qp, i)
        assert np.abs(zr - z[i].numpy()).max() <= 1e-8


def test_float32_output_stays_finite():
    """An unbounded direction (singular Q) gave |z| ≈ 1e40 in float64 for a FAILED
    instance, inf once cast to float32; it is now 0 (FAILED)."""
    Q = torch.diag(torch.tensor([1.0, 0.0]))
    q = torch.tensor([0.0, -1e30])
    G, h = torch.tensor([[1.0, 0.0]]), torch.tensor([1.0])
    z, info = QPLayer()(QP(Q, q, G, h))
    assert bool(torch.isfinite(z).all()) and int(info.status[0]) == FAILED


# ============================================= 4. residuals of every status (issue 28)
def _true_residuals(qp: QP, z, lam):
    """What QPInfo documents: the largest Euclidean distance of z from a row's half-space,
    (g_j·z − h_j)₊ / ‖g_j‖₂ over every row, and ‖Qz + q + Gᵀλ‖∞."""
    e = qp.expanded()
    gap = (e.G @ z.unsqueeze(-1)).squeeze(-1) - e.h
    primal = (gap.clamp_min(0) / e.G.norm(dim=-1)).amax(-1)
    dual = ((e.Q @ z.unsqueeze(-1)).squeeze(-1) + e.q
            + (e.G.mT @ lam.unsqueeze(-1)).squeeze(-1)).abs().amax(-1)
    return primal, dual


@pytest.mark.parametrize("options", NATIVE)
def test_relaxed_instance_reports_its_true_residuals(options):
    """An infeasible QP (rows z₀ ≤ −1 and −z₀ ≤ −1) came back RELAXED with primal_residual
    0.0 while z violated a row by 2: the rows the elastic solution carries as violated were
    left out. Every row counts now, and the dual residual is that of the returned λ."""
    Q = torch.eye(2, dtype=F64)
    q = torch.tensor([-3.0, 0.5], dtype=F64)
    G = torch.tensor([[1.0, 0], [-1, 0], [0, 1], [0, -1]], dtype=F64)
    h = torch.tensor([-1.0, -1, 1, 1], dtype=F64)
    qp = QP(Q, q, G, h)
    z, info = QPLayer(**options)(qp)
    assert info.status.tolist() == [RELAXED]
    assert torch.allclose(z, torch.tensor([[1.0, -0.5]], dtype=F64), atol=1e-9)
    primal, dual = _true_residuals(qp, z, info.duals)
    assert abs(float(info.primal_residual[0]) - 2.0) <= 1e-9
    assert abs(float(info.primal_residual[0]) - float(primal[0])) <= 1e-12
    assert abs(float(info.dual_residual[0]) - float(dual[0])) <= 1e-9 * (1 + float(dual[0]))


@pytest.mark.parametrize("options", NATIVE)
def test_a_row_scaled_by_1e100_is_solved_and_its_residual_is_in_units_of_z(options):
    """Row scaled by 1e100 (z₀ ≤ 1e-100 written as 1e100·z₀ ≤ 1): SOLVED with z₀ ≈ 1.8e-22,
    1.8e78 outside the row in its own units, and primal_residual 1.8e78. The returned point
    is now feasible in the row's own units, and the residual is a distance in z's units
    (a row's scale does not change it)."""
    G = torch.tensor([[1e100, 0], [-1e100, 0], [0, 1], [0, -1]], dtype=F64)
    h = torch.ones(4, dtype=F64)
    qp = QP(torch.eye(2, dtype=F64), torch.tensor([-3.0, 0.5], dtype=F64), G, h)
    z, info = QPLayer(**options)(qp)
    assert info.status.tolist() == [SOLVED]
    gap = G @ z[0] - h
    assert float(gap.max()) <= 1e-12, gap  # in the row's units
    assert abs(float(z[0, 0])) <= 1e-100 * (1 + 1e-12) and abs(float(z[0, 1]) + 0.5) <= 1e-12
    assert float(info.primal_residual[0]) <= 1e-112
    primal, _ = _true_residuals(qp, z, info.duals)
    assert float(info.primal_residual[0]) == pytest.approx(float(primal[0]), abs=1e-120)


def test_float16_and_bfloat16_are_solved_in_float64_and_the_message_says_so():
    """float16 / bfloat16 data were accepted (and solved correctly) while the error for an
    integer field said only float32 and float64 are: the message now lists what is taken."""
    qp = random_qp(6, 3, 8, seed=5)
    z64, info64 = QPLayer()(qp)
    for dtype in (torch.float16, torch.bfloat16):
        cast = QP(*(x.to(dtype) for x in (qp.Q, qp.q, qp.G, qp.h)))
        z, info = QPLayer()(cast)
        assert z.dtype == dtype and info.duals.dtype == dtype
        wide, _ = QPLayer()(QP(*(x.to(dtype).double() for x in (qp.Q, qp.q, qp.G, qp.h))))
        solved = info.status == SOLVED
        assert bool(solved.any())
        assert torch.equal(z[solved], wide.to(dtype)[solved])  # the float64 answer, rounded
    with pytest.raises(TypeError, match=r"QP\.q must be a floating-point tensor \(float64, "
                                        r"float32, float16 or bfloat16\), got torch\.int64"):
        QP(qp.Q, qp.q.long(), qp.G, qp.h)
