"""Compiled CPU kernels (numba) of the team model, under their historical import path.

The box geometry's kernels (rays, overlap, wall frames) are in :mod:`blct.model.box_kernels`;
the lower level's row kernels (collision-barrier and velocity rows) in
:mod:`blct.lower.row_kernels`, where they belong. Both are re-exported here, so
``from blct.model import kernels`` keeps working; new code imports from those modules.
"""

from __future__ import annotations

from bilevel._numba import AVAILABLE, njit
from blct.lower.row_kernels import (
    DUPLICATE_TOL,
    OPPOSED,
    SPARE_ROWS,
    SQUEEZE_SLACK,
    WITNESS_SPEED,
    _barrier_rows_env,
    _pair_key,
    _repeats,
    _squeeze_targets,
    _velocity_rows_env,
    _write_row,
    collision_rows_batch,
    velocity_rows_batch,
)
from blct.model.box_kernels import (
    FAST,
    _any_overlap_env,
    _box_ray_starts,
    _cast_rays_env,
    _corner,
    _corner_distances,
    _corners,
    _frames,
    _point_box,
    _point_box_dist,
    _sat_depth,
    any_overlap_batch,
    box_rays_batch,
    cast_rays_batch,
    wall_frames_batch,
)

__all__ = [
    "AVAILABLE", "DUPLICATE_TOL", "FAST", "OPPOSED", "SPARE_ROWS", "SQUEEZE_SLACK",
    "WITNESS_SPEED", "_any_overlap_env", "_barrier_rows_env", "_box_ray_starts",
    "_cast_rays_env", "_corner", "_corner_distances", "_corners", "_frames", "_pair_key",
    "_point_box", "_point_box_dist", "_repeats", "_sat_depth", "_squeeze_targets",
    "_velocity_rows_env", "_write_row", "any_overlap_batch", "box_rays_batch",
    "cast_rays_batch", "collision_rows_batch", "njit", "velocity_rows_batch",
    "wall_frames_batch",
]
