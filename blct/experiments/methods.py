"""The four methods of Table I as *controller factories* for one test split.

``method_factory(method, scenario, layouts, checkpoint)`` returns ``(make, info)``:
``make()`` gives a fresh :func:`blct.experiments.evaluate.evaluate` controller for ``layouts`` (the
planners plan every instance once, here, and ``make()`` restarts their tracker), and
``info`` what was used (checkpoint, planning time per instance). Used by the robustness
sweep and Table I alike, so every method is run the same way in every world.

``onboard=True`` gives the learned methods as the onboard controller
(:func:`blct.controller.evaluation.evaluate_controller`, ``fallback="solver"``: the same commands as
the training-time path, decided from the measured state): how the MuJoCo worlds
(:mod:`blct.physics`) run them, since they have no simulator state to observe.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from blct import scenarios
from blct.baselines import (
    AStarConfig,
    AStarPlanner,
    PathTracker,
    RRTStarConfig,
    RRTStarPlanner,
    evaluate_planner,
    pose_from_obs,
)
from blct.baselines.paths import PlanResult
from blct.checkpoint import load_checkpoint
from blct.config import SimParams, world_params
from blct.experiments.build import evaluation_ppo
from blct.experiments.evaluate import evaluate, policy_controller
from blct.experiments.paper import LABELS
from blct.lower.modes import policy_gradient
from blct.run_config import RunConfig
from blct.worlds import Controller, EvalResult

METHODS = ("astar", "rrtstar", "rl", "blct")
LEARNED = ("rl", "blct")
__all__ = ["METHODS", "LEARNED", "method_factory", "make_planner", "run_planner",
           "run_policy", "tracking_controller", "planning_time_alone"]


def method_factory(method: str, scenario: str, layouts: Sequence[scenarios.Layout],
                   checkpoint: str | Path | None = None, onboard: bool = False,
                   lower_world: Any | None = None, params: SimParams | None = None
                   ) -> tuple[Callable[[], Controller], dict[str, Any]]:
    """``(make_controller, info)`` of ``method`` on ``layouts`` (see the module docstring).

    Learned methods need ``checkpoint`` (a ``.pt`` of the right mode and scenario);
    ``onboard`` runs them through :mod:`blct.controller` instead of the PPO policy,
    its robust lower level predicting ``lower_world``'s lag (a locomotion preset; default
    the checkpoint's own world; ``info["lower_world"]``). Planners ignore ``lower_world``;
    they plan and track with ``params`` (default ``SimParams()``: e.g. another robot body,
    :func:`blct.config.robot_params`), learned methods with their checkpoint's own."""
    if lower_world is not None and not onboard:
        raise ValueError("lower_world is the onboard controller's (onboard=True); the PPO "
                         "policy's rows come from the simulator's world")
    from blct.baselines.tracking import PlannedController

    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {METHODS}")
    if params is not None and method in LEARNED:
        raise ValueError(f"{method} runs with its checkpoint's parameters, not params=")
    if method in LEARNED:
        if checkpoint is None:
            raise ValueError(f"{method} needs a checkpoint")
        ppo, params, mode = _policy(method, scenario, checkpoint)
        context = getattr(ppo.env, "context_kind", "qp")
        controller: Any  # a Controller, or a measured-state one (evaluate takes both)
        if onboard:
            from blct.controller import evaluate_controller

            controller = evaluate_controller(checkpoint, fallback="solver", world=lower_world)
        else:
            controller = policy_controller(ppo)
        info = {"checkpoint": str(checkpoint), "params": params, "context": context,
                "mode": mode}
        if lower_world is not None:
            info["lower_world"] = lower_world
        return (lambda: controller), info
    planner = make_planner(method, params)
    planner.plan(layouts[0])  # untimed warm-up
    planned = PlannedController(planner, list(layouts), params)

    def make() -> Controller:
        planned.tracker.reset()
        return planned

    return make, {"plan_success": float(np.mean([p.success for p in planned.plans])),
                  "planning_time_s": planned.planning_time.tolist(),
                  "params": planned.params, "context": "qp"}


def make_planner(method: str, params: SimParams | None = None):
    """A* with its default configuration, or RRT* in first-solution mode with 1 s."""
    if method == "astar":
        return AStarPlanner(AStarConfig(), params)
    if method == "rrtstar":
        return RRTStarPlanner(RRTStarConfig(time_limit=1.0, mode="first"), params)
    raise ValueError(f"{method!r} is not a planner")


def run_planner(method: str, scenario: str, instances: Sequence[scenarios.Layout],
                params: SimParams | None = None) -> tuple[EvalResult, list[PlanResult]]:
    """Plan and track every instance (planning time = planning + tracking), after one
    untimed warm-up query."""
    planner = make_planner(method, params)
    planner.plan(instances[0])
    return evaluate_planner(planner, scenario, params, instances=instances)


def _policy(method: str, scenario: str, checkpoint: str | Path):
    blob = load_checkpoint(checkpoint)
    saved = blob["config"]
    mode = policy_gradient(saved["lower"])
    if (mode == "none") != (method == "rl"):
        raise ValueError(f"{checkpoint} has lower mode {mode!r}, not a {LABELS[method]} policy")
    if saved["scenario"]["name"] != scenario:
        raise ValueError(f"{checkpoint} was trained on {saved['scenario']['name']!r}, "
                         f"not {scenario!r}")
    cfg = RunConfig.from_dict({**saved, "device": "cpu"})
    return evaluation_ppo(cfg, blob), cfg.sim, mode


def run_policy(method: str, scenario: str, checkpoint: str | Path,
               instances: Sequence[scenarios.Layout], world: Any = "ideal"
               ) -> tuple[EvalResult, Any, SimParams]:
    """Evaluate a learned checkpoint deterministically in ``world`` (a locomotion preset
    name or ``LocomotionParams``; default the ideal world, where Table I runs the planners
    too); returns result, PPO and the params it ran under. The checkpoint's own training
    world (by default the randomised ``go1``) is not where Table I compares."""
    ppo, trained, _ = _policy(method, scenario, checkpoint)
    params = world_params(trained, world)
    evaluate(policy_controller(ppo), scenario, params, instances=list(instances[:1]))  # warm-up
    result = evaluate(policy_controller(ppo), scenario, params, instances=list(instances))
    return result, ppo, params


def tracking_controller(path: np.ndarray | None, layout: scenarios.Layout,
                        params: SimParams | None = None):
    """An :func:`evaluate`-style controller that tracks one given plan (for the GIFs)."""
    tracker = PathTracker([path], params or SimParams())
    goals = torch.as_tensor(np.asarray(layout.goal, np.float64))[None]

    def act(obs: torch.Tensor, context: Any) -> torch.Tensor:
        return tracker(pose_from_obs(obs, goals), context).to(obs.dtype)

    return act



def planning_time_alone(controllers: Callable[[int], Any], scenario: str,
                        layouts: Sequence[scenarios.Layout],
                        params: SimParams | None = None) -> np.ndarray:
    """Per-instance controller time (s) with each instance evaluated on its own (a batch of
    one), ``controllers(i)`` giving instance ``i``'s controller."""
    return np.array([evaluate(controllers(i), scenario, params, instances=[lay]).planning_time[0]
                     for i, lay in enumerate(layouts)])
