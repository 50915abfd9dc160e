"""Batched 2D oriented-box geometry in torch.

Walls, the payload and the robots are all oriented boxes, and the simulator, the
collision-barrier rows of the lower-level QP and the lidar-like observations all need
overlap tests, signed distances with witness points and ray casts for thousands of
environments at once. Everything here is therefore written as elementwise tensor code:
no Python loop over batch elements, leading dimensions broadcast, float32 and float64
both work, on any device, and no function produces NaN (values or gradients) at
degenerate configurations such as corners, boundary points or box centres.

Conventions
-----------
* A box is a tensor ``(..., 5)`` = ``(cx, cy, heading, half_x, half_y)``; ``half_x`` is
  the half-extent along the box's own x axis ``u = (cos heading, sin heading)``, ``half_y``
  along its y axis ``v = (-sin heading, cos heading)``.
* Signed distances are positive when separated and negative when penetrating.
* *Touching counts as not overlapping*: with the default ``tol = 0`` two boxes overlap
  only if they penetrate by a strictly positive depth (and a point exactly on a box's
  boundary has distance 0, not a negative one).
* Normals are unit vectors. For point-box queries the normal points from the box towards
  the point (for an inside point: towards the nearest face, the direction in which it
  exits). For box-box queries it points from ``b`` towards ``a``, so translating ``a`` by
  ``-dist * normal`` brings the boxes into touching contact.

Ray casts live in :mod:`blct.model.rays`, the frame helpers in :mod:`blct.model.frames`, the
hand-over to the compiled kernels in :mod:`blct.model.compiled`; their public names are
importable from here too.
"""

from __future__ import annotations

import torch
from torch import Tensor

from bilevel._numba import Kernel
from blct.model.compiled import float64_numpy, kernel_applies
from blct.model.frames import _clamp_sym, _rotate, _sign, _to_local, _to_world

__all__ = [
    "box_corners",
    "boxes_overlap",
    "any_overlap",
    "point_box_distance",
    "point_box_signed_distance",
    "box_box_distance",
    "box_box_signed_distance",
]


# --------------------------------------------------------------------------- corners


def box_corners(boxes: Tensor) -> Tensor:
    """Corners ``(..., 4, 2)`` in counter-clockwise order.

    The order is local ``(+hx, +hy), (-hx, +hy), (-hx, -hy), (+hx, -hy)`` (front-left,
    rear-left, rear-right, front-right), i.e. CCW for positive half-extents, so the result
    can be fed directly to polygon code and to vertex-edge tests.
    """
    hx, hy = boxes[..., 3:4], boxes[..., 4:5]  # (..., 1)
    sx = boxes.new_tensor([1.0, -1.0, -1.0, 1.0])
    sy = boxes.new_tensor([1.0, 1.0, -1.0, -1.0])
    lx, ly = hx * sx, hy * sy  # (..., 4)
    return _to_world(lx, ly, boxes[..., None, :])


# --------------------------------------------------------------------------- SAT


