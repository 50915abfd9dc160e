"""The closed loop in the planar world: any method of the project, from the measured state.

:class:`PlanarTeams` runs one :class:`~blct.physics.planar.PlanarTeam` per instance in
lock-step and offers what :mod:`blct.experiments.evaluate`'s controllers read off the kinematic
simulator, computed from the MuJoCo state:

* for an onboard controller (:class:`blct.controller.evaluation.EvaluateController`: BLCT and RL,
  ``start / measure / decide``) the attributes its ``measure`` reads — ``state``,
  ``robot_velocity()``, ``last_cmd``, ``index`` — so the *same* object that runs on the
  kinematic simulator runs here, unchanged;
* for a controller of observations (the planners' :class:`~blct.baselines.PlannedController`
  through the shared tracker, or a PPO policy) the observation and lower-level context at
  the measured state, through the kinematic simulator's public
  :meth:`blct.sim.simulator.DQCTSim.observe_at` (the simulator is only the observation model here:
  it is never stepped).

:func:`run_episodes` is :func:`blct.experiments.evaluate.evaluate` in this world: one episode per
instance, the same outcome definitions (success: payload centre within
``goal_tolerance`` after a control step; collision: a team–wall contact during the step,
unless the step succeeded; timeout: ``max_steps`` steps without either), the same
metrics (execution time, payload path length, planning time as the controller's wall
time shared among the active teams, minimum clearance and time near a wall from the
kinematic geometry at the measured poses) in an :class:`~blct.experiments.evaluate.EvalResult`.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from blct import scenarios
from blct.config import SimParams
from blct.experiments.evaluate import NEAR_WALL, EvalResult
from blct.physics.model import PlanarParams
from blct.physics.planar import PlanarTeam
from blct.sim.simulator import DQCTSim


class PlanarTeams:
    """One MuJoCo team per layout, stepped in lock-step (module docstring).

    Args:
        layouts: the instances (team ``i`` on ``layouts[i]``).
        sim: the kinematic parameters of the method (limits, control step; the
            observation model's lower-level options).
        params: the planar world (masses, actuators, substeps).
        context: the lower level the controller's observations are for (``"qp"`` or
            ``"nls"``, as :class:`~blct.sim.simulator.DQCTSim`).
    """

    def __init__(self, layouts: Sequence[scenarios.Layout], sim: SimParams | None = None,
                 params: PlanarParams | None = None, context: str = "qp") -> None:
        self.layouts = list(layouts)
        self.params_sim = sim or SimParams()
        self.params = params or PlanarParams()
        self.teams = [PlanarTeam(lay, self.params_sim, self.params) for lay in self.layouts]
        n = len(self.teams)
        self.observer = DQCTSim(scenarios.stack(self.layouts), n, self.params_sim,
                                fixed_assignment=True, context=context)
        self.observer.reset(seed=0)
        self.index = torch.arange(n)
        self._last = np.zeros((n, 5))
        self.goals = np.stack([np.asarray(lay.goal, np.float64) for lay in self.layouts])

    @property
    def num_envs(self) -> int:
        return len(self.teams)

    def reset(self) -> None:
        for t in self.teams:
            t.reset()
        self._last[:] = 0.0

    # ------------------------------------------- what EvaluateController.measure reads
    @property
    def state(self) -> torch.Tensor:
        """``(N, 5)`` measured poses (float64)."""
        return torch.from_numpy(np.stack([t.state() for t in self.teams]))

    def robot_velocity(self) -> torch.Tensor:
        """``(N, 2, 3)`` measured own-frame velocities (forward, lateral, yaw rate)."""
        return torch.from_numpy(np.stack([t.velocity() for t in self.teams]))

    @property
    def last_cmd(self) -> torch.Tensor:
        """``(N, 5)`` the (saturated) command each team executed last."""
        return torch.from_numpy(self._last.copy())

    # ------------------------------------------- what an observation controller reads
    def observe(self) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Observation and context at the measured state (:meth:`DQCTSim.observe_at`)."""
        dt = self.observer.dtype
        return self.observer.observe_at(self.state.to(dt), self.last_cmd.to(dt), self.index,
                                        self.robot_velocity().to(dt))

    def clearance(self, envs: np.ndarray, states: np.ndarray) -> np.ndarray:
        """Smallest body–wall distance of teams ``envs`` at poses ``states``."""
        return self.observer.clearance(torch.as_tensor(envs, dtype=torch.long),
                                       torch.as_tensor(states)).double().numpy()

    def step(self, i: int, z: np.ndarray) -> tuple[np.ndarray, bool]:
        """Team ``i`` executes ``z``; returns its saturated command and contact flag."""
        zs, contact = self.teams[i].step(z)
        self._last[i] = zs
        return zs, contact


