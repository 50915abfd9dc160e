"""The DQCT lower level: the paper's Eq. 7–9 as a convex, always well-posed QP.

For a desired team command ``y`` the executed command is

    z* = argmin ‖V(z) − V(y)‖² + ε‖(ω₁, ω₂) − (y_ω₁, y_ω₂)‖²
         s.t.  |e(ψ_k)·v_k| ≤ v_x,max,  |e⊥(ψ_k)·v_k| ≤ v_y,max,  |ω_k| ≤ ω_max,
               |ω_p| ≤ ω_p,max,
               n·v_p(z) ≥ −α (d − d_safe)/Δt    for every collision witness,

with ``V(z) = (v₁, v₂)`` the robots' linear velocities. Everything is written in the
payload frame, so the objective matrix W is a constant. Collision witnesses, per body
(payload, robot 1, robot 2) and per nearest wall: the two body corners closest to the
wall (vertex–edge), and the wall corner closest to the body with its closest point on
the body (edge–vertex) — so a wall corner cannot slip into a long edge while the team
rotates. ``z = 0`` satisfies every row whenever ``d ≥ d_safe`` (discrete-time CBF).

The state-dependent rows (G, h) are the *context* the simulator hands the policy; the
builder turns ``(y, context)`` into a :class:`bilevel.QP`. Row layout is fixed so a batch
has one shape: 14 velocity rows, then ``3 · walls_per_body · 3`` collision rows.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from torch import Tensor

from bilevel import QP

from .config import LowerParams, SimParams
from .geometry import (
    box_box_signed_distance,
    box_corners,
    compiled_applies,
    float64_numpy,
    point_box_distance,
)
from .kinematics import SIGNS, robot_velocity_matrix, team_boxes, unit

FAR = 1.0e6
H_CAP = 10.0  # rows further than this (in m/s of allowed approach) never bind


def objective_matrix(params: SimParams, dtype=torch.float64, device=None) -> Tensor:
    """Constant W (6, 5) with ‖W(z − y)‖² the lower-level objective."""
    D = robot_velocity_matrix(params.team.link_length, dtype, device)
    yaw = torch.zeros(2, 5, dtype=dtype, device=device)
    yaw[0, 3] = yaw[1, 4] = math.sqrt(params.lower.yaw_weight)
    return torch.cat([D[0], D[1], yaw], 0)


def num_rows(lower: LowerParams) -> int:
    return 14 + 3 * lower.walls_per_body * 3


def velocity_rows(state: Tensor, params: SimParams) -> tuple[Tensor, Tensor]:
    """Anisotropic box, yaw-rate and payload turn-rate rows: (N, 14, 5), (N, 14)."""
    team = params.team
    N = state.shape[0]
    D = robot_velocity_matrix(team.link_length, state.dtype, state.device)
    rel = state[:, 3:5] - state[:, 2:3]
    e, e_perp = unit(rel), unit(rel + math.pi / 2)  # (N, 2, 2)
    rows, rhs = [], []
    for k in range(2):
        fwd = torch.einsum("ni,ij->nj", e[:, k], D[k])
        lat = torch.einsum("ni,ij->nj", e_perp[:, k], D[k])
        rows += [fwd, -fwd, lat, -lat]
        rhs += [team.vx_max] * 2 + [team.vy_max] * 2
    yaw = torch.zeros(N, 6, 5, dtype=state.dtype, device=state.device)
    for j, col in enumerate((3, 4, 2)):
        yaw[:, 2 * j, col] = 1.0
        yaw[:, 2 * j + 1, col] = -1.0
    rhs += [team.omega_max] * 4 + [params.lower.omega_payload_max] * 2
    G = torch.cat([torch.stack(rows, 1), yaw], 1)
    h = state.new_tensor(rhs).expand(N, 14)
    return G, h


def collision_rows(
    state: Tensor, walls: Tensor, wall_mask: Tensor, params: SimParams,
    compiled: bool | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Control-barrier rows for the nearest walls of each body.

    Returns G (N, R, 5), h (N, R) and the witnesses' signed distances d (N, R).
    ``compiled``: the numba kernel (:func:`blct.kernels.collision_rows_batch`, same
    formulas) on CPU tensors without gradients by default; see
    :func:`blct.geometry.compiled_applies`.
    """
    team, low = params.team, params.lower
    K = min(low.walls_per_body, walls.shape[1])
    N = state.shape[0]
    bodies = team_boxes(state, team)  # (N, 3, 5)
    if compiled_applies(compiled, state, walls):
        return _collision_rows_compiled(state, bodies, walls, wall_mask, params, K)
    d_bw = box_box_signed_distance(bodies[:, :, None, :], walls[:, None, :, :])  # (N, 3, W)
    d_bw = torch.where(wall_mask[:, None, :], d_bw, torch.full_like(d_bw, FAR))
    d_near, idx = torch.topk(d_bw, K, dim=-1, largest=False)  # (N, 3, K)
    valid = d_near < FAR / 2
    sel = torch.gather(walls[:, None].expand(N, 3, -1, 5), 2, idx[..., None].expand(N, 3, K, 5))

    # (a) body corners against the wall: the two closest per (body, wall).
    corners = box_corners(bodies)  # (N, 3, 4, 2)
    d_c, _, n_c = point_box_distance(corners[:, :, None], sel[:, :, :, None])  # (N,3,K,4)
    d_c2, ci = torch.topk(d_c, 2, dim=-1, largest=False)
    p_c = torch.gather(corners[:, :, None].expand(N, 3, K, 4, 2), 3, ci[..., None].expand(
        N, 3, K, 2, 2))
    n_c2 = torch.gather(n_c, 3, ci[..., None].expand(N, 3, K, 2, 2))
    # (b) the wall corner closest to the body, with its closest point on the body.
    w_corners = box_corners(sel)  # (N, 3, K, 4, 2)
    d_w, closest, n_w = point_box_distance(w_corners, bodies[:, :, None, None])
    d_w1, wi = d_w.min(-1, keepdim=True)
    p_w = torch.gather(closest, 3, wi[..., None].expand(N, 3, K, 1, 2))
    n_w1 = -torch.gather(n_w, 3, wi[..., None].expand(N, 3, K, 1, 2))  # wall → body

    d = torch.cat([d_c2, d_w1], -1)  # (N, 3, K, 3)
    p = torch.cat([p_c, p_w], 3)  # (N, 3, K, 3, 2)
    n = torch.cat([n_c2, n_w1], 3)
    ok = valid[..., None].expand_as(d)

    # Velocity of material point p as a linear map of z, in the payload frame.
    th = state[:, 2]
    c, s = torch.cos(th), torch.sin(th)

    def to_payload(v: Tensor) -> Tensor:  # world vectors (N, ..., 2)
        shape = (N,) + (1,) * (v.ndim - 2)
        cc, ss = c.view(shape), s.view(shape)
        return torch.stack([cc * v[..., 0] + ss * v[..., 1], -ss * v[..., 0] + cc * v[..., 1]], -1)

    n_p = to_payload(n)
    centres = bodies[:, :, None, None, :2]  # (N, 3, 1, 1, 2)
    r = to_payload(p - centres)  # from each body's own centre
    coeff = torch.zeros(N, 3, K, 3, 5, dtype=state.dtype, device=state.device)
    coeff[..., 0] = n_p[..., 0]
    coeff[..., 1] = n_p[..., 1]
    spin = -n_p[..., 0] * r[..., 1] + n_p[..., 1] * r[..., 0]  # n·(ω × r) / ω
    half = 0.5 * team.link_length
    coeff[:, 0, ..., 2] = spin[:, 0]
    for k, sign in enumerate(SIGNS):
        coeff[:, k + 1, ..., 2] = n_p[:, k + 1, ..., 1] * sign * half
        coeff[:, k + 1, ..., 3 + k] = spin[:, k + 1]
    rhs = (low.alpha * (d - low.d_safe) / params.dt).clamp(max=H_CAP)
    G = torch.where(ok[..., None], -coeff, torch.zeros_like(coeff)).reshape(N, -1, 5)
    h = torch.where(ok, rhs, torch.full_like(rhs, H_CAP)).reshape(N, -1)
    return G, h, torch.where(ok, d, torch.full_like(d, FAR)).reshape(N, -1)


