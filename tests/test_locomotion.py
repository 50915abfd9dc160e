"""The locomotion model (blct.model.locomotion) in the simulator: presets, what each part of the
model does — measured end to end from the poses the team reaches where possible — the
rigid link, randomisation, resume, validation and the Hydra config group.

Measurements run the team far from every wall (at (100, 100): no collision, no goal), so
that nothing resets mid-measurement.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest
import torch
import yaml

from blct import scenarios
from blct.config import SimParams
from blct.experiments.job import compose
from blct.model.kinematics import integrate, payload_frame_velocities, payload_twist_from_robots
from blct.model.locomotion import N_STEP_PARAMS, PRESETS, STEP_PARAMS, LocomotionParams, preset
from blct.run_config import ConfigError, validate
from blct.sim.base import LOCOMOTION_FIELDS
from blct.sim.simulator import DQCTSim

CONF = Path(__file__).resolve().parent.parent / "configs" / "dqct"
POOL = scenarios.stack(scenarios.training_pool("left", 3))
DT = 0.1
L = SimParams().team.link_length
FAR = (100.0, 100.0, 0.0, 0.0, 0.0)  # headings along the payload: own frame = payload frame


def _sim(loco: LocomotionParams, n: int, seed: int = 0, kernel: str = "torch",
         **kw) -> DQCTSim:
    params = SimParams(locomotion=loco, time_limit=1000.0, **kw)
    sim = DQCTSim(POOL, n, params, seed=seed, dtype=torch.float64, kernel=kernel)
    sim.reset(seed=seed)
    return sim


def _far(sim: DQCTSim) -> None:
    sim.state[:] = torch.tensor(FAR, dtype=sim.dtype)


def _twist(prev: torch.Tensor, new: torch.Tensor) -> torch.Tensor:
    """The payload twist (payload frame) that moved ``prev`` to ``new`` in one step: the
    inverse of the exact SE(2) integration (blct.model.kinematics.integrate)."""
    a = torch.atan2(torch.sin(new[:, 2] - prev[:, 2]), torch.cos(new[:, 2] - prev[:, 2]))
    c, s = torch.cos(prev[:, 2]), torch.sin(prev[:, 2])
    dx, dy = new[:, 0] - prev[:, 0], new[:, 1] - prev[:, 1]
    bx, by = c * dx + s * dy, -s * dx + c * dy  # displacement in the payload frame
    small = a.abs() < 1e-9
    a_safe = torch.where(small, torch.ones_like(a), a)
    so = torch.where(small, 1 - a**2 / 6, torch.sin(a_safe) / a_safe)
    co = torch.where(small, a / 2, (1 - torch.cos(a_safe)) / a_safe)
    det = so * so + co * co  # [[so, −co], [co, so]] v dt = b
    vx = (so * bx + co * by) / det / DT
    vy = (-co * bx + so * by) / det / DT
    return torch.stack([vx, vy, a / DT], -1)


def _heading_rates(prev: torch.Tensor, new: torch.Tensor) -> torch.Tensor:
    d = new[:, 3:5] - prev[:, 3:5]
    return torch.atan2(torch.sin(d), torch.cos(d)) / DT


def _run(sim: DQCTSim, z: torch.Tensor, steps: int):
    """Constant command ``z``; per step the payload twist, heading rates and the lag state."""
    twists, rates, lag = [], [], []
    for _ in range(steps):
        prev = sim.state.clone()
        _, _, term, trunc, _, _ = sim.step(z)
        assert not bool((term | trunc).any()), "an episode ended mid-measurement"
        twists.append(_twist(prev, sim.state))
        rates.append(_heading_rates(prev, sim.state))
        lag.append(sim.robot_velocity())
    return torch.stack(twists), torch.stack(rates), torch.stack(lag)


# ---------------------------------------------------------------------- presets
@pytest.mark.parametrize("name,lag,noise", [("go1", 0.2, 0.1), ("go1_rough", 0.3, 0.2)])
def test_presets_keep_their_floors_even_at_the_gentlest_draw(name, lag, noise):
    p = preset(name)
    low = 1.0 - p.randomize  # the smallest randomisation factor
    assert min(p.tau) * low >= lag - 1e-12, p.tau
    assert min(p.noise) * low >= noise - 1e-12, p.noise
    assert min(p.drift) * low > 0 and p.drift_tau > 0  # drift on every axis
    assert p.active


def test_preset_names_and_files():
    assert set(PRESETS) == {"ideal", "go1", "go1_rough", "go1_walking"}
    assert not preset("ideal").active and preset("ideal") == LocomotionParams()
    with pytest.raises(ValueError, match=r"'go1'.*'go1_rough'.*'go1_walking'.*'ideal'"):
        preset("go2")
    files = {f.stem for f in (CONF / "locomotion").glob("*.yaml")}
    assert files == set(PRESETS)  # one file per preset, no file without one
    for name, p in PRESETS.items():  # the Hydra group is the presets, value for value
        text = (CONF / "locomotion" / f"{name}.yaml").read_text()
        assert text.startswith("# @package sim.locomotion\n")
        assert LocomotionParams.from_dict(yaml.safe_load(text)) == p
        assert yaml.safe_load(text) == p.to_dict()


def test_go1_walking_is_the_walking_tracking_json():
    """Every value of go1_walking from results/physics/walking_tracking.json (the module
    docstring says which field), to the rounding written there."""
    path = CONF.parent.parent / "results" / "physics" / "walking_tracking.json"
    data = json.loads(path.read_text())
    fits = data["team"]["fits"]
    p = preset("go1_walking")
    axes = ("vx", "vy", "wz")
    sinc = math.sin(math.pi * 2.5 * DT) / (math.pi * 2.5 * DT)  # the step mean of the sway
    for k, a in enumerate(axes):
        assert p.tau[k] == pytest.approx(fits[a]["tau_with_accel_s"], abs=0.005)
        assert p.drift[k] == pytest.approx(fits[a]["drift"], abs=0.0005)
        assert p.bias[k] == pytest.approx(abs(fits[a]["bias"]), abs=0.0006)
        folded = fits[a]["noise"] ** 2 + (0 if a == "vy" else (sinc * fits[a]["sway"]) ** 2 / 2)
        assert p.noise[k] == pytest.approx(math.sqrt(folded), abs=0.0005)
    # the model limits the norm of (v_x, v_y): the tighter of the two axes' fitted limits
    lin = min(fits["vx"]["accel_limit"], fits["vy"]["accel_limit"])
    assert p.accel_max == (lin, fits["wz"]["accel_limit"])
    assert p.sway == pytest.approx(fits["vy"]["sway"], abs=0.0005)
    assert p.sway_freq == data["sway_at_0.5"]["lateral_freq_hz"]
    gait = data["protocol"]["trot"]["gait"]
    assert p.sway_freq == pytest.approx(1 / (gait["stance_duration"] + gait["swing_duration"]))
    assert p.yaw_scale_error == pytest.approx(1 - data["random"]["wz"]["steady_ratio"],
                                              abs=0.0005)
    assert p.drift_tau == 2.0 and p.randomize == 0.0 and p.active


def test_locomotion_group_composes_and_overrides():
    base = ["+scenario=left", "train=smoke"]
    cfg = compose([*base, "locomotion=go1"])
    assert SimParams.from_dict(cfg["sim"]).locomotion == preset("go1")
    validate(cfg)
    cfg = compose([*base, "locomotion=go1_rough", "sim.locomotion.tau=[0.3,0.3,0.3]"])
    loco = SimParams.from_dict(cfg["sim"]).locomotion
    assert loco.tau == (0.3, 0.3, 0.3) and loco.noise == preset("go1_rough").noise
    # the default run trains in the go1 world; locomotion=ideal is the exact one
    assert SimParams.from_dict(compose(base)["sim"]).locomotion == preset("go1")
    ideal = compose([*base, "locomotion=ideal"])
    assert SimParams.from_dict(ideal["sim"]).locomotion == preset("ideal")
    # the walking-calibrated world: a training world and an evaluation world alike
    walking = compose([*base, "locomotion=go1_walking", "eval.worlds=[ideal,go1_walking]"])
    assert SimParams.from_dict(walking["sim"]).locomotion == preset("go1_walking")
    validate(walking)
    # the plain tracking model still composes alone, and is refused beside a preset
    assert SimParams.from_dict(compose([*base, "locomotion=ideal", "sim.tracking_tau=0.2"])
                               ["sim"]).tracking
    with pytest.raises(ConfigError, match="not both"):
        validate(compose([*base, "locomotion=go1", "sim.tracking_noise=0.1"]))


@pytest.mark.parametrize("kwargs,match", [
    ({"tau": (0.1, 0.2)}, "tau must be 3 numbers"),
    ({"tau": (0.1, -0.2, 0.1)}, "tau must be finite and ≥ 0"),
    ({"noise": (0.1, math.nan, 0.1)}, "noise must be finite"),
    ({"accel_max": (True, 1.0)}, "accel_max must be finite"),
    ({"sway": -1.0}, "sway must be finite and ≥ 0"),
    ({"randomize": 1.0}, r"randomize must be in \[0, 1\)"),
    ({"drift": (0.1, 0.0, 0.0)}, "drift_tau must be > 0"),
    ({"yaw_scale_error": 0.3, "randomize": 0.2}, "turn the wrong way"),
    # beyond PARAM_LIMIT (1e3), nominal or randomised: the lag state would leave the
    # simulator's state limit
    ({"drift": (1e5, 0.0, 0.0), "drift_tau": 1.0}, r"drift_vx = 100000.0 .* beyond 1000 "),
    ({"tau": (900.0, 0.1, 0.1), "randomize": 0.2}, r"tau_vx = 900.0 \(randomised by 0.2\)"),
])
def test_bad_parameters_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        LocomotionParams(**kwargs)


def test_from_dict_builds_tuples_and_refuses_unknown_keys():
    p = SimParams.from_dict({"locomotion": {"tau": [0.3, 0.3, 0.2], "noise": [0.1] * 3}})
    assert p.locomotion.tau == (0.3, 0.3, 0.2) and isinstance(p.locomotion.noise, tuple)
    hash(p)  # frozen all the way down (simulators are cached by their parameters)
    with pytest.raises(ValueError, match=r"unknown locomotion parameter\(s\) \['lag'\]"):
        SimParams.from_dict({"locomotion": {"lag": 0.2}})
    with pytest.raises(ValueError, match="not both"):
        SimParams(tracking_tau=0.2, locomotion=preset("go1"))
    assert SimParams().to_dict()["locomotion"] == LocomotionParams().to_dict()


# ---------------------------------------------------------------------- ideal
@pytest.mark.parametrize("kernel", ["torch", "auto"])
def test_ideal_executes_the_saturated_command_exactly_and_draws_nothing(kernel):
    """Ideal: every step is the exact SE(2) integration of the saturated command, the
    generator is never drawn from (fixed instances), and an inactive model with its
    non-magnitude knobs set changes nothing, bit for bit."""
    runs = []
    for loco in (LocomotionParams(), LocomotionParams(randomize=0.5, drift_tau=2.0,
                                                      sway_freq=2.0)):
        assert not loco.active
        params = SimParams(locomotion=loco, time_limit=2.0)
        sim = DQCTSim(POOL, 16, params, seed=3, dtype=torch.float64, kernel=kernel,
                      fixed_assignment=True)
        sim.reset(seed=3)
        gen = sim.generator.get_state()
        g = torch.Generator().manual_seed(0)
        out = []
        for _ in range(30):
            a = torch.randn(16, 5, generator=g, dtype=torch.float64) * 2 * sim.action_scale
            expect = integrate(sim._wrapped(), sim.saturate(a), DT)
            o, r, term, trunc, ctx, info = sim.step(a)
            reached = info.get("final_state", sim.state)
            assert torch.equal(reached, expect) if kernel == "torch" else torch.allclose(
                reached, expect, rtol=0, atol=1e-12)
            out += [o, r, ctx["G"], sim.state.clone(), sim.robot_velocity()]
        assert torch.equal(sim.generator.get_state(), gen)
        for name in LOCOMOTION_FIELDS:
            assert not bool(getattr(sim, name).any()), name
        runs.append(out)
    assert all(torch.equal(x, y) for x, y in zip(*runs))


def test_ideal_robot_velocity_is_the_commands_own_frame_velocity():
    sim = _sim(LocomotionParams(), 1)
    _far(sim)
    z = torch.tensor([[0.4, 0.1, 0.0, 0.0, 0.0]], dtype=torch.float64)
    sim.step(z)
    torch.testing.assert_close(sim.robot_velocity(), torch.tensor(
        [[[0.4, 0.1, 0.0], [0.4, 0.1, 0.0]]], dtype=torch.float64), rtol=0, atol=1e-15)


# ---------------------------------------------------------------------- the model's parts
def test_step_response_gives_each_axis_its_time_constant():
    """Lag per own-frame axis, measured from the motion: env 0 steps (v_x, v_y), env 1
    the robots' yaw rate; 1 − v_k/c = exp(−k Δt/τ), fitted over 2 s."""
    tau = (0.3, 0.5, 0.2)
    sim = _sim(LocomotionParams(tau=tau), 2)
    _far(sim)
    c = torch.tensor([[0.5, 0.3, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.6, 0.6]],
                     dtype=torch.float64)
    twists, rates, lag = _run(sim, c, 20)
    t = DT * torch.arange(1, 21, dtype=torch.float64)
    measured = []
    for series, target in ((twists[:, 0, 0], 0.5), (twists[:, 0, 1], 0.3),
                           (rates[:, 1, 0], 0.6), (rates[:, 1, 1], 0.6)):
        y = torch.log(1.0 - series / target)
        measured.append(float(-(t * t).sum() / (t * y).sum()))  # least squares through 0
    assert measured == pytest.approx([tau[0], tau[1], tau[2], tau[2]], rel=1e-6)
    # the lag state is what was executed (no noise, no sway) and reaches the command
    torch.testing.assert_close(lag[-1, 0, :, :2], torch.tensor([[0.5, 0.3]] * 2,
                                                               dtype=torch.float64),
                               rtol=0, atol=0.5 * math.exp(-2.0 / 0.5) + 1e-9)


