"""Input validation of the simulator: every way a state or command can be wrong must give a
clear error before anything is stepped (the simulator unchanged, and usable again after
reset()), on the compiled path and the torch path alike.

Each test reproduces a failure the simulator had: a segfault or garbage from instance
indices edited in place, a 4,096-environment state loaded into a 3-environment simulator,
NaN rewards from a NaN state, stepping before reset, silently converted actions, and NaN
or "stop" from huge commands (the saturation overflowed).
"""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap

import pytest
import torch

from bilevel._numba import AVAILABLE
from blct import scenarios
from blct.config import SimParams
from blct.model.locomotion import preset
from blct.sim.base import STATE_LIMIT
from blct.sim.simulator import DQCTSim

PATHS = [False, pytest.param(True, marks=pytest.mark.skipif(
    not AVAILABLE, reason="numba not importable"))]
N = 3


@pytest.fixture(scope="module")
def pool():
    return scenarios.stack(scenarios.training_pool("left", 3))


def _sim(pool, compiled, n=N, dtype=torch.float32, params=None, seed=0):
    sim = DQCTSim(pool, n, params or SimParams(), seed=seed, dtype=dtype,
                  kernel=("numba" if compiled else "torch"))
    assert (sim._world is not None) == compiled
    return sim


def _snapshot(sim):
    return sim.state_dict()


def _assert_unchanged(sim, before):
    after = sim.state_dict()
    for key, value in before.items():  # bit for bit (NaN where a test put one)
        torch.testing.assert_close(after[key], value, rtol=0, atol=0, equal_nan=True,
                                   msg=f"{key} changed")


def _assert_usable_after_reset(sim):
    obs, ctx = sim.reset(seed=3)
    out = sim.step(torch.full((sim.num_envs, 5), 0.1, dtype=sim.dtype))
    for t in (obs, ctx["G"], ctx["h"], out[0], out[1], out[4]["G"], out[4]["h"]):
        assert torch.isfinite(t).all()


def _stepped(pool, compiled, **kw):
    sim = _sim(pool, compiled, **kw)
    sim.reset(seed=0)
    sim.step(torch.full((sim.num_envs, 5), 0.2, dtype=sim.dtype))
    return sim


# ---------------------------------------------------------------------- 1. instance indices
@pytest.mark.parametrize("compiled", PATHS)
@pytest.mark.parametrize("bad", [-7, -1, 3, 10_000])
def test_instance_index_edited_in_place_is_refused(pool, compiled, bad):
    """The caches were valid, so the old check (only on stale caches) never ran: -7 gave
    reward 41.4 and 'terminated', 10 000 a segfault in the compiled kernels."""
    sim = _stepped(pool, compiled)
    before = _snapshot(sim)
    sim.index[0] = bad
    before["index"][0] = bad
    zero = torch.zeros(N, 5)
    with pytest.raises(ValueError, match=rf"instance indices \[{bad}\] of environment\(s\) "
                                         r"\[0\] are out of range for this pool of 3"):
        sim.step(zero)
    for query in (sim.observe, sim.context, sim.walls, sim.goal, sim.collided, sim.ranges):
        with pytest.raises(ValueError, match="out of range for this pool of 3"):
            query()
    _assert_unchanged(sim, before)
    _assert_usable_after_reset(sim)


@pytest.mark.parametrize("compiled", PATHS)
def test_index_edited_through_a_numpy_view_is_refused(pool, compiled):
    """Writes through ``.numpy()`` bypass torch's version counter: only a check of the
    values themselves catches them."""
    sim = _stepped(pool, compiled)
    sim.index.numpy()[1] = 99
    with pytest.raises(ValueError, match=r"\[99\] of environment\(s\) \[1\]"):
        sim.step(torch.zeros(N, 5))
    _assert_usable_after_reset(sim)


