"""Property-based fuzzing of the simulator (hypothesis): any state, any command.

States are drawn anywhere — on the map and near its walls, far outside it (up to
±STATE_LIMIT), with huge, tiny, signed-zero and aligned angles, odd instance indices,
arbitrary step counts, returns and distances — and restored with ``load_state_dict`` or
written in place; commands include the dtype's maximum, 1e30, subnormals and signed
zeros. The property: every call returns finite observations, rewards and contexts with
valid flags and a valid next state, or raises a clear error (ValueError / TypeError
naming what is wrong) and leaves the simulator unchanged; the compiled and the torch
path agree wherever both run, float32 and float64.

Profiles (tests/conftest.py): ``dev`` by default, ``ci`` in CI, ``HYPOTHESIS_PROFILE=long``
for a deep search. Simulators are built once per (num_envs, dtype, path) and reused.
"""

from __future__ import annotations

import math

import pytest
import torch

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import assume, given, note  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from bilevel._numba import AVAILABLE  # noqa: E402
from blct import scenarios  # noqa: E402
from blct.config import SimParams  # noqa: E402
from blct.envs.bounds import observation_bounds  # noqa: E402
from blct.envs.helpers import _RecordingSim  # noqa: E402
from blct.model.geometry import box_box_distance  # noqa: E402
from blct.model.kinematics import robot_frame_velocities  # noqa: E402
from blct.model.locomotion import (  # noqa: E402
    N_STEP_PARAMS,
    PARAM_LIMIT,  # noqa: E402
    preset,
)
from blct.sim.base import _CHECKED, _FIELDS, LOCOMOTION_FIELDS, STATE_LIMIT  # noqa: E402
from blct.sim.simulator import DQCTSim  # noqa: E402

pytestmark = pytest.mark.skipif(not AVAILABLE, reason="numba not importable")

POOL_SIZE = 3
PARAMS = SimParams(time_limit=1.0, tracking_tau=0.2, tracking_noise=0.05)
PLAIN = SimParams(time_limit=1.0)
LOCO = SimParams(time_limit=1.0, locomotion=preset("go1_rough"))
MODELS = {"ideal": PLAIN, "plain tracking": PARAMS, "locomotion": LOCO}
DTYPES = (torch.float32, torch.float64)
_POOL = scenarios.stack(scenarios.training_pool("left", POOL_SIZE))
# Lipschitz constant of the geodesic grids (m per m): ≈ 2000 where the field jumps from a free
# cell to its 100 m saturation inside a wall within one cell
_F = _POOL.fields.double()
FIELD_LIP = float(max((_F[:, 1:] - _F[:, :-1]).abs().max(),
                      (_F[:, :, 1:] - _F[:, :, :-1]).abs().max())) / _POOL.resolution
_SIMS: dict[tuple, _RecordingSim] = {}


def _sim(n: int, dtype: torch.dtype, compiled: bool, params: SimParams = PLAIN) -> _RecordingSim:
    """A reset simulator of this kind, built once (examples restore their own state); it
    records each step's state before an autoreset (``final_state``)."""
    key = (n, dtype, compiled, params)
    if key not in _SIMS:
        sim = _RecordingSim(_POOL, n, params, seed=0, dtype=dtype,
                             kernel=("numba" if compiled else "torch"))
        sim.reset(seed=0)
        _SIMS[key] = sim
    return _SIMS[key]


# ---------------------------------------------------------------------- strategies
def _width(dtype):
    return 32 if dtype == torch.float32 else 64


def _floats(dtype, lo=None, hi=None):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False, width=_width(dtype))


def _special(dtype):
    info = torch.finfo(dtype)
    return st.sampled_from([0.0, -0.0, info.tiny, -info.tiny, info.tiny / 4, 1.0, -1.0])


def _coordinate(dtype):
    """On the map (walls span about −1.4..5 m), a little outside, or far away."""
    lim = 0.99 * STATE_LIMIT  # a step from the limit must stay inside it
    return st.one_of(_floats(dtype, -2.0, 6.0), _floats(dtype, -50.0, 50.0),
                     _floats(dtype, -lim, lim), _special(dtype),
                     st.sampled_from([-1.2, -1.4, 1.0201679468154907, 0.5]))


