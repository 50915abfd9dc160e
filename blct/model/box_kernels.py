"""Compiled CPU kernels (numba) for the simulator's per-step box geometry.

Why: every step the simulator casts 32 rays against every wall and tests every body
against every wall for overlap. In batched torch these are ≈1,000 elementwise operations on
``(N, 3, W, ·)``-shaped intermediates, memory-bound and dominating the step at N ≤ 4096.
Here each environment runs the *same formulas* as :mod:`blct.model.geometry` and
:mod:`blct.model.rays` in scalar float64 code with no intermediates.

The torch implementations stay the reference (they are tested against shapely, and these
kernels against them in ``tests/test_sim_kernels.py``) and run wherever these do not: on
GPUs, when gradients are needed, or without numba. Ties (equal distances) are broken
towards the lower index, like a stable sort.

Layout: each ``*_batch`` kernel is a loop over environments around a per-environment
helper (``_cast_rays_env``, ``_any_overlap_env``) that takes box *frames*
``(cx, cy, cos, sin, hx, hy)`` and corners, so :mod:`blct.sim.step_kernels` and the lower
level's row kernels (:mod:`blct.lower.row_kernels`) call the same helpers on frames they
computed once.
"""

from __future__ import annotations

import math

import numpy as np

from bilevel._numba import AVAILABLE, njit
from blct.model.kernel_cache import drop_stale_cache

__all__ = [
    "AVAILABLE", "FAST", "any_overlap_batch", "box_rays_batch", "cast_rays_batch",
    "njit", "wall_frames_batch",
]

FAST = {"nsz", "arcp", "contract"}  # fast-math flags of every blct kernel


@njit(cache=True, fastmath=FAST)
def _frames(boxes, mask, out):
    """Per box (cx, cy, cos, sin, hx, hy): the trigonometry done once per box."""
    for i in range(boxes.shape[0]):
        if mask is None or mask[i]:
            out[i, 0] = boxes[i, 0]
            out[i, 1] = boxes[i, 1]
            out[i, 2] = math.cos(boxes[i, 2])
            out[i, 3] = math.sin(boxes[i, 2])
            out[i, 4] = boxes[i, 3]
            out[i, 5] = boxes[i, 4]


@njit(cache=True, fastmath=FAST)
def _corner(f, i):
    """Corner i of a box frame, CCW from local (+hx, +hy) (as ``geometry.box_corners``)."""
    lx = f[4] if i == 0 or i == 3 else -f[4]
    ly = f[5] if i < 2 else -f[5]
    return f[0] + f[2] * lx - f[3] * ly, f[1] + f[3] * lx + f[2] * ly


@njit(cache=True, fastmath=FAST)
def _point_box_dist(px, py, f):
    """Signed point-box distance alone (``geometry._point_box_signed_distance``)."""
    dx, dy = px - f[0], py - f[1]
    qx, qy = f[2] * dx + f[3] * dy, -f[3] * dx + f[2] * dy
    rx = qx - max(min(qx, f[4]), -f[4])
    ry = qy - max(min(qy, f[5]), -f[5])
    if rx != 0.0 or ry != 0.0:
        return math.sqrt(rx * rx + ry * ry)  # (libm hypot is several times slower)
    return max(abs(qx) - f[4], abs(qy) - f[5])


@njit(cache=True, fastmath=FAST)
def _point_box(px, py, f):
    """Signed distance, closest boundary point and unit normal (box → point), world frame.

    The same cases and tie-breaks as :func:`blct.model.geometry.point_box_distance`.
    """
    cx, cy, c, s, hx, hy = f[0], f[1], f[2], f[3], f[4], f[5]
    dx, dy = px - cx, py - cy
    qx, qy = c * dx + s * dy, -s * dx + c * dy
    kx = max(min(qx, hx), -hx)
    ky = max(min(qy, hy), -hy)
    rx, ry = qx - kx, qy - ky
    if rx != 0.0 or ry != 0.0:
        d = math.sqrt(rx * rx + ry * ry)
        nlx, nly, clx, cly = rx / d, ry / d, kx, ky
    else:
        ex, ey = abs(qx) - hx, abs(qy) - hy
        sx = 1.0 if qx >= 0.0 else -1.0
        sy = 1.0 if qy >= 0.0 else -1.0
        if ex >= ey:
            d, nlx, nly, clx, cly = ex, sx, 0.0, sx * hx, qy
        else:
            d, nlx, nly, clx, cly = ey, 0.0, sy, qx, sy * hy
    return (d, cx + c * clx - s * cly, cy + s * clx + c * cly,
            c * nlx - s * nly, s * nlx + c * nly)