def test_white_noise_has_its_std_on_every_axis():
    """One step from rest with 4096 teams: the executed lateral velocity of robot 1 (from
    the payload's v_y and turn rate), the fitted forward velocity (the mean of two
    robots: std σ/√2) and the heading rates."""
    noise = (0.1, 0.2, 0.15)
    sim = _sim(LocomotionParams(noise=noise), 4096, seed=5)
    _far(sim)
    twists, rates, lag = _run(sim, torch.zeros(4096, 5, dtype=torch.float64), 1)
    vx, vy, w = twists[0].unbind(-1)
    lateral_1 = vy + 0.5 * L * w
    assert float(vx.std()) == pytest.approx(noise[0] / math.sqrt(2), rel=0.05)
    assert float(lateral_1.std()) == pytest.approx(noise[1], rel=0.05)
    assert float(rates[0].std()) == pytest.approx(noise[2], rel=0.05)
    assert abs(float(rates[0].mean())) < 0.01
    assert not bool(lag.any())  # white noise does not enter the lag state


def test_drift_is_an_ornstein_uhlenbeck_process():
    """No lag: the lag state is command + drift. Stationary std σ_d from the first step
    (drawn from the stationary law at reset), autocorrelation exp(−k Δt/τ_d)."""
    sim = _sim(LocomotionParams(drift=(0.1, 0.2, 0.1), drift_tau=1.0), 64, seed=2)
    _far(sim)
    _, _, lag = _run(sim, torch.zeros(64, 5, dtype=torch.float64), 300)
    x = lag.reshape(300, -1, 3)  # (time, series, axis)
    assert x.std(dim=(0, 1)).tolist() == pytest.approx([0.1, 0.2, 0.1], rel=0.08)
    x = x / x.std(dim=(0, 1))
    for k in (1, 5, 10):
        rho = float((x[k:] * x[:-k]).mean())
        assert rho == pytest.approx(math.exp(-k * DT / 1.0), abs=0.05), k


