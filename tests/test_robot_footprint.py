"""The robot body (``robot=go1_box | go1_trot``, configs/dqct/robot/): the group composes and
validates; the simulator's collision test and clearance (torch and compiled) with the
trotting Go1's wider box agree with shapely; the planners (A*, RRT*), the maps' pre-check
and the onboard controller see the same box; the default stays what it was."""

from __future__ import annotations

import dataclasses
import hashlib
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from blct import scenarios
from blct.baselines import AStarConfig, AStarPlanner, RRTStarConfig, RRTStarPlanner
from blct.baselines.footprint import CollisionChecker
from blct.baselines.paths import densify
from blct.config import ROBOTS, SimParams, TeamParams, robot_name, robot_params, robot_team
from blct.experiments.job import compose
from blct.experiments.methods import method_factory
from blct.model.geometry import box_corners
from blct.run_config import ConfigError, RunConfig, validate
from blct.scenarios.solvability import precheck
from blct.sim.simulator import DQCTSim
from tests.shapely_oracle import overlap_and_distance

shapely = pytest.importorskip("shapely")

CONF = Path(__file__).resolve().parent.parent / "configs" / "dqct"
BASE = ["+scenario=left", "train=smoke"]
TROT = robot_params(SimParams(), "go1_trot")


# ---------------------------------------------------------------------- the group
def test_the_group_files_are_the_table():
    """One file per body, each exactly its :data:`ROBOTS` entry, at sim.team."""
    files = sorted((CONF / "robot").glob("*.yaml"))
    assert [f.stem for f in files] == sorted(ROBOTS)
    for f in files:
        text = f.read_text()
        assert text.startswith("# @package sim.team\n")
        assert yaml.safe_load(text) == ROBOTS[f.stem]


@pytest.mark.parametrize("robot", sorted(ROBOTS))
def test_the_group_sets_the_team_box(robot: str):
    cfg = compose([*BASE, f"robot={robot}"])
    validate(cfg)
    team = RunConfig.from_dict(cfg).sim.team
    assert (team.robot_length, team.robot_width) == (ROBOTS[robot]["robot_length"],
                                                     ROBOTS[robot]["robot_width"])
    assert team == robot_team(robot) and robot_name(team) == robot
    # everything but the box is the default team's
    assert dataclasses.replace(team, **ROBOTS["go1_box"]) == TeamParams()


def test_the_default_is_go1_box_and_a_field_still_overrides():
    assert compose(BASE)["sim"] == compose([*BASE, "robot=go1_box"])["sim"]
    assert RunConfig.from_dict(compose(BASE)).sim.team == TeamParams()
    team = RunConfig.from_dict(compose([*BASE, "robot=go1_trot",
                                        "sim.team.robot_width=0.5"])).sim.team
    assert (team.robot_length, team.robot_width) == (0.82, 0.5)
    assert robot_name(team) == "custom"


@pytest.mark.parametrize("key, value", [
    ("robot_width", "-0.44"), ("robot_width", "0"), ("robot_width", "nan"),
    ("robot_width", "inf"), ("robot_length", "-inf"), ("robot_length", "nan"),
    ("robot_length", "1.2"),  # ≥ the link: the robots' boxes overlap in single file
])
def test_bad_bodies_are_refused_by_name(key: str, value: str):
    cfg = compose([*BASE, "robot=go1_trot", f"sim.team.{key}={value}"])
    with pytest.raises((ConfigError, ValueError), match=key):
        validate(cfg)
        RunConfig.from_dict(cfg)


def test_an_unknown_body_is_refused():
    with pytest.raises(ValueError, match="unknown robot 'go1_walk'"):
        robot_team("go1_walk")
    with pytest.raises(Exception, match="go1_walk"):
        compose([*BASE, "robot=go1_walk"])


# ---------------------------------------------------------------------- the default
#: The default body's rows must be those of the box every result was made with. (A stored
#: sha256 of them, computed at ade07e1, matched in a fresh process but not always inside the
#: test suite, where what ran before in the same worker changed the bits: so the digests
#: below are compared within one process, and the params with today's explicit box.)
OLD_BOX = {"robot_length": 0.65, "robot_width": 0.30}


def _digest(params: SimParams, kernel: str = "torch") -> str:
    layouts = scenarios.test_set("left")[:4]
    sim = DQCTSim(scenarios.stack(layouts), 4, params, fixed_assignment=True,
                  dtype=torch.float64, kernel=kernel)
    sim.reset(seed=0)
    h = hashlib.sha256()
    g = torch.Generator().manual_seed(0)
    for _ in range(12):
        _, ctx = sim.observe_at(sim.state.clone(), sim.last_cmd.clone())
        h.update(sim.state.numpy().tobytes())
        for key in sorted(ctx):
            h.update(ctx[key].double().numpy().tobytes())
        sim.step(torch.randn((4, 5), generator=g, dtype=torch.float64))
    return h.hexdigest()


