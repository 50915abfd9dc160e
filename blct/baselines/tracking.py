"""One tracking controller for both planners' paths, and the planner-as-controller glue.

:class:`PathTracker` follows a time-parameterised reference in configuration space,
batched over environments: each path is timed at the team's limits
(:func:`~blct.baselines.paths.path_times`) and resampled every ``sample_dt``; each step the
team's progress ``s`` is the nearest reference sample in a forward window (monotone, so it
never jumps back), and the command is the reference's own motion over the next
``horizon`` seconds (feed-forward) plus a pull back onto the reference at ``s``
(feedback with time constant ``feedback_time``):

    q̇ = (r(s + horizon) − r(s)) / horizon + (r(s) − q) / feedback_time,

with angle errors wrapped (``ψ`` modulo π). With ``horizon`` one control step this is pure
pursuit of a carrot one step ahead, which does not cut the corners of the checked path
the way a long lookahead does (a 0.4 s lookahead clipped the inner corner of the
narrowest left turn); at the path's end the feed-forward vanishes and the feedback
settles the team on the last pose. The command is scaled uniformly into the robots'
velocity boxes (scaling, unlike projection, keeps the direction of motion, so the team
stays on the checked path), then passed through the
velocity-limit rows of the DQCT lower level (:func:`blct.lower.qp.box_only` with the
:class:`~blct.lower.qp.DQCTLowerLevel` objective and ``QPLayer("native", "detached")``),
as the baselines of docs/design.md §5 prescribe; for a scaled command that QP is a no-op up to
solver tolerance. Collision rows are *not* used: avoiding walls is the planner's job.

:class:`PlannedController` plans every instance before the episode (recording each
instance's planning time) and then acts as an :func:`blct.experiments.evaluate.evaluate` controller,
reading each environment's pose from its observation; :func:`evaluate_planner` adds the
planning time to evaluate's per-episode controller time.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

import numpy as np
import torch
from torch import Tensor

from bilevel.qp.layer import QPLayer
from blct.baselines.paths import PlanResult, densify, path_times
from blct.config import SimParams
from blct.experiments.evaluate import evaluate
from blct.lower.qp import DQCTLowerLevel, box_only
from blct.model.kinematics import saturate
from blct.scenarios import Layout, test_set
from blct.sim.observation import GOAL, GOAL_SCALE, HEADING_AT, REL_COS, REL_SIN
from blct.worlds import EvalResult

__all__ = ["Planner", "PathTracker", "PlannedController", "pose_from_obs", "evaluate_planner"]


class Planner(Protocol):
    """Anything with ``plan(layout) -> PlanResult`` (A*, RRT* or another planner)."""

    def plan(self, layout: Layout) -> PlanResult: ...


def _wrap(a: Tensor) -> Tensor:
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def _wrap_half(a: Tensor) -> Tensor:
    return torch.remainder(a + 0.5 * math.pi, math.pi) - 0.5 * math.pi


def pose_from_obs(obs: Tensor, goals: Tensor) -> Tensor:
    """Simulator states ``(N, 5)`` recovered from observations (layout of
    :mod:`blct.sim.observation`: the goal in the payload frame at ``GOAL``,
    ``(cos θ_p, sin θ_p)`` at ``HEADING``, ``cos(ψ_k − θ_p)`` at ``REL_COS`` and
    ``sin(ψ_k − θ_p)`` at ``REL_SIN``) and the known goals ``(N, 2)``."""
    obs = obs.to(torch.float64)
    goal_local = GOAL_SCALE * obs[:, GOAL]
    c, s = obs[:, HEADING_AT], obs[:, HEADING_AT + 1]
    th = torch.atan2(s, c)
    world = torch.stack([c * goal_local[:, 0] - s * goal_local[:, 1],
                         s * goal_local[:, 0] + c * goal_local[:, 1]], -1)
    xy = goals.to(torch.float64) - world
    rel = torch.atan2(obs[:, REL_SIN], obs[:, REL_COS])
    return torch.cat([xy, th[:, None], _wrap(th[:, None] + rel)], -1)


class PathTracker:
    """Batched pure-pursuit tracking of per-environment pose paths (module docstring).

    Args:
        paths: one ``(K, 4)`` lifted path per environment (a ``(K, 3)`` payload-pose path
            is read as single file, ``ψ = θ_p``), or ``None`` for an environment without a
            plan (it is commanded to stand still).
        params: simulator parameters (limits, time step).
        horizon: feed-forward horizon along the reference (s; default one control step).
        feedback_time: time constant of the pull back onto the reference (s).
        sample_dt: time resolution of the reference (s).
        window: how far ahead progress is searched each step (s).
        speed: fraction of the limit-speed timing the reference runs at.
    """

    def __init__(
        self,
        paths: Sequence[np.ndarray | None],
        params: SimParams | None = None,
        horizon: float | None = None,
        feedback_time: float = 0.3,
        sample_dt: float = 0.05,
        window: float = 1.0,
        speed: float = 1.0,
    ) -> None:
        self.params = params or SimParams()
        horizon = self.params.dt if horizon is None else horizon
        if min(horizon, feedback_time, sample_dt, window) <= 0 or not 0 < speed <= 1:
            raise ValueError("horizon, feedback_time, sample_dt, window must be > 0 and "
                             "speed in (0, 1]")
        self.feedback_time = feedback_time
        refs = [self._reference(p, sample_dt, speed) for p in paths]
        m = max([len(r) for r in refs if r is not None] + [1])
        N = len(paths)
        ref = np.zeros((N, m, 4))
        last = np.zeros(N, dtype=np.int64)
        for i, r in enumerate(refs):
            if r is not None:
                ref[i, : len(r)] = r
                ref[i, len(r):] = r[-1]
                last[i] = len(r) - 1
        self.ref = torch.as_tensor(ref)
        self.last = torch.as_tensor(last)
        self.has_path = torch.tensor([r is not None for r in refs])
        self.progress = torch.zeros(N, dtype=torch.long)
        self.window = max(1, int(round(window / sample_dt)))
        self.ahead = max(1, int(round(horizon / sample_dt)))
        self.horizon = self.ahead * sample_dt
        self.lower = DQCTLowerLevel(self.params, dtype=torch.float64)
        self.qp = QPLayer("native", "detached")

    def _reference(self, path: np.ndarray | None, sample_dt: float,
                   speed: float) -> np.ndarray | None:
        if path is None:
            return None
        path = np.asarray(path, dtype=np.float64)
        if path.ndim != 2 or path.shape[-1] not in (3, 4) or len(path) == 0:
            raise ValueError(f"a path must be (K, 3) or (K, 4), got shape {path.shape}")
        if path.shape[-1] == 3:  # payload poses only: single file
            path = np.concatenate([path, path[:, 2:3]], -1)
        dense = densify(path, 0.02, self.params.team)
        times = path_times(dense, self.params) / speed
        grid = np.arange(0.0, times[-1] + sample_dt, sample_dt)
        return np.stack([np.interp(grid, times, dense[:, k]) for k in range(4)], -1)

    def reset(self) -> None:
        """Start every environment at the beginning of its path again."""
        self.progress.zero_()

    def desired(self, state: Tensor) -> Tensor:
        """Unconstrained pursuit command ``(N, 5)`` for simulator states ``(N, 5)``."""
        st = state.to(torch.float64)
        N = st.shape[0]
        half = 0.5 * self.params.team.link_length
        # progress: the nearest reference sample in the forward window
        cand = (self.progress[:, None] + torch.arange(self.window)).minimum(self.last[:, None])
        poses = torch.gather(self.ref, 1, cand[..., None].expand(N, self.window, 4))
        d2 = (poses[..., :2] - st[:, None, :2]).square().sum(-1)
        d2 = d2 + (half * _wrap(poses[..., 2] - st[:, None, 2])).square()
        psi_err = _wrap_half(poses[..., 3:4] - st[:, None, 3:5])
        d2 = d2 + 0.36**2 * psi_err.square().mean(-1)
        self.progress = torch.gather(cand, 1, d2.argmin(1, keepdim=True))[:, 0]
        rows = torch.arange(N)
        here = self.ref[rows, self.progress]
        ahead = self.ref[rows, (self.progress + self.ahead).minimum(self.last)]
        ff = (ahead - here) / self.horizon  # lifted angles: plain differences
        T = self.feedback_time
        v_world = ff[:, :2] + (here[:, :2] - st[:, :2]) / T
        c, s = torch.cos(st[:, 2]), torch.sin(st[:, 2])
        v = torch.stack([c * v_world[:, 0] + s * v_world[:, 1],
                         -s * v_world[:, 0] + c * v_world[:, 1]], -1)
        w_p = ff[:, 2] + _wrap(here[:, 2] - st[:, 2]) / T
        w_k = ff[:, 3:4] + _wrap_half(here[:, 3:4] - st[:, 3:5]) / T
        z = torch.cat([v, w_p[:, None], w_k], -1)
        return torch.where(self.has_path[:, None], z, torch.zeros_like(z))

    def scale(self, state: Tensor, z: Tensor) -> Tensor:
        """Scale commands uniformly into every robot's own-frame box and the rate limits."""
        return saturate(state, z, self.params.team, self.params.lower.omega_payload_max)

    def __call__(self, state: Tensor, context: dict[str, Tensor]) -> Tensor:
        """Executed team command ``(N, 5)``: pursuit, uniform scaling, velocity-limit QP."""
        y = self.scale(state, self.desired(state))
        z, _ = self.qp(self.lower(y, box_only(context)))
        return z


