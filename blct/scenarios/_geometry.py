"""Small numpy oriented-box helpers used at map-generation time (not in the simulator).

The simulator's batched torch geometry lives elsewhere; these helpers only serve the
generators (start-pose rejection sampling) and the geodesic grid (clearance of cell
centres), where the data are a handful of boxes and plain numpy is simplest.

A box is ``(cx, cy, heading, half_x, half_y)``.
"""

from __future__ import annotations

import numpy as np


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners ``(..., 4, 2)`` of boxes ``(..., 5)``, counter-clockwise."""
    boxes = np.asarray(boxes, dtype=np.float64)
    c, s = np.cos(boxes[..., 2]), np.sin(boxes[..., 2])
    hx, hy = boxes[..., 3], boxes[..., 4]
    sx = np.array([1.0, -1.0, -1.0, 1.0])
    sy = np.array([1.0, 1.0, -1.0, -1.0])
    lx = sx * hx[..., None]
    ly = sy * hy[..., None]
    x = boxes[..., 0, None] + c[..., None] * lx - s[..., None] * ly
    y = boxes[..., 1, None] + s[..., None] * lx + c[..., None] * ly
    return np.stack((x, y), axis=-1)


def boxes_overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Separating-axis overlap test of boxes ``a`` and ``b`` (broadcast over ``...``).

    ``b`` is grown by ``margin`` on each half-extent first (a square inflation, which is
    conservative: it covers the rounded Minkowski sum), so ``True`` means "closer than
    ``margin`` or overlapping". Touching at exactly zero depth does not count.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.array(b, dtype=np.float64)
    b[..., 3:5] += margin
    a, b = np.broadcast_arrays(a, b)
    ca, cb = box_corners(a), box_corners(b)
    overlap = np.ones(a.shape[:-1], dtype=bool)
    for box in (a, b):
        for ang in (box[..., 2], box[..., 2] + 0.5 * np.pi):
            axis = np.stack((np.cos(ang), np.sin(ang)), axis=-1)[..., None, :]
            pa = np.sum(ca * axis, axis=-1)
            pb = np.sum(cb * axis, axis=-1)
            sep = (pa.max(-1) <= pb.min(-1)) | (pb.max(-1) <= pa.min(-1))
            overlap &= ~sep
    return overlap


def point_box_distance(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Euclidean distance from points ``(..., 2)`` to boxes ``(..., 5)``; 0 inside."""
    points = np.asarray(points, dtype=np.float64)
    boxes = np.asarray(boxes, dtype=np.float64)
    c, s = np.cos(boxes[..., 2]), np.sin(boxes[..., 2])
    dx = points[..., 0] - boxes[..., 0]
    dy = points[..., 1] - boxes[..., 1]
    qx = np.abs(c * dx + s * dy) - boxes[..., 3]
    qy = np.abs(-s * dx + c * dy) - boxes[..., 4]
    return np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))


def axis_box(xmin: float, xmax: float, ymin: float, ymax: float) -> list[float]:
    """Axis-aligned box from its extents, as ``[cx, cy, 0, half_x, half_y]``."""
    return [
        0.5 * (xmin + xmax),
        0.5 * (ymin + ymax),
        0.0,
        0.5 * (xmax - xmin),
        0.5 * (ymax - ymin),
    ]


def segment_box_distance(p0: np.ndarray, p1: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Distance between segments ``p0 -> p1`` (``(..., 2)`` each) and boxes; 0 if they meet.

    For a segment and a convex polygon that do not intersect, the closest pair involves an
    endpoint of the segment or a vertex of the polygon, so the distance is the smallest of
    the two endpoint-box distances and the four corner-segment distances.
    """
    p0 = np.asarray(p0, dtype=np.float64)
    p1 = np.asarray(p1, dtype=np.float64)
    boxes = np.asarray(boxes, dtype=np.float64)
    c, s = np.cos(boxes[..., 2]), np.sin(boxes[..., 2])
    hx, hy = boxes[..., 3], boxes[..., 4]

    def local(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dx, dy = p[..., 0] - boxes[..., 0], p[..., 1] - boxes[..., 1]
        return c * dx + s * dy, -s * dx + c * dy

    ax, ay = local(p0)
    bx, by = local(p1)
    dx, dy = bx - ax, by - ay
    # Liang-Barsky clipping of the segment against the box
    tmin = np.zeros(np.broadcast(ax, bx, hx).shape)
    tmax = np.ones_like(tmin)
    hit = np.ones(tmin.shape, dtype=bool)
    for p, d, h in ((ax, dx, hx), (ay, dy, hy)):
        par = np.abs(d) < 1e-12
        hit &= ~(par & (np.abs(p) > h))
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-h - p) / d
            t2 = (h - p) / d
        lo = np.where(par, -np.inf, np.minimum(t1, t2))
        hi = np.where(par, np.inf, np.maximum(t1, t2))
        tmin = np.maximum(tmin, lo)
        tmax = np.minimum(tmax, hi)
    hit &= tmin <= tmax

    def pt_box(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.hypot(np.maximum(np.abs(x) - hx, 0.0), np.maximum(np.abs(y) - hy, 0.0))

    dist = np.minimum(pt_box(ax, ay), pt_box(bx, by))
    len2 = np.maximum(dx * dx + dy * dy, 1e-300)
    for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
        vx, vy = sx * hx, sy * hy
        t = np.clip(((vx - ax) * dx + (vy - ay) * dy) / len2, 0.0, 1.0)
        dist = np.minimum(dist, np.hypot(ax + t * dx - vx, ay + t * dy - vy))
    return np.where(hit, 0.0, dist)
