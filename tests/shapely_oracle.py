"""Shapely as the independent geometry oracle of the simulator's tests: per state, whether
any body overlaps a wall and how close the nearest body comes to one. Each test builds the
polygons its own way (the simulator's boxes, or corners written out independently)."""

from __future__ import annotations

import numpy as np
import shapely


def overlap_and_distance(bodies: np.ndarray, walls: np.ndarray, mask: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
    """``bodies (S, B)`` and ``walls (S, W)`` shapely polygons, ``mask (S, W)`` the walls
    that exist: ``(S,)`` whether any body overlaps an existing wall (by more than 1e-12 m²)
    and ``(S,)`` the smallest body–wall distance."""
    bp, wp = bodies[:, :, None], walls[:, None, :]
    area = np.where(mask[:, None], shapely.area(shapely.intersection(bp, wp)), 0.0)
    dist = np.where(mask[:, None], shapely.distance(bp, wp), np.inf)
    S = len(bodies)
    return (area > 1e-12).reshape(S, -1).any(-1), dist.reshape(S, -1).min(-1)