def _barrier_rows_into(
    state: Tensor, bodies: Tensor, walls: Tensor, wall_mask: Tensor, params: SimParams,
    K: int, G, h, d,
) -> None:
    """Run the compiled barrier-row kernel into preallocated numpy arrays (G, h, d),
    pre-filled with 0, :data:`H_CAP` and :data:`FAR`."""
    from . import kernels

    low = params.lower
    kernels.collision_rows_batch(
        float64_numpy(bodies), float64_numpy(state[:, 2]), float64_numpy(walls),
        wall_mask.contiguous().numpy(), K, 0.5 * params.team.link_length, low.alpha,
        low.d_safe, params.dt, H_CAP, FAR, G, h, d)


def _constraint_rows_compiled(
    state: Tensor, walls: Tensor, wall_mask: Tensor, params: SimParams
) -> dict[str, Tensor]:
    import numpy as np

    from . import kernels

    team, low = params.team, params.lower
    K = min(low.walls_per_body, walls.shape[1])
    N, R = state.shape[0], 3 * K * 3
    G, h = np.zeros((N, 14 + R, 5)), np.full((N, 14 + R), H_CAP)
    kernels.velocity_rows_batch(float64_numpy(state), 0.5 * team.link_length, team.vx_max,
                                team.vy_max, team.omega_max, low.omega_payload_max, G, h)
    _barrier_rows_into(state, team_boxes(state, team), walls, wall_mask, params, K,
                       G[:, 14:], h[:, 14:], np.full((N, R), FAR))
    return {"G": torch.from_numpy(G).to(state.dtype), "h": torch.from_numpy(h).to(state.dtype)}


