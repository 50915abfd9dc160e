"""``NLSLayer``: a nonlinear least-squares lower level solved by theseus-ai (optional extra).

``z, info = NLSLayer("gauss_newton", gradient="implicit")(problem)`` solves a batch of
:class:`~bilevel.nls.problem.NLSProblem` (or a :class:`bilevel.QP`, converted by
:meth:`~bilevel.nls.problem.NLSProblem.from_qp`) with theseus' Gauss–Newton or
Levenberg–Marquardt on a dense batched Cholesky (or LU) system, and returns ``z`` with a
per-instance :class:`~bilevel.nls.problem.NLSInfo`. Constraints enter as penalties: hinges
``√ρ·max(0, g + λ/ρ)`` for ``g ≤ 0`` and ``√ρ·(Az − b + ν/ρ)`` for ``Az = b``; with the
default λ = ν = 0 that is the plain quadratic penalty, and ``multiplier_updates > 0``
turns it into the augmented Lagrangian (method of multipliers), whose solution is
feasible without a huge ρ.

Solve schedule: optional penalty continuation ``rho_init, rho_init·rho_growth, …, rho``
(each stage warm-started from the last), then ``multiplier_updates`` re-solves at ``rho``
after updating λ ← max(0, λ + ρg), ν ← ν + ρ(Az − b). Every stage but the last runs without
autograd; the last one runs in the requested gradient mode:

=============  ==========================  ============================================
gradient       theseus                     what ∂z/∂θ is
=============  ==========================  ============================================
``implicit``   ``BackwardMode.IMPLICIT``   one Gauss–Newton step at the solution, its
                                           Hessian detached: the implicit-function
                                           Jacobian with the Gauss–Newton Hessian (exact
                                           for residuals linear in z, e.g. QPs; it drops
                                           the curvature Σ rᵢ∇²rᵢ of nonlinear ones)
``unrolled``   ``BackwardMode.UNROLL``     backprop through every iteration of the last
                                           stage (and into ``z0`` if it is the only one)
``truncated``  ``BackwardMode.TRUNCATED``  backprop through its last ``truncated_steps``
``detached``   (``torch.no_grad``)         none: the solve is part of the environment
=============  ==========================  ============================================

Multipliers are held fixed in the differentiated stage, so gradients are those of the
penalised problem at ``rho`` — they approach the constrained problem's as ρ grows.

Gauss–Newton here is theseus' ``GaussNewton`` with a per-instance Armijo backtracking
line search on the error (``line_search=True``, the default): plain Gauss–Newton cycles on
the kinks of stiff hinges, and theseus' LM stops after three rounds in which every
instance rejected its step. Status comes from our own certificate (stationarity and
feasibility at the returned point), not from theseus' error-change test.

theseus-ai is optional (``bash scripts/install_theseus.sh``); ``import bilevel`` works
without it and constructing an :class:`NLSLayer` then raises
:class:`~bilevel.nls.theseus_extra.TheseusNotInstalled`.
"""

from __future__ import annotations

import math
import warnings
from contextlib import nullcontext
from typing import Any, Literal

import torch
from torch import Tensor, nn

from bilevel.info import FAILED, RELAXED, SOLVED
from bilevel.nls.problem import NLSInfo, NLSProblem
from bilevel.nls.theseus_costs import _theseus_classes
from bilevel.qp.problem import QP

