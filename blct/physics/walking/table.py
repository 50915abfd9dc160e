"""The paper's Table I in the walking MuJoCo world (``examples/compare.py --world
mujoco_walking``).

:func:`run_walking_comparison` walks every method over every scenario's test set with two
Go1s carrying the payload (:class:`~blct.physics.walking.episodes.WalkingTeams` through
the one episode loop, :func:`blct.worlds.run_episodes`; 10 Hz, every command from the
measured state and velocities):

* RL and BLCT exactly as :mod:`blct.physics.walking.evaluate` walks them: the onboard
  controller (:class:`blct.controller.Controller`, ``fallback="solver"``) decides from
  each team's measured state and velocities (:class:`blct.worlds.TeamDecisions`);
* A* and RRT* as in the planar world (:func:`blct.experiments.methods.make_planner`, one
  untimed warm-up query, then :class:`~blct.baselines.tracking.PlannedController`: the
  plan followed by the shared tracker through the velocity-limit QP), the tracker reading
  the observation and lower-level context at the measured state
  (:meth:`~blct.physics.walking.episodes.WalkingTeams.observe`: the kinematic simulator's
  ``observe_at`` with the last executed command and the measured velocities, as
  :class:`blct.physics.world.PlanarTeams` offers them).

Outcomes success / collision / fall / timeout (the walking world's rules), execution time,
path length, planning time (the decisions' wall time plus the planners' query) and the
margins: each episode's minimum clearance — the smallest distance of any robot geom or the
payload to a wall, MuJoCo's geometry at every control tick
(:class:`~blct.physics.walking.clearance.WallClearance`) — median and minimum over the
episodes, and the share of decision steps with a geom within 10 cm of a wall.
Writes into ``out``, with the planar table's and :mod:`blct.experiments.compare`'s writers:
``table1.md`` / ``.csv`` / ``.tex`` (the margins a section, rows and a second table),
``fig3_boxplots.png``, ``per_instance/<scenario>-<method>.json``
(:mod:`blct.physics.walking.evaluate`'s rows and ``summary``, rewritten after every
instance, so an interrupted run keeps what it finished; ``resume`` goes on from there),
``gifs/<scenario>-<method>.gif`` (every scenario's test instance 0, rendered by MuJoCo:
:mod:`blct.physics.walking.render`, top-down where no GL context can be made) and
``summary.json``. ``workers`` processes walk the instances in parallel; ``split`` picks
the test split (``standard`` or ``hard``).
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from blct import scenarios
from blct.physics.walking.episodes import WalkingTeams, walk
from blct.physics.walking.team import TeamWorldParams
from blct.worlds import EvalResult, TeamDecisions

WORLD = "mujoco_walking"
#: The GIFs' frame period in control ticks (10: one frame per decision, 10 fps).
FILM_TICKS = 10
_CACHE: dict[tuple, Any] = {}  # per process: controllers and warmed-up planners


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


def _cached(key: tuple, make: Callable[[], Any]) -> Any:
    if key not in _CACHE:
        _CACHE[key] = make()
    return _CACHE[key]


def planned_controller(method: str, layout: scenarios.Layout) -> tuple[Any, float, bool]:
    """``(controller, query_s, planned)``: ``method`` plans ``layout`` (the planner warmed up
    once per process, untimed) and ``controller`` tracks the plan with the shared tracker,
    from the observation at the walking world's measured state (module docstring)."""
    from blct.baselines.tracking import PlannedController
    from blct.experiments.methods import make_planner

    def warm() -> Any:
        planner = make_planner(method)
        planner.plan(layout)  # untimed warm-up, as blct.experiments.methods.method_factory
        return planner

    planned = PlannedController(_cached(("planner", method), warm), [layout])
    return planned, float(planned.planning_time[0]), bool(planned.plans[0].success)


def walk_instance(job: tuple) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """One episode: ``job = (method, index, layout, checkpoint, params, fallback, record)``
    → (:mod:`blct.physics.walking.evaluate`'s per-instance row, and when ``record`` the
    film of it: ``{"qpos": the model's qpos every FILM_TICKS control ticks, "states": the
    measured poses, "dt": the film's period}``)."""
    from blct.experiments.methods import LEARNED

    method, index, lay, checkpoint, params, fallback, record = job
    world = WalkingTeams.on([lay], params, film=FILM_TICKS if record else 0)
    extra: dict[str, Any] = {}
    controller: Any
    if method in LEARNED:
        from blct.controller import Controller

        ctrl = _cached(("controller", str(checkpoint), fallback),
                       lambda: Controller.load(checkpoint, fallback=fallback))
        ctrl.set_map(lay)
        ctrl.reset()
        controller, query = TeamDecisions([ctrl]), 0.0
    else:
        controller, query, ok = planned_controller(method, lay)
        extra = {"plan_success": ok, "query_time": query}
    (res,), result = walk(world, controller, record=record)
    res.planning_time += query
    row = {"index": int(index), "outcome": res.outcome, "solvable": bool(lay.solvable),
           "kinematic_success": None, **dataclasses.asdict(res), **extra}
    if not record or world.film is None:
        return row, None
    dt = FILM_TICKS * world.teams[0].world.control_dt
    return row, {"qpos": world.film[0], "states": result.trajectories[0], "dt": dt}


