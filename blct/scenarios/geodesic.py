"""Geodesic distance to the goal for the payload centre, precomputed per map.

Free space
    A grid of ``resolution`` (default 0.05 m) cells. A cell is *free* when its centre is at
    least ``inflation`` (default 0.15 m, a robot's half-width) from every wall box. Along a
    flat wall this is necessary for a collision-free team: the robot centres lie on the
    payload axis on both sides of the payload centre, so one of them is no farther from
    the wall line than the payload centre, and every robot footprint contains the disk of
    radius 0.15 m around its centre. (Next to a convex wall corner the payload centre can
    come closer, down to the payload's half-width; see the band below.)

Distance (accuracy: exact where the goal is visible, a few cm elsewhere)
    1. Every free cell whose straight segment to the goal keeps a clearance of at least
       ``inflation`` from all walls (an exact segment-box distance test, continuous, not
       on the grid) gets its exact Euclidean distance: these cells are linked to a virtual
       source node at the goal with that weight.
    2. All other cells are reached by Dijkstra (:func:`scipy.sparse.csgraph.dijkstra`) from
       that source over a *multi-stencil* grid graph: every free cell links to the free
       cells at offsets ``(di, dj)`` with ``max(|di|, |dj|) <= 4`` and
       ``gcd(|di|, |dj|) = 1`` (48 directions, edge length = Euclidean length) whose
       straight segment crosses only free cells. Neighbouring directions are at most
       14.04 deg apart, so a straight stretch is over-estimated by at most
       ``1/cos(7.02 deg) - 1 = 0.75 %`` (plain 8-connectivity: 8.2 %), and only over the part
       of the path beyond the last point that sees the goal. Behind a turn's corner the
       field matches the exact path around the inflated (rounded) inner corner to within
       about 5 cm (mean ~2 cm), most of it from the free-space boundary being resolved to
       the cell centres.
    3. The goal's own cell is pinned to 0.

Outside the free space
    Cells inside the inflation band (centre outside every wall but closer than
    ``inflation`` to one) receive a continuation: they are reached only *from* free cells
    (directed 8-neighbour edges free -> band and band -> band), so they never shorten a path
    between free cells, yet the field stays finite and continuous where a team can still be
    collision-free (near convex corners) and a bilinear lookup at a point more than
    ``0.071 m = resolution / sqrt(2)`` from every wall never mixes in the unreachable value.
    Every cell not reached this way (inside the walls, outside the map) holds the large
    finite :data:`UNREACHABLE`.

Cache
    A field is a pure function of its inputs, so :func:`compute_field` keeps each one on
    disk (``$BLCT_CACHE/geodesic/``, default ``~/.cache/blct``; ``BLCT_CACHE=off``
    disables it), keyed by a hash of the inputs (walls, goal, grid, resolution, inflation,
    stencil), :data:`FIELD_VERSION` and the source of this module and
    ``_geometry.py``: an edit of the algorithm never reads an old field (the files:
    :mod:`blct.scenarios.geodesic_cache`). Every file
    carries the digest of its values; one that does not verify (truncated, corrupt, another
    shape) is rebuilt and rewritten, and an unwritable cache only costs the rebuild. Building
    the ≈ 600 fields a default command needs took ≈ 8 s; reading them back takes ≈ 0.1 s.

Lookup
    :func:`geodesic_distance` (torch, batched over environments, no Python loop) and
    :func:`lookup_numpy` interpolate bilinearly between cell centres and clamp points to the
    grid's edge cells.
"""

from __future__ import annotations

import hashlib
import struct
from functools import lru_cache
from math import gcd
from pathlib import Path

import numpy as np
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from blct.scenarios._geometry import box_corners, point_box_distance, segment_box_distance
from blct.scenarios.geodesic_cache import _read_cached, _write_cached, cache_dir

__all__ = [
    "RESOLUTION",
    "INFLATION",
    "UNREACHABLE",
    "STENCIL_RADIUS",
    "cell_centres",
    "clearance_grid",
    "visible_cells",
    "compute_field",
    "build_field",
    "field_key",
    "FIELD_VERSION",
    "geodesic_distance",
    "lookup_numpy",
]

