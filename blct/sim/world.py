"""The kinematic simulator as a :class:`blct.worlds.World`, for the evaluation's episode loop.

:class:`~blct.sim.simulator.DQCTSim`'s own ``reset`` / ``step`` are the training
environment's (:class:`bilevel.rl.envs.BatchedEnv`: rewards, autoreset, the observation
returned by the step); :class:`KinematicWorld` puts the world interface over them without
changing a number: the observation and context are the ones the last ``reset`` / ``step``
returned, the measured state is the simulator's own, every environment is stepped (those
whose episode ended run their next one, as in training, so the generator's draws are the
same), the pose an ended episode reached is ``info["final_state"]`` and its outcome the
step's ``episode_metrics``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from blct.scenarios import Layout
from blct.sim.simulator import DQCTSim
from blct.worlds import Outcome, Step

__all__ = ["KinematicWorld"]


class KinematicWorld:
    """:class:`~blct.sim.simulator.DQCTSim` ``sim`` as a world (module docstring);
    ``layouts`` are its pool's instances where known (a measured-state controller needs
    them; they tag the solvable ones)."""

    def __init__(self, sim: DQCTSim, layouts: Sequence[Layout] | None = None) -> None:
        self.sim = sim
        self._layouts = layouts
        self._observed: tuple[Tensor, Any] | None = None
        self._ended: dict[str, Tensor] = {}

    @property
    def num_envs(self) -> int:
        return self.sim.num_envs

    @property
    def layouts(self) -> Sequence[Layout] | None:
        return self._layouts

    @property
    def max_steps(self) -> int:
        return self.sim.params.max_steps

    def reset(self, seed: int | None = 0) -> None:
        self._observed = self.sim.reset(seed=seed)
        self._ended = {}

    @property
    def state(self) -> Tensor:
        return self.sim.state

    def robot_velocity(self) -> Tensor:
        return self.sim.robot_velocity()

    @property
    def last_cmd(self) -> Tensor:
        return self.sim.last_cmd

    @property
    def index(self) -> Tensor:
        return self.sim.index

    def observe(self) -> tuple[Tensor, Any]:
        if self._observed is None:
            raise RuntimeError("KinematicWorld.observe before reset")
        return self._observed

    def clearance(self) -> np.ndarray:
        return self.sim.clearance().cpu().numpy().astype(np.float64)

    def step(self, action: Tensor, active: np.ndarray) -> Step:
        """Every environment executes its row of ``action`` (in the simulator's dtype)."""
        sim = self.sim
        obs, _, term, trunc, context, info = sim.step(action.to(sim.device, sim.dtype))
        self._observed = obs, context
        running = torch.from_numpy(np.asarray(active, bool))
        done = (term | trunc).cpu() & running
        final = info.get("final_state")  # reported whenever an episode ended
        reached = (sim.state if final is None else final).clone()
        if bool(done.any()):
            self._ended = info["episode_metrics"]
        return Step(done=done.numpy(), reached=reached.cpu().numpy(),
                    clearance=self._clearance(reached, running))

    def _clearance(self, reached: Tensor, running: Tensor) -> np.ndarray:
        """Clearance at ``reached`` of the running environments only (``inf`` for the
        others: their episodes are over and nothing reads them); each value equals the
        whole batch's (:meth:`DQCTSim.clearance`)."""
        clear = np.full(self.num_envs, np.inf)
        envs = running.nonzero().squeeze(-1)
        if envs.numel() > 0:
            clear[envs.numpy()] = self.sim.clearance(envs, reached[envs]).cpu().numpy()
        return clear

    def outcome(self) -> Outcome:
        """The ``episode_metrics`` of the last step where an episode ended (zeros before)."""
        if not self._ended:
            zero = np.zeros(self.num_envs)
            return Outcome(success=zero, collision=zero, timeout=zero, execution_time=zero,
                           path_length=zero)
        m = {k: v.cpu().numpy() for k, v in self._ended.items()}
        return Outcome(success=m["success"], collision=m["collision"], timeout=m["timeout"],
                       execution_time=m["execution_time"], path_length=m["path_length"],
                       metrics=m)