@pytest.mark.parametrize("kernel", ["torch", "numba"])
def test_the_default_rows_and_contexts_are_those_before_the_group(kernel: str):
    params = RunConfig.from_dict(compose([*BASE, "robot=go1_box"])).sim
    assert params == RunConfig.from_dict(compose(BASE)).sim
    assert params == dataclasses.replace(SimParams(), locomotion=params.locomotion)
    explicit = dataclasses.replace(params, team=dataclasses.replace(params.team, **OLD_BOX))
    assert params == explicit
    default = _digest(params, kernel)
    assert default == _digest(explicit, kernel)
    assert _digest(robot_params(params, "go1_trot"), kernel) != default


# ---------------------------------------------------------------------- the simulator
def _trot_boxes(states: np.ndarray) -> np.ndarray:
    """``(S, 2, 4, 2)`` corners of the two robots' go1_trot boxes, written out here (not
    through blct.model.kinematics)."""
    hl, hw = 0.5 * ROBOTS["go1_trot"]["robot_length"], 0.5 * ROBOTS["go1_trot"]["robot_width"]
    half = 0.5 * TeamParams().link_length
    x, y, th = states[:, 0], states[:, 1], states[:, 2]
    out = []
    for sign, psi in ((1.0, states[:, 3]), (-1.0, states[:, 4])):
        cx, cy = x + sign * half * np.cos(th), y + sign * half * np.sin(th)
        c, s = np.cos(psi), np.sin(psi)
        local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
        px = cx[:, None] + c[:, None] * local[:, 0] - s[:, None] * local[:, 1]
        py = cy[:, None] + s[:, None] * local[:, 0] + c[:, None] * local[:, 1]
        out.append(np.stack([px, py], -1))
    return np.stack(out, 1)


def _states_near_walls(pool, n: int, rng: np.random.Generator):
    """``n`` team states whose robots sit within about 0.3 m of the maps' walls (many
    touching a 0.44 m box but not a 0.30 m one), and their instances."""
    P = pool.walls.shape[0]
    idx = rng.integers(P, size=n)
    starts = pool.start.double().numpy()[idx]
    walls = pool.walls.double().numpy()
    mask = pool.wall_mask.numpy()
    states = starts.copy()
    for k in range(n):
        w = walls[idx[k]][mask[idx[k]]]
        wall = w[rng.integers(len(w))]
        # a point on the wall's face, pushed out by 0.05-0.45 m, the team's robot 1 there
        c, s = math.cos(wall[2]), math.sin(wall[2])
        u = rng.uniform(-1, 1)
        side = rng.choice([-1.0, 1.0])
        px = wall[0] + c * u * wall[3] - s * side * (wall[4] + rng.uniform(0.05, 0.45))
        py = wall[1] + s * u * wall[3] + c * side * (wall[4] + rng.uniform(0.05, 0.45))
        th = rng.uniform(-math.pi, math.pi)
        half = 0.55
        states[k] = (px - half * math.cos(th), py - half * math.sin(th), th,
                     th + rng.normal(0, 0.6), th + rng.normal(0, 0.6))
    return states, idx


def _shapely(states: np.ndarray, idx: np.ndarray, pool, robots: np.ndarray):
    """(any robot or the payload overlaps a wall, smallest robot/payload-wall distance)."""
    st = torch.as_tensor(states)
    t = TeamParams()
    pay = torch.stack([st[:, 0], st[:, 1], st[:, 2],
                       torch.full_like(st[:, 0], 0.5 * t.payload_length),
                       torch.full_like(st[:, 0], 0.5 * t.payload_width)], -1)
    bodies = np.concatenate([box_corners(pay).numpy()[:, None], robots], 1)  # (S, 3, 4, 2)
    walls = box_corners(pool.walls.double()[torch.as_tensor(idx)]).numpy()
    mask = pool.wall_mask[torch.as_tensor(idx)].numpy()
    return overlap_and_distance(shapely.polygons(bodies), shapely.polygons(walls), mask)


@pytest.mark.parametrize("scenario", ["left", "forward"])
def test_the_wider_box_collides_and_clears_as_shapely_says(scenario: str):
    layouts = scenarios.test_set(scenario)[:20]
    pool = scenarios.stack(layouts)
    rng = np.random.default_rng(7)
    states, idx = _states_near_walls(pool, 600, rng)
    hit, dist = _shapely(states, idx, pool, _trot_boxes(states))
    sims = {k: DQCTSim(pool, len(states), TROT, fixed_assignment=True, dtype=torch.float64,
                       kernel=k) for k in ("torch", "numba")}
    for kernel, sim in sims.items():
        sim.reset(seed=0)
        sim.index = torch.as_tensor(idx)
        sim.state = torch.as_tensor(states)
        collided = sim.collided().numpy()
        clear = sim.clearance().numpy()
        # away from grazing contacts (1e-7 m) the verdicts are shapely's
        sure = np.abs(dist) > 1e-7
        np.testing.assert_array_equal(collided[sure], hit[sure], err_msg=kernel)
        free = ~hit & sure
        np.testing.assert_allclose(clear[free], dist[free], atol=1e-9, err_msg=kernel)
        # the step's own collision test (the compiled kernels in "numba") agrees too
        info = sim.step(torch.zeros((len(states), 5), dtype=torch.float64))[-1]
        stepped = info["episode_metrics"]["collision"].numpy() > 0
        np.testing.assert_array_equal(stepped[sure], hit[sure], err_msg=kernel)
    # the test tells the boxes apart: a share of these poses hit only the trotting box
    box_hit, _ = _shapely(states, idx, pool, box_corners(
        torch.as_tensor(_robot_boxes(states, TeamParams()))).numpy())
    only_trot = hit & ~box_hit
    assert only_trot.mean() > 0.1 and not (box_hit & ~hit).any()


