"""Batched ray casts against oriented boxes (torch, with a compiled CPU path): the
simulator's lidar-like range readings.

Conventions as :mod:`blct.model.geometry`: a box is ``(..., 5)`` = ``(cx, cy, heading,
half_x, half_y)``; a ray that hits nothing within ``max_range`` reads ``max_range``, one
starting inside a box reads 0. The compiled kernels (:mod:`blct.model.box_kernels`) run the
same formulas on CPU tensors without gradients (:func:`blct.model.compiled.kernel_applies`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from bilevel._numba import Kernel
from blct.model.compiled import float64_numpy, kernel_applies
from blct.model.frames import _to_local

__all__ = ["box_rays", "cast_rays", "ray_box_intersection"]


def _slab(q: Tensor, u: Tensor, h: Tensor) -> tuple[Tensor, Tensor]:
    """Entry/exit ray parameters for the slab ``|x| <= h`` (``u`` = local direction)."""
    tiny = torch.finfo(u.dtype).tiny ** 0.5
    par = u.abs() < tiny  # parallel: avoid 1/0 and 0*inf
    inv = 1.0 / torch.where(par, torch.ones_like(u), u)
    t1, t2 = (-h - q) * inv, (h - q) * inv
    lo, hi = torch.minimum(t1, t2), torch.maximum(t1, t2)
    inf = torch.full_like(lo, float("inf"))
    within = q.abs() <= h
    lo = torch.where(par, torch.where(within, -inf, inf), lo)
    hi = torch.where(par, torch.where(within, inf, -inf), hi)
    return lo, hi


def ray_box_intersection(
    origins: Tensor, directions: Tensor, boxes: Tensor, max_range: float
) -> Tensor:
    """Distance ``t (...)`` along each ray to its first hit with the box (slab method).

    ``directions`` should be unit vectors (``t`` is in units of their length). Returns
    ``max_range`` when the ray misses or the hit is beyond ``max_range``, and 0 when the
    origin is inside (or on the boundary of) the box. Rays parallel to a slab are handled
    with ``torch.where`` (no division by zero).
    """
    ox, oy = origins[..., 0], origins[..., 1]
    qx, qy = _to_local(ox, oy, boxes)
    th = boxes[..., 2]
    c, s = torch.cos(th), torch.sin(th)
    dx, dy = directions[..., 0], directions[..., 1]
    ux, uy = c * dx + s * dy, -s * dx + c * dy
    qx, qy, ux, uy = torch.broadcast_tensors(qx, qy, ux, uy)
    lox, hix = _slab(qx, ux, boxes[..., 3])
    loy, hiy = _slab(qy, uy, boxes[..., 4])
    t_in = torch.maximum(lox, loy)
    t_out = torch.minimum(hix, hiy)
    t = t_in.clamp_min(0.0)
    hit = (t_in <= t_out) & (t_out >= 0) & (t <= max_range)
    return torch.where(hit, t, torch.full_like(t, max_range))


def cast_rays(
    origins: Tensor, directions: Tensor, boxes: Tensor, box_mask: Tensor, max_range: float,
    kernel: Kernel = "auto",
) -> Tensor:
    """Lidar-like ranges ``(B, R)``: nearest hit over the valid boxes of each batch row.

    ``origins``/``directions`` are ``(B, R, 2)``, ``boxes`` ``(B, W, 5)`` and ``box_mask``
    ``(B, W)`` (True = box present), so maps with different wall counts can be padded to
    one shape. Masked boxes are ignored; a ray that hits nothing reads ``max_range``.
    Extra leading dimensions in place of ``B`` also work (torch path). ``kernel``: see
    :func:`kernel_applies` (the kernel takes exactly ``(B, R, 2)`` rays).
    """
    if origins.ndim == 3 and kernel_applies(kernel, origins, directions, boxes):
        import numpy as np

        from blct.model import box_kernels as kernels

        B, R = origins.shape[:2]
        out = np.empty((B, R))
        o, d = torch.broadcast_tensors(origins, directions)
        kernels.cast_rays_batch(float64_numpy(o), float64_numpy(d), float64_numpy(boxes),
                                box_mask.contiguous().numpy(), float(max_range), out)
        return torch.from_numpy(out).to(origins.dtype)
    t = ray_box_intersection(
        origins[..., :, None, :], directions[..., :, None, :], boxes[..., None, :, :], max_range
    )  # (B, R, W)
    t = torch.where(box_mask[..., None, :], t, torch.full_like(t, max_range))
    if t.shape[-1] == 0:
        return t.new_full(t.shape[:-1], max_range)
    return t.amin(-1)


def box_rays(
    boxes: Tensor, ray_box: Tensor, ray_angle: Tensor, walls: Tensor, wall_mask: Tensor,
    max_range: float, kernel: Kernel = "auto",
) -> Tensor:
    """Ranges ``(B, R)`` of rays fixed to boxes: ray r leaves the centre of box
    ``ray_box[r]`` (of ``boxes (B, k, 5)``) at angle ``ray_angle[r]`` in that box's frame,
    against ``walls (B, W, 5)`` with ``wall_mask (B, W)``; :func:`cast_rays` otherwise."""
    if kernel_applies(kernel, boxes, walls, ray_angle):
        import numpy as np

        from blct.model import box_kernels as kernels

        out = np.empty((boxes.shape[0], ray_box.shape[0]))
        kernels.box_rays_batch(float64_numpy(boxes), ray_box.long().contiguous().numpy(),
                               float64_numpy(ray_angle), float64_numpy(walls),
                               wall_mask.contiguous().numpy(), float(max_range), out)
        return torch.from_numpy(out).to(boxes.dtype)
    ray_box = ray_box.long()
    origin = boxes[:, ray_box, :2]
    angle = boxes[:, ray_box, 2] + ray_angle
    dirs = torch.stack([torch.cos(angle), torch.sin(angle)], -1)
    return cast_rays(origin, dirs, walls, wall_mask, max_range, kernel="torch")