def _angle(dtype):
    return st.one_of(_floats(dtype, -4.0, 4.0), _floats(dtype, -STATE_LIMIT, STATE_LIMIT),
                     _special(dtype),
                     st.sampled_from([math.pi, -math.pi, math.pi / 2, 1e6, -1e6, 2 * math.pi]))


def _bounded(dtype, small):
    return st.one_of(_floats(dtype, -small, small), _floats(dtype, -STATE_LIMIT, STATE_LIMIT),
                     _special(dtype))


def _command(dtype):
    """Any finite command component: within a few limits, anything, or extreme."""
    big = torch.finfo(dtype).max
    return st.one_of(_floats(dtype, -5.0, 5.0), _floats(dtype), _special(dtype),
                     st.sampled_from([big, -big, 1e30, -1e30, 1e-30]))


def _rows(n, width, element):
    return st.lists(st.lists(element, min_size=width, max_size=width), min_size=n, max_size=n)


@st.composite
def states(draw, n: int, dtype: torch.dtype, valid: bool = True):
    """A state dict: every field drawn; ``valid=False`` may also put values beyond the
    limit, NaN/inf and out-of-range indices in."""
    def t(rows):
        return torch.tensor(rows, dtype=dtype)

    pose = st.tuples(_coordinate(dtype), _coordinate(dtype), _angle(dtype), _angle(dtype),
                     _angle(dtype))
    d = {
        "state": t(draw(st.lists(pose, min_size=n, max_size=n))),
        "last_cmd": t(draw(_rows(n, 5, _bounded(dtype, 4.0)))),
        "robot_vel": t(draw(_rows(n, 4, _bounded(dtype, 1.0)))).reshape(n, 2, 2),
        "loco_vel": t(draw(_rows(n, 6, _bounded(dtype, 1.0)))).reshape(n, 2, 3),
        "loco_drift": t(draw(_rows(n, 6, _bounded(dtype, 0.25)))).reshape(n, 2, 3),
        "loco_bias": t(draw(_rows(n, 6, _bounded(dtype, 0.25)))).reshape(n, 2, 3),
        "loco_yaw_error": t(draw(_rows(n, 2, _bounded(dtype, 0.5)))),
        "loco_phase": t(draw(_rows(n, 2, _angle(dtype)))),
        # time constants, limits, stds, frequencies: 0, tiny, typical or huge
        "loco_params": t(draw(_rows(n, 2 * N_STEP_PARAMS, st.one_of(
            _floats(dtype, 0.0, 1.0), _floats(dtype, 0.0, PARAM_LIMIT),
            st.sampled_from([0.0, torch.finfo(dtype).tiny, 0.25, 2.0, PARAM_LIMIT]))))).reshape(
                n, 2, N_STEP_PARAMS),
        "index": torch.tensor(draw(st.lists(st.integers(0, POOL_SIZE - 1), min_size=n,
                                            max_size=n))),
        "steps": torch.tensor(draw(st.lists(st.integers(0, PLAIN.max_steps + 2), min_size=n,
                                            max_size=n))),
        "ep_return": t(draw(st.lists(_floats(dtype), min_size=n, max_size=n))),
        "path_length": t(draw(st.lists(_floats(dtype, 0.0), min_size=n, max_size=n))),
        "prev_dist": t(draw(st.lists(st.one_of(_floats(dtype, 0.0, 100.0),
                                               _bounded(dtype, 1.0)), min_size=n,
                                     max_size=n))),
        "generator": torch.Generator().manual_seed(draw(st.integers(0, 2**32))).get_state(),
    }
    if not valid:
        bad = st.one_of(st.sampled_from([math.nan, math.inf, -math.inf, -0.5]),
                        _floats(dtype, 1001000.0),
                        _floats(dtype, None, -1001000.0))
        for _ in range(draw(st.integers(1, 3))):
            name = draw(st.sampled_from(list(_FIELDS)))
            env = draw(st.integers(0, n - 1))
            if name == "index":
                d[name][env] = draw(st.one_of(st.integers(-2**40, -1),
                                              st.integers(POOL_SIZE, 2**40)))
            elif name == "steps":
                d[name][env] = draw(st.one_of(st.integers(-2**63, -1),
                                              st.integers(2**62, 2**63 - 1)))
            else:
                flat = d[name].reshape(n, -1)
                flat[env, draw(st.integers(0, flat.shape[1] - 1))] = draw(bad)
    return d