#: Grid cell size in metres.
RESOLUTION = 0.05
#: Wall inflation for the payload centre (a robot's half-width), metres.
INFLATION = 0.15
#: Value of cells from which the goal cannot be reached (metres; far above any path here).
UNREACHABLE = 100.0
#: Stencil radius of the Dijkstra graph (cells).
STENCIL_RADIUS = 4
#: Version of the field construction; part of every cache key (bump it when the field of
#: the same inputs changes; edits of this module's source change the key anyway).
FIELD_VERSION = 1


@lru_cache(maxsize=1)
def _code_digest() -> bytes:
    """Hash of the source the field depends on (this module and ``_geometry.py``)."""
    h = hashlib.sha256(f"field-v{FIELD_VERSION}".encode())
    here = Path(__file__).resolve().parent
    for name in ("geodesic.py", "_geometry.py"):
        try:
            h.update((here / name).read_bytes())
        except OSError:  # no source (a frozen install): the version constant alone
            h.update(name.encode())
    return h.digest()


def field_key(walls: np.ndarray, goal: np.ndarray, origin: np.ndarray, shape: tuple[int, int],
              resolution: float, inflation: float, stencil_radius: int) -> str:
    """The cache key of a field: sha256 of its inputs (as float64) and of the code."""
    h = hashlib.sha256(_code_digest())
    walls = np.ascontiguousarray(np.asarray(walls, dtype=np.float64).reshape(-1, 5))
    for a in (walls, goal, origin):
        a = np.ascontiguousarray(np.asarray(a, dtype="<f8"))
        h.update(struct.pack("<q", a.size))
        h.update(a.tobytes())
    h.update(struct.pack("<qqddq", int(shape[0]), int(shape[1]), float(resolution),
                         float(inflation), int(stencil_radius)))
    return h.hexdigest()


def cell_centres(origin: np.ndarray, shape: tuple[int, int], resolution: float) -> np.ndarray:
    """World coordinates ``(H, W, 2)`` of the cell centres (rows along y, columns along x)."""
    h, w = shape
    xs = origin[0] + resolution * np.arange(w)
    ys = origin[1] + resolution * np.arange(h)
    gx, gy = np.meshgrid(xs, ys)
    return np.stack((gx, gy), axis=-1)


def clearance_grid(
    walls: np.ndarray, origin: np.ndarray, shape: tuple[int, int], resolution: float
) -> np.ndarray:
    """Distance ``(H, W)`` from each cell centre to the nearest wall box (0 inside a wall)."""
    pts = cell_centres(np.asarray(origin, dtype=np.float64), shape, resolution)
    walls = np.asarray(walls, dtype=np.float64).reshape(-1, 5)
    if walls.shape[0] == 0:
        return np.full(shape, np.inf)
    d = point_box_distance(pts[:, :, None, :], walls[None, None, :, :])
    return d.min(axis=-1)


@lru_cache(maxsize=4)
def _stencil(radius: int) -> tuple[tuple[int, int, float, tuple[tuple[int, int], ...]], ...]:
    """All offsets ``(di, dj, length_in_cells, intermediate cells)`` of the stencil."""
    out = []
    ts = np.linspace(0.0, 1.0, 16 * radius + 1)[1:-1]
    for di in range(-radius, radius + 1):
        for dj in range(-radius, radius + 1):
            if (di, dj) == (0, 0) or gcd(abs(di), abs(dj)) != 1:
                continue
            cells = {(int(np.rint(t * di)), int(np.rint(t * dj))) for t in ts}
            cells -= {(0, 0), (di, dj)}
            out.append((di, dj, float(np.hypot(di, dj)), tuple(sorted(cells))))
    return tuple(out)


def visible_cells(
    walls: np.ndarray,
    goal: np.ndarray,
    origin: np.ndarray,
    shape: tuple[int, int],
    resolution: float,
    inflation: float,
    free: np.ndarray,
) -> np.ndarray:
    """Flat indices (sorted) of free cells whose straight segment to ``goal`` stays in the
    continuous free space (clearance >= ``inflation`` from every wall along the segment)."""
    idx = np.flatnonzero(free)
    pts = cell_centres(origin, shape, resolution).reshape(-1, 2)[idx]
    walls = np.asarray(walls, dtype=np.float64).reshape(-1, 5)
    if walls.shape[0] == 0:
        return idx
    # cheap pre-filter: a segment whose bounding box is at least `inflation` away from a
    # wall's bounding box (along x or y) clears that wall; test the rest exactly
    corners = box_corners(walls)
    wlo, whi = corners.min(axis=1), corners.max(axis=1)  # (N, 2)
    slo, shi = np.minimum(pts, goal), np.maximum(pts, goal)  # (M, 2)
    near = np.all(
        (slo[:, None, :] < whi[None, :, :] + inflation)
        & (shi[:, None, :] > wlo[None, :, :] - inflation),
        axis=-1,
    )
    ci, wi = np.nonzero(near)
    d = segment_box_distance(goal, pts[ci], walls[wi])
    blocked = np.zeros(idx.shape, dtype=bool)
    blocked[ci[d < inflation]] = True
    return idx[~blocked]