@njit(cache=True, fastmath=FAST)
def _sat_depth(a, b):
    """Minimum projected overlap over the four face normals (> 0: penetrating)."""
    ca, sa, cb, sb = a[2], a[3], b[2], b[3]
    cc = abs(ca * cb + sa * sb)
    ss = abs(sa * cb - ca * sb)
    dx, dy = a[0] - b[0], a[1] - b[1]
    hax, hay, hbx, hby = a[4], a[5], b[4], b[5]
    o1 = hax + hbx * cc + hby * ss - abs(ca * dx + sa * dy)
    o2 = hay + hbx * ss + hby * cc - abs(-sa * dx + ca * dy)
    o3 = hax * cc + hay * ss + hbx - abs(cb * dx + sb * dy)
    o4 = hax * ss + hay * cc + hby - abs(-sb * dx + cb * dy)
    return min(min(o1, o2), min(o3, o4))


@njit(cache=True, fastmath=FAST)
def _corners(f, out):
    """All four corners of a box frame into ``out (4, 2)``."""
    for i in range(4):
        out[i, 0], out[i, 1] = _corner(f, i)


@njit(cache=True, fastmath=FAST)
def _corner_distances(body, wall, cbody, cwall, out):
    """The 8 signed vertex-edge distances of two boxes (frames and corners): ``out[i]``
    body corner i to the wall, ``out[4 + i]`` wall corner i to the body."""
    for i in range(4):
        out[i] = _point_box_dist(cbody[i, 0], cbody[i, 1], wall)
        out[4 + i] = _point_box_dist(cwall[i, 0], cwall[i, 1], body)


@njit(cache=True, fastmath=FAST)
def _box_ray_starts(bf, ray_box, cr, sr, ox, oy, dx, dy):
    """Origins and world directions of rays fixed to the boxes of frames ``bf``: ray r
    leaves the centre of box ``ray_box[r]`` at the angle with cosine/sine ``cr[r]``,
    ``sr[r]`` in that box's frame (directions by the angle-addition formulas)."""
    for r in range(ray_box.shape[0]):
        f = bf[ray_box[r]]
        ox[r], oy[r] = f[0], f[1]
        dx[r] = f[2] * cr[r] - f[3] * sr[r]
        dy[r] = f[3] * cr[r] + f[2] * sr[r]


@njit(cache=True, fastmath=FAST)
def _cast_rays_env(ox, oy, dx, dy, wf, wmask, max_range, best):
    """Nearest hit of each ray ``(ox, oy, dx, dy)[r]`` over the valid wall frames ``wf``.

    Walls outer, rays inner and branch-free (selects, not ifs), so the ray loop
    vectorises; parallel rays are handled with the same ``tiny`` test as the torch slab.
    """
    tiny = math.sqrt(np.finfo(np.float64).tiny)
    R = ox.shape[0]
    for r in range(R):
        best[r] = max_range
    for w in range(wf.shape[0]):
        if not wmask[w]:
            continue
        cx, cy, c, s, hx, hy = wf[w, 0], wf[w, 1], wf[w, 2], wf[w, 3], wf[w, 4], wf[w, 5]
        for r in range(R):
            px, py = ox[r] - cx, oy[r] - cy
            qx, qy = c * px + s * py, -s * px + c * py
            ux, uy = c * dx[r] + s * dy[r], -s * dx[r] + c * dy[r]
            par_x = abs(ux) < tiny
            par_y = abs(uy) < tiny
            ix = 1.0 / (1.0 if par_x else ux)
            iy = 1.0 / (1.0 if par_y else uy)
            a1, a2 = (-hx - qx) * ix, (hx - qx) * ix
            b1, b2 = (-hy - qy) * iy, (hy - qy) * iy
            in_x = abs(qx) <= hx
            in_y = abs(qy) <= hy
            lox = (-math.inf if in_x else math.inf) if par_x else min(a1, a2)
            hix = (math.inf if in_x else -math.inf) if par_x else max(a1, a2)
            loy = (-math.inf if in_y else math.inf) if par_y else min(b1, b2)
            hiy = (math.inf if in_y else -math.inf) if par_y else max(b1, b2)
            t_in = max(lox, loy)
            t_out = min(hix, hiy)
            t = max(t_in, 0.0)
            hit = (t_in <= t_out) and (t_out >= 0.0) and (t <= max_range)
            best[r] = min(best[r], t if hit else max_range)