def test_acceleration_limits_bound_every_change_and_bind():
    sim = _sim(LocomotionParams(accel_max=(1.0, 2.0)), 8, seed=1)
    _far(sim)
    g = torch.Generator().manual_seed(0)
    prev = sim.robot_velocity()
    worst = torch.zeros(2, dtype=torch.float64)
    for _ in range(40):
        z = torch.randn(8, 5, generator=g, dtype=torch.float64) * sim.action_scale
        sim.step(z)
        now = sim.robot_velocity()
        lin = (now[..., :2] - prev[..., :2]).norm(dim=-1).max() / DT
        yaw = (now[..., 2] - prev[..., 2]).abs().max() / DT
        worst = torch.maximum(worst, torch.stack([lin, yaw]))
        prev = now
    assert worst.tolist() == pytest.approx([1.0, 2.0], rel=1e-9)  # reached, never beyond


@pytest.mark.parametrize("freq", [2.0, 3.5])
def test_sway_oscillates_at_its_frequency(freq):
    """Both robots given the same phase: the payload sways sideways without turning; its
    lateral velocity's spectrum peaks at the sway frequency, with the step-mean amplitude
    A·sinc(f Δt)."""
    sim = _sim(LocomotionParams(sway=0.1, sway_freq=freq), 4, seed=4)
    phases = sim.loco_phase.clone()
    assert bool((phases.abs() <= math.pi).all()) and len(set(phases.flatten().tolist())) == 8
    sim.loco_phase[:, 1] = sim.loco_phase[:, 0]
    _far(sim)
    twists, _, _ = _run(sim, torch.zeros(4, 5, dtype=torch.float64), 100)
    assert float(twists[..., 2].abs().max()) < 1e-12  # no turn
    spectrum = torch.fft.rfft(twists[:, :, 1], dim=0).abs()  # (51, envs)
    freqs = torch.fft.rfftfreq(100, d=DT)
    assert freqs[spectrum.argmax(0)].tolist() == [freq] * 4
    amplitude = 2 * spectrum.max(0).values / 100
    expect = 0.1 * math.sin(math.pi * freq * DT) / (math.pi * freq * DT)
    assert amplitude.tolist() == pytest.approx([expect] * 4, rel=1e-6)


