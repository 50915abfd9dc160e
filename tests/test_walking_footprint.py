"""blct.physics.walking.footprint: the walking Go1's reach from its trunk, per geom shape
(exact supports), standing and trotting."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("mujoco")

from blct.physics.walking import footprint  # noqa: E402
from blct.physics.walking.model import single_robot_spec  # noqa: E402
from blct.physics.walking.world import WalkingWorld  # noqa: E402


@pytest.fixture(scope="module")
def world() -> WalkingWorld:
    w = WalkingWorld(single_robot_spec().compile())
    w.reset()
    return w


def test_a_standing_go1_is_the_default_box_but_its_rear_knees(world):
    """Standing, the Go1 reaches ±0.150 m sideways (the 0.30 m box), 0.276 m ahead and
    0.362 m behind (its rear knees): 0.638 m long, the 0.65 m box's length."""
    world.reset()
    s = footprint.support(world, footprint.collision_geoms(world))
    np.testing.assert_allclose(s, [0.276, 0.362, 0.150, 0.150], atol=2e-3)


def test_the_supports_bound_every_geoms_sampled_surface(world):
    """Each geom's support is the largest projection of points sampled on its surface
    (to within the sampling), in all four directions."""
    world.reset()
    m, d = world.model, world.data
    geoms = footprint.collision_geoms(world)
    rng = np.random.default_rng(0)
    q = d.qpos[:7]
    yaw = np.arctan2(2 * (q[3] * q[6] + q[4] * q[5]), 1 - 2 * (q[5] ** 2 + q[6] ** 2))
    ex, ey = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])
    dirs = np.stack([ex, -ex, ey, -ey])
    for g in geoms:
        size, kind = m.geom_size[g], int(m.geom_type[g])
        u = rng.normal(size=(4000, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        if kind == footprint.SPHERE:
            pts = size[0] * u
        elif kind == footprint.BOX:
            pts = np.sign(u) * size[:3]
        else:  # capsule / cylinder along z
            t = rng.uniform(-1, 1, (4000, 1)) * size[1]
            ring = u[:, :2] / np.linalg.norm(u[:, :2], axis=1, keepdims=True)
            pts = np.concatenate([size[0] * ring, t], 1)
            if kind == footprint.CAPSULE:
                caps = np.sign(rng.uniform(-1, 1, (4000, 1))) * [0, 0, size[1]]
                pts = np.concatenate([pts, size[0] * u + caps])
        world_pts = d.geom_xpos[g] + pts @ d.geom_xmat[g].reshape(3, 3).T
        proj = (world_pts[:, :2] - q[:2]) @ dirs.T
        s = footprint.support(world, np.array([g]))
        assert (proj.max(0) <= s + 1e-9).all()
        assert (proj.max(0) >= s - 0.005).all()


def test_a_trot_sweeps_wider_than_it_stands(world):
    world.reset()
    ext, fell = footprint.swept_extent(world, np.tile([0.8, 0.4, 1.0], (20, 1)))
    assert not fell and ext.shape == (200, 4)
    q = footprint.box_quantiles(ext)
    assert q["p99"]["half_width"] > 0.19 and q["max"]["half_width"] < 0.3
    assert q["p50"]["half_length"] <= q["p99"]["half_length"] <= q["max"]["half_length"]