@njit(cache=True, fastmath=FAST)
def box_rays_batch(boxes, ray_box, ray_angle, walls, mask, max_range, out):
    """Rays fixed to boxes: ray r starts at the centre of box ``ray_box[r]`` at angle
    ``ray_angle[r]`` in that box's frame (``blct.model.rays.box_rays``)."""
    B, R, nb, W = boxes.shape[0], ray_box.shape[0], boxes.shape[1], walls.shape[1]
    cr, sr = np.cos(ray_angle), np.sin(ray_angle)
    ox, oy, dx, dy = np.empty(R), np.empty(R), np.empty(R), np.empty(R)
    bf, wf = np.empty((nb, 6)), np.empty((W, 6))
    for b in range(B):
        _frames(boxes[b], None, bf)
        _frames(walls[b], mask[b], wf)
        _box_ray_starts(bf, ray_box, cr, sr, ox, oy, dx, dy)
        _cast_rays_env(ox, oy, dx, dy, wf, mask[b], max_range, out[b])


@njit(cache=True, fastmath=FAST)
def cast_rays_batch(origins, directions, walls, mask, max_range, out):
    """:func:`blct.model.rays.cast_rays` for ``(B, R, 2)`` rays and ``(B, W, 5)`` walls."""
    B, R, W = origins.shape[0], origins.shape[1], walls.shape[1]
    ox, oy, dx, dy = np.empty(R), np.empty(R), np.empty(R), np.empty(R)
    wf = np.empty((W, 6))
    for b in range(B):
        for r in range(R):
            ox[r], oy[r] = origins[b, r, 0], origins[b, r, 1]
            dx[r], dy[r] = directions[b, r, 0], directions[b, r, 1]
        _frames(walls[b], mask[b], wf)
        _cast_rays_env(ox, oy, dx, dy, wf, mask[b], max_range, out[b])


@njit(cache=True, fastmath=FAST)
def _any_overlap_env(bf, wf, wmask):
    """Whether any body frame of ``bf`` overlaps any valid wall frame (SAT depth > 0)."""
    for k in range(bf.shape[0]):
        for w in range(wf.shape[0]):
            if wmask[w] and _sat_depth(bf[k], wf[w]) > 0.0:
                return True
    return False


@njit(cache=True, fastmath=FAST)
def any_overlap_batch(bodies, walls, mask, out):
    """Whether any body overlaps any valid wall (SAT depth > 0), per environment."""
    B, nb, W = bodies.shape[0], bodies.shape[1], walls.shape[1]
    bf = np.empty((nb, 6))
    wf = np.empty((W, 6))
    for b in range(B):
        _frames(bodies[b], None, bf)
        _frames(walls[b], mask[b], wf)
        out[b] = _any_overlap_env(bf, wf, mask[b])


@njit(cache=True, fastmath=FAST)
def wall_frames_batch(walls, mask, frames, corners):
    """Frames ``(P, W, 6)`` and corners ``(P, W, 4, 2)`` of every valid wall: fixed for an
    instance, so callers that step many times compute them once (masked rows untouched)."""
    for p in range(walls.shape[0]):
        _frames(walls[p], mask[p], frames[p])
        for w in range(walls.shape[1]):
            if mask[p, w]:
                _corners(frames[p, w], corners[p, w])


# numba keys a cached kernel on its own file only, and these kernels inline code and frozen
# constants of other files: drop this module's cache when one of them changed (found, not
# listed: blct.model.kernel_cache), before any kernel's first call reads it
drop_stale_cache(__file__, globals())