def test_bias_and_yaw_scale_error_act_per_episode():
    sim = _sim(LocomotionParams(bias=(0.05, 0.0, 0.0), yaw_scale_error=0.1), 512, seed=7)
    bias, yaw = sim.loco_bias.clone(), sim.loco_yaw_error.clone()
    assert float(bias[..., 0].std()) == pytest.approx(0.05, rel=0.1)
    assert not bool(bias[..., 1:].any()) and float(yaw.std()) == pytest.approx(0.1, rel=0.1)
    assert float(yaw.abs().max()) <= 0.3 + 1e-12  # truncated at 3 std
    _far(sim)
    z = torch.zeros(512, 5, dtype=torch.float64)
    z[:, 3:5] = 0.5
    _, rates, lag = _run(sim, z, 3)
    torch.testing.assert_close(rates[-1], 0.5 * (1 + yaw), rtol=0, atol=1e-12)
    torch.testing.assert_close(lag[-1, ..., 0], bias[..., 0], rtol=0, atol=1e-12)


def test_randomisation_stays_in_range_and_follows_the_seed():
    p = dataclasses.replace(preset("go1_rough"), randomize=0.25)
    sim = _sim(p, 512, seed=11)
    nominal = torch.tensor(p.step_vector(), dtype=torch.float64)
    on = nominal > 0
    factor = sim.loco_params[..., on] / nominal[on]
    assert float(factor.min()) >= 0.75 - 1e-12 and float(factor.max()) <= 1.25 + 1e-12
    assert float(factor.min()) < 0.76 and float(factor.max()) > 1.24  # the range is used
    assert not torch.equal(sim.loco_params[:, 0], sim.loco_params[:, 1])  # per robot
    assert not bool(sim.loco_params[..., ~on].any())
    again = _sim(p, 512, seed=11)
    other = _sim(p, 512, seed=12)
    for name in LOCOMOTION_FIELDS:
        assert torch.equal(getattr(sim, name), getattr(again, name)), name
    assert not torch.equal(sim.loco_params, other.loco_params)
    assert len(STEP_PARAMS) == N_STEP_PARAMS == sim.loco_params.shape[-1]