def run_episodes(controller: Any, layouts: Sequence[scenarios.Layout],
                 sim: SimParams | None = None, params: PlanarParams | None = None,
                 context: str = "qp", record: bool = False, scenario: str = "",
                 progress: Any = None) -> EvalResult:
    """One episode per layout in the planar world (module docstring); ``controller`` as
    :func:`blct.experiments.evaluate.evaluate` takes it. ``record`` keeps every team's measured
    states
    (``trajectories``, start and end included); ``progress`` (a tqdm bar) is advanced by
    one per finished episode."""
    sim = sim or SimParams()
    world = PlanarTeams(layouts, sim, params, context)
    world.reset()
    n = world.num_envs
    measured = hasattr(controller, "decide")
    if measured:
        controller.start(list(layouts))
    finished = np.zeros(n, bool)
    out = {k: np.zeros(n) for k in ("success", "collision", "timeout", "execution_time",
                                    "path_length")}
    planning, decisions, near = np.zeros(n), np.zeros(n), np.zeros(n)
    states = world.state.numpy()
    min_clear = world.clearance(np.arange(n), states)
    trails = [[states[i].copy()] for i in range(n)]
    steps = np.zeros(n, np.int64)
    for _ in range(sim.max_steps + 1):
        active = np.nonzero(~finished)[0]
        if active.size == 0:
            break
        if measured:
            m = controller.measure(world)
            t0 = time.perf_counter()
            action = controller.decide(m)
        else:
            obs, ctx = world.observe()
            t0 = time.perf_counter()
            action = controller(obs, ctx)
        elapsed = time.perf_counter() - t0
        planning[active] += elapsed / active.size
        decisions[active] += 1
        action = np.asarray(torch.as_tensor(action).double().cpu().numpy())
        before = states
        states = states.copy()
        contact = np.zeros(n, bool)
        for i in active:
            _, contact[i] = world.step(int(i), action[i])
            states[i] = world.teams[i].state()
        steps[active] += 1
        out["path_length"][active] += np.linalg.norm(states[active, :2] - before[active, :2],
                                                     axis=-1)
        success = np.linalg.norm(states[:, :2] - world.goals, axis=-1) <= sim.goal_tolerance
        collision = contact & ~success
        timeout = (steps >= sim.max_steps) & ~success & ~collision
        clear = world.clearance(active, states[active])
        min_clear[active] = np.minimum(min_clear[active], clear)
        near[active] += clear < NEAR_WALL
        if record:
            for i in active:
                trails[i].append(states[i].copy())
        done = np.zeros(n, bool)
        done[active] = (success | collision | timeout)[active]
        out["success"][done] = success[done]
        out["collision"][done] = collision[done]
        out["timeout"][done] = timeout[done]
        out["execution_time"][done] = steps[done] * sim.dt
        finished |= done
        if progress is not None and done.any():
            progress.update(int(done.sum()))
    return EvalResult(
        scenario=scenario or (layouts[0].scenario if layouts else ""),
        success=out["success"].astype(bool), collision=out["collision"].astype(bool),
        timeout=out["timeout"].astype(bool), execution_time=out["execution_time"],
        path_length=out["path_length"], planning_time=planning, decisions=decisions,
        solvable=np.array([lay.solvable for lay in layouts]),
        trajectories=[np.stack(t) for t in trails] if record else [],
        min_clearance=min_clear, near_wall=near / np.maximum(decisions, 1))
