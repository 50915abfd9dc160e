"""The batched DQCT simulator: rigid link, velocity limits, safety with the lower level,
collisions without it, determinism, input validation and the progress reward.

Collisions are verified with shapely (payload and robot polygons against the wall
polygons), independently of the simulator's own separating-axis test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
import torch

from bilevel import FAILED, QPLayer
from blct.config import LowerParams, SimParams
from blct.envs.bounds import observation_bounds
from blct.envs.helpers import _RecordingSim
from blct.envs.pools import make_pool
from blct.lower import robust as robust_lower
from blct.lower.qp import DQCTLowerLevel, constraint_rows
from blct.model.geometry import box_box_distance, box_corners, boxes_overlap
from blct.model.kinematics import (
    integrate,
    robot_frame_velocities,
    robot_positions,
    robot_velocity_matrix,
    rot,
    team_boxes,
)
from blct.model.locomotion import preset
from blct.model.rays import cast_rays
from blct.scenarios import SCENARIOS
from blct.sim.simulator import DQCTSim
from tests.shapely_oracle import overlap_and_distance

L = SimParams().team.link_length


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    # Tiny batched ops: one thread avoids OpenMP spin/barrier overhead on shared cores.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _sim(scenario="left", n=16, dtype=torch.float32, seed=0, params=None, pool_size=8,
         cls=DQCTSim):
    return cls(make_pool(scenario, "train", pool_size), n, params or SimParams(), seed=seed,
               dtype=dtype)


# ---------------------------------------------------------------------- shapely checks
def _polygons(boxes: np.ndarray) -> np.ndarray:
    """shapely polygons of boxes ``(..., 5)`` (same shape, object array)."""
    corners = box_corners(torch.as_tensor(boxes, dtype=torch.float64)).numpy()
    return shapely.polygons(corners)


def _shapely_check(states: np.ndarray, index: np.ndarray, sim: DQCTSim):
    """Per state: (penetrates any wall, smallest body–wall distance) according to shapely."""
    st = torch.as_tensor(states, dtype=torch.float64)
    boxes = team_boxes(st, sim.params.team).numpy()  # (S, 3, 5)
    walls = sim.pool.walls[torch.as_tensor(index)].double().numpy()  # (S, W, 5)
    mask = sim.pool.wall_mask[torch.as_tensor(index)].numpy()
    return overlap_and_distance(_polygons(boxes), _polygons(walls), mask)


# ---------------------------------------------------------------------- (a) rigid link
def test_link_length_stays_exact_over_long_random_rollouts():
    p = SimParams.from_dict({"tracking_tau": 0.3, "tracking_noise": 0.1})
    sim = _sim("right", n=16, dtype=torch.float64, params=p)
    sim.reset(seed=1)
    g = torch.Generator().manual_seed(0)
    worst = 0.0
    for _ in range(300):  # a full episode length, with collisions and autoresets
        z = torch.randn(16, 5, generator=g, dtype=torch.float64) * 2 * sim.action_scale
        sim.step(z)
        pos = sim.robot_positions()
        link = (pos[:, 0] - pos[:, 1]).norm(dim=-1)
        worst = max(worst, float((link - L).abs().max()))
        # the robots sit on the payload's axis, symmetric about its centre
        torch.testing.assert_close(0.5 * (pos[:, 0] + pos[:, 1]), sim.state[:, :2])
    assert worst <= 1e-9, worst


def test_robot_motion_matches_the_velocity_map():
    """Fine Euler integration of the robots' velocities ``R(θ) D z`` reproduces the exact
    SE(2) step of the payload: the link map ``ḟ`` and the integrator agree."""
    sim = _sim("left", n=32, dtype=torch.float64)
    sim.reset(seed=0)
    g = torch.Generator().manual_seed(1)
    z = torch.randn(32, 5, generator=g, dtype=torch.float64) * sim.action_scale
    z = sim.saturate(z)
    D = robot_velocity_matrix(L, torch.float64)
    state = sim.state.clone()
    pos = sim.robot_positions().clone()
    sub = 2000
    h = sim.params.dt / sub
    th = state[:, 2].clone()
    for _ in range(sub):
        v = torch.einsum("nab,kbj,nj->nka", rot(th), D, z)  # world velocities
        pos = pos + h * v
        th = th + h * z[:, 2]
    new = integrate(state, z, sim.params.dt)
    torch.testing.assert_close(pos, robot_positions(new, L), atol=1e-5, rtol=0)


# ---------------------------------------------------------------------- (b) velocity limits
@pytest.mark.parametrize("with_qp", [True, False])
def test_executed_velocities_respect_the_anisotropic_limits(with_qp):
    sim = _sim("forward", n=64)
    _, ctx = sim.reset(seed=2)
    team, low = sim.params.team, sim.params.lower
    lower, layer = DQCTLowerLevel(sim.params), QPLayer("native", "detached")
    g = torch.Generator().manual_seed(3)
    for t in range(60):
        spread = 10.0 if t % 2 else 3.0
        y = torch.randn(64, 5, generator=g) * spread * sim.action_scale
        z = layer(lower(y.double(), ctx))[0].float() if with_qp else y
        before = sim.state.clone()
        _, _, _, _, ctx, _ = sim.step(z)
        executed = sim.last_cmd  # after the QP and the simulator's saturation
        v = robot_frame_velocities(before, executed, team.link_length)
        tol = 1e-5
        assert float(v[..., 0].abs().max()) <= team.vx_max * (1 + tol)
        assert float(v[..., 1].abs().max()) <= team.vy_max * (1 + tol)
        assert float(executed[:, 3:5].abs().max()) <= team.omega_max * (1 + tol)
        assert float(executed[:, 2].abs().max()) <= low.omega_payload_max * (1 + tol)
    # strong commands use the limits: saturation is not simply "stop"
    assert float(v[..., 0].abs().max()) > 0.5 * team.vx_max


# ---------------------------------------------------------------------- (c) safety
def _pushes(scale: torch.Tensor) -> torch.Tensor:
    """Constant ±10·scale desired commands: each axis alone, and translate-and-spin."""
    rows = []
    for axis in range(5):
        for sign in (1.0, -1.0):
            row = torch.zeros(5)
            row[axis] = 10.0 * sign
            rows.append(row)
    for sx in (1.0, -1.0):
        for sy in (1.0, -1.0):
            rows.append(torch.tensor([10 * sx, 10 * sy, 10.0, 10.0, -10.0]))
    return torch.stack(rows) * scale


def _wall_seeking(sim: DQCTSim, spin: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """Desired command driving the body closest to a wall straight into it (10·v_max),
    spinning the payload at 10·ω_max."""
    walls, mask = sim.walls()
    d, _, _, normal = box_box_distance(sim.bodies()[:, :, None], walls[:, None])
    d = torch.where(mask[:, None], d, torch.full_like(d, float("inf")))
    n = sim.num_envs
    k = d.flatten(1).argmin(1)
    towards = -normal.flatten(1, 2)[torch.arange(n), k]  # body -> wall, world frame
    th = sim.state[:, 2]
    c, s = torch.cos(th), torch.sin(th)
    v = 10 * sim.params.team.vx_max * torch.stack(
        [c * towards[:, 0] + s * towards[:, 1], -s * towards[:, 0] + c * towards[:, 1]], -1)
    w = 10 * sim.params.lower.omega_payload_max * spin
    yaw = torch.randn(n, 2, generator=g) * 3 * sim.params.team.omega_max
    return torch.cat([v, w[:, None], yaw], -1)


def _adversarial_rollout(scenario, n, steps, with_qp, seed=0, check_every=3):
    """Policy-free rollout: a third of the envs get N(0, 3·scale) commands, a third constant
    ±10·scale pushes, a third wall-seeking pushes. Returns counts and shapely results."""
    sim = _sim(scenario, n=n, seed=seed, cls=_RecordingSim)
    _, ctx = sim.reset(seed=seed)
    lower, layer = DQCTLowerLevel(sim.params), QPLayer("native", "detached")
    low, high = (torch.as_tensor(b) for b in observation_bounds(sim))
    g = torch.Generator().manual_seed(seed)
    idx = torch.arange(n)
    push = _pushes(sim.action_scale)[idx % 14]
    spin = (torch.randint(0, 2, (n,), generator=g) * 2 - 1).float()
    out = {"collisions": 0, "statuses": torch.zeros(3, dtype=torch.long), "steps": 0,
           "min_clearance": math.inf}
    states, index = [], []
    for t in range(steps):
        y = torch.randn(n, 5, generator=g) * 3 * sim.action_scale
        y = torch.where((idx % 3 == 1)[:, None], push, y)
        y = torch.where((idx % 3 == 2)[:, None], _wall_seeking(sim, spin, g), y)
        if with_qp:
            z, info = layer(lower(y.double(), ctx))
            out["statuses"] += torch.bincount(info.status, minlength=3)
            z = z.float()
        else:
            z = y
        obs, _, term, trunc, ctx, sim_info = sim.step(z)
        out["steps"] += n
        for o in (obs, sim_info.get("final_obs", obs)):  # within the gym envs' bounds
            assert bool(((o >= low) & (o <= high)).all()), "observation out of bounds"
        done = term | trunc
        if bool(done.any()):
            out["collisions"] += int(sim_info["episode_metrics"]["collision"][done].sum())
        # states after the step; for envs that ended: their terminal state, pre-reset
        st = torch.where(done[:, None], sim.final_state, sim.state)
        ix = torch.where(done, sim.final_index, sim.index)
        if t % check_every == 0 or bool(done.any()):
            pick = torch.ones(n, dtype=torch.bool) if t % check_every == 0 else done
            states.append(st[pick].double().numpy())
            index.append(ix[pick].numpy())
        if with_qp:
            out["min_clearance"] = min(out["min_clearance"], float(sim.clearance().min()))
    hit, dist = _shapely_check(np.concatenate(states), np.concatenate(index), sim)
    out["shapely_hits"] = int(hit.sum())
    out["shapely_min_distance"] = float(dist.min())
    out["shapely_checked"] = int(hit.size)
    return out


def _assert_safe(results):
    total = sum(r["steps"] for r in results.values())
    for name, r in results.items():
        assert r["collisions"] == 0, (name, r)
        assert r["shapely_hits"] == 0, (name, r)
        assert r["shapely_min_distance"] > 0.0, (name, r)
        assert r["min_clearance"] > 0.0, (name, r)
        assert int(r["statuses"][FAILED]) == 0, (name, r)
    return total


def test_lower_level_keeps_random_and_extreme_commands_collision_free():
    results = {sc: _adversarial_rollout(sc, n=128, steps=55, with_qp=True) for sc in SCENARIOS}
    total = _assert_safe(results)
    assert total >= 20_000, total
    assert sum(r["shapely_checked"] for r in results.values()) >= 5_000


@pytest.mark.slow
def test_lower_level_safety_long():
    results = {}
    for k, sc in enumerate(SCENARIOS):
        for seed in (1, 2):
            results[(sc, seed)] = _adversarial_rollout(
                sc, n=256, steps=100, with_qp=True, seed=10 * k + seed, check_every=2)
    assert _assert_safe(results) >= 100_000


def test_sim_collision_test_agrees_with_shapely_on_random_states():
    n = 3000
    for k, sc in enumerate(SCENARIOS):
        sim = _sim(sc, n=n, dtype=torch.float64)
        sim.reset(seed=k)
        g = torch.Generator().manual_seed(k)
        walls, mask = sim.walls()
        lo = (walls[..., :2] - walls[..., 3:].norm(dim=-1, keepdim=True))
        hi = (walls[..., :2] + walls[..., 3:].norm(dim=-1, keepdim=True))
        big = torch.full_like(lo, 1e9)
        lo = torch.where(mask[..., None], lo, big).amin(1)
        hi = torch.where(mask[..., None], hi, -big).amax(1)
        u = torch.rand(n, 2, generator=g, dtype=torch.float64)
        xy = lo + u * (hi - lo)
        ang = (torch.rand(n, 3, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
        sim.state = torch.cat([xy, ang], -1)
        ours = sim.collided().numpy()
        clear = sim.clearance().numpy()
        theirs, dist = _shapely_check(sim.state.numpy(), sim.index.numpy(), sim)
        decided = np.abs(clear) > 1e-6  # exclude (measure-zero) grazing contacts
        assert decided.mean() > 0.99
        np.testing.assert_array_equal(ours[decided], theirs[decided])
        assert 0.1 < ours.mean() < 0.9  # a real mix of colliding and free states
        free = ~ours & decided
        np.testing.assert_allclose(clear[free], dist[free], atol=1e-9)


# ---------------------------------------------------------------------- (d) no lower level
def test_without_the_lower_level_strong_pushes_collide():
    r = _adversarial_rollout("left", n=42, steps=40, with_qp=False)
    assert r["collisions"] > 0
    assert r["shapely_hits"] > 0  # shapely sees the penetrations too


# ---------------------------------------------------------------------- (e) determinism
def _trajectory(seed, params):
    sim = _sim("right", n=12, seed=seed, params=params)
    obs, ctx = sim.reset(seed=seed)
    lower, layer = DQCTLowerLevel(sim.params), QPLayer("native", "detached")
    g = torch.Generator().manual_seed(99)
    out = [obs]
    for _ in range(25):
        y = torch.randn(12, 5, generator=g) * 2 * sim.action_scale
        z = layer(lower(y.double(), ctx))[0].float()
        obs, reward, term, trunc, ctx, _ = sim.step(z)
        out += [obs, reward, term.float(), trunc.float(), sim.state.clone(),
                sim.index.float()]
    return out


def test_same_seed_gives_identical_trajectories():
    p = SimParams.from_dict({"tracking_tau": 0.2, "tracking_noise": 0.05, "time_limit": 1.2})
    a, b = _trajectory(5, p), _trajectory(5, p)
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    c = _trajectory(6, p)
    assert not all(torch.equal(x, y) for x, y in zip(a, c))


def test_state_dict_round_trip_resumes_exactly():
    sim = _sim("forward", n=6, params=SimParams.from_dict({"tracking_noise": 0.05}))
    sim.reset(seed=0)
    z = torch.full((6, 5), 0.3)
    for _ in range(5):
        sim.step(z)
    saved = {k: (v.clone() if isinstance(v, torch.Tensor) else v)
             for k, v in sim.state_dict().items()}
    ref = [sim.step(z)[0] for _ in range(5)]
    sim.load_state_dict(saved)
    again = [sim.step(z)[0] for _ in range(5)]
    assert all(torch.equal(x, y) for x, y in zip(ref, again))


def test_instance_caches_follow_resets_and_restores_from_another_pool():
    """Walls/goal are cached per environment; they must track autoresets, and a state
    restored from a sim on another (larger) pool must not break the next reset."""
    big = make_pool("left", "train", 12)
    sim = DQCTSim(big, 16, SimParams.from_dict({"time_limit": 0.3}), seed=1)
    sim.reset(seed=1)
    g = torch.Generator().manual_seed(1)
    for _ in range(8):  # timeouts every 3 steps: instances are redrawn
        sim.step(torch.randn(16, 5, generator=g) * sim.action_scale)
        walls, mask = sim.walls()
        assert torch.equal(walls, sim.pool.walls[sim.index])
        assert torch.equal(mask, sim.pool.wall_mask[sim.index])
        assert torch.equal(sim.goal(), sim.pool.goal[sim.index])
    small = DQCTSim(make_pool("left", "train", 1), 16, sim.params, seed=2)
    small.load_state_dict(sim.state_dict())  # indices out of range for this pool ...
    small.reset(seed=2)  # ... until the reset draws new ones
    assert torch.equal(small.walls()[0], small.pool.walls[small.index])


# ---------------------------------------------------------------------- (f) bad input
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_actions_raise_and_leave_the_state_unchanged(bad):
    sim = _sim(n=4)
    sim.reset(seed=0)
    sim.step(torch.full((4, 5), 0.2))
    before = {k: (v.clone() if isinstance(v, torch.Tensor) else v)
              for k, v in sim.state_dict().items()}
    action = torch.zeros(4, 5)
    action[2, 1] = bad
    with pytest.raises(ValueError, match=r"NaN or inf .*\[2\]"):
        sim.step(action)
    after = sim.state_dict()
    for key, value in before.items():
        assert torch.equal(value, after[key]), key


@pytest.mark.parametrize("shape", [(4,), (4, 4), (3, 5), (4, 5, 1), (5, 4)])
def test_wrong_action_shapes_raise(shape):
    sim = _sim(n=4)
    sim.reset(seed=0)
    state = sim.state.clone()
    with pytest.raises(ValueError, match=r"action must have shape \(4, 5\)"):
        sim.step(torch.zeros(shape))
    assert torch.equal(state, sim.state)
    with pytest.raises(TypeError):
        sim.step(np.zeros((4, 5)))


@pytest.mark.parametrize("cfg, match", [
    ({"dt": -0.1}, "dt"),
    ({"dt": 0.0}, "dt"),
    ({"time_limit": float("nan")}, "time_limit"),
    ({"tracking_noise": -1.0}, "tracking_noise"),
    ({"payload_rays": 2.5}, "payload_rays"),
    ({"bogus": 1}, r"unknown sim parameter 'bogus'; valid: \["),
    ({"team": {"vx_max": 0.0}}, "vx_max"),
    ({"team": {"speed": 1.0}}, r"unknown team parameter\(s\) \['speed'\]"),
    ({"lower": {"alpha": 2.0}}, "alpha"),
    ({"reward": {"progress": -1.0}}, "progress"),
])
def test_bad_sim_params_raise(cfg, match):
    with pytest.raises(ValueError, match=match):
        SimParams.from_dict(cfg)


def test_bad_num_envs_raises():
    with pytest.raises(ValueError, match="num_envs"):
        DQCTSim(make_pool("left", "train", 8), 0)


# ---------------------------------------------------------------------- (g) rewards
def test_progress_reward_is_positive_toward_the_goal_along_the_geodesic():
    p = SimParams.from_dict({"reward": {"time_penalty": 0.0, "forward_motion": 0.0}})
    for sc in SCENARIOS:
        sim = _sim(sc, n=8, params=p)
        obs, _ = sim.reset(seed=0)
        descent = obs[:, 5:7]  # steepest geodesic descent, payload frame (unit)
        dist0 = sim.geodesic(sim.state[:, :2], sim.index)
        toward = torch.cat([0.3 * descent, torch.zeros(8, 3)], -1)
        saved = sim.state_dict()
        _, reward, term, _, _, _ = sim.step(toward)
        assert not bool(term.any())
        progress = dist0 - sim.geodesic(sim.state[:, :2], sim.index)
        assert bool((progress > 0.02).all()), progress  # ≈ 0.03 m per step
        assert bool((reward > 0).all()), reward
        torch.testing.assert_close(reward, p.reward.progress * progress)
        sim.load_state_dict(saved)
        _, reward_back, *_ = sim.step(-toward)
        assert bool((reward_back < 0).all()), reward_back


# ---------------------------------------------------------------------- speed-ups stay exact
def test_autoreset_observes_only_the_reset_envs_and_padding_is_trimmed():
    pool = make_pool("forward", "train", 8)
    sim = DQCTSim(pool, 32, SimParams.from_dict({"time_limit": 0.5}), seed=0)
    real = int(pool.wall_mask.sum(1).max())
    assert pool.walls.shape[1] > real == sim.pool.walls.shape[1]  # all-padding columns gone
    obs, ctx = sim.reset(seed=0)
    g = torch.Generator().manual_seed(0)
    for _ in range(12):
        z = torch.randn(32, 5, generator=g) * 2 * sim.action_scale  # collisions and timeouts
        obs, _, term, trunc, ctx, info = sim.step(z)
        torch.testing.assert_close(obs, sim.observe(), atol=1e-6, rtol=0)
        if bool((term | trunc).any()):
            keep = ~(term | trunc)
            assert torch.equal(info["final_obs"][keep], obs[keep])
    # the trimmed pool gives what the padded one gives
    index = sim.index
    walls, mask = pool.walls[index], pool.wall_mask[index]
    ref = constraint_rows(sim.state, walls, mask, sim.params)
    for key in ("G", "h"):
        torch.testing.assert_close(ctx[key], ref[key], atol=1e-6, rtol=0)
    body = sim.ray_dirs[:, 0].long()
    boxes = sim.bodies()
    angle = boxes[:, body, 2] + sim.ray_dirs[:, 1]
    dirs = torch.stack([torch.cos(angle), torch.sin(angle)], -1)
    rays = cast_rays(boxes[:, body, :2], dirs, walls, mask, sim.params.ray_range)
    # (the compiled ray kernel computes in float64, this float32 torch reference does not)
    torch.testing.assert_close(sim.ranges(), rays, atol=1e-5, rtol=0)
    hit = boxes_overlap(boxes[:, :, None], walls[:, None])
    assert torch.equal(sim.collided(), (hit & mask[:, None]).flatten(1).any(-1))


# ---------------------------------------------------------------------- outside worlds
def test_final_state_is_the_pose_each_episode_ended_in():
    """info["final_state"]: the pose reached this step, before the reset — in collision
    for episodes that ended by one (shapely, in the instance it ran), the recorder's
    state, and the current state for the environments that go on."""
    sim = _sim("right", n=32, params=SimParams.from_dict({"time_limit": 1.0}),
               cls=_RecordingSim)
    sim.reset(seed=0)
    g = torch.Generator().manual_seed(2)
    collided = 0
    for _ in range(12):
        z = torch.randn(32, 5, generator=g) * 2 * sim.action_scale
        _, _, term, trunc, _, info = sim.step(z)
        done = term | trunc
        assert ("final_state" in info) == bool(done.any())
        if "final_state" not in info:
            continue
        final = info["final_state"]
        assert torch.equal(final, sim.final_state) and torch.equal(final[~done], sim.state[~done])
        hit = info["episode_metrics"]["collision"] > 0
        if bool(hit.any()):
            index = info["episode_metrics"]["instance"][hit].long().numpy()
            overlap, _ = _shapely_check(final[hit].double().numpy(), index, sim)
            assert overlap.all()
            collided += int(hit.sum())
    assert collided > 0


def _stepped_sim(kernel, context, n=8, params=None):
    sim = DQCTSim(make_pool("left", "train", 4), n, params or SimParams(), seed=0,
                  dtype=torch.float64, kernel=kernel, context=context)
    first = sim.reset(seed=0)
    return sim, first


@pytest.mark.parametrize("kernel", ["torch", "auto"])
@pytest.mark.parametrize("context,world,robust", [
    ("qp", "ideal", False), ("nls", "ideal", False), ("qp", "go1", False), ("qp", "go1", True)])
def test_observe_at_equals_what_reset_and_step_return(kernel, context, world, robust):
    """Also in a lagged world, and with the robust lower level, whose qp context reads the
    robots' lag states (blct.lower.robust): observe_at takes them, by default the
    simulator's own."""
    params = SimParams(locomotion=preset(world),
                       lower=LowerParams(predict_lag=robust, tube=1.0 if robust else 0.0))
    assert robust_lower.active(params) == robust
    sim, (obs, ctx) = _stepped_sim(kernel, context, params=params)

    def same(got, obs, ctx):
        assert torch.equal(got[0], obs)
        assert set(got[1]) == set(ctx) and all(torch.equal(got[1][k], ctx[k]) for k in ctx)

    same(sim.observe_at(sim.state.clone(), torch.zeros(8, 5, dtype=torch.float64),
                        sim.index.clone()), obs, ctx)
    g = torch.Generator().manual_seed(1)
    for _ in range(6):
        z = torch.randn(8, 5, generator=g, dtype=torch.float64) * 2 * sim.action_scale
        obs, _, _, _, ctx, _ = sim.step(z)
        before = sim.state_dict()
        same(sim.observe_at(sim.state), obs, ctx)  # the simulator's own command, instances
        rows = torch.tensor([5, 0, 2])  # any batch: three teams, given everything
        got = sim.observe_at(sim.state[rows], sim.last_cmd[rows], sim.index[rows],
                             sim.robot_velocity()[rows])
        same(got, obs[rows], {k: v[rows] for k, v in ctx.items()})
        if robust_lower.active(sim.params):  # lag states read: required at another batch size
            with pytest.raises(ValueError, match=r"pass robot_velocity \(3, 2, 3\)"):
                sim.observe_at(sim.state[rows], sim.last_cmd[rows], sim.index[rows])
            with pytest.raises(ValueError, match=r"robot_velocity must have shape \(3, 2, 3\)"):
                sim.observe_at(sim.state[rows], sim.last_cmd[rows], sim.index[rows],
                               sim.robot_velocity())
        after = sim.state_dict()  # nothing changed
        assert all(torch.equal(before[k], after[k]) for k in before if k != "generator")
        assert torch.equal(before["generator"], after["generator"])
    # a measured pose, not the simulator's: what a simulator in that pose observes
    measured = sim.state + torch.tensor([0.03, -0.02, 0.05, -0.1, 0.2], dtype=torch.float64)
    got = sim.observe_at(measured)
    sim.load_state_dict({**sim.state_dict(), "state": measured})
    same(got, sim.observe(), sim.context())


