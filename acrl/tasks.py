"""The action-constrained tasks of Kasaura et al. (2023), written against ``bilevel`` alone.

Each :class:`Task` says which gymnasium environment it wraps, what the lower level needs
from the raw observation (``context``: the joint velocities w, read before PPO normalises
the observation), the lower level ``lower(y, w)`` (the Euclidean projection of y onto the
constraint set, as the published code's QP ``min ½‖x‖² − yᵀx``), how far an executed
action is outside the set (``violation``, ≤ 0 inside), and the same set in cvxpy (the
per-action reference the published code solves).

- **HC+O** (HalfCheetah): Σᵢ|wᵢaᵢ| ≤ 20, |aᵢ| ≤ 1, w = observation[11:17]. Facets: the
  2⁶ rows Σᵢ sᵢwᵢaᵢ ≤ 20 (s ∈ {±1}⁶), as the published ``OrthoplexConstraint``, plus the
  12 box rows; exact. ``formulation="auxiliary"`` writes it with t ≥ ±wᵢaᵢ, Σt ≤ 20
  (12 variables, 25 rows) and a weight ε on ‖t − |w∘y|‖², which keeps Q definite and
  leaves feasible y unchanged; on a projected y it is exact only up to O(ε).
- **H+M** (Hopper): Σᵢ max(wᵢaᵢ, 0) ≤ 10, |aᵢ| ≤ 1, w = observation[8:11]. Facets: the
  2³ − 1 rows Σ_{i∈S} wᵢaᵢ ≤ 10 (S ≠ ∅), as the published ``PowerConstraint``; exact.
- **R+L2** (Reacher): a₁² + a₂² ≤ 0.05 — a ball, projected in closed form by
  :class:`bilevel.BallLayer` (the published task is PyBullet's Reacher; this is
  gymnasium's MuJoCo Reacher-v5, whose action is also two joint torques in [−1, 1]).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from bilevel import QP, BallProblem
from bilevel._numba import AVAILABLE as NUMBA
from bilevel._numba import njit
from bilevel.qp.problem import check_field

#: An executed action counts as a violation when it is outside the set by more than this
#: (absolute, in the constraint's units). The published ``isConstraintSatisfied`` allows 0.1.
VIOLATION_TOL = 1e-4


@dataclass(frozen=True)
class Task:
    """One action-constrained task (see the module docstring)."""

    name: str
    env_id: str
    act_dim: int
    aux_dim: int
    layer_kind: str  # "qp" (QPLayer) or "ball" (BallLayer)
    context: Callable[[np.ndarray, dict[str, Any]], Tensor | None]
    lower: Callable[[Tensor, Any], Any]
    violation: Callable[[Tensor, Any], Tensor]
    cvxpy_problem: Callable[[], tuple[Any, Any, Any, Any]]


def _velocity_context(lo: int, hi: int) -> Callable[[np.ndarray, dict[str, Any]], Tensor]:
    def context(obs: np.ndarray, info: dict[str, Any]) -> Tensor:
        return torch.from_numpy(np.ascontiguousarray(obs[:, lo:hi], dtype=np.float64))

    return context


def _box_rows(n: int) -> tuple[Tensor, Tensor]:
    eye = torch.eye(n, dtype=torch.float64)
    return torch.cat([eye, -eye]), torch.ones(2 * n, dtype=torch.float64)


def _facet_lower(signs: Tensor, bound: float) -> Callable[[Tensor, Tensor], QP]:
    """min ½‖a − y‖² s.t. (signs ∘ w) a ≤ bound per facet, |a| ≤ 1; float64 data.

    G = box + S ∘ w (S: the facet signs, zero on the box rows), the unbatched Q and h
    broadcast; the builder runs once per environment step, so it is built for a small
    fixed cost. Validated once, checked per call: the constants (Q = I, h, box, S) pass
    the full :class:`~bilevel.QP` validation here, once; per call only the inputs y and w
    are checked for NaN/inf (an error naming them), and the QP is built with
    ``check_values=False``: each entry of G is a box entry or ±wᵢ and q = −y, so finite
    inputs give finite data, and Q = I is symmetric by construction. Without autograd
    (rollouts) G, q and the check are one compiled pass (:func:`_facet_data`); where y
    or w carries a gradient, tensor operations with the same values to the bit."""
    n = signs.shape[1]
    box_G, box_h = _box_rows(n)
    zeros = torch.zeros(signs.shape[0], n, dtype=torch.float64)
    base = torch.cat([zeros, box_G]).unsqueeze(0)  # (1, F + 2n, n)
    S = torch.cat([signs, torch.zeros_like(box_G)]).unsqueeze(0)
    h = torch.cat([torch.full((signs.shape[0],), float(bound), dtype=torch.float64), box_h])
    eye = torch.eye(n, dtype=torch.float64)
    checked = QP(eye, torch.zeros(n, dtype=torch.float64), base + S, h)  # once, in full
    eye, h = checked.Q, checked.h  # (1, n, n), (1, m)
    base_np, S_np = base[0].numpy(), S[0].numpy()
    m = base_np.shape[0]

    def lower(y: Tensor, w: Tensor) -> QP:
        if _facet_data is not None and _plain(y, n) and _plain(w, n) and y.shape == w.shape:
            y_np, w_np = _contiguous(y), _contiguous(w)
            G_np, q_np = np.empty((y_np.shape[0], m, n)), np.empty(y_np.shape)
            if _facet_data(base_np, S_np, w_np, y_np, G_np, q_np):
                return QP(eye, torch.from_numpy(q_np), torch.from_numpy(G_np), h,
                          check_values=False)
        _check_inputs(y, w, n)  # raises naming y or w: a shape, or a NaN/inf
        # base and S·w never overlap (S is zero on the box rows, base on the facet rows):
        # base + S * w to the bit, as the compiled pass.
        G = torch.addcmul(base, S, w.to(torch.float64).unsqueeze(1))
        return QP(eye, -y.to(torch.float64), G, h, check_values=False)

    return lower


_INPUT_OWNER = "acrl lower level"
_NUMPY_DTYPES = (torch.float32, torch.float64)


def _plain(x: Tensor, n: int) -> bool:
    """A batched (B, n) CPU float tensor that no graph is recorded on (the compiled pass)."""
    return (x.is_cpu and x.dtype in _NUMPY_DTYPES and x.ndim == 2 and x.shape[1] == n
            and not (x.requires_grad and torch.is_grad_enabled()))


def _contiguous(x: Tensor) -> np.ndarray:
    return np.ascontiguousarray((x.detach() if x.requires_grad else x).numpy())


def _check_inputs(y: Tensor, w: Tensor, n: int) -> None:
    """Reject a y that is not (B, n), a w not of y's shape (one w per action: a wrong
    width gave a bare broadcast error), and NaN/inf in either, with
    :class:`~bilevel.QP`'s message naming y or w (count, first index)."""
    for name, x in (("y", y), ("w", w)):
        if not isinstance(x, Tensor):
            raise TypeError(f"{_INPUT_OWNER}.{name} must be a torch.Tensor, got "
                            f"{type(x).__name__}")
    if y.ndim != 2 or y.shape[1] != n:
        raise ValueError(f"{_INPUT_OWNER}.y has shape {tuple(y.shape)}, expected (B, {n})")
    if w.shape != y.shape:
        raise ValueError(f"{_INPUT_OWNER}.w has shape {tuple(w.shape)}, expected "
                         f"{tuple(y.shape)} (one w per action y)")
    check_field("y", y, 1, owner=_INPUT_OWNER)
    check_field("w", w, 1, owner=_INPUT_OWNER)


