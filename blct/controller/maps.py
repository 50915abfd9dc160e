"""The maps as the controller's kernels read them: a :class:`~blct.scenarios.Layout`'s
walls, goal and geodesic grid in the simulator's compiled arrays (built exactly as the
simulator builds them, so the observation is the training-time one)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from blct.config import SimParams
from blct.controller.errors import ControllerError


@dataclass
class MapArrays:
    """One or more maps as the kernels read them (:class:`blct.sim.compiled_world.CompiledWorld`'s
    arrays): wall frames and corners, masks, goals, geodesic grids."""

    frames: np.ndarray
    corners: np.ndarray
    wall_mask: np.ndarray
    goal: np.ndarray
    fields: np.ndarray
    origins: np.ndarray
    resolution: float
    K: int
    rows: int

    def __len__(self) -> int:
        return int(self.goal.shape[0])


def layout_from_walls(walls: Any, goal: Any, start: Any | None = None) -> Any:
    """A :class:`~blct.scenarios.Layout` for wall boxes ``(W, 5)`` and a goal ``(2,)``: its
    geodesic grid (the observation's distance and direction) computed here, on a grid
    that covers the walls with a margin, at the scenarios' resolution."""
    from blct import scenarios
    from blct.scenarios.geodesic import RESOLUTION, compute_field

    walls = np.asarray(walls, np.float64).reshape(-1, 5)
    goal = np.asarray(goal, np.float64).reshape(2)
    if walls.shape[0] == 0 or not np.isfinite(walls).all() or not np.isfinite(goal).all():
        raise ControllerError("walls must be finite (W, 5) boxes (x, y, θ, length, width), "
                              "W ≥ 1, and the goal a finite (2,) point")
    ext = 0.5 * np.hypot(walls[:, 3], walls[:, 4])
    lo = np.minimum((walls[:, :2] - ext[:, None]).min(0), goal) - 1.0
    hi = np.maximum((walls[:, :2] + ext[:, None]).max(0), goal) + 1.0
    ny, nx = (int(math.ceil(s / RESOLUTION)) + 1 for s in (hi - lo)[::-1])
    shape = (ny, nx)
    field = compute_field(walls, goal, lo, shape, RESOLUTION)
    start = np.zeros(5) if start is None else np.asarray(start, np.float64)
    return scenarios.Layout(walls=walls, start=start, goal=goal, widths=(),
                            params={"side_by_side": False, "start_mode": "given"},
                            solvable=True, solvable_reason="given", field=field,
                            field_origin=lo, field_resolution=RESOLUTION, scenario="")


def map_arrays(layouts: Sequence[Any], params: SimParams, max_walls: int = 8) -> MapArrays:
    """The kernels' arrays of ``layouts``, built exactly as the simulator builds them
    (float32 pool, padding columns trimmed, :class:`~blct.sim.compiled_world.CompiledWorld`)."""
    from blct import scenarios
    from blct.sim.compiled_world import CompiledWorld
    from blct.sim.simulator import _trim_wall_padding

    pool = _trim_wall_padding(scenarios.stack(list(layouts), max_walls=max_walls))
    world = CompiledWorld(pool, params, ray_directions(params))
    return MapArrays(world.frames, world.corners, world.wall_mask, world.goal, world.fields,
                     world.origins, world.resolution, world.K, world.rows)


def ray_directions(params: SimParams) -> torch.Tensor:
    """``DQCTSim._ray_directions`` (float32, as the simulator rounds the angles)."""
    rows = [(0, 2 * math.pi * i / params.payload_rays) for i in range(params.payload_rays)]
    for b in (1, 2):
        rows += [(b, 2 * math.pi * i / params.robot_rays) for i in range(params.robot_rays)]
    return torch.tensor(rows, dtype=torch.float32).reshape(-1, 2)
