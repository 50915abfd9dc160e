"""Evaluate a controller on a scenario's fixed test instances (one episode each).

A *controller* is any callable ``(obs, context) -> action`` on a batch; the learned
policies are wrapped by :func:`policy_controller`. A controller that acts on what the
robots measure instead (:func:`blct.controller.evaluation.evaluate_controller`, the onboard
controller) offers ``start(layouts)`` (the maps, before the first step), ``measure(sim)``
(the measured state: poses, lag states, last commands, maps; not timed) and
``decide(measured) -> action`` (timed). Planning time is the wall time the
controller spends producing the team's actions (per decision, and summed per episode);
execution time is simulated time to the goal; path length is the payload centre's.
Timing, execution time and length are reported over successful episodes.

Safety margins, per episode: the minimum clearance (smallest signed body–wall distance
over the episode's steps, its last pose included) and the share of steps with a body
within :data:`NEAR_WALL` of a wall — a barrier that rides exactly on ``d_safe`` is safe
only where every command is executed exactly, and these two numbers show it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, cast

import numpy as np
import torch
from torch import Tensor

from blct import scenarios
from blct.config import SimParams
from blct.sim.simulator import DQCTSim

Controller = Callable[[Tensor, Any], Tensor]


class MeasuredController(Protocol):
    """A controller acting on the measured state (see the module docstring)."""

    def start(self, layouts: Sequence[scenarios.Layout] | None) -> None: ...
    def measure(self, sim: DQCTSim) -> Any: ...
    def decide(self, measured: Any) -> Tensor: ...

#: Distance under which a step counts as "near a wall" (m).
NEAR_WALL = 0.10


@dataclass
class EvalResult:
    """Per-instance outcomes plus the aggregated metrics of an evaluation."""

    scenario: str
    success: np.ndarray  # (I,) bool
    collision: np.ndarray
    timeout: np.ndarray
    execution_time: np.ndarray  # s
    path_length: np.ndarray  # m
    planning_time: np.ndarray  # s per episode (controller wall time)
    decisions: np.ndarray  # decisions per episode
    solvable: np.ndarray  # (I,) bool tags of the instances
    trajectories: list[np.ndarray] = field(default_factory=list)  # record=True: (T, 5) states
    #: record=True: the pose each episode ended in (``info["final_state"]``; ``None`` when
    #: the episode did not end) and its ``episode_metrics`` (empty when it did not end).
    final_states: list[np.ndarray | None] = field(default_factory=list)
    episode_metrics: list[dict[str, float]] = field(default_factory=list)
    min_clearance: np.ndarray | None = None  # (I,) m, smallest body–wall distance
    near_wall: np.ndarray | None = None  # (I,) share of steps within NEAR_WALL of a wall

    def summary(self) -> dict[str, float]:
        ok = self.success
        per_decision = self.planning_time / np.maximum(self.decisions, 1)

        def over_success(x: np.ndarray) -> float:
            return float(x[ok].mean()) if ok.any() else float("nan")

        solv = self.solvable
        margins: dict[str, float] = {}
        if self.min_clearance is not None and self.near_wall is not None:
            margins = {
                "min_clearance_m": float(self.min_clearance.min()),
                "median_min_clearance_m": float(np.median(self.min_clearance)),
                "near_wall_share": float(self.near_wall.mean()),
            }
        return {
            "instances": int(ok.size),
            "success_rate": float(ok.mean()),
            "success_rate_solvable": float(ok[solv].mean()) if solv.any() else float("nan"),
            "collision_rate": float(self.collision.mean()),
            "timeout_rate": float(self.timeout.mean()),
            "planning_time_per_decision_s": float(per_decision.mean()),
            "planning_time_per_episode_s": over_success(self.planning_time),
            "execution_time_s": over_success(self.execution_time),
            "path_length_m": over_success(self.path_length),
            **margins,
        }


def policy_controller(ppo: Any, deterministic: bool = True) -> Controller:
    """Wrap a trained :class:`bilevel.rl.ppo.PPO` (with its observation normaliser)."""

    def act(obs: Tensor, context: Any) -> Tensor:
        return ppo.predict(obs, context, deterministic=deterministic)

    return act


@torch.no_grad()
def evaluate(
    controller: Controller,
    scenario: str,
    params: SimParams | None = None,
    instances: list[scenarios.Layout] | None = None,
    record: bool = False,
    device: str = "cpu",
    context: str = "qp",
    seed: int = 0,
) -> EvalResult:
    """Run one episode per test instance (all in one batch) and collect the metrics.

    ``context`` is the lower level the controller expects (``DQCTSim(context=...)``);
    ``seed`` seeds the simulator's generator (locomotion noise; the instances are fixed).
    """
    layouts = instances if instances is not None else scenarios.test_set(scenario)
    pool = scenarios.stack(layouts)
    params = params or SimParams()
    sim = DQCTSim(pool, len(layouts), params, fixed_assignment=True, device=device,
                  context=context)
    return rollout(sim, controller, layouts, scenario, record=record, seed=seed)


@torch.no_grad()
def rollout(
    sim: DQCTSim,
    controller: Controller,
    layouts: Sequence[scenarios.Layout] | None = None,
    scenario: str = "",
    record: bool = False,
    seed: int | None = 0,
    max_steps: int | None = None,
) -> EvalResult:
    """The evaluation's episode loop on a given simulator: reset it with ``seed``, step
    every environment's first episode to its end (or ``max_steps`` steps; default the
    time limit, plus one) and collect the metrics; ``record`` keeps each episode's states,
    final pose and metrics (what the GIFs draw). ``layouts`` are the pool's maps (for a
    measured-state controller's ``start`` and the solvability tags)."""
    I = sim.num_envs
    obs, context = sim.reset(seed=seed)
    measured = hasattr(controller, "decide")  # acts on the measured state (module doc)
    onboard = cast(MeasuredController, controller)
    if measured:
        onboard.start(layouts)
    finished = torch.zeros(I, dtype=torch.bool)
    min_clear = sim.clearance().cpu().numpy().astype(np.float64)
    near = np.zeros(I)
    out = {k: np.zeros(I) for k in ("success", "collision", "timeout", "execution_time",
                                    "path_length")}
    planning = np.zeros(I)
    decisions = np.zeros(I)
    trails: list[list[np.ndarray]] = [[sim.state[i].cpu().numpy()] for i in range(I)]
    finals: list[np.ndarray | None] = [None] * I
    metrics: list[dict[str, float]] = [{} for _ in range(I)]
    for _ in range(sim.params.max_steps + 1 if max_steps is None else max_steps):
        active = ~finished
        n_active = int(active.sum())
        state = onboard.measure(sim) if measured else None
        t0 = time.perf_counter()
        action = onboard.decide(state) if measured else controller(obs, context)
        elapsed = time.perf_counter() - t0
        planning[active.numpy()] += elapsed / max(n_active, 1)
        decisions[active.numpy()] += 1
        state_before = sim.state.clone()
        obs, _, term, trunc, context, info = sim.step(action)
        done = (term | trunc).cpu() & active
        clear = _clearance_after_step(sim, info, done, state_before, active)
        a = active.numpy()
        min_clear[a] = np.minimum(min_clear[a], clear[a])
        near[a] += clear[a] < NEAR_WALL
        if record:  # envs that just finished were reset: their last pose is not kept
            for i in (active & ~done).nonzero().squeeze(-1).tolist():
                trails[i].append(sim.state[i].cpu().numpy())
        if bool(done.any()):
            m = info["episode_metrics"]
            for key in out:
                out[key][done.numpy()] = m[key].cpu().numpy()[done.numpy()]
            if record:
                _record_ends(done, info, state_before, finals, metrics)
            finished |= done
        if bool(finished.all()):
            break
    return EvalResult(
        scenario=scenario,
        success=out["success"].astype(bool),
        collision=out["collision"].astype(bool),
        timeout=out["timeout"].astype(bool),
        execution_time=out["execution_time"],
        path_length=out["path_length"],
        planning_time=planning,
        decisions=decisions,
        solvable=np.array([lay.solvable for lay in layouts]) if layouts is not None
        else np.zeros(I, bool),
        trajectories=[np.stack(t) for t in trails] if record else [],
        min_clearance=min_clear,
        near_wall=near / np.maximum(decisions, 1),
        final_states=finals if record else [],
        episode_metrics=metrics if record else [],
    )


