"""Implicit differentiation of a native solution: one adjoint solve of the binding-set KKT
system (in torch, or the compiled adjoint kernel of :mod:`bilevel.qp.active_set`)."""

from __future__ import annotations

from typing import cast

import numpy as np
import torch
from torch import Tensor

from bilevel._numba import launch
from bilevel.info import FAILED
from bilevel.qp._ops import _numpy, _rows
from bilevel.qp.solution import CompiledFactors, NativeSolution

# Gradients w.r.t. (Q, q, G, h, A, b); the last two are None without equality rows.
Grads = tuple[Tensor, Tensor, Tensor, Tensor, Tensor | None, Tensor | None]


def implicit_backward(
    sol: NativeSolution, grad_z: Tensor, refine_steps: int
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor | None, Tensor | None]:
    """Gradients w.r.t. (Q, q, G, h, A, b), all expanded to the batch (see module doc).

    An instance whose upstream gradient is not finite gets NaN in all its gradients (the
    NaN is passed on, not hidden; other instances are unaffected). Otherwise FAILED
    instances, and the rare instance whose KKT solve breaks down numerically, get zeros.
    """
    qp = sol.qp
    if grad_z.shape[0] == 0:
        fields = (qp.Q, qp.q, qp.G, qp.h, qp.A, qp.b)
        return cast(Grads, tuple(None if x is None else x.new_zeros(x.shape).to(grad_z.dtype)
                                 for x in fields))
    if sol.inner is not None:
        assert sol.scaling is not None  # an inner solution comes with its scaling
        wide = grad_z.to(sol.inner.qp.dtype)
        if not sol.scaling.identity:
            wide = wide * sol.scaling.sigma[:, None]
        grads = sol.scaling.gradients(implicit_backward(sol.inner, wide, refine_steps))
        grads = cast(Grads, tuple(None if g is None else g.to(grad_z.dtype) for g in grads))
    elif sol.compiled:  # the adjoint kernel writes NaN for a non-finite upstream itself
        grads = _compiled_backward(sol, grad_z, refine_steps)
    else:
        grads = _torch_backward(sol, grad_z, refine_steps)
        if not (bool(torch.isfinite(grad_z.sum())) or bool(torch.isfinite(grad_z).all())):
            bad = ~torch.isfinite(grad_z).all(-1)
            grads = tuple(None if g is None else g.masked_fill(
                bad.view(-1, *[1] * (g.ndim - 1)), float("nan")) for g in grads)
    return grads


def _torch_backward(
    sol: NativeSolution, grad_z: Tensor, refine_steps: int
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor | None, Tensor | None]:
    """:func:`implicit_backward` in torch (the binding-set KKT factorisation)."""
    f = sol.factor
    out_dtype = grad_z.dtype
    grad_z = grad_z.to(f.K0.dtype)
    n, p = f.n, f.p
    B = grad_z.shape[0]
    k = f.idx.shape[1]
    m = sol.violated.shape[1]
    rhs = torch.cat([grad_z, grad_z.new_zeros(B, p + k)], -1)
    y = f.solve(rhs, refine_steps)
    ok = (sol.info.status != FAILED) & torch.isfinite(y).all(-1)
    y = torch.where(ok[:, None], y, torch.zeros_like(y))
    u, w_eq, w = y[:, :n], y[:, n : n + p], y[:, n + p :] * f.mask
    wide = f.K0.dtype
    z = sol.z.to(wide)
    dq = -u
    dQ = -0.5 * (u.unsqueeze(-1) * z.unsqueeze(-2) + z.unsqueeze(-1) * u.unsqueeze(-2))
    mu = sol.mu.to(wide) * f.mask
    dC = -(mu.unsqueeze(-1) * u.unsqueeze(-2) + w.unsqueeze(-1) * z.unsqueeze(-2))
    dG = grad_z.new_zeros(B, m, n)
    dG = dG.scatter_add(1, f.idx.unsqueeze(-1).expand(B, k, n), dC * f.mask.unsqueeze(-1))
    dG = dG - (sol.violated.to(u.dtype) * _rows(sol.rho)).unsqueeze(-1) * u.unsqueeze(-2)
    dh = grad_z.new_zeros(B, m).scatter_add(1, f.idx, w)
    dA = db = None
    if p:
        assert sol.nu is not None
        nu = sol.nu.to(wide)
        dA = -(nu.unsqueeze(-1) * u.unsqueeze(-2) + w_eq.unsqueeze(-1) * z.unsqueeze(-2))
        db = w_eq
    grads = (dQ, dq, dG, dh, dA, db)
    return cast(Grads, tuple(None if g is None else g.to(out_dtype) for g in grads))


def _compiled_backward(
    sol: NativeSolution, grad_z: Tensor, refine_steps: int
) -> tuple[Tensor, Tensor, Tensor, Tensor, None, None]:
    """:func:`implicit_backward` through the compiled adjoint kernel (same system)."""
    from bilevel.qp import active_set

    qp = sol.qp
    B, m, n = qp.G.shape
    dQ, dq = np.zeros((B, n, n)), np.zeros((B, n))
    dG, dh = np.zeros((B, m, n)), np.zeros((B, m))
    use = (sol.info.status != FAILED).numpy()
    f = sol.factors
    if f is None:
        empty = np.zeros((B, n, n))
        f = CompiledFactors(empty, empty, empty, np.zeros(B, dtype=np.int64),
                            np.zeros((B, n), dtype=np.int64), np.zeros(B, dtype=np.bool_))
    launch(
        active_set.adjoint_batch, active_set.adjoint_batch_parallel, B, _numpy(qp.Q),
        _numpy(qp.G), _numpy(sol.z), _numpy(sol.info.duals), sol.binding.numpy(),
        sol.violated.numpy(), _numpy(_rows(sol.rho)), use, f.valid, f.L, f.WA, f.R, f.k, f.order,
        _numpy(grad_z), sol.delta, refine_steps, dQ, dq, dG, dh)
    out = grad_z.dtype
    tQ, tq, tG, th = (torch.from_numpy(g).to(out) for g in (dQ, dq, dG, dh))
    return tQ, tq, tG, th, None, None
