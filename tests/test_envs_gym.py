"""The gymnasium adapters of the DQCT simulator, rendering and GIF writing."""

from __future__ import annotations

import importlib
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import blct
from bilevel.rl.envs import GymVectorAdapter
from blct.envs.single import DQCTEnv
from blct.envs.vector import DQCTVectorEnv
from blct.experiments.gifs import write_episode_gif
from blct.viz.render import render_frame, write_gif

POOL = {"pool_size": 4}


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_registration_is_idempotent_and_check_env_passes_without_warnings():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        importlib.reload(blct)  # re-registering must not warn "Overriding environment"
        env = gym.make("blct/DQCT-v0", **POOL)
        check_env(env.unwrapped)  # also makes the env again with render_mode="rgb_array"
        env.close()
    assert [str(w.message) for w in caught] == []
    spec = gym.spec("blct/DQCT-v0")
    assert spec.max_episode_steps == 300 and spec.vector_entry_point is not None


def test_spaces_and_step_contract():
    env = DQCTEnv("forward", **POOL)
    assert env.action_space == gym.spaces.Box(-1, 1, (5,), np.float32)
    assert env.observation_space.shape == (env.sim.obs_dim,)
    assert env.observation_space.dtype == np.float32
    obs, info = env.reset(seed=0)
    assert obs in env.observation_space and info["instance"] in range(4)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert obs.dtype == np.float32 and isinstance(reward, float)
    assert isinstance(terminated, bool) and isinstance(truncated, bool)
    assert info["qp_status"] == 0 and info["qp_status_name"] == "solved"
    off = DQCTEnv("forward", lower_level=False, **POOL)
    off.reset(seed=0)
    assert off.step(np.zeros(5, np.float32))[4]["qp_status_name"] == "off"


def test_bad_actions_and_names_raise_clearly():
    env = DQCTEnv(**POOL)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(5))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(5,\)"):
        env.step(np.zeros(4))
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(np.array([0, np.nan, 0, 0, 0]))
    with pytest.raises(ValueError, match="valid scenarios: left, right, forward"):
        gym.make("blct/DQCT-v0", scenario="uphill")
    with pytest.raises(ValueError, match="valid splits"):
        DQCTEnv(split="validation")
    with pytest.raises(ValueError, match="unknown sim parameter"):
        DQCTEnv(params={"dtt": 0.1}, **POOL)
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"instanse": 1})
    with pytest.raises(ValueError, match="instance must be"):
        env.reset(options={"instance": 4})
    # Issue 28: True was taken as instance 1 (a bool is an int to Python), 1.0 refused
    # only by accident of the isinstance test: every non-integer is named.
    for bad in (True, False, np.True_, 1.0, "1"):
        with pytest.raises(ValueError, match=r"instance must be an int in \[0, 4\), got"):
            env.reset(options={"instance": bad})


@pytest.mark.parametrize("vector", [False, True])
def test_actions_beyond_the_simulators_range_name_the_action(vector):
    """Issue 28, row 11: step(np.full(5, 1e39)) (finite, but inf once cast to the
    simulator's float32) failed deep in the lower level with "QP.least_squares.r contains
    NaN"; the action is now named, with the range it must lie in."""
    env = DQCTVectorEnv(2, **POOL) if vector else DQCTEnv(**POOL)
    env.reset(seed=0)
    shape = (2, 5) if vector else (5,)
    for value in (1e39, -1e39, 1e300):
        a = np.zeros(shape)
        a[..., 1] = value
        with pytest.raises(ValueError, match=r"action entries must lie within ±[0-9.e+]+ "
                                             r"\(the normalised action times the velocity "
                                             r"limits must fit the simulator's "
                                             r"torch\.float32\); got .*e\+(39|300)"):
            env.step(a)
    a = np.zeros(shape)
    a[..., 1] = 1e30  # far outside [-1, 1], within range: saturated by the simulator
    out = env.step(a)
    assert np.isfinite(out[0]).all()


def _rollout(env, seed, steps=15):
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    out = [obs]
    for _ in range(steps):
        obs, reward, term, trunc, _ = env.step(env.action_space.sample())
        out += [obs, np.array([reward, term, trunc])]
        if term or trunc:
            break
    return out


def test_same_seed_same_episode_and_reset_options():
    env = DQCTEnv("right", **POOL)
    a, b = _rollout(env, 3), _rollout(env, 3)
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))
    # unseeded resets continue the seeded stream: reproducible as a sequence
    env.reset(seed=11)
    first = [env.reset()[1]["instance"] for _ in range(6)]
    env.reset(seed=11)
    assert [env.reset()[1]["instance"] for _ in range(6)] == first
    assert len(set(first)) > 1
    for k in range(4):
        assert env.reset(options={"instance": k})[1]["instance"] == k


def test_episode_end_keeps_the_terminal_observation_and_time_limit():
    env = gym.make("blct/DQCT-v0", max_episode_steps=8, params={"time_limit": 0.8}, **POOL)
    obs, _ = env.reset(seed=0)
    ends = []
    for _ in range(8):
        obs, _, term, trunc, info = env.step(np.array([0.3, 0, 0, 0, 0], np.float32))
        ends.append((term, trunc))
    assert ends == [(False, False)] * 7 + [(False, True)]
    assert info["episode_metrics"]["length"] == 8.0 and info["episode_metrics"]["timeout"] == 1
    sim = env.unwrapped.sim
    assert sim.steps[0] == 0  # the simulator has already started the next episode ...
    cmd = slice(11, 16)  # ... but the returned observation is the terminal one
    assert np.abs(obs[cmd]).max() > 1e-3 and float(sim.observe()[0, cmd].abs().max()) == 0.0
    assert obs in env.observation_space