def _robot_boxes(states: np.ndarray, team: TeamParams) -> np.ndarray:
    from blct.baselines.footprint import team_boxes

    return team_boxes(states, team)[:, 1:]


# ---------------------------------------------------------------------- planners, maps
def test_the_planners_plan_with_the_body_they_are_given():
    layout = scenarios.test_set("left")[0]
    for planner in (AStarPlanner(AStarConfig(), TROT),
                    RRTStarPlanner(RRTStarConfig(time_limit=2.0, mode="first"), TROT)):
        assert planner.params.team == robot_team("go1_trot")
        res = planner.plan(layout)
        assert res.success, res.reason
        poses = densify(res.path, 0.02, TROT.team)
        full = np.concatenate([poses[:, :4], poses[:, 3:4]], -1) if poses.shape[1] == 4 \
            else poses
        pool = scenarios.stack([layout])
        hit, dist = _shapely(full, np.zeros(len(full), int), pool, _trot_boxes(full))
        assert not hit.any() and dist.min() > 0.0
    # the checker refuses a pose the default box fits and the trotting box does not
    pool = scenarios.stack([layout])
    rng = np.random.default_rng(3)
    states, idx = _states_near_walls(pool, 400, rng)
    trot_hit, _ = _shapely(states, idx, pool, _trot_boxes(states))
    box_hit, _ = _shapely(states, idx, pool, box_corners(
        torch.as_tensor(_robot_boxes(states, TeamParams()))).numpy())
    walls = layout.walls
    np.testing.assert_array_equal(~CollisionChecker(walls, TROT.team, 0.0).valid(states),
                                  trot_hit)
    np.testing.assert_array_equal(~CollisionChecker(walls, TeamParams(), 0.0).valid(states),
                                  box_hit)


def test_method_factory_hands_the_body_to_planner_and_tracker():
    layouts = scenarios.test_set("left")[:1]
    make, info = method_factory("astar", "left", layouts, params=TROT)
    assert info["params"] is TROT and make().tracker.params is TROT
    with pytest.raises(ValueError, match="checkpoint's parameters"):
        method_factory("blct", "left", layouts, "x.pt", params=TROT)


@pytest.mark.parametrize("scenario", scenarios.SCENARIOS)
def test_the_maps_precheck_reads_the_body(scenario: str):
    """The stored maps' tags are the default box's pre-check; the trotting box fails
    some of them (narrow necks and corners) and passes no map the box fails."""
    layouts = scenarios.test_set(scenario)
    box = [precheck(lay)[0] for lay in layouts]
    assert box == [lay.solvable for lay in layouts]
    trot = [precheck(lay, TROT.team)[0] for lay in layouts]
    assert not any(t and not b for t, b in zip(trot, box))
    side_box = sum(precheck(lay)[2] for lay in layouts)
    side_trot = sum(precheck(lay, TROT.team)[2] for lay in layouts)
    assert side_trot <= side_box


# ---------------------------------------------------------------------- the controller
def test_the_controller_reads_the_body_of_its_checkpoint(tmp_path):
    from blct.controller.controller import CERTIFIED, Controller
    from blct.controller.kernels import _F_HALF_ROBOT
    from tests.controller_cases import IDEAL, make_checkpoint, training_path

    path = make_checkpoint(tmp_path / "trot" / "best.pt", [*IDEAL, "robot=go1_trot"])
    ctl = Controller.load(path)
    assert ctl.params.team == robot_team("go1_trot")
    np.testing.assert_array_equal(ctl.fp[_F_HALF_ROBOT:_F_HALF_ROBOT + 2], [0.41, 0.22])
    r = training_path(path, num=4, steps=20, noise=0.3, seed=4)
    ctl.set_maps(r["layouts"])
    z = ctl.batch(r["state"], r["velocity"], r["last_cmd"], r["index"])
    certified = ctl.status == CERTIFIED
    assert certified.mean() > 0.9
    np.testing.assert_array_equal(certified, r["status"] == 0)
    assert np.abs(z[certified] - r["command"][certified]).max() <= 1e-6
