"""Compiled batch kernels on several threads give bit-identical results to one thread.

The QP solve and adjoint (bilevel.qp.active_set) and the simulator's fused step
(blct.sim.step_kernels) split a batch into contiguous chunks when torch is allowed more than
one thread (bilevel._numba.launch); each instance runs the same code either way.
"""

from __future__ import annotations

import multiprocessing
import sys
from collections.abc import Iterator
from contextlib import contextmanager

import pytest
import torch

from bilevel import QP, QPLayer
from bilevel import _numba as qp_kernels
from blct import scenarios
from blct.config import SimParams
from blct.sim.simulator import DQCTSim

numba = pytest.importorskip("numba")
pytestmark = pytest.mark.skipif(
    not qp_kernels.AVAILABLE or numba.config.NUMBA_NUM_THREADS < 2,
    reason="needs numba with at least two threads")


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def test_thread_policy_follows_torch_and_batch_size() -> None:
    with torch_threads(1):
        assert qp_kernels.kernel_threads(10_000) == 1
    with torch_threads(2):
        assert qp_kernels.kernel_threads(qp_kernels.MIN_PER_THREAD) == 1  # too small to split
        assert qp_kernels.kernel_threads(2 * qp_kernels.MIN_PER_THREAD) == 2


def _random_qps(B: int, n: int = 5, m: int = 24, seed: int = 0) -> QP:
    g = torch.Generator().manual_seed(seed)
    M = torch.randn(B, n, n, generator=g, dtype=torch.float64)
    Q = M @ M.transpose(-1, -2) + 0.5 * torch.eye(n, dtype=torch.float64)
    q = torch.randn(B, n, generator=g, dtype=torch.float64) * 3
    G = torch.randn(B, m, n, generator=g, dtype=torch.float64)
    h = torch.rand(B, m, generator=g, dtype=torch.float64)
    return QP(Q, q, G, h)


def test_qp_solve_and_adjoint_identical_on_two_threads() -> None:
    qp = _random_qps(512)  # split over two threads (kernel_threads: n ≥ 2 · MIN_PER_THREAD)
    results = []
    for threads in (1, 2):
        with torch_threads(threads):
            q = qp.q.clone().requires_grad_(True)
            G = qp.G.clone().requires_grad_(True)
            z, info = QPLayer("native", "implicit")(QP(qp.Q, q, G, qp.h))
            (z * torch.linspace(-1, 1, 5, dtype=torch.float64)).sum().backward()
            results.append((z.detach(), info.duals, info.status, q.grad, G.grad))
    for a, b in zip(*results):
        assert torch.equal(a, b)
    assert (results[0][2] == 0).float().mean() > 0.5  # mostly solved, not all handed off


def test_sim_step_identical_on_two_threads() -> None:
    pool = scenarios.stack(scenarios.training_pool("forward", 6))
    runs = []
    for threads in (1, 2):
        with torch_threads(threads):
            sim = DQCTSim(pool, 256, SimParams(), seed=5)
            obs, ctx = sim.reset(seed=5)
            gen = torch.Generator().manual_seed(1)
            out = [obs, ctx["G"]]
            for _ in range(12):
                a = torch.randn(256, 5, generator=gen) * 2 * sim.action_scale
                obs, reward, term, trunc, ctx, _ = sim.step(a)
                out += [obs, reward, term, ctx["G"], ctx["h"]]
            runs.append(out)
    for a, b in zip(*runs):
        assert torch.equal(a, b)


def _child_threads(_: int) -> int:
    torch.set_num_threads(2)
    return qp_kernels.kernel_threads(10_000)


@pytest.mark.skipif(sys.platform != "linux", reason="fork start method")
def test_forked_children_after_parallel_kernels_stay_single_threaded() -> None:
    """GNU OpenMP (numba's default "omp" layer here) cannot start a parallel region in a
    forked child of a process that used it: the kernels fall back to one thread there.
    (torch's own OpenMP has the same limit: use the "spawn" start method for workers.)"""
    with torch_threads(2):
        QPLayer("native", "detached")(_random_qps(600, seed=3))  # the parent's pool is up
        assert qp_kernels.kernel_threads(10_000) == 2
    with multiprocessing.get_context("fork").Pool(2) as pool:
        assert pool.map_async(_child_threads, [0, 1]).get(timeout=60) == [1, 1]
