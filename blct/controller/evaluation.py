"""The onboard controller inside :func:`blct.experiments.evaluate.evaluate` (the
measured-state protocol: start / measure / decide) and the per-world factory the training
run's evaluation and the robustness worlds use."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from blct.config import SimParams
from blct.controller.actor import Actor, actor_from_state
from blct.controller.controller import Controller, _check_lower_supported
from blct.controller.errors import ControllerError
from blct.lower.modes import lower_context, policy_gradient


class EvaluateController:
    """A :class:`Controller` as a :func:`blct.experiments.evaluate.evaluate` controller: every step
    the
    robots' measured state is read off the simulator (``measure``, not timed: poses, lag
    states, the commands executed last, the maps) and the controller decides for the whole
    batch (``decide``, timed) — at batch one exactly one team's onboard decision."""

    def __init__(self, controller: Controller) -> None:
        self.controller = controller
        self._layouts: list[Any] | None = None

    def start(self, layouts: Sequence[Any]) -> None:
        if self._layouts is None or len(self._layouts) != len(layouts) or any(
                a is not b for a, b in zip(self._layouts, layouts)):
            self.controller.set_maps(layouts)
            self._layouts = list(layouts)

    @staticmethod
    def measure(sim: Any) -> tuple[np.ndarray, ...]:
        return (sim.state.double().numpy(), sim.robot_velocity().double().numpy(),
                sim.last_cmd.double().numpy(), sim.index.numpy())

    def decide(self, measured: tuple[np.ndarray, ...]) -> torch.Tensor:
        return torch.from_numpy(self.controller.batch(*measured)).float()

    def __call__(self, obs: Any, context: Any) -> torch.Tensor:
        raise TypeError("an onboard controller acts on the measured state: use it through "
                        "blct.experiments.evaluate.evaluate (start / measure / decide)")


class OnboardEvaluation:
    """Makes the :class:`EvaluateController` of one trained policy for each world it is
    evaluated in (:func:`blct.experiments.robustness.evaluate_world` passes the world's parameters:
    the robust lower level's lag prediction and tube are the world's nominal figures, as
    the simulator's own context builder uses them). One controller per distinct world,
    reused; ``fallback="solver"`` by default, so that evaluation measures the commands the
    policy was trained with (:mod:`blct.controller.controller`)."""

    takes_world = True  # evaluate_world calls it with the world's SimParams

    def __init__(self, actor: Actor, obs_rms: dict[str, Any] | None, clip_obs: float,
                 mode: str, params: SimParams, fallback: str = "solver",
                 backend: str = "numpy") -> None:
        self.actor, self.obs_rms, self.clip_obs, self.mode = actor, obs_rms, clip_obs, mode
        self.params, self.fallback, self.backend = params, fallback, backend
        self._made: list[tuple[SimParams, EvaluateController]] = []

    def __call__(self, params: SimParams | None = None) -> EvaluateController:
        p = self.params if params is None else params
        for known, made in self._made:
            if known == p:
                return made
        made = EvaluateController(Controller(p, self.actor, self.obs_rms, self.clip_obs,
                                             self.mode, self.backend, self.fallback))
        self._made.append((p, made))
        return made


def onboard_evaluation(ppo: Any, params: SimParams, lower: Any, fallback: str = "solver"
                       ) -> OnboardEvaluation | None:
    """The :class:`OnboardEvaluation` of a trained :class:`bilevel.rl.ppo.PPO` in world
    ``params`` with lower level ``lower`` (a run config's, typed or a dict), or ``None``
    where this controller does not implement that lower level (the NLS lower level, the
    braking cap): those runs are evaluated through the PPO policy
    (:func:`blct.experiments.evaluate.policy_controller`)."""
    if lower_context(lower) != "qp":
        return None
    try:
        _check_lower_supported(params)
    except ControllerError:
        return None
    rms = ppo.obs_rms.state_dict() if ppo.obs_rms is not None else None
    actor = actor_from_state(ppo.policy.state_dict())
    return OnboardEvaluation(actor, rms, float(ppo.config.clip_obs), policy_gradient(lower),
                             params, fallback)


def evaluate_controller(run_or_checkpoint: str | Path | Controller, **kwargs: Any
                        ) -> EvaluateController:
    """:class:`EvaluateController` of a run folder / checkpoint (``kwargs`` for
    :meth:`Controller.load`) or of a controller."""
    ctl = (run_or_checkpoint if isinstance(run_or_checkpoint, Controller)
           else Controller.load(run_or_checkpoint, **kwargs))
    return EvaluateController(ctl)

