"""The kinematic go1_walking world, judged with a wider robot box than the team plans with.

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
import json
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
    return ap


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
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