def test_a_new_episode_draws_new_parameters():
    params = SimParams(locomotion=preset("go1"), time_limit=0.3)
    sim = DQCTSim(POOL, 4, params, seed=0, dtype=torch.float64, kernel="torch")
    sim.reset(seed=0)
    first = sim.loco_params.clone()
    z = torch.zeros(4, 5, dtype=torch.float64)
    for _ in range(3):
        *_, info = sim.step(z)
    assert "final_state" in info and bool((sim.steps == 0).all())
    assert not bool((sim.loco_params == first).any()) and not bool(sim.loco_vel.any())


# ---------------------------------------------------------------------- the simulator
def test_the_link_stays_rigid_and_the_twist_is_the_fit_of_the_robots():
    """Robots with different lags (randomised) pull differently; the payload moves by the
    least-squares twist of their executed velocities (no noise or sway: the lag state),
    the headings by their yaw rates, and the link keeps its length."""
    p = LocomotionParams(tau=(0.3, 0.4, 0.2), accel_max=(1.5, 3.0), drift=(0.05,) * 3,
                         drift_tau=1.0, bias=(0.03,) * 3, yaw_scale_error=0.05, randomize=0.3)
    sim = _sim(p, 32, seed=3, kernel="torch")
    g = torch.Generator().manual_seed(0)
    worst = 0.0
    for _ in range(100):
        z = torch.randn(32, 5, generator=g, dtype=torch.float64) * 2 * sim.action_scale
        prev = sim._wrapped().clone()
        _, _, term, trunc, _, info = sim.step(z)
        going = ~(term | trunc)  # (a reset environment's lag state is the new episode's)
        v = sim.robot_velocity()
        twist = payload_twist_from_robots(payload_frame_velocities(prev, v[..., :2]), L)
        expect = integrate(prev, torch.cat([twist, v[..., 2]], -1), DT)
        torch.testing.assert_close(sim.state[going], expect[going], rtol=0, atol=1e-12)
        pos = sim.robot_positions()
        worst = max(worst, float(((pos[:, 0] - pos[:, 1]).norm(dim=-1) - L).abs().max()))
    assert worst <= 1e-9


