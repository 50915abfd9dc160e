"""Collision-free from any free pose, not only from the start poses (issue 11, item 6).

The lower level's barrier rows are a one-step condition: from *any* state they must keep
the team out of the walls, whatever the desired command. The start poses of the test
sets are easy (centred in a corridor); the hard ones are edge-on: a body's long edge
parallel to and a few centimetres from a wall face shorter than that edge (the forward
bottleneck's blocks, the turns' wall ends), a body corner beside a wall corner, then
commands that spin the team as fast as the limits allow, push it into the nearest wall,
slide it along the wall, or alternate. This file samples such free poses (plus uniform
free poses and the test sets' starts) in every scenario, drives them with random and
adversarial commands through the QP (native backend) and the simulator (its fused
compiled step, as in training), and checks every state after a step with an
independent oracle: shapely polygons for overlap and distance.

Criteria: no step ends in a penetration (shapely, and the simulator's own test); every
step that starts in the safe set (clearance ≥ d_safe) has its QP solved, not relaxed,
and ends with clearance ≥ ``d_safe − ε``, ε the integration-error bound of
:func:`blct.lower.qp.integration_error_bound` (the barrier rows are linear in the
command, the simulator integrates SE(2) exactly); no QP fails.

The CI version runs a few thousand steps per scenario; the ``slow`` one ≥ 10⁵ per
scenario (``-m slow``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
import torch

from bilevel import FAILED, RELAXED, SOLVED, QPLayer
from blct import scenarios
from blct.config import RATE_ROWS_WALLS, LowerParams, SimParams
from blct.envs.helpers import _RecordingSim
from blct.lower.qp import (
    DQCTLowerLevel,
    collision_rows,
    constraint_rows,
    integration_error_bound,
)
from blct.model.geometry import (
    any_overlap,
    box_box_distance,
    box_corners,
    point_box_signed_distance,
)
from blct.model.kinematics import integrate, saturate, team_boxes
from blct.scenarios.geodesic import UNREACHABLE
from tests.shapely_oracle import overlap_and_distance

PARAMS = SimParams()
KINDS = ("edge", "corner", "uniform", "start")
MODES = ("random", "spin", "seek", "alternate", "slide", "rotate")


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# ---------------------------------------------------------------------- maps
def make_pool(scenario: str, n_test: int, n_hard: int, seed: int = 0):
    """The first ``n_test`` instances of the standard test set and ``n_hard`` maps of the
    hard regime (near-limit necks and turns), one pool."""
    params = scenarios.test_set_params(scenario)[:n_test]
    layouts = [scenarios.from_params(p) for p in params]
    rng = np.random.default_rng([seed, 11])
    layouts += [scenarios.generate(scenario, rng, "hard") for _ in range(n_hard)]
    return scenarios.stack(layouts)


# ---------------------------------------------------------------------- free poses
def _rot(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def _team_state(body: np.ndarray, pose: np.ndarray, rng: np.random.Generator):
    """States whose body ``body`` (0 payload, 1/2 robot) has pose ``(x, y, heading)``.

    The rest of the team as it drives: a robot's payload heading along that robot's own
    heading or opposite (single file) half the time, else any; the other headings along
    the payload or across it (single file, side by side), ± 15°."""
    m = len(body)
    half = 0.5 * PARAMS.team.link_length
    x, y, h = pose[:, 0], pose[:, 1], pose[:, 2]
    along = h + math.pi * rng.integers(2, size=m) + rng.normal(0, 0.2, m)
    theta = np.where(rng.uniform(size=m) < 0.5, along, rng.uniform(-math.pi, math.pi, m))
    th = np.where(body == 0, h, theta)
    psi = th[:, None] + 0.5 * math.pi * rng.integers(4, size=(m, 2)) \
        + rng.normal(0, 0.25, (m, 2))
    sign = np.where(body == 1, 1.0, np.where(body == 2, -1.0, 0.0))
    xp, yp = x - sign * half * np.cos(th), y - sign * half * np.sin(th)
    p1 = np.where(body == 1, h, psi[:, 0])
    p2 = np.where(body == 2, h, psi[:, 1])
    return np.stack([xp, yp, th, p1, p2], -1)


def _halves(body: np.ndarray) -> np.ndarray:
    t = PARAMS.team
    pay = (0.5 * t.payload_length, 0.5 * t.payload_width)
    rob = (0.5 * t.robot_length, 0.5 * t.robot_width)
    return np.where((body == 0)[:, None], np.array(pay), np.array(rob))


def _candidates(pool, kind: str, m: int, rng: np.random.Generator):
    """``m`` candidate states of one kind (not yet checked for being free)."""
    walls, mask = pool.walls.double().numpy(), pool.wall_mask.numpy()
    P = walls.shape[0]
    idx = rng.integers(P, size=m)
    body = rng.integers(3, size=m)
    if kind == "start":
        return pool.start.double().numpy()[idx], idx
    if kind == "uniform":
        valid = np.where(mask[..., None], walls[..., :2], np.nan)
        lo, hi = np.nanmin(valid, 1)[idx], np.nanmax(valid, 1)[idx]
        xy = lo + rng.uniform(size=(m, 2)) * (hi - lo)
        ang = rng.uniform(-math.pi, math.pi, (m, 3))
        return np.concatenate([xy, ang], -1), idx
    # a random valid wall of each instance
    order = np.argsort(~mask, axis=1, kind="stable")  # valid walls first
    w = order[idx, (rng.uniform(size=m) * mask.sum(1)[idx]).astype(int)]
    wall = walls[idx, w]  # (m, 5)
    R = _rot(wall[:, 2])
    half = _halves(body)
    if kind == "edge":
        # A face of the wall; the body's long edge (80 %) or short edge parallel to it at
        # a gap of 0-10 cm, anywhere along it (overhanging either end), a tilt sometimes.
        face = rng.integers(4, size=m)
        x_face = face % 2 == 0
        sgn = np.where(face < 2, 1.0, -1.0)
        n_loc = np.where(x_face[:, None], np.stack([sgn, 0 * sgn], -1),
                         np.stack([0 * sgn, sgn], -1))
        t_loc = np.where(x_face[:, None], np.array([0.0, 1.0]), np.array([1.0, 0.0]))
        off = np.where(x_face, wall[:, 3], wall[:, 4])
        length = np.where(x_face, wall[:, 4], wall[:, 3])
        n = np.einsum("mij,mj->mi", R, n_loc)
        t = np.einsum("mij,mj->mi", R, t_loc)
        long_edge = rng.uniform(size=m) < 0.8
        along = np.where(long_edge, half[:, 0], half[:, 1])  # half-length along the face
        across = np.where(long_edge, half[:, 1], half[:, 0])
        gap = np.where(rng.uniform(size=m) < 0.5, rng.uniform(0.0005, 0.05, m),
                       rng.uniform(0.05, 0.1, m))
        s = rng.uniform(-1, 1, m) * (length + along)
        centre = wall[:, :2] + n * (off + gap + across)[:, None] + t * s[:, None]
        t_ang = np.arctan2(t[:, 1], t[:, 0])
        heading = np.where(long_edge, t_ang, t_ang + 0.5 * math.pi)
        heading += math.pi * rng.integers(2, size=m)
        tilt = np.where(rng.uniform(size=m) < 0.5, rng.uniform(-0.05, 0.05, m), 0.0)
        pose = np.concatenate([centre, (heading + tilt)[:, None]], -1)
    else:  # "corner": a body corner within 10 cm of a wall corner, any orientation
        wc = rng.integers(4, size=m)
        sx = np.where((wc == 0) | (wc == 3), 1.0, -1.0)
        sy = np.where(wc < 2, 1.0, -1.0)
        corner = wall[:, :2] + np.einsum("mij,mj->mi", R, np.stack(
            [sx * wall[:, 3], sy * wall[:, 4]], -1))
        beta = rng.uniform(-math.pi, math.pi, m)
        rho = rng.uniform(0.0005, 0.1, m)
        target = corner + rho[:, None] * np.stack([np.cos(beta), np.sin(beta)], -1)
        heading = rng.uniform(-math.pi, math.pi, m)
        bc = rng.integers(4, size=m)
        bsx = np.where((bc == 0) | (bc == 3), 1.0, -1.0)
        bsy = np.where(bc < 2, 1.0, -1.0)
        local = np.stack([bsx * half[:, 0], bsy * half[:, 1]], -1)
        centre = target - np.einsum("mij,mj->mi", _rot(heading), local)
        pose = np.concatenate([centre, heading[:, None]], -1)
    return _team_state(body, pose, rng), idx


def _is_free(pool, states: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """No body within 0.1 mm of a wall (bodies grown by that, overlap test) and the
    payload inside the map."""
    st = torch.as_tensor(states)
    bodies = team_boxes(st, PARAMS.team)
    bodies[..., 3:] += 1e-4
    walls = pool.walls.double()[torch.as_tensor(idx)]
    mask = pool.wall_mask[torch.as_tensor(idx)]
    free = ~any_overlap(bodies, walls, mask)
    inside = pool.geodesic(torch.as_tensor(idx), st[:, :2].to(pool.walls.dtype)) \
        < 0.5 * UNREACHABLE
    return (free & inside).numpy()


def pinched(pool, states: np.ndarray, idx: np.ndarray, gap: float) -> np.ndarray:
    """Whether two body-wall pairs closer than ``gap`` push the team in opposed directions
    (normals more than 120° apart): a body, or the team, wedged between opposed walls."""
    st = torch.as_tensor(states)
    walls = pool.walls.double()[torch.as_tensor(idx)]
    mask = pool.wall_mask[torch.as_tensor(idx)]
    d, _, _, n = box_box_distance(team_boxes(st, PARAMS.team)[:, :, None], walls[:, None])
    close = ((d < gap) & mask[:, None]).flatten(1)  # (S, 3W)
    n = n.flatten(1, 2)
    opposed = (n @ n.transpose(1, 2) < -0.5) & close[:, :, None] & close[:, None, :]
    return opposed.flatten(1).any(-1).numpy()


def sample_free_poses(pool, n: int, rng: np.random.Generator,
                      weights=(0.5, 0.25, 0.15, 0.10), pinch: float | None = None):
    """``n`` free states (``(n, 5)``), their instances and kinds (indices into KINDS).

    ``pinch``: also reject poses :func:`pinched` within that gap (see :func:`rollout`).
    """
    counts = rng.multinomial(n, weights)
    out_s, out_i, out_k = [], [], []
    for k, (kind, want) in enumerate(zip(KINDS, counts)):
        got = 0
        while got < want:
            s, i = _candidates(pool, kind, max(64, 4 * (want - got)), rng)
            keep = _is_free(pool, s, i)
            if pinch is not None:
                keep &= ~pinched(pool, s, i, pinch)
            s, i = s[keep][: want - got], i[keep][: want - got]
            out_s.append(s)
            out_i.append(i)
            out_k.append(np.full(len(i), k))
            got += len(i)
    perm = rng.permutation(n)
    return (np.concatenate(out_s)[perm], np.concatenate(out_i)[perm],
            np.concatenate(out_k)[perm])


# ---------------------------------------------------------------------- oracle
def shapely_clearance(states: np.ndarray, index: np.ndarray, pool):
    """Per state: (any body penetrates a wall, smallest body-wall distance), by shapely."""
    st = torch.as_tensor(states, dtype=torch.float64)
    boxes = box_corners(team_boxes(st, PARAMS.team)).numpy()  # (S, 3, 4, 2)
    walls = box_corners(pool.walls.double()[torch.as_tensor(index)]).numpy()
    mask = pool.wall_mask[torch.as_tensor(index)].numpy()
    return overlap_and_distance(shapely.polygons(boxes), shapely.polygons(walls), mask)


# ---------------------------------------------------------------------- commands
def _nearest(sim):
    """Per env: unit normal from the body nearest a wall towards that wall (world) and the
    wall's tangent."""
    walls, mask = sim.walls()
    st = sim.state.double()
    d, _, _, normal = box_box_distance(team_boxes(st, sim.params.team)[:, :, None],
                                       walls.double()[:, None])
    d = torch.where(mask[:, None], d, torch.full_like(d, math.inf))
    k = d.flatten(1).argmin(1)
    towards = -normal.flatten(1, 2)[torch.arange(sim.num_envs), k]
    return towards, torch.stack([-towards[:, 1], towards[:, 0]], -1)


