"""How a walking Go1 (MuJoCo, this project's trot controller) tracks body-velocity commands.

Measures, at the team's 10 Hz, the quantities of the kinematic world's locomotion model
(:mod:`blct.model.locomotion`) so that its presets can be set from the walking level: per-axis
first-order lag τ (with and without a fitted acceleration limit), the yaw-rate scale
error, bias, drift, white noise, the gait's lateral sway (amplitude, frequency), foot slip,
falls, the throughput, and the trot's stress waves (v_x 0.8 with a ±0.4 m/s lateral or a
±1 rad/s yaw square wave flipping every 0.5 s, 60 s each: falls, tilt, the largest swept
twist, the error against the rate-limited command). Writes
``results/physics/walking_tracking.json`` and a plot ``results/physics/walking_tracking.png``,
and prints the comparison with the ``go1`` and ``go1_rough`` presets.

    nice .venv/bin/python bench/walking_tracking.py            # ≈ 2–3 min on a free core
    nice .venv/bin/python bench/walking_tracking.py --quick    # shorter runs, a smoke check
    nice .venv/bin/python bench/walking_tracking.py --team 20  # + the team with the payload

``--team N`` adds the same fits for the robots of the walking team (two Go1s, the payload
on ball joints) on the first N instances of a test set (``--team-scenario``, left) under
``--team-run``: a trained run folder (default BLCT's ``runs/readme/left-detached``, through
the onboard controller) or ``astar`` / ``rrtstar`` (the planner and the shared tracker, as
the walking Table I runs them; no checkpoint needed): each robot's own-frame command
against the velocity it executed, per decision step, pooled over robots and episodes
(each episode's fit runs on its own sequence; the figures are means over episodes).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from blct.model.locomotion import PRESETS
from blct.physics.walking import tracking
from blct.physics.walking.model import single_robot_spec
from blct.physics.walking.world import WalkingWorld

AXES = ("vx", "vy", "wz")
LIMITS = np.array([0.8, 0.4, 1.0])  # the team's velocity box (blct.config.TeamParams)
DT = 0.1


def step_commands(axis: int, amplitudes: list[float], hold: float = 4.0,
                  rest: float = 3.0) -> np.ndarray:
    """Steps on one axis from rest: 1 s still, then per amplitude ``hold`` s at +a,
    ``rest`` s at 0, ``hold`` s at −a, ``rest`` s at 0."""
    seq = [np.zeros(round(1.0 / DT))]
    for a in amplitudes:
        for sign in (1.0, -1.0):
            seq += [np.full(round(hold / DT), sign * a), np.zeros(round(rest / DT))]
    c = np.zeros((sum(len(s) for s in seq), 3))
    c[:, axis] = np.concatenate(seq)
    return c


def random_commands(rng: np.random.Generator, duration: float) -> np.ndarray:
    """Piecewise-constant commands in the team's box, each held U[1, 3] s."""
    out = []
    while len(out) * DT < duration:
        c = rng.uniform(-1, 1, 3) * LIMITS
        out += [c] * round(rng.uniform(1.0, 3.0) / DT)
    return np.array(out[: round(duration / DT)])


def steady_ratio(rec: tracking.Recording, axis: int, settle: float = 1.5) -> float:
    """Executed / commanded over the settled part of each constant, non-zero hold."""
    c, e = rec.command[:, axis], rec.executed[:, axis]
    num = den = 0.0
    start = 0
    for i in range(1, len(c) + 1):
        if i == len(c) or c[i] != c[start]:
            s = start + round(settle / DT)
            if c[start] != 0 and s < i:
                num += float(np.sum(e[s:i] * c[start]))
                den += float(np.sum(c[s:i] ** 2))
            start = i
    return num / den if den else math.nan


