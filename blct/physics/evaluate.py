"""Batched evaluation of a method on a fixed test set in the planar MuJoCo world.

:func:`evaluate_method` builds the method exactly as the kinematic evaluations do
(:func:`blct.experiments.methods.method_factory`; the learned ones as the onboard controller, the
planners planning every instance once and tracking with the shared tracker) and runs
one episode per test instance (:func:`blct.worlds.run_episodes` on
:class:`blct.physics.world.PlanarTeams`). ``workers > 1``
splits the instances into chunks run by that many processes (each builds its own
controller and models); ``workers=1`` runs them in this process. A tqdm bar counts
finished episodes (per chunk with processes). :func:`eval_json` writes the outcomes in
the ``eval.json`` form of ``blct.experiments.run_eval.run_evaluation``; planning time (the
controller's wall time, plus the planners' up-front query) goes to ``timing`` as there.

    python -m blct.physics.evaluate --method blct --scenario left \\
        --checkpoint runs/readme/left-detached/checkpoints/best.pt --out /tmp/eval.json
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from blct import scenarios
from blct.physics.model import PlanarParams
from blct.worlds import EvalResult, run_episodes


def assuming(checkpoint: str | Path, preset: str) -> Any:
    """The onboard controller of ``checkpoint`` with its lower level told that the world
    is the locomotion ``preset`` (its lag prediction and tube, :mod:`blct.lower.robust`),
    instead of the world stored in the checkpoint; the policy is unchanged."""
    from blct.controller import evaluate_controller

    return evaluate_controller(checkpoint, fallback="solver", world=preset)


def _run_chunk(job: tuple) -> tuple[EvalResult, dict[str, Any]]:
    """One process's share: build the method on its layouts and run them."""
    import torch

    from blct.experiments.methods import method_factory
    from blct.physics.world import PlanarTeams

    method, scenario, layouts, checkpoint, planar, record, threads, bar, lower_world = job
    torch.set_num_threads(threads)
    make, info = method_factory(method, scenario, layouts, checkpoint, onboard=True,
                                lower_world=lower_world)
    world = PlanarTeams(layouts, info["params"], planar, info["context"])
    result = run_episodes(world, make(), scenario, record=record,
                          progress=None if bar is None else bar.update)
    if "planning_time_s" in info:  # the planners' query, before the episode
        result.planning_time = result.planning_time + np.asarray(info["planning_time_s"])
    keep = {k: v for k, v in info.items()
            if k in ("checkpoint", "context", "mode", "lower_world")}
    keep["plan_success"] = [info["plan_success"]] if "plan_success" in info else []
    return result, keep


def concat(results: Sequence[EvalResult]) -> EvalResult:
    """Chunks' results as one, in order."""
    first = results[0]
    arrays: dict[str, Any] = {f.name: np.concatenate([getattr(r, f.name) for r in results])
              for f in dataclasses.fields(EvalResult)
              if isinstance(getattr(first, f.name), np.ndarray)}
    return dataclasses.replace(first, **arrays,
                               trajectories=[t for r in results for t in r.trajectories],
                               final_states=[t for r in results for t in r.final_states],
                               episode_metrics=[m for r in results for m in r.episode_metrics])


