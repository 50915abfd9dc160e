"""Evaluate a controller on a scenario's fixed test instances in the kinematic simulator
(one episode each, all in one batch).

:func:`evaluate` builds the :class:`~blct.sim.simulator.DQCTSim` of the instances and runs
them through the one episode loop (:func:`blct.worlds.run_episodes`, on
:class:`blct.sim.world.KinematicWorld`), whose docstring defines the controllers it takes
(of observations, or of the measured state: the onboard controller) and the metrics; the
learned policies are wrapped by :func:`policy_controller`.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from blct import scenarios
from blct.config import SimParams
from blct.sim.simulator import DQCTSim
from blct.sim.world import KinematicWorld
from blct.worlds import Controller, EvalResult, MeasuredController, run_episodes

__all__ = ["evaluate", "policy_controller"]


def policy_controller(ppo: Any, deterministic: bool = True) -> Controller:
    """Wrap a trained :class:`bilevel.rl.ppo.PPO` (with its observation normaliser)."""

    def act(obs: Tensor, context: Any) -> Tensor:
        return ppo.predict(obs, context, deterministic=deterministic)

    return act


@torch.no_grad()
def evaluate(
    controller: Controller | MeasuredController,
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
    return run_episodes(KinematicWorld(sim, layouts), controller, scenario, record=record,
                        seed=seed)