def summarise(rec: tracking.Recording) -> dict:
    """Falls, the trunk's range and the stance slip of a recording."""
    return {"min_height_m": float(rec.height.min()), "max_tilt_rad": float(rec.tilt.max()),
            "fell": bool(rec.height.min() < 0.15 or rec.tilt.max() > 0.8),
            "stance_slip_mean_m_s": float(rec.slip[rec.slip > 0].mean())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short runs (smoke check)")
    ap.add_argument("--out", default="results/physics/walking_tracking.json")
    ap.add_argument("--seeds", type=int, default=3, help="random command sequences")
    ap.add_argument("--team", type=int, default=0,
                    help="also fit the team's robots on this many left-turn instances")
    ap.add_argument("--team-run", default="runs/readme/left-detached",
                    help="a run folder, or astar / rrtstar (planner + shared tracker)")
    ap.add_argument("--team-scenario", default="left")
    args = ap.parse_args()
    rand_len = 20.0 if args.quick else 60.0
    seeds = 1 if args.quick else args.seeds
    amps = ([[0.5], [0.3], [0.8]] if args.quick
            else [[0.3, 0.5, 0.8], [0.2, 0.4], [0.5, 1.0]])

    world = WalkingWorld(single_robot_spec().compile())
    gait_freq = 1.0 / world.params.gait.period
    out: dict = {"protocol": {
        "dt": DT, "control_dt": world.control_dt, "physics_dt": world.model.opt.timestep,
        "step_amplitudes": dict(zip(AXES, amps)), "random_seconds_per_seed": rand_len,
        "random_seeds": seeds, "team_box": LIMITS.tolist(),
        "trot": dataclasses.asdict(world.params)}}
    wall = sim = 0.0
    steps, fits = {}, {}
    for axis, name in enumerate(AXES):
        world.reset()
        t0 = time.perf_counter()
        rec = tracking.record(world, step_commands(axis, amps[axis]))
        wall += time.perf_counter() - t0
        sim += len(rec.command) * DT
        lag = tracking.fit_lag(rec.command[:, axis], rec.executed[:, axis], DT)
        lag_a = tracking.fit_lag(rec.command[:, axis], rec.executed[:, axis], DT, True)
        fits[name] = lag_a
        cross = [float(np.sqrt(np.mean(rec.executed[:, k] ** 2))) for k in range(3) if k != axis]
        steps[name] = {"tau_s": lag.tau, "rms": lag.rms,
                       "tau_with_accel_s": lag_a.tau, "accel_limit": lag_a.accel,
                       "rms_with_accel": lag_a.rms,
                       "steady_ratio": steady_ratio(rec, axis),
                       "cross_axis_rms": cross, **summarise(rec)}
        steps[name]["_rec"] = rec
    out["steps"] = {k: {kk: vv for kk, vv in v.items() if kk != "_rec"} for k, v in steps.items()}

    rand: dict = {n: {"tau_s": [], "tau_with_accel_s": [], "accel_limit": [], "bias": [],
                      "drift": [], "sway": [], "noise": [], "steady_ratio": []} for n in AXES}
    rand_runs = []
    for seed in range(seeds):
        world.reset()
        cmds = random_commands(np.random.default_rng(seed), rand_len)
        t0 = time.perf_counter()
        rec = tracking.record(world, cmds)
        wall += time.perf_counter() - t0
        sim += len(cmds) * DT
        rand_runs.append({"seed": seed, **summarise(rec)})
        for axis, name in enumerate(AXES):
            _append_fit(rand[name], rec.command[:, axis], rec.executed[:, axis], gait_freq)
            rand[name]["steady_ratio"].append(steady_ratio(rec, axis))
        if seed == 0:
            rand0 = rec
    out["random"] = {n: {k: (float(np.mean(v)) if v else None) for k, v in r.items()}
                     for n, r in rand.items()}
    out["random_runs"] = rand_runs

    # sway at a constant forward command, at the control rate
    world.reset()
    cmds = np.tile([0.5, 0.0, 0.0], (round(12.0 / DT), 1))
    rec = tracking.record(world, cmds)
    fine = rec.fine_lateral[round(2.0 / rec.fine_dt):]
    f, amp = tracking.dominant_frequency(fine, rec.fine_dt)
    coarse = rec.executed[round(2.0 / DT):, 1]
    fc, ampc = tracking.dominant_frequency(coarse, DT)
    out["sway_at_0.5"] = {"lateral_freq_hz": f, "lateral_amp_m_s": amp,
                          "lateral_std_control_rate": float(fine.std()),
                          "lateral_std_10hz": float(coarse.std()),
                          "freq_10hz": fc, "amp_10hz": ampc,
                          "forward_mean": float(rec.executed[20:, 0].mean()),
                          "forward_std_10hz": float(rec.executed[20:, 0].std())}
    out["stress"], stress_recs = stress_waves(world, 10.0 if args.quick else 60.0)
    out["throughput"] = {"sim_seconds_per_wall_second": sim / wall,
                         "control_steps_per_second_10hz": sim / wall / DT,
                         "note": "one robot, one process, shared 2-core CPU, tracking "
                                 "bookkeeping (contact scan) included"}
    if args.team:
        out["team"] = team_tracking(args.team, args.team_run, gait_freq, args.team_scenario)
    out["presets"] = {n: dataclasses.asdict(PRESETS[n]) for n in ("go1", "go1_rough")}

    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2, default=float) + "\n")
    print(json.dumps({k: out[k] for k in ("steps", "random", "sway_at_0.5", "stress",
                                          "throughput", "team") if k in out},
                     indent=1, default=float))
    _plot(path.with_suffix(".png"), steps, fits, rand0, stress_recs)
    print("wrote", path)


