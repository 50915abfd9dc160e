"""Tests for blct.model.geometry against shapely (an independent oracle), in float64."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from blct.model.geometry import (
    box_box_distance,
    box_box_signed_distance,
    box_corners,
    boxes_overlap,
    point_box_distance,
)
from blct.model.rays import cast_rays, ray_box_intersection

shapely = pytest.importorskip("shapely")

N = 12_000
TOL = 1e-9


# --------------------------------------------------------------------------- helpers


def random_boxes(rng: np.random.Generator, n: int, spread: float) -> np.ndarray:
    """Random boxes; about a quarter are payload-like thin boxes (0.57 x 0.05 half)."""
    centre = rng.uniform(-spread, spread, size=(n, 2))
    heading = rng.uniform(-np.pi, np.pi, size=n)
    half = rng.uniform(0.02, 1.0, size=(n, 2))
    thin = rng.random(n) < 0.25
    half[thin] = [0.57, 0.05]
    return np.column_stack([centre, heading, half])


def np_corners(boxes: np.ndarray) -> np.ndarray:
    """Independent numpy corner computation (does not reuse box_corners)."""
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    u = np.stack([c, s], -1) * boxes[:, 3:4]
    v = np.stack([-s, c], -1) * boxes[:, 4:5]
    ctr = boxes[:, :2]
    return np.stack([ctr + u + v, ctr - u + v, ctr - u - v, ctr + u - v], axis=1)


def polygons(boxes: np.ndarray) -> np.ndarray:
    return shapely.polygons(np_corners(boxes))


def t64(x: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(x, dtype=torch.float64)


def minkowski_signed_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Signed distance from the Minkowski difference A - B (convex hull of the 16 vertex
    differences): distance of the origin to its boundary, negative when the origin is
    inside (then it is the penetration depth)."""
    diffs = (np_corners(a)[:, :, None, :] - np_corners(b)[:, None, :, :]).reshape(-1, 16, 2)
    hull = shapely.convex_hull(shapely.multipoints(diffs))
    origin = shapely.points(np.zeros((len(a), 2)))
    d = shapely.distance(origin, shapely.boundary(hull))
    return np.where(shapely.contains(hull, origin), -d, d)


@pytest.fixture(scope="module")
def pairs():
    rng = np.random.default_rng(0)
    a = random_boxes(rng, N, 1.1)
    b = random_boxes(rng, N, 1.1)
    pa, pb = polygons(a), polygons(b)
    inter_area = shapely.area(shapely.intersection(pa, pb))
    return {
        "a": a,
        "b": b,
        "pa": pa,
        "pb": pb,
        "overlap": shapely.intersects(pa, pb) & (inter_area > 1e-12),
        "dist": shapely.distance(pa, pb),
        "sd": minkowski_signed_distance(a, b),
    }


# --------------------------------------------------------------------------- corners


def test_corners_ccw_and_match_shapely():
    rng = np.random.default_rng(1)
    boxes = random_boxes(rng, 500, 2.0)
    cor = box_corners(t64(boxes)).numpy()
    assert cor.shape == (500, 4, 2)
    np.testing.assert_allclose(cor, np_corners(boxes), atol=1e-12)
    x, y = cor[..., 0], cor[..., 1]
    signed_area = 0.5 * (x * np.roll(y, -1, -1) - np.roll(x, -1, -1) * y).sum(-1)
    np.testing.assert_allclose(signed_area, 4 * boxes[:, 3] * boxes[:, 4], rtol=1e-12)


# --------------------------------------------------------------------------- box-box


def test_overlap_matches_shapely(pairs):
    frac = pairs["overlap"].mean()
    assert 0.3 < frac < 0.7, frac
    ours = boxes_overlap(t64(pairs["a"]), t64(pairs["b"])).numpy()
    keep = np.abs(pairs["sd"]) > TOL  # skip (near-)touching pairs
    assert keep.mean() > 0.99
    np.testing.assert_array_equal(ours[keep], pairs["overlap"][keep])
    np.testing.assert_array_equal(ours[keep], pairs["sd"][keep] < 0)