def _collision_rows_compiled(
    state: Tensor, bodies: Tensor, walls: Tensor, wall_mask: Tensor, params: SimParams, K: int
) -> tuple[Tensor, Tensor, Tensor]:
    import numpy as np

    N, R = state.shape[0], 3 * K * 3
    G, h, d = np.zeros((N, R, 5)), np.full((N, R), H_CAP), np.full((N, R), FAR)
    _barrier_rows_into(state, bodies, walls, wall_mask, params, K, G, h, d)
    return tuple(torch.from_numpy(x).to(state.dtype) for x in (G, h, d))


def constraint_rows(
    state: Tensor, walls: Tensor, wall_mask: Tensor, params: SimParams,
    compiled: bool | None = None,
) -> dict[str, Tensor]:
    """The lower level's context: ``{"G": (N, m, 5), "h": (N, m)}``.

    On CPU without gradients both parts are written by the compiled kernels into one
    array (see :func:`blct.geometry.compiled_applies`); otherwise torch.
    """
    if compiled_applies(compiled, state, walls):
        return _constraint_rows_compiled(state, walls, wall_mask, params)
    Gv, hv = velocity_rows(state, params)
    Gc, hc, _ = collision_rows(state, walls, wall_mask, params)
    return {"G": torch.cat([Gv, Gc], 1), "h": torch.cat([hv, hc], 1)}


def box_only(context: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """The velocity-limit part of a context (for the tracking controller of baselines)."""
    return {"G": context["G"][:, :14], "h": context["h"][:, :14]}


class DQCTLowerLevel:
    """Builder ``(y, context) -> QP`` for :class:`bilevel.BilevelPolicy` (see module doc)."""

    def __init__(self, params: SimParams, dtype=torch.float64, device=None) -> None:
        self.W = objective_matrix(params, dtype, device)

    def __call__(self, y: Tensor, context: Mapping[str, Tensor]) -> QP:
        W = self.W.to(device=y.device, dtype=y.dtype)
        G, h = context["G"].to(y.dtype), context["h"].to(y.dtype)
        return QP.least_squares(W, y @ W.T, G, h)
