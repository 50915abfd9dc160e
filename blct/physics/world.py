"""The planar MuJoCo world as a :class:`blct.worlds.World`: any method of the project, from
the measured state, through the one episode loop (:func:`blct.worlds.run_episodes`).

:class:`PlanarTeams` runs one :class:`~blct.physics.planar.PlanarTeam` per instance in
lock-step and offers what the controllers read off the kinematic simulator, computed from
the MuJoCo state:

* for an onboard controller (:class:`blct.controller.evaluation.EvaluateController`: BLCT and RL,
  ``start / measure / decide``) the measured state — ``state``, ``robot_velocity()``,
  ``last_cmd``, ``index`` — so the *same* object that runs on the kinematic simulator runs
  here, unchanged;
* for a controller of observations (the planners' :class:`~blct.baselines.PlannedController`
  through the shared tracker, or a PPO policy) the observation and lower-level context at
  the measured state, through the kinematic simulator's public
  :meth:`blct.sim.simulator.DQCTSim.observe_at` (the simulator is only the observation model here:
  it is never stepped).

Its outcomes are the kinematic evaluation's definitions (success: payload centre within
``goal_tolerance`` after a control step; collision: a team–wall contact during the step,
unless the step succeeded; timeout: ``max_steps`` steps without either), execution time
and payload path length from the measured poses, clearance from the kinematic geometry at
the measured poses.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from blct import scenarios
from blct.config import SimParams
from blct.physics.model import PlanarParams
from blct.physics.planar import PlanarTeam
from blct.sim.simulator import DQCTSim
from blct.worlds import Outcome, Step


class PlanarTeams:
    """One MuJoCo team per layout, stepped in lock-step (module docstring).

    Args:
        layouts: the instances (team ``i`` on ``layouts[i]``).
        sim: the kinematic parameters of the method (limits, control step, time limit,
            goal tolerance; the observation model's lower-level options).
        params: the planar world (masses, actuators, substeps).
        context: the lower level the controller's observations are for (``"qp"`` or
            ``"nls"``, as :class:`~blct.sim.simulator.DQCTSim`).
    """

    def __init__(self, layouts: Sequence[scenarios.Layout], sim: SimParams | None = None,
                 params: PlanarParams | None = None, context: str = "qp") -> None:
        self._layouts = list(layouts)
        self.params_sim = sim or SimParams()
        self.params = params or PlanarParams()
        self.teams = [PlanarTeam(lay, self.params_sim, self.params) for lay in self._layouts]
        n = len(self.teams)
        self.observer = DQCTSim(scenarios.stack(self._layouts), n, self.params_sim,
                                fixed_assignment=True, context=context)
        self.observer.reset(seed=0)
        self._index = torch.arange(n)
        self._last = np.zeros((n, 5))
        self.goals = np.stack([np.asarray(lay.goal, np.float64) for lay in self._layouts])
        self._states = np.zeros((n, 5))
        self._steps = np.zeros(n, np.int64)
        self._ended = {k: np.zeros(n) for k in ("success", "collision", "timeout",
                                                "execution_time", "path_length")}

    @property
    def num_envs(self) -> int:
        return len(self.teams)

    @property
    def layouts(self) -> list[scenarios.Layout]:
        return self._layouts

    @property
    def max_steps(self) -> int:
        return self.params_sim.max_steps

    def reset(self, seed: int | None = 0) -> None:
        """Every team at rest at its start (``seed`` is not used: nothing is drawn)."""
        for t in self.teams:
            t.reset()
        self._last[:] = 0.0
        self._states = np.stack([t.state() for t in self.teams])
        self._steps[:] = 0
        for v in self._ended.values():
            v[:] = 0.0

    # ------------------------------------------- the measured state
    @property
    def state(self) -> torch.Tensor:
        """``(N, 5)`` measured poses (float64)."""
        return torch.from_numpy(self._states.copy())

    def robot_velocity(self) -> torch.Tensor:
        """``(N, 2, 3)`` measured own-frame velocities (forward, lateral, yaw rate)."""
        return torch.from_numpy(np.stack([t.velocity() for t in self.teams]))

    @property
    def last_cmd(self) -> torch.Tensor:
        """``(N, 5)`` the (saturated) command each team executed last."""
        return torch.from_numpy(self._last.copy())

    @property
    def index(self) -> torch.Tensor:
        return self._index

    # ------------------------------------------- what an observation controller reads
    def observe(self) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Observation and context at the measured state (:meth:`DQCTSim.observe_at`)."""
        dt = self.observer.dtype
        return self.observer.observe_at(self.state.to(dt), self.last_cmd.to(dt), self._index,
                                        self.robot_velocity().to(dt))

    def clearance(self) -> np.ndarray:
        return self._clearance(np.arange(self.num_envs), self._states)

    def _clearance(self, envs: np.ndarray, states: np.ndarray) -> np.ndarray:
        """Smallest body–wall distance of teams ``envs`` at poses ``states``."""
        return self.observer.clearance(torch.as_tensor(envs, dtype=torch.long),
                                       torch.as_tensor(states)).double().numpy()

    # ------------------------------------------- dynamics and outcomes
    def step(self, action: torch.Tensor, active: np.ndarray) -> Step:
        """The running teams execute their rows of ``action``; the others stand."""
        sim = self.params_sim
        n = self.num_envs
        z = np.asarray(torch.as_tensor(action).double().cpu().numpy())
        running = np.flatnonzero(active)
        before = self._states
        states = before.copy()
        contact = np.zeros(n, bool)
        for i in running:
            self._last[i], contact[i] = self.teams[i].step(z[i])
            states[i] = self.teams[i].state()
        self._states = states
        self._steps[running] += 1
        ended = self._ended
        ended["path_length"][running] += np.linalg.norm(
            states[running, :2] - before[running, :2], axis=-1)
        success = np.linalg.norm(states[:, :2] - self.goals, axis=-1) <= sim.goal_tolerance
        collision = contact & ~success
        timeout = (self._steps >= sim.max_steps) & ~success & ~collision
        clear = np.full(n, np.inf)
        clear[running] = self._clearance(running, states[running])
        done = np.zeros(n, bool)
        done[running] = (success | collision | timeout)[running]
        ended["success"][done] = success[done]
        ended["collision"][done] = collision[done]
        ended["timeout"][done] = timeout[done]
        ended["execution_time"][done] = self._steps[done] * sim.dt
        return Step(done=done, reached=states, clearance=clear)

    def outcome(self) -> Outcome:
        e = self._ended
        return Outcome(success=e["success"], collision=e["collision"], timeout=e["timeout"],
                       execution_time=e["execution_time"], path_length=e["path_length"])