def as_result(rows: Sequence[dict[str, Any]], scenario: str, solvable: np.ndarray
              ) -> EvalResult:
    """The rows as an :class:`~blct.experiments.evaluate.EvalResult` (a fall is none of
    success, collision, timeout) for the table writers."""
    def col(key: str) -> np.ndarray:
        return np.array([r[key] for r in rows])

    return EvalResult(scenario=scenario, success=col("success").astype(bool),
                      collision=col("collision").astype(bool),
                      timeout=col("timeout").astype(bool),
                      execution_time=col("execution_time").astype(float),
                      path_length=col("path_length").astype(float),
                      planning_time=col("planning_time").astype(float),
                      decisions=col("steps").astype(float),
                      solvable=np.asarray(solvable, bool)[: len(rows)])


def run_walking_comparison(
    scenario_names: Sequence[str] = ("left", "forward", "right"),
    methods: Sequence[str] = ("astar", "rrtstar", "rl", "blct"),
    checkpoints: Mapping[str, Mapping[str, str | Path]] | None = None,
    out: str | Path = "results/compare/mujoco_walking",
    instances: int | None = None,
    gifs: bool = True,
    params: TeamWorldParams | None = None,
    fallback: str = "solver",
    workers: int = 1,
    solvability: Mapping[str, Any] | None = None,
    split: str = "standard",
    resume: bool = False,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Table I in the walking world (module docstring) on the first ``instances`` of each
    scenario's ``split`` test set; returns the summary. ``checkpoints[method][scenario]``
    overrides :data:`blct.experiments.paper.DEFAULT_CHECKPOINTS`."""
    import torch

    from blct.experiments.methods import LEARNED
    from blct.experiments.run_eval import json_safe
    from blct.experiments.solvability import load_solvability, solvable_tags
    from blct.experiments.tables import method_metrics
    from blct.physics.table import resolve_runs, write_table_one
    from blct.physics.walking.evaluate import _kinematic_success, summary
    from blct.physics.walking.render import walking_gif

    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an int ≥ 1, got {workers!r}")
    scen, ckpts = resolve_runs(methods, scenario_names, split, checkpoints)
    params = params or TeamWorldParams()
    tags = solvability if solvability is not None else load_solvability()
    out = Path(out)
    (out / "per_instance").mkdir(parents=True, exist_ok=True)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    pool = None
    if workers > 1:
        from concurrent.futures import ProcessPoolExecutor

        pool = ProcessPoolExecutor(workers, initializer=_init_worker)
    start = time.perf_counter()
    results: dict[str, dict[str, EvalResult]] = {m: {} for m in methods}
    walked: dict[str, dict[str, Any]] = {m: {} for m in methods}
    falls: dict[str, dict[str, np.ndarray]] = {m: {} for m in methods}
    gif_s: dict[str, dict[str, float]] = {m: {} for m in methods}
    count = 0
    try:
        for s in scen:
            layouts = scenarios.test_set(s, split=split)[: instances or None]
            count = len(layouts)
            verified = solvable_tags(s, [lay.solvable for lay in layouts], tags) \
                if split == "standard" else np.array([lay.solvable for lay in layouts])
            for m in methods:
                ckpt = ckpts[m].get(s) if m in LEARNED else None
                kin = _kinematic_success(Path(ckpt)) if ckpt else None
                path = out / "per_instance" / f"{s}-{m}.json"
                rows: list[dict[str, Any]] = []
                before: dict[str, Any] = {}  # what a resumed file already says
                if resume and path.is_file():
                    old = json.loads(path.read_text())
                    rows = [r for r in old["per_instance"] if r["index"] < len(layouts)]
                    before = {k: old[k] for k in ("gif", "gif_renderer", "gif_reason",
                                                  "wall_time_s")
                              if k in old}
                done = {r["index"] for r in rows}
                jobs = [(m, i, lay, ckpt, params, fallback, gifs and i == 0)
                        for i, lay in enumerate(layouts) if i not in done]
                t0 = time.perf_counter()
                mapped = pool.map(walk_instance, jobs) if pool else map(walk_instance, jobs)
                info: dict[str, Any] = {"checkpoint": None if ckpt is None else str(ckpt),
                                        "fallback": fallback if ckpt else None,
                                        **before}
                for row, film in mapped:
                    if kin is not None:
                        row["kinematic_success"] = bool(kin[row["index"]])
                    rows.append(row)
                    rows.sort(key=lambda r: r["index"])
                    _write(path, s, m, split, params, info, rows)
                    if film is not None:
                        name = Path("gifs") / f"{s}-{m}.gif"
                        g = walking_gif(layouts[0], film["qpos"], film["states"], out / name,
                                        params, gif_title(s, m, split), film["dt"])
                        info.update(gif=str(name), gif_renderer=g["renderer"])
                        info.pop("gif_reason", None)
                        if g["reason"]:
                            info["gif_reason"] = g["reason"]
                        gif_s[m][s] = round(g["seconds"], 2)
                        log(f"{s:8s} {m:8s} {name}: {g['frames']} frames, {g['renderer']}"
                            f"{' (' + g['reason'] + ')' if g['reason'] else ''}, "
                            f"{g['seconds']:.1f} s")
                info["wall_time_s"] = before.get("wall_time_s", 0.0) + time.perf_counter() - t0
                _write(path, s, m, split, params, info, rows)
                results[m][s] = as_result(rows, s, verified)
                falls[m][s] = np.array([r["outcome"] == "fall" for r in rows])
                walked[m][s] = {**summary(rows), **info}
                mm, w = method_metrics(results[m][s]), walked[m][s]
                log(f"{s:8s} {m:8s} success {mm['success']:.2f} collision "
                    f"{mm['collision']:.2f} fall {w['fall_rate']:.2f} timeout "
                    f"{mm['timeout']:.2f} execution {mm['execution_s']:.2f} s length "
                    f"{mm['length_m']:.2f} m clearance {w['min_clearance_median_m']:.3f} "
                    f"(min {w['min_clearance_min_m']:.3f}) m, within 10 cm "
                    f"{100 * w['near_wall_share']:.0f}% [{info['wall_time_s']:.1f} s, "
                    f"{w['control_steps_per_second']:.0f} steps/s per process]")
    finally:
        if pool is not None:
            pool.shutdown()
        torch.set_num_threads(threads)
    wall = time.perf_counter() - start
    write_table_one(
        out, results, scen,
        f"# Table I in the walking MuJoCo world: ours (paper, Gazebo)\n\n{_world(params)}; "
        f"the {split} test split, the first {count} instances of each scenario.\n\n"
        "Success over all instances; planning, execution and length over successful "
        "instances. Planning time per episode on one thread: the decisions' wall time "
        "(planners: + query). RL and BLCT through the onboard controller "
        f"(blct.controller, fallback {fallback!r}), A* and RRT* through the shared tracker; "
        "every command from MuJoCo's measured state, at 10 Hz.\n\n", falls,
        margins={m: {s: margin_metrics(walked[m][s]) for s in walked[m]} for m in methods})
    doc = json_safe({
        "world": WORLD, "params": dataclasses.asdict(params), "scenarios": scen,
        "split": split, "methods": list(methods),
        "instances": instances or scenarios.TEST_SET_SIZE, "threads": 1, "workers": workers,
        "wall_time_s": round(wall, 1), "gif_seconds": gif_s,
        "results": {m: {s: {**method_metrics(results[m][s]), **walked[m][s]}
                        for s in results[m]} for m in methods}})
    (out / "summary.json").write_text(json.dumps(doc, indent=1))
    return doc


def margin_metrics(summary: Mapping[str, Any]) -> dict[str, float]:
    """The walking table's outcome and margin columns of one method and scenario, from
    :func:`blct.physics.walking.evaluate.summary`'s figures."""
    return {"collision": summary["collision_rate"], "fall": summary["fall_rate"],
            "timeout": summary["timeout_rate"],
            **{k: summary[k] for k in ("min_clearance_median_m", "min_clearance_min_m",
                                       "near_wall_share")}}


def gif_title(scenario: str, method: str, split: str = "standard") -> str:
    """A walking GIF's title: the world, the scenario (and a split other than the
    standard one) and the method."""
    from blct.experiments.paper import LABELS

    where = scenario if split == "standard" else f"{scenario} ({split})"
    return f"MuJoCo walking: {where}, {LABELS.get(method, method)}"


def _world(p: TeamWorldParams) -> str:
    return (f"MuJoCo walking world (blct.physics.walking): two Go1s under the trot "
            f"controller, the {p.payload_mass} kg payload on ball joints, collision rule "
            f"{p.collision!r}, fall below {p.min_height} m or beyond {p.max_tilt} rad tilt")


def _write(path: Path, scenario: str, method: str, split: str, params: TeamWorldParams,
           info: Mapping[str, Any], rows: list[dict[str, Any]]) -> None:
    from blct.physics.walking.evaluate import summary

    doc = {"world": WORLD, "scenario": scenario, "method": method, "split": split,
           "params": dataclasses.asdict(params), **info,
           "written": time.strftime("%Y-%m-%d %H:%M:%S"),
           "summary": summary(rows), "per_instance": rows}
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(doc, indent=1, default=float) + "\n")
    tmp.replace(path)