def _facet_data_py(base, S, w, y, G, q):  # pragma: no cover - compiled
    """G[b] = base + S ∘ w[b] and q[b] = −y[b] in float64; False (the outputs then
    unspecified) where w or y holds a NaN or inf."""
    B, m, n = G.shape
    ok = True
    for b in range(B):
        for j in range(n):
            wj, yj = np.float64(w[b, j]), np.float64(y[b, j])
            if not (math.isfinite(wj) and math.isfinite(yj)):
                ok = False
            q[b, j] = -yj
        for r in range(m):
            for j in range(n):
                G[b, r, j] = base[r, j] + S[r, j] * np.float64(w[b, j])
    return ok


# compiled where numba is (bilevel's shim); without it the tensor path of the builder runs
_facet_data = njit(cache=True)(_facet_data_py) if NUMBA else None


def _auxiliary_lower(n: int, bound: float, eps: float) -> Callable[[Tensor, Tensor], QP]:
    """Σ|wᵢaᵢ| ≤ bound with auxiliaries t: z = (a, t), wᵢaᵢ − tᵢ ≤ 0, −wᵢaᵢ − tᵢ ≤ 0,
    Σt ≤ bound, |a| ≤ 1; objective ½‖a − y‖² + ε/2‖t − |w∘clip(y)|‖²."""

    def lower(y: Tensor, w: Tensor) -> QP:
        _check_inputs(y, w, n)
        B = y.shape[0]
        y64, w64 = y.to(torch.float64), w.to(torch.float64)
        Q = torch.diag(torch.cat([torch.ones(n), torch.full((n,), eps)])).to(torch.float64)
        t_ref = (w64 * y64.clamp(-1, 1)).abs()
        q = torch.cat([-y64, -eps * t_ref], dim=1)
        eye = torch.eye(n, dtype=torch.float64).expand(B, -1, -1)
        W = torch.diag_embed(w64)
        zeros = torch.zeros(B, n, n, dtype=torch.float64)
        G = torch.cat([
            torch.cat([W, -eye], 2), torch.cat([-W, -eye], 2),
            torch.cat([torch.zeros(B, 1, n, dtype=torch.float64),
                       torch.ones(B, 1, n, dtype=torch.float64)], 2),
            torch.cat([eye, zeros], 2), torch.cat([-eye, zeros], 2),
        ], dim=1)
        h = torch.cat([torch.zeros(2 * n), torch.full((1,), float(bound)),
                       torch.ones(2 * n)]).to(torch.float64).expand(B, -1)
        return QP(Q, q, G, h)

    return lower


