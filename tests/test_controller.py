"""blct.controller: commands equal the training-time path (DQCTSim.observe_at + PPO.predict:
policy mean + QPLayer) on states from test-set rollouts — robust lower level off and on,
ideal world and go1 — one team at a time and batched; the stop fallback; the inputs."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch

from bilevel.info import FAILED
from blct import scenarios
from blct.controller.controller import CERTIFIED, SOLVER, STOPPED, Controller
from blct.controller.errors import ControllerError
from blct.controller.maps import layout_from_walls
from blct.run_config import RunConfig
from tests.controller_cases import GO1_PLAIN, GO1_ROBUST, IDEAL, make_checkpoint, training_path

TOL = 1e-6


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("ckpt")
    return {
        "ideal": make_checkpoint(root / "ideal" / "checkpoints" / "best.pt", IDEAL),
        "go1_robust": make_checkpoint(root / "go1r" / "best.pt", GO1_ROBUST, seed=1),
        "go1_plain": make_checkpoint(root / "go1" / "best.pt", GO1_PLAIN, seed=2),
        "rl": make_checkpoint(root / "rl" / "best.pt", [*IDEAL, "lower=none"], seed=3,
                              gain=20.0),
    }


@pytest.fixture(scope="module")
def rollouts(ckpts) -> dict[str, dict]:
    return {k: training_path(p, noise=0.3 if k != "rl" else 0.0, seed=4)
            for k, p in ckpts.items()}


def _compare(ctl: Controller, r: dict) -> tuple[np.ndarray, np.ndarray]:
    ctl.set_maps(r["layouts"])
    z = ctl.batch(r["state"], r["velocity"], r["last_cmd"], r["index"])
    return z, ctl.status.copy()


@pytest.mark.parametrize("world", ["ideal", "go1_robust", "go1_plain", "rl"])
def test_batched_commands_equal_the_training_path(ckpts, rollouts, world):
    r = rollouts[world]
    ctl = Controller.load(ckpts[world])
    assert ctl.uses_qp == (world != "rl")
    z, status = _compare(ctl, r)
    certified = status == CERTIFIED
    # the kernel certifies what the training path solves; what it does not is stopped
    assert certified.mean() > 0.9
    np.testing.assert_array_equal(certified, r["status"] == 0)
    assert np.abs(z[certified] - r["command"][certified]).max() <= TOL
    np.testing.assert_array_equal(z[~certified], 0.0)
    # the observation the actor saw is the training path's normalised one
    np.testing.assert_allclose(ctl.last_obs, r["obs"], atol=1e-6)


def test_the_robust_lower_level_is_what_the_controller_solves(ckpts, rollouts):
    """With the robust rows switched off (same weights), go1 commands differ: the
    controller really applies the run's predict_lag / tube (and the go1 preset's gains)."""
    r = rollouts["go1_robust"]
    ctl = Controller.load(ckpts["go1_robust"])
    z, status = _compare(ctl, r)
    ctl.ip[1] = 0  # predict_lag off
    ctl.fp[21] = 0.0  # no tube
    z_off, status_off = _compare(ctl, r)
    both = (status == CERTIFIED) & (status_off == CERTIFIED)
    assert np.abs(z[both] - z_off[both]).max() > 1e-3


def test_a_world_given_at_load_replaces_the_stored_one(ckpts, rollouts):
    """``Controller.load(world=...)`` is the stored config with the locomotion replaced
    (the policy unchanged): a go1 run told ``ideal`` sets the ideal world's gains and
    decides otherwise than told its own ``go1``, which equals the stored world."""
    from blct.model.locomotion import preset

    r = rollouts["go1_robust"]
    own = Controller.load(ckpts["go1_robust"])
    told_go1 = Controller.load(ckpts["go1_robust"], world="go1")
    told_ideal = Controller.load(ckpts["go1_robust"], world="ideal")
    assert told_ideal.params.locomotion == preset("ideal")
    assert told_go1.params == own.params
    np.testing.assert_array_equal(told_ideal.actor.weights[0][0], own.actor.weights[0][0])
    z_own, s_own = _compare(own, r)
    z_go1, _ = _compare(told_go1, r)
    z_ideal, s_ideal = _compare(told_ideal, r)
    np.testing.assert_array_equal(z_go1, z_own)
    both = (s_own == CERTIFIED) & (s_ideal == CERTIFIED)
    assert np.abs(z_own[both] - z_ideal[both]).max() > 1e-3
    with pytest.raises(ValueError, match="preset"):
        Controller.load(ckpts["go1_robust"], world="mud")


def test_one_team_at_a_time_equals_the_batch(ckpts, rollouts):
    r = rollouts["go1_robust"]
    ctl = Controller.load(ckpts["go1_robust"])
    z_batch, _ = _compare(ctl, r)
    ctl.set_maps(r["layouts"])
    for i in range(0, len(r["state"]), 7):
        ctl.set_map(r["layouts"][r["index"][i]])
        z = ctl(r["state"][i], r["velocity"][i], last_cmd=r["last_cmd"][i])
        assert z.shape == (5,)
        np.testing.assert_allclose(z, z_batch[i], atol=1e-12)
        if ctl.status[0] == CERTIFIED:
            assert np.abs(z - r["command"][i]).max() <= TOL


@pytest.mark.parametrize(("world", "backend"),
                         [("go1_robust", "numpy"), ("go1_robust", "torch"), ("rl", "numpy")])
def test_an_episode_through_the_controller_is_the_training_paths(ckpts, world, backend):
    """One team driven by the controller alone (its own last command) in the simulator
    takes the training-time path's commands step by step, and the last command it keeps is
    the simulator's (the executed one, saturated to the limits without a lower level)."""
    from blct.checkpoint import load_checkpoint
    from blct.experiments.build import evaluation_ppo
    from tests.controller_cases import sim_at

    blob = load_checkpoint(ckpts[world])
    cfg = RunConfig.from_dict({**blob["config"], "device": "cpu"})
    ppo, params = evaluation_ppo(cfg, blob), cfg.sim
    lay = scenarios.test_set("left")[3]
    sim = sim_at(params, [lay])
    ctl = Controller.load(ckpts[world], backend=backend, map=lay)
    obs, ctx = sim.reset(seed=5)
    compared = 0
    for _ in range(30):
        z = ctl(sim.state[0].double().numpy(), sim.robot_velocity()[0].double().numpy())
        a = ppo.predict(obs, ctx)
        certified = ctl.status[0] == CERTIFIED
        if certified:
            assert np.abs(z - a[0].double().numpy()).max() <= TOL
        obs, _, term, trunc, ctx, _ = sim.step(a)
        if bool(term | trunc):
            break
        if certified:
            assert np.abs(ctl._last[0] - sim.last_cmd[0].double().numpy()).max() <= TOL
            compared += 1
        else:  # stopped where the training path relaxed: go on from the simulator's
            ctl._last = sim.last_cmd.double().numpy()
    assert compared >= 5


