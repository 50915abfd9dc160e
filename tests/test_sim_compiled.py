"""The compiled simulator step (blct.sim.step_kernels) against the batched torch step.

``DQCTSim(kernel="torch")`` is the reference (tests/test_sim.py checks its physics and
geometry); the compiled path must give the same observations, rewards, termination flags,
final observations and lower-level context, step after step, in every scenario, with
episodes ending by success, collision and time limit, and with the locomotion models on
(the plain tracking model and the go1 / go1_rough presets).
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

from bilevel._numba import AVAILABLE
from blct import scenarios
from blct.config import SimParams
from blct.lower.qp import constraint_rows
from blct.model.locomotion import preset
from blct.sim.base import LOCOMOTION_FIELDS
from blct.sim.simulator import DQCTSim

pytestmark = pytest.mark.skipif(not AVAILABLE, reason="numba not importable")


def _pair(scenario: str, dtype: torch.dtype, params: SimParams, n: int = 64):
    pool = scenarios.stack(scenarios.training_pool(scenario, 6))
    sims = [DQCTSim(pool, n, params, seed=11, dtype=dtype, kernel=k) for k in ("torch", "numba")]
    outs = [sim.reset(seed=11) for sim in sims]
    return sims, outs


def _actions(n: int, scale: torch.Tensor, gen: torch.Generator, step: int) -> torch.Tensor:
    """Random commands, every fourth step far outside the limits (saturation binds)."""
    a = torch.randn(n, 5, generator=gen) * scale
    return a * 4.0 if step % 4 == 0 else a


def _close(a: torch.Tensor, b: torch.Tensor, tol: float, what: str) -> None:
    err = float((a.double() - b.double()).abs().max()) if a.numel() else 0.0
    assert err <= tol, f"{what}: max difference {err:.3g} > {tol:g}"


@pytest.mark.parametrize("scenario", ["left", "right", "forward"])
@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-9), (torch.float32, 2e-4)])
def test_compiled_step_matches_torch(scenario: str, dtype: torch.dtype, tol: float) -> None:
    # A short time limit so that episodes also end by truncation within the test.
    params = dataclasses.replace(SimParams(), time_limit=2.5)
    (ref, fast), ((obs_r, ctx_r), (obs_f, ctx_f)) = _pair(scenario, dtype, params)
    _close(obs_f, obs_r, tol, "reset observation")
    gen = torch.Generator().manual_seed(4)
    ends = torch.zeros(3, dtype=torch.long)
    for t in range(40):
        action = _actions(ref.num_envs, ref.action_scale, gen, t).to(dtype)
        o_r, r_r, te_r, tr_r, c_r, i_r = ref.step(action)
        o_f, r_f, te_f, tr_f, c_f, i_f = fast.step(action)
        assert torch.equal(te_f, te_r) and torch.equal(tr_f, tr_r), f"flags differ at {t}"
        _close(o_f, o_r, tol, f"observation, step {t}")
        _close(r_f, r_r, 10 * tol, f"reward, step {t}")
        _close(fast.state, ref.state, tol, f"state, step {t}")
        assert o_f.dtype == o_r.dtype == dtype and c_f["G"].dtype == dtype
        assert ("final_obs" in i_f) == ("final_obs" in i_r)
        if "final_obs" in i_r:
            _close(i_f["final_obs"], i_r["final_obs"], tol, f"final observation, step {t}")
            _close(i_f["final_state"], i_r["final_state"], tol, f"final state, step {t}")
            m = i_r["episode_metrics"]
            for key in ("success", "collision", "timeout", "length", "instance"):
                assert torch.equal(i_f["episode_metrics"][key], m[key]), key
            ends += torch.stack([(m[k] > 0).sum() for k in ("success", "collision", "timeout")])
        # The context is the compiled constraint_rows of the same state (that kernel is
        # tested against torch, exact ties included, in tests/test_sim_kernels.py).
        walls, mask = fast.walls()
        expect = constraint_rows(fast.state, walls, mask, fast.params, kernel="numba")
        _close(c_f["G"], expect["G"], 1e-12 if dtype == torch.float64 else 1e-6, "context G")
        _close(c_f["h"], expect["h"], 1e-12 if dtype == torch.float64 else 1e-6, "context h")
        fast.load_state_dict(ref.state_dict())  # no drift from rounding between the paths
    assert ends[1] > 0 and ends[2] > 0, f"episode ends (success, collision, timeout): {ends}"


def test_compiled_step_with_locomotion_model() -> None:
    params = dataclasses.replace(SimParams(), tracking_tau=0.3, tracking_noise=0.05)
    (ref, fast), _ = _pair("left", torch.float64, params, n=32)
    gen = torch.Generator().manual_seed(2)
    for t in range(15):
        action = _actions(32, ref.action_scale, gen, t).double()
        o_r, r_r, *_ = ref.step(action)
        o_f, r_f, *_ = fast.step(action)
        _close(o_f, o_r, 1e-9, f"observation, step {t}")
        _close(r_f, r_r, 1e-8, f"reward, step {t}")
        _close(fast.robot_vel, ref.robot_vel, 1e-12, "tracked robot velocities")


@pytest.mark.parametrize("name", ["go1", "go1_rough"])
def test_compiled_step_with_a_locomotion_preset(name: str) -> None:
    """The preset's model runs in torch on both paths (the kernel integrates the executed
    command): the same draws, lag states and poses, step after step, through autoresets,
    with no re-synchronisation."""
    params = SimParams(time_limit=2.0, locomotion=preset(name))
    (ref, fast), ((obs_r, _), (obs_f, _)) = _pair("left", torch.float64, params, n=32)
    _close(obs_f, obs_r, 1e-9, "reset observation")
    gen = torch.Generator().manual_seed(5)
    ends = 0
    for t in range(30):
        action = _actions(32, ref.action_scale, gen, t).double()
        o_r, r_r, te_r, tr_r, c_r, i_r = ref.step(action)
        o_f, r_f, te_f, tr_f, c_f, i_f = fast.step(action)
        assert torch.equal(te_f, te_r) and torch.equal(tr_f, tr_r), f"flags differ at {t}"
        _close(o_f, o_r, 1e-9, f"observation, step {t}")
        _close(r_f, r_r, 1e-8, f"reward, step {t}")
        _close(fast.state, ref.state, 1e-9, f"state, step {t}")
        _close(fast.robot_velocity(), ref.robot_velocity(), 1e-9, f"lag state, step {t}")
        _close(c_f["G"], c_r["G"], 1e-9, f"context G, step {t}")
        for field in LOCOMOTION_FIELDS:
            _close(getattr(fast, field), getattr(ref, field), 1e-9, f"{field}, step {t}")
        assert ("final_state" in i_f) == ("final_state" in i_r)
        if "final_state" in i_r:
            _close(i_f["final_state"], i_r["final_state"], 1e-9, f"final state, step {t}")
            ends += 1
    assert torch.equal(fast.generator.get_state(), ref.generator.get_state())
    assert ends > 0


def test_subset_observation_and_separate_context() -> None:
    (ref, fast), _ = _pair("forward", torch.float64, SimParams(), n=16)
    gen = torch.Generator().manual_seed(0)
    for t in range(5):
        a = _actions(16, ref.action_scale, gen, t).double()
        ref.step(a), fast.step(a)
        fast.load_state_dict(ref.state_dict())
    envs = torch.tensor([3, 0, 9])
    _close(fast.observe(envs), ref.observe()[envs], 1e-9, "observe(envs)")
    full_obs, full_ctx = fast._observe_and_context()
    _close(fast.observe(), full_obs, 0.0, "observe() vs the fused pass")
    _close(fast.context()["G"], full_ctx["G"], 0.0, "context() vs the fused pass")


def test_kernel_switch_is_validated() -> None:
    pool = scenarios.stack(scenarios.training_pool("left", 2))
    for kernel in ("numba", "auto"):  # float16 is refused whatever the path (issue 28)
        with pytest.raises(ValueError, match=r"torch\.float32 or torch\.float64"):
            DQCTSim(pool, 2, dtype=torch.float16, kernel=kernel)
    assert DQCTSim(pool, 2, kernel="torch")._world is None
    assert DQCTSim(pool, 2)._world is not None
    with pytest.raises(ValueError, match="kernel must be auto|torch|numba"):
        DQCTSim(pool, 2, kernel=True)  # type: ignore[arg-type]  # the old compiled= spelling


def test_success_at_the_goal_matches() -> None:
    (ref, fast), _ = _pair("right", torch.float64, SimParams(), n=8)
    ref.state[:4, :2] = ref.goal()[:4] + 0.05  # within the goal tolerance
    fast.load_state_dict(ref.state_dict())
    zero = torch.zeros(8, 5, dtype=torch.float64)
    o_r, r_r, te_r, _, _, i_r = ref.step(zero)
    o_f, r_f, te_f, _, _, i_f = fast.step(zero)
    success = i_f["episode_metrics"]["success"]
    assert torch.equal(success, i_r["episode_metrics"]["success"])
    assert success[:4].all() and not success[4:].any()
    _close(r_f, r_r, 1e-9, "reward with the success bonus")
    _close(i_f["final_obs"], i_r["final_obs"], 1e-9, "final observation")
    _close(o_f, o_r, 1e-9, "observation after the reset")


@pytest.mark.parametrize("kernel", ["torch", "numba"])
def test_state_from_a_larger_pool_is_refused_until_reset(kernel: str) -> None:
    """The kernels index the pool without bounds checks: a restored state whose instance
    indices do not fit this pool must raise, on both paths, and reset() must recover."""
    big = DQCTSim(scenarios.stack(scenarios.training_pool("left", 12)), 8, seed=0)
    big.reset(seed=0)
    big.index[:] = torch.arange(4, 12)
    small = DQCTSim(scenarios.stack(scenarios.training_pool("left", 3)), 8, seed=0,
                    kernel=kernel)
    small.load_state_dict(big.state_dict())
    with pytest.raises(ValueError, match="out of range for this pool of 3"):
        small.step(torch.zeros(8, 5))
    obs, _ = small.reset(seed=1)
    assert torch.isfinite(obs).all() and int(small.index.max()) < 3