def test_terminal_frame_shows_the_terminal_state():
    env = DQCTEnv("left", render_mode="rgb_array", lower_level=False, **POOL)
    env.reset(seed=0, options={"instance": 0})
    first = env.render()
    for _ in range(200):  # drive forward into a wall without the lower level
        *_, term, trunc, info = env.step(np.array([1, 0, 0, 0, 0], np.float32))
        if term or trunc:
            break
    assert term and info["episode_metrics"]["collision"] == 1
    last = env.render()
    assert last.shape == first.shape == (480, 480, 3) and last.dtype == np.uint8
    assert not np.array_equal(first, last)  # the team moved: not the reset state
    assert env.sim.final_state[0, 0] != env.sim.state[0, 0]


def test_vector_env_via_make_vec_autoresets_on_the_same_step():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        vec = gym.make_vec("blct/DQCT-v0", num_envs=6, vectorization_mode="vector_entry_point",
                           max_episode_steps=5, params={"time_limit": 0.5}, **POOL)
    assert [str(w.message) for w in caught] == []
    assert isinstance(vec, DQCTVectorEnv)
    assert vec.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
    assert vec.single_action_space.shape == (5,) and vec.action_space.shape == (6, 5)
    assert vec.observation_space.shape == (6, vec.single_observation_space.shape[0])
    obs, _ = vec.reset(seed=0)
    assert obs in vec.observation_space
    vec.action_space.seed(0)
    for t in range(7):
        obs, reward, term, trunc, infos = vec.step(vec.action_space.sample())
        assert obs in vec.observation_space and reward.shape == (6,)
        if t == 4:  # the time limit: every env ends and restarts in the same call
            assert trunc.all() and infos["_final_obs"].all()
            assert all(o in vec.single_observation_space for o in infos["final_obs"])
            assert not np.array_equal(np.stack(infos["final_obs"]), obs)
            np.testing.assert_array_equal(infos["episode_metrics"]["length"], 5.0)
            np.testing.assert_array_equal(
                infos["final_info"]["episode_metrics"]["timeout"], 1.0)
            assert (vec.sim.steps == 0).all()
        else:
            assert not trunc.any() and "final_obs" not in infos
    assert (infos["qp_status"] == 0).all()
    with pytest.raises(ValueError, match=r"shape \(6, 5\)"):
        vec.step(np.zeros(5))
    # the adapter PPO uses reads it as a BatchedEnv
    adapter = GymVectorAdapter(vec)
    obs, _ = adapter.reset(seed=1)
    assert obs.shape == (6, vec.single_observation_space.shape[0])
    vec.close()


def test_vector_env_is_deterministic_and_matches_the_time_limit_check():
    def run(seed):
        vec = DQCTVectorEnv(4, "forward", **POOL)
        obs, _ = vec.reset(seed=seed)
        vec.action_space.seed(seed)
        out = [obs]
        for _ in range(10):
            out += list(vec.step(vec.action_space.sample())[:4])
        return out

    a, b = run(2), run(2)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    with pytest.raises(ValueError, match="max_episode_steps=20"):
        DQCTVectorEnv(2, params={"time_limit": 2.0}, max_episode_steps=300, **POOL)
    assert DQCTVectorEnv(2, max_episode_steps=20, **POOL).sim.params.max_steps == 20


def test_render_shapes_and_gif_writing(tmp_path):
    env = DQCTEnv("forward", render_mode="rgb_array", render_size=(320, 240), **POOL)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 4  # not blank
    rays = env.render_rgb(rays=True)
    assert rays.shape == frame.shape and not np.array_equal(rays, frame)
    sim = env.sim
    square = render_frame(sim, 0, trail=np.array([[0.0, 0.0], [1.0, 0.5]]), size=(200, 200))
    assert square.shape == (200, 200, 3)
    path = write_gif([frame, rays, frame], tmp_path / "a" / "x.gif", fps=5)
    import imageio.v3 as iio

    gif = iio.imread(path, index=None)
    assert gif.shape[0] == 3 and gif.shape[1:3] == (240, 320)
    with pytest.raises(ValueError):
        write_gif([], tmp_path / "empty.gif")
    silent = DQCTEnv(**POOL)
    silent.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert silent.render() is None


def test_write_episode_gif_from_env_and_from_sim(tmp_path):
    env = DQCTEnv("right", **POOL)
    out = write_episode_gif(env, lambda obs: np.array([1, 0, 0, 0, 0], np.float32),
                            tmp_path / "env.gif", seed=0, max_steps=6, size=(160, 160))
    assert out["path"].exists() and out["frames"] == 7 and out["steps"] == 6
    vec = DQCTVectorEnv(3, "left", lower_level=False, **POOL)
    push = torch.tensor([[0.8, 0.0, 0.0, 0.0, 0.0]]).expand(3, 5)
    out = write_episode_gif(vec.sim, lambda obs, ctx: push, tmp_path / "sim.gif", env_index=1,
                            seed=0, size=(160, 160))
    assert out["metrics"]["collision"] == 1.0 and out["frames"] == out["steps"] + 1
    assert "_reset_envs" not in vars(vec.sim)  # the renderer patches nothing of the simulator


def test_env_benchmark_script_runs():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "bench" / "env.py"
    spec = importlib.util.spec_from_file_location("bench_env", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    args = module.make_parser().parse_args(
        ["--sizes", "2", "--threads", "1", "--min-time", "0", "--min-steps", "1",
         "--pool-size", "2", "--no-vmas"])
    table = module.run_table(args)
    assert table.startswith("| threads | N |") and "\n| 1 | 2 |" in table
    assert "VMAS column skipped" in table
    torch.set_num_threads(1)