def test_uncertified_solves_stop_or_take_the_training_solver(ckpts, rollouts):
    """Lag states driving the team sideways faster than the limits can undo make some QPs
    infeasible: the controller stops there (zeros), or with fallback="solver" returns the
    training-time solver's (relaxed) command, so it equals the training path everywhere."""
    from blct.checkpoint import load_checkpoint
    from blct.experiments.build import evaluation_ppo
    from tests.controller_cases import sim_at

    r = rollouts["go1_robust"]
    blob = load_checkpoint(ckpts["go1_robust"])
    cfg = RunConfig.from_dict({**blob["config"], "device": "cpu"})
    ppo = evaluation_ppo(cfg, blob)

    vel = r["velocity"].copy()
    g = np.random.default_rng(0)
    vel[..., :2] = g.choice([-1.5, 1.5], size=vel[..., :2].shape)
    state = torch.from_numpy(r["state"]).float()
    sim = sim_at(cfg.sim, r["layouts"])
    obs, ctx = sim.observe_at(state, torch.from_numpy(r["last_cmd"]).float(),
                              torch.from_numpy(r["index"]), torch.from_numpy(vel).float())
    step = ppo.policy.act(ppo.normalize_obs(obs), ctx, deterministic=True)
    want, status = step.action.double().numpy(), step.info.status.numpy()
    assert (status != 0).sum() >= 5, "too few infeasible states to test the fallback"
    stop = Controller.load(ckpts["go1_robust"])
    stop.set_maps(r["layouts"])
    z = stop.batch(r["state"], vel, r["last_cmd"], r["index"])
    np.testing.assert_array_equal(stop.status != CERTIFIED, status != 0)
    assert (stop.status[status != 0] == STOPPED).all()
    np.testing.assert_array_equal(z[status != 0], 0.0)
    solver = Controller.load(ckpts["go1_robust"], fallback="solver")
    solver.set_maps(r["layouts"])
    z = solver.batch(r["state"], vel, r["last_cmd"], r["index"])
    # the training solver's failed points are not executed (stop); whether a solve fails
    # is as fragile as it sounds (1-ulp differences of the rows decide it), so only the
    # instances it did not fail on are compared
    stopped = solver.status == STOPPED
    np.testing.assert_array_equal(z[stopped], 0.0)
    assert stopped.sum() <= (status == FAILED).sum() + 1
    both = ~stopped & (status != FAILED)
    assert (solver.status[both & (status != 0)] == SOLVER).all()
    assert both.sum() >= len(z) - 2 * (status == FAILED).sum() - 1
    solved = both & (status == 0)
    assert np.abs(z[solved] - want[solved]).max() <= TOL
    # a relaxed (elastic) QP's point is fixed only to the interior point's tolerance: the
    # two paths write its rows in different precisions (float64 kernel, float32 context)
    relaxed = both & (status != 0)
    assert np.abs(z[relaxed] - want[relaxed]).max() <= 10 * TOL