def test_overlap_touching_and_tolerance():
    a = t64(np.array([0.0, 0.0, 0.0, 1.0, 0.5]))
    b = t64(np.array([2.0, 0.25, 0.0, 1.0, 0.5]))  # shares the edge x = 1
    assert not boxes_overlap(a, b)
    b2 = b.clone()
    b2[0] = 1.99
    assert boxes_overlap(a, b2)
    assert not boxes_overlap(a, b2, tol=0.02)
    assert boxes_overlap(a, b, tol=-1e-6)


def test_box_box_distance_vs_shapely(pairs):
    a, b = t64(pairs["a"]), t64(pairs["b"])
    dist, wa, wb, n = box_box_distance(a, b)
    for x in (dist, wa, wb, n):
        assert torch.isfinite(x).all()
    dist, wa, wb, n = dist.numpy(), wa.numpy(), wb.numpy(), n.numpy()
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-12)
    sd = pairs["sd"]
    sep = sd > TOL
    ovl = sd < -TOL

    # separated: exact Euclidean distance and consistent witnesses
    np.testing.assert_allclose(dist[sep], pairs["dist"][sep], atol=TOL, rtol=0)
    np.testing.assert_allclose(dist[sep], sd[sep], atol=TOL, rtol=0)
    np.testing.assert_allclose(
        np.linalg.norm(wa - wb, axis=-1)[sep], dist[sep], atol=TOL, rtol=0
    )
    np.testing.assert_allclose(
        (wa - wb)[sep], dist[sep, None] * n[sep], atol=TOL, rtol=0
    )

    # overlapping: negative penetration depth equal to the Minkowski-difference depth
    assert (dist[ovl] < 0).all()
    np.testing.assert_allclose(dist[ovl], sd[ovl], atol=TOL, rtol=0)
    np.testing.assert_allclose(
        ((wa - wb) * n).sum(-1)[ovl], dist[ovl], atol=TOL, rtol=0
    )
    # translating a by (depth + eps) along the normal leaves it exactly eps away from b
    eps = 1e-6
    moved = pairs["a"][ovl].copy()
    moved[:, :2] += (-dist[ovl, None] + eps) * n[ovl]
    gap = shapely.distance(polygons(moved), pairs["pb"][ovl])
    np.testing.assert_allclose(gap, eps, atol=TOL, rtol=0)

    # witnesses lie on the boundary of their boxes (both branches)
    da, _, _ = point_box_distance(t64(wa), a)
    db, _, _ = point_box_distance(t64(wb), b)
    assert da.abs().max() < TOL
    assert db.abs().max() < TOL


def test_box_box_degenerate_no_nan():
    base = [0.0, 0.0, 0.0, 1.0, 0.5]
    others = [
        [0.0, 0.0, 0.0, 1.0, 0.5],  # identical
        [0.0, 0.0, np.pi / 2, 1.0, 0.5],  # concentric, rotated
        [2.0, 0.0, 0.0, 1.0, 0.5],  # touching face to face
        [2.0, 1.0, 0.0, 1.0, 0.5],  # touching corner to corner
        [1.0 + np.sqrt(0.5), 0.5, np.pi / 4, 0.5, 0.5],  # diamond corner on corner
        [3.0, 0.0, 0.0, 1.0, 0.5],  # parallel, separated
    ]
    a = t64(np.array([base] * len(others))).requires_grad_(True)
    b = t64(np.array(others)).requires_grad_(True)
    dist, wa, wb, n = box_box_distance(a, b)
    for x in (dist, wa, wb, n):
        assert torch.isfinite(x).all()
    (dist.sum() + wa.sum() + wb.sum() + n.sum()).backward()
    assert torch.isfinite(a.grad).all() and torch.isfinite(b.grad).all()
    np.testing.assert_allclose(dist[2:5].detach().numpy(), 0.0, atol=1e-12)
    assert dist[5].item() == pytest.approx(1.0)
    assert dist[0].item() == pytest.approx(-1.0)  # depth of identical boxes: min extent
    np.testing.assert_allclose(n[5].detach().numpy(), [-1.0, 0.0], atol=1e-12)