@pytest.mark.parametrize("kernel", ["torch", "auto"])
def test_observe_at_validates_its_inputs(kernel):
    pool = make_pool("left", "train", 4)
    sim = DQCTSim(pool, 4, seed=0, kernel=kernel)
    pose = pool.start[:2].clone()
    cmd, index = torch.zeros(2, 5), torch.tensor([0, 3])
    with pytest.raises(ValueError, match="needs a reset simulator"):
        sim.observe_at(pose)
    obs, ctx = sim.observe_at(pose, cmd, index)  # everything given: no reset needed
    assert obs.shape == (2, sim.obs_dim) and ctx["G"].shape[0] == 2
    sim.reset(seed=0)
    nan = pose.clone()
    nan[1, 2] = float("nan")
    far = pose.clone()
    far[0, 0] = 2e6
    for args, err, match in [
        ((pose,), ValueError, r"B = num_envs = 4 \(got B = 2\)"),
        ((pose.tolist(), cmd, index), TypeError, "state must be a torch.Tensor"),
        ((pose[:, :4], cmd, index), ValueError, r"state must have shape \(B, 5\)"),
        ((pose.double(), cmd, index), TypeError, "state has dtype torch.float64"),
        ((nan, cmd, index), ValueError, r"state of row\(s\) \[1\] is NaN"),
        ((far, cmd, index), ValueError, r"state of row\(s\) \[0\] is NaN, inf or beyond"),
        ((pose, torch.zeros(3, 5), index), ValueError, r"last_cmd must have shape \(2, 5\)"),
        ((pose, cmd, torch.tensor([0, 4])), ValueError, "out of range for this pool of 4"),
        ((pose, cmd, torch.tensor([0.0, 1.0])), ValueError, "integer tensor"),
        ((pose, cmd, torch.tensor([0, 1, 2])), ValueError, r"must be a \(2,\) integer"),
    ]:
        with pytest.raises(err, match=match):
            sim.observe_at(*args)
