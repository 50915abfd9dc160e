"""The validated-once fast path (issue 13): ``QP(..., check_values=False)`` and the acrl
facet builder that uses it give the same z and gradients as the default path, to the bit;
the default path still rejects NaN/inf naming the field, and the opt-in keeps the
structural checks."""

from __future__ import annotations

import pytest
import torch

from acrl.tasks import make_task
from bilevel import FAILED, QP, SOLVED, QPLayer
from tests.qp_cases import random_qp

torch.set_num_threads(1)


def _solve(fields: list[torch.Tensor], check_values: bool, gradient: str = "implicit"):
    leaves = [x.detach().clone().requires_grad_(True) for x in fields]
    z, info = QPLayer("native", gradient)(QP(*leaves, check_values=check_values))
    if gradient == "implicit":
        (z * torch.linspace(-1.0, 2.0, z.shape[-1], dtype=z.dtype)).sum().backward()
    return z.detach(), info, [x.grad for x in leaves]


@pytest.mark.parametrize("batch", [1, 16, 64])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_check_values_false_gives_the_same_z_and_gradients(batch, dtype):
    qp = random_qp(batch, 5, 24, seed=batch, dtype=dtype)
    for shared_Q in (False, True):  # a Q (and h) broadcast over the batch, as builders do
        Q, h = (qp.Q[:1], qp.h[:1]) if shared_Q else (qp.Q, qp.h)
        fields = [Q, qp.q, qp.G, h]
        z0, info0, g0 = _solve(fields, True)
        z1, info1, g1 = _solve(fields, False)
        assert torch.equal(z0, z1)
        assert torch.equal(info0.status, info1.status)
        assert torch.equal(info0.duals, info1.duals)
        for a, b in zip(g0, g1):
            assert torch.equal(a, b)
        zd, _, _ = _solve(fields, False, "detached")
        assert torch.equal(zd, z0)


def test_default_path_still_rejects_nan_and_inf():
    qp = random_qp(4, 3, 6)
    for name, bad in (("q", float("nan")), ("G", float("inf")), ("h", float("nan"))):
        fields = {"Q": qp.Q, "q": qp.q.clone(), "G": qp.G.clone(), "h": qp.h.clone()}
        fields[name].view(-1)[1] = bad
        with pytest.raises(ValueError, match=rf"QP\.{name} contains NaN or inf"):
            QP(**fields)


def test_check_values_false_keeps_the_structural_checks():
    qp = random_qp(4, 3, 6)
    with pytest.raises(ValueError, match=r"QP\.q has shape"):
        QP(qp.Q, qp.q[:, :2], qp.G, qp.h, check_values=False)
    with pytest.raises(ValueError, match=r"QP\.h has shape"):
        QP(qp.Q, qp.q, qp.G, qp.h[:, :5], check_values=False)
    with pytest.raises(TypeError, match="share one dtype"):
        QP(qp.Q, qp.q.float(), qp.G, qp.h, check_values=False)
    with pytest.raises(ValueError, match="batch sizes do not broadcast"):
        QP(qp.Q, qp.q[:2], qp.G, qp.h, check_values=False)
    with pytest.raises(TypeError):
        QP(qp.Q, qp.q, qp.G, qp.h, None, None, False)  # keyword only
    # what it skips: the passes over the values (a NaN reaches the solver unnamed)
    q = qp.q.clone()
    q[0, 0] = float("nan")
    QP(qp.Q, q, qp.G, qp.h, check_values=False)


def test_expanded_views():
    qp = random_qp(5, 3, 6)
    shared = QP(qp.Q[:1], qp.q, qp.G, qp.h[:1])
    ex = shared.expanded()
    assert ex.Q.shape == (5, 3, 3) and ex.h.shape == (5, 6) and ex.Q.stride(0) == 0
    assert ex.q is shared.q and ex.G is shared.G  # already of the batch size
    assert torch.equal(ex.Q, qp.Q[:1].expand(5, -1, -1))


def _reference_builder(task_name: str):
    """The builder as it was before the fast path: G = base + S·w, q = −y, fully validated."""
    import itertools

    if task_name == "hc_o":
        n, bound = 6, 20.0
        signs = torch.tensor(list(itertools.product((1.0, -1.0), repeat=n)), dtype=torch.float64)
    else:
        n, bound = 3, 10.0
        signs = torch.tensor([s for s in itertools.product((1.0, 0.0), repeat=n) if any(s)],
                             dtype=torch.float64)
    eye = torch.eye(n, dtype=torch.float64)
    base = torch.cat([torch.zeros_like(signs), eye, -eye]).unsqueeze(0)
    S = torch.cat([signs, torch.zeros(2 * n, n, dtype=torch.float64)]).unsqueeze(0)
    h = torch.cat([torch.full((signs.shape[0],), bound, dtype=torch.float64),
                   torch.ones(2 * n, dtype=torch.float64)])

    def lower(y, w):
        return QP(eye, -y.to(torch.float64), base + S * w.to(torch.float64).unsqueeze(1), h)

    return lower