def _first_bad(d: dict, action: torch.Tensor | None = None) -> str | None:
    """The field the simulator must name, by its documented rules (independently of it):
    index outside the pool; a step count negative or from 2^62; NaN, inf or beyond
    ±STATE_LIMIT in the bounded fields (negative or beyond PARAM_LIMIT in the locomotion
    parameters); not
    finite elsewhere — in the order of ``_CHECKED``."""
    for name in _CHECKED:
        if name == "action":
            t = action
            bad = t is not None and not bool(torch.isfinite(t).all())
        elif name == "index":
            bad = bool(((d[name] < 0) | (d[name] >= POOL_SIZE)).any())
        elif name == "steps":
            bad = bool(((d[name] < 0) | (d[name] >= 2**62)).any())
        elif _FIELDS[name][2] == "bounded":
            bad = not bool((d[name].abs() <= STATE_LIMIT).all())
        elif _FIELDS[name][2] == "nonneg":
            bad = not bool(((d[name] >= 0) & (d[name] <= PARAM_LIMIT)).all())
        else:
            bad = not bool(torch.isfinite(d[name]).all())
        if bad:
            return name
    return None


# ---------------------------------------------------------------------- checks
def _finite(what: str, *tensors: torch.Tensor) -> None:
    for t in tensors:
        assert torch.isfinite(t).all(), f"{what}: not finite: {t}"


def _check_step(sim: DQCTSim, out) -> None:
    """Everything a step promises, on its own."""
    obs, reward, term, trunc, ctx, info = out
    n = sim.num_envs
    assert obs.shape == (n, sim.obs_dim) and reward.shape == (n,)
    assert obs.dtype == reward.dtype == sim.dtype
    assert term.dtype == trunc.dtype == torch.bool and not bool((term & trunc).any())
    _finite("observation", obs)
    _finite("reward", reward)
    _finite("context", *ctx.values())
    _finite("state after the step", sim.state, sim.last_cmd, sim.prev_dist, sim.robot_vel,
            *(getattr(sim, name) for name in LOCOMOTION_FIELDS), sim.robot_velocity())
    assert bool((sim.state[:, 2:].abs() <= math.pi + 1e-6).all()), "angles not wrapped"
    low, high = (torch.as_tensor(b, dtype=sim.dtype) for b in observation_bounds(sim))
    for o in (obs, info.get("final_obs", obs)):  # what the gym spaces declare
        _finite("final observation", o)
        inside = (o >= low) & (o <= high)
        assert bool(inside.all()), f"observation out of its declared bounds: {o[~inside]}"
    if "episode_metrics" in info:
        _finite("episode metrics", *info["episode_metrics"].values())
    done = term | trunc
    assert bool((sim.steps[done] == 0).all())  # those reset
    assert ("final_state" in info) == ("final_obs" in info) == bool(done.any())
    if "final_state" in info:  # the pose reached, before the reset (the recorder's)
        assert torch.equal(info["final_state"], sim.final_state)
        assert torch.equal(info["final_state"][~done], sim.state[~done])
    assert bool(((sim.index >= 0) & (sim.index < POOL_SIZE)).all())