def _append_fit(r: dict, command: np.ndarray, executed: np.ndarray, gait_freq: float) -> None:
    """Append one axis's fits to ``r``: the lag alone, the lag with an acceleration limit,
    and the residual of the latter split into bias, drift, sway and noise."""
    lag = tracking.fit_lag(command, executed, DT)
    lag_a = tracking.fit_lag(command, executed, DT, True)
    res = tracking.decompose(
        executed - tracking.lag_response(command, lag_a.tau, lag_a.accel, DT), DT, gait_freq)
    r["tau_s"].append(lag.tau)
    r["tau_with_accel_s"].append(lag_a.tau)
    r["accel_limit"].append(lag_a.accel)
    for key in ("bias", "drift", "sway", "noise"):
        r[key].append(getattr(res, key))


STRESS = {"vy": (1, 0.4), "wz": (2, 1.0)}  # axis, amplitude of the square waves


def stress_waves(world: WalkingWorld, duration: float) -> tuple[dict, dict]:
    """The trot's stress test (as ``tests/test_walking_trot.py``): v_x 0.8 with a square
    wave on v_y or ω flipping every 0.5 s, faster than the trot's rate limit lets it
    follow. Per wave: whether it fell (and when), the trunk's range, the mean executed
    v_x, the largest swept twist, and the mean |error| per axis against the command and
    against what the trot's saturation and rate limit make of it (after the first
    second). Returns the figures and the recordings (for the plot)."""
    p = world.params
    out, recs = {}, {}
    for name, (axis, amp) in STRESS.items():
        world.reset()
        cmds = tracking.square_wave(axis, amp, 0.5, duration, forward=0.8, dt=DT)
        rec = tracking.record(world, cmds, DT)
        ref = tracking.rate_limited(cmds, p.accel_limit, p.vel_limits, world.control_dt, DT)
        fell = np.nonzero((rec.height < 0.15) | (rec.tilt > 0.8))[0]
        upto = int(fell[0]) if len(fell) else len(cmds)
        settled = slice(round(1.0 / DT), upto)
        out[name] = {"seconds": duration, "half_period_s": 0.5, "amplitude": amp,
                     "forward": 0.8, **summarise(rec),
                     "fell_at_s": float(fell[0] * DT) if len(fell) else None,
                     "mean_vx": float(rec.executed[settled, 0].mean()),
                     "max_swept": rec.swept[:upto].max(0).tolist(),
                     "mean_abs_error_vs_command": np.abs(
                         rec.executed - cmds)[settled].mean(0).tolist(),
                     "mean_abs_error_vs_rate_limited": np.abs(
                         rec.executed - ref)[settled].mean(0).tolist()}
        recs[name] = (rec, ref)
    return out, recs