@pytest.mark.skipif(not AVAILABLE, reason="numba not importable")
def test_far_out_of_range_index_does_not_crash_the_process():
    """In a subprocess: before the fix this was exit status 139 (SIGSEGV)."""
    code = textwrap.dedent("""
        import torch
        from blct import scenarios
        from blct.sim.simulator import DQCTSim
        s = DQCTSim(scenarios.stack(scenarios.training_pool("left", 3)), 3, kernel="numba")
        s.reset(seed=0)
        s.step(torch.zeros(3, 5))
        s.index[0] = 10_000
        try:
            s.step(torch.zeros(3, 5))
        except ValueError as e:
            print("refused:", e)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, (out.returncode, out.stderr[-2000:])
    assert "refused: instance indices [10000]" in out.stdout


@pytest.mark.parametrize("compiled", PATHS)
def test_valid_index_edited_in_place_is_followed(pool, compiled):
    """An in-range edit is a legitimate change of instance: the cached walls and goal
    (read by the torch step, walls(), goal(), collided()) must follow it, and both
    paths must step the new instance."""
    sim = _stepped(pool, compiled)
    new = int((sim.index[0] + 1) % 3)
    sim.index[0] = new
    assert torch.equal(sim.walls()[0][0], sim.pool.walls[new])
    assert torch.equal(sim.goal()[0], sim.pool.goal[new])
    ref = _stepped(pool, not compiled)
    ref.load_state_dict(sim.state_dict())
    a = torch.full((N, 5), 0.3)
    o, r, *_ = sim.step(a)
    o_ref, r_ref, *_ = ref.step(a)
    torch.testing.assert_close(o, o_ref, atol=2e-4, rtol=0)
    torch.testing.assert_close(r, r_ref, atol=2e-3, rtol=0)


@pytest.mark.parametrize("compiled", PATHS)
def test_observe_rows_and_geodesic_indices_are_checked(pool, compiled):
    sim = _stepped(pool, compiled)
    for envs in ([3], [-1], [0, 7]):
        with pytest.raises(ValueError, match=r"envs must lie in 0\.\.2"):
            sim.observe(torch.tensor(envs))
    with pytest.raises(TypeError, match="integer"):
        sim.observe(torch.tensor([True, False, True]))
    torch.testing.assert_close(sim.observe([2, 0]), sim.observe()[[2, 0]], atol=0, rtol=0)
    with pytest.raises(ValueError, match="out of range for this pool of 3"):
        sim.geodesic(torch.zeros(2, 2), torch.tensor([0, -1]))


# ---------------------------------------------------------------------- 2. load_state_dict
@pytest.mark.parametrize("compiled", PATHS)
def test_state_of_another_num_envs_is_refused(pool, compiled):
    """It was accepted, and the next step read past the action array (non-finite rewards
    for 4,096 environments, no error)."""
    big = _sim(pool, compiled, n=4096)
    big.reset(seed=0)
    sim = _stepped(pool, compiled)
    before = _snapshot(sim)
    with pytest.raises(ValueError, match=r"state_dict\['state'\] has shape \(4096, 5\), "
                                         r"this simulator needs \(3, 5\)"):
        sim.load_state_dict(big.state_dict())
    _assert_unchanged(sim, before)
    sim.step(torch.zeros(N, 5))  # still usable without a reset


def _edits(sim):
    """(edit of a valid state dict, expected message) for every field."""
    def put(name, value):
        def edit(d):
            d[name] = value
        return edit

    def poke(name, where, value):
        def edit(d):
            d[name] = d[name].clone()
            d[name][where] = value
        return edit

    n, dt = sim.num_envs, sim.dtype
    other = torch.float64 if dt == torch.float32 else torch.float32
    cases = [
        (put("prev_dist", torch.zeros(n + 1, dtype=dt)), r"'prev_dist'\] has shape \(4,\)"),
        (put("robot_vel", torch.zeros(n, 4, dtype=dt)), r"'robot_vel'\] has shape"),
        (put("index", torch.zeros(n, 1, dtype=torch.long)), r"'index'\] has shape"),
        (put("state", torch.zeros(n, 5, dtype=other)), r"'state'\] has dtype"),
        (put("steps", torch.zeros(n, dtype=dt)), r"'steps'\] must hold integers"),
        (put("index", torch.zeros(n, dtype=torch.bool)), r"'index'\] must hold integers"),
        (put("last_cmd", [[0.0] * 5] * n), r"'last_cmd'\] must be a tensor"),
        (poke("index", 1, -2), r"'index'\] has negative entries"),
        (poke("steps", 0, -1), r"steps of environment\(s\) \[0\] is negative"),
        (poke("steps", 2, 2**62), r"steps of environment\(s\) \[2\] is negative or beyond"),
        (poke("state", (2, 0), float("nan")), r"state of environment\(s\) \[2\] is NaN"),
        (poke("state", (0, 3), 2 * STATE_LIMIT), r"state of environment\(s\) \[0\]"),
        (poke("last_cmd", (1, 4), float("inf")), r"last_cmd of environment\(s\) \[1\]"),
        (poke("robot_vel", (1, 1, 0), -float("inf")), r"robot_vel of environment\(s\) \[1\]"),
        (put("loco_vel", torch.zeros(n, 2, 2, dtype=dt)), r"'loco_vel'\] has shape"),
        (poke("loco_vel", (2, 0, 2), float("nan")), r"loco_vel of environment\(s\) \[2\]"),
        (poke("loco_drift", (0, 1, 1), 2 * STATE_LIMIT), r"loco_drift of environment\(s\) \[0\]"),
        (poke("loco_bias", (1, 0, 0), float("inf")), r"loco_bias of environment\(s\) \[1\]"),
        (poke("loco_yaw_error", (2, 1), float("nan")), r"loco_yaw_error of environment"),
        (poke("loco_phase", (0, 0), -float("inf")), r"loco_phase of environment\(s\) \[0\]"),
        (poke("loco_params", (1, 1, 4), -1e-3), r"loco_params of environment\(s\) \[1\] is neg"),
        (lambda d: d.pop("loco_phase"), r"missing \['loco_phase'\]"),
        (poke("prev_dist", 0, float("nan")), r"prev_dist of environment\(s\) \[0\]"),
        (poke("ep_return", 2, float("inf")), r"ep_return of environment\(s\) \[2\] is not"),
        (poke("path_length", 1, float("nan")), r"path_length of environment\(s\) \[1\]"),
        (put("generator", torch.zeros(3, dtype=torch.uint8)), r"'generator'\] is not a gen"),
        (put("generator", "seed"), r"'generator'\] is not a gen"),
        (lambda d: d.pop("steps"), r"missing \['steps'\]"),
        (put("bogus", torch.zeros(n)), r"unknown \['bogus'\]"),
    ]
    return cases


@pytest.mark.parametrize("compiled", PATHS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_every_field_of_a_restored_state_is_validated(pool, compiled, dtype):
    sim = _stepped(pool, compiled, dtype=dtype, params=SimParams(locomotion=preset("go1")))
    good = sim.state_dict()
    for edit, match in _edits(sim):
        d = dict(good)
        edit(d)
        with pytest.raises(ValueError, match=match):
            sim.load_state_dict(d)
        _assert_unchanged(sim, good)
    sim.load_state_dict(good)  # the untouched dict still loads ...
    sim.step(torch.zeros(N, 5, dtype=dtype))  # ... and steps


def test_state_dict_is_a_copy(pool):
    """It returned the live tensors: steps, returns and path lengths are updated in place,
    so a saved state silently moved on with the simulator."""
    sim = _stepped(pool, False, params=SimParams(time_limit=0.3))
    saved = sim.state_dict()
    copy = {k: v.clone() for k, v in saved.items()}
    for _ in range(4):  # past the time limit: autoresets write index and state in place
        sim.step(torch.full((N, 5), 0.2))
    for key, value in copy.items():
        assert torch.equal(saved[key], value), key


# ---------------------------------------------------------------------- 3. non-finite state
@pytest.mark.parametrize("compiled", PATHS)
@pytest.mark.parametrize("field, where, value", [
    ("state", (1, 0), float("nan")),
    ("state", (0, 2), float("inf")),
    ("state", (2, 1), -3 * STATE_LIMIT),
    ("last_cmd", (1, 2), float("nan")),
    ("robot_vel", (0, 1, 1), float("inf")),
    ("loco_vel", (1, 0, 2), float("nan")),
    ("loco_params", (2, 1, 0), -0.5),  # a negative time constant would blow the lag up
    ("prev_dist", 2, float("nan")),
    ("ep_return", 0, -float("inf")),
    ("path_length", 1, float("nan")),
    ("steps", 2, 2**63 - 1),  # + 1 would wrap negative: the episode would never time out
    ("steps", 0, -5),
])
def test_non_finite_state_raises_before_anything_is_stepped(pool, compiled, field, where,
                                                            value):
    """The contract: a clear ValueError naming the field and environment, nothing
    stepped (not even the tracking noise drawn), reset() recovers. Before, NaN rewards."""
    params = (SimParams(locomotion=preset("go1")) if field.startswith("loco_")
              else SimParams(tracking_tau=0.2, tracking_noise=0.05))
    sim = _stepped(pool, compiled, params=params)
    getattr(sim, field)[where] = value
    before = _snapshot(sim)
    env = where[0] if isinstance(where, tuple) else where
    with pytest.raises(ValueError, match=rf"{field} of environment\(s\) \[{env}\]"):
        sim.step(torch.zeros(N, 5))
    _assert_unchanged(sim, before)
    _assert_usable_after_reset(sim)


@pytest.mark.parametrize("compiled", PATHS)
def test_non_finite_action_raises_before_anything_is_stepped(pool, compiled):
    params = SimParams(tracking_tau=0.2, tracking_noise=0.05)
    sim = _stepped(pool, compiled, params=params)
    before = _snapshot(sim)
    action = torch.zeros(N, 5)
    action[[0, 2], [4, 1]] = torch.tensor([float("nan"), -float("inf")])
    with pytest.raises(ValueError, match=r"action contains NaN or inf for environment\(s\) "
                                         r"\[0, 2\]"):
        sim.step(action)
    _assert_unchanged(sim, before)


@pytest.mark.parametrize("compiled", PATHS)
def test_reassigned_fields_are_refused_and_reset_recovers(pool, compiled):
    """A field replaced by a tensor of another shape/dtype would be read out of bounds."""
    for name, value in [("prev_dist", torch.zeros(2)), ("state", torch.zeros(N, 3)),
                        ("index", torch.zeros(N, dtype=torch.int32)),
                        ("last_cmd", torch.zeros(N, 5, dtype=torch.float64)),
                        ("ep_return", torch.zeros(N, requires_grad=True)),
                        ("steps", None)]:
        sim = _stepped(pool, compiled)
        setattr(sim, name, value)
        with pytest.raises(ValueError, match=rf"sim\.{name} must be a"):
            sim.step(torch.zeros(N, 5))
        _assert_usable_after_reset(sim)


# ---------------------------------------------------------------------- 4. step before reset
@pytest.mark.parametrize("compiled", PATHS)
def test_step_before_reset_raises(pool, compiled):
    """It ran (from an all-zero state at the origin, reward −36)."""
    sim = _sim(pool, compiled)
    for call in (lambda: sim.step(torch.zeros(N, 5)), sim.observe, sim.context):
        with pytest.raises(RuntimeError, match=r"call reset\(\)"):
            call()
    other = _stepped(pool, compiled)
    sim.load_state_dict(other.state_dict())  # a restored state is as good as a reset
    sim.step(torch.zeros(N, 5))


# ---------------------------------------------------------------------- 5. action type
@pytest.mark.parametrize("compiled", PATHS)
def test_action_dtype_and_device_mismatches_raise(pool, compiled):
    """Integer, boolean and other-precision actions were silently converted; a tensor on
    another device gave an unrelated copy error (here the 'meta' device stands in for a
    GPU)."""
    sim = _stepped(pool, compiled)
    before = _snapshot(sim)
    for dtype in (torch.int64, torch.bool, torch.float64, torch.float16):
        with pytest.raises(TypeError, match=rf"action has dtype {dtype}, the simulator "
                                            r"torch.float32"):
            sim.step(torch.zeros(N, 5, dtype=dtype))
    with pytest.raises(ValueError, match=r"action is on meta, the simulator on cpu"):
        sim.step(torch.zeros(N, 5, device="meta"))
    with pytest.raises(TypeError, match="torch.Tensor"):
        sim.step([[0.0] * 5] * N)
    _assert_unchanged(sim, before)


@pytest.mark.parametrize("compiled", PATHS)
def test_action_requiring_grad_builds_no_graph(pool, compiled):
    """The torch path kept the autograd graph of every step in the state (memory grew
    with each step; the compiled path returned plain tensors)."""
    sim = _stepped(pool, compiled)
    action = torch.full((N, 5), 0.2, requires_grad=True)
    obs, reward, *_ = sim.step(action)
    assert not (obs.requires_grad or reward.requires_grad or sim.state.requires_grad)


# ---------------------------------------------------------------------- huge commands
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_huge_commands_saturate_like_moderate_ones(pool, dtype):
    """Saturation is homogeneous: a command at the dtype's maximum must execute exactly as
    the same direction at 100× the limits. The torch path gave NaN (0·inf in the robot
    velocities) or 'stop' (ratio inf), the compiled path 'stop' in float64."""
    big = torch.finfo(dtype).max / 2
    direction = torch.tensor([[0.0, 1.0, 1.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0, 1.0],
                              [0.0, -1.0, 1.0, 0.0, 0.0]], dtype=dtype)
    results = []
    for compiled in (False, True) if AVAILABLE else (False,):
        for scale in (big, 100.0):
            sim = _sim(pool, compiled, dtype=dtype)
            sim.reset(seed=0)
            d = sim.state_dict()
            d["state"][:, 2:] = 0.0  # payload and robots aligned: sin(ψ − θ) = 0 exactly
            sim.load_state_dict(d)
            obs, reward, *_ = sim.step(direction * scale)
            assert torch.isfinite(sim.state).all() and torch.isfinite(reward).all()
            assert float(sim.last_cmd.abs().amax(-1).min()) > 0.1  # moved, did not stop
            results.append((sim.state, reward))
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    for state, reward in results[1:]:
        torch.testing.assert_close(state, results[0][0], atol=tol, rtol=0)
        torch.testing.assert_close(reward, results[0][1], atol=20 * tol, rtol=0)


# ---------------------------------------------------------------------- found by the fuzzer
def _load_pose(sim, pose, index=0):
    sim.reset(seed=0)
    d = sim.state_dict()
    d["state"][:] = torch.tensor(pose, dtype=sim.dtype)
    d["index"][:] = index
    d["last_cmd"][:] = 0
    sim.load_state_dict(d)


@pytest.mark.parametrize("compiled", PATHS)
def test_far_pose_observation_stays_within_its_declared_bounds(pool, compiled):
    """tests/test_sim_fuzz.py: 504 m from the map the goal vector / 5 was −100.2, outside
    blct.envs.bounds.observation_bounds (±100). It saturates now, keeping its direction."""
    from blct.envs.bounds import observation_bounds

    sim = _sim(pool, compiled, n=1, dtype=torch.float64)
    low, high = (torch.as_tensor(b, dtype=torch.float64) for b in observation_bounds(sim))
    for pose in ([0.0, 504.0, 0.0, 0.0, 0.0], [9e5, -3e5, 1.0, 0.5, 0.0]):
        _load_pose(sim, pose)
        obs = sim.observe()
        assert bool(((obs >= low) & (obs <= high)).all()), obs[:, :3]
        th = pose[2]
        g = sim.pool.goal[0].double() - torch.tensor(pose[:2], dtype=torch.float64)
        local = torch.stack([math.cos(th) * g[0] + math.sin(th) * g[1],
                             -math.sin(th) * g[0] + math.cos(th) * g[1]])
        torch.testing.assert_close(obs[0, :2], local / local.abs().max() * 100.0)


@pytest.mark.parametrize("compiled", PATHS)
def test_commands_at_a_huge_heading_respect_the_limits(pool, compiled):
    """tests/test_sim_fuzz.py: at θ = 68851.5 (float32) the torch saturation added π/2 to
    ψ − θ in float32 and let a robot's lateral speed reach 0.40010 > v_y,max = 0.4."""
    from blct.model.kinematics import robot_frame_velocities

    sim = _sim(pool, compiled, n=1)
    _load_pose(sim, [0.0, 0.0, 68851.5, 0.0, 0.0])
    state = sim.state.double().clone()
    sim.step(torch.tensor([[0.0, 0.0, 1.0, 0.0, 0.0]]))
    v = robot_frame_velocities(state, sim.last_cmd.double(), sim.params.team.link_length)
    assert float(v[..., 1].abs().max()) <= sim.params.team.vy_max * (1 + 1e-6)
    assert float(v[..., 1].abs().max()) >= sim.params.team.vy_max * (1 - 1e-6)  # binds


@pytest.mark.parametrize("compiled", PATHS)
@pytest.mark.parametrize("dtype, pose, index, action", [
    (torch.float32, [0.0, 1.0, 2.5, 0.0, 0.0], 1, [0.0, 1.0, 0.0, 0.0, 0.0]),
    (torch.float64, [0.0, 1.328125, 3.25, 0.0, 0.0], 0, [-1.0, -3.0, 1.0, 0.0, 0.0]),
])
def test_descent_direction_where_the_field_is_flat_is_not_noise(pool, compiled, dtype, pose,
                                                                index, action):
    """tests/test_sim_fuzz.py: inside a wall the geodesic field is flat (saturated at
    100 m). Its lookups' rounding noise was normalised (÷ 1e-6) into a 'descent direction':
    a unit vector on the float32 torch path, 1e-8 on the float64 one, 0 compiled. A flat
    field now has no direction, exactly, on both paths."""
    sim = _sim(pool, compiled, n=1, dtype=dtype)
    _load_pose(sim, pose, index=index)
    *_, info = sim.step(torch.tensor([action], dtype=dtype))  # 0.1 m on, still inside
    obs = info["final_obs"]  # (the step ended in a collision)
    assert float(obs[0, 2]) == 20.0  # the saturated distance / 5
    assert float(obs[0, 5:7].abs().max()) == 0.0


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.int64, "float32"])
def test_dtypes_other_than_float32_and_float64_are_refused_at_construction(pool, dtype):
    """Issue 28, row 12: DQCTSim(pool, 3, dtype=torch.float16) was accepted and reset()
    then failed inside torch with a c10::Half conversion error."""
    with pytest.raises(ValueError, match=r"dtype must be torch\.float32 or torch\.float64, "
                                         rf"got {dtype!r}"):
        DQCTSim(pool, 3, dtype=dtype)
