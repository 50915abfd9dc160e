"""The native vector gym environment: ``num_envs`` environments in one batched simulator
(no Python loop over environments); see :mod:`blct.envs`."""

from __future__ import annotations

from typing import Any, cast

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from torch import Tensor

from blct.envs.bounds import observation_bounds
from blct.envs.helpers import _check_actions, _fps, _seed_int
from blct.envs.pools import env_params, make_pool
from blct.envs.projector import LowerLevelProjector
from blct.sim.simulator import DQCTSim
from blct.viz.render import render_frame

__all__ = ["DQCTVectorEnv"]


class DQCTVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` DQCT environments in one batched :class:`DQCTSim`.

    Same arguments as :class:`DQCTEnv`, plus ``num_envs``, ``max_episode_steps`` (sets the
    time limit; what ``gym.make_vec`` passes from the registration) and ``device``.
    Autoreset is ``SAME_STEP``: where an episode ends, the returned observation is the
    first of the next episode; the terminal one is in ``infos["final_obs"]`` (object array,
    set where ``infos["_final_obs"]``), the episode's metrics in ``infos["final_info"]
    ["episode_metrics"]`` (and ``infos["episode_metrics"]``), as ``SyncVectorEnv`` lays
    them out. ``infos["qp_status"]`` (``(N,)`` int, ``-1`` without the lower level) comes
    with every step. ``reset(seed=...)`` seeds the whole batch (a list of seeds is combined
    into one). ``render()`` returns a tuple of frames of the environments in
    :attr:`render_indices` (default: environment 0).
    """

    metadata = {
        "autoreset_mode": gym.vector.AutoresetMode.SAME_STEP,
        "render_modes": ["rgb_array"],
        "render_fps": 10,
    }

    def __init__(
        self,
        num_envs: int = 1,
        scenario: str = "left",
        render_mode: str | None = None,
        lower_level: bool = True,
        pool_size: int = 64,
        params: dict[str, Any] | None = None,
        split: str = "train",
        pool_seed: int = 0,
        max_episode_steps: int | None = None,
        device: str | torch.device = "cpu",
        render_size: tuple[int, int] = (480, 480),
    ) -> None:
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"unknown render_mode {render_mode!r}; valid: {self.metadata['render_modes']}"
            )
        sp = env_params(params, max_episode_steps)
        self.num_envs = num_envs
        self.scenario = scenario
        self.render_mode = render_mode
        self.render_size = cast("tuple[int, int]", tuple(render_size))
        self.render_indices: tuple[int, ...] = (0,)
        self.sim = DQCTSim(make_pool(scenario, split, pool_size, pool_seed), num_envs, sp,
                           device=device)
        self.device = self.sim.device
        self.project = LowerLevelProjector(sp, lower_level)
        self.metadata = {**type(self).metadata, "render_fps": _fps(sp.dt)}
        self.single_action_space = spaces.Box(-1.0, 1.0, (self.sim.act_dim,), np.float32)
        low, high = observation_bounds(self.sim)
        self.single_observation_space = spaces.Box(low, high, dtype=np.float32)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self.observation_space = gym.vector.utils.batch_space(
            self.single_observation_space, num_envs
        )
        self._scale = self.sim.action_scale
        self._context: dict[str, Tensor] | None = None

    @property
    def lower_level(self) -> bool:
        return self.project.enabled

    def _np(self, x: Tensor, dtype: Any) -> np.ndarray:
        return x.detach().cpu().numpy().astype(dtype)

    def reset(
        self,
        *,
        seed: int | list[int] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if options:
            raise ValueError(f"DQCTVectorEnv.reset takes no options, got {sorted(options)}")
        super().reset(seed=_seed_int(seed))
        obs, self._context = self.sim.reset(seed=int(self.np_random.integers(2**63 - 1)))
        all_envs = np.ones(self.num_envs, dtype=np.bool_)
        infos = {"instance": self._np(self.sim.index, np.int64), "_instance": all_envs}
        return self._np(obs, np.float32), infos

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self._context is None:
            raise RuntimeError("call reset() before step()")
        a = _check_actions(actions, (self.num_envs, self.sim.act_dim), self._scale)
        y = torch.as_tensor(a, dtype=self.sim.dtype, device=self.device) * self._scale
        z, status = self.project(y, self._context)
        obs, reward, term, trunc, self._context, sim_info = self.sim.step(z)
        n = self.num_envs
        if status is None:
            qp_status = np.full(n, -1, dtype=np.int64)
        else:
            qp_status = self._np(status, np.int64)
        infos: dict[str, Any] = {"qp_status": qp_status, "_qp_status": np.ones(n, np.bool_)}
        terminated, truncated = self._np(term, np.bool_), self._np(trunc, np.bool_)
        done = terminated | truncated
        if done.any():
            final = self._np(sim_info["final_obs"], np.float32)
            final_obs = np.full(n, None, dtype=object)
            for i in np.flatnonzero(done):
                final_obs[i] = final[i]
            metrics: dict[str, np.ndarray] = {}
            for key, value in sim_info["episode_metrics"].items():
                metrics[key] = self._np(value, np.float64)
                metrics[f"_{key}"] = done.copy()
            success = metrics["success"] > 0
            final_info = {
                "episode_metrics": metrics, "_episode_metrics": done.copy(),
                "is_success": success, "_is_success": done.copy(),
            }
            infos.update({
                "final_obs": final_obs, "_final_obs": done.copy(),
                "final_info": final_info, "_final_info": done.copy(),
                "episode_metrics": {k: v.copy() for k, v in metrics.items()},
                "_episode_metrics": done.copy(),
            })
        return (
            self._np(obs, np.float32), self._np(reward, np.float64), terminated, truncated,
            infos,
        )

    def render(self) -> tuple[np.ndarray, ...] | None:
        if self.render_mode is None:
            gym.logger.warn(
                "calling render() without a render_mode; create the env with "
                "render_mode='rgb_array'"
            )
            return None
        return tuple(render_frame(self.sim, i, size=self.render_size)
                     for i in self.render_indices)