@pytest.mark.parametrize("kernel", ["torch", "auto"])
def test_state_dict_round_trip_continues_identically(kernel):
    sim = _sim(preset("go1_rough"), 8, seed=1, kernel=kernel)
    g = torch.Generator().manual_seed(3)
    actions = [torch.randn(8, 5, generator=g, dtype=torch.float64) * sim.action_scale
               for _ in range(20)]
    for a in actions[:5]:
        sim.step(a)
    saved = sim.state_dict()
    assert set(LOCOMOTION_FIELDS) <= set(saved)

    def rollout():
        out = []
        for a in actions[5:]:
            o, r, *_ = sim.step(a)
            out += [o, r, sim.state.clone(), sim.robot_velocity()]
        return out

    ref = rollout()
    sim.load_state_dict(saved)
    assert all(torch.equal(x, y) for x, y in zip(ref, rollout()))
    # an active model needs its fields; a negative parameter is refused by name
    with pytest.raises(ValueError, match=r"missing \['loco_bias'\]"):
        sim.load_state_dict({k: v for k, v in saved.items() if k != "loco_bias"})
    bad = {**saved, "loco_params": saved["loco_params"].clone()}
    bad["loco_params"][2, 1, 0] = -0.1
    with pytest.raises(ValueError, match=r"loco_params of environment\(s\) \[2\] is negative"):
        sim.load_state_dict(bad)
    sim.loco_params[5, 0, 3] = -1.0  # edited in place: refused before the step
    with pytest.raises(ValueError, match=r"loco_params of environment\(s\) \[5\]"):
        sim.step(actions[0])
    # an absurd amplitude (a yaw drift of 4.9e5 rad/s, found by tests/test_sim_fuzz.py) is
    # refused too: it drove the lag state past STATE_LIMIT, a state the simulator then refused
    sim.load_state_dict(saved)
    sim.loco_params[1, 0, 10] = 486491.0
    with pytest.raises(ValueError, match=r"loco_params of environment\(s\) \[1\] is negative, "
                       r"NaN, inf or beyond 1e3"):
        sim.step(actions[0])


def test_a_state_saved_before_the_model_loads_into_an_ideal_simulator():
    sim = _sim(LocomotionParams(), 4)
    sim.step(torch.full((4, 5), 0.2, dtype=torch.float64))
    old = {k: v for k, v in sim.state_dict().items() if k not in LOCOMOTION_FIELDS}
    fresh = _sim(LocomotionParams(), 4, seed=9)
    fresh.load_state_dict(old)
    assert torch.equal(fresh.state, sim.state) and not bool(fresh.loco_params.any())