def _record_ends(done: Tensor, info: dict[str, Any], state_before: Tensor,
                 finals: list[np.ndarray | None], metrics: list[dict[str, float]]) -> None:
    """Keep the final pose and ``episode_metrics`` of the episodes that ended this step."""
    final = info.get("final_state")
    final = final if final is not None else state_before
    for i in done.nonzero().squeeze(-1).tolist():
        finals[i] = final[i].cpu().numpy()
        metrics[i] = {k: float(v[i]) for k, v in info["episode_metrics"].items()}


def _clearance_after_step(sim: DQCTSim, info: dict[str, Any], done: Tensor,
                          state_before: Tensor, active: Tensor) -> np.ndarray:
    """Clearance of the pose each active environment reached this step, (I,) (``inf``
    for the others: their episodes are over and nothing reads them).

    Environments that finished were reset by the step; their reached pose is
    ``info["final_state"]`` when the simulator reports it. Without it (older simulators)
    their terminal pose is unknown and the pose before the step stands in for it (a
    collision is counted by the outcome anyway)."""
    clear = np.full(done.shape[0], np.inf)
    envs = active.nonzero().squeeze(-1)
    if envs.numel() == 0:
        return clear
    state = sim.state[envs].clone()
    if bool(done.any()):
        final = info.get("final_state")
        ended = done[envs]
        state[ended] = (final if final is not None else state_before)[envs[ended]].to(state)
    clear[envs.numpy()] = sim.clearance(envs, state).cpu().numpy()
    return clear