def evaluate_method(method: str, scenario: str, checkpoint: str | Path | None = None,
                    planar: PlanarParams | None = None, instances: int | None = None,
                    split: str = "standard", workers: int = 1, record: bool = False,
                    progress: bool = True, layouts: Sequence[scenarios.Layout] | None = None,
                    lower_world: str | None = None) -> tuple[EvalResult, dict[str, Any]]:
    """``(result, info)`` of ``method`` on ``scenario``'s ``split`` test set (the first
    ``instances`` of it, or ``layouts``) in the planar world ``planar`` (default Go1-like
    actuators). ``lower_world``: a learned method's lower level assumes this locomotion
    preset instead of its checkpoint's (``method_factory(lower_world=...)``; planners
    ignore it). ``info``: checkpoint, wall
    time, workers, the world's parameters."""
    from tqdm import tqdm

    from blct.experiments.methods import METHODS

    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {METHODS}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an int ≥ 1, got {workers!r}")
    planar = planar or PlanarParams()
    if layouts is None:
        layouts = scenarios.test_set(scenario, split=split)
        if instances is not None:
            layouts = layouts[: int(instances)]
    layouts = list(layouts)
    start = time.perf_counter()
    bar = tqdm(total=len(layouts), unit="ep", desc=f"mujoco {scenario}/{method}",
               dynamic_ncols=True, disable=not progress)
    if workers == 1:
        parts = [_run_chunk((method, scenario, layouts, checkpoint, planar, record, 1, bar,
                             lower_world))]
    else:
        from concurrent.futures import ProcessPoolExecutor

        size = math.ceil(len(layouts) / workers)
        chunks = [layouts[i:i + size] for i in range(0, len(layouts), size)]
        jobs = [(method, scenario, c, checkpoint, planar, record, 1, None, lower_world)
                for c in chunks]
        parts = []
        with ProcessPoolExecutor(len(chunks)) as pool:
            for part in pool.map(_run_chunk, jobs):
                parts.append(part)
                bar.update(len(part[0].success))
    bar.close()
    result = concat([p[0] for p in parts])
    info = {**parts[0][1], "workers": workers, "wall_time_s": time.perf_counter() - start,
            "world": "mujoco_planar", "planar": dataclasses.asdict(planar)}
    plan = [x for p in parts for x in p[1].pop("plan_success")]
    info.pop("plan_success", None)
    if plan:
        sizes = [len(p[0].success) for p in parts]
        info["plan_success"] = float(np.average(plan, weights=sizes))
    return result, info


def eval_json(result: EvalResult, method: str, info: dict[str, Any]) -> dict[str, Any]:
    """The ``eval.json`` form (``blct.experiments.run_eval.run_evaluation``) of a planar evaluation,
    with the world, the method and the timing beside the outcomes."""
    summary = result.summary()
    timing_keys = ("planning_time_per_decision_s", "planning_time_per_episode_s")
    return {
        "scenario": result.scenario, "method": method, "world": "mujoco_planar",
        **{k: v for k, v in summary.items() if k not in timing_keys},
        "per_instance": {
            "success": result.success.tolist(), "collision": result.collision.tolist(),
            "timeout": result.timeout.tolist(),
            "execution_time_s": np.round(result.execution_time, 4).tolist(),
            "path_length_m": np.round(result.path_length, 4).tolist(),
            "min_clearance_m": [] if result.min_clearance is None
            else np.round(result.min_clearance, 4).tolist(),
            "solvable": result.solvable.tolist()},
        "timing": {"threads": 1, **{k: summary[k] for k in timing_keys},
                   "per_instance": {"planning_time_s": np.round(result.planning_time, 6
                                                                ).tolist(),
                                    "decisions": result.decisions.astype(int).tolist()}},
        "info": {k: v for k, v in info.items()},
    }


def main(argv: list[str] | None = None) -> int:
    """``python -m blct.physics.evaluate``: one method on one test set, eval.json out."""
    from blct.experiments.methods import METHODS
    from blct.experiments.run_eval import write_json
    from blct.physics.model import ACTUATORS

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--method", required=True, choices=METHODS)
    ap.add_argument("--scenario", required=True, choices=scenarios.SCENARIOS)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--split", default="standard", choices=scenarios.SPLITS)
    ap.add_argument("--instances", type=int, default=None)
    ap.add_argument("--actuators", default="go1", choices=sorted(ACTUATORS))
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--lower-world", default=None,
                    help="locomotion preset a learned lower level assumes (default: the "
                    "checkpoint's)")
    ap.add_argument("--out", default=None, help="eval.json path (default: print only)")
    args = ap.parse_args(argv)
    result, info = evaluate_method(args.method, args.scenario, args.checkpoint,
                                   PlanarParams.preset(args.actuators), args.instances,
                                   args.split, args.workers,
                                   lower_world=args.lower_world)
    s = result.summary()
    told = f", lower level assumes {args.lower_world}" if args.lower_world else ""
    print(f"{args.scenario}/{args.method} [{args.actuators} actuators{told}]: success "
          f"{s['success_rate']:.3f}"
          f" collision {s['collision_rate']:.3f} timeout {s['timeout_rate']:.3f} "
          f"({info['wall_time_s']:.1f} s, {int(result.decisions.sum())} control steps)")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        write_json(Path(args.out), eval_json(result, args.method, info))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    raise SystemExit(main())
