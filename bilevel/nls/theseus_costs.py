"""What :class:`~bilevel.nls.theseus_layer.NLSLayer` builds on theseus: the penalty cost
of an :class:`~bilevel.nls.problem.NLSProblem` (residuals, constraint hinges, their
Jacobians by one batched backward pass) and Gauss–Newton with a per-instance line search.
Defined lazily, on first use, because theseus is optional.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import torch
from torch import Tensor

from bilevel.nls.problem import NLSProblem, Residual, _as_rows
from bilevel.nls.theseus_extra import require_theseus


# --------------------------------------------------------------------------- jacobians
def _jacobian(fn: Residual, z: Tensor, params: Any, rows: Tensor) -> Tensor:
    """Per-instance Jacobian ``(B, k, n)`` of ``fn``'s rows selected by ``rows (B, k)``.

    Instances are independent, so the selected (instance, row) pairs can be laid out as
    one batch of their own — each pair a copy of its instance — and one backward pass of
    the sum of "row j of copy p" gives every selected Jacobian row. Unselected rows are
    zero: for hinges those are the rows that are off, whose Jacobian is zero anyway, so
    the cost follows the number of active rows, not the number of rows. With grad mode on
    (the differentiated stage) the Jacobian keeps its graph.
    """
    B, k = rows.shape
    n = z.shape[-1]
    inst, row = rows.nonzero(as_tuple=True)
    if inst.numel() == 0:
        return z.new_zeros(B, k, n)
    create = torch.is_grad_enabled()
    with torch.enable_grad():
        zz = z[inst]
        if not zz.requires_grad:
            zz = zz.detach().requires_grad_(True)
        out = _as_rows("residual/constraint", fn(zz, _index(params, inst, B)), zz)
        picked = out.gather(1, row[:, None]).sum()
        if picked.requires_grad:
            (grad,) = torch.autograd.grad(picked, zz, create_graph=create, allow_unused=True)
        else:
            grad = None
    grad = zz.new_zeros(zz.shape) if grad is None else grad
    if not create:
        grad = grad.detach()
    return z.new_zeros(B, k, n).index_put((inst, row), grad)


def _index(params: Any, idx: Tensor, B: int) -> dict[str, Tensor]:
    return {k: v[idx] if v.shape[0] == B else v for k, v in params.items()}


def _mv(M: Tensor, v: Tensor) -> Tensor:
    return (M @ v.unsqueeze(-1)).squeeze(-1)


@functools.cache
def _theseus_classes() -> tuple[Any, type, type]:
    """theseus and the two classes built on it (defined lazily: theseus is optional)."""
    th = require_theseus()
    CostFunction: Any = th.CostFunction  # theseus is untyped
    GaussNewton: Any = th.GaussNewton

    class PenaltyCost(CostFunction):
        """All residuals of an :class:`NLSProblem` with its constraints as penalties."""

        def __init__(self, z: Any, problem: NLSProblem, dim: int, name: str | None = None):
            super().__init__(th.ScaleCostWeight(torch.ones(1, 1, dtype=z.dtype)), name=name)
            self.z = z
            self.register_optim_vars(["z"])
            self.problem = problem
            self._dim = dim
            self.rho = 1.0
            self.lam: Tensor | None = None  # (B, m + m₂) inequality multipliers
            self.nu: Tensor | None = None  # (B, p) equality multipliers

        def error_at(self, z: Tensor, idx: Tensor) -> Tensor:
            """½‖error‖² of the instances ``idx`` at ``z (len(idx), n)`` (line search)."""
            sub = self.problem.index(idx)
            assert self.lam is not None and self.nu is not None  # set by NLSLayer._make
            lam, nu = self.lam[idx], self.nu[idx]
            err = self._evaluate(False, sub, z, lam, nu)[1]
            return 0.5 * (err**2).sum(-1)

        def _evaluate(self, with_jacobian: bool, P: NLSProblem | None = None,
                      z: Tensor | None = None, lam: Tensor | None = None,
                      nu: Tensor | None = None) -> tuple[Tensor | None, Tensor]:
            if P is None:
                P, z, lam, nu = self.problem, self.z.tensor, self.lam, self.nu
            assert z is not None and lam is not None and nu is not None  # set by _make
            B, n = z.shape
            s = math.sqrt(self.rho)
            errs: list[Tensor] = []
            jacs: list[Tensor] = []

            def add(err: Tensor, jac: Tensor | None) -> None:
                errs.append(err.expand(B, -1))
                if with_jacobian:
                    assert jac is not None
                    jacs.append(jac.expand(B, -1, n))

            if P.W is not None:
                assert P.r is not None
                add(_mv(P.W, z) - P.r, P.W)
            if P.residual is not None:
                f = _as_rows("residual", P.residual(z, P.params), z)
                every = torch.ones(f.shape, dtype=torch.bool, device=z.device)
                add(f, _jacobian(P.residual, z, P.params, every) if with_jacobian else None)
            if P.A is not None:
                assert P.b is not None
                add(s * (_mv(P.A, z) - P.b + nu / self.rho), s * P.A)
            if P.G is not None:
                assert P.h is not None
                g = _mv(P.G, z) - P.h + lam[:, : P.m] / self.rho
                on = (g > 0).to(z.dtype)
                add(s * g.clamp_min(0), s * on[..., None] * P.G if with_jacobian else None)
            if P.constraint is not None:
                c = _as_rows("constraint", P.constraint(z, P.params), z)
                g = c + lam[:, P.m:] / self.rho
                on = (g > 0).to(z.dtype)
                # Jacobian rows of the hinges that are on only (the others are zero)
                Jc = _jacobian(P.constraint, z, P.params, g.detach() > 0) if with_jacobian \
                    else None
                add(s * g.clamp_min(0), s * Jc if Jc is not None else None)
            err = torch.cat(errs, 1)
            return (torch.cat(jacs, 1) if with_jacobian else None), err

        def error(self) -> Tensor:
            return self._evaluate(False)[1]

        def jacobians(self) -> tuple[list[Tensor], Tensor]:
            J, err = self._evaluate(True)
            assert J is not None  # with_jacobian=True
            return [J], err

        def dim(self) -> int:
            return self._dim

        def _copy_impl(self, new_name: str | None = None) -> PenaltyCost:
            other = PenaltyCost(self.z.copy(), self.problem, self._dim, name=new_name)
            other.rho, other.lam, other.nu = self.rho, self.lam, self.nu
            return other

    class LineSearchGaussNewton(GaussNewton):
        """theseus' Gauss–Newton with a per-instance Armijo backtracking line search
        (halving), evaluated on the instances still searching only."""

        line_search = True
        max_halvings = 30  # t ≥ 1e-30: a failed search leaves the instance in place

        def compute_delta(self, **kwargs: Any) -> Tensor:
            delta = self.linear_solver.solve()
            if not self.line_search:
                return delta
            with torch.no_grad():
                z = self.ordering[0].tensor
                (cost,) = self.objective.cost_functions.values()
                slope = -(self.linear_solver.linearization.Atb.squeeze(2) * delta).sum(1)
                f0 = self.objective.error_metric()
                t = torch.ones_like(f0)
                todo = torch.arange(f0.shape[0], device=f0.device)
                for _ in range(self.max_halvings):  # only the instances still searching
                    step = t[todo, None] * delta[todo]
                    f = cost.error_at(z[todo] + step, todo)
                    # Armijo, with slack for rounding: at a solution δ ≈ 0 must give t = 1
                    # (a damped step there would scale unrolled / truncated gradients).
                    f0t = f0[todo]
                    ok = f <= f0t + 1e-4 * t[todo] * slope[todo] + 1e-12 * (1 + f0t)
                    todo = todo[~ok]
                    if todo.numel() == 0:
                        break
                    t[todo] *= 0.5
            return delta * t[:, None]

    return th, PenaltyCost, LineSearchGaussNewton