def compute_field(
    walls: np.ndarray,
    goal: np.ndarray,
    origin: np.ndarray,
    shape: tuple[int, int],
    resolution: float = RESOLUTION,
    inflation: float = INFLATION,
    stencil_radius: int = STENCIL_RADIUS,
) -> np.ndarray:
    """Geodesic distance grid ``(H, W)`` (float32) to ``goal``: :func:`build_field`'s
    result, read from the on-disk cache when it holds this field (see the module
    docstring), else built and stored. Same arguments and errors as :func:`build_field`."""
    shape = (int(shape[0]), int(shape[1]))
    folder = cache_dir()
    if folder is None:
        return build_field(walls, goal, origin, shape, resolution, inflation, stencil_radius)
    path = folder / (field_key(walls, goal, origin, shape, resolution, inflation,
                               stencil_radius) + ".f32")
    field = _read_cached(path, shape)
    if field is None:
        field = build_field(walls, goal, origin, shape, resolution, inflation, stencil_radius)
        _write_cached(path, field)
    return field


def build_field(
    walls: np.ndarray,
    goal: np.ndarray,
    origin: np.ndarray,
    shape: tuple[int, int],
    resolution: float = RESOLUTION,
    inflation: float = INFLATION,
    stencil_radius: int = STENCIL_RADIUS,
) -> np.ndarray:
    """Geodesic distance grid ``(H, W)`` (float32) to ``goal`` for the payload centre,
    computed (no cache).

    Args:
        walls: ``(N, 5)`` wall boxes.
        goal: ``(2,)`` goal (must lie in free space).
        origin: ``(2,)`` world position of the centre of cell ``[0, 0]``.
        shape: ``(H, W)``; row ``i`` is at ``y = origin[1] + i * resolution``, column ``j``
            at ``x = origin[0] + j * resolution``.
        resolution: cell size (m).
        inflation: minimum wall clearance of a free cell centre (m).
        stencil_radius: Dijkstra stencil radius in cells (1 = 8-connected).

    Raises:
        ValueError: if the goal is outside the grid or not in free space.
    """
    origin = np.asarray(origin, dtype=np.float64)
    goal = np.asarray(goal, dtype=np.float64)
    h, w = shape
    n = h * w
    r = stencil_radius
    clear = clearance_grid(walls, origin, shape, resolution)
    free = clear >= inflation
    band = (clear > 0.0) & ~free
    open_ = free | band
    pad = ((r, r), (r, r))
    free_p = np.pad(free, pad)
    band_p = np.pad(band, pad)

    def window(a: np.ndarray, di: int, dj: int) -> np.ndarray:
        """``a_padded[i + di, j + dj]`` over the grid."""
        return a[r + di : r + di + h, r + dj : r + dj + w]

    # Edges u -> u + (di, dj), one column per stencil offset, sorted by flat offset so that
    # the CSR column indices come out sorted within each row.
    stencil = sorted(_stencil(r), key=lambda o: o[0] * w + o[1])
    valid = np.empty((h, w, len(stencil)), dtype=bool)
    for k, (di, dj, _, inter) in enumerate(stencil):
        m = free & window(free_p, di, dj)
        for a, b in inter:
            m &= window(free_p, a, b)
        if max(abs(di), abs(dj)) == 1:
            # continuation into the inflation band: open -> band only
            m |= open_ & window(band_p, di, dj)
        valid[:, :, k] = m
    edges = valid.reshape(n, len(stencil))
    offsets = np.array([di * w + dj for di, dj, _, _ in stencil], dtype=np.int64)
    lengths = np.array([ln * resolution for _, _, ln, _ in stencil])
    src, kk = np.nonzero(edges)
    indices = src + offsets[kk]
    data = lengths[kk]

    # virtual source node n at the exact goal, linked to every free cell that sees it
    g = (goal - origin) / resolution  # (column, row) coordinates
    gj, gi = int(np.rint(g[0])), int(np.rint(g[1]))
    if not (0 <= gi < h and 0 <= gj < w):
        raise ValueError(f"goal {goal.tolist()} lies outside the grid")
    if not free[gi, gj]:
        raise ValueError(f"goal {goal.tolist()} is not in free space")
    near = visible_cells(walls, goal, origin, shape, resolution, inflation, free)
    centres = cell_centres(origin, shape, resolution).reshape(-1, 2)[near]
    dist_goal = np.linalg.norm(centres - goal, axis=-1)

    counts = np.concatenate([edges.sum(axis=1), [near.size]])
    indptr = np.concatenate([[0], np.cumsum(counts)])
    indices = np.concatenate([indices, near])
    data = np.concatenate([data, np.maximum(dist_goal, 1e-9)])  # no zero weights
    graph = csr_matrix((data, indices, indptr), shape=(n + 1, n + 1))
    graph.has_sorted_indices = True
    dist = dijkstra(graph, directed=True, indices=n)[:n]
    dist = np.where(np.isfinite(dist), np.minimum(dist, UNREACHABLE), UNREACHABLE)
    field = dist.reshape(h, w).astype(np.float32)
    field[gi, gj] = 0.0
    return field


