"""The DQCT lower level as nonlinear least squares, with exact signed-distance collision costs.

Same objective and velocity-limit rows as the QP of :mod:`blct.lower.qp` (velocity
tracking in the payload frame, 14 anisotropic-box and rate rows), but collision is not
linearised: for each body (payload, robot 1, robot 2) and each of its nearest walls the
constraint is on the *next* pose, the exact SE(2) integration of ``z`` over ``Δt``
(:func:`blct.model.kinematics.integrate`):

    d(pose ⊕ Δt·z) ≥ d_safe + (1 − α)(d_now − d_safe),

``d`` the exact box–box signed distance of :mod:`blct.model.geometry`. With ``α = 1`` (the
default) that is ``d(next) ≥ d_safe``: the hinge ``max(0, d_safe − d(next))``; ``α < 1``
is the discrete control-barrier condition whose first-order linearisation is exactly
the QP's collision row ``n·v_p(z) ≥ −α (d − d_safe)/Δt``. Rows are divided by ``Δt`` so
they are in m/s like the objective, which keeps one penalty weight ρ sensible for both.

Each (body, wall) constraint is written as eight rows, the vertex–box signed distances
of the body's four corners to the wall and of the wall's four corners to the body: for
separated boxes the box–box distance *is* their minimum (that is how
:func:`~blct.model.geometry.box_box_distance` computes it), so "every row ≥ floor" is exactly
"d ≥ floor", and each row is smooth where the minimum has a kink whenever the closest
feature switches (a single ``max(0, d_safe − min)`` row stalls Gauss–Newton there). Boxes
that overlap with no corner of either inside the other (a cross) satisfy all eight rows;
from a pose with ``d ≥ d_safe`` one step cannot reach such a cross with these footprints
and 0.2 m walls (a corner would have to pass through a wall), and the tests check the
exact box–box distance of the next pose.

It is solved by :class:`bilevel.NLSLayer` (theseus-ai, an optional extra): the
constraints become hinge penalties and their Jacobians come from torch autograd through
the geometry. ``z = 0`` is feasible whenever ``d_now ≥ d_safe``; the layer starts there.

The simulator hands this lower level a different context than the QP's
(:func:`nls_context`, ``DQCTSim(context="nls")``): the velocity rows, the state, the
nearest walls of each body and their current distances.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from bilevel.nls.problem import NLSProblem
from blct.config import SimParams
from blct.lower.qp import objective_matrix, velocity_rows
from blct.lower.rows import FAR, H_CAP
from blct.model.geometry import box_box_signed_distance, box_corners, point_box_signed_distance
from blct.model.kinematics import integrate, team_boxes

CONTEXT_KEYS = ("G", "h", "state", "walls", "wall_valid", "d")


def nls_context(
    state: Tensor, walls: Tensor, wall_mask: Tensor, params: SimParams
) -> dict[str, Tensor]:
    """The NLS lower level's context.

    ``G (N, 14, 5)``, ``h (N, 14)``: the velocity rows; ``state (N, 5)``; ``walls
    (N, 3, K, 5)``: the ``K = walls_per_body`` nearest walls of each body;
    ``wall_valid (N, 3, K)``: False for padding; ``d (N, 3, K)``: their current signed
    distances.
    """
    G, h = velocity_rows(state, params)
    K = min(params.lower.walls_per_body, walls.shape[1])
    N = state.shape[0]
    bodies = team_boxes(state, params.team)
    d = box_box_signed_distance(bodies[:, :, None, :], walls[:, None, :, :])  # (N, 3, W)
    d = torch.where(wall_mask[:, None, :], d, torch.full_like(d, FAR))
    d_near, idx = torch.topk(d, K, dim=-1, largest=False)
    near = torch.gather(walls[:, None].expand(N, 3, -1, 5), 2,
                        idx[..., None].expand(N, 3, K, 5))
    return {"G": G, "h": h, "state": state, "walls": near, "wall_valid": d_near < FAR / 2,
            "d": d_near}


def next_bodies(state: Tensor, z: Tensor, params: SimParams) -> Tensor:
    """Boxes ``(B, 3, 5)`` of payload and robots after executing ``z`` for ``Δt``."""
    return team_boxes(integrate(state.to(z.dtype), z, params.dt), params.team)


def next_pose_distances(state: Tensor, z: Tensor, walls: Tensor, params: SimParams) -> Tensor:
    """Exact box–box signed distances ``(B, 3, K)`` of each body to its walls after ``z``."""
    bodies = next_bodies(state, z, params)
    return box_box_signed_distance(bodies[:, :, None, :], walls.to(z.dtype))


def vertex_distances(bodies: Tensor, walls: Tensor) -> Tensor:
    """``(B, 3, K, 8)``: body corners to each wall, then wall corners to the body."""
    to_wall = point_box_signed_distance(box_corners(bodies)[:, :, None], walls[:, :, :, None])
    to_body = point_box_signed_distance(box_corners(walls), bodies[:, :, None, None])
    return torch.cat([to_wall, to_body], -1)


class DQCTNLSLowerLevel:
    """Builder ``(y, context) -> NLSProblem`` for :class:`bilevel.BilevelPolicy`.

    Args:
        params: simulation parameters (team, limits, ``d_safe``, ``Δt``).
        alpha: barrier rate of the collision rows (1: ``d(next) ≥ d_safe``).
    """

    def __init__(self, params: SimParams, alpha: float = 1.0, dtype=torch.float64,
                 device=None) -> None:
        if not 0 < alpha <= 1:
            raise ValueError(f"alpha must be in (0, 1], got {alpha!r}")
        self.params = params
        self.alpha = float(alpha)
        self.W = objective_matrix(params, dtype, device)

    def collision(self, z: Tensor, p: Mapping[str, Tensor]) -> Tensor:
        """``g(z) ≤ 0`` rows ``(B, 3·K·8)`` in m/s: ``(floor − dᵢ(next)) / Δt``."""
        low, dt = self.params.lower, self.params.dt
        d_next = vertex_distances(next_bodies(p["state"], z, self.params), p["walls"].to(z.dtype))
        floor = low.d_safe + (1.0 - self.alpha) * (p["d"] - low.d_safe)
        g = (floor[..., None] - d_next) / dt
        g = torch.where(p["wall_valid"][..., None], g, torch.full_like(g, -H_CAP))
        return g.reshape(z.shape[0], -1)

    def __call__(self, y: Tensor, context: Mapping[str, Any]) -> NLSProblem:
        missing = [k for k in CONTEXT_KEYS if k not in context]
        if missing:
            raise KeyError(
                f"the NLS lower level needs context keys {missing} (simulate with "
                f"DQCTSim(..., context='nls'))"
            )
        W = self.W.to(device=y.device, dtype=y.dtype)
        data = {k: context[k] for k in ("state", "walls", "d")}
        data = {k: v.to(y.dtype) for k, v in data.items()}
        data["wall_valid"] = context["wall_valid"]
        return NLSProblem(W=W, r=y @ W.T, G=context["G"].to(y.dtype), h=context["h"].to(y.dtype),
                          constraint=self.collision, params=data)