def _box_excess(a: Tensor) -> Tensor:
    return a.abs().amax(-1) - 1.0


def _cvxpy_power(n: int, bound: float, kind: str) -> Callable[[], tuple[Any, Any, Any, Any]]:
    """The published per-action problem: min ½‖x‖² − yᵀx s.t. the constraint in cvxpy."""

    def build() -> tuple[Any, Any, Any, Any]:
        import cvxpy as cp

        x, y, w = cp.Variable(n), cp.Parameter(n), cp.Parameter(n)
        wx = cp.multiply(w, x)
        power = cp.sum(cp.abs(wx)) if kind == "abs" else cp.sum(cp.pos(wx))
        cons = [power <= bound, x <= 1, x >= -1]
        return cp.Problem(cp.Minimize(0.5 * cp.sum_squares(x) - y @ x), cons), x, y, w

    return build


def _cvxpy_ball(n: int, r2: float) -> Callable[[], tuple[Any, Any, Any, Any]]:
    def build() -> tuple[Any, Any, Any, Any]:
        import cvxpy as cp

        x, y = cp.Variable(n), cp.Parameter(n)
        cons = [cp.sum_squares(x) <= r2, x <= 1, x >= -1]
        return cp.Problem(cp.Minimize(0.5 * cp.sum_squares(x) - y @ x), cons), x, y, None

    return build


def half_cheetah_o(formulation: str = "facets", eps: float = 1e-6) -> Task:
    """HC+O: Σᵢ|wᵢaᵢ| ≤ 20 on HalfCheetah-v5 (w = obs[11:17])."""
    n, bound = 6, 20.0
    signs = torch.tensor(list(itertools.product((1.0, -1.0), repeat=n)), dtype=torch.float64)
    if formulation == "facets":
        lower, aux = _facet_lower(signs, bound), 0
    elif formulation == "auxiliary":
        lower, aux = _auxiliary_lower(n, bound, eps), n
    else:
        raise ValueError(f"unknown formulation {formulation!r}; choose facets or auxiliary")

    def violation(a: Tensor, w: Tensor) -> Tensor:
        power = (w.to(a.dtype) * a).abs().sum(-1) - bound
        return torch.maximum(power, _box_excess(a))

    return Task("hc_o", "HalfCheetah-v5", n, aux, "qp", _velocity_context(11, 17), lower,
                violation, _cvxpy_power(n, bound, "abs"))


def hopper_m() -> Task:
    """H+M: Σᵢ max(wᵢaᵢ, 0) ≤ 10 on Hopper-v5 (w = obs[8:11])."""
    n, bound = 3, 10.0
    subsets = [s for s in itertools.product((1.0, 0.0), repeat=n) if any(s)]
    signs = torch.tensor(subsets, dtype=torch.float64)

    def violation(a: Tensor, w: Tensor) -> Tensor:
        power = (w.to(a.dtype) * a).clamp_min(0).sum(-1) - bound
        return torch.maximum(power, _box_excess(a))

    return Task("h_m", "Hopper-v5", n, 0, "qp", _velocity_context(8, 11),
                _facet_lower(signs, bound), violation, _cvxpy_power(n, bound, "pos"))


def reacher_l2() -> Task:
    """R+L2: a₁² + a₂² ≤ 0.05 on Reacher-v5 (no context: the set does not move)."""
    n, r2 = 2, 0.05
    radius = math.sqrt(r2)

    def lower(y: Tensor, context: Any) -> BallProblem:
        return BallProblem(y, radius)

    def violation(a: Tensor, context: Any) -> Tensor:
        return torch.maximum((a * a).sum(-1) - r2, _box_excess(a))

    return Task("r_l2", "Reacher-v5", n, 0, "ball", lambda obs, info: None, lower, violation,
                _cvxpy_ball(n, r2))


TASKS: dict[str, Callable[..., Task]] = {"hc_o": half_cheetah_o, "h_m": hopper_m,
                                         "r_l2": reacher_l2}


def make_task(name: str, **options: Any) -> Task:
    """A task by name (``hc_o``, ``h_m``, ``r_l2``); options go to its constructor."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; choose one of {sorted(TASKS)}")
    return TASKS[name](**options)
