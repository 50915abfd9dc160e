"""The paper's Table I: A*, RRT*, plain RL and BLCT on the fixed test sets, side by side.

:func:`run_comparison` (behind ``examples/compare.py``) evaluates every method on the 100
test instances of each scenario and writes into one folder:

* ``table1.md`` / ``table1.csv`` / ``table1.tex`` — Table I (success L/F/R, planning time,
  execution time, payload path length; the last three over successful instances), each
  of our cells with the paper's value beside it, plus success over all and over
  *solvable* instances;
* ``fig3_boxplots.png`` — Fig. 3-style distributions of the four metrics per method and
  scenario (success as bars, the others as box plots over successful instances, the
  paper's means as black crosses);
* ``gifs/<scenario>-<method>.gif`` — test instance 0 of every scenario and method;
* ``summary.json`` — every number above plus the per-instance arrays.

Methods (docs/design.md §5): ``astar`` (:class:`~blct.baselines.AStarPlanner`, default
configuration), ``rrtstar`` (:class:`~blct.baselines.RRTStarPlanner`, first-solution
mode, 1 s budget), both tracked by the shared :class:`~blct.baselines.PathTracker`;
``rl`` (a ``lower=none`` checkpoint) and ``blct`` (a QP ``detached`` checkpoint).

Planning time is :func:`blct.experiments.evaluate.evaluate`'s convention on **one thread**
(``torch.set_num_threads(1)``): the wall time the controller spends producing the team's
actions, summed per episode, plus, for the planners, the up-front planning query. Table
I's column is measured at **batch one** (each instance evaluated alone, as one team runs
it and the paper measured it; :func:`planning_time_alone`), the learned methods through
the onboard controller (:mod:`blct.controller`, the same commands as the training-time
path; its ``fallback="solver"`` for the rare uncertified solves) — when ``alone`` is on;
the batched convention (one batched call per step over the active instances, charged
equally to them) is beside it in the timing table.

Solvability. The geometric pre-check (:mod:`blct.scenarios.solvability`) is conservative;
the planner-verified tags in ``blct/data/solvability.json`` (written by
:func:`verify_solvability` with :data:`VERIFY_CONFIG`, a finer and more permissive A*
than the baseline's) replace it wherever the file has the instance.

Modules: :mod:`~blct.experiments.paper` (the paper's numbers), :mod:`~blct.experiments.tables`,
:mod:`~blct.experiments.plots`, :mod:`~blct.experiments.solvability`,
:mod:`~blct.experiments.checkpoints`, :mod:`~blct.experiments.methods` (running each
method); this one orchestrates them.
"""

from __future__ import annotations

import json
import math
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from blct import scenarios
from blct.baselines import AStarConfig, RRTStarConfig
from blct.config import SimParams
from blct.experiments.checkpoints import _print, ensure_checkpoint
from blct.experiments.evaluate import evaluate, policy_controller
from blct.experiments.methods import (
    planning_time_alone,
    run_planner,
    run_policy,
    tracking_controller,
)
from blct.experiments.paper import (
    DEFAULT_CHECKPOINTS,
    LABELS,
    METHODS,
    PAPER_TABLE_I,
    SCENARIO_ORDER,
    _order,
)
from blct.experiments.plots import box_plots
from blct.experiments.run_eval import json_safe
from blct.experiments.solvability import load_solvability, solvable_tags
from blct.experiments.tables import (
    csv_table,
    latex_table,
    markdown_table,
    method_metrics,
    success_markdown,
    timing_markdown,
)
from blct.worlds import EvalResult

__all__ = ["episode_gif", "run_comparison"]


def episode_gif(controller: Any, layout: scenarios.Layout, path: str | Path,
                params: SimParams | None = None, size: int = 320, every: int = 2) -> dict:
    """GIF of one episode on ``layout`` (simulator seed 0, as :func:`evaluate`)."""
    from blct.experiments.gifs import write_episode_gif
    from blct.sim.simulator import DQCTSim

    sim = DQCTSim(scenarios.stack([layout]), 1, params or SimParams(), fixed_assignment=True)
    return write_episode_gif(sim, controller, path, seed=0, size=(size, size), every=every,
                             fps=10.0 / every)


def _per_instance(result: EvalResult) -> dict[str, list]:
    return {
        "success": result.success.tolist(),
        "collision": result.collision.tolist(),
        "timeout": result.timeout.tolist(),
        "execution_time_s": result.execution_time.round(4).tolist(),
        "path_length_m": result.path_length.round(4).tolist(),
        "planning_time_s": result.planning_time.round(6).tolist(),
        "decisions": result.decisions.astype(int).tolist(),
        "solvable": result.solvable.tolist(),
    }


