"""The compiled simulator kernels (blct.model.kernels) against the torch geometry they mirror.

The torch functions are the reference (tests/test_geometry.py checks them against
shapely); here the numba versions must give the same rays, collision rows and overlap
flags on states from random rollouts of all three scenarios, near walls included.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bilevel._numba import AVAILABLE
from blct import scenarios
from blct.config import SimParams
from blct.lower.qp import collision_rows, constraint_rows
from blct.model.geometry import any_overlap
from blct.model.kinematics import team_boxes
from blct.model.rays import box_rays, cast_rays
from blct.sim.simulator import DQCTSim
from tests.test_safety_free_poses import make_pool, sample_free_poses

pytestmark = pytest.mark.skipif(not AVAILABLE, reason="numba not importable")


def _states(scenario: str, dtype: torch.dtype, steps: int = 25, n: int = 96):
    """States of a random rollout (the simulator saturates the commands), walls, masks."""
    pool = scenarios.stack(scenarios.training_pool(scenario, 8))
    sim = DQCTSim(pool, n, SimParams(), seed=3, dtype=dtype)
    sim.reset(seed=3)
    g = torch.Generator().manual_seed(5)
    out = []
    for _ in range(steps):
        walls, mask = sim.walls()
        out.append((sim.state.clone(), walls.clone(), mask.clone()))
        sim.step(torch.randn(n, 5, generator=g).to(dtype) * 2 * sim.action_scale)
    return sim, out


def _row_key(G: torch.Tensor, h: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """Rows as records (distance, rhs, coefficients)."""
    return torch.cat([d[..., None], h[..., None], G], -1)


def _matched_error(a: torch.Tensor, r: torch.Tensor, N: int, K: int) -> torch.Tensor:
    """Relative row error per environment, rows matched as sets: the team's ``9·K`` rows
    come in ascending distance, and exactly tied witnesses (a team centred in a
    corridor) may come in either order, or, tied with the last one kept, be a different
    pair. Distances must agree row by row."""
    a, r = a.reshape(N, 9 * K, 7), r.reshape(N, 9 * K, 7)
    E = ((a[:, :, None, :] - r[:, None, :, :]).abs()
         / (1.0 + r[:, None, :, :].abs())).amax(-1)  # (N, R, R)
    last = r[:, -1:, 0]

    def at_boundary(x):  # tied with the last row kept: may be another pair
        return (x[..., 0] - last).abs() <= 1e-9 * (1.0 + last.abs())

    ea = torch.where(at_boundary(a), 0.0, E.amin(-1))
    er = torch.where(at_boundary(r), 0.0, E.amin(-2))
    dist = ((a[..., 0] - r[..., 0]).abs() / (1.0 + r[..., 0].abs())).amax(-1)
    return torch.maximum(torch.maximum(ea.amax(-1), er.amax(-1)), dist)


def _free_pose_states(scenario: str, dtype: torch.dtype, n: int = 400):
    """Sampled free poses, many edge-on beside wall faces or at wall corners (see
    tests/test_safety_free_poses.py), as (state, walls, mask) batches."""
    pool = make_pool(scenario, 6, 3)
    st, ix, _ = sample_free_poses(pool, n, np.random.default_rng(2))
    ix = torch.as_tensor(ix)
    return [(torch.as_tensor(st).to(dtype), pool.walls[ix].to(dtype), pool.wall_mask[ix])]


@pytest.mark.parametrize("scenario", ["left", "forward", "right"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_collision_rows_match_the_torch_builder(scenario, dtype):
    sim, states = _states(scenario, dtype)
    if dtype == torch.float64:  # (float32 bodies move by 1e-7 m: normals at 1 mm turn)
        states += _free_pose_states(scenario, dtype)
    tol = 1e-9 if dtype == torch.float64 else 5e-6
    near = 0
    for state, walls, mask in states:
        # The kernel computes in float64 whatever the input; the reference does too, so
        # float32 near-ties (which wall is second nearest) are decided the same way.
        ref = collision_rows(state.double(), walls.double(), mask, sim.params, kernel="torch")
        got = collision_rows(state, walls, mask, sim.params, kernel="numba")
        for a, r in zip(got, ref):
            assert a.shape == r.shape and a.dtype == dtype
        ref = tuple(x.to(dtype) for x in ref)
        near += int((ref[2] < 0.3).sum())
        K = sim.params.lower.walls_per_body
        err = _matched_error(_row_key(*got), _row_key(*ref), state.shape[0], K)
        assert float(err.max()) <= tol, float(err.max())
    assert near > (500 if dtype == torch.float64 else 50)  # the states come close to walls


@pytest.mark.parametrize("scenario", ["left", "right"])
def test_full_context_matches_the_torch_builder(scenario):
    """Velocity rows (exactly the same layout) and barrier rows, written in one array."""
    sim, states = _states(scenario, torch.float64, steps=12)
    K = sim.params.lower.walls_per_body
    for state, walls, mask in states:
        ref = constraint_rows(state, walls, mask, sim.params, kernel="torch")
        got = constraint_rows(state, walls, mask, sim.params, kernel="numba")
        assert got["G"].shape == ref["G"].shape and got["h"].shape == ref["h"].shape
        torch.testing.assert_close(got["G"][:, :14], ref["G"][:, :14], atol=1e-12, rtol=0)
        torch.testing.assert_close(got["h"][:, :14], ref["h"][:, :14], atol=0, rtol=0)
        # barrier rows: compare as in the collision-row test (tied witnesses may swap)
        d = collision_rows(state, walls, mask, sim.params, kernel="torch")[2]
        a = _row_key(got["G"][:, 14:], got["h"][:, 14:], d)
        r = _row_key(ref["G"][:, 14:], ref["h"][:, 14:], d)
        assert float(_matched_error(a, r, state.shape[0], K).max()) <= 1e-9


@pytest.mark.parametrize("scenario", ["left", "forward"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_rays_match_the_torch_caster(scenario, dtype):
    sim, states = _states(scenario, dtype, steps=10)
    tol = 1e-10 if dtype == torch.float64 else 1e-6
    hits = 0
    for state, walls, mask in states:
        bodies = team_boxes(state, sim.params.team)
        body = sim.ray_dirs[:, 0].long()
        origin = bodies[:, body, :2]
        angle = bodies[:, body, 2] + sim.ray_dirs[:, 1]
        dirs = torch.stack([torch.cos(angle), torch.sin(angle)], -1)
        r = sim.params.ray_range
        ref = cast_rays(origin.double(), dirs.double(), walls.double(), mask, r,
                        kernel="torch").to(dtype)
        got = cast_rays(origin, dirs, walls, mask, r, kernel="numba")
        assert got.dtype == ref.dtype
        assert float((got - ref).abs().max()) <= tol * r
        hits += int((ref < r).sum())
    assert hits > 1000


def test_box_fixed_rays_match_torch():
    sim, states = _states("right", torch.float64, steps=8)
    for state, walls, mask in states:
        bodies = team_boxes(state, sim.params.team)
        args = (bodies, sim.ray_dirs[:, 0], sim.ray_dirs[:, 1], walls, mask,
                sim.params.ray_range)
        ref, got = box_rays(*args, kernel="torch"), box_rays(*args, kernel="numba")
        assert float((got - ref).abs().max()) <= 1e-10


def test_rays_edge_cases_axis_parallel_inside_and_masked():
    walls = torch.tensor([[[0.0, 0.0, 0.0, 1.0, 1.0], [5.0, 0.0, 0.0, 1.0, 1.0]]],
                         dtype=torch.float64)
    mask = torch.tensor([[True, False]])
    origins = torch.tensor([[[-3.0, 0.0], [0.0, 0.0], [-3.0, 1.0], [-3.0, 1.5], [3.0, 0.0]]],
                           dtype=torch.float64)
    dirs = torch.tensor([[[1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 0.0]]],
                        dtype=torch.float64)
    ref = cast_rays(origins, dirs, walls, mask, 10.0, kernel="torch")
    got = cast_rays(origins, dirs, walls, mask, 10.0, kernel="numba")
    assert torch.equal(got, ref)
    # Hit at 2, inside → 0, grazing the edge → 2, parallel above → miss, masked → miss.
    assert got.tolist() == [[2.0, 0.0, 2.0, 10.0, 10.0]]


def test_overlap_kernel_matches_sat():
    """Random poses of the team around random walls, many of them overlapping."""
    g = torch.Generator().manual_seed(8)
    B, W = 4000, 3
    bodies = torch.cat([torch.rand(B, 3, 2, generator=g) * 4 - 2,
                        torch.rand(B, 3, 1, generator=g) * 6.3,
                        torch.rand(B, 3, 2, generator=g) * 0.5 + 0.05], -1).double()
    walls = torch.cat([torch.rand(B, W, 2, generator=g) * 4 - 2,
                       torch.rand(B, W, 1, generator=g) * 6.3,
                       torch.rand(B, W, 2, generator=g) * 1.0 + 0.05], -1).double()
    mask = torch.rand(B, W, generator=g) < 0.7
    ref = any_overlap(bodies, walls, mask, kernel="torch")
    got = any_overlap(bodies, walls, mask, kernel="numba")
    assert torch.equal(got, ref)
    assert 0.2 < float(ref.double().mean()) < 0.9


def test_kernel_switch_is_validated():
    state = torch.zeros(2, 5, dtype=torch.float64, requires_grad=True)
    walls = torch.zeros(2, 1, 5, dtype=torch.float64)
    mask = torch.ones(2, 1, dtype=torch.bool)
    with pytest.raises(ValueError, match='kernel="numba" needs numba'):
        collision_rows(state, walls, mask, SimParams(), kernel="numba")
    for bad in (True, None, "compiled"):  # the old compiled= values are named, not guessed
        with pytest.raises(ValueError, match="kernel must be auto|torch|numba"):
            collision_rows(state.detach(), walls, mask, SimParams(), kernel=bad)
    # Gradients flow through the torch path that auto-selection picks instead.
    walls = torch.tensor([[[0.0, 1.0, 0.0, 2.0, 0.1]]] * 2, dtype=torch.float64)
    G, h, d = collision_rows(state, walls, mask, SimParams())
    assert d.requires_grad
