"""The walking team's 10 Hz closed loop: walking teams as a :class:`blct.worlds.World`, run
by the one episode loop (:func:`blct.worlds.run_episodes`).

Every 0.1 s each team's state is measured from the physics (payload pose, the two
headings, each robot's own-frame velocity over the last step), the controller makes the
team command — a ``decide(state, velocity) -> command (5,)`` callable per team
(:class:`blct.controller.controller.Controller` is one; :class:`blct.worlds.TeamDecisions`), or
any controller of the loop — the command is saturated to the robots' limits as the
kinematic simulator does (:func:`blct.model.kinematics.saturate`) and split into each
robot's own-frame (v_x, v_y, ω), which its trot controller follows until the next
decision. An episode ends at the goal (payload centre within the tolerance), at the first
collision, at a fall (a trunk lower than ``min_height`` or tilted more than ``max_tilt``)
or at the time limit. :func:`run_episode` is one team's episode as an
:class:`EpisodeResult`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from blct.config import SimParams
from blct.physics.walking.team import TeamWorldParams, WalkingTeam
from blct.scenarios import Layout
from blct.worlds import (
    Controller,
    EvalResult,
    MeasuredController,
    Outcome,
    Step,
    TeamDecisions,
    run_episodes,
)

Decide = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass
class EpisodeResult:
    """One walking episode: outcome flags, times (s), length (m) and diagnostics."""

    success: bool
    collision: bool
    fall: bool
    timeout: bool
    execution_time: float
    path_length: float
    planning_time: float
    steps: int
    link_error_max: float  # largest ball-joint separation (m): how well the link held
    wall_s: float  # wall-clock time of the episode (of the run, with several teams)
    min_height: float
    max_tilt: float
    final_distance: float
    touched: str = ""  # the body that touched a wall first (collisions)
    # the smallest distance of any robot geom or the payload to a wall over the episode
    # (m; MuJoCo's geometry at every control tick, the start pose included; negative:
    # penetration) and the share of its decision steps in which some geom came within
    # blct.worlds.NEAR_WALL (0.10 m) of a wall
    min_clearance: float = math.inf
    near_wall_share: float = 0.0

    @property
    def outcome(self) -> str:
        """``success`` / ``collision`` / ``fall`` / ``timeout``."""
        for name in ("success", "collision", "fall"):
            if getattr(self, name):
                return name
        return "timeout"


class WalkingTeams:
    """Walking teams in lock-step as a :class:`blct.worlds.World` (module docstring).

    Team ``i`` is ``teams[i]``, heading for ``goals[i] (2,)``; ``sim`` gives the time
    limit, goal tolerance and payload turn-rate limit (``SimParams()`` by default) and,
    with ``layouts`` (the teams' instances), the observation model of :meth:`observe` (the
    kinematic simulator's :meth:`~blct.sim.simulator.DQCTSim.observe_at` at the measured
    state, as :class:`blct.physics.world.PlanarTeams`). ``traces`` (one list per team)
    get one dict per decision step: the state before it, each robot's own-frame command
    ``(2, 3)`` and the velocity it then executed ``(2, 3)``. After an episode,
    :attr:`link_error_max`, :attr:`min_height`, :attr:`max_tilt` and each team's
    ``touched`` say how it went. Clearance (:meth:`clearance`, and each
    :class:`~blct.worlds.Step`'s: the smallest over the step's control ticks) is MuJoCo's
    distance of any robot geom or the payload to a wall
    (:class:`~blct.physics.walking.clearance.WallClearance`), so the loop's minimum
    clearance is over every control tick and its near-wall share counts the decision
    steps in which a geom came within :data:`blct.worlds.NEAR_WALL`. ``film`` ``> 0``
    keeps each team's ``qpos`` at its start, every ``film`` control ticks and at its end
    in :attr:`film` (what :mod:`blct.physics.walking.render` draws).
    """

    def __init__(self, teams: Sequence[WalkingTeam], goals: np.ndarray,
                 sim: SimParams | None = None, layouts: Sequence[Layout] | None = None,
                 traces: Sequence[list[dict]] | None = None, film: int = 0) -> None:
        self.teams = list(teams)
        n = len(self.teams)
        self.goals = np.asarray(goals, dtype=float).reshape(n, 2)
        self.sim = sim or SimParams()
        self._layouts = None if layouts is None else list(layouts)
        self.traces = None if traces is None else list(traces)
        self._observer: Any = None
        self._ticks = [max(1, round(t.params.decision_dt / t.world.control_dt))
                       for t in self.teams]
        self._dt = [k * t.world.control_dt for k, t in zip(self._ticks, self.teams)]
        self._limit = self.sim.time_limit - 1e-9
        self._index = torch.arange(n)
        self._state = np.zeros((n, 5))
        self._velocity = np.zeros((n, 2, 3))
        self._last = np.zeros((n, 5))
        self._t = np.zeros(n)
        self._length = np.zeros(n)
        self.link_error_max = np.zeros(n)
        self.min_height = np.full(n, math.inf)
        self.max_tilt = np.zeros(n)
        self._flags = {k: np.zeros(n, bool) for k in ("success", "collision", "fall",
                                                      "timeout")}
        self.film_every = int(film)
        if isinstance(film, bool) or self.film_every < 0:
            raise ValueError(f"film must be an int >= 0 (control ticks), got {film!r}")
        #: with ``film``: each team's ``qpos`` at its start and every ``film`` control ticks
        self.film: list[list[np.ndarray]] | None = \
            [[] for _ in range(n)] if self.film_every else None
        self._tick = np.zeros(n, int)

    @classmethod
    def on(cls, layouts: Sequence[Layout], params: TeamWorldParams | None = None,
           sim: SimParams | None = None, film: int = 0) -> WalkingTeams:
        """A team of ``params`` (default :class:`TeamWorldParams`) on each of ``layouts``."""
        p = params or TeamWorldParams()
        return cls([WalkingTeam(lay.walls, lay.start, p) for lay in layouts],
                   np.stack([lay.goal for lay in layouts]), sim, layouts, film=film)

    @property
    def num_envs(self) -> int:
        return len(self.teams)

    @property
    def layouts(self) -> Sequence[Layout] | None:
        return self._layouts

    @property
    def max_steps(self) -> int:
        """Decisions until the time limit (every episode has ended after them)."""
        most = 0
        for dt in self._dt:
            t, k = 0.0, 0
            while t < self._limit:
                t, k = t + dt, k + 1
            most = max(most, k)
        return most

    def reset(self, seed: int | None = 0) -> None:
        """Every team standing at its start, settled (``seed`` is not used)."""
        for i, team in enumerate(self.teams):
            team.reset()
            team.touched = ""
            self._state[i] = team.state()
            if self.traces is not None:
                self.traces[i].clear()
            if self.film is not None:
                self.film[i][:] = [team.data.qpos.copy()]
        self._tick[:] = 0
        for a in (self._velocity, self._last, self._t, self._length, self.link_error_max,
                  self.max_tilt):
            a[...] = 0.0
        self.min_height[:] = math.inf
        for f in self._flags.values():
            f[:] = False

    @property
    def state(self) -> torch.Tensor:
        """``(N, 5)`` measured states (float64)."""
        return torch.from_numpy(self._state.copy())

    def robot_velocity(self) -> torch.Tensor:
        """``(N, 2, 3)`` each robot's own-frame velocity over the last decision step."""
        return torch.from_numpy(self._velocity.copy())

    @property
    def last_cmd(self) -> torch.Tensor:
        """``(N, 5)`` the saturated command each team executed last."""
        return torch.from_numpy(self._last.copy())

    @property
    def index(self) -> torch.Tensor:
        return self._index

    def observe(self) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Observation and context at the measured state (needs ``layouts``)."""
        if self._observer is None:
            if self._layouts is None:
                raise ValueError("WalkingTeams.observe needs the teams' layouts")
            from blct import scenarios
            from blct.sim.simulator import DQCTSim

            self._observer = DQCTSim(scenarios.stack(self._layouts), self.num_envs, self.sim,
                                     fixed_assignment=True, context="qp")
            self._observer.reset(seed=0)
        dt = self._observer.dtype
        return self._observer.observe_at(self.state.to(dt), self.last_cmd.to(dt), self._index,
                                         self.robot_velocity().to(dt))

    def clearance(self) -> np.ndarray:
        """``(N,)`` each team's smallest robot-geom or payload distance to a wall now (m),
        from MuJoCo's geometry (:class:`~blct.physics.walking.clearance.WallClearance`)."""
        return np.array([t.clearance(t.data) for t in self.teams])

    def step(self, action: torch.Tensor, active: np.ndarray) -> Step:
        """Each running team saturates its command (as the kinematic simulator does), splits
        it into its robots' own-frame commands and trots them for one decision step."""
        n = self.num_envs
        z_all = np.asarray(torch.as_tensor(action).double().cpu().numpy())
        omega = self.sim.lower.omega_payload_max
        done = np.zeros(n, bool)
        clear = np.full(n, np.inf)
        f = self._flags
        for i in np.flatnonzero(active):
            team, world, p = self.teams[i], self.teams[i].world, self.teams[i].params
            state = self._state[i].copy()
            z = team.saturate(state, z_all[i], omega)
            cmds = team.robot_commands(state, z)
            before = world.states()
            for _ in range(self._ticks[i]):
                world.tick(cmds)
                if not f["collision"][i] and team.in_collision():
                    f["collision"][i] = True
                clear[i] = min(clear[i], team.clearance(team.data))
                self._tick[i] += 1
                if self.film is not None and self._tick[i] % self.film_every == 0:
                    self.film[i].append(team.data.qpos.copy())
                for s in world.states():
                    self.min_height[i] = min(self.min_height[i], float(s.pos[2]))
                    self.max_tilt[i] = max(self.max_tilt[i], s.tilt)
                self.link_error_max[i] = max(self.link_error_max[i], team.link_error())
            after = world.states()
            for k in range(2):
                self._velocity[i, k] = _own_velocity(before[k], after[k], self._dt[i])
            new = team.state()
            if self.traces is not None:
                self.traces[i].append({"state": state, "command": cmds,
                                       "velocity": self._velocity[i].copy()})
            self._length[i] += float(np.hypot(*(new[:2] - state[:2])))
            self._state[i] = new
            self._last[i] = z
            self._t[i] += self._dt[i]
            fall = self.min_height[i] < p.min_height or self.max_tilt[i] > p.max_tilt
            success = float(np.hypot(*(new[:2] - self.goals[i]))) <= self.sim.goal_tolerance
            collision = bool(f["collision"][i])
            if collision or fall or success or not self._t[i] < self._limit:
                done[i] = True
                f["success"][i] = success and not collision and not fall
                f["fall"][i] = fall and not collision
                f["timeout"][i] = not (success or collision or fall)
                if self.film is not None and self._tick[i] % self.film_every:
                    self.film[i].append(team.data.qpos.copy())  # the end pose too
        return Step(done=done, reached=self._state.copy(), clearance=clear)

    def outcome(self) -> Outcome:
        f = self._flags
        return Outcome(success=f["success"], collision=f["collision"], timeout=f["timeout"],
                       fall=f["fall"], execution_time=self._t.copy(),
                       path_length=self._length.copy())