def test_box_box_signed_distance_equals_box_box_distance(pairs):
    """The distance-only fast path gives bit-identical values, float64 and float32,
    degenerate configurations and broadcasting included."""
    for dtype in (torch.float64, torch.float32):
        a = torch.as_tensor(pairs["a"], dtype=dtype)
        b = torch.as_tensor(pairs["b"], dtype=dtype).clone()  # the fixture is shared
        b[:50] = a[:50]  # identical boxes
        assert torch.equal(box_box_signed_distance(a, b), box_box_distance(a, b)[0])
        a2, b2 = a[:40, None], b[None, :30]
        assert torch.equal(box_box_signed_distance(a2, b2), box_box_distance(a2, b2)[0])
    base = t64(np.array([[0.0, 0.0, 0.0, 1.0, 0.5]] * 3))
    touching = t64(np.array([[2.0, 0.0, 0.0, 1.0, 0.5], [2.0, 1.0, 0.0, 1.0, 0.5],
                             [0.0, 0.0, np.pi / 2, 1.0, 0.5]]))
    assert torch.equal(box_box_signed_distance(base, touching),
                       box_box_distance(base, touching)[0])


# --------------------------------------------------------------------------- point-box


def _special_points(boxes: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Corners, edge midpoints, random edge points and centres of the given boxes."""
    cor = np_corners(boxes)
    mids = 0.5 * (cor + np.roll(cor, -1, axis=1))
    w = rng.random((len(boxes), 4, 1))
    edge = cor + w * (np.roll(cor, -1, axis=1) - cor)
    return np.concatenate([cor, mids, edge, boxes[:, None, :2]], axis=1)  # (n, 13, 2)


def test_point_box_distance_vs_shapely():
    rng = np.random.default_rng(2)
    n_rand = 12_000
    boxes = random_boxes(rng, n_rand, 0.5)
    points = rng.uniform(-2.0, 2.0, size=(n_rand, 2))
    n_sp = 1_000
    sp = _special_points(boxes[:n_sp], rng)
    boxes = np.concatenate([boxes, np.repeat(boxes[:n_sp], sp.shape[1], axis=0)])
    points = np.concatenate([points, sp.reshape(-1, 2)])

    dist, cl, nrm = point_box_distance(t64(points), t64(boxes))
    for x in (dist, cl, nrm):
        assert torch.isfinite(x).all()
    dist, cl, nrm = dist.numpy(), cl.numpy(), nrm.numpy()

    poly = polygons(boxes)
    pts = shapely.points(points)
    ext = shapely.distance(pts, poly)
    bnd = shapely.distance(pts, shapely.boundary(poly))
    inside = shapely.contains(poly, pts)
    expected = np.where(inside, -bnd, ext)
    np.testing.assert_allclose(dist, expected, atol=TOL, rtol=0)
    assert (dist[inside & (bnd > TOL)] < 0).all()
    assert (dist[~inside & (ext > TOL)] > 0).all()

    # special points: corners/edges give 0, centres give -min(half extents)
    sp_d = dist[n_rand:].reshape(n_sp, -1)
    np.testing.assert_allclose(sp_d[:, :12], 0.0, atol=1e-12)
    np.testing.assert_allclose(sp_d[:, 12], -boxes[:n_sp, 3:5].min(-1), atol=1e-12)

    # closest point on the boundary, unit normal, point = closest + dist * normal
    on_bnd = shapely.distance(shapely.points(cl), shapely.boundary(poly))
    assert on_bnd.max() < TOL
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(cl + dist[:, None] * nrm, points, atol=TOL, rtol=0)


def test_point_box_gradients_finite_at_degenerate_points():
    box = t64(np.array([0.3, -0.2, 0.7, 0.5, 0.5]))
    pts = torch.cat([box_corners(box), box[None, :2], box_corners(box).mean(0, keepdim=True)])
    pts = pts.detach().requires_grad_(True)
    boxes = box.expand(len(pts), 5).clone().requires_grad_(True)
    dist, cl, nrm = point_box_distance(pts, boxes)
    (dist.sum() + cl.sum() + nrm.sum()).backward()
    assert torch.isfinite(pts.grad).all() and torch.isfinite(boxes.grad).all()
    # exact local corners (no rounding): outward-facing normals, distance 0
    sq = t64(np.array([0.0, 0.0, 0.0, 1.0, 1.0]))
    d, _, nn = point_box_distance(t64(np.array([[1.0, 1.0], [-1.0, 0.0], [0.0, 0.0]])), sq)
    np.testing.assert_allclose(d.numpy(), [0.0, 0.0, -1.0])
    np.testing.assert_allclose(np.linalg.norm(nn.numpy(), axis=-1), 1.0)


# --------------------------------------------------------------------------- rays


def shapely_first_hit(origins, dirs, polys, max_range):
    lines = shapely.linestrings(np.stack([origins, origins + max_range * dirs], axis=1))
    hit = shapely.intersection(lines, polys)
    t = shapely.distance(shapely.points(origins), hit)  # NaN for empty intersections
    return np.where(np.isnan(t), max_range, t)


def test_rays_vs_shapely():
    rng = np.random.default_rng(3)
    n = N
    boxes = random_boxes(rng, n, 0.5)
    origins = rng.uniform(-2.5, 2.5, size=(n, 2))
    inner = rng.random(n) < 0.1  # some origins strictly inside their box
    local = rng.uniform(-0.9, 0.9, size=(n, 2)) * boxes[:, 3:5]
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    inside_pts = boxes[:, :2] + np.stack(
        [c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1]], -1
    )
    origins[inner] = inside_pts[inner]
    ang = rng.uniform(-np.pi, np.pi, size=n)
    aimed = rng.random(n) < 0.4  # aim some rays roughly at the box centre
    to_c = boxes[:, :2] - origins
    ang_c = np.arctan2(to_c[:, 1], to_c[:, 0]) + rng.normal(0.0, 0.3, size=n)
    ang = np.where(aimed, ang_c, ang)
    dirs = np.stack([np.cos(ang), np.sin(ang)], -1)
    max_range = 2.0

    t = ray_box_intersection(t64(origins), t64(dirs), t64(boxes), max_range).numpy()
    assert np.isfinite(t).all()
    expected = shapely_first_hit(origins, dirs, polygons(boxes), max_range)
    np.testing.assert_allclose(t, expected, atol=TOL, rtol=0)
    assert (t[inner] == 0).all()
    misses = expected == max_range
    assert 0.2 < misses.mean() < 0.8
    assert ((expected > 0) & ~misses).sum() > n // 5


def test_rays_parallel_to_slabs():
    box = t64(np.array([0.0, 0.0, 0.0, 1.0, 0.5]))
    o = t64(np.array([[-3.0, 0.0], [-3.0, 0.7], [0.0, -2.0], [3.0, 0.5], [0.0, 0.0]]))
    d = t64(np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, 0.0]]))
    t = ray_box_intersection(o, d, box, 10.0)
    np.testing.assert_allclose(t.numpy(), [2.0, 10.0, 1.5, 2.0, 0.0])
    t = ray_box_intersection(o, d, box, 1.0)
    np.testing.assert_allclose(t.numpy(), [1.0, 1.0, 1.0, 1.0, 0.0])


def test_cast_rays_masking_vs_shapely():
    rng = np.random.default_rng(4)
    bsz, r, w, max_range = 4, 64, 6, 3.0
    boxes = random_boxes(rng, bsz * w, 1.5).reshape(bsz, w, 5)
    mask = rng.random((bsz, w)) < 0.6
    mask[0] = False  # an empty map: everything reads max_range
    origins = rng.uniform(-2.0, 2.0, size=(bsz, r, 2))
    ang = rng.uniform(-np.pi, np.pi, size=(bsz, r))
    dirs = np.stack([np.cos(ang), np.sin(ang)], -1)

    ranges = cast_rays(t64(origins), t64(dirs), t64(boxes), torch.as_tensor(mask), max_range)
    assert ranges.shape == (bsz, r)
    ranges = ranges.numpy()
    for i in range(bsz):
        if mask[i].any():
            union = shapely.union_all(polygons(boxes[i][mask[i]]))
            expected = shapely_first_hit(origins[i], dirs[i], union, max_range)
        else:
            expected = np.full(r, max_range)
        np.testing.assert_allclose(ranges[i], expected, atol=TOL, rtol=0)
    assert (ranges[0] == max_range).all()
    assert (ranges[1:] < max_range).any()

    empty = cast_rays(
        t64(origins), t64(dirs), torch.zeros(bsz, 0, 5, dtype=torch.float64),
        torch.zeros(bsz, 0, dtype=torch.bool), max_range,
    )
    assert empty.shape == (bsz, r) and (empty == max_range).all()


# --------------------------------------------------------------------------- dtype / shape


def test_float32(pairs):
    a64, b64 = t64(pairs["a"][:2000]), t64(pairs["b"][:2000])
    a32, b32 = a64.float(), b64.float()
    d32, wa32, wb32, n32 = box_box_distance(a32, b32)
    d64, _, _, _ = box_box_distance(a64, b64)
    assert d32.dtype == wa32.dtype == n32.dtype == torch.float32
    assert all(torch.isfinite(x).all() for x in (d32, wa32, wb32, n32))
    np.testing.assert_allclose(d32.double().numpy(), d64.numpy(), atol=1e-5)
    ov32 = boxes_overlap(a32, b32).numpy()
    keep = np.abs(pairs["sd"][:2000]) > 1e-4
    np.testing.assert_array_equal(ov32[keep], pairs["overlap"][:2000][keep])

    pts = a32[:, :2] + 0.3
    dp, cp, npn = point_box_distance(pts, b32)
    assert dp.dtype == torch.float32 and torch.isfinite(npn).all()
    dirs = torch.nn.functional.normalize(torch.randn(2000, 2), dim=-1)
    t = ray_box_intersection(pts, dirs, b32, 5.0)
    t64_ = ray_box_intersection(pts.double(), dirs.double(), b64, 5.0)
    assert t.dtype == torch.float32
    close = (t.double() - t64_).abs() < 1e-4
    assert close.float().mean() > 0.999  # grazing rays may flip between hit and miss
    ranges = cast_rays(pts[None], dirs[None], b32[None, :50], torch.ones(1, 50, dtype=bool), 5.0)
    assert ranges.dtype == torch.float32 and ranges.shape == (1, 2000)


def test_broadcasting():
    rng = np.random.default_rng(5)
    box = t64(random_boxes(rng, 1, 0.5)[0])  # (5,)
    pts = t64(rng.uniform(-2, 2, size=(100, 2)))
    d, cl, nrm = point_box_distance(pts, box)
    assert d.shape == (100,) and cl.shape == (100, 2) and nrm.shape == (100, 2)
    d_ref, _, _ = point_box_distance(pts, box.expand(100, 5))
    torch.testing.assert_close(d, d_ref)

    boxes = t64(random_boxes(rng, 3, 0.5))
    d, cl, _ = point_box_distance(pts[None, :4], boxes[:, None])  # (3, 4)
    assert d.shape == (3, 4) and cl.shape == (3, 4, 2)

    a = t64(random_boxes(rng, 3, 1.0))
    b = t64(random_boxes(rng, 4, 1.0))
    dist, wa, wb, n = box_box_distance(a[:, None], b[None, :])
    assert dist.shape == (3, 4) and wa.shape == wb.shape == n.shape == (3, 4, 2)
    assert boxes_overlap(a[:, None], b[None, :]).shape == (3, 4)
    for i in range(3):
        for j in range(4):
            dij, waij, _, _ = box_box_distance(a[i], b[j])
            torch.testing.assert_close(dist[i, j], dij)
            torch.testing.assert_close(wa[i, j], waij)

    dirs = torch.nn.functional.normalize(t64(rng.normal(size=(100, 2))), dim=-1)
    t = ray_box_intersection(pts, dirs, boxes[:, None], 4.0)
    assert t.shape == (3, 100)
    ranges = cast_rays(pts, dirs, boxes, torch.ones(3, dtype=torch.bool), 4.0)
    assert ranges.shape == (100,)
    torch.testing.assert_close(ranges, t.amin(0))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu(pairs):
    a, b = t64(pairs["a"][:1000]), t64(pairs["b"][:1000])
    d_cpu = box_box_distance(a, b)[0]
    d_gpu = box_box_distance(a.cuda(), b.cuda())[0]
    torch.testing.assert_close(d_gpu.cpu(), d_cpu)