def _clearance64(sim: DQCTSim, state: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Smallest body–wall distance of ``state`` (float64 torch geometry)."""
    from blct.model.kinematics import team_boxes

    walls = sim.pool.walls[index].double()
    mask = sim.pool.wall_mask[index]
    bodies = team_boxes(state.double(), sim.params.team)
    d, *_ = box_box_distance(bodies[:, :, None], walls[:, None])
    d = torch.where(mask[:, None], d, torch.full_like(d, math.inf))
    return d.flatten(1).amin(-1)


def _agree(a: _RecordingSim, b: _RecordingSim, out_a, out_b, before: dict) -> None:
    """Compiled and torch outputs of the same step from state ``before``.

    float64: to 1e-9 × the position scale, flags exactly. float32: where the magnitudes
    keep float32 arithmetic meaningful (poses, tracked velocities < 100), to 3e-4 × the
    position scale; an
    environment whose outcome differs must be a near-tie (grazing contact or the edge of
    the goal tolerance, within 1e-3 m), and the example is then discarded.
    """
    f64 = a.dtype == torch.float64
    # the magnitudes before and after (a tracked velocity can move the team far)
    reached = a.final_state if "final_obs" in out_a[5] else a.state
    pos = 1.0 + max(float(before["state"][:, :2].abs().max()),
                    float(reached[:, :2].abs().max()))
    big = max(pos, float(before["state"].abs().max()), float(before["robot_vel"].abs().max()),
              *(float(before[k].abs().max()) for k in LOCOMOTION_FIELDS))
    if not f64 and big >= 100:  # (a tracked velocity of 100 turns the payload 10 rad)
        return
    tol = (1e-9 if f64 else 3e-4) * pos
    (o_a, r_a, te_a, tr_a, c_a, i_a), (o_b, r_b, te_b, tr_b, c_b, i_b) = out_a, out_b
    same = (te_a == te_b) & (tr_a == tr_b)
    if not bool(same.all()):
        stepped = a if "final_obs" in i_a else b  # its final_state: before the autoreset
        envs = ~same
        index = before["index"][envs]
        gap = _clearance64(a, stepped.final_state[envs], index).abs()
        goal = (a.pool.goal[index].double() - stepped.final_state[envs, :2].double()).norm(
            dim=-1)
        edge = (goal - a.params.goal_tolerance).abs()
        note(f"flags differ for {envs.nonzero().tolist()}: clearance {gap}, goal edge {edge}")
        assert not f64, "flags differ in float64"
        assert bool((torch.minimum(gap, edge) < 1e-3).all()), "flags differ, no near-tie"
        assume(False)  # a float32 near-tie: not comparable
    assert ("final_obs" in i_a) == ("final_obs" in i_b)
    # the progress term 10·(prev_dist − dist) is rounded at prev_dist's magnitude
    eps = torch.finfo(a.dtype).eps
    r_tol = 20 * tol + 4 * eps * a.params.reward.progress * float(before["prev_dist"].abs().max())
    # With the locomotion model the paths compute the executed command with their own
    # rounding (the plain model's is computed once, in torch): poses may differ within
    # `tol`, and the geodesic distance read there by up to FIELD_LIP times that (at a
    # wall), in the progress reward, the observed distance and its descent direction
    # (a central difference over 0.2 m, normalised).
    if a.params.locomotion.active:
        reached_b = b.final_state if "final_obs" in out_b[5] else b.state
        dpos = float((reached[:, :2].double() - reached_b[:, :2].double()).abs().max())
        r_tol += 2 * a.params.reward.progress * FIELD_LIP * dpos
        tol_obs = tol + FIELD_LIP * dpos * (1.0 + 2.0 / 0.2 * 10)
    else:
        tol_obs = tol
    for x, y, what, t in ((o_a, o_b, "observation", tol_obs), (r_a, r_b, "reward", r_tol),
                          (a.state, b.state, "state", tol),
                          (a.last_cmd, b.last_cmd, "command", tol),
                          (i_a.get("final_obs", o_a), i_b.get("final_obs", o_b), "final obs",
                           tol_obs)):
        err = float((x.double() - y.double()).abs().max())
        assert err <= t, f"{what}: compiled and torch differ by {err:.3g} > {t:.3g}"
    at_a = None
    for key in ("G", "h"):
        err = float((c_a[key].double() - c_b[key].double()).abs().max())
        if err > 50 * tol and at_a is None:
            # Poses within `tol` but not equal can pick different barrier witnesses at a
            # tie (a box turned by exactly π), and a lower level that reads the lag states
            # (blct.lower.robust) amplifies their rounding differences at extreme states:
            # at a's very pose and lag states the paths must agree.
            note(f"context {key} differs by {err:.3g}: comparing at the compiled pose")
            at_a = b.observe_at(a.state.clone(), a.last_cmd.clone(), a.index.clone(),
                                a.robot_velocity())[1]
        if at_a is not None:
            err = float((c_a[key].double() - at_a[key].double()).abs().max())
        assert err <= 50 * tol, f"context {key} differs by {err:.3g}"
    assert torch.equal(a.index, b.index) and torch.equal(a.steps, b.steps)


def _step_or_error(sim: DQCTSim, action: torch.Tensor):
    try:
        return sim.step(action), None
    except (ValueError, TypeError) as e:
        return None, e


# ---------------------------------------------------------------------- properties
@given(data=st.data(), n=st.sampled_from([1, 4]), dtype=st.sampled_from(DTYPES),
       model=st.sampled_from(sorted(MODELS)))
def test_any_valid_state_and_command_steps_finitely_and_paths_agree(data, n, dtype, model):
    params = MODELS[model]
    sims = [_sim(n, dtype, c, params) for c in (True, False)]
    d = data.draw(states(n, dtype))
    action = torch.tensor(data.draw(_rows(n, 5, _command(dtype))), dtype=dtype)
    outs = []
    for sim in sims:
        sim.load_state_dict(d)
        out = sim.step(action)
        _check_step(sim, out)
        outs.append(out)
    _agree(sims[0], sims[1], outs[0], outs[1], d)
    # a round trip of the state reached resumes identically (if an edited tracked velocity
    # carried the team beyond ±STATE_LIMIT, the next step refuses it, also after the trip)
    saved = sims[0].state_dict()
    if _first_bad(saved) is not None:
        with pytest.raises(ValueError, match="beyond"):
            sims[0].step(action)
        with pytest.raises(ValueError, match="beyond"):
            sims[0].load_state_dict(saved)
        return
    again = sims[0].step(action)
    sims[0].load_state_dict(saved)
    for x, y in zip(again[:4], sims[0].step(action)[:4]):
        assert torch.equal(x, y)


@given(data=st.data(), n=st.sampled_from([1, 5]), dtype=st.sampled_from(DTYPES),
       compiled=st.booleans(), via=st.sampled_from(["load", "in place"]))
def test_invalid_states_are_refused_by_name_and_change_nothing(data, n, dtype, compiled, via):
    sim = _sim(n, dtype, compiled)
    sim.reset(seed=data.draw(st.integers(0, 99)))
    d = data.draw(states(n, dtype, valid=False))
    action = torch.tensor(data.draw(_rows(n, 5, _command(dtype))), dtype=dtype)
    if data.draw(st.booleans()):
        action[data.draw(st.integers(0, n - 1)), 0] = data.draw(
            st.sampled_from([math.nan, math.inf, -math.inf]))
    expected = _first_bad(d, action)
    assume(expected is not None)
    if via == "load":
        # load refuses negative indices and invalid values (indices ≥ the pool load: a
        # state from a larger pool; step refuses them)
        before = sim.state_dict()
        negative = bool((d["index"] < 0).any())
        value_bad = _first_bad({**d, "index": d["index"].clamp(0, 0)})
        if negative or value_bad is not None:
            with pytest.raises(ValueError) as err:
                sim.load_state_dict(d)
            want = "'index'] has negative" if negative else f"{value_bad} of environment(s)"
            assert want in str(err.value), str(err.value)
            for key, value in before.items():
                assert torch.equal(sim.state_dict()[key], value), key
            return
        sim.load_state_dict(d)
    else:
        for name in _FIELDS:
            getattr(sim, name).copy_(d[name])
    before = sim.state_dict()
    out, err = _step_or_error(sim, action)
    assert out is None, f"invalid {expected} was stepped"
    assert isinstance(err, ValueError), err
    name = "instance indices" if expected == "index" else (
        "action contains" if expected == "action" else f"{expected} of environment(s)")
    assert name in str(err), (expected, str(err))
    after = sim.state_dict()
    for key, value in before.items():
        torch.testing.assert_close(after[key], value, rtol=0, atol=0, equal_nan=True)
    sim.reset(seed=1)  # recovers
    _check_step(sim, sim.step(torch.zeros(n, 5, dtype=dtype)))


OPS = st.one_of(
    st.tuples(st.just("step"), st.integers(0, 2**16)),
    st.tuples(st.just("reset"), st.integers(0, 99)),
    st.tuples(st.just("round trip"), st.just(0)),
    st.tuples(st.just("edit"), st.integers(0, 2**16)),
    st.tuples(st.just("observe"), st.integers(0, 2**16)),
)


@given(data=st.data(), ops=st.lists(OPS, min_size=1, max_size=8),
       dtype=st.sampled_from(DTYPES), model=st.sampled_from(["plain tracking", "locomotion"]))
def test_sequences_of_calls_stay_finite_and_the_paths_agree(data, ops, dtype, model):
    """Steps, resets, state-dict round trips, in-place edits (valid or not) and row
    observations, applied to a compiled and a torch simulator in lock-step: the same
    errors, or outputs that are finite and agree. The torch one is re-synchronised from
    the compiled one after each step (no drift from rounding)."""
    n = 4
    fast, ref = (_sim(n, dtype, c, MODELS[model]) for c in (True, False))
    for sim in (fast, ref):
        sim.reset(seed=0)
    for op, arg in ops:
        note(f"{op} {arg}")
        if op == "step":
            action = torch.tensor(data.draw(_rows(n, 5, _command(dtype))), dtype=dtype)
            before = fast.state_dict()
            (out_f, err_f), (out_r, err_r) = (_step_or_error(s, action) for s in (fast, ref))
            assert type(err_f) is type(err_r) and str(err_f) == str(err_r), (err_f, err_r)
            if err_f is None:
                _check_step(fast, out_f)
                _check_step(ref, out_r)
                _agree(fast, ref, out_f, out_r, before)
                ref.load_state_dict(fast.state_dict())
        elif op == "reset":
            outs = [s.reset(seed=arg) for s in (fast, ref)]
            for obs, ctx in outs:
                _finite("reset", obs, *ctx.values())
            tol = 1e-9 if dtype == torch.float64 else 3e-4
            assert float((outs[0][0] - outs[1][0]).abs().max()) <= tol
        elif op == "round trip":  # refused exactly when an edit made the state invalid
            saved = fast.state_dict()
            invalid = _first_bad({**saved, "index": saved["index"].clamp(0, 0)}) is not None
            invalid |= bool((saved["index"] < 0).any())
            for sim in (fast, ref):
                if invalid:
                    with pytest.raises(ValueError):
                        sim.load_state_dict(saved)
                else:
                    sim.load_state_dict(saved)
            for key, value in fast.state_dict().items():
                torch.testing.assert_close(value, saved[key], rtol=0, atol=0, equal_nan=True)
        elif op == "edit":
            d = data.draw(states(n, dtype, valid=data.draw(st.booleans())))
            name = data.draw(st.sampled_from(sorted(_FIELDS)))
            env = data.draw(st.integers(0, n - 1))
            for sim in (fast, ref):
                getattr(sim, name)[env] = d[name][env]
        else:
            envs = data.draw(st.lists(st.integers(-3, n + 2), max_size=6))
            results = []
            for sim in (fast, ref):
                try:
                    results.append(sim.observe(torch.tensor(envs, dtype=torch.long)))
                except (ValueError, TypeError) as e:
                    results.append(e)
            if isinstance(results[0], Exception):
                assert type(results[0]) is type(results[1]), results
                assert str(results[0]) == str(results[1])
            else:
                assert all(0 <= e < n for e in envs)
                _finite("observe(envs)", results[0])
                assert torch.equal(results[0], fast.observe()[envs])
                scale = 1.0 + float(fast.state.abs().max())
                if dtype == torch.float64 or scale < 100:
                    tol = (1e-9 if dtype == torch.float64 else 3e-4) * scale
                    err = float((results[0] - results[1]).abs().max()) if envs else 0.0
                    assert err <= tol, err


@given(data=st.data(), dtype=st.sampled_from(DTYPES))
def test_saturation_keeps_direction_and_limits_for_any_command(data, dtype):
    sim = _sim(4, dtype, False)
    d = data.draw(states(4, dtype))
    sim.load_state_dict(d)
    z = torch.tensor(data.draw(_rows(4, 5, _command(dtype))), dtype=dtype)
    out = sim.saturate(z)
    _finite("saturated command", out)
    team, low = sim.params.team, sim.params.lower
    v = robot_frame_velocities(sim.state.double(), out.double(), team.link_length)
    slack = 1 + 1e-5
    assert bool((v[..., 0].abs() <= team.vx_max * slack + 1e-30).all())
    assert bool((v[..., 1].abs() <= team.vy_max * slack + 1e-30).all())
    assert bool((out[:, 3:].abs() <= team.omega_max * slack).all())
    assert bool((out[:, 2].abs() <= low.omega_payload_max * slack).all())
    # a uniform scaling of the command by a factor in (0, 1]: the direction is kept
    m = z.double().abs().amax(-1, keepdim=True)
    u = z.double() / torch.where(m > 0, m, torch.ones_like(m))
    factor = (out.double() * u).sum(-1) / (u * u).sum(-1).clamp_min(1e-300)
    resid = (out.double() - factor[:, None] * u).abs().amax(-1)
    assert bool((resid <= 1e-5 * out.double().abs().amax(-1) + 1e-300).all()), resid
    assert bool(((factor >= 0) & (factor <= m[:, 0] * slack)).all())


@given(data=st.data(), compiled=st.booleans())
def test_corrupted_state_dicts_load_or_are_refused_unchanged(data, compiled):
    """Per field: the valid tensor, another shape, another dtype, or not a tensor."""
    n, dtype = 4, torch.float64
    sim = _sim(n, dtype, compiled)
    sim.reset(seed=0)
    good = sim.state_dict()
    d = dict(good)
    broken = []
    for name in list(_FIELDS) + ["generator"]:
        how = data.draw(st.sampled_from(["keep"] * 4 + ["shape", "dtype", "type", "drop"]))
        t = good[name]
        if how == "shape":
            shape = data.draw(st.lists(st.integers(0, 5), max_size=3))
            if tuple(shape) == tuple(t.shape):
                continue
            d[name] = torch.zeros(shape, dtype=t.dtype)
        elif how == "dtype":
            other = data.draw(st.sampled_from([torch.float32, torch.int32, torch.bool,
                                               torch.complex64, torch.float16]))
            if other == t.dtype or (name in ("index", "steps") and other == torch.int32):
                continue  # integers of another width load (exactly)
            if name == "generator":
                continue  # (a generator state of another dtype: checked below)
            d[name] = t.to(other)
        elif how == "type":
            d[name] = t.tolist()
        elif how == "drop":
            del d[name]
        else:
            continue
        broken.append(name)
    note(f"broken: {broken}")
    if not broken:
        sim.load_state_dict(d)
        return
    with pytest.raises((ValueError, TypeError)) as err:
        sim.load_state_dict(d)
    assert any(name in str(err.value) for name in broken), str(err.value)
    for key, value in sim.state_dict().items():
        assert torch.equal(value, good[key]), key
    sim.step(torch.zeros(n, 5, dtype=dtype))


@given(data=st.data(), dtype=st.sampled_from(DTYPES), compiled=st.booleans())
def test_nls_context_is_finite_for_any_valid_state(data, dtype, compiled):
    """The theseus lower level's context (``context="nls"``, built in torch on both
    paths) from any valid state, and after a step with any command."""
    key = (4, dtype, compiled, "nls")
    if key not in _SIMS:
        _SIMS[key] = DQCTSim(_POOL, 4, PLAIN, dtype=dtype,
                               kernel=("numba" if compiled else "torch"), context="nls")
        _SIMS[key].reset(seed=0)
    sim = _SIMS[key]
    sim.load_state_dict(data.draw(states(4, dtype)))
    ctx = sim.context()
    _finite("nls context", *(v for v in ctx.values() if v.is_floating_point()))
    action = torch.tensor(data.draw(_rows(4, 5, _command(dtype))), dtype=dtype)
    obs, reward, _, _, ctx, _ = sim.step(action)
    _finite("nls step", obs, reward, *(v for v in ctx.values() if v.is_floating_point()))
