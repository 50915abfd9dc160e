"""A* with the default robot box against the trotting Go1's (``robot=go1_box | go1_trot``).

For each scenario, the first ``--instances`` standard test instances, the ideal kinematic
world (exact tracking; the simulator's collision test is the body's box):

* ``precheck``: how many of the scenario's 100 stored test maps the geometric pre-check
  (:func:`blct.scenarios.solvability.precheck`) passes for each body (the maps are tagged
  for go1_box);
* ``<body>``: A* planned and tracked with that body (planner footprint, tracker and
  simulator all read it): plan success, success / collision / timeout;
* ``box_plan_in_trot``: A*'s go1_box plans tracked and judged with the go1_trot box —
  what planning with today's box does to a robot that sweeps the trot's extent.

    nice .venv/bin/python bench/robot_footprint_astar.py   # ≈ 1-2 min
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from blct import scenarios
from blct.baselines import AStarConfig, AStarPlanner
from blct.baselines.tracking import PlannedController
from blct.config import SimParams, robot_params
from blct.experiments.evaluate import evaluate
from blct.scenarios.solvability import precheck


def rates(res) -> dict:
    return {"success": float(np.mean(res.success)), "collision": float(np.mean(res.collision)),
            "timeout": float(np.mean(res.timeout)),
            "min_clearance_m": float(np.min(res.min_clearance))
            if res.min_clearance is not None else None}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=list(scenarios.SCENARIOS))
    ap.add_argument("--instances", type=int, default=20)
    ap.add_argument("--out", default="results/physics/robot_footprint_astar.json")
    args = ap.parse_args(argv)
    bodies = {b: robot_params(SimParams(), b) for b in ("go1_box", "go1_trot")}
    out: dict = {"instances": args.instances, "world": "ideal", "results": {}}
    t0 = time.time()
    for sc in args.scenarios:
        every = scenarios.test_set(sc)
        layouts = every[: args.instances]
        entry: dict = {"precheck": {b: int(sum(precheck(lay, p.team)[0] for lay in every))
                                    for b, p in bodies.items()},
                       "precheck_of": len(every)}
        planned = {}
        for b, p in bodies.items():
            planner = AStarPlanner(AStarConfig(), p)
            planner.plan(layouts[0])
            planned[b] = PlannedController(planner, layouts, p)
            res = evaluate(planned[b], sc, p, instances=layouts)
            entry[b] = {"plan_success": float(np.mean([x.success for x in planned[b].plans])),
                        **rates(res)}
        box = planned["go1_box"]
        cross = PlannedController.__new__(PlannedController)
        cross.params, cross.plans, cross.goals = bodies["go1_trot"], box.plans, box.goals
        cross.planning_time = box.planning_time
        from blct.baselines.tracking import PathTracker

        cross.tracker = PathTracker([x.path if x.success else None for x in box.plans],
                                    bodies["go1_trot"])
        entry["box_plan_in_trot"] = rates(evaluate(cross, sc, bodies["go1_trot"],
                                                   instances=layouts))
        out["results"][sc] = entry
        print(sc, json.dumps(entry), flush=True)
    out["wall_time_s"] = time.time() - t0
    Path(args.out).write_text(json.dumps(out, indent=1))
    print("wrote", args.out)


if __name__ == "__main__":
    main()
