"""The share of relaxed (infeasible) lower-level QPs with the command-rate rows
(``sim.lower.rate_rows``) on and off, in the walking-calibrated kinematic world
(``locomotion=go1_walking``, its noise, drift, bias and sway on), under a scripted driver:
no trained policy, the desired command is the observation's geodesic-descent direction at
full forward speed plus ``--noise`` · N(0, 1) · the command limits (a "random policy"
with a goal), through the QP (native layer, as training and evaluation solve it).

Per configuration and scenario: QP solves, relaxed share, episodes ended by collision,
by success, the smallest clearance, and how far a robot's own-frame command (v_x, v_y, ω)
jumps between decisions (99th percentile and maximum; the walker fell where it reversed).
Configurations: today's lower level (``walls_per_body`` 2), the same with 6 walls' worth
of witness rows (what the rate rows need, ``blct.config.RATE_ROWS_WALLS``) and the rate
rows with either braking-aware barrier (``lower.rate_barrier``: proportional, stopping);
all from the same seeds.

    .venv/bin/python bench/rate_rows_relaxed.py                       # 3 scenarios, 32 × 150
    .venv/bin/python bench/rate_rows_relaxed.py --steps 300 --configs proportional stopping
    .venv/bin/python bench/rate_rows_relaxed.py --instances 16 --steps 100 --scenarios left
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math

import torch

from bilevel import QPLayer
from blct import scenarios
from blct.config import LowerParams, SimParams
from blct.lower.qp import DQCTLowerLevel
from blct.lower.robust import barrier_rate
from blct.model.kinematics import robot_frame_velocities
from blct.model.locomotion import preset
from blct.sim import observation as obs_layout
from blct.sim.simulator import DQCTSim


def run(params: SimParams, scenario: str, instances: int, steps: int, noise: float,
        seed: int) -> dict[str, float]:
    layouts = scenarios.test_set(scenario)[:instances]
    sim = DQCTSim(scenarios.stack(layouts), len(layouts), params, seed=seed,
                  fixed_assignment=True)
    obs, ctx = sim.reset(seed=seed)
    builder, layer = DQCTLowerLevel(params, torch.float32), QPLayer("native", "detached")
    g = torch.Generator().manual_seed(seed)
    scale = sim.action_scale
    out = {"solves": 0, "relaxed": 0, "failed": 0, "collisions": 0, "successes": 0,
           "min_clearance": math.inf}
    L = params.team.link_length
    jumps = []  # |change| of each robot's own-frame command (v_x, v_y, ω) between decisions
    last = None
    for _ in range(steps):
        y = torch.zeros(len(layouts), 5)
        y[:, :2] = obs[:, obs_layout.DESCENT] * params.team.vx_max
        y = y + noise * torch.randn(y.shape, generator=g) * scale
        z, info = layer(builder(y, ctx))
        out["solves"] += len(layouts)
        out["relaxed"] += int((info.status == 1).sum())
        out["failed"] += int((info.status == 2).sum())
        told = sim.saturate(z)  # what the robots are told (a failed solve's z is scaled)
        own = torch.cat([robot_frame_velocities(sim._wrapped(), told, L), told[:, 3:5, None]],
                        -1)
        if last is not None:
            jumps.append((own - last).abs().flatten(0, 1))
        obs, _, term, trunc, ctx, step_info = sim.step(z)
        last = torch.where((term | trunc)[:, None, None], torch.zeros_like(own), own)
        m = step_info.get("episode_metrics")
        if m is not None:
            ended = term | trunc
            out["collisions"] += int((m["collision"].bool() & ended).sum())
            out["successes"] += int((m["success"].bool() & ended).sum())
        out["min_clearance"] = min(out["min_clearance"], float(sim.clearance().min()))
    out["relaxed_share"] = out["relaxed"] / out["solves"]
    j = torch.cat(jumps)
    out["command_jump_p99"] = torch.quantile(j, 0.99, dim=0).tolist()
    out["command_jump_max"] = j.amax(0).tolist()
    return out


def fmt(v: list[float]) -> str:
    return "/".join(f"{x:.2f}" for x in v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", nargs="+", default=["left", "forward", "right"])
    ap.add_argument("--instances", type=int, default=32)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--noise", type=float, default=0.3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--configs", nargs="+", default=["plain-K2", "plain-K6", "proportional",
                                                     "stopping"],
                    choices=["plain-K2", "plain-K6", "proportional", "stopping"],
                    help="lower levels: today's without rate rows (2 or 6 walls per body), "
                         "rate rows with the proportional or the stopping barrier")
    ap.add_argument("--stop-share", type=float, default=LowerParams().stop_share,
                    help="lower.stop_share of the stopping barrier")
    args = ap.parse_args()
    base = SimParams(locomotion=preset("go1_walking"))
    rows = {}
    configs = {"plain-K2": (False, 2, "stopping"), "plain-K6": (False, 6, "stopping"),
               "proportional": (True, 6, "proportional"), "stopping": (True, 6, "stopping")}
    for name in args.configs:
        on, walls, barrier = configs[name]
        p = dataclasses.replace(base, lower=dataclasses.replace(
            base.lower, rate_rows=on, walls_per_body=walls, rate_barrier=barrier,
            stop_share=args.stop_share))
        for s in args.scenarios:
            r = run(p, s, args.instances, args.steps, args.noise, args.seed)
            rows[f"{name} {s}"] = r
            print(f"{name:20s} {s:8s} alpha={barrier_rate(p):.3f} solves={r['solves']} "
                  f"relaxed={r['relaxed']} ({100 * r['relaxed_share']:.2f} %) "
                  f"failed={r['failed']} collisions={r['collisions']} "
                  f"successes={r['successes']} min_clearance={r['min_clearance']:.3f} m "
                  f"command jump p99 {fmt(r['command_jump_p99'])} "
                  f"max {fmt(r['command_jump_max'])}",
                  flush=True)
    print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
