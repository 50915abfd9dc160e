"""The batched DQCT simulator: tensors in, tensors out, every environment in lock-step.

It implements :class:`bilevel.rl.envs.BatchedEnv`, so PPO trains on it directly; the
gymnasium adapters in :mod:`blct.envs` wrap it. Each environment runs one map instance
from a pool (a :class:`~blct.scenarios.LayoutBatch`); on autoreset it draws a new one.

The action is the command *to execute* ``z = (v_x, v_y, ω_p, ω₁, ω₂)`` (payload-frame
linear velocity). With a lower level in the policy it is already the QP's projection;
the simulator additionally saturates it uniformly so each robot's own-frame limits hold
(the locomotion controller cannot exceed them), which is a no-op for projected commands
and the "velocity box only" clip of the plain-RL baseline.

What the robots make of the command is the locomotion model's (``params.locomotion``,
:mod:`blct.model.locomotion`: lag per own-frame axis, acceleration limits, drift, bias, noise,
gait sway, yaw-rate error, domain randomisation; ideal by default), or the plain tracking
model's (``tracking_tau`` / ``tracking_noise``). The model's state is part of the
simulator's (the ``loco_*`` fields, drawn from its seeded generator at each reset,
validated and saved like the rest); :meth:`DQCTSim.robot_velocity` is the robots' lag
state. For worlds outside (MuJoCo, a real team) :meth:`DQCTSim.observe_at` gives the
observation and lower-level context at a measured state, and ``info["final_state"]``
the pose each finished episode ended in.

Inputs are validated before anything is stepped, so an error leaves the simulator as it
was (and :meth:`DQCTSim.reset` always recovers): ``step`` before ``reset`` is a
``RuntimeError``; an action of the wrong type, shape, dtype or device, or with a NaN/inf,
raises; so does a state — edited in place, reassigned or restored — whose instance indices
do not fit the pool (the compiled kernels index it without bounds checks), or whose
entries are NaN, inf or beyond ±:data:`STATE_LIMIT` (the contract for non-finite states:
a clear ``ValueError`` naming the field and environments, never NaN rewards). Every state
within it gives finite observations, rewards and contexts, for any finite action.

The class is assembled from one part per file, a linear chain of bases:
:mod:`blct.sim.base` (the state table, typed attributes, instance caches),
:mod:`blct.sim.validation`, :mod:`blct.sim.dynamics` (saturation, tracking and locomotion
models, the step's integration and reward), :mod:`blct.sim.observing` (observation,
context, queries, :meth:`~DQCTSim.observe_at`) and this module (construction, reset, step,
state dicts). The observation's layout is :mod:`blct.sim.observation`'s.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

from bilevel._numba import Kernel
from blct.config import SimParams
from blct.model.compiled import kernel_applies
from blct.model.kinematics import robot_velocity_matrix
from blct.model.locomotion import sample_episode
from blct.scenarios import LayoutBatch
from blct.sim import observation as obs_layout
from blct.sim.base import _FIELDS, CONTEXTS, LOCOMOTION_FIELDS
from blct.sim.compiled_world import saturation_rescale
from blct.sim.observing import Observing

__all__ = ["DQCTSim"]


class DQCTSim(Observing):
    """Batched dual-quadruped transport (see the module docstring).

    Args:
        pool: the map instances environments draw from.
        num_envs: number of parallel environments.
        params: simulation, team, lower-level and reward parameters.
        seed: seed of instance draws and of the locomotion model's draws.
        fixed_assignment: environment i always runs instance ``i % len(pool)`` (for
            evaluation on a fixed test set) instead of random draws.
        device / dtype: where and in what precision (float32 or float64) to simulate.
        context: which lower level the context is for: ``"qp"`` (the QP's constraint rows,
            :func:`blct.lower.qp.constraint_rows`) or ``"nls"`` (velocity rows, state
            and nearest walls, :func:`blct.lower.nls.nls_context`).
        kernel: run step, observation and context as compiled per-environment kernels
            (:mod:`blct.sim.step_kernels`, same formulas in float64): ``"auto"`` (default) on
            CPU when numba is importable, ``"torch"`` the batched torch path (the reference,
            and the GPU path), ``"numba"`` requires the kernels.
    """

    metadata_fps = 10

    def __init__(
        self,
        pool: LayoutBatch,
        num_envs: int,
        params: SimParams | None = None,
        seed: int = 0,
        fixed_assignment: bool = False,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
        context: str = "qp",
        kernel: Kernel = "auto",
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        if context not in CONTEXTS:
            raise ValueError(f"unknown context {context!r}; choose one of {CONTEXTS}")
        if dtype not in (torch.float32, torch.float64):  # (float16: reset() failed in torch)
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype!r}")
        self.context_kind = context
        self.params = params or SimParams()
        # The device tensors report ("cuda:0", not "cuda"): compared against on every step.
        self.device = torch.empty(0, device=device).device
        self.dtype = dtype
        self.pool = _trim_wall_padding(pool.to(self.device, dtype))
        self.num_envs = num_envs
        self.fixed_assignment = fixed_assignment
        self.generator = torch.Generator(device="cpu").manual_seed(seed)
        p = self.params
        self.ray_dirs = self._ray_directions()
        self.obs_dim = obs_layout.obs_dim(self.ray_dirs.shape[0])
        self.act_dim = 5
        self.action_scale = torch.tensor(
            [p.team.vx_max, p.team.vy_max, p.lower.omega_payload_max, p.team.omega_max,
             p.team.omega_max], dtype=dtype, device=self.device)
        self._huge_command = saturation_rescale(p)
        self._D = robot_velocity_matrix(p.team.link_length, dtype, self.device)
        self._specs = [(name, (num_envs, *tail), dtype if floating else torch.long)
                       for name, (tail, floating, _) in _FIELDS.items()]
        self._allocate()
        self._world = None
        if kernel_applies(kernel, self.state):  # (the dtype is float32 or float64 here)
            from blct.sim.compiled_world import CompiledWorld

            self._world = CompiledWorld(self.pool, self.params, self.ray_dirs)
            self._no_action = np.zeros((0, 5), {torch.float32: np.float32,
                                                torch.float64: np.float64}[dtype])

    def _allocate(self) -> None:
        """Fresh per-environment fields (zeros; meaningless until :meth:`reset`)."""
        for name, shape, dtype in self._specs:
            setattr(self, name, torch.zeros(shape, dtype=dtype, device=self.device))
        self._cache_index: Tensor | None = None  # the index the instance caches hold
        self._ready = False  # set by reset() and load_state_dict()

    def _ray_directions(self) -> Tensor:
        """(R, 3): (body index, angle in the body's frame) of every range ray."""
        p = self.params
        rows = [(0, 2 * math.pi * i / p.payload_rays) for i in range(p.payload_rays)]
        for b in (1, 2):
            rows += [(b, 2 * math.pi * i / p.robot_rays) for i in range(p.robot_rays)]
        return torch.tensor(rows, dtype=self.dtype, device=self.device).reshape(-1, 2)

    def _draw(self, envs: Tensor) -> Tensor:
        if self.fixed_assignment:
            return envs % len(self.pool)
        draw = torch.randint(len(self.pool), (envs.numel(),), generator=self.generator)
        return draw.to(self.device)

    def _reset_envs(self, envs: Tensor) -> None:
        if envs.numel() == 0:
            return
        index = self._draw(envs)
        self.index[envs] = index
        if self._cache_index is not None:  # keep the caches of the others
            self._cache_index[envs] = index
            self._walls[envs] = self.pool.walls[index]
            self._wall_mask[envs] = self.pool.wall_mask[index]
            self._goal[envs] = self.pool.goal[index]
        self.state[envs] = self.pool.start[index]
        self.last_cmd[envs] = 0
        self.robot_vel[envs] = 0
        self.steps[envs] = 0
        self.ep_return[envs] = 0
        self.path_length[envs] = 0
        self.prev_dist[envs] = self.pool.geodesic(index, self.state[envs, :2])
        loco = self.params.locomotion
        if loco.active:  # (else the fields are inert: nothing is drawn, bit for bit as before)
            draw = sample_episode(loco, envs.numel(), self.generator, self.dtype, self.device)
            self.loco_vel[envs] = 0  # at rest
            self.loco_drift[envs] = draw["drift"]
            self.loco_bias[envs] = draw["bias"]
            self.loco_yaw_error[envs] = draw["yaw_error"]
            self.loco_phase[envs] = draw["phase"]
            self.loco_params[envs] = draw["params"]

    def reset(self, seed: int | None = None) -> tuple[Tensor, dict[str, Tensor]]:
        """Every environment to a new instance's start. Reallocates every field, so it also
        recovers from any edited, reassigned or restored state that was refused."""
        if seed is not None:
            self.generator.manual_seed(seed)
        self._allocate()
        self._reset_envs(torch.arange(self.num_envs, device=self.device))
        self._refresh_instances()
        self._ready = True
        return self._observe_and_context()

    def step(self, action: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, dict, dict[str, Any]]:
        """Execute ``action (N, 5)``; returns ``(obs, reward, terminated, truncated, context,
        info)``, finished environments already reset (their new episode's observation and
        context). When any environment finished, ``info`` holds ``final_obs`` and
        ``final_state (N, 5)`` — the observation and pose each environment reached this
        step, before the reset (for the others equal to ``obs`` and :attr:`state`) — and
        ``episode_metrics``."""
        self._require_ready()
        action = self._check_action(action)
        # before anything moves: an error leaves the state as it was (the compiled step
        # and its fused observation/context read no instance caches)
        self._validate(action, self._world is None or self.context_kind == "nls")
        p = self.params
        if self._world is not None:
            z, moved, dist, success, collision, reward = self._advance_compiled(action)
        else:
            z, moved, dist, success, collision, reward = self._advance(action)
        self.last_cmd = z
        self.steps += 1
        self.path_length += moved
        truncated = (self.steps >= p.max_steps) & ~success & ~collision
        terminated = success | collision
        self.prev_dist = dist
        self.ep_return += reward
        done = terminated | truncated
        info: dict[str, Any] = {}
        envs = None
        if bool(done.any()):
            envs = done.nonzero().squeeze(-1)
            final_rows = self._observe(envs)  # before those environments reset
            info["final_state"] = self.state.clone()  # the pose each environment reached
            info["episode_metrics"] = {
                "success": success.to(self.dtype),
                "collision": collision.to(self.dtype),
                "timeout": truncated.to(self.dtype),
                "return": self.ep_return.clone(),
                "length": self.steps.to(self.dtype),
                "execution_time": self.steps.to(self.dtype) * p.dt,
                "path_length": self.path_length.clone(),
                "instance": self.index.to(self.dtype),
            }
            self._reset_envs(envs)
        obs, context = self._observe_and_context()
        if envs is not None:
            final_obs = obs.clone()  # only the reset environments' rows differ
            final_obs[envs] = final_rows
            info["final_obs"] = final_obs
        return obs, reward, terminated, truncated, context, info

    def state_dict(self) -> dict[str, Any]:
        """A copy of the per-environment state and the generator (later steps, which
        update some fields in place, do not change it)."""
        out: dict[str, Any] = {name: getattr(self, name).clone() for name in _FIELDS}
        out["generator"] = self.generator.get_state()
        return out

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict`, validated first (a ValueError naming the field
        leaves the simulator unchanged): every field's shape ``(num_envs, …)``, dtype
        (floating fields in the simulator's, indices and step counts integers), values as
        :meth:`step` requires, and the generator state. Tensors may come from another
        device. Instance indices need only be ≥ 0: a state from another (larger) pool
        loads, and :meth:`step` refuses it until :meth:`reset` (e.g. an evaluation
        environment restored from a training checkpoint). Without the locomotion model a
        state saved before it existed (no ``loco_*`` fields) loads too: those fields are
        inert then, and set to zeros."""
        if not isinstance(state, dict):
            raise TypeError(f"state must be a dict from state_dict(), got {type(state).__name__}")
        expected = set(_FIELDS) | {"generator"}
        optional = set() if self.params.locomotion.active else set(LOCOMOTION_FIELDS)
        missing, unknown = expected - set(state) - optional, set(state) - expected
        if missing or unknown:
            raise ValueError(f"state_dict keys do not match: missing {sorted(missing)}, "
                             f"unknown {sorted(unknown)}")
        fields: dict[str, Tensor] = {}
        for name, shape, dtype in self._specs:
            if name not in state:  # an optional field
                fields[name] = torch.zeros(shape, dtype=dtype, device=self.device)
                continue
            t = state[name]
            if not isinstance(t, Tensor):
                raise ValueError(f"state_dict[{name!r}] must be a tensor, got "
                                 f"{type(t).__name__}")
            if t.shape != shape:
                raise ValueError(
                    f"state_dict[{name!r}] has shape {tuple(t.shape)}, this simulator needs "
                    f"{shape} (saved from a simulator with another num_envs?)")
            if dtype == torch.long:
                if t.dtype == torch.bool or t.is_floating_point() or t.is_complex():
                    raise ValueError(f"state_dict[{name!r}] must hold integers, got {t.dtype}")
            elif t.dtype != dtype:
                raise ValueError(f"state_dict[{name!r}] has dtype {t.dtype}, this simulator "
                                 f"runs in {dtype}")
            fields[name] = t.detach().to(self.device, dtype, copy=True).contiguous()
        if int(fields["index"].min()) < 0:
            raise ValueError("state_dict['index'] has negative entries")
        self._check_values(fields, torch.iinfo(torch.long).max, None,
                           "a state_dict from this simulator's state_dict() is valid")
        generator = state["generator"]
        try:  # on a scratch generator first: a bad state must not touch ours
            torch.Generator(device="cpu").set_state(generator)
        except (RuntimeError, TypeError) as e:
            raise ValueError(f"state_dict['generator'] is not a generator state: {e}") from e
        for name, t in fields.items():
            setattr(self, name, t)
        self.generator.set_state(generator)
        # The instance caches are rebuilt on next use; index may refer to another pool
        # until the caller resets (checked before every step).
        self._cache_index = None
        self._ready = True


def _trim_wall_padding(pool: LayoutBatch) -> LayoutBatch:
    """Drop wall columns that are padding in every instance (they never count: every
    wall query is masked), so overlap, distance and ray tests skip them."""
    used = pool.wall_mask.any(0)
    if bool(used.all()) or not bool(used.any()):
        return pool
    keep = int(used.nonzero().max()) + 1  # stack() pads at the end: keep a prefix
    return dataclasses.replace(pool, walls=pool.walls[:, :keep],
                               wall_mask=pool.wall_mask[:, :keep])