Gradient = Literal["implicit", "unrolled", "truncated", "detached"]
Optimizer = Literal["gauss_newton", "levenberg_marquardt"]
GRADIENTS = ("implicit", "unrolled", "truncated", "detached")
OPTIMIZERS = ("gauss_newton", "levenberg_marquardt")
LINEAR_SOLVERS = ("cholesky", "lu")
# --------------------------------------------------------------------------- the layer
class NLSLayer(nn.Module):
    """Solve a batch of constrained nonlinear least-squares problems with theseus.

    Args:
        optimizer: ``"gauss_newton"`` (with backtracking line search, see the module doc)
            or ``"levenberg_marquardt"`` (theseus' LM with adaptive damping).
        gradient: ``"implicit"``, ``"unrolled"``, ``"truncated"`` or ``"detached"`` (the
            table in the module doc).
        rho: penalty weight of the constraints in the last stage. Violations of the
            plain penalty scale like λ/ρ (λ the constraint's multiplier).
        rho_init: first stage of a penalty continuation (``None``: a single stage at
            ``rho``); stages grow by ``rho_growth`` up to ``rho``. Starting soft and
            stiffening, each stage warm-started, is what makes both optimisers reliable on
            stiff hinges; for non-convex constraints (collision) too soft a start lets
            iterates tunnel through an obstacle.
        multiplier_updates: augmented-Lagrangian re-solves at ``rho`` (0: plain penalty).
        max_iterations: optimiser iterations per stage.
        truncated_steps: iterations differentiated with ``gradient="truncated"``.
        line_search: Gauss–Newton only; ``False`` gives theseus' plain full steps.
        linear_solver: ``"cholesky"`` (theseus ``CholeskyDenseSolver``) or ``"lu"``.
        damping: Levenberg–Marquardt's initial damping.
        tol: stationarity ‖∇(objective + penalties)‖∞ certified as solved, scaled by
            ``1 + ‖∇‖∞`` at the start of the last stage.
        feasibility_tol: largest constraint violation still reported as SOLVED (beyond:
            RELAXED).
        err_tol: theseus' absolute / relative error-change stopping tolerances.
    """

    def __init__(
        self,
        optimizer: Optimizer = "gauss_newton",
        gradient: Gradient = "implicit",
        *,
        rho: float = 1e6,
        rho_init: float | None = 1.0,
        rho_growth: float = 100.0,
        multiplier_updates: int = 0,
        max_iterations: int = 20,
        truncated_steps: int = 3,
        line_search: bool = True,
        linear_solver: str = "cholesky",
        damping: float = 1e-3,
        tol: float = 1e-7,
        feasibility_tol: float = 1e-4,
        err_tol: float = 1e-12,
    ) -> None:
        super().__init__()
        if optimizer not in OPTIMIZERS:
            raise ValueError(f"unknown NLS optimizer {optimizer!r}; choose one of {OPTIMIZERS}")
        if gradient not in GRADIENTS:
            raise ValueError(f"unknown gradient mode {gradient!r}; choose one of {GRADIENTS}")
        if linear_solver not in LINEAR_SOLVERS:
            raise ValueError(
                f"unknown linear solver {linear_solver!r}; choose one of {LINEAR_SOLVERS}")
        for name, value in (("rho", rho), ("rho_growth", rho_growth), ("damping", damping),
                            ("tol", tol), ("feasibility_tol", feasibility_tol),
                            ("err_tol", err_tol)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"NLSLayer.{name} must be a positive number, got {value!r}")
        if rho_init is not None and not (0 < rho_init <= rho):
            raise ValueError(f"NLSLayer.rho_init must be in (0, rho={rho}], got {rho_init!r}")
        if rho_init is not None and rho_init < rho and rho_growth <= 1:
            raise ValueError(f"NLSLayer.rho_growth must be > 1, got {rho_growth!r}")
        for name, value, low in (("multiplier_updates", multiplier_updates, 0),
                                 ("max_iterations", max_iterations, 1),
                                 ("truncated_steps", truncated_steps, 1)):
            if not isinstance(value, int) or value < low:
                raise ValueError(f"NLSLayer.{name} must be an int ≥ {low}, got {value!r}")
        if truncated_steps > max_iterations:
            raise ValueError(f"NLSLayer.truncated_steps={truncated_steps} exceeds "
                             f"max_iterations={max_iterations}")
        self._th, self._Cost, self._GN = _theseus_classes()  # clear error if absent
        self.optimizer, self.gradient = optimizer, gradient
        self.rho, self.rho_init, self.rho_growth = float(rho), rho_init, float(rho_growth)
        self.multiplier_updates = multiplier_updates
        self.max_iterations, self.truncated_steps = max_iterations, truncated_steps
        self.line_search, self.linear_solver, self.damping = line_search, linear_solver, damping
        self.tol, self.feasibility_tol, self.err_tol = tol, feasibility_tol, err_tol

    def extra_repr(self) -> str:
        return (f"optimizer={self.optimizer!r}, gradient={self.gradient!r}, rho={self.rho:g}, "
                f"rho_init={self.rho_init}, multiplier_updates={self.multiplier_updates}")

    def schedule(self) -> list[float]:
        """ρ of each stage (continuation, then the multiplier re-solves)."""
        stages = [self.rho]
        if self.rho_init is not None and self.rho_init < self.rho:
            stages = []
            r = float(self.rho_init)
            while r < self.rho * (1 - 1e-12):
                stages.append(r)
                r *= self.rho_growth
            stages.append(self.rho)
        return stages + [self.rho] * self.multiplier_updates

    # ------------------------------------------------------------------ forward
    def forward(self, problem: NLSProblem | QP) -> tuple[Tensor, NLSInfo]:
        if isinstance(problem, QP):
            problem = NLSProblem.from_qp(problem)
        if not isinstance(problem, NLSProblem):
            raise TypeError(f"NLSLayer expects a bilevel.NLSProblem or bilevel.QP, "
                            f"got {type(problem).__name__}")
        dtype = problem.dtype
        solve_in = problem if dtype == torch.float64 else problem.to(torch.float64)
        differentiable = (self.gradient != "detached" and torch.is_grad_enabled()
                          and any(t.requires_grad for t in problem._tensors().values()))
        with nullcontext() if differentiable else torch.no_grad():
            z, info = self._solve(solve_in, differentiable)
        return z.to(dtype), info

    def _make(self, problem: NLSProblem, z_init: Tensor) -> tuple[Any, Any, Any]:
        th = self._th
        with torch.no_grad():
            z_probe = z_init.detach()
            k = problem.objective_residual(z_probe).shape[1]
            m_all = problem.inequality(z_probe).shape[1]
        z = th.Vector(tensor=z_init, name="z")
        cost = self._Cost(z, problem, k + problem.p + m_all, name="nls_penalty")
        B = z_init.shape[0]
        cost.lam = z_init.new_zeros(B, m_all)
        cost.nu = z_init.new_zeros(B, problem.p)
        objective = th.Objective(dtype=torch.float64)
        objective.add(cost)
        solver = {"cholesky": th.CholeskyDenseSolver, "lu": th.LUDenseSolver}[self.linear_solver]
        cls = self._GN if self.optimizer == "gauss_newton" else th.LevenbergMarquardt
        opt = cls(objective, linear_solver_cls=solver, max_iterations=self.max_iterations,
                  abs_err_tolerance=self.err_tol, rel_err_tolerance=self.err_tol)
        if self.optimizer == "gauss_newton":
            opt.line_search = self.line_search
        return th.TheseusLayer(opt, vectorize=False), cost, objective

    def _kwargs(self, last: bool) -> dict[str, Any]:
        BM = self._th.BackwardMode
        kw: dict[str, Any] = {"backward_mode": BM.UNROLL}
        if last and torch.is_grad_enabled():
            kw["backward_mode"] = {"implicit": BM.IMPLICIT, "unrolled": BM.UNROLL,
                                   "truncated": BM.TRUNCATED}[self.gradient]
            if self.gradient == "truncated":
                kw["backward_num_iterations"] = self.truncated_steps
        if self.optimizer == "levenberg_marquardt":
            kw.update(damping=self.damping, adaptive_damping=True)
        return kw

    def _solve(self, problem: NLSProblem, differentiable: bool) -> tuple[Tensor, NLSInfo]:
        stages = self.schedule()
        z_init = problem.initial()
        if len(stages) > 1 or not differentiable:
            z_init = z_init.detach()
        layer, cost, objective = self._make(problem, z_init)
        B = z_init.shape[0]
        iterations = torch.zeros(B, dtype=torch.long)
        fail = torch.zeros(B, dtype=torch.bool)
        z = z_init
        grad0 = None
        for i, rho in enumerate(stages):
            last = i == len(stages) - 1
            cost.rho = rho
            if i > 0 and i >= len(stages) - self.multiplier_updates:  # augmented Lagrangian
                with torch.no_grad():
                    zd = z.detach()
                    cost.lam = (cost.lam + rho * problem.inequality(zd)).clamp_min(0)
                    cost.nu = cost.nu + rho * problem.equality(zd)
            if last:
                grad0 = self._stationarity(cost, objective, z.detach())
            ctx = nullcontext() if (last and differentiable) else torch.no_grad()
            with ctx, warnings.catch_warnings():
                # theseus 0.2.3 on numpy 2: np.array(tensor) copy-keyword deprecation
                warnings.filterwarnings("ignore", category=DeprecationWarning,
                                        module=r"theseus\.")
                values, th_info = layer.forward({"z": z if last and differentiable
                                                 else z.detach()}, self._kwargs(last))
            z = values["z"]
            done = th_info.converged_iter.cpu()
            iterations += torch.where(done >= 0, done, torch.full_like(done, self.max_iterations))
            fail |= torch.as_tensor([s.name == "FAIL" for s in th_info.status])
        assert grad0 is not None  # set at the last stage (there is at least one)
        return z, self._report(problem, cost, objective, z, iterations, fail, grad0)

    @torch.no_grad()
    def _stationarity(self, cost: Any, objective: Any, z: Tensor) -> Tensor:
        """‖Jᵀe‖∞ of the penalised objective at ``z`` (B,)."""
        objective.update({"z": z})
        (J,), err = cost.jacobians()
        return (J.transpose(1, 2) @ err.unsqueeze(-1)).squeeze(-1).abs().amax(-1)

    @torch.no_grad()
    def _report(self, problem: NLSProblem, cost: Any, objective: Any, z: Tensor,
                iterations: Tensor, fail: Tensor, grad0: Tensor) -> NLSInfo:
        zd = z.detach()
        dual = self._stationarity(cost, objective, zd)
        g = problem.inequality(zd)
        hinge = g + cost.lam / cost.rho
        eq = problem.equality(zd)
        viol = problem.violation(zd)
        value = problem.objective(zd)
        total = 0.5 * (cost.error() ** 2).sum(-1)
        ok = (dual <= self.tol * (1 + grad0)) & torch.isfinite(zd).all(-1) & ~fail.to(zd.device)
        status = torch.where(ok, torch.where(viol > self.feasibility_tol, RELAXED, SOLVED),
                             FAILED).long()
        return NLSInfo(
            status=status, iterations=iterations.to(zd.device), primal_residual=viol,
            dual_residual=dual, active=hinge > 0, duals=cost.rho * hinge.clamp_min(0),
            eq_duals=cost.rho * eq + cost.nu if problem.p else None,
            cost=value, penalty=total - value,
        )