class PlannedController:
    """Plan each instance up front, then track: an :func:`blct.experiments.evaluate.evaluate`
    controller.

    Environment ``i`` must run ``layouts[i]`` (as :func:`evaluate` arranges). One episode
    per environment: after an environment finishes, its commands are meaningless.

    Args:
        planner: :class:`AStarPlanner`, :class:`RRTStarPlanner` or any :class:`Planner`.
        layouts: the instances, in environment order.
        params: simulator parameters (also used by the tracker).
        **tracker: keyword arguments of :class:`PathTracker`.

    Attributes:
        plans: the :class:`PlanResult` of every instance.
        planning_time: ``(I,)`` planning wall time per instance (s).
    """

    def __init__(self, planner: Planner, layouts: Sequence[Layout],
                 params: SimParams | None = None, **tracker) -> None:
        self.params = params or SimParams()
        self.plans = [planner.plan(lay) for lay in layouts]
        self.planning_time = np.array([p.planning_time for p in self.plans])
        self.goals = torch.as_tensor(np.stack([lay.goal for lay in layouts]))
        paths = [p.path if p.success else None for p in self.plans]
        self.tracker = PathTracker(paths, self.params, **tracker)

    def __call__(self, obs: Tensor, context: dict[str, Tensor]) -> Tensor:
        state = pose_from_obs(obs, self.goals)
        return self.tracker(state, context).to(obs.dtype)


def evaluate_planner(
    planner: Planner,
    scenario: str,
    params: SimParams | None = None,
    instances: Sequence[Layout] | None = None,
    **tracker,
) -> tuple[EvalResult, list[PlanResult]]:
    """Plan and track every instance; the result's planning time is planning + tracking.

    Returns the :class:`~blct.experiments.evaluate.EvalResult` (one episode per instance) and the
    plans (for failure reasons and planner counters).
    """
    layouts = list(instances) if instances is not None else test_set(scenario)
    ctrl = PlannedController(planner, layouts, params, **tracker)
    result = evaluate(ctrl, scenario, params, instances=layouts)
    result.planning_time = result.planning_time + ctrl.planning_time
    return result, ctrl.plans