def test_the_last_command_is_kept_and_reset(ckpts):
    lay = scenarios.test_set("left")[1]
    ctl = Controller.load(ckpts["ideal"], map=lay)
    first = ctl(lay.start)
    second = ctl(lay.start)  # its observation holds `first` as the last command
    ctl.reset()
    np.testing.assert_array_equal(ctl(lay.start), first)
    assert np.abs(second - first).max() > 0
    np.testing.assert_array_equal(ctl(lay.start, last_cmd=first), second)


def test_prewarm_changes_nothing(ckpts):
    lay = scenarios.test_set("left")[1]
    ctl = Controller.load(ckpts["ideal"], map=lay)
    first = ctl(lay.start + 0.01)
    status, last = ctl.status.copy(), ctl._last.copy()
    ctl.prewarm()
    np.testing.assert_array_equal(ctl.status, status)
    np.testing.assert_array_equal(ctl._last, last)
    ctl.reset()
    np.testing.assert_array_equal(ctl(lay.start + 0.01), first)


def test_a_run_folder_loads_its_best_checkpoint(ckpts):
    folder = ckpts["ideal"].parent.parent
    lay = scenarios.test_set("left")[0]
    a = Controller.load(folder, map=lay)(lay.start)
    b = Controller.load(ckpts["ideal"], map=lay)(lay.start)
    np.testing.assert_array_equal(a, b)


def test_wall_boxes_and_a_goal_make_a_map(ckpts):
    """The map as a robot has it: wall boxes and a goal (the geodesic grid computed)."""
    lay = scenarios.test_set("left")[2]
    made = layout_from_walls(lay.walls, lay.goal)
    pts = lay.start[None, :2] + np.array([[0.0, 0.0], [0.5, 0.0], [0.0, 0.3]])
    np.testing.assert_allclose(made.geodesic(pts), lay.geodesic(pts), atol=0.15)
    ctl = Controller.load(ckpts["ideal"])
    ctl.set_map(walls=lay.walls, goal=lay.goal)
    z = ctl(lay.start)
    assert np.isfinite(z).all() and ctl.status[0] == CERTIFIED
    ctl.set_map(lay)
    z_lay = ctl(lay.start)
    assert np.abs(z - z_lay).max() < 0.2  # the same walls; the grids differ by a cell


def test_bad_inputs_are_named(ckpts, tmp_path):
    ctl = Controller.load(ckpts["ideal"])
    with pytest.raises(ControllerError, match="set the map first"):
        ctl(np.zeros(5))
    ctl.set_maps(scenarios.test_set("left")[:2])
    with pytest.raises(ValueError, match="finite"):
        ctl.batch(np.full((1, 5), np.nan))
    with pytest.raises(ValueError, match="map indices"):
        ctl.batch(np.zeros((2, 5)), index=[0, 2])
    with pytest.raises(ValueError, match="shape"):
        ctl.batch(np.zeros((2, 4)))
    with pytest.raises(ValueError, match="backend"):
        Controller.load(ckpts["ideal"], backend="tensorflow")
    with pytest.raises(ControllerError, match="no checkpoints"):
        Controller.load(tmp_path)


@pytest.fixture(scope="module")
def two_maps(ckpts) -> Controller:
    ctl = Controller.load(ckpts["ideal"])
    ctl.set_maps(scenarios.test_set("left")[:2])
    return ctl


@pytest.mark.parametrize("what", ["state", "velocity", "last_cmd"])
def test_states_outside_the_simulators_range_are_refused(two_maps, what):
    """Issue 28 row 9: a finite state beyond the simulator's ±STATE_LIMIT (1e6; float32
    overflows at 3.4e38) gave a certified non-zero command, or a ZeroDivisionError. It is
    refused like a NaN, naming the input, the team and the bound, for one team and in a
    batch (whose other teams are valid)."""
    from blct.sim.base import STATE_LIMIT

    ctl, bound = two_maps, re.escape(f"±{STATE_LIMIT:g}")
    start = scenarios.test_set("left")[0].start
    for value in (1.0e7, -3.0e38, 3.4e38, 1.7e308):
        args = {"state": np.tile(start, (3, 1)), "velocity": np.zeros((3, 2, 3)),
                "last_cmd": np.zeros((3, 5))}
        args[what][1].flat[0] = value
        with pytest.raises(ValueError, match=rf"{what}\[1\].*beyond {bound}"):
            ctl.batch(args["state"], args["velocity"], args["last_cmd"])
        one = {k: v[1] for k, v in args.items()}
        with pytest.raises(ValueError, match=rf"{what}\[0\].*beyond {bound}"):
            ctl(one["state"], one["velocity"], one["last_cmd"])
    args[what][1].flat[0] = STATE_LIMIT  # the bound itself is a valid state
    ctl.batch(args["state"], args["velocity"], args["last_cmd"])


