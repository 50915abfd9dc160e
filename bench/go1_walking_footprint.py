"""The walking Go1's swept footprint (``--measure``), and the kinematic go1_walking world
judged with a wider robot box than the team plans with.

``--measure`` (issue 26, item 2) walks one Go1 of the walking team (its trot carrying half
the payload, the team's PD gains and timestep) and records, at every 10 ms control tick,
how far its collision geoms reach from the trunk in its heading frame
(:mod:`blct.physics.walking.footprint`): under each of the 26 non-zero corners, edge
midpoints and face centres of the velocity box (±0.8, ±0.4, ±1.0) held ``--hold`` s from
a standing start, and under ``--random-seqs`` random piecewise-constant command sequences
in the box (held U[1, 3] s each, ``--random-seconds`` s each, as
``bench/walking_tracking.py``).
It writes the quantiles of the centred box that contains the reach (``--measure-out``,
default ``results/physics/go1_footprint.json``); ``configs/dqct/robot/go1_trot.yaml`` is its
p99 over both protocols, rounded up to the centimetre::

    nice .venv/bin/python bench/go1_walking_footprint.py --measure   # ≈ 1 min

Without ``--measure``, the after-the-fact check of recorded kinematic episodes:

A trotting Go1's feet leave the 0.65 × 0.30 m robot box sideways (docs/physics.md: outside
±0.15 m 89 % of the time, 95th percentile ±0.197 m). The simulator's collision test reads
the same ``SimParams.team`` as the lower level and the observations, so
``sim.team.robot_width=0.40`` would change what the controllers see and plan with, not only
the check. This script leaves the episodes as they are (the controllers plan with 0.30 m)
and checks each recorded pose afterwards with robot boxes ``--widths`` wide: an episode
whose wide box first touches a wall at step n is a collision at n, exactly what a check-only
wider box in the simulator would report (the episode is the same up to that step).

    nice .venv/bin/python bench/go1_walking_footprint.py  # results/robustness/go1_walking/

Beside each kinematic outcome it keeps the walking world's outcome of the same instance
(``results/compare/mujoco_walking/per_instance/<scenario>-<method>.json``) and reports how
often they agree.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from blct import scenarios
from blct.config import world_params
from blct.experiments.evaluate import evaluate
from blct.experiments.methods import method_factory
from blct.model.geometry import any_overlap
from blct.model.kinematics import team_boxes

#: the walking world's per-instance outcomes (relative to the working directory, the root)
WALKING = "results/compare/mujoco_walking/per_instance"
CHECKPOINTS = {"blct": "runs/readme/{s}-detached/checkpoints/best.pt",
               "rl": "runs/readme/{s}-none/checkpoints/best.pt"}


def wide_hits(states: np.ndarray, walls: torch.Tensor, mask: torch.Tensor, team) -> np.ndarray:
    """Per pose ``(T,)``: whether a robot box of ``team`` overlaps a wall."""
    st = torch.as_tensor(states, dtype=torch.float64)
    bodies = team_boxes(st, team)[:, 1:]  # the two robots (the payload is unchanged)
    T = st.shape[0]
    return any_overlap(bodies, walls[None].expand(T, -1, -1),
                       mask[None].expand(T, -1)).numpy()


def outcome(success: bool, collision: bool) -> str:
    return "success" if success else "collision" if collision else "timeout"


#: the velocity box (blct.config.TeamParams: v_x, v_y, ω)
BOX = np.array([0.8, 0.4, 1.0])


def box_points() -> list[tuple[float, float, float]]:
    """The 26 non-zero points of {−1, 0, 1}³ scaled by the velocity box: its 8 corners,
    12 edge midpoints and 6 face centres."""
    return [tuple(float(v) for v in np.array(k) * BOX)
            for k in itertools.product((-1, 0, 1), repeat=3) if any(k)]


def random_commands(rng: np.random.Generator, duration: float, dt: float = 0.1) -> np.ndarray:
    """Piecewise-constant commands in the velocity box, each held U[1, 3] s (the random
    protocol of ``bench/walking_tracking.py``)."""
    out: list[np.ndarray] = []
    while len(out) * dt < duration:
        c = rng.uniform(-1, 1, 3) * BOX
        out += [c] * round(rng.uniform(1.0, 3.0) / dt)
    return np.array(out[: round(duration / dt)])


def measure(args: argparse.Namespace) -> dict:
    """The swept footprint of one walking Go1 (see the module docstring)."""
    from blct.physics.walking import footprint
    from blct.physics.walking.model import single_robot_spec
    from blct.physics.walking.team import TeamWorldParams
    from blct.physics.walking.trot import TrotParams
    from blct.physics.walking.world import WalkingWorld

    p = TeamWorldParams()
    trot = TrotParams(support_mass=TrotParams().support_mass + p.payload_mass / 2,
                      kp=p.pd.kp)  # as blct.physics.walking.team.WalkingTeam's robots
    world = WalkingWorld(single_robot_spec(pd=p.pd, timestep=p.timestep).compile(),
                         ("r1_",), trot, p.control_dt)
    t0 = time.time()
    world.reset()
    standing = footprint.support(world, footprint.collision_geoms(world)).tolist()
    steps = round(args.hold / p.decision_dt)
    corners, falls = [], []
    per_point = {}
    for c in box_points():
        world.reset()
        ext, fell = footprint.swept_extent(world, np.tile(c, (steps, 1)), p.decision_dt,
                                           min_height=p.min_height, max_tilt=p.max_tilt)
        corners.append(ext)
        per_point[str(list(c))] = footprint.box_quantiles(ext, (0.99,))["p99"]
        if fell:
            falls.append(list(c))
    rand, rand_falls = [], 0
    for seed in range(args.random_seqs):
        world.reset()
        cmds = random_commands(np.random.default_rng(seed), args.random_seconds)
        ext, fell = footprint.swept_extent(world, cmds, p.decision_dt,
                                           min_height=p.min_height, max_tilt=p.max_tilt)
        rand.append(ext)
        rand_falls += int(fell)
    box_ext, rand_ext = np.vstack(corners), np.vstack(rand)
    both = np.vstack([box_ext, rand_ext])
    q = footprint.box_quantiles(both)
    p99 = q["p99"]
    return {
        "protocol": {"hold_s": args.hold, "box_points": len(corners),
                     "random_seeds": args.random_seqs, "random_seconds": args.random_seconds,
                     "control_dt": world.control_dt, "sides": list(footprint.SIDES),
                     "trot_support_mass": trot.support_mass},
        "standing": dict(zip(footprint.SIDES, standing)),
        "ticks": {"box_points": len(box_ext), "random": len(rand_ext)},
        "falls": {"box_points": falls, "random_sequences": rand_falls},
        "box_points": footprint.box_quantiles(box_ext),
        "random": footprint.box_quantiles(rand_ext),
        "both": q,
        "per_point_p99": per_point,
        "robot": {"robot_length": math.ceil(200 * p99["half_length"] - 1e-9) / 100,
                  "robot_width": math.ceil(200 * p99["half_width"] - 1e-9) / 100,
                  "rule": "2 × the p99 of the reach (both protocols pooled), rounded up "
                          "to the centimetre"},
        "wall_time_s": time.time() - t0}


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=["left", "forward", "right"])
    ap.add_argument("--methods", nargs="+", default=["blct", "rl", "astar"])
    ap.add_argument("--world", default="go1_walking")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--widths", nargs="+", type=float, default=[0.35, 0.40])
    ap.add_argument("--instances", type=int, default=None, help="the first N (a smoke run)")
    ap.add_argument("--walking", default=WALKING, help="the walking world's per-instance files")
    ap.add_argument("--out", default="results/robustness/go1_walking/footprint.json")
    ap.add_argument("--measure", action="store_true",
                    help="measure the walking Go1's swept footprint instead")
    ap.add_argument("--hold", type=float, default=5.0, help="--measure: s per box point")
    ap.add_argument("--random-seconds", type=float, default=60.0)
    ap.add_argument("--random-seqs", type=int, default=3, help="--measure: random sequences")
    ap.add_argument("--measure-out", default="results/physics/go1_footprint.json")
    return ap


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    if args.measure:
        found = measure(args)
        Path(args.measure_out).write_text(json.dumps(found, indent=1))
        for key in ("standing", "falls", "robot"):
            print(key, json.dumps(found[key]))
        for key in ("box_points", "random", "both"):
            print(key, json.dumps({k: {s: round(v, 3) for s, v in d.items()}
                                   for k, d in found[key].items()}))
        print("wrote", args.measure_out)
        return
    out: dict = {"world": args.world, "seeds": args.seeds, "widths": args.widths,
                 "note": "robot boxes widened after the fact; the controllers planned "
                         "with the trained 0.30 m", "results": {}}
    t_start = time.time()
    for sc in args.scenarios:
        layouts = scenarios.test_set(sc)[: args.instances]
        pool = scenarios.stack(layouts)
        for m in args.methods:
            ckpt = CHECKPOINTS[m].format(s=sc) if m in CHECKPOINTS else None
            make, info = method_factory(m, sc, layouts, ckpt)
            p = world_params(info["params"], args.world)
            wide_teams = {w: dataclasses.replace(p.team, robot_width=w) for w in args.widths}
            rows: dict = {"kinematic": [], **{f"width_{w:.2f}": [] for w in args.widths}}
            for seed in args.seeds:
                res = evaluate(make(), sc, p, instances=layouts, record=True,
                               context=info["context"], seed=seed)
                kin = [outcome(bool(s), bool(c)) for s, c in zip(res.success, res.collision)]
                rows["kinematic"].append(kin)
                for w, team in wide_teams.items():
                    wide = []
                    for i, traj in enumerate(res.trajectories):
                        final = res.final_states[i]
                        poses = traj if final is None else np.vstack([traj, final[None]])
                        hit = wide_hits(poses, pool.walls[i], pool.wall_mask[i], team)
                        if w == args.widths[0]:  # the check itself: the trained box agrees
                            own = wide_hits(poses, pool.walls[i], pool.wall_mask[i], p.team)
                            assert own.any() == (kin[i] == "collision"), (sc, m, seed, i)
                        wide.append("collision" if kin[i] == "collision" or hit.any()
                                    else kin[i])
                    rows[f"width_{w:.2f}"].append(wide)
            walk_file = Path(args.walking) / f"{sc}-{m}.json"
            walk = None
            if walk_file.exists():
                rows_w = json.loads(walk_file.read_text())["per_instance"]
                walk = [r["outcome"] for r in rows_w][: len(layouts)]
            entry: dict = {"checkpoint": ckpt, "per_seed": rows, "walking": walk,
                           "summary": {}}
            for key, per_seed in rows.items():
                arr = np.array(per_seed)  # (seeds, I)
                s = {"success": float((arr == "success").mean()),
                     "collision": float((arr == "collision").mean())}
                if walk is not None:
                    w_ok = np.array(walk) == "success"
                    k_ok = arr == "success"
                    s["agreement_success_vs_not"] = float((k_ok == w_ok[None]).mean())
                    s["walking_failures_predicted"] = (
                        float((~k_ok[:, ~w_ok]).mean()) if (~w_ok).any() else float("nan"))
                    s["kinematic_failures_walking_succeeded"] = (
                        float((~k_ok[:, w_ok]).mean()) if w_ok.any() else float("nan"))
                entry["summary"][key] = s
            if walk is not None:
                entry["summary"]["walking"] = {
                    "success": float(np.mean(np.array(walk) == "success")),
                    "collision": float(np.mean(np.array(walk) == "collision")),
                    "fall": float(np.mean(np.array(walk) == "fall"))}
            out["results"].setdefault(sc, {})[m] = entry
            print(sc, m, json.dumps(entry["summary"]), flush=True)
    out["wall_time_s"] = time.time() - t_start
    Path(args.out).write_text(json.dumps(out, indent=1))
    print("wrote", args.out)


if __name__ == "__main__":
    main()
