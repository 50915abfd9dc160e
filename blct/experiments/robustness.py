"""Evaluation under locomotion error: a controller on a test split, in a *world*, over noise seeds.

A *world* is a locomotion model the commands are executed through: a preset name of
:mod:`blct.model.locomotion` (``"ideal"``, ``"go1"``, ``"go1_rough"``) or a
:class:`~blct.model.locomotion.LocomotionParams`. The ideal world is deterministic and runs once;
any other runs once per noise seed (the instances are the same fixed test split each
time), and the report gives the mean over seeds with the per-seed figures beside it, the
outcome per subset of the split (``wide`` / ``reconfigure`` / ``narrow``, see
:func:`blct.scenarios.subset`) and the safety margins (minimum clearance, share of steps
within 10 cm of a wall).

Every method — learned policies and the planners' tracker alike — is judged through the
same worlds, so the comparison is between methods, not between simulators.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from blct import scenarios
from blct.config import LocomotionWorld as World
from blct.config import SimParams, is_ideal, world_name, world_params
from blct.experiments.evaluate import evaluate
from blct.worlds import Controller, EvalResult

SUBSETS = ("wide", "reconfigure", "narrow")


def subset_tags(layouts: Sequence[scenarios.Layout]) -> list[str]:
    """The subset of every instance (``wide`` / ``reconfigure`` / ``narrow``)."""
    return [scenarios.subset(lay) for lay in layouts]


def _rates(results: Sequence[EvalResult], mask: np.ndarray | None = None) -> dict[str, Any]:
    def pick(x: np.ndarray) -> np.ndarray:
        return x if mask is None else x[mask]

    success = np.stack([pick(r.success) for r in results]).astype(float)
    collision = np.stack([pick(r.collision) for r in results]).astype(float)
    timeout = np.stack([pick(r.timeout) for r in results]).astype(float)
    out: dict[str, Any] = {"instances": int(success.shape[1])}
    if success.shape[1] == 0:
        return out
    out.update({
        "success_rate": float(success.mean()),
        "collision_rate": float(collision.mean()),
        "timeout_rate": float(timeout.mean()),
        "success_rate_per_seed": success.mean(1).tolist(),
    })
    return out


def _margins(result: EvalResult) -> tuple[np.ndarray, np.ndarray]:
    """``(min_clearance, near_wall)`` of an evaluation (every :func:`evaluate` sets them)."""
    if result.min_clearance is None or result.near_wall is None:
        raise ValueError("the evaluation has no safety margins (min_clearance, near_wall)")
    return result.min_clearance, result.near_wall


def summarize(results: Sequence[EvalResult], seeds: Sequence[int],
              tags: Sequence[str] | None = None) -> dict[str, Any]:
    """The report of one (split, world): means over seeds, per seed, per subset, margins."""
    out = {"seeds": list(seeds), **_rates(results)}
    exec_t = np.concatenate([r.execution_time[r.success] for r in results])
    out["execution_time_s"] = float(exec_t.mean()) if exec_t.size else float("nan")
    clear = np.stack([_margins(r)[0] for r in results])
    near = np.stack([_margins(r)[1] for r in results])
    out.update({
        "min_clearance_m": float(clear.min()),
        "median_min_clearance_m": float(np.median(clear)),
        "near_wall_share": float(near.mean()),
    })
    if tags is not None:
        tags_arr = np.asarray(tags)
        out["subsets"] = {name: _rates(results, tags_arr == name) for name in SUBSETS}
    out["per_instance"] = {
        "success": [r.success.tolist() for r in results],
        "collision": [r.collision.tolist() for r in results],
        "min_clearance_m": [np.round(_margins(r)[0], 5).tolist() for r in results],
    }
    return out


def evaluate_world(
    make_controller: Callable[..., Controller],
    scenario: str,
    params: SimParams,
    world: World,
    seeds: Sequence[int] = (0, 1, 2),
    instances: Sequence[scenarios.Layout] | None = None,
    context: str = "qp",
    device: str = "cpu",
) -> tuple[dict[str, Any], list[EvalResult]]:
    """Evaluate in one world, once per noise seed (once in the ideal world).

    ``make_controller()`` is called before every seed, so stateful controllers (the
    planners' trackers) start each episode afresh."""
    layouts = list(instances) if instances is not None else scenarios.test_set(scenario)
    run_seeds = [0] if is_ideal(world) else list(seeds)
    p = world_params(params, world)
    # a factory that takes the world (blct.controller.evaluation.OnboardEvaluation) gets its
    # parameters
    make = ((lambda: make_controller(p)) if getattr(make_controller, "takes_world", False)
            else make_controller)
    results = [evaluate(make(), scenario, p, instances=layouts, device=device,
                        context=context, seed=seed) for seed in run_seeds]
    report = summarize(results, run_seeds, subset_tags(layouts))
    report["world"] = world_name(world)
    if not isinstance(world, str):
        report["locomotion"] = dataclasses.asdict(world)
    return report, results


def robustness_report(
    make_controller: Callable[[], Controller],
    scenario: str,
    params: SimParams,
    worlds: Sequence[World],
    splits: Sequence[str] = ("standard",),
    seeds: Sequence[int] = (0, 1, 2),
    instances: int | None = None,
    context: str = "qp",
    device: str = "cpu",
) -> dict[str, dict[str, Any]]:
    """``{split: {world: report}}`` over every split and world (first ``instances`` of
    each split when given); every report names its ``world`` and ``split``."""
    out: dict[str, dict[str, Any]] = {}
    for split in splits:
        layouts = scenarios.test_set(scenario, split=split)
        if instances is not None:
            layouts = layouts[: int(instances)]
        out[split] = {}
        for world in worlds:
            report, _ = evaluate_world(make_controller, scenario, params, world, seeds,
                                       layouts, context, device)
            report["split"] = split
            out[split][world_name(world)] = report
    return out


def headline(report: Mapping[str, Any]) -> dict[str, Any]:
    """The figures worth printing of a report (no per-instance or per-seed lists)."""
    keys = ("success_rate", "collision_rate", "timeout_rate", "execution_time_s",
            "min_clearance_m", "near_wall_share")
    return {k: report[k] for k in keys if k in report}


# ---------------------------------------------------------------------- the τ × σ sweep
TAUS = (0.0, 0.1, 0.2, 0.3)
SIGMAS = (0.0, 0.1, 0.2)
GRIDS = ("plain", "drift")


def grid_world(tau: float, sigma: float, grid: str = "plain") -> World:
    """A world of the sweep: lag ``tau`` (s) and white noise ``sigma`` (m/s, rad/s) on
    every axis; ``grid="drift"`` adds the ``go1`` preset's drift, bias, yaw-rate error and
    gait sway on top (everything of ``go1`` but its lag and noise)."""
    from blct.model.locomotion import preset

    if grid not in GRIDS:
        raise ValueError(f"grid must be one of {GRIDS}, got {grid!r}")
    base = preset("ideal") if grid == "plain" else preset("go1")
    return dataclasses.replace(base, tau=(tau, tau, tau), noise=(sigma, sigma, sigma))


def cell_name(tau: float, sigma: float, grid: str) -> str:
    return f"{grid}:tau={tau:g},sigma={sigma:g}"


def sweep(
    scenario_names: Sequence[str],
    methods: Sequence[str],
    checkpoints: Mapping[str, Mapping[str, str]],
    taus: Sequence[float] = TAUS,
    sigmas: Sequence[float] = SIGMAS,
    grids: Sequence[str] = GRIDS,
    presets: Sequence[str] = ("ideal", "go1", "go1_rough"),
    seeds: Sequence[int] = (0, 1, 2),
    splits: Sequence[str] = ("standard", "hard"),
    instances: int | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """``results[scenario][split][method][world] = report`` over the grid and the presets.

    Planners plan each instance once per split; every world then re-runs the episodes."""
    from tqdm import tqdm

    from blct.experiments.methods import method_factory

    worlds: list[tuple[str, World]] = [(name, name) for name in presets]
    worlds += [(cell_name(t, s, g), grid_world(t, s, g)) for g in grids for t in taus
               for s in sigmas]
    jobs = [(sc, sp, m) for sc in scenario_names for sp in splits for m in methods]
    results: dict[str, Any] = {}
    bar = tqdm(total=len(jobs) * len(worlds), unit="world", desc="robustness",
               dynamic_ncols=True)
    for sc, sp, m in jobs:
        layouts = scenarios.test_set(sc, split=sp)
        if instances is not None:
            layouts = layouts[: int(instances)]
        make, info = method_factory(m, sc, layouts, checkpoints.get(m, {}).get(sc))
        cell = results.setdefault(sc, {}).setdefault(sp, {}).setdefault(m, {})
        for name, world in worlds:
            bar.set_postfix_str(f"{sc}/{sp}/{m}/{name}")
            report, _ = evaluate_world(make, sc, info["params"], world, seeds, layouts,
                                       info["context"])
            report["world"] = name
            cell[name] = report
            bar.update()
        log(f"{sc}/{sp}/{m}: go1 success "
            f"{cell.get('go1', {}).get('success_rate', float('nan')):.3f}")
    bar.close()
    return results