def run_episode(team: WalkingTeam, decide: Decide, goal: np.ndarray,
                sim: SimParams | None = None, trace: list[dict] | None = None
                ) -> EpisodeResult:
    """One closed-loop episode of ``decide`` in ``team`` towards ``goal (2,)`` (module doc).

    ``sim`` gives the time limit, goal tolerance and payload turn-rate limit (SimParams()
    by default); a ``trace`` list gets one dict per decision step (:class:`WalkingTeams`).
    """
    world = WalkingTeams([team], np.asarray(goal, dtype=float)[None], sim,
                         traces=None if trace is None else [trace])
    return walk(world, TeamDecisions([decide]))[0][0]


def walk(world: WalkingTeams, controller: Controller | MeasuredController,
         record: bool = False) -> tuple[list[EpisodeResult], EvalResult]:
    """Every team's episode in ``world`` (:func:`blct.worlds.run_episodes`): one
    :class:`EpisodeResult` per team (``wall_s``: the whole run's), and the loop's result
    (``record``: each team's measured states, start and end included)."""
    t_wall = time.perf_counter()
    r = run_episodes(world, controller, record=record)
    wall = time.perf_counter() - t_wall
    falls = np.zeros(world.num_envs, bool) if r.fall is None else r.fall
    end = world.state.numpy()
    n = world.num_envs
    clear = np.full(n, math.inf) if r.min_clearance is None else r.min_clearance
    near = np.zeros(n) if r.near_wall is None else r.near_wall
    return [EpisodeResult(
        success=bool(r.success[i]), collision=bool(r.collision[i]), fall=bool(falls[i]),
        timeout=bool(r.timeout[i]), execution_time=float(r.execution_time[i]),
        path_length=float(r.path_length[i]), planning_time=float(r.planning_time[i]),
        steps=int(r.decisions[i]), link_error_max=float(world.link_error_max[i]),
        wall_s=wall, min_height=float(world.min_height[i]),
        max_tilt=float(world.max_tilt[i]),
        final_distance=float(np.hypot(*(end[i, :2] - world.goals[i]))),
        touched=team.touched if r.collision[i] else "",
        min_clearance=float(clear[i]), near_wall_share=float(near[i]))
        for i, team in enumerate(world.teams)], r


def _own_velocity(s0, s1, dt: float) -> np.ndarray:
    """Own-frame (v_x, v_y, ω) of a robot over a step, from its poses at both ends."""
    d = s1.pos[:2] - s0.pos[:2]
    c, s = math.cos(s0.yaw), math.sin(s0.yaw)
    dyaw = (s1.yaw - s0.yaw + math.pi) % (2 * math.pi) - math.pi
    return np.array([(c * d[0] + s * d[1]) / dt, (-s * d[0] + c * d[1]) / dt, dyaw / dt])

