"""The DQCT lower level: the paper's Eq. 7–9 as a convex, always well-posed QP.

For a desired team command ``y`` the executed command is

    z* = argmin ‖V(z) − V(y)‖² + ε‖(ω₁, ω₂) − (y_ω₁, y_ω₂)‖²
         s.t.  |e(ψ_k)·v_k| ≤ v_x,max,  |e⊥(ψ_k)·v_k| ≤ v_y,max,  |ω_k| ≤ ω_max,
               |ω_p| ≤ ω_p,max,
               n·v_p(z) ≥ −α (d − d_safe)/Δt    for every collision witness,

with ``V(z) = (v₁, v₂)`` the robots' linear velocities. Everything is written in the
payload frame, so the objective matrix W is a constant. ε (``sim.lower.yaw_weight``) is
10 (docs/design.md §4.2): with a small ε a robot's yaw rate is the cheapest thing the QP can
change against a barrier row, so near a neck it swings the robots broadside, and the turn
back is then what the rows forbid (forward's hard split: 83 % with ε = 0.05, 98 % with 10,
ideal world). ``z = 0`` satisfies every row
whenever ``d ≥ d_safe`` (discrete-time CBF; :func:`barrier_rhs` states what a step
guarantees, :func:`squeeze_targets` when the target drops below d_safe).

Witnesses. Two boxes are apart by the least of their 8 vertex–box distances (each body
corner against the wall box, each wall corner against the body box), and each of those
is a convex function of the moving point, so its tangent row is a lower bound that only
the integration error can beat (:func:`integration_error_bound`). Per body the
``3·walls_per_body`` closest such pairs over *all* walls get a row (a pair found twice,
e.g. a wall corner shared by two walls, once), so every pair one step can bring near is
in the QP: a body's long edge beside a wall face shorter than it has both wall corners
(the single nearest wall corner per wall let a rotation push the other one into the
edge: 14 collisions in 126,000 adversarial steps from free poses), and a body at a turn's
inner corner or in a neck has the pairs of every wall there, not two walls' worth.

The state-dependent rows (G, h) are the *context* the simulator hands the policy; the
builder turns ``(y, context)`` into a :class:`bilevel.QP`. Row layout is fixed so a batch
has one shape: 14 velocity rows, then ``3 · 3·walls_per_body`` collision rows (payload,
robot 1, robot 2; each body's in ascending distance, padded with rows 0 ≤ :data:`H_CAP`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from torch import Tensor

from bilevel import QP
from bilevel._numba import Kernel
from blct.config import LowerParams, SimParams
from blct.lower.robust import barrier_rate
from blct.lower.row_kernels import (
    DUPLICATE_TOL,
    OPPOSED,
    SPARE_ROWS,
    SQUEEZE_SLACK,
    WITNESS_SPEED,
)
from blct.lower.rows import FAR, H_CAP, N_VELOCITY_ROWS
from blct.model.compiled import float64_numpy, kernel_applies
from blct.model.geometry import box_corners, point_box_distance
from blct.model.kinematics import SIGNS, robot_velocity_matrix, team_boxes, unit

REPEAT_LOOKBACK = 4  # how far back in distance order a repeated row is looked for


def objective_matrix(params: SimParams, dtype=torch.float64, device=None) -> Tensor:
    """Constant W (6, 5) with ‖W(z − y)‖² the lower-level objective."""
    D = robot_velocity_matrix(params.team.link_length, dtype, device)
    yaw = torch.zeros(2, 5, dtype=dtype, device=device)
    yaw[0, 3] = yaw[1, 4] = math.sqrt(params.lower.yaw_weight)
    return torch.cat([D[0], D[1], yaw], 0)


def num_rows(lower: LowerParams) -> int:
    """Rows of the QP for maps with at least ``walls_per_body`` walls."""
    return N_VELOCITY_ROWS + 3 * witness_slots(lower.walls_per_body)


def integration_error_bound(params: SimParams, reach: float | None = None) -> float:
    """ε (m): how far the true clearance after one step can fall below the barrier rows'
    linear prediction ``d + Δt·n·v_p(z)``, for any command within the velocity rows.

    Each row is the tangent of a convex function: the signed distance of a point to a
    box. So a body corner against a wall, ``d(p') ≥ d(p) + n·(p' − p)``, and a wall corner
    ``w`` against a body, ``d(w, A') = d(g⁻¹w, A) ≥ d(w, A) + n·(g⁻¹w − w)`` (``g`` the
    body's rigid motion over the step), hold exactly; the only error is that of the
    displacement ``p' − p`` (``g⁻¹w − w``) against its first-order value ``Δt·v_p``:

    * payload (a constant twist, exact SE(2) step): a point moves on a circle, chord vs
      tangent: ``≤ |u|Δt·φ_p/2`` with φ_p = ω_p,max·Δt and |u| the point's speed,
      ``≤ a·U + ω_p,max·(h_y + r)`` for U the robots' speed bound ``hypot(v_x, v_y)`` and
      ``a = (h_x + r)/(L/2)`` (the velocity field along the payload is affine);
    * a robot's corner: its centre rides the payload's circle, its heading turns by
      ``φ_r = ω_max·Δt`` about it: ``≤ UΔt·φ_p/2 + ρ·φ_r²/2`` (ρ its half-diagonal);
    * a wall corner against a robot: the robot's frame turns while its centre moves, so
      ``g⁻¹w − w − Δt·v = (R(−φ_r) − I + φ_r J) r − ∫(R(ω_p s − φ_r) − I) u ds``, i.e.
      ``≤ (ρ + r)·φ_r²/2 + UΔt·(φ_r + φ_p/2)``, reached with the robot and the payload
      turning in opposite senses while translating at full speed.

    ``reach`` (default 2·d_safe) is how far beyond the body the witnesses that can bind
    lie (r above). With the defaults ε ≈ 15.7 mm, the last case's Coriolis-like term
    ``UΔt·φ_r`` (the robot's edge turning while it slides along it) dominating.
    """
    team, low = params.team, params.lower
    r = 2 * low.d_safe if reach is None else reach
    phi_p, phi_r = low.omega_payload_max * params.dt, team.omega_max * params.dt
    U = math.hypot(team.vx_max, team.vy_max)
    hx, hy = 0.5 * team.payload_length, 0.5 * team.payload_width
    a = (hx + r) / (0.5 * team.link_length)
    payload = (a * U + low.omega_payload_max * (hy + r)) * params.dt * phi_p / 2
    rho = 0.5 * math.hypot(team.robot_length, team.robot_width)
    robot_corner = U * params.dt * phi_p / 2 + rho * phi_r**2 / 2
    wall_corner = (rho + r) * phi_r**2 / 2 + U * params.dt * (phi_r + phi_p / 2)
    return max(payload, robot_corner, wall_corner)


def witness_reach(params: SimParams) -> float:
    """Signed distance (m) from which a vertex-box pair gets no barrier row: its barrier
    would allow an approach faster than ``WITNESS_SPEED``, which no point reaches
    (:func:`check_reach`): ``d_safe + WITNESS_SPEED·Δt/α``, 0.55 m with the defaults."""
    low = params.lower
    return low.d_safe + WITNESS_SPEED * params.dt / barrier_rate(params)


def check_reach(params: SimParams) -> None:
    """Raise unless no witness can approach faster than ``WITNESS_SPEED`` (2.5 m/s), the
    reason pairs beyond :func:`witness_reach` get no row.

    A row's rate is ``n·v_p(z)`` for a point p *on* the body (a body corner, or the
    closest point to a wall corner), so it is at most ``U + ω·ρ``: U the robots' speed
    bound ``hypot(v_x, v_y)`` (which also bounds the payload centre, their midpoint), ω
    the larger turn-rate limit, ρ the larger half-diagonal. 1.47 m/s with the defaults.
    """
    team, low = params.team, params.lower
    w = max(team.omega_max, low.omega_payload_max)
    rho = 0.5 * max(math.hypot(team.payload_length, team.payload_width),
                    math.hypot(team.robot_length, team.robot_width))
    speed = math.hypot(team.vx_max, team.vy_max) + w * rho
    if not speed < WITNESS_SPEED:
        raise ValueError(
            f"barrier rows are written for vertex-box pairs whose points approach at most "
            f"blct.lower.row_kernels.WITNESS_SPEED = {WITNESS_SPEED} m/s, but with these limits a "
            f"point can approach at {speed:.2f} m/s: raise it or lower the speed limits")


def velocity_rows(state: Tensor, params: SimParams) -> tuple[Tensor, Tensor]:
    """Anisotropic box, yaw-rate and payload turn-rate rows: (N, V, 5), (N, V) with
    V = :data:`~blct.lower.rows.N_VELOCITY_ROWS` (14)."""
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
    h = state.new_tensor(rhs).expand(N, N_VELOCITY_ROWS)
    return G, h


def witness_slots(K: int) -> int:
    """Barrier rows per body for ``K = min(walls_per_body, walls)``: ``3·K``."""
    return 3 * K


def barrier_rhs(d: Tensor, params: SimParams, target: Tensor | None = None) -> Tensor:
    """Allowed approach speed ``min(α(d − target)/Δt, H_CAP)`` of a witness at signed
    distance ``d`` (target ``d_safe`` unless :func:`squeeze_targets` lowers it): the
    discrete-time barrier, the predicted clearance ``d + Δt·n·v_p`` keeps ``(1 − α)`` of
    its excess over the target, ``z = 0`` feasible whenever ``d ≥ target``.

    Guarantees with the complete witness set (module doc) and ε of
    :func:`integration_error_bound`, for a solved step: from ``d ≥ d_safe`` the true
    clearance after it is ≥ ``d_safe − ε``; from any ``d``, ≥ ``d + α(d_safe − d) − ε ≥
    α·d_safe − ε`` > 0 (25 − 15.7 mm with the defaults), so no solved step ends in a wall;
    repeated worst-case errors settle no lower than ``d_safe − ε/α``. A faster recovery
    below d_safe (rate 1) would keep ``d_safe − ε`` invariant but contradicts itself in a
    0.40 m neck (one side must recover δ, the other may give only αδ) and made
    relaxed steps 4× more frequent; a slower one (∝ d near the wall) lets the
    integration error win: 61 solved steps ended in walls in 10⁵ (forward).
    """
    low = params.lower
    gap = d - (low.d_safe if target is None else target)
    return (barrier_rate(params) * gap / params.dt).clamp(max=H_CAP)


def collision_rows(
    state: Tensor, walls: Tensor, wall_mask: Tensor, params: SimParams,
    kernel: Kernel = "auto",
) -> tuple[Tensor, Tensor, Tensor]:
    """Control-barrier rows: the team's ``R = 3·3K`` closest vertex-box pairs.

    Candidates, per (body, valid wall): each body corner against the wall box and each
    wall corner against the body box (at its closest point on the body), 8 per pair of
    boxes, closer than :func:`witness_reach`; of the ``R + SPARE_ROWS`` closest (over all
    bodies and walls, ascending; ties: lower body, wall, then body corners 0–3 before wall
    corners 0–3) the first R whose row does not repeat an earlier one (to
    ``DUPLICATE_TOL``) get a row; fewer leave padding rows (0, :data:`H_CAP`, distance
    :data:`FAR`). The slots go where the walls are: a robot at a turn's inner corner,
    beside the outer wall too, needs 7 and the payload between the robots then few (6 per
    body left one out).

    Returns G (N, R, 5), h (N, R) and the witnesses' signed distances d (N, R).
    ``kernel``: the numba kernel (:func:`blct.lower.row_kernels.collision_rows_batch`, same
    formulas) on CPU tensors without gradients by default; see
    :func:`blct.model.compiled.kernel_applies`.
    """
    check_reach(params)
    team = params.team
    K = min(params.lower.walls_per_body, walls.shape[1])
    R = 3 * witness_slots(K)
    N, W = state.shape[0], walls.shape[1]
    bodies = team_boxes(state, team)  # (N, 3, 5)
    if kernel_applies(kernel, state, walls):
        return _collision_rows_compiled(state, bodies, walls, wall_mask, params, K)
    # (a) body corners against each wall, (b) wall corners against each body.
    corners = box_corners(bodies)[:, :, None].expand(N, 3, W, 4, 2)
    d_c, _, n_c = point_box_distance(corners, walls[:, None, :, None])  # (N, 3, W, 4)
    w_corners = box_corners(walls)[:, None].expand(N, 3, W, 4, 2)
    d_w, p_w, n_w = point_box_distance(w_corners, bodies[:, :, None, None])
    d = torch.cat([d_c, d_w], -1)  # (N, 3, W, 8)
    d = torch.where(wall_mask[:, None, :, None], d, torch.full_like(d, FAR)).flatten(2)
    p = torch.cat([corners, p_w], -2).flatten(2, 3)  # material point on the body
    n = torch.cat([n_c, -n_w], -2).flatten(2, 3)  # unit normal from the wall to the body

    # Velocity of material point p as a linear map of z, in the payload frame.
    th = state[:, 2]
    c, s = torch.cos(th), torch.sin(th)

    def to_payload(v: Tensor) -> Tensor:  # world vectors (N, ..., 2)
        shape = (N,) + (1,) * (v.ndim - 2)
        cc, ss = c.view(shape), s.view(shape)
        return torch.stack([cc * v[..., 0] + ss * v[..., 1], -ss * v[..., 0] + cc * v[..., 1]], -1)

    n_p = to_payload(n)
    r = to_payload(p - bodies[:, :, None, :2])  # from each body's own centre
    coeff = torch.zeros(*d.shape, 5, dtype=state.dtype, device=state.device)
    coeff[..., 0] = n_p[..., 0]
    coeff[..., 1] = n_p[..., 1]
    spin = -n_p[..., 0] * r[..., 1] + n_p[..., 1] * r[..., 0]  # n·(ω × r) / ω
    half = 0.5 * team.link_length
    coeff[:, 0, :, 2] = spin[:, 0]
    for k, sign in enumerate(SIGNS):
        coeff[:, k + 1, :, 2] = n_p[:, k + 1, :, 1] * sign * half
        coeff[:, k + 1, :, 3 + k] = spin[:, k + 1]
    d, G = d.flatten(1), -coeff.flatten(1, 2)  # (N, 24W), (N, 24W, 5): all bodies
    d = torch.where(d < witness_reach(params), d, torch.full_like(d, FAR))
    L = min(R + SPARE_ROWS, d.shape[1])  # the candidates the kernel keeps
    order = torch.sort(d, dim=-1, stable=True).indices[:, :L]
    d = torch.gather(d, 1, order)
    G = torch.gather(G, 1, order[..., None].expand(-1, -1, 5))

    # A row equal to an earlier one is the same witness found twice (a wall corner shared
    # by two walls, a corner-corner pair from both sides): skipped. Equal rows have equal
    # distances, so they sit within a few places of each other in the sorted order.
    key = torch.cat([d[..., None], G], -1)
    repeat = torch.zeros_like(d, dtype=torch.bool)
    for lag in range(1, min(REPEAT_LOOKBACK, d.shape[-1] - 1) + 1):
        ref = key[:, :-lag]
        same = ((key[:, lag:] - ref).abs() <= DUPLICATE_TOL * (1.0 + ref.abs())).all(-1)
        repeat[:, lag:] |= same
    pos = torch.arange(L, device=d.device).expand_as(d)
    pick = torch.sort(torch.where(repeat, pos + L, pos), dim=-1).indices[:, :R]
    d = torch.gather(d, 1, pick)
    G = torch.gather(G, 1, pick[..., None].expand(-1, -1, 5))
    ok = ~torch.gather(repeat, 1, pick) & (d < FAR / 2)
    G = torch.where(ok[..., None], G, torch.zeros_like(G))
    d = torch.where(ok, d, torch.full_like(d, FAR))
    h = torch.where(ok, barrier_rhs(d, params, squeeze_targets(G, d, ok, params)),
                    torch.full_like(d, H_CAP))
    return G, h, d


def squeeze_targets(G: Tensor, d: Tensor, ok: Tensor, params: SimParams) -> Tensor:
    """Clearance each barrier row aims for, (N, R): ``d_safe``, except for a witness
    squeezed by an opposed one (translation normals more than 120° apart: a body between
    two walls, the team across a corridor) whose clearances ``d ≤ d'`` sum to less than
    2·d_safe: the deeper aims for ``t = min(d_safe, d + (d' − d)/(2α))``, the other for
    ``d + d' − t``, both less half the slack below.

    Why: there the two rows asking for d_safe contradict each other (moving away from
    one wall is moving towards the other); the QP is infeasible and its ℓ1 relaxation
    satisfies the side with more rows by pushing the body into the other wall (4
    collisions in 10⁵ steps from free poses in the forward bottleneck, 1 in the right
    turn, all relaxed steps). These targets ask for one motion: the deeper recovers what
    the other yields, a step towards the middle (with α = ½: to the middle), each less
    half a slack ``min(SQUEEZE_SLACK, 2·d_safe − d − d')`` of 0.2 mm (exactly matched
    targets leave a feasible set without interior, which the solver reported FAILED; a
    slack of a fifth of the smaller gap let the adversary close a wedge step by step),
    and they are d_safe on the boundary of the squeeze, so the rows change continuously. Aiming both
    at the mean instead recovered a quarter as much and let the integration error win
    from 1 mm gaps; reconciling only one body's walls left the team wedged across a
    corridor relaxed. Targets drop below d_safe only in a squeeze, so ``z = 0`` stays
    feasible whenever every ``d ≥ d_safe`` and the guarantees of :func:`barrier_rhs`
    from the safe set are unchanged.
    """
    low = params.lower
    n = -G[..., :2]  # the payload-frame normals (unit)
    opposed = (n @ n.transpose(-1, -2) < -OPPOSED) & ok[:, :, None] & ok[:, None, :]
    opposed &= ~torch.eye(d.shape[-1], dtype=torch.bool, device=d.device)
    inf = torch.full(opposed.shape, math.inf, dtype=d.dtype, device=d.device)
    m = torch.where(opposed, d[:, None, :], inf).amin(-1)  # the closest opposed witness
    lo, hi = torch.minimum(d, m), torch.maximum(d, m)
    deep = (lo + (hi - lo) / (2 * barrier_rate(params))).clamp(max=low.d_safe)
    deficit = 2 * low.d_safe - d - m
    target = torch.where(d <= m, deep, d + m - deep) - 0.5 * deficit.clamp(max=SQUEEZE_SLACK)
    return torch.where(deficit > 0, target, torch.full_like(d, low.d_safe))


def _barrier_rows_into(
    state: Tensor, bodies: Tensor, walls: Tensor, wall_mask: Tensor, params: SimParams,
    K: int, G, h, d,
) -> None:
    """Run the compiled barrier-row kernel into preallocated numpy arrays (G, h, d),
    pre-filled with 0, :data:`H_CAP` and :data:`FAR`."""
    from blct.lower import row_kernels as kernels

    low = params.lower
    kernels.collision_rows_batch(
        float64_numpy(bodies), float64_numpy(state[:, 2]), float64_numpy(walls),
        wall_mask.contiguous().numpy(), K, 0.5 * params.team.link_length, barrier_rate(params),
        low.d_safe, params.dt, H_CAP, FAR, G, h, d)


def _constraint_rows_compiled(
    state: Tensor, walls: Tensor, wall_mask: Tensor, params: SimParams
) -> dict[str, Tensor]:
    import numpy as np

    from blct.lower import row_kernels as kernels

    team, low = params.team, params.lower
    K = min(low.walls_per_body, walls.shape[1])
    N, R = state.shape[0], 3 * witness_slots(K)
    V = N_VELOCITY_ROWS
    G, h = np.zeros((N, V + R, 5)), np.full((N, V + R), H_CAP)
    kernels.velocity_rows_batch(float64_numpy(state), 0.5 * team.link_length, team.vx_max,
                                team.vy_max, team.omega_max, low.omega_payload_max, G, h)
    _barrier_rows_into(state, team_boxes(state, team), walls, wall_mask, params, K,
                       G[:, V:], h[:, V:], np.full((N, R), FAR))
    return {"G": torch.from_numpy(G).to(state.dtype), "h": torch.from_numpy(h).to(state.dtype)}


def _collision_rows_compiled(
    state: Tensor, bodies: Tensor, walls: Tensor, wall_mask: Tensor, params: SimParams, K: int
) -> tuple[Tensor, Tensor, Tensor]:
    import numpy as np

    N, R = state.shape[0], 3 * witness_slots(K)
    G, h, d = np.zeros((N, R, 5)), np.full((N, R), H_CAP), np.full((N, R), FAR)
    _barrier_rows_into(state, bodies, walls, wall_mask, params, K, G, h, d)
    return (torch.from_numpy(G).to(state.dtype), torch.from_numpy(h).to(state.dtype),
            torch.from_numpy(d).to(state.dtype))


def constraint_rows(
    state: Tensor, walls: Tensor, wall_mask: Tensor, params: SimParams,
    kernel: Kernel = "auto",
) -> dict[str, Tensor]:
    """The lower level's context: ``{"G": (N, m, 5), "h": (N, m)}``.

    On CPU without gradients both parts are written by the compiled kernels into one
    array (see :func:`blct.model.compiled.kernel_applies`); otherwise torch.
    """
    check_reach(params)
    if kernel_applies(kernel, state, walls):
        return _constraint_rows_compiled(state, walls, wall_mask, params)
    Gv, hv = velocity_rows(state, params)
    Gc, hc, _ = collision_rows(state, walls, wall_mask, params)
    return {"G": torch.cat([Gv, Gc], 1), "h": torch.cat([hv, hc], 1)}


def box_only(context: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """The velocity-limit part of a context (for the tracking controller of baselines)."""
    return {"G": context["G"][:, :N_VELOCITY_ROWS], "h": context["h"][:, :N_VELOCITY_ROWS]}


class DQCTLowerLevel:
    """Builder ``(y, context) -> QP`` for :class:`bilevel.BilevelPolicy` (see module doc)."""

    def __init__(self, params: SimParams, dtype=torch.float64, device=None) -> None:
        check_reach(params)
        self.W = objective_matrix(params, dtype, device)

    def __call__(self, y: Tensor, context: Mapping[str, Tensor]) -> QP:
        W = self.W.to(device=y.device, dtype=y.dtype)
        G, h = context["G"].to(y.dtype), context["h"].to(y.dtype)
        return QP.least_squares(W, y @ W.T, G, h)
