"""The single gym environment over the batched simulator (one environment, numpy in and
out); see :mod:`blct.envs`."""

from __future__ import annotations

from typing import Any, cast

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from torch import Tensor

from bilevel import STATUS_NAMES
from blct.envs.bounds import observation_bounds
from blct.envs.helpers import _check_actions, _fps, _RecordingSim
from blct.envs.pools import env_params, make_pool
from blct.envs.projector import LowerLevelProjector
from blct.viz.render import render_frame

__all__ = ["DQCTEnv"]


class DQCTEnv(gym.Env):
    """One DQCT environment (see the module docstring).

    Args:
        scenario: ``"left"``, ``"right"`` or ``"forward"``.
        render_mode: ``None`` or ``"rgb_array"``.
        lower_level: project the action through the lower-level QP before stepping.
        pool_size / pool_seed / split: the instances episodes draw from (:func:`make_pool`).
        params: :class:`~blct.config.SimParams` fields as a (nested) mapping.
        render_size: ``(width, height)`` of rendered frames.

    ``info`` of every step: ``qp_status`` / ``qp_status_name`` (``-1`` / ``"off"`` without
    the lower level), ``desired_command`` (``y``, physical units) and ``command`` (the
    projection sent to the simulator); at the end of an episode also ``episode_metrics``
    (success, collision, timeout, return, length, execution_time, path_length, instance)
    and ``is_success``. The observation returned with ``terminated`` / ``truncated`` is the
    terminal one and :meth:`render` then shows the terminal state.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        scenario: str = "left",
        render_mode: str | None = None,
        lower_level: bool = True,
        pool_size: int = 64,
        params: dict[str, Any] | None = None,
        split: str = "train",
        pool_seed: int = 0,
        render_size: tuple[int, int] = (480, 480),
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"unknown render_mode {render_mode!r}; valid: {self.metadata['render_modes']}"
            )
        sp = env_params(params)
        self.scenario = scenario
        self.render_mode = render_mode
        self.render_size = cast("tuple[int, int]", tuple(render_size))
        self.sim = _RecordingSim(make_pool(scenario, split, pool_size, pool_seed), 1, sp)
        self.project = LowerLevelProjector(sp, lower_level)
        self.metadata = {**type(self).metadata, "render_fps": _fps(sp.dt)}
        self.action_space = spaces.Box(-1.0, 1.0, (self.sim.act_dim,), np.float32)
        low, high = observation_bounds(self.sim)
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self._scale = self.sim.action_scale
        self._context: dict[str, Tensor] | None = None
        self._terminal: tuple[Tensor, int, str, int] | None = None
        self._trail: list[np.ndarray] = []

    @property
    def lower_level(self) -> bool:
        return self.project.enabled

    def _obs(self, obs: Tensor) -> np.ndarray:
        return obs.detach().cpu().numpy().astype(np.float32).reshape(self.sim.obs_dim)

    def _xy(self, state: Tensor) -> np.ndarray:
        return state[:2].detach().cpu().double().numpy()

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        options = dict(options or {})
        instance = options.pop("instance", None)
        if options:
            raise ValueError(f"unknown reset option(s) {sorted(options)}; valid: ['instance']")
        if instance is not None:
            if (isinstance(instance, bool) or not isinstance(instance, int | np.integer)
                    or not 0 <= instance < len(self.sim.pool)):  # (True was instance 1)
                raise ValueError(
                    f"instance must be an int in [0, {len(self.sim.pool)}), got {instance!r}"
                )
            self.sim.forced_instance = int(instance)
        try:
            obs, self._context = self.sim.reset(seed=int(self.np_random.integers(2**63 - 1)))
        finally:
            self.sim.forced_instance = None
        self._terminal = None
        self._trail = [self._xy(self.sim.state[0])]
        k = int(self.sim.index[0])
        info = {"instance": k, "solvable": bool(self.sim.pool.solvable[k])}
        return self._obs(obs[0]), info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._context is None:
            raise RuntimeError("call reset() before step()")
        a = _check_actions(action, (self.sim.act_dim,), self._scale)
        if self._terminal is not None:  # stepping on: the sim has already autoreset
            self._terminal = None
            self._trail = [self._xy(self.sim.state[0])]
        y = torch.as_tensor(a, dtype=self.sim.dtype)[None] * self._scale
        z, status = self.project(y, self._context)
        obs, reward, term, trunc, self._context, sim_info = self.sim.step(z)
        terminated, truncated = bool(term[0]), bool(trunc[0])
        status_code = -1 if status is None else int(status[0])
        info: dict[str, Any] = {
            "qp_status": status_code,
            "qp_status_name": "off" if status is None else STATUS_NAMES[status_code],
            "desired_command": y[0].double().numpy(),
            "command": z[0].double().numpy(),
        }
        if terminated or truncated:
            final = self.sim.final_state[0].clone()
            metrics = {k: float(v[0]) for k, v in sim_info["episode_metrics"].items()}
            outcome = next((k for k in ("success", "collision", "timeout") if metrics[k] > 0),
                           "")
            self._terminal = (final, int(self.sim.final_index[0]), outcome,
                              int(metrics["length"]))
            self._trail.append(self._xy(final))
            out = self._obs(sim_info["final_obs"][0])
            info["episode_metrics"] = metrics
            info["is_success"] = bool(metrics["success"] > 0)
        else:
            self._trail.append(self._xy(self.sim.state[0]))
            out = self._obs(obs[0])
        return out, float(reward[0]), terminated, truncated, info

    def render_rgb(
        self, rays: bool = False, size: tuple[int, int] | None = None, trail: bool = True
    ) -> np.ndarray:
        """The current (or, after the episode ended, terminal) frame, whatever render_mode."""
        kwargs: dict[str, Any] = {}
        if self._terminal is not None:
            state, instance, outcome, length = self._terminal
            t = length * self.sim.params.dt
            kwargs = {"state": state, "instance": instance,
                      "title": f"instance {instance}   t = {t:.1f} s   {outcome}"}
        return render_frame(
            self.sim, 0, np.stack(self._trail) if trail and self._trail else None, rays,
            size or self.render_size, **kwargs,
        )

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn(
                "calling render() without a render_mode; create the env with "
                "render_mode='rgb_array'"
            )
            return None
        return self.render_rgb()