def test_map_indices_must_be_integers_in_range(two_maps):
    """Issue 28 row 10: ``index=[0, 0.7]`` was cast to int, map 0, silently. A map index
    that is not an integer (float, bool, string) or not one of the maps is refused,
    naming ``index``."""
    ctl = two_maps
    for index, match in (([0, 0.7], "integers"), ([0.0, 1.0], "integers"),
                         ([True, False], "integers"), (["0", "1"], "integers"),
                         ([0, 2], r"0\.\.1"), ([-1, 0], r"0\.\.1"), ([0], "2 rows"),
                         ([[0, 1]], "2 rows")):
        with pytest.raises(ValueError, match=rf"index.*{match}|{match}.*index"):
            ctl.batch(np.zeros((2, 5)), index=index)
    ok = ctl.batch(np.tile(scenarios.test_set("left")[1].start, (2, 1)),
                   index=np.array([1, 0], np.int32))
    assert ok.shape == (2, 5)


def test_a_lower_level_option_it_does_not_implement_is_refused(monkeypatch):
    """A LowerParams field beyond what the controller implements, set away from its
    default, is refused by name (its commands would silently differ)."""
    import dataclasses

    from blct import config
    from blct.controller.controller import _check_lower_supported

    @dataclasses.dataclass(frozen=True)
    class Lower(config.LowerParams):
        future_option: float = 0.0

    params = config.SimParams()
    monkeypatch.setattr(config, "LowerParams", Lower)
    _check_lower_supported(dataclasses.replace(params, lower=Lower()))  # default: fine
    with pytest.raises(ControllerError, match="sim.lower.future_option=1.5 is not implemented"):
        _check_lower_supported(dataclasses.replace(params, lower=Lower(future_option=1.5)))


def test_an_nls_run_is_refused_by_name(ckpts, tmp_path):
    """The NLS lower level (theseus) has no compiled controller: a clear error."""
    blob = torch.load(ckpts["ideal"], weights_only=True)
    blob["config"]["lower"] = {**blob["config"]["lower"], "name": "nls"}
    torch.save(blob, tmp_path / "nls.pt")
    with pytest.raises(ControllerError, match="NLS lower level"):
        Controller.load(tmp_path / "nls.pt")


def test_the_kernel_cache_watches_every_file_the_kernels_inline(tmp_path):
    """The numba cache of blct.controller.kernels is dropped when a file its compiled code
    depends on changes: the files are found by walking the kernels' callees (wherever they
    live) and the constants they read, and a changed stamp deletes the cached code."""
    import inspect
    import re

    import blct
    from bilevel._numba import AVAILABLE
    from bilevel.qp import active_set
    from blct.controller import kernels
    from blct.model.kernel_cache import drop_stale_cache, kernel_sources

    if not AVAILABLE:
        pytest.skip("numba is not installed")
    files = set(kernel_sources(vars(kernels)))
    for fn in (kernels.decide_batch, kernels._observe_context_range, active_set._solve_range):
        assert Path(inspect.getsourcefile(fn.py_func)).resolve() in files
    # the constant frozen into _robust_rows, wherever it is defined (a literal there)
    home = [p.resolve() for p in Path(inspect.getsourcefile(blct)).parent.rglob("*.py")
            if re.search(r"^N_VELOCITY_ROWS = \d", p.read_text(), re.M)]
    assert len(home) == 1 and home[0] in files
    fake = tmp_path / "pkg" / "sub" / "kernels.py"
    (fake.parent / "__pycache__").mkdir(parents=True)
    cached = fake.parent / "__pycache__" / "kernels.decide_batch-1.py311.nbi"
    drop_stale_cache(str(fake), vars(kernels))  # first stamp
    cached.write_bytes(b"")
    drop_stale_cache(str(fake), vars(kernels))  # nothing changed: kept
    assert cached.is_file()
    stamp = fake.parent / "__pycache__" / "kernels.deps"
    stamp.write_text(stamp.read_text().replace(":", ";", 1))  # as if a file had changed
    drop_stale_cache(str(fake), vars(kernels))
    assert not cached.is_file() and stamp.is_file()
