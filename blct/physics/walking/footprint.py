"""The swept footprint of a walking Go1: how far its collision geoms reach from the trunk.

The kinematic world, the lower level, the planners and the controller model each robot as
one box centred on the trunk, aligned with its heading (``TeamParams.robot_length`` ×
``robot_width``; the ``robot`` config group, ``configs/dqct/robot/``). A trotting Go1 is
not a box: its feet swing out sideways and forward, its trunk rolls and pitches. This
module measures, at every control tick, the horizontal extent of every collision geom of
one robot (trunk boxes and cylinders, hip cylinders, leg capsules, foot spheres — the
geoms the walking world judges contacts with; the visual meshes are left out) in the
robot's heading frame at its trunk position: the distance its support reaches ahead,
behind, to the left and to the right. :func:`swept_extent` returns those four per tick;
:func:`box_quantiles` the box that contains them a given share of the time.

Each geom's support in a horizontal unit direction ``u`` (world frame, ``R`` its rotation,
``c`` its centre): sphere ``c·u + r``; capsule ``c·u + h|a·u| + r``; cylinder
``c·u + h|a·u| + r√(1 − (a·u)²)`` (``a`` its axis, ``h`` its half-length); box
``c·u + Σᵢ sᵢ|Rᵢ·u|``. Exact for these shapes, so the figures are the geoms' own reach.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from blct.physics import require_mujoco
from blct.physics.walking.world import WalkingWorld

#: MuJoCo geom types measured (mjtGeom): sphere, capsule, cylinder, box
SPHERE, CAPSULE, CYLINDER, BOX = 2, 3, 5, 6
#: the order of :func:`support`'s columns: ahead (+x), behind (−x), left (+y), right (−y)
SIDES = ("front", "back", "left", "right")


def collision_geoms(world: WalkingWorld, robot: int = 0) -> np.ndarray:
    """Ids of robot ``robot``'s geoms that take part in contacts (contype or conaffinity
    set); every one of them is a sphere, capsule, cylinder or box."""
    m = world.model
    ids = np.array([int(g) for g in world.handles[robot].geoms
                    if m.geom_contype[g] or m.geom_conaffinity[g]])
    bad = [int(g) for g in ids if int(m.geom_type[g]) not in (SPHERE, CAPSULE, CYLINDER, BOX)]
    if bad:
        raise ValueError(f"collision geoms of a shape the footprint does not measure: {bad}")
    return ids


def support(world: WalkingWorld, geoms: np.ndarray, robot: int = 0) -> np.ndarray:
    """``(4,)`` the reach of ``geoms`` now from robot ``robot``'s trunk position, in its
    heading frame: ahead, behind, left, right (m, see :data:`SIDES`)."""
    m, d = world.model, world.data
    h = world.handles[robot]
    q = d.qpos[h.qpos:h.qpos + 7]
    w, x, y, z = q[3:7]
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    ex = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    ey = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    dirs = np.stack([ex, -ex, ey, -ey])  # (4, 3)
    centre = d.geom_xpos[geoms] - np.array([q[0], q[1], 0.0])  # (G, 3), horizontal offset
    rot = d.geom_xmat[geoms].reshape(-1, 3, 3)  # columns: the geom's axes in the world
    size = m.geom_size[geoms]
    kind = m.geom_type[geoms]
    proj = np.einsum("gij,dj->gdi", rot.transpose(0, 2, 1), dirs)  # (G, 4, 3): R_i·u
    reach = centre @ dirs.T  # (G, 4): c·u
    r, half = size[:, 0:1], size[:, 1:2]
    axis = np.abs(proj[:, :, 2])
    ext = np.zeros_like(reach)
    ext = np.where((kind == SPHERE)[:, None], r, ext)
    ext = np.where((kind == CAPSULE)[:, None], half * axis + r, ext)
    ext = np.where((kind == CYLINDER)[:, None],
                   half * axis + r * np.sqrt(np.clip(1 - axis ** 2, 0, 1)), ext)
    box = np.einsum("gi,gdi->gd", size, np.abs(proj))
    ext = np.where((kind == BOX)[:, None], box, ext)
    return (reach + ext).max(axis=0)


def swept_extent(world: WalkingWorld, commands: np.ndarray, dt: float = 0.1,
                 robot: int = 0, min_height: float = 0.15, max_tilt: float = 0.8
                 ) -> tuple[np.ndarray, bool]:
    """Drive robot ``robot`` by ``commands (N, 3)`` (own frame, one per ``dt`` step; the
    other robots get zeros) and return ``(extent (T, 4), fell)``: :func:`support` at every
    control tick until the end or a fall (trunk below ``min_height`` or tilted beyond
    ``max_tilt``, the walking team's rule), and whether it fell."""
    require_mujoco()
    geoms = collision_geoms(world, robot)
    ticks = max(1, round(dt / world.control_dt))
    cmds = np.zeros((len(world.handles), 3))
    out: list[np.ndarray] = []
    for c in np.asarray(commands, dtype=float):
        cmds[robot] = c
        for _ in range(ticks):
            world.tick(cmds)
            s = world.states()[robot]
            if s.pos[2] < min_height or s.tilt > max_tilt:
                return np.array(out).reshape(-1, 4), True
            out.append(support(world, geoms, robot))
    return np.array(out).reshape(-1, 4), False


def box_quantiles(extent: np.ndarray, qs: Sequence[float] = (0.5, 0.95, 0.99, 1.0)
                  ) -> dict[str, dict[str, float]]:
    """Per quantile ``q`` (1.0: the largest), the centred box that contains the reach
    ``extent (T, 4)`` on each side the share ``q`` of the time: its ``half_length`` (the
    larger of the ahead / behind quantiles), ``half_width`` (the larger of left / right),
    and each side's own figure (m)."""
    out: dict[str, dict[str, float]] = {}
    for q in qs:
        side = {s: float(np.quantile(extent[:, k], q)) for k, s in enumerate(SIDES)}
        out[f"p{round(100 * q)}" if q < 1 else "max"] = {
            **side, "half_length": max(side["front"], side["back"]),
            "half_width": max(side["left"], side["right"])}
    return out
