"""How close the walking team comes to the walls, from MuJoCo's own geometry.

:class:`WallClearance` gives the smallest signed distance (m; negative: penetration)
between any geom of the team that can touch a wall — every collision geom of both Go1s,
legs and feet included, and the payload board — and any wall geom, at the poses in
``data.geom_xpos`` (after :func:`mujoco.mj_step`, those of the step's start, the poses the
contacts of the collision test were found at). Exact per pair: MuJoCo's
:func:`mujoco.mj_geomDistance` (the collision functions' distance, GJK for the convex
pairs). Cheap at the trot's 100 Hz: a 2-D bound prunes the pairs first — a geom's centre
is at least its bounding radius (``geom_rbound``) from its surface, and no point of a wall
(a vertical box on the floor) is nearer a point than the wall's footprint rectangle is to
the point's projection — so the pairs are visited by that lower bound and the visit stops
once the bound passes the best distance found (typically a handful of calls of the ~500
pairs). Reading distances changes nothing in the simulation.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from blct.physics import require_mujoco


def wall_reachers(model, movers: Iterable[int], walls: Iterable[int]) -> np.ndarray:
    """The geoms of ``movers`` that a contact with some geom of ``walls`` can involve
    (MuJoCo's contype / conaffinity rule), sorted."""
    walls = list(walls)
    out = []
    for g in movers:
        for w in walls:
            if (model.geom_contype[g] & model.geom_conaffinity[w]) or \
                    (model.geom_conaffinity[g] & model.geom_contype[w]):
                out.append(int(g))
                break
    return np.array(sorted(out), dtype=int)


def rectangle_distance(points: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """``(P, R)`` signed distances of 2-D ``points (P, 2)`` to rectangles ``rects (R, 5)``
    ``(cx, cy, θ, half x, half y)`` (negative inside)."""
    c, s = np.cos(rects[:, 2]), np.sin(rects[:, 2])
    dx = points[:, None, 0] - rects[None, :, 0]
    dy = points[:, None, 1] - rects[None, :, 1]
    qx = np.abs(c * dx + s * dy) - rects[None, :, 3]
    qy = np.abs(-s * dx + c * dy) - rects[None, :, 4]
    outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
    return outside + np.minimum(np.maximum(qx, qy), 0.0)


class WallClearance:
    """The team's smallest geom–wall distance (module docstring).

    Args:
        model: the compiled team model.
        movers: candidate geoms of the robots and the payload (those that cannot touch a
            wall, the visual meshes and posts, are dropped).
        walls: the wall geoms.
        rects: the walls' footprints ``(W, 5)`` ``(cx, cy, θ, half x, half y)`` in the
            order of ``walls`` (the layout's wall array).
    """

    def __init__(self, model, movers: Iterable[int], walls: Iterable[int],
                 rects: np.ndarray) -> None:
        self._mujoco = require_mujoco()
        self.model = model
        self.walls = np.asarray(list(walls), dtype=int)
        self.rects = np.asarray(rects, dtype=float).reshape(len(self.walls), 5)
        self.geoms = wall_reachers(model, movers, self.walls)
        self.rbound = np.asarray(model.geom_rbound[self.geoms], dtype=float)
        self.calls = 0  # mj_geomDistance calls made (the pruning's measure)
        self.evaluations = 0

    def __call__(self, data) -> float:
        """The smallest signed distance (m) at ``data``'s geom poses; ``inf`` without walls."""
        self.evaluations += 1
        if len(self.walls) == 0 or len(self.geoms) == 0:
            return math.inf
        centre = rectangle_distance(data.geom_xpos[self.geoms, :2], self.rects)
        bound = centre - self.rbound[:, None]
        flat = bound.ravel()
        order = np.argsort(flat, kind="stable")
        best = math.inf
        nw = len(self.walls)
        geom_distance = self._mujoco.mj_geomDistance
        for k in order:
            if flat[k] >= best:
                break
            g, w = divmod(int(k), nw)
            # an upper bound on the pair's distance (the centre lies inside the geom) plus
            # room for the height: the returned distance is exact below distmax
            distmax = max(float(centre[g, w]), 0.0) + 1.0
            d = geom_distance(self.model, data, int(self.geoms[g]), int(self.walls[w]),
                              distmax, None)
            self.calls += 1
            best = min(best, float(d))
        return best