def team_tracking(count: int, run: str, gait_freq: float, scenario: str = "left") -> dict:
    """Lag fits and residuals of the walking team's robots under a trained controller
    (``run`` a run folder) or a planner and the shared tracker (``astar`` / ``rrtstar``)."""
    from blct.physics.walking.episodes import WalkingTeams, walk
    from blct.physics.walking.team import WalkingTeam
    from blct.scenarios import test_set
    from blct.worlds import TeamDecisions

    planner = run in ("astar", "rrtstar")
    if planner:
        import torch

        from blct.physics.walking.table import planned_controller

        torch.set_num_threads(1)
    else:
        from blct.controller import Controller

        ctrl = Controller.load(run, fallback="solver")
    per: dict = {n: {"tau_s": [], "tau_with_accel_s": [], "accel_limit": [], "bias": [],
                     "drift": [], "sway": [], "noise": []} for n in AXES}
    outcomes, tilts = [], []
    for lay in test_set(scenario)[:count]:
        team = WalkingTeam(lay.walls, lay.start)
        controller: Any
        if planner:
            controller = planned_controller(run, lay)[0]
        else:
            ctrl.set_map(lay)
            ctrl.reset()
            controller = TeamDecisions([ctrl])
        trace: list[dict] = []
        world = WalkingTeams([team], np.asarray(lay.goal, dtype=float)[None], traces=[trace])
        (res,), _ = walk(world, controller)
        outcomes.append(res.outcome)
        tilts.append(res.max_tilt)
        if len(trace) < 20:
            continue  # too short to fit
        cmd = np.array([s["command"] for s in trace])  # (T, 2, 3)
        vel = np.array([s["velocity"] for s in trace])
        for k in range(2):
            for axis, name in enumerate(AXES):
                _append_fit(per[name], cmd[:, k, axis], vel[:, k, axis], gait_freq)
    fitted = {n: {k: float(np.median(v)) if k == "accel_limit" else float(np.mean(v))
                  for k, v in r.items() if v} for n, r in per.items()}
    return {"run": run, "scenario": scenario, "instances": count, "outcomes": outcomes,
            "max_tilt_rad": tilts,
            "robot_sequences_fitted": len(per["vx"]["tau_s"]), "fits": fitted,
            "note": "per robot and episode; accel_limit is the median, the rest means. "
                    "Episodes are 3-7 s, so drift (a 2 s window) is poorly resolved"}


def _plot(path: Path, steps: dict, fits: dict, rand0: tracking.Recording,
          stress: dict) -> None:
    """Step responses (measured, fitted lag) per axis, a slice of a random run, and the
    first 10 s of the stress waves."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(3, 3, figsize=(13, 9))
    for axis, name in enumerate(AXES):
        rec, fit = steps[name]["_rec"], fits[name]
        t = np.arange(len(rec.command)) * DT
        ax = axs[0, axis]
        ax.plot(t, rec.command[:, axis], "k--", lw=1, label="command")
        ax.plot(t, rec.executed[:, axis], lw=1, label="walking Go1 (10 Hz)")
        ax.plot(t, tracking.lag_response(rec.command[:, axis], fit.tau, fit.accel, DT),
                lw=1, label=f"lag τ={fit.tau:.2f} s, a≤{fit.accel:g}")
        ax.set_title(f"step response {name}")
        ax.set_xlabel("s")
        ax.legend(fontsize=7)
        ax = axs[1, axis]
        n = min(len(rand0.command), round(30 / DT))
        t = np.arange(n) * DT
        ax.plot(t, rand0.command[:n, axis], "k--", lw=1)
        ax.plot(t, rand0.executed[:n, axis], lw=1)
        ax.set_title(f"random commands {name} (seed 0)")
        ax.set_xlabel("s")
    for col, (name, (axis, amp)) in enumerate(STRESS.items()):
        rec, ref = stress[name]
        n = min(len(rec.command), round(10 / DT))
        t = np.arange(n) * DT
        ax = axs[2, col]
        ax.plot(t, rec.command[:n, axis], "k--", lw=1, label="command")
        ax.plot(t, ref[:n, axis], "k:", lw=1, label="after the trot's rate limit")
        ax.plot(t, rec.executed[:n, axis], lw=1, label=f"executed {name}")
        ax.plot(t, rec.executed[:n, 0], lw=1, label="executed vx")
        ax.set_title(f"stress: vx 0.8, {name} ±{amp:g} flipping every 0.5 s")
        ax.set_xlabel("s")
        ax.legend(fontsize=7)
    axs[2, 2].axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=90)


if __name__ == "__main__":
    main()