@pytest.mark.parametrize("task_name", ["hc_o", "h_m"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_facet_builder_fast_path_is_bit_identical(task_name, dtype):
    task = make_task(task_name)
    reference = _reference_builder(task_name)
    g = torch.Generator().manual_seed(1)
    for batch in (1, 16, 200):
        y = (2 * torch.randn(batch, task.act_dim, generator=g)).to(dtype)
        w = 6 * torch.randn(batch, task.act_dim, generator=g, dtype=torch.float64)
        w[0, 0] = -0.0
        ref = reference(y, w)
        fast = task.lower(y, w)  # the compiled pass (no graph on y)
        slow = task.lower(y.clone().requires_grad_(True), w)  # the tensor path
        for qp in (fast, slow):
            for a, b in ((qp.G, ref.G), (qp.q.detach(), ref.q), (qp.h, ref.h), (qp.Q, ref.Q)):
                assert a.shape == b.shape and a.dtype == b.dtype == torch.float64
                assert torch.equal(a, b) and torch.equal(a.signbit(), b.signbit())
        # the layer on both: z and ∂z/∂y equal to the bit
        for gradient in ("detached", "implicit"):
            layer = QPLayer("native", gradient)
            with torch.no_grad():
                z_fast, info = layer(task.lower(y, w))
                z_ref, _ = layer(reference(y, w))
            assert torch.equal(z_fast, z_ref)
            assert bool((info.status == SOLVED).all())
        layer = QPLayer("native", "implicit")
        grads = []
        for build in (task.lower, reference):
            yy = y.clone().requires_grad_(True)
            z, _ = layer(build(yy, w))
            (z * torch.arange(1.0, task.act_dim + 1, dtype=z.dtype)).sum().backward()
            grads.append(yy.grad)
        assert torch.equal(grads[0], grads[1])


@pytest.mark.parametrize("task_name", ["hc_o", "h_m"])
def test_facet_builder_rejects_nan_and_inf_naming_the_input(task_name):
    task = make_task(task_name)
    y = torch.zeros(4, task.act_dim)
    w = torch.ones(4, task.act_dim, dtype=torch.float64)
    for name, value in (("y", float("nan")), ("w", float("inf")), ("y", float("-inf"))):
        yy, ww = y.clone(), w.clone()
        (yy if name == "y" else ww)[2, 1] = value
        for grad in (False, True):  # the compiled pass and the tensor path
            with pytest.raises(ValueError, match=rf"acrl lower level\.{name} contains NaN or "
                                                 r"inf.*index \(2, 1\)"):
                task.lower(yy.clone().requires_grad_(grad), ww)



# Non-finite data reaching the solver unnamed (issue 28, row 4): SOLVED with a NaN z, or
# the row ignored (h = −inf solved as if absent). Each such instance is now FAILED with
# z = 0 and zero gradients; the other instances of the batch are untouched.
CORRUPTIONS = [("q", 0, float("nan")), ("h", 0, float("-inf")), ("h", 0, float("inf")),
               ("h", 0, float("nan")), ("G", 0, float("inf")), ("G", 0, float("nan")),
               ("Q", 0, float("nan")), ("Q", 0, float("inf"))]


@pytest.mark.parametrize("options", [dict(), dict(method="interior_point"),
                                     dict(kernel="torch")])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("field, at, value", CORRUPTIONS)
def test_non_finite_data_without_value_checks_are_failed_with_z_zero(options, dtype, field,
                                                                       at, value):
    Q = torch.eye(2, dtype=dtype).repeat(3, 1, 1)
    q = torch.tensor([-3.0, 0.5], dtype=dtype).repeat(3, 1)
    G = torch.tensor([[1.0, 0], [-1, 0], [0, 1], [0, -1]], dtype=dtype).repeat(3, 1, 1)
    h = torch.ones(3, 4, dtype=dtype)
    fields = {"Q": Q, "q": q, "G": G, "h": h}
    fields[field][1].view(-1)[at] = value
    if field == "Q":
        fields["Q"][1].view(-1)[3] = value  # (a symmetric corruption: Q[0,0] and Q[1,1])
    leaves = {k: v.clone().requires_grad_(True) for k, v in fields.items()}
    z, info = QPLayer(**options)(QP(**leaves, check_values=False))
    assert info.status.tolist() == [SOLVED, FAILED, SOLVED], (field, value)
    assert z[1].tolist() == [0.0, 0.0]
    expected = torch.tensor([1.0, -0.5], dtype=dtype)
    assert torch.allclose(z[[0, 2]], expected.expand(2, 2), atol=1e-6)
    z.sum().backward()
    for name, leaf in leaves.items():
        assert leaf.grad is not None and bool(torch.isfinite(leaf.grad).all()), name
        assert float(leaf.grad[1].abs().max()) == 0.0, name
