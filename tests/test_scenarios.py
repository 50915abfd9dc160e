"""Tests of blct.scenarios: generators, test sets, solvability tags, geodesic fields."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import torch
from shapely import affinity
from shapely.geometry import Point, Polygon, box
from shapely.ops import unary_union

from blct import scenarios as S
from blct.scenarios import geodesic as G
from blct.scenarios import left, solvability
from blct.scenarios._geometry import axis_box
from blct.scenarios.registry import load_test_set_json

L = S.TEAM.link_length


def _poly(b) -> Polygon:
    """Shapely polygon of a box (cx, cy, heading, hx, hy), built independently of the package."""
    cx, cy, th, hx, hy = (float(v) for v in b)
    p = affinity.rotate(box(-hx, -hy, hx, hy), th, origin=(0, 0), use_radians=True)
    return affinity.translate(p, cx, cy)


def _team_polys(state) -> list[Polygon]:
    x, y, th, psi1, psi2 = (float(v) for v in state)
    t = S.TEAM
    e = np.array([np.cos(th), np.sin(th)]) * L / 2
    return [
        _poly((x, y, th, t.payload_length / 2, t.payload_width / 2)),
        _poly((x + e[0], y + e[1], psi1, t.robot_length / 2, t.robot_width / 2)),
        _poly((x - e[0], y - e[1], psi2, t.robot_length / 2, t.robot_width / 2)),
    ]


def _key(p: dict) -> str:
    return json.dumps(p, sort_keys=True)


def _around_corner(p, c, g, r=G.INFLATION) -> float:
    """Shortest path p -> g wrapping a disk of radius r centred at the corner c."""
    vp, vg = p - c, g - c
    dp, dg = np.linalg.norm(vp), np.linalg.norm(vg)
    gam = np.arccos(np.clip(vp @ vg / (dp * dg), -1.0, 1.0))
    phi = 2 * np.pi - gam - np.arccos(r / dp) - np.arccos(r / dg)
    return float(np.sqrt(dp**2 - r**2) + np.sqrt(dg**2 - r**2) + r * phi)


# ----------------------------------------------------------------------------- registry


@pytest.mark.parametrize("name", S.SCENARIOS)
def test_determinism(name):
    a = S.generate(name, np.random.default_rng(123))
    b = S.make_generator(name)(np.random.default_rng(123))
    c = S.generate(name, np.random.default_rng(124))
    for f in ("walls", "start", "goal", "field", "field_origin"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert a.params == b.params and a.widths == b.widths and a.solvable == b.solvable
    assert a.params != c.params
    p1 = [_key(p) for p in S.training_params(name, 5, seed=3)]
    p2 = [_key(lay.params) for lay in S.training_pool(name, 5, seed=3)]
    assert p1 == p2
    assert p1 != [_key(p) for p in S.training_params(name, 5, seed=4)]


def test_unknown_name_lists_valid_ones():
    for fn in (S.make_generator, S.test_set, lambda n: S.training_pool(n, 1, 0)):
        with pytest.raises(ValueError) as err:
            fn("upstairs")
        for name in S.SCENARIOS:
            assert name in str(err.value)
    with pytest.raises(ValueError, match="left"):
        S.generate("diagonal", np.random.default_rng(0))


@pytest.mark.parametrize("name", S.SCENARIOS)
def test_test_set_size_cache_and_disjoint_from_training(name):
    tests = S.test_set(name)
    assert len(tests) == S.TEST_SET_SIZE == 100
    assert S.test_set(name)[0] is tests[0]  # cached
    keys = {_key(lay.params) for lay in tests}
    assert len(keys) == 100
    train = {_key(p) for p in S.training_params(name, 1000, seed=0)}
    assert len(train) == 1000
    assert not keys & train
    assert all(lay.scenario == name and lay.params["scenario"] == name for lay in tests)


def test_stored_json_regenerates_exactly():
    stored = load_test_set_json()
    assert set(stored) == set(S.SCENARIOS)
    for name in S.SCENARIOS:
        assert stored[name] == S.test_set_params(name)
        assert stored[name] == [lay.params for lay in S.test_set(name)]
        lay = S.from_params(stored[name][7])
        np.testing.assert_array_equal(lay.field, S.test_set(name)[7].field)


# ----------------------------------------------------------------------------- geometry


@pytest.mark.parametrize("name", S.SCENARIOS)
def test_start_collision_free_and_goal_free(name):
    for lay in S.test_set(name):
        assert lay.walls.shape[1] == 5 and 1 <= lay.walls.shape[0] <= 8
        walls = unary_union([_poly(w) for w in lay.walls])
        for body in _team_polys(lay.start):
            assert body.distance(walls) > 0.04, (name, lay.params)
        goal = Point(*lay.goal)
        assert goal.distance(walls) >= G.INFLATION, (name, lay.params)
        # goal reachable from the start through free space (same enclosure)
        assert lay.geodesic(lay.start[:2]) < 20.0
        # start heading: side by side means payload across the corridor (+x travel)
        if lay.params["start_mode"] == "side_by_side":
            assert abs(abs(lay.start[2]) - np.pi / 2) < 0.1
        else:
            assert abs(lay.start[2]) < 0.1
        assert np.all(np.abs(lay.start[3:]) < 0.15)


def test_start_within_map_and_robot_centres():
    lay = S.test_set("left")[0]
    rc = lay.robot_centres()
    np.testing.assert_allclose(np.linalg.norm(rc[0] - rc[1]), L)
    np.testing.assert_allclose(rc.mean(axis=0), lay.start[:2])


@pytest.mark.parametrize("name", S.SCENARIOS)
def test_narrow_fraction_and_solvable(name):
    tests = S.test_set(name)
    narrow = np.mean([not lay.side_by_side for lay in tests])
    solvable = np.mean([lay.solvable for lay in tests])
    assert 0.3 <= narrow <= 0.65, narrow
    assert solvable >= 0.9, solvable
    for lay in tests:
        assert lay.solvable == (lay.solvable_reason == "ok")
        if lay.side_by_side:
            assert lay.solvable
        if lay.params["start_mode"] == "side_by_side":
            assert lay.widths[0] >= S.TEAM.side_by_side_width + 0.2 - 1e-12


def test_solvability_rule():
    assert solvability.ladder_length(1.0, 1.0) == pytest.approx(2**1.5)
    assert solvability.check_straight((2.0, 0.39))[0] is False
    assert solvability.check_straight((2.0, 0.41))[:2] == (True, "ok")
    assert solvability.check_straight((2.0, 1.49))[2] is False
    assert solvability.check_straight((2.0, 1.51))[2] is True
    # equal corridors: single file needs (w - 0.4) * 2**1.5 >= 1.75, i.e. w >= 1.019
    assert solvability.check_turn(1.0, 1.0)[0] is False
    assert solvability.check_turn(1.05, 1.05)[0] is True
    assert solvability.check_turn(1.05, 1.05)[2] is False
    assert solvability.check_turn(2.0, 2.0) == (True, "ok", True)


def test_right_is_mirror_of_left():
    p = left.sample_params(np.random.default_rng(5), "right")
    q = dict(p, scenario="left")
    r, lft = S.from_params(p), S.from_params(q)
    mirror = np.array([1.0, -1.0, -1.0, 1.0, 1.0])
    np.testing.assert_allclose(r.walls, lft.walls * mirror)
    np.testing.assert_allclose(r.start, lft.start * np.array([1, -1, -1, -1, -1.0]))
    np.testing.assert_allclose(r.goal, lft.goal * np.array([1, -1.0]))
    assert r.field.shape == lft.field.shape == S.grid_shape("right")
    pts = np.stack([np.linspace(-0.8, p["d_start"], 30), np.zeros(30)], axis=1)
    np.testing.assert_allclose(r.geodesic(pts * [1, -1]), lft.geodesic(pts), atol=0.03)
    # the right turn's second corridor runs along -y
    assert r.goal[1] < -1.0 and lft.goal[1] > 1.0


# ----------------------------------------------------------------------------- geodesic


def test_field_zero_at_goal():
    for name in S.SCENARIOS:
        lay = S.test_set(name)[3]
        assert lay.field.dtype == np.float32
        assert lay.field.shape == S.grid_shape(name)
        gj, gi = np.rint((lay.goal - lay.field_origin) / lay.field_resolution).astype(int)
        assert lay.field[gi, gj] == 0.0
        assert lay.geodesic(lay.goal) < 0.05
        assert lay.field.max() == pytest.approx(G.UNREACHABLE)  # cells inside the walls
        assert np.isfinite(lay.field).all()


def test_field_euclidean_in_straight_corridor():
    w, t = 1.2, 0.2
    walls = np.array(
        [
            axis_box(-1.4, 4.4, -w / 2 - t, -w / 2),
            axis_box(-1.4, 4.4, w / 2, w / 2 + t),
            axis_box(-1.4, -1.2, -1, 1),
            axis_box(4.2, 4.4, -1, 1),
        ]
    )
    origin, shape, goal = np.array([-1.3, -0.7]), (29, 113), np.array([3.03, 0.11])
    field = G.compute_field(walls, goal, origin, shape)
    centres = G.cell_centres(origin, shape, G.RESOLUTION)
    clear = G.clearance_grid(walls, origin, shape, G.RESOLUTION) >= G.INFLATION
    euclid = np.linalg.norm(centres - goal, axis=-1)
    err = np.abs(field - euclid)[clear]
    err[np.argmin(euclid[clear])] = 0.0  # the goal cell is pinned to 0
    assert err.max() < 0.05
    # inflation band: finite continuation; inside the walls: UNREACHABLE
    clearance = G.clearance_grid(walls, origin, shape, G.RESOLUTION)
    band = (clearance > 0) & ~clear
    assert band.any() and (field[band] < 10.0).all()
    assert (field[clearance == 0] == G.UNREACHABLE).all()


def test_field_euclidean_where_goal_visible_in_forward():
    lay = S.test_set("forward")[1]
    p = lay.params
    x_after = p["x_neck"] + p["neck_length"] + 0.2
    xs = np.linspace(x_after, p["goal_x"] + 0.8, 12)
    ys = np.linspace(-0.5, 0.5, 5) * (p["w_wide"] - 0.4)
    pts = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    d = lay.geodesic(pts)
    euclid = np.linalg.norm(pts - lay.goal, axis=-1)
    np.testing.assert_allclose(d, euclid, atol=0.05)


@pytest.mark.parametrize("name", ["left", "right"])
def test_field_behind_corner_follows_inner_corner(name):
    n_checked = 0
    for lay in S.test_set(name)[:20]:
        p = lay.params
        sgn = 1.0 if name == "left" else -1.0
        corner = np.array([p["d_start"] - p["w2"] / 2, sgn * p["w1"] / 2])
        w1 = p["w1"]
        for q in ([0.0, 0.0], [-0.6, -0.25 * w1], [0.3, -0.4 * w1 + 0.1], [-0.9, 0.25 * w1]):
            q = np.array([q[0], sgn * q[1]])
            u, v = lay.goal - q, corner - q
            if sgn * (u[0] * v[1] - u[1] * v[0]) >= 0:  # straight line not blocked
                continue
            d = float(lay.geodesic(q))
            euclid = float(np.linalg.norm(lay.goal - q))
            exact = _around_corner(q, corner, lay.goal)
            assert d > euclid + 0.01
            assert abs(d - exact) < 0.06, (d, exact, p)
            n_checked += 1
    assert n_checked >= 30


def test_torch_lookup_matches_grid():
    lays = S.test_set("left")[:4]
    batch = S.stack(lays)
    p, h, w = batch.fields.shape
    rng = np.random.default_rng(0)
    b = 500
    index = torch.as_tensor(rng.integers(0, p, b))
    ii, jj = rng.integers(0, h, b), rng.integers(0, w, b)
    org = batch.origins[index].double()
    pts = org + G.RESOLUTION * torch.as_tensor(np.stack([jj, ii], axis=1), dtype=torch.float64)
    got = S.geodesic_distance(batch.fields, batch.origins, batch.resolution, index, pts)
    want = np.stack([lay.field for lay in lays])[index.numpy(), ii, jj]
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-5, atol=1e-4)
    # off-centre points: torch == numpy bilinear; outside the grid: clamped to the edge
    off = pts + torch.as_tensor(rng.uniform(-0.6, 0.6, (b, 2)))
    got = batch.geodesic(index, off).numpy()
    want = np.array([lays[k].geodesic(x) for k, x in zip(index.tolist(), off.numpy(), strict=True)])
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-3)
    far = torch.tensor([[-100.0, -100.0], [100.0, 100.0]], dtype=torch.float64)
    got = batch.geodesic(torch.tensor([0, 1]), far)
    np.testing.assert_allclose(got.numpy(), [lays[0].field[0, 0], lays[1].field[-1, -1]])
    # gradients flow to the points
    q = torch.tensor([[0.3, 0.1]], dtype=torch.float64, requires_grad=True)
    batch.geodesic(torch.tensor([0]), q).sum().backward()
    assert torch.isfinite(q.grad).all() and q.grad.abs().sum() > 0


def test_stack_and_to():
    lays = S.test_set("forward")[:3]
    batch = S.stack(lays, max_walls=8)
    assert len(batch) == 3
    assert batch.walls.shape == (3, 8, 5) and batch.wall_mask.shape == (3, 8)
    assert batch.wall_mask.sum(1).tolist() == [lay.walls.shape[0] for lay in lays]
    assert batch.start.shape == (3, 5) and batch.goal.shape == (3, 2)
    assert batch.fields.shape == (3, *S.grid_shape("forward"))
    assert batch.solvable.dtype == torch.bool and batch.origins.shape == (3, 2)
    assert batch.walls.dtype == torch.float32
    b64 = batch.to("cpu", torch.float64)
    assert b64.walls.dtype == torch.float64 and b64.wall_mask.dtype == torch.bool
    assert b64.solvable.dtype == torch.bool
    np.testing.assert_allclose(
        b64.walls[0, : lays[0].walls.shape[0]].numpy(), lays[0].walls, rtol=1e-6
    )
    with pytest.raises(ValueError):
        S.stack(lays, max_walls=4)
    with pytest.raises(ValueError):
        S.stack([S.test_set("left")[0], lays[0]])  # different grid shapes


def test_generation_time():
    rng = np.random.default_rng(1)
    for name in S.SCENARIOS:
        S.generate(name, rng)  # warm-up
        t0 = time.perf_counter()
        for _ in range(5):
            S.generate(name, rng)
        per = (time.perf_counter() - t0) / 5
        assert per < 0.25, (name, per)  # ~15-30 ms on a 2-core CPU; generous for CI noise


@pytest.mark.parametrize("size", [-1, 0, 2.5, True, "4"])
def test_training_pool_size_must_be_a_positive_integer(size):
    """Issue 28, row 13: training_pool("left", -1, seed=0) returned [] (an empty pool the
    simulator then fails on far from the cause)."""
    for fn in (S.training_pool, S.training_params):
        with pytest.raises(ValueError, match=rf"size must be an integer ≥ 1, got {size!r}"):
            fn("left", size, seed=0)