def lookup_numpy(
    field: np.ndarray, origin: np.ndarray, resolution: float, points: np.ndarray
) -> np.ndarray:
    """Bilinear lookup of one grid at world points ``(..., 2)``, clamped to the grid."""
    field = np.asarray(field, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    h, w = field.shape
    u = np.clip((points[..., 0] - origin[0]) / resolution, 0.0, w - 1)
    v = np.clip((points[..., 1] - origin[1]) / resolution, 0.0, h - 1)
    j0 = np.minimum(np.floor(u).astype(np.int64), max(w - 2, 0))
    i0 = np.minimum(np.floor(v).astype(np.int64), max(h - 2, 0))
    j1, i1 = np.minimum(j0 + 1, w - 1), np.minimum(i0 + 1, h - 1)
    fu, fv = u - j0, v - i0
    return (
        field[i0, j0] * (1 - fu) * (1 - fv)
        + field[i0, j1] * fu * (1 - fv)
        + field[i1, j0] * (1 - fu) * fv
        + field[i1, j1] * fu * fv
    )


def geodesic_distance(
    fields: torch.Tensor,
    origins: torch.Tensor,
    resolution: float,
    index: torch.Tensor,
    points: torch.Tensor,
) -> torch.Tensor:
    """Batched bilinear lookup of geodesic distances.

    Args:
        fields: ``(P, H, W)`` grids (``LayoutBatch.fields``).
        origins: ``(P, 2)`` centre of cell ``[0, 0]`` of each grid.
        resolution: cell size (m).
        index: ``(B,)`` long, which grid each query uses.
        points: ``(B, 2)`` world points; outside the grid they are clamped to its edge.

    Returns:
        ``(B,)`` distances in the promoted dtype of ``fields`` and ``points``;
        differentiable with respect to ``points`` (inside the grid).
    """
    p, h, w = fields.shape
    dtype = torch.promote_types(fields.dtype, points.dtype)
    index = index.to(device=fields.device, dtype=torch.long)
    org = origins[index].to(dtype)
    pts = points.to(dtype)
    u = ((pts[:, 0] - org[:, 0]) / resolution).clamp(0.0, w - 1)
    v = ((pts[:, 1] - org[:, 1]) / resolution).clamp(0.0, h - 1)
    j0 = u.detach().floor().long().clamp(0, max(w - 2, 0))
    i0 = v.detach().floor().long().clamp(0, max(h - 2, 0))
    j1 = (j0 + 1).clamp(max=w - 1)
    i1 = (i0 + 1).clamp(max=h - 1)
    fu = u - j0.to(dtype)
    fv = v - i0.to(dtype)
    flat = fields.reshape(-1)
    base = index * (h * w)

    def at(i: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
        return flat[base + i * w + j].to(dtype)

    return (
        at(i0, j0) * (1 - fu) * (1 - fv)
        + at(i0, j1) * fu * (1 - fv)
        + at(i1, j0) * (1 - fu) * fv
        + at(i1, j1) * fu * fv
    )
