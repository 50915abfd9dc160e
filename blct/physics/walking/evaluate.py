"""Evaluate a trained method on a scenario's fixed test set in the walking world.

    nice .venv/bin/python -m blct.physics.walking.evaluate runs/readme/left-detached \\
        --scenario left --count 100

One process, one instance after another (each builds its own MuJoCo model with that
instance's walls); the per-instance outcomes (success / collision / fall / timeout,
execution time, path length, planning time, how well the ball joints held, the trunks'
lowest height and largest tilt, the smallest distance of any robot geom or the payload to
a wall and the share of decision steps within 10 cm of one, wall-clock time) and the
summary are rewritten to ``results/physics/walking/<scenario>-<run name>.json`` after
every instance, so an interrupted evaluation keeps what it finished (``--resume`` goes on
from there).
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

from blct.physics.walking.episodes import EpisodeResult, run_episode
from blct.physics.walking.team import TeamWorldParams, WalkingTeam
from blct.scenarios import SPLITS


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Rates over the instances run, times and lengths over the successful ones."""
    n = len(rows)
    if n == 0:
        return {"instances": 0}
    ok = [r for r in rows if r["outcome"] == "success"]
    solv = [r for r in rows if r.get("solvable")]

    def mean(key: str, over: list[dict[str, Any]]) -> float:
        return float(np.mean([r[key] for r in over])) if over else math.nan

    clear = [float(r["min_clearance"]) for r in rows if "min_clearance" in r]
    near = [float(r["near_wall_share"]) for r in rows if "near_wall_share" in r]
    steps = sum(r["steps"] for r in rows)
    wall = sum(r["wall_s"] for r in rows)
    kin = [r for r in rows if r.get("kinematic_success") is not None]
    return {
        "instances": n,
        "success_rate": len(ok) / n,
        "success_rate_solvable": (sum(r["outcome"] == "success" for r in solv) / len(solv)
                                  if solv else math.nan),
        **{f"{o}_rate": sum(r["outcome"] == o for r in rows) / n
           for o in ("collision", "fall", "timeout")},
        "execution_time_s": mean("execution_time", ok),
        "path_length_m": mean("path_length", ok),
        "planning_time_per_episode_s": mean("planning_time", ok),
        "link_error_max_m": max(r["link_error_max"] for r in rows),
        # MuJoCo's smallest robot-geom / payload distance to a wall per episode: its median
        # and minimum over the episodes, and the mean share of decision steps within
        # blct.worlds.NEAR_WALL (NaN for rows written before these were measured)
        "min_clearance_median_m": float(np.median(clear)) if clear else math.nan,
        "min_clearance_min_m": float(np.min(clear)) if clear else math.nan,
        "near_wall_share": float(np.mean(near)) if near else math.nan,
        "control_steps_per_second": steps / wall if wall else math.nan,
        # NaN where no row has the kinematic world's outcome (e.g. the planners)
        "kinematic_agreement": (sum((r["outcome"] == "success") == r["kinematic_success"]
                                    for r in kin) / n if kin else math.nan),
    }


def main(argv: list[str] | None = None) -> None:
    """Command line (module docstring)."""
    from blct.controller import Controller
    from blct.scenarios import test_set

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a run folder (its checkpoint) or checkpoint file")
    ap.add_argument("--scenario", default="left")
    ap.add_argument("--split", default="standard", choices=SPLITS)
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--count", type=int, default=100)
    ap.add_argument("--out", default=None, help="JSON path (default results/physics/"
                                                "walking/<scenario>-<run name>.json)")
    ap.add_argument("--resume", action="store_true", help="skip instances already written")
    ap.add_argument("--fallback", default="solver", choices=("solver", "stop"),
                    help="Controller fallback where its kernel does not certify a solve: "
                         "'solver' (default, as blct.experiments.evaluate's onboard evaluation: "
                         "the training-time solver's relaxed solution) or 'stop'")
    ap.add_argument("--collision", default="all", choices=("all", "body"),
                    help="what counts as a collision (TeamWorldParams.collision)")
    args = ap.parse_args(argv)

    run = Path(args.run)
    out = Path(args.out or f"results/physics/walking/{args.scenario}-{run.name}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    if args.resume and out.is_file():
        rows = json.loads(out.read_text())["per_instance"]
    done = {r["index"] for r in rows}
    kin = _kinematic_success(run)
    layouts = test_set(args.scenario, args.split)
    ctrl = Controller.load(run, fallback=args.fallback)
    params = TeamWorldParams(collision=args.collision)
    for i in range(args.start, min(args.start + args.count, len(layouts))):
        if i in done:
            continue
        lay = layouts[i]
        ctrl.set_map(lay)
        ctrl.reset()
        res: EpisodeResult = run_episode(WalkingTeam(lay.walls, lay.start, params), ctrl,
                                         lay.goal)
        row = {"index": i, "outcome": res.outcome, "solvable": bool(lay.solvable),
               "kinematic_success": None if kin is None else bool(kin[i]),
               **dataclasses.asdict(res)}
        rows.append(row)
        rows.sort(key=lambda r: r["index"])
        _write(out, args, run, rows, params)
        print(f"[{len(rows)}] {args.scenario} #{i}: {res.outcome} t={res.execution_time:.1f}s "
              f"wall={res.wall_s:.1f}s", flush=True)
    print(json.dumps(summary(rows), indent=1))


def _kinematic_success(run: Path) -> list[bool] | None:
    """The run's own (kinematic-world) per-instance success, where its eval.json has it."""
    path = run / "eval.json" if run.is_dir() else run.parent.parent / "eval.json"
    try:
        return list(json.loads(path.read_text())["per_instance"]["success"])
    except (OSError, KeyError, ValueError):
        return None


def _write(out: Path, args: argparse.Namespace, run: Path, rows: list[dict[str, Any]],
           params: TeamWorldParams) -> None:
    doc = {"world": "mujoco-walking (blct.physics.walking)", "run": str(run),
           "scenario": args.scenario, "split": args.split,
           "params": dataclasses.asdict(params), "fallback": args.fallback,
           "written": time.strftime("%Y-%m-%d %H:%M:%S"),
           "summary": summary(rows), "per_instance": rows}
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(doc, indent=1, default=float) + "\n")
    tmp.replace(out)


if __name__ == "__main__":
    main()
