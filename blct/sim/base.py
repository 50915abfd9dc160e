"""The simulator's state: its per-environment fields, their limits, and the typed core
every part of :class:`~blct.sim.simulator.DQCTSim` builds on (instance caches, frames).

:class:`SimCore` declares the attributes the parts share, so each part
(:mod:`blct.sim.validation`, :mod:`blct.sim.dynamics`, :mod:`blct.sim.observing`,
:mod:`blct.sim.simulator`) is a class of its own file in one linear chain of
inheritance, and the type checker sees every attribute.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from blct.config import SimParams
from blct.model.geometry import any_overlap
from blct.model.kinematics import robot_positions, team_boxes
from blct.model.locomotion import N_STEP_PARAMS
from blct.scenarios import LayoutBatch

if TYPE_CHECKING:
    from blct.sim.compiled_world import CompiledWorld

__all__ = ["CONTEXTS", "LOCOMOTION_FIELDS", "STATE_LIMIT", "STEPS_LIMIT", "SimCore"]

CONTEXTS = ("qp", "nls")

STATE_LIMIT = 1e6
"""Largest magnitude of a valid state entry: positions (m), angles (rad), commands,
tracked velocities, the geodesic distance. The simulator's own states stay far inside
(maps span metres, angles are wrapped to (−π, π]); beyond it float32 geometry is
meaningless and, further out, squared distances and angle differences overflow."""

# The per-environment fields of a state: trailing shape, floating (else int64), and what
# their values must be: "bounded" within ±STATE_LIMIT, "nonneg" in [0, locomotion.PARAM_LIMIT],
# "finite" only finite (None: integers, checked on their own).
_FIELDS: dict[str, tuple[tuple[int, ...], bool, str | None]] = {
    "state": ((5,), True, "bounded"),
    "last_cmd": ((5,), True, "bounded"),
    "robot_vel": ((2, 2), True, "bounded"),  # the plain tracking model's lag state
    # the locomotion model (blct.model.locomotion), per robot: the lag state (own-frame v_x, v_y,
    # ω), the drift, the episode's bias, yaw-rate scale error and sway phase, and the
    # parameters drawn for the episode (blct.model.locomotion.STEP_PARAMS)
    "loco_vel": ((2, 3), True, "bounded"),
    "loco_drift": ((2, 3), True, "bounded"),
    "loco_bias": ((2, 3), True, "bounded"),
    "loco_yaw_error": ((2,), True, "bounded"),
    "loco_phase": ((2,), True, "bounded"),
    "loco_params": ((2, N_STEP_PARAMS), True, "nonneg"),
    "index": ((), False, None),
    "steps": ((), False, None),
    "ep_return": ((), True, "finite"),
    "path_length": ((), True, "finite"),
    "prev_dist": ((), True, "bounded"),
}
LOCOMOTION_FIELDS = tuple(name for name in _FIELDS if name.startswith("loco_"))
# The order of blct.sim.check_kernel.first_invalid's field codes.
_CHECKED = ("index", "steps", "state", "last_cmd", "robot_vel", *LOCOMOTION_FIELDS,
            "prev_dist", "ep_return", "path_length", "action")
STEPS_LIMIT = 2**62  # step counts beyond it would overflow (and never truncate)


class SimCore:
    """The attributes and small helpers shared by the simulator's parts (no behaviour of
    its own: :class:`~blct.sim.simulator.DQCTSim` sets everything in ``__init__``)."""

    params: SimParams
    context_kind: str
    device: torch.device
    dtype: torch.dtype
    pool: LayoutBatch
    num_envs: int
    fixed_assignment: bool
    generator: torch.Generator
    ray_dirs: Tensor  # (R, 2): body index, angle in the body's frame
    obs_dim: int
    act_dim: int
    action_scale: Tensor
    _huge_command: float
    _D: Tensor
    _specs: list[tuple[str, tuple[int, ...], torch.dtype]]
    _world: CompiledWorld | None
    _no_action: np.ndarray
    _cache_index: Tensor | None
    _ready: bool
    _walls: Tensor
    _wall_mask: Tensor
    _goal: Tensor
    # the per-environment fields (_FIELDS), allocated by DQCTSim._allocate
    state: Tensor
    last_cmd: Tensor
    robot_vel: Tensor
    loco_vel: Tensor
    loco_drift: Tensor
    loco_bias: Tensor
    loco_yaw_error: Tensor
    loco_phase: Tensor
    loco_params: Tensor
    index: Tensor
    steps: Tensor
    ep_return: Tensor
    path_length: Tensor
    prev_dist: Tensor

    def _refresh_instances(self) -> None:
        """Per-environment copies of its instance's walls, mask and goal.

        Every torch step reads them several times (collision test, barrier rows, rays,
        reward); they change only when an environment draws a new instance, so they are
        rebuilt only when ``index`` differs from the one they were built for (also after
        an in-place edit of it): once per public call, after :meth:`_validate`.
        """
        if self._cache_index is None or not torch.equal(self._cache_index, self.index):
            self._walls = self.pool.walls[self.index]
            self._wall_mask = self.pool.wall_mask[self.index]
            self._goal = self.pool.goal[self.index]
            self._cache_index = self.index.clone()

    def _instances(self) -> tuple[Tensor, Tensor, Tensor]:
        """The caches (walls, mask, goal), made current by the public call's refresh."""
        return self._walls, self._wall_mask, self._goal

    def _collided(self) -> Tensor:
        walls, mask, _ = self._instances()
        return any_overlap(self.bodies(), walls, mask)

    def bodies(self) -> Tensor:
        return team_boxes(self._wrapped(), self.params.team)

    def _wrapped(self) -> Tensor:
        return self._wrap(self.state)

    @staticmethod
    def _wrap(state: Tensor) -> Tensor:
        """The state with headings beyond ±2π wrapped to (−π, π] for the torch path: the
        same poses, but float32 sums of huge angles (ψ − θ, θ + ω·Δt, ray angles) lose
        their precision (a heading of 7e4 is off by 4e-3 rad after one addition). The
        compiled kernels work in float64 from the same values. The simulator's own states
        are wrapped already (untouched, bit for bit)."""
        ang = state[:, 2:]
        wrapped = torch.where(ang.abs() > 2 * math.pi, torch.atan2(torch.sin(ang), torch.cos(ang)),
                              ang)
        return torch.cat([state[:, :2], wrapped], -1)

    def robot_positions(self) -> Tensor:
        return robot_positions(self.state, self.params.team.link_length)
