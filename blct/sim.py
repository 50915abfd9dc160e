"""The batched DQCT simulator: tensors in, tensors out, every environment in lock-step.

It implements :class:`bilevel.envs.BatchedEnv`, so PPO trains on it directly; the
gymnasium adapters in :mod:`blct.envs` wrap it. Each environment runs one map instance
from a pool (a :class:`~blct.scenarios.LayoutBatch`); on autoreset it draws a new one.

The action is the command *to execute* ``z = (v_x, v_y, ω_p, ω₁, ω₂)`` (payload-frame
linear velocity). With a lower level in the policy it is already the QP's projection;
the simulator additionally saturates it uniformly so each robot's own-frame limits hold
(the locomotion controller cannot exceed them), which is a no-op for projected commands
and the "velocity box only" clip of the plain-RL baseline.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import torch
from torch import Tensor

from .config import SimParams
from .geometry import any_overlap, box_box_distance, box_rays, compiled_applies
from .kinematics import (
    integrate,
    payload_twist_from_robots,
    robot_frame_velocities,
    robot_positions,
    robot_velocity_matrix,
    saturate,
    team_boxes,
)
from .lower_level import constraint_rows
from .scenarios import LayoutBatch

CONTEXTS = ("qp", "nls")


class DQCTSim:
    """Batched dual-quadruped transport (see the module docstring).

    Args:
        pool: the map instances environments draw from.
        num_envs: number of parallel environments.
        params: simulation, team, lower-level and reward parameters.
        seed: seed of instance draws and tracking noise.
        fixed_assignment: environment i always runs instance ``i % len(pool)`` (for
            evaluation on a fixed test set) instead of random draws.
        device / dtype: where and in what precision to simulate.
        context: which lower level the context is for: ``"qp"`` (the QP's constraint rows,
            :func:`blct.lower_level.constraint_rows`) or ``"nls"`` (velocity rows, state
            and nearest walls, :func:`blct.lower_level_nls.nls_context`).
        compiled: run step, observation and context as compiled per-environment kernels
            (:mod:`blct.step_kernels`, same formulas in float64): ``None`` (default) on CPU
            when numba is importable, ``False`` the batched torch path (the reference, and
            the GPU path), ``True`` requires the kernels.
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
        compiled: bool | None = None,
    ) -> None:
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        if context not in CONTEXTS:
            raise ValueError(f"unknown context {context!r}; choose one of {CONTEXTS}")
        self.context_kind = context
        self.params = params or SimParams()
        self.device = torch.device(device)
        self.dtype = dtype
        self.pool = _trim_wall_padding(pool.to(self.device, dtype))
        self.num_envs = num_envs
        self.fixed_assignment = fixed_assignment
        self.generator = torch.Generator(device="cpu").manual_seed(seed)
        p = self.params
        self.ray_dirs = self._ray_directions()
        self.obs_dim = 2 + 1 + 2 + 2 + 4 + 5 + self.ray_dirs.shape[0]
        self.act_dim = 5
        self.action_scale = torch.tensor(
            [p.team.vx_max, p.team.vy_max, p.lower.omega_payload_max, p.team.omega_max,
             p.team.omega_max], dtype=dtype, device=self.device)
        self._D = robot_velocity_matrix(p.team.link_length, dtype, self.device)
        N = num_envs
        z = lambda *s: torch.zeros(*s, dtype=dtype, device=self.device)  # noqa: E731
        self.state = z(N, 5)
        self.last_cmd = z(N, 5)
        self.robot_vel = z(N, 2, 2)
        self.index = torch.zeros(N, dtype=torch.long, device=self.device)
        self.steps = torch.zeros(N, dtype=torch.long, device=self.device)
        self.ep_return = z(N)
        self.path_length = z(N)
        self.prev_dist = z(N)
        self._stale = True
        kernel_dtype = dtype in (torch.float32, torch.float64)
        if compiled and not kernel_dtype:
            raise ValueError(f"compiled=True needs float32 or float64, got {dtype}")
        self._world = None
        if kernel_dtype and compiled_applies(compiled, self.state):
            from .step_kernels import CompiledWorld

            self._world = CompiledWorld(self.pool, self.params, self.ray_dirs)

    # ------------------------------------------------------------------ set-up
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
        self.index[envs] = self._draw(envs)
        self._refresh_instances(envs)
        self.state[envs] = self.pool.start[self.index[envs]]
        self.last_cmd[envs] = 0
        self.robot_vel[envs] = 0
        self.steps[envs] = 0
        self.ep_return[envs] = 0
        self.path_length[envs] = 0
        self.prev_dist[envs] = self.geodesic(self.state[envs, :2], self.index[envs])

    def _refresh_instances(self, envs: Tensor | None = None) -> None:
        """Per-environment copies of its instance's walls, mask and goal.

        Every step reads them several times (collision test, barrier rows, rays, reward);
        they change only when an environment draws a new instance.
        """
        if envs is None or self._stale:
            if self.index.numel() and not (0 <= int(self.index.min())
                                           and int(self.index.max()) < len(self.pool)):
                raise ValueError(
                    f"instance indices {int(self.index.min())}..{int(self.index.max())} are "
                    f"out of range for this pool of {len(self.pool)} (a state from another "
                    "pool? call reset() first)")
            self._stale = False
            self._walls = self.pool.walls[self.index]
            self._wall_mask = self.pool.wall_mask[self.index]
            self._goal = self.pool.goal[self.index]
            return
        index = self.index[envs]
        self._walls[envs] = self.pool.walls[index]
        self._wall_mask[envs] = self.pool.wall_mask[index]
        self._goal[envs] = self.pool.goal[index]

    # ------------------------------------------------------------------ queries
    def walls(self) -> tuple[Tensor, Tensor]:
        if self._stale:
            self._refresh_instances()
        return self._walls, self._wall_mask

    def goal(self) -> Tensor:
        if self._stale:
            self._refresh_instances()
        return self._goal

    def geodesic(self, points: Tensor, index: Tensor) -> Tensor:
        return self.pool.geodesic(index, points)

    def context(self) -> dict[str, Tensor]:
        """The lower level's context at the current state (its constraint rows)."""
        walls, mask = self.walls()
        if self.context_kind == "nls":
            from .lower_level_nls import nls_context

            return nls_context(self.state, walls, mask, self.params)
        if self._world is not None:
            self._check_instances()
            return self._world.observe_context(self.state, self.last_cmd, self.index,
                                               observation=False)[1]
        return constraint_rows(self.state, walls, mask, self.params)

    def bodies(self) -> Tensor:
        return team_boxes(self.state, self.params.team)

    def collided(self) -> Tensor:
        """Exact separating-axis overlap of any body with any wall, (N,)."""
        walls, mask = self.walls()
        return any_overlap(self.bodies(), walls, mask)

    def clearance(self) -> Tensor:
        """Smallest signed distance of any body to any wall, (N,)."""
        walls, mask = self.walls()
        d, *_ = box_box_distance(self.bodies()[:, :, None], walls[:, None])
        d = torch.where(mask[:, None], d, torch.full_like(d, float("inf")))
        return d.flatten(1).amin(-1)

    def observe(self, envs: Tensor | None = None) -> Tensor:
        """Rotation-invariant observation (N, obs_dim); see :attr:`obs_dim`.

        With ``envs`` (indices), only those environments' rows ``(len(envs), obs_dim)``.
        """
        if self._world is not None:
            self._check_instances()
            return self._world.observe_context(self.state, self.last_cmd, self.index, envs,
                                               context=False)[0]
        p = self.params
        st = self.state if envs is None else self.state[envs]
        index = self.index if envs is None else self.index[envs]
        last_cmd = self.last_cmd if envs is None else self.last_cmd[envs]
        th = st[:, 2]
        c, s = torch.cos(th), torch.sin(th)
        goal = (self.goal() if envs is None else self.goal()[envs]) - st[:, :2]
        goal_local = torch.stack([c * goal[:, 0] + s * goal[:, 1],
                                  -s * goal[:, 0] + c * goal[:, 1]], -1)
        # Distance, and the direction of steepest geodesic descent (central differences,
        # payload frame), from one batched lookup at the point and its four neighbours.
        eps = 0.1
        offsets = st.new_tensor([[0.0, 0.0], [eps, 0.0], [-eps, 0.0], [0.0, eps], [0.0, -eps]])
        n = st.shape[0]
        pts = (st[None, :, :2] + offsets[:, None]).reshape(-1, 2)
        look = self.geodesic(pts, index.repeat(5)).reshape(5, n)
        dist = look[0]
        g = -torch.stack([look[1] - look[2], look[3] - look[4]], -1)
        g = g / g.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        g_local = torch.stack([c * g[:, 0] + s * g[:, 1], -s * g[:, 0] + c * g[:, 1]], -1)
        rel = st[:, 3:5] - th[:, None]
        heading = torch.cat([torch.cos(rel), torch.sin(rel)], -1)
        rays = self._ranges(st, index) / p.ray_range
        return torch.cat([
            goal_local / 5.0, (dist / 5.0)[:, None], torch.stack([c, s], -1), g_local,
            heading, last_cmd / self.action_scale, rays,
        ], -1)

    def ranges(self) -> Tensor:
        """Range readings (N, R) of the rays from the payload and both robots."""
        return self._ranges(self.state, self.index)

    def _ranges(self, state: Tensor, index: Tensor) -> Tensor:
        bodies = team_boxes(state, self.params.team)
        if index is self.index:
            walls, mask = self.walls()
        else:
            walls, mask = self.pool.walls[index], self.pool.wall_mask[index]
        return box_rays(bodies, self.ray_dirs[:, 0], self.ray_dirs[:, 1], walls, mask,
                        self.params.ray_range)

    # ------------------------------------------------------------------ dynamics
    def saturate(self, z: Tensor) -> Tensor:
        """Scale commands uniformly so every robot's own-frame limits hold."""
        return saturate(self.state, z, self.params.team, self.params.lower.omega_payload_max)

    def _track(self, z: Tensor) -> Tensor:
        """Optional locomotion model: first-order lag and noise on each robot's velocity."""
        p = self.params
        if p.tracking_tau <= 0 and p.tracking_noise <= 0:
            return z
        v_cmd = torch.einsum("kij,nj->nki", self._D, z)
        gain = 1.0 if p.tracking_tau <= 0 else 1.0 - math.exp(-p.dt / p.tracking_tau)
        v = self.robot_vel + gain * (v_cmd - self.robot_vel)
        if p.tracking_noise > 0:
            noise = torch.randn(v.shape, generator=self.generator).to(v)
            v = v + p.tracking_noise * noise
        self.robot_vel = v
        twist = payload_twist_from_robots(v, p.team.link_length)
        return torch.cat([twist, z[:, 3:5]], -1)

    # ------------------------------------------------------------------ API
    def reset(self, seed: int | None = None) -> tuple[Tensor, dict[str, Tensor]]:
        if seed is not None:
            self.generator.manual_seed(seed)
        self._reset_envs(torch.arange(self.num_envs, device=self.device))
        return self._observe_and_context()

    def step(self, action: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, dict, dict[str, Any]]:
        action = self._check_action(action)
        self._check_instances()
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
            final_rows = self.observe(envs)  # before those environments reset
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

    def _advance(self, action: Tensor) -> tuple[Tensor, ...]:
        """Saturate, execute, integrate and score in batched torch (the reference path).
        Returns the saturated command, distance moved, geodesic distance, success,
        collision and reward."""
        p = self.params
        z = self.saturate(action)
        z_exec = self._track(z)
        old_xy = self.state[:, :2]
        self.state = integrate(self.state, z_exec, p.dt)
        moved = (self.state[:, :2] - old_xy).norm(dim=-1)
        dist = self.geodesic(self.state[:, :2], self.index)
        to_goal = (self.goal() - self.state[:, :2]).norm(dim=-1)
        success = to_goal <= p.goal_tolerance
        collision = self.collided() & ~success
        v = robot_frame_velocities(self.state, z, p.team.link_length)
        r = p.reward
        reward = (
            -r.time_penalty
            + r.progress * (self.prev_dist - dist)
            + r.forward_motion * (v[..., 0] - v[..., 1].abs()).sum(-1)
            + r.success_bonus * success.to(self.dtype)
            - r.collision_penalty * collision.to(self.dtype)
        )
        return z, moved, dist, success, collision, reward

    def _advance_compiled(self, action: Tensor) -> tuple[Tensor, ...]:
        """:meth:`_advance` in one compiled pass (the locomotion model, when on, in torch)."""
        p = self.params
        tracking = p.tracking_tau > 0 or p.tracking_noise > 0
        z_exec = None
        if tracking:
            action = self.saturate(action)
            z_exec = self._track(action)
        out = self._world.step(self.state, action, self.index, self.prev_dist, z_exec)
        self.state = out["state"]
        return (out["z"], out["moved"], out["dist"], out["success"], out["collision"],
                out["reward"])

    def _check_instances(self) -> None:
        """Validate a restored state's instance indices once, by rebuilding the caches,
        before anything indexes the pool (the compiled kernels have no bounds checks)."""
        if self._stale:
            self._refresh_instances()

    def _observe_and_context(self) -> tuple[Tensor, dict[str, Tensor]]:
        if self._world is not None and self.context_kind == "qp":
            self._check_instances()
            return self._world.observe_context(self.state, self.last_cmd, self.index)
        return self.observe(), self.context()

    def _check_action(self, action: Tensor) -> Tensor:
        if not isinstance(action, Tensor):
            raise TypeError(f"action must be a torch.Tensor, got {type(action).__name__}")
        if action.shape != (self.num_envs, self.act_dim):
            raise ValueError(
                f"action must have shape ({self.num_envs}, {self.act_dim}), "
                f"got {tuple(action.shape)}"
            )
        bad = ~torch.isfinite(action).all(-1)
        if bool(bad.any()):
            envs = bad.nonzero().squeeze(-1).tolist()
            raise ValueError(f"action contains NaN or inf for environment(s) {envs[:10]}")
        return action.to(device=self.device, dtype=self.dtype)

    def state_dict(self) -> dict[str, Any]:
        return {
            "state": self.state, "last_cmd": self.last_cmd, "robot_vel": self.robot_vel,
            "index": self.index, "steps": self.steps, "ep_return": self.ep_return,
            "path_length": self.path_length, "prev_dist": self.prev_dist,
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for key in ("state", "last_cmd", "robot_vel", "index", "steps", "ep_return",
                    "path_length", "prev_dist"):
            setattr(self, key, state[key].to(self.device).clone())
        self.generator.set_state(state["generator"])
        self._stale = True  # instance caches are rebuilt on next use (index may refer to
        # another pool until the caller resets, e.g. an evaluation env restored from PPO)

    def robot_positions(self) -> Tensor:
        return robot_positions(self.state, self.params.team.link_length)


def _trim_wall_padding(pool: LayoutBatch) -> LayoutBatch:
    """Drop wall columns that are padding in every instance (they never count: every
    wall query is masked), so overlap, distance and ray tests skip them."""
    used = pool.wall_mask.any(0)
    if bool(used.all()) or not bool(used.any()):
        return pool
    keep = int(used.nonzero().max()) + 1  # stack() pads at the end: keep a prefix
    return dataclasses.replace(pool, walls=pool.walls[:, :keep],
                               wall_mask=pool.wall_mask[:, :keep])
