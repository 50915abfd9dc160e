"""Input validation of ``QP`` and ``QPLayer``, and per-instance failure handling.

Every error names the offending field (and its shape, for shape errors), so a lower-level
builder that hands over a bad tensor is told which one.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from bilevel import FAILED, QP, RELAXED, SOLVED, QPLayer

torch.set_num_threads(1)

B, N, M, P = 3, 4, 6, 2


def fields(dtype=torch.float64) -> dict[str, torch.Tensor]:
    """A valid, feasible batched QP (z = 0 is strictly feasible) as a dict of fields."""
    g = torch.Generator().manual_seed(0)
    Mx = torch.randn(B, N, N, generator=g, dtype=dtype)
    return dict(
        Q=Mx @ Mx.mT + torch.eye(N, dtype=dtype),
        q=torch.randn(B, N, generator=g, dtype=dtype),
        G=torch.randn(B, M, N, generator=g, dtype=dtype),
        h=torch.rand(B, M, generator=g, dtype=dtype) + 0.5,
        A=torch.randn(B, P, N, generator=g, dtype=dtype),
        b=torch.zeros(B, P, dtype=dtype),
    )


def test_valid_data_is_accepted():
    qp = QP(**fields())
    assert (qp.batch_size, qp.n, qp.m, qp.p) == (B, N, M, P)
    z, info = QPLayer()(qp)
    assert bool((info.status == SOLVED).all())


# ============================================================================ finiteness
@pytest.mark.parametrize("name", ["Q", "q", "G", "h", "A", "b"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")])
def test_non_finite_field_is_named(name, bad):
    f = fields()
    f[name] = f[name].clone()
    f[name].view(-1)[1] = bad
    with pytest.raises(ValueError, match=rf"QP\.{name} contains NaN or inf"):
        QP(**f)


@pytest.mark.parametrize("name", ["W", "r"])
def test_non_finite_least_squares_input_is_named(name):
    args = dict(W=torch.eye(N, dtype=torch.float64), r=torch.zeros(B, N, dtype=torch.float64))
    args[name] = args[name].clone()
    args[name].view(-1)[0] = float("nan")
    # Named as passed to QP.least_squares (a QP has no field W or r).
    with pytest.raises(ValueError, match=rf"QP\.least_squares\.{name} contains NaN or inf"):
        QP.least_squares(args["W"], args["r"], fields()["G"], fields()["h"])


# ================================================================================ shapes
SHAPE_CASES = [
    ("q", (B, N + 1)),  # wrong n
    ("q", (B, 1, N)),  # too many dims
    ("Q", (B, N, N + 1)),  # not square
    ("Q", (N,)),  # too few dims
    ("G", (B, M, N - 1)),  # wrong n
    ("h", (B, M + 2)),  # does not match G's rows
    ("A", (B, P, N + 2)),  # wrong n
    ("b", (B, P + 1)),  # does not match A's rows
]


@pytest.mark.parametrize("name,shape", SHAPE_CASES)
def test_misshaped_field_is_named_with_its_shape(name, shape):
    f = fields()
    f[name] = torch.zeros(shape, dtype=torch.float64)
    with pytest.raises(ValueError) as err:
        QP(**f)
    msg = str(err.value)
    assert f"QP.{name}" in msg, msg
    assert str(tuple(shape)) in msg, msg


def test_least_squares_target_shape_is_named():
    W = torch.eye(N, dtype=torch.float64)
    r = torch.zeros(B, N + 1, dtype=torch.float64)
    with pytest.raises(ValueError,
                       match=re.escape(f"QP.least_squares.r has shape {(B, N + 1)}")):
        QP.least_squares(W, r, fields()["G"], fields()["h"])


def test_batch_sizes_must_broadcast():
    f = fields()
    f["q"] = torch.zeros(B + 1, N, dtype=torch.float64)
    with pytest.raises(ValueError, match="batch sizes do not broadcast"):
        QP(**f)


def test_A_and_b_come_together():
    f = fields()
    with pytest.raises(ValueError, match=r"QP\.A and QP\.b"):
        QP(f["Q"], f["q"], f["G"], f["h"], A=f["A"])
    with pytest.raises(ValueError, match=r"QP\.A and QP\.b"):
        QP(f["Q"], f["q"], f["G"], f["h"], b=f["b"])


# ================================================================================ types
@pytest.mark.parametrize("name", ["Q", "q", "G", "h", "A", "b"])
def test_mixed_dtypes_raise_type_error(name):
    f = fields()
    f[name] = f[name].float()
    with pytest.raises(TypeError, match="share one dtype"):
        QP(**f)


@pytest.mark.parametrize("name", ["q", "h"])
def test_integer_dtype_is_named(name):
    f = fields()
    f[name] = f[name].round().long()
    with pytest.raises(TypeError, match=rf"QP\.{name} must be a floating-point tensor"):
        QP(**f)


@pytest.mark.parametrize("name", ["Q", "q", "G", "h", "A", "b"])
@pytest.mark.parametrize("convert", [lambda x: x.numpy(), lambda x: x.tolist()])
def test_non_tensor_field_is_named(name, convert):
    f = fields()
    f[name] = convert(f[name])
    with pytest.raises(TypeError, match=rf"QP\.{name} must be a torch\.Tensor"):
        QP(**f)


def test_layer_wants_a_qp():
    with pytest.raises(TypeError, match="bilevel.QP"):
        QPLayer()(fields())
    with pytest.raises(TypeError, match="bilevel.QP"):
        QPLayer()(np.zeros(3))


# ================================================================================ layer
def test_unknown_backend_lists_the_valid_ones():
    with pytest.raises(ValueError, match="gurobi") as err:
        QPLayer("gurobi")
    assert "native" in str(err.value) and "cvxpylayers" in str(err.value)


def test_unknown_gradient_lists_the_valid_ones():
    with pytest.raises(ValueError, match="finite_differences") as err:
        QPLayer("native", "finite_differences")
    assert "implicit" in str(err.value) and "detached" in str(err.value)


@pytest.mark.parametrize("kwargs", [dict(solver="CLARABEL"), dict(solver_args={"eps": 1e-9})])
def test_solver_options_are_for_cvxpylayers_only(kwargs):
    with pytest.raises(ValueError, match="cvxpylayers"):
        QPLayer("native", **kwargs)


def test_unknown_native_option_is_rejected():
    with pytest.raises(TypeError):
        QPLayer("native", max_iterations=10)


# ============================================================ one bad instance in a batch
def _batch_with_one_infeasible(bad: int = 1) -> QP:
    f = fields()
    G, h = f["G"].clone(), f["h"].clone()
    G[bad, 1] = -G[bad, 0]  # g·z ≤ −1 and −g·z ≤ −1: contradictory
    h[bad, :2] = -1.0
    return QP(f["Q"], f["q"], G, h)


def test_native_flags_the_infeasible_instance_relaxed():
    qp = _batch_with_one_infeasible()
    q = qp.q.clone().requires_grad_(True)
    z, info = QPLayer("native")(QP(qp.Q, q, qp.G, qp.h))
    assert info.status.tolist() == [SOLVED, RELAXED, SOLVED]
    assert info.counts() == {"solved": 2, "infeasible_relaxed": 1, "failed": 0}
    assert torch.isfinite(z).all()
    z.sum().backward()
    assert torch.isfinite(q.grad).all()


def test_cvxpylayers_flags_the_infeasible_instance_failed():
    pytest.importorskip("cvxpylayers")
    qp = _batch_with_one_infeasible()
    q = qp.q.clone().requires_grad_(True)
    z, info = QPLayer("cvxpylayers")(QP(qp.Q, q, qp.G, qp.h))
    assert info.status.tolist() == [SOLVED, FAILED, SOLVED]
    assert torch.isfinite(z).all()
    z.sum().backward()
    assert torch.isfinite(q.grad).all()
    assert float(q.grad[1].abs().max()) == 0.0  # a failed instance gets no gradient
    # The good instances agree with the native backend (to the default solver's ≈1e-4).
    zn, _ = QPLayer("native")(qp)
    assert torch.allclose(z[[0, 2]], zn[[0, 2]], atol=1e-3, rtol=0)


def test_cvxpylayers_misconfiguration_is_an_error_not_a_batch_of_failures():
    """A bad solver option fails every instance: that must raise, not return zeros."""
    import torch

    from bilevel import QP, QPLayer

    qp = QP.least_squares(torch.eye(2, dtype=torch.float64), torch.ones(3, 2, dtype=torch.float64),
                          torch.eye(2, dtype=torch.float64), torch.ones(2, dtype=torch.float64))
    layer = QPLayer("cvxpylayers", solver_args={"no_such_option_xyz": 1})
    with pytest.raises(RuntimeError, match="every instance"):
        layer(qp)
