"""The worlds the team runs in, as one interface, and the one episode loop that evaluates a
controller in any of them.

A *world* (:class:`World`) holds one team per environment, each on its instance (a
:class:`~blct.scenarios.Layout`), and steps them in lock-step at the control rate (0.1 s).
Three implement it: the kinematic simulator (:class:`blct.sim.world.KinematicWorld`, the
adapter of :class:`~blct.sim.simulator.DQCTSim`, whose own ``reset``/``step`` are the
training environment's), the planar MuJoCo world (:class:`blct.physics.world.PlanarTeams`)
and the walking one (:class:`blct.physics.walking.episodes.WalkingTeams`). A world

* resets every team to its instance's start (``reset``);
* offers what a controller reads: the *measured state* — ``state`` (poses
  ``(x_p, y_p, θ_p, ψ₁, ψ₂)``), ``robot_velocity()`` (each robot's own-frame forward,
  lateral and yaw rate), ``last_cmd`` (the command each team executed last), ``index``
  (each team's instance) — or the observation and lower-level context at it
  (``observe``);
* steps a command for the teams whose episode is running (``step``: which episodes ended,
  the poses reached and their clearance);
* says how each episode ended (``outcome``: success / collision / timeout, and fall where
  a team can fall; execution time and path length), by its own rules.

:func:`run_episodes` runs every environment's first episode to its end and returns an
:class:`EvalResult`. A *controller* is either a function of observations
``(obs, context) -> action`` on the batch, or acts on the measured state
(:class:`MeasuredController`: ``start(layouts)`` before the first step, ``measure(world)``
— not timed — and ``decide(measured) -> action``, timed; the onboard controller
:class:`blct.controller.evaluation.EvaluateController` is one, :class:`TeamDecisions` wraps
one ``decide(state, velocity)`` callable per team). Planning time is the wall time the
controller spends producing the team's actions (per decision shared among the active
teams, summed per episode); execution time is simulated time to the end; path length is
the payload centre's. Timing, execution time and length are reported over successful
episodes.

Safety margins, per episode: the minimum clearance (smallest signed body–wall distance
over the episode's poses, start and end included) and the share of steps with a body
within :data:`NEAR_WALL` of a wall — a barrier that rides exactly on ``d_safe`` is safe
only where every command is executed exactly, and these two numbers show it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, cast, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from blct.scenarios import Layout

__all__ = ["NEAR_WALL", "Controller", "EvalResult", "MeasuredController", "Outcome", "Step",
           "TeamDecisions", "World", "run_episodes"]

#: Distance under which a step counts as "near a wall" (m).
NEAR_WALL = 0.10

#: A controller of observations: ``(obs (N, d), context) -> action (N, 5)``.
Controller = Callable[[Tensor, Any], Tensor]


@dataclass(frozen=True)
class Step:
    """What one control step did, per environment ``(N,)``.

    ``done``: the episode ended with this step (only running episodes end);
    ``reached (N, 5)``: the pose each running team reached (its end pose where ``done``;
    other rows are not read); ``clearance (N,)`` float64: the smallest body–wall
    distance at ``reached`` of the running teams (``inf`` for the others)."""

    done: np.ndarray
    reached: np.ndarray
    clearance: np.ndarray


@dataclass(frozen=True)
class Outcome:
    """How each environment's episode ended, ``(N,)`` each (read where it has ended).

    ``fall`` is ``None`` in worlds where a team cannot fall; ``metrics`` holds a world's
    own per-episode figures (the kinematic simulator's ``episode_metrics``)."""

    success: np.ndarray
    collision: np.ndarray
    timeout: np.ndarray
    execution_time: np.ndarray  # s
    path_length: np.ndarray  # m
    fall: np.ndarray | None = None
    metrics: Mapping[str, np.ndarray] = field(default_factory=dict)


@runtime_checkable
class World(Protocol):
    """Teams on instances, stepped in lock-step (module docstring)."""

    @property
    def num_envs(self) -> int: ...

    @property
    def layouts(self) -> Sequence[Layout] | None:
        """The instances, team ``i`` on ``layouts[i]`` (``None`` where not known)."""

    @property
    def max_steps(self) -> int:
        """Decisions an episode may take: every episode has ended after this many."""

    def reset(self, seed: int | None = 0) -> None:
        """Every team at rest at its instance's start (``seed``: the world's draws)."""

    @property
    def state(self) -> Tensor:
        """``(N, 5)`` measured poses."""

    def robot_velocity(self) -> Tensor:
        """``(N, 2, 3)`` each robot's measured own-frame (forward, lateral, yaw rate)."""

    @property
    def last_cmd(self) -> Tensor:
        """``(N, 5)`` the command each team executed last."""

    @property
    def index(self) -> Tensor:
        """``(N,)`` each team's instance (a row of the controller's maps)."""

    def observe(self) -> tuple[Tensor, Any]:
        """Observation ``(N, d)`` and lower-level context at the measured state."""

    def clearance(self) -> np.ndarray:
        """``(N,)`` float64: the smallest body–wall distance at the current poses."""

    def step(self, action: Tensor, active: np.ndarray) -> Step:
        """Execute ``action (N, 5)`` for the teams whose episode runs (``active (N,)``
        bool); a world may step the others too (the kinematic simulator does, on their
        next episode)."""

    def outcome(self) -> Outcome:
        """How each team's episode ended (read where :class:`Step` said ``done``)."""


class MeasuredController(Protocol):
    """A controller acting on the measured state (module docstring)."""

    def start(self, layouts: Sequence[Layout] | None) -> None: ...
    def measure(self, world: World) -> Any: ...
    def decide(self, measured: Any) -> Tensor: ...


Decide = Callable[[np.ndarray, np.ndarray], Any]


class TeamDecisions:
    """One ``decide(state (5,), velocity (2, 3)) -> command (5,)`` per team (e.g. a
    :class:`blct.controller.Controller` set to that team's map, which keeps its last
    command itself) as a :class:`MeasuredController`: each is called on its team's
    measured pose and robot velocities; the commands are returned in float64."""

    def __init__(self, decides: Sequence[Decide]) -> None:
        self.decides = list(decides)

    def start(self, layouts: Sequence[Layout] | None) -> None:
        """Nothing to do: each callable has its map already."""

    @staticmethod
    def measure(world: World) -> tuple[np.ndarray, np.ndarray]:
        return world.state.double().numpy(), world.robot_velocity().double().numpy()

    def decide(self, measured: tuple[np.ndarray, np.ndarray]) -> Tensor:
        state, velocity = measured
        out = np.empty((len(self.decides), 5))
        for i, d in enumerate(self.decides):
            out[i] = np.asarray(d(state[i], velocity[i]), dtype=float).reshape(5)
        return torch.from_numpy(out)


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
    #: record=True: each episode's poses, (T + 1, 5) from its start to its end pose
    trajectories: list[np.ndarray] = field(default_factory=list)
    #: record=True: the pose each episode ended in (``None`` when it did not end) and the
    #: world's own metrics of it (:attr:`Outcome.metrics`; empty when it did not end).
    final_states: list[np.ndarray | None] = field(default_factory=list)
    episode_metrics: list[dict[str, float]] = field(default_factory=list)
    min_clearance: np.ndarray | None = None  # (I,) m, smallest body–wall distance
    near_wall: np.ndarray | None = None  # (I,) share of steps within NEAR_WALL of a wall
    #: (I,) bool, in worlds where a team can fall (a fall is none of success, collision
    #: and timeout); ``None`` elsewhere
    fall: np.ndarray | None = None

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


_OUTCOMES = ("success", "collision", "timeout", "execution_time", "path_length")


@torch.no_grad()
def run_episodes(world: World, controller: Controller | MeasuredController,
                 scenario: str = "", record: bool = False, seed: int | None = 0,
                 max_steps: int | None = None,
                 progress: Callable[[int], object] | None = None) -> EvalResult:
    """Reset ``world`` with ``seed``, run every environment's first episode to its end (or
    for ``max_steps`` decisions; default the world's limit, plus one) with ``controller``
    and collect the metrics (module docstring). ``record`` keeps each episode's poses,
    final pose and the world's metrics of it (what the GIFs draw); ``progress`` is called
    with the number of episodes that ended, after every step where some did."""
    n = world.num_envs
    layouts = world.layouts
    world.reset(seed)
    measured = hasattr(controller, "decide")  # acts on the measured state (module doc)
    onboard = cast(MeasuredController, controller)
    policy = cast(Controller, controller)
    if measured:
        onboard.start(layouts)
    finished = np.zeros(n, bool)
    min_clear = world.clearance()
    near = np.zeros(n)
    out = {k: np.zeros(n) for k in _OUTCOMES}
    fall: np.ndarray | None = None
    planning = np.zeros(n)
    decisions = np.zeros(n)
    start = world.state.cpu().numpy()
    trails: list[list[np.ndarray]] = [[start[i].copy()] for i in range(n)]
    finals: list[np.ndarray | None] = [None] * n
    metrics: list[dict[str, float]] = [{} for _ in range(n)]
    for _ in range(world.max_steps + 1 if max_steps is None else max_steps):
        active = ~finished
        n_active = int(active.sum())
        if measured:
            state = onboard.measure(world)
            t0 = time.perf_counter()
            action = onboard.decide(state)
        else:
            obs, context = world.observe()
            t0 = time.perf_counter()
            action = policy(obs, context)
        elapsed = time.perf_counter() - t0
        planning[active] += elapsed / max(n_active, 1)
        decisions[active] += 1
        step = world.step(action, active)
        done = step.done & active
        clear = step.clearance
        min_clear[active] = np.minimum(min_clear[active], clear[active])
        near[active] += clear[active] < NEAR_WALL
        if record:
            for i in np.flatnonzero(active):
                trails[i].append(step.reached[i].copy())
        if done.any():
            o = world.outcome()
            for key in out:
                out[key][done] = getattr(o, key)[done]
            if o.fall is not None:
                fall = np.zeros(n, bool) if fall is None else fall
                fall[done] = o.fall[done]
            if record:
                for i in np.flatnonzero(done):
                    finals[i] = step.reached[i].copy()
                    metrics[i] = {k: float(v[i]) for k, v in o.metrics.items()}
            finished |= done
            if progress is not None:
                progress(int(done.sum()))
        if finished.all():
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
        else np.zeros(n, bool),
        trajectories=[np.stack(t) for t in trails] if record else [],
        min_clearance=min_clear,
        near_wall=near / np.maximum(decisions, 1),
        final_states=finals if record else [],
        episode_metrics=metrics if record else [],
        fall=fall,
    )