def _sat(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Separating-axis data for the 4 face normals ``(u_a, v_a, u_b, v_b)``.

    Returns ``overlap (..., 4)`` (projected interval overlap, positive = overlapping on
    that axis), ``axes (..., 4, 2)`` and ``proj (..., 4)`` = ``(c_a - c_b) . axis``.
    For two rectangles these four face normals are the only candidate separating axes
    and also the only candidate minimum-translation directions, so the SAT is exact.
    """
    a, b = torch.broadcast_tensors(a, b)
    ta, tb = a[..., 2], b[..., 2]
    ca_, sa_ = torch.cos(ta), torch.sin(ta)
    cb_, sb_ = torch.cos(tb), torch.sin(tb)
    hax, hay, hbx, hby = a[..., 3], a[..., 4], b[..., 3], b[..., 4]
    # |u_a . u_b| = |v_a . v_b| = |cos(tb - ta)|, |u_a . v_b| = |v_a . u_b| = |sin(tb - ta)|
    cc = (ca_ * cb_ + sa_ * sb_).abs()
    ss = (sa_ * cb_ - ca_ * sb_).abs()
    dx, dy = a[..., 0] - b[..., 0], a[..., 1] - b[..., 1]
    ua = torch.stack((ca_, sa_), -1)
    va = torch.stack((-sa_, ca_), -1)
    ub = torch.stack((cb_, sb_), -1)
    vb = torch.stack((-sb_, cb_), -1)
    ua, va, ub, vb = torch.broadcast_tensors(ua, va, ub, vb)
    axes = torch.stack((ua, va, ub, vb), dim=-2)
    d = torch.stack((dx, dy), -1)[..., None, :]
    proj = (axes * d).sum(-1)
    ra = torch.stack((hax, hay, hax * cc + hay * ss, hax * ss + hay * cc), -1)
    rb = torch.stack((hbx * cc + hby * ss, hbx * ss + hby * cc, hbx, hby), -1)
    overlap = ra + rb - proj.abs()
    return overlap, axes, proj


def any_overlap(bodies: Tensor, walls: Tensor, wall_mask: Tensor,
                kernel: Kernel = "auto") -> Tensor:
    """Whether any of the ``(B, k, 5)`` bodies overlaps any valid ``(B, W, 5)`` wall, (B,).

    :func:`boxes_overlap` over all pairs; on CPU the compiled kernel
    (:func:`blct.model.box_kernels.any_overlap_batch`, see :func:`kernel_applies`).
    """
    if kernel_applies(kernel, bodies, walls):
        import numpy as np

        from blct.model import box_kernels as kernels

        out = np.empty(bodies.shape[0], dtype=np.bool_)
        kernels.any_overlap_batch(float64_numpy(bodies), float64_numpy(walls),
                                  wall_mask.contiguous().numpy(), out)
        return torch.from_numpy(out)
    hit = boxes_overlap(bodies[:, :, None], walls[:, None])
    return (hit & wall_mask[:, None]).flatten(1).any(-1)


def boxes_overlap(a: Tensor, b: Tensor, tol: float = 0.0) -> Tensor:
    """Exact separating-axis overlap test, bool ``(...)``.

    Boxes overlap iff they penetrate by more than ``tol`` on every face-normal axis, i.e.
    the SAT minimum overlap is ``> tol``. With ``tol = 0`` touching boxes count as *not*
    overlapping; ``tol > 0`` ignores shallow contacts, ``tol < 0`` also flags boxes whose
    projections are within ``-tol`` of each other on every axis (a conservative
    proximity test, not a Euclidean-distance one).
    """
    overlap, _, _ = _sat(a, b)
    return overlap.amin(-1) > tol


# --------------------------------------------------------------------------- point-box


def point_box_distance(points: Tensor, boxes: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Signed point-box distance with closest boundary point and unit normal.

    Returns ``dist (...)`` (negative inside), ``closest (..., 2)`` on the box boundary and
    ``normal (..., 2)`` pointing from the box towards the point (inside: towards the
    nearest face). Invariant: ``points == closest + dist * normal``. Ties (box centre,
    equidistant faces, points exactly on an edge or corner) pick a face deterministically
    (the x face before the y face, the positive side before the negative), so all outputs
    and their gradients are finite everywhere.
    """
    qx, qy = _to_local(points[..., 0], points[..., 1], boxes)
    hx, hy = boxes[..., 3], boxes[..., 4]
    qx, qy, hx, hy = torch.broadcast_tensors(qx, qy, hx, hy)

    # exterior: closest point is the clamp, distance the norm of the residual
    kx, ky = _clamp_sym(qx, hx), _clamp_sym(qy, hy)
    rx, ry = qx - kx, qy - ky
    outside = (rx != 0) | (ry != 0)
    rxs = torch.where(outside, rx, torch.ones_like(rx))  # safe values: no 0/0, no NaN grad
    rys = torch.where(outside, ry, torch.zeros_like(ry))
    out_d = torch.hypot(rxs, rys)

    # interior (or exactly on the boundary): nearest face
    ex, ey = qx.abs() - hx, qy.abs() - hy
    use_x = ex >= ey
    sx, sy = _sign(qx), _sign(qy)
    zero = torch.zeros_like(qx)
    in_d = torch.maximum(ex, ey)

    dist = torch.where(outside, out_d, in_d)
    nlx = torch.where(outside, rxs / out_d, torch.where(use_x, sx, zero))
    nly = torch.where(outside, rys / out_d, torch.where(use_x, zero, sy))
    clx = torch.where(outside, kx, torch.where(use_x, sx * hx, qx))
    cly = torch.where(outside, ky, torch.where(use_x, qy, sy * hy))

    closest = _to_world(clx, cly, boxes)
    normal = _rotate(nlx, nly, boxes[..., 2])
    return dist, closest, normal


# --------------------------------------------------------------------------- box-box


def _support(boxes: Tensor, direction: Tensor) -> Tensor:
    """Vertex of ``boxes`` furthest along ``direction`` (ties -> positive local side)."""
    th = boxes[..., 2]
    c, s = torch.cos(th), torch.sin(th)
    du = c * direction[..., 0] + s * direction[..., 1]
    dv = -s * direction[..., 0] + c * direction[..., 1]
    return _to_world(_sign(du) * boxes[..., 3], _sign(dv) * boxes[..., 4], boxes)


def _project_onto_box(points: Tensor, boxes: Tensor) -> Tensor:
    """Closest point of the (solid) box to ``points``."""
    qx, qy = _to_local(points[..., 0], points[..., 1], boxes)
    return _to_world(_clamp_sym(qx, boxes[..., 3]), _clamp_sym(qy, boxes[..., 4]), boxes)


def box_box_distance(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Signed box-box distance with witness points and unit normal (from ``b`` to ``a``).

    Separated (SAT minimum overlap ``<= 0``, touching included): the exact Euclidean
    distance, as the minimum of the 8 vertex-edge distances (corners of ``a`` against
    ``b`` and corners of ``b`` against ``a``), which is exact for disjoint convex polygons;
    ``witness_a - witness_b == dist * normal``.

    Overlapping: ``dist = -depth``, the SAT minimum overlap over the 4 face normals (the
    exact penetration depth / minimum translation distance for rectangles), ``normal``
    that axis oriented from ``b`` to ``a``. The witness on the box that does not own the
    axis is its deepest vertex; the other witness is that vertex moved by ``depth`` along
    the axis onto the reference face and clamped to the reference box, so both witnesses
    lie on their boxes and ``(witness_a - witness_b) . normal == dist``.
    """
    a, b = torch.broadcast_tensors(a, b)
    # ---- separated branch: vertex-edge tests both ways
    ca = box_corners(a)  # (..., 4, 2)
    cb = box_corners(b)
    d_ab, cl_ab, n_ab = point_box_distance(ca, b[..., None, :])  # corners of a vs b
    d_ba, cl_ba, n_ba = point_box_distance(cb, a[..., None, :])  # corners of b vs a
    d_all = torch.cat((d_ab, d_ba), -1)  # (..., 8)
    wa_all = torch.cat((ca, cl_ba), -2)  # (..., 8, 2)
    wb_all = torch.cat((cl_ab, cb), -2)
    n_all = torch.cat((n_ab, -n_ba), -2)  # n_ba points a -> b; flip to b -> a
    idx = d_all.argmin(-1, keepdim=True)  # (..., 1)
    sep_d = d_all.gather(-1, idx)[..., 0]
    gidx = idx[..., None].expand(*idx.shape, 2)
    sep_wa = wa_all.gather(-2, gidx)[..., 0, :]
    sep_wb = wb_all.gather(-2, gidx)[..., 0, :]
    sep_n = n_all.gather(-2, gidx)[..., 0, :]

    # ---- overlapping branch: SAT minimum overlap axis
    overlap, axes, proj = _sat(a, b)
    k = overlap.argmin(-1, keepdim=True)
    depth = overlap.gather(-1, k)[..., 0]
    axis = axes.gather(-2, k[..., None].expand(*k.shape, 2))[..., 0, :]
    pen_n = axis * _sign(proj.gather(-1, k))  # from b towards a
    a_is_ref = k[..., 0] < 2
    shift = depth[..., None] * pen_n
    # reference a: b's deepest vertex (furthest along +n) projected onto a's face
    wb_inc = _support(b, pen_n)
    wa_ref = _project_onto_box(wb_inc - shift, a)
    # reference b: a's deepest vertex (furthest along -n) projected onto b's face
    wa_inc = _support(a, -pen_n)
    wb_ref = _project_onto_box(wa_inc + shift, b)
    ar = a_is_ref[..., None]
    pen_wa = torch.where(ar, wa_ref, wa_inc)
    pen_wb = torch.where(ar, wb_inc, wb_ref)

    pen = depth > 0
    pen2 = pen[..., None]
    dist = torch.where(pen, -depth, sep_d)
    wa = torch.where(pen2, pen_wa, sep_wa)
    wb = torch.where(pen2, pen_wb, sep_wb)
    normal = torch.where(pen2, pen_n, sep_n)
    return dist, wa, wb, normal


def _point_box_signed_distance(points: Tensor, boxes: Tensor) -> Tensor:
    """``dist`` of :func:`point_box_distance` alone, by the same operations (equal values)."""
    qx, qy = _to_local(points[..., 0], points[..., 1], boxes)
    hx, hy = boxes[..., 3], boxes[..., 4]
    qx, qy, hx, hy = torch.broadcast_tensors(qx, qy, hx, hy)
    rx, ry = qx - _clamp_sym(qx, hx), qy - _clamp_sym(qy, hy)
    outside = (rx != 0) | (ry != 0)
    rxs = torch.where(outside, rx, torch.ones_like(rx))
    rys = torch.where(outside, ry, torch.zeros_like(ry))
    in_d = torch.maximum(qx.abs() - hx, qy.abs() - hy)
    return torch.where(outside, torch.hypot(rxs, rys), in_d)


def point_box_signed_distance(points: Tensor, boxes: Tensor) -> Tensor:
    """The signed distance of :func:`point_box_distance` alone (no witness, no normal)."""
    return _point_box_signed_distance(points, boxes)


def box_box_signed_distance(a: Tensor, b: Tensor) -> Tensor:
    """The signed distance of :func:`box_box_distance` without witnesses or normal.

    Same values (same operations: the minimum of the 8 vertex-edge distances when
    separated, minus the SAT penetration depth when overlapping), at about half the cost;
    for callers that only rank or threshold distances.
    """
    a, b = torch.broadcast_tensors(a, b)
    d_ab = _point_box_signed_distance(box_corners(a), b[..., None, :])
    d_ba = _point_box_signed_distance(box_corners(b), a[..., None, :])
    sep_d = torch.cat((d_ab, d_ba), -1).amin(-1)
    overlap, _, _ = _sat(a, b)
    depth = overlap.amin(-1)
    return torch.where(depth > 0, -depth, sep_d)