def commands(sim, mode: torch.Tensor, signs: torch.Tensor, t: int, g: torch.Generator):
    """Desired commands (far outside the limits: the QP decides what runs) per ``mode``
    (indices into MODES); ``signs`` (N, 4) ±1 fixed per env and segment."""
    n = sim.num_envs
    scale = sim.action_scale.double()
    th = sim.state[:, 2].double()
    c, s = torch.cos(th), torch.sin(th)

    def local(v):  # world -> payload frame
        return torch.stack([c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1]], -1)

    towards, tangent = _nearest(sim)
    flip = 1.0 if t % 2 == 0 else -1.0
    big = 10.0 * scale
    y = torch.randn(n, 5, generator=g, dtype=torch.float64) * 3 * scale  # random
    spin = torch.cat([torch.randn(n, 2, generator=g, dtype=torch.float64) * scale[:2],
                      signs[:, :3] * big[2:]], -1)
    seek = torch.cat([local(towards) * big[0], signs[:, :1] * big[2:3],
                      torch.randn(n, 2, generator=g, dtype=torch.float64) * 3 * scale[3:]], -1)
    alternate = torch.cat([local(towards + flip * signs[:, 3:4] * tangent) * big[0],
                           flip * signs[:, :3] * big[2:]], -1)
    slide = torch.cat([local(towards + 2 * signs[:, 3:4] * tangent) * big[0],
                       signs[:, :3] * big[2:]], -1)
    rotate = torch.cat([torch.zeros(n, 2, dtype=torch.float64),
                        (1.0 if (t // 3) % 2 == 0 else -1.0) * signs[:, :3] * big[2:]], -1)
    for k, cmd in enumerate((y, spin, seek, alternate, slide, rotate)):
        y = torch.where((mode == k)[:, None], cmd, y)
    return y


# ---------------------------------------------------------------------- rollout
def rollout(scenario: str, n_envs: int, segments: int, seg_len: int, seed: int = 0,
            n_test: int = 12, n_hard: int = 6, params: SimParams = PARAMS,
            pinch: float | None = -1.0):
    """``segments`` times: put ``n_envs`` environments at fresh free poses, run ``seg_len``
    steps of adversarial commands through the QP; every state after a step goes to the
    oracle. Returns the figures (see the module docstring).

    ``pinch`` (default: ε): free poses wedged between opposed walls closer than that on
    both sides are not sampled (``None``: they are). From there a step can recover only
    what the wedge allows (:func:`blct.lower.qp.squeeze_targets`), less than the
    integration error of a full-speed spin (measured: 1 collision in 3·10⁵ steps with
    them); from anywhere else a solved step ends at least ``α·d_safe − ε`` from the walls.
    The rollouts go on from wherever the commands take the team, wedged or not.
    """
    if pinch is not None and pinch < 0:
        pinch = integration_error_bound(params)
    pool = make_pool(scenario, n_test, n_hard, seed)
    rng = np.random.default_rng([seed, 3])
    g = torch.Generator().manual_seed(seed)
    sim = _RecordingSim(pool, n_envs, params, seed=seed)
    sim.reset(seed=seed)
    lower, layer = DQCTLowerLevel(params), QPLayer("native", "detached")
    post, index, status, kinds, modes, pre_clear = [], [], [], [], [], []
    sim_collisions = 0
    for _ in range(segments):
        st, ix, kind = sample_free_poses(pool, n_envs, rng, pinch=pinch)
        sim.reset()
        sim.index = torch.as_tensor(ix)
        sim.state = torch.as_tensor(st, dtype=sim.dtype)
        sim.prev_dist = pool.geodesic(sim.index, sim.state[:, :2]).to(sim.dtype)
        ctx = sim.context()
        mode = torch.as_tensor(rng.integers(len(MODES), size=n_envs))
        signs = torch.as_tensor(rng.choice([-1.0, 1.0], size=(n_envs, 4)))
        kind = torch.as_tensor(kind)
        for t in range(seg_len):
            pre = sim.state.double().numpy().copy()
            pre_ix = sim.index.numpy().copy()
            y = commands(sim, mode, signs, t, g)
            z, info = layer(lower(y, ctx))
            _, _, term, trunc, ctx, sinfo = sim.step(z.to(sim.dtype))
            done = term | trunc
            if bool(done.any()):
                sim_collisions += int(sinfo["episode_metrics"]["collision"][done].sum())
            after = torch.where(done[:, None], sim.final_state, sim.state)
            post.append(after.double().numpy())
            index.append(torch.where(done, sim.final_index, sim.index).numpy())
            status.append(info.status.numpy())
            kinds.append(kind.numpy())
            modes.append(mode.numpy())
            pre_clear.append((pre, pre_ix))
            kind = torch.where(done, len(KINDS) - 1, kind)  # reset: a test-set start
    post, index = np.concatenate(post), np.concatenate(index)
    hit, dist = shapely_clearance(post, index, pool)
    _, before = shapely_clearance(np.concatenate([p for p, _ in pre_clear]),
                                  np.concatenate([i for _, i in pre_clear]), pool)
    status = np.concatenate(status)
    solved = status == SOLVED
    eps = integration_error_bound(params)
    return {
        "scenario": scenario, "steps": int(hit.size), "collisions": int(hit.sum()),
        "sim_collisions": sim_collisions,
        "min_clearance": float(dist.min()),
        "min_clearance_solved": float(dist[solved].min()) if solved.any() else math.inf,
        "min_clearance_from_safe": float(dist[before >= params.lower.d_safe].min()),
        "relaxed": int((status == RELAXED).sum()), "failed": int((status == FAILED).sum()),
        "relaxed_from_safe": int(((status == RELAXED) & (before >= params.lower.d_safe)).sum()),
        "collisions_solved": int((hit & solved).sum()),
        "min_clearance_relaxed": float(dist[status == RELAXED].min())
        if (status == RELAXED).any() else math.inf,
        "floor": params.lower.d_safe - eps, "epsilon": eps,
        "hits_by_kind": np.bincount(np.concatenate(kinds)[hit], minlength=len(KINDS)).tolist(),
        "hits_by_mode": np.bincount(np.concatenate(modes)[hit], minlength=len(MODES)).tolist(),
        "worst_depth": _depth(post[hit], index[hit], pool),
    }


# ---------------------------------------------------------------------- the rows
def _pair_distances(state: torch.Tensor, walls: torch.Tensor, mask: torch.Tensor):
    """Every vertex-box signed distance ``(N, 3, 8W)``: body corners against each wall,
    then each wall's corners against the body (invalid walls: +inf)."""
    bodies = team_boxes(state, PARAMS.team)
    W = walls.shape[1]
    bc = box_corners(bodies)[:, :, None].expand(-1, 3, W, 4, 2)
    d_c = point_box_signed_distance(bc, walls[:, None, :, None])
    wc = box_corners(walls)[:, None].expand(-1, 3, W, 4, 2)
    d_w = point_box_signed_distance(wc, bodies[:, :, None, None])
    d = torch.cat([d_c, d_w], -1)
    return torch.where(mask[:, None, :, None], d, torch.full_like(d, math.inf)).flatten(2)


def _extreme_commands(state: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """Commands on the limits (every axis pushed ±10× then saturated), some random."""
    n = state.shape[0]
    scale = torch.tensor([PARAMS.team.vx_max, PARAMS.team.vy_max,
                          PARAMS.lower.omega_payload_max, PARAMS.team.omega_max,
                          PARAMS.team.omega_max], dtype=torch.float64)
    signs = torch.randint(0, 2, (n, 5), generator=g).double() * 2 - 1
    y = torch.where(torch.rand(n, 1, generator=g) < 0.7, signs * 10,
                    torch.randn(n, 5, generator=g, dtype=torch.float64) * 3) * scale
    return saturate(state, y, PARAMS.team, PARAMS.lower.omega_payload_max)


def test_integration_error_bound_holds_for_every_vertex_pair():
    """The tangent of each vertex-box distance along the exact step (a central difference
    of the simulator's integrator, independent of the rows' formulas) under-predicts the
    distance after the step by at most ε: convexity leaves only the SE(2) integration
    error, which :func:`integration_error_bound` bounds. The rows carry those tangents."""
    pool = make_pool("forward", 6, 4)
    st, ix, _ = sample_free_poses(pool, 3000, np.random.default_rng(4))
    state, ix = torch.as_tensor(st), torch.as_tensor(ix)
    walls, mask = pool.walls.double()[ix], pool.wall_mask[ix]
    z = _extreme_commands(state, torch.Generator().manual_seed(4))
    dt, h = PARAMS.dt, 1e-6
    d0 = _pair_distances(state, walls, mask)
    d1 = _pair_distances(integrate(state, z, dt), walls, mask)
    rate = (_pair_distances(integrate(state, z, h), walls, mask)
            - _pair_distances(integrate(state, z, -h), walls, mask)) / (2 * h)
    near = d0 <= 2 * PARAMS.lower.d_safe  # the witnesses that can bind (the bound's reach)
    err = (d0 + dt * rate - d1)[near]
    eps = integration_error_bound(PARAMS)
    assert int(near.sum()) > 5_000
    assert float(err.max()) <= eps, (float(err.max()), eps)
    assert float(err.max()) > 0.3 * eps  # the neglected term is real, and of that size

    # Each row near a wall is one of those pairs: its distance and its rate n·v_p(z).
    G, _, d = collision_rows(state, walls, mask, PARAMS, kernel="torch")
    row_rate = -(G @ z[:, :, None])  # (N, R, 1)
    d0, rate = d0.flatten(1)[:, None], rate.flatten(1)[:, None]  # every body's pairs
    match = ((d[..., None] - d0).abs() <= 1e-9) & ((row_rate - rate).abs() <= 1e-5)
    rows_near = d <= 2 * PARAMS.lower.d_safe
    assert bool(match.any(-1)[rows_near].all())
    assert float(PARAMS.lower.alpha * PARAMS.lower.d_safe) > eps  # see barrier_rhs


@pytest.mark.parametrize("kernel", ["torch", "numba"])
def test_a_long_edge_beside_a_short_face_gets_both_wall_corners(kernel):
    """The bug: the payload's long edge 5 cm above a block face half its length had a row
    for one block corner only, so a rotation pushed the other corner into the edge."""
    team = PARAMS.team
    walls = torch.tensor([[[0.0, -0.1, 0.0, 0.25, 0.1], [0.0, 3.0, 0.0, 3.0, 0.1]]],
                         dtype=torch.float64)
    mask = torch.ones(1, 2, dtype=torch.bool)
    y = 0.05 + 0.5 * team.payload_width
    state = torch.tensor([[0.03, y, 0.0, math.pi / 2, math.pi / 2]], dtype=torch.float64)
    G, h, d = collision_rows(state, walls, mask, PARAMS, kernel=kernel)
    corner = (d[0] - 0.05).abs() < 1e-12
    assert int(corner.sum()) == 2  # both block corners, at 5 cm from the edge
    assert bool((G[0, corner, 3:] == 0).all())  # payload rows (no robot yaw)
    spins = G[0, corner, 2]  # opposite lever arms about the payload centre
    assert float(spins.min()) < -0.1 and float(spins.max()) > 0.1
    # Turning either way is now limited by the corner it would push into the edge.
    lower, layer = DQCTLowerLevel(PARAMS), QPLayer("native", "detached")
    ctx = constraint_rows(state, walls, mask, PARAMS, kernel=kernel)
    for sign in (1.0, -1.0):
        z, info = layer(lower(torch.tensor([[0.0, -2.0, 10.0 * sign, 0.0, 0.0]],
                                           dtype=torch.float64), ctx))
        after = integrate(state, saturate(state, z, team, PARAMS.lower.omega_payload_max),
                          PARAMS.dt)
        _, dist = shapely_clearance(after.numpy(), np.zeros(1, dtype=int), _Pool(walls, mask))
        assert int(info.status[0]) == SOLVED
        assert float(dist[0]) >= PARAMS.lower.d_safe - integration_error_bound(PARAMS)


class _Pool:
    """The two fields of a pool :func:`shapely_clearance` reads."""

    def __init__(self, walls, mask):
        self.walls, self.wall_mask = walls, mask


def _depth(states: np.ndarray, index: np.ndarray, pool) -> float:
    """Deepest penetration (m) over ``states`` (separating-axis depth), 0 if none."""
    if len(states) == 0:
        return 0.0
    st, ix = torch.as_tensor(states), torch.as_tensor(index)
    walls, mask = pool.walls.double()[ix], pool.wall_mask[ix]
    d, *_ = box_box_distance(team_boxes(st, PARAMS.team)[:, :, None], walls[:, None])
    return float(-torch.where(mask[:, None], d, torch.full_like(d, math.inf)).min())


def _assert_safe(r: dict) -> None:
    assert r["collisions"] == 0 and r["sim_collisions"] == 0, r
    assert r["failed"] == 0 and r["relaxed_from_safe"] == 0, r
    assert r["min_clearance_from_safe"] >= r["floor"], r
    assert r["min_clearance"] > 0.0, r


@pytest.mark.parametrize("scenario", scenarios.SCENARIOS)
def test_free_poses_stay_collision_free(scenario):
    r = rollout(scenario, n_envs=128, segments=3, seg_len=8, seed=1)
    assert r["steps"] >= 3000
    _assert_safe(r)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", scenarios.SCENARIOS)
def test_free_poses_stay_collision_free_long(scenario):
    r = rollout(scenario, n_envs=512, segments=20, seg_len=10, seed=7, n_test=100,
                n_hard=30)
    assert r["steps"] >= 100_000
    _assert_safe(r)


#: the command-rate rows (blct.lower.robust) in the ideal world, go1_walking's limits
RATE = SimParams(lower=LowerParams(rate_rows=True, walls_per_body=RATE_ROWS_WALLS,
                                   rate_linear=0.75, rate_yaw=2.0))


def _assert_collision_free(r: dict, relaxed_share: float = 0.005) -> None:
    """No step ends in a wall (shapely and the simulator), solved or relaxed. With the
    rate rows a turning team can leave a QP barely infeasible (docs/design.md §7): those
    are relaxed (or, where the native ℓ1 relaxation does not certify, failed), counted and
    bounded by ``relaxed_share`` of the steps, not asserted away."""
    assert r["collisions"] == 0 and r["sim_collisions"] == 0, r
    assert r["min_clearance"] > 0.0, r
    assert r["relaxed"] + r["failed"] <= relaxed_share * r["steps"], r


@pytest.mark.parametrize("scenario", scenarios.SCENARIOS)
def test_free_poses_stay_collision_free_with_rate_rows(scenario):
    r = rollout(scenario, n_envs=128, segments=3, seg_len=8, seed=1, params=RATE)
    assert r["steps"] >= 3000
    _assert_collision_free(r)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", scenarios.SCENARIOS)
def test_free_poses_stay_collision_free_with_rate_rows_long(scenario):
    """Measured (seed 7, 102,400 steps each, left / forward / right), the stopping
    barrier (the default): 0 collisions; relaxed 409 / 516 / 361, failed 30 / 36 / 16
    (0.43 / 0.54 / 0.37 % of the steps; 332 / 425 / 298 of the relaxed from outside
    d_safe: the adversarial spins and reversals, which no per-row argument covers). The
    proportional barrier (α = 0.084, a team crawling near walls) had relaxed 9 / 169 / 12,
    failed 2 / 14 / 4. Bounded here at 1 %."""
    r = rollout(scenario, n_envs=512, segments=20, seg_len=10, seed=7, params=RATE)
    assert r["steps"] >= 100_000
    _assert_collision_free(r, relaxed_share=0.01)
