"""The world a run is simulated in: its :class:`~blct.config.SimParams` from a run config
(:func:`sim_params`), and the same parameters in another locomotion *world*
(:func:`world_params`). Read alike by the onboard controller and the experiments, below
both.

A *world* is a locomotion model the commands are executed through: a preset name of
:mod:`blct.model.locomotion` (``"ideal"``, ``"go1"``, ``"go1_rough"``) or a
:class:`~blct.model.locomotion.LocomotionParams`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from blct.config import SimParams
from blct.model.locomotion import LocomotionParams, preset

__all__ = ["World", "sim_params", "world_name", "world_params", "is_ideal"]

World = Any  # a preset name (str) or a blct.model.locomotion.LocomotionParams


def sim_params(cfg: dict[str, Any]) -> SimParams:
    """The simulator parameters of run config ``cfg`` (its ``sim`` block)."""
    return SimParams.from_dict(cfg.get("sim") or {})


def world_name(world: World) -> str:
    return world if isinstance(world, str) else "custom"


def world_params(params: SimParams, world: World) -> SimParams:
    """``params`` with its locomotion replaced by ``world`` (and the plain tracking lag /
    noise of ``sim.tracking_*`` cleared: the world defines the whole locomotion)."""
    loco = preset(world) if isinstance(world, str) else world
    if not isinstance(loco, LocomotionParams):
        raise TypeError(f"a world is a preset name or a LocomotionParams, got {world!r}")
    return dataclasses.replace(params, tracking_tau=0.0, tracking_noise=0.0, locomotion=loco)


def is_ideal(world: World) -> bool:
    loco = preset(world) if isinstance(world, str) else world
    return bool(loco == preset("ideal"))