def run_comparison(
    scenario_names: Sequence[str] = SCENARIO_ORDER,
    methods: Sequence[str] = METHODS,
    checkpoints: Mapping[str, Mapping[str, str | Path]] | None = None,
    out: str | Path = "results/compare",
    instances: int | None = None,
    gifs: bool = True,
    train_missing: bool = True,
    solvability: Mapping[str, Any] | None = None,
    alone: bool = True,
    worlds: Sequence[str] = (),
    splits: Sequence[str] = ("standard", "hard"),
    noise_seeds: Sequence[int] = (0, 1, 2),
    log: Callable[[str], None] = _print,
) -> dict[str, Any]:
    """Evaluate ``methods`` on ``scenario_names`` and write tables, figure, GIFs and
    ``summary.json`` into ``out`` (see the module docstring); returns the summary.

    ``worlds`` (locomotion presets, e.g. ``("go1", "go1_rough")``) adds Table I's
    success / collision / timeout rates in each of them on each of ``splits``, every
    method run through the same locomotion model over ``noise_seeds``
    (:func:`blct.experiments.robustness.sweep`), into ``table1_worlds.md`` and
    ``summary["worlds"]``.

    Args:
        checkpoints: ``[method][scenario] → path`` overriding :data:`DEFAULT_CHECKPOINTS`.
        instances: evaluate the first ``instances`` test instances only (default all 100).
        train_missing: train a learned checkpoint that does not exist (else raise).
        solvability: verified tags (default: ``blct/data/solvability.json``).
        alone: also time every instance on its own (:func:`planning_time_alone`; for the
            planners their query time plus tracking alone).
    """
    for m in methods:
        if m not in METHODS:
            raise ValueError(f"unknown method {m!r}; choose from {METHODS}")
    for s in scenario_names:
        scenarios.make_generator(s)  # validates the name
    from blct.model.locomotion import PRESETS

    for w in worlds:
        if w not in PRESETS:
            raise ValueError(f"unknown world {w!r}; presets: {', '.join(sorted(PRESETS))}")
    for sp in splits:
        if sp not in scenarios.SPLITS:
            raise ValueError(f"unknown split {sp!r}; splits: {', '.join(scenarios.SPLITS)}")
    if instances is not None:
        n = min(len(scenarios.test_set(s)) for s in scenario_names)
        if isinstance(instances, bool) or not isinstance(instances, int) or not (
            1 <= instances <= n
        ):
            raise ValueError(f"instances must be an integer in [1, {n}] (or None: all), "
                             f"got {instances!r}")
    scen = _order(scenario_names)
    ckpts = {m: {**DEFAULT_CHECKPOINTS.get(m, {}), **(checkpoints or {}).get(m, {})}
             for m in methods}
    tags = solvability if solvability is not None else load_solvability()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # planning time is defined on one thread (docs/design.md §5)
    start = time.perf_counter()
    # untimed warm-up of the simulator and the native QP (its compiled kernel loads once)
    warm = scenarios.test_set(scen[0])[0]
    evaluate(tracking_controller(None, warm), scen[0], instances=[warm])
    results: dict[str, dict[str, EvalResult]] = {m: {} for m in methods}
    extra: dict[str, dict[str, Any]] = {m: {} for m in methods}
    batch1: dict[str, dict[str, np.ndarray]] = {m: {} for m in methods}
    try:
        for s in scen:
            layouts = scenarios.test_set(s)
            if instances is not None:
                layouts = layouts[: int(instances)]
            verified = solvable_tags(s, [lay.solvable for lay in layouts], tags)
            for m in methods:
                t0 = time.perf_counter()
                info: dict[str, Any] = {}
                if m in ("astar", "rrtstar"):
                    result, plans = run_planner(m, s, layouts)
                    info["plan_success"] = float(np.mean([p.success for p in plans]))
                    info["plan_failures"] = dict(Counter(p.reason.split(" within")[0]
                                                         for p in plans if not p.success))
                    info["query_time_s"] = float(np.mean([p.planning_time for p in plans]))
                    params = SimParams()

                    def make(i: int, plans=plans, layouts=layouts, params=params):
                        path = plans[i].path if plans[i].success else None
                        return tracking_controller(path, layouts[i], params)

                    controller = make(0)
                    if alone:
                        batch1[m][s] = planning_time_alone(make, s, layouts, params) + np.array(
                            [p.planning_time for p in plans])
                else:
                    ckpt = ensure_checkpoint(m, s, ckpts[m].get(s), train_missing, log=log)
                    info["checkpoint"] = str(ckpt)
                    # the ideal world, as the planners above: the checkpoint's own
                    # training world (go1) is table1_worlds.md's business
                    result, ppo, params = run_policy(m, s, ckpt, layouts, world="ideal")
                    controller = policy_controller(ppo)
                    if alone:  # one team's decisions: through the onboard controller
                        from blct.controller import evaluate_controller

                        onboard = evaluate_controller(ckpt, fallback="solver", world="ideal")

                        def same(i: int, c: Any = onboard) -> Any:
                            return c

                        planning_time_alone(same, s, layouts[:1], params)  # warm-up
                        batch1[m][s] = planning_time_alone(same, s, layouts, params)
                result.solvable = verified
                info["wall_time_s"] = time.perf_counter() - t0
                results[m][s] = result
                extra[m][s] = info
                mm = method_metrics(result)
                if s in batch1[m]:
                    ok = result.success
                    info["planning_alone_s"] = float(batch1[m][s][ok].mean()) if ok.any() \
                        else math.nan
                log(f"{s:8s} {LABELS[m]:5s} success {mm['success']:.2f} "
                    f"(solvable {mm['success_solvable']:.2f}) planning {mm['planning_s']:.4f} s "
                    f"(alone {info.get('planning_alone_s', math.nan):.4f} s) "
                    f"execution {mm['execution_s']:.2f} s length {mm['length_m']:.2f} m "
                    f"[{info['wall_time_s']:.1f} s]")
                if gifs:
                    g = episode_gif(controller, layouts[0], out / "gifs" / f"{s}-{m}.gif",
                                    params)
                    info["gif"] = str(Path("gifs") / f"{s}-{m}.gif")
                    info["gif_metrics"] = g["metrics"]
    finally:
        torch.set_num_threads(threads)
    wall = time.perf_counter() - start
    batched = results
    results = {m: {s: _planning_alone(r, batch1[m].get(s)) for s, r in rs.items()}
               for m, rs in results.items()}  # Table I: planning at batch one, where measured
    (out / "table1.md").write_text(
        "# Table I: ours (paper)\n\nSuccess over all instances; planning, execution and "
        "length over successful instances. Planning time per episode on one thread"
        + (", each instance alone (batch one; RL and BLCT through the onboard controller, "
           "blct.controller)" if alone else " (batched)") + ".\n\n"
        + markdown_table(results, scen) + "\n## Success over all and over solvable instances"
        "\n\n" + success_markdown(results, scen)
        + "\n## Planning time per episode (s): batched (Table I) and each instance alone\n\n"
        "*Batched*: evaluate's convention, one batched controller call per step over the "
        "active instances, its time shared among them. *Alone*: each instance evaluated on "
        "its own, as one team would run it (planners: query + tracking; RL and BLCT: the "
        "onboard controller, blct.controller).\n\n"
        + (timing_markdown(batched, batch1, scen) if alone else "(not measured)\n"))
    (out / "table1.csv").write_text(csv_table(results, scen))
    (out / "table1.tex").write_text(latex_table(results, scen))
    box_plots(results, out / "fig3_boxplots.png", scen)
    summary = {
        "scenarios": scen,
        "methods": list(methods),
        "instances": instances or scenarios.TEST_SET_SIZE,
        "threads": 1,
        "wall_time_s": round(wall, 1),
        "solvability": "blct/data/solvability.json (planner-verified, geometric fallback)"
        if tags else "geometric pre-check",
        "planner_configs": {"astar": asdict(AStarConfig()),
                            "rrtstar": asdict(RRTStarConfig(time_limit=1.0, mode="first"))},
        "paper": PAPER_TABLE_I,
        "results": {m: {s: {**method_metrics(results[m][s]), **extra[m][s],
                            "planning_batched_s": method_metrics(batched[m][s])["planning_s"],
                            "per_instance": {
                                **_per_instance(batched[m][s]),
                                **({"planning_alone_s": batch1[m][s].round(6).tolist()}
                                   if s in batch1[m] else {})}}
                        for s in results[m]} for m in methods},
    }
    if worlds:
        summary["worlds"] = _world_tables(scen, methods, extra, out, worlds, splits,
                                          noise_seeds, instances, log)
    summary = json_safe(summary)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def _world_tables(scen: Sequence[str], methods: Sequence[str], extra: Mapping[str, Any],
                  out: Path, worlds: Sequence[str], splits: Sequence[str],
                  seeds: Sequence[int], instances: int | None,
                  log: Callable[[str], None]) -> dict[str, Any]:
    """Table I's rates under locomotion presets (``table1_worlds.md``); the sweep's
    reports without their per-instance lists."""
    from blct.experiments.methods import LEARNED
    from blct.experiments.robustness import sweep
    from blct.experiments.robustness_tables import preset_table, strip_per_instance, subset_table

    ckpts = {m: {s: extra[m][s]["checkpoint"] for s in scen} for m in methods if m in LEARNED}
    res = sweep(scen, methods, ckpts, taus=(), sigmas=(), grids=(), presets=worlds,
                seeds=seeds, splits=splits, instances=instances, log=log)
    text = ("# Table I under locomotion error\n\nSuccess / collision / timeout (%) of every "
            f"method on each test split, every method through the same locomotion model, "
            f"mean over noise seeds {list(seeds)} (blct.experiments.robustness).\n\n"
            + preset_table(res, worlds))
    for w in worlds:
        text += f"\n## Success per subset under {w} (%)\n\n" + subset_table(res, w)
    (out / "table1_worlds.md").write_text(text)
    return strip_per_instance(res)


def _planning_alone(result: EvalResult, alone: np.ndarray | None) -> EvalResult:
    """``result`` with its per-episode planning times measured at batch one (``alone``,
    :func:`planning_time_alone`) where they were."""
    if alone is None:
        return result
    import dataclasses

    return dataclasses.replace(result, planning_time=np.asarray(alone, float))
