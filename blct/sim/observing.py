"""The simulator's queries: observation, lower-level context, clearance, ranges, and both
at an outside (measured) state (:meth:`Observing.observe_at`).

The observation's layout is :mod:`blct.sim.observation`'s; the torch path here and the
compiled kernel (:func:`blct.sim.world_kernels._observe_context_range`) write the same rows.
"""

from __future__ import annotations

import torch
from torch import Tensor

from bilevel._numba import Kernel
from blct.lower import robust as robust_lower
from blct.lower.qp import constraint_rows
from blct.model.geometry import box_box_signed_distance
from blct.model.kinematics import team_boxes
from blct.model.rays import box_rays
from blct.sim import observation as obs_layout
from blct.sim.dynamics import Dynamics
from blct.sim.observation import GEODESIC_EPS, GEODESIC_FLAT, GOAL_OBS_MAX, GOAL_SCALE


class Observing(Dynamics):
    """Observations, contexts and geometric queries of the current (or a given) state."""

    def walls(self) -> tuple[Tensor, Tensor]:
        self._validate()
        walls, mask, _ = self._instances()
        return walls, mask

    def goal(self) -> Tensor:
        self._validate()
        return self._instances()[2]

    def geodesic(self, points: Tensor, index: Tensor) -> Tensor:
        """Geodesic distance ``(B,)`` at ``points (B, 2)`` in instances ``index (B,)``."""
        index = torch.as_tensor(index, device=self.device)
        if index.dtype == torch.bool or index.is_floating_point() or index.dim() != 1:
            raise ValueError(f"index must be a 1-D integer tensor, got {index.dtype} "
                             f"{tuple(index.shape)}")
        if points.shape != (index.shape[0], 2):
            raise ValueError(f"points must have shape ({index.shape[0]}, 2), "
                             f"got {tuple(points.shape)}")
        if index.numel() and not (0 <= int(index.min()) and int(index.max()) < len(self.pool)):
            raise ValueError(f"instance indices {index.min().item()}..{index.max().item()} "
                             f"are out of range for this pool of {len(self.pool)}")
        return self.pool.geodesic(index, points)

    def context(self) -> dict[str, Tensor]:
        """The lower level's context at the current state (its constraint rows)."""
        self._require_ready()
        self._validate()
        return self._context()

    def _context(self) -> dict[str, Tensor]:
        if self.context_kind == "qp" and self._world is not None:
            return self._robust(self._world.context(self.state, self.last_cmd, self.index))
        walls, mask, _ = self._instances()
        return self._robust(self._context_rows(self._wrapped(), walls, mask))

    def _robust(self, context: dict[str, Tensor]) -> dict[str, Tensor]:
        """The qp context's barrier rows for the executed velocity / with the noise tube
        (``lower.predict_lag``, ``lower.tube``: :mod:`blct.lower.robust`)."""
        if self.context_kind != "qp" or not robust_lower.active(self.params):
            return context
        return robust_lower.adjust_context(context, self._wrapped(), self.robot_velocity(),
                                           self.params, kernel=self._robust_kernel)

    @property
    def _robust_kernel(self) -> Kernel:
        """The compiled path's kernels for the robust rows that have one (the rate rows)."""
        return "numba" if self._world is not None else "torch"

    def _context_rows(self, st: Tensor, walls: Tensor, mask: Tensor) -> dict[str, Tensor]:
        """The torch context (nls, or the qp reference path) of poses ``st`` (wrapped)."""
        if self.context_kind == "nls":
            from blct.lower.nls import nls_context

            return nls_context(st, walls, mask, self.params)
        return constraint_rows(st, walls, mask, self.params)

    def collided(self) -> Tensor:
        """Exact separating-axis overlap of any body with any wall, (N,)."""
        self._validate()
        return self._collided()

    def clearance(self, envs: Tensor | None = None, state: Tensor | None = None) -> Tensor:
        """Smallest signed distance of any body to any wall, (N,).

        With ``envs`` (indices), only those environments' values ``(len(envs),)``, at the
        poses ``state`` ``(len(envs), 5)`` when given (e.g. terminal poses of environments
        the step has reset), else at their current ones; each value equals the one the
        whole batch gives (elementwise operations only)."""
        walls, mask = self.walls()
        if envs is None:
            bodies = self.bodies()
        else:
            envs = self._check_envs(envs)
            walls, mask = walls[envs], mask[envs]
            st = self.state[envs] if state is None else state.to(self.state)
            bodies = team_boxes(self._wrap(st), self.params.team)
        # the distance alone (no witnesses): box_box_distance's values at ≈ 40 % of its cost
        d = box_box_signed_distance(bodies[:, :, None], walls[:, None])
        d = torch.where(mask[:, None], d, torch.full_like(d, float("inf")))
        return d.flatten(1).amin(-1)

    def observe(self, envs: Tensor | None = None) -> Tensor:
        """Rotation-invariant observation (N, obs_dim); see :attr:`obs_dim`.

        With ``envs`` (indices), only those environments' rows ``(len(envs), obs_dim)``.
        """
        self._require_ready()
        self._validate()
        return self._observe(None if envs is None else self._check_envs(envs))

    def _observe(self, envs: Tensor | None = None) -> Tensor:
        if self._world is not None:
            return self._world.observe(self.state, self.last_cmd, self.index, envs)
        walls, mask, goal = self._instances()
        st, index, last_cmd = self._wrapped(), self.index, self.last_cmd
        if envs is not None:
            st, index, last_cmd, goal, walls, mask = (
                t[envs] for t in (st, index, last_cmd, goal, walls, mask))
        return self._observe_rows(st, index, last_cmd, goal, walls, mask)

    def _observe_rows(self, st: Tensor, index: Tensor, last_cmd: Tensor, goal: Tensor,
                      walls: Tensor, mask: Tensor) -> Tensor:
        """The torch observation of poses ``st`` (wrapped) in instances ``index`` (their
        goals, walls and masks given), with last commands ``last_cmd``."""
        p = self.params
        th = st[:, 2]
        c, s = torch.cos(th), torch.sin(th)
        goal = goal - st[:, :2]
        goal_local = torch.stack([c * goal[:, 0] + s * goal[:, 1],
                                  -s * goal[:, 0] + c * goal[:, 1]], -1) / GOAL_SCALE
        # Beyond 500 m the goal vector saturates (direction kept), so the observation stays
        # within blct.envs.bounds.observation_bounds for every valid state.
        m = goal_local.abs().amax(-1, keepdim=True)
        goal_local = torch.where(m > GOAL_OBS_MAX, goal_local / m * GOAL_OBS_MAX, goal_local)
        # Distance, and the direction of steepest geodesic descent (central differences,
        # payload frame), from one batched lookup at the point and its four neighbours.
        # In float64 whatever the dtype (as the compiled kernel), and differences within
        # rounding noise are a flat field (saturated, inside walls): no direction. The
        # normalisation below would otherwise blow that noise (float32: ~1e-5) up into a
        # spurious unit vector, different on each path.
        eps = GEODESIC_EPS
        offsets = torch.tensor([[0.0, 0.0], [eps, 0.0], [-eps, 0.0], [0.0, eps], [0.0, -eps]],
                               dtype=torch.float64, device=self.device)
        n = st.shape[0]
        pts = (st[None, :, :2].double() + offsets[:, None]).reshape(-1, 2)
        look = self.pool.geodesic(index.repeat(5), pts).reshape(5, n)
        dist = look[0].to(self.dtype)
        g = -torch.stack([look[1] - look[2], look[3] - look[4]], -1)
        norm = g.norm(dim=-1, keepdim=True)
        g = torch.where(norm > GEODESIC_FLAT, g / norm.clamp_min(1e-6), torch.zeros_like(g))
        g = g.to(self.dtype)
        g_local = torch.stack([c * g[:, 0] + s * g[:, 1], -s * g[:, 0] + c * g[:, 1]], -1)
        rel = st[:, 3:5] - th[:, None]
        rays = box_rays(team_boxes(st, p.team), self.ray_dirs[:, 0], self.ray_dirs[:, 1],
                        walls, mask, p.ray_range) / p.ray_range
        L = obs_layout
        out = st.new_empty((n, L.obs_dim(rays.shape[1])))
        out[:, L.GOAL] = goal_local
        out[:, L.DIST] = dist / GOAL_SCALE
        out[:, L.HEADING] = torch.stack([c, s], -1)
        out[:, L.DESCENT] = g_local
        out[:, L.REL_COS] = torch.cos(rel)
        out[:, L.REL_SIN] = torch.sin(rel)
        out[:, L.LAST_CMD] = last_cmd / self.action_scale
        out[:, L.RAYS] = rays
        return out

    def ranges(self) -> Tensor:
        """Range readings (N, R) of the rays from the payload and both robots."""
        self._validate()
        walls, mask, _ = self._instances()
        return box_rays(self.bodies(), self.ray_dirs[:, 0], self.ray_dirs[:, 1], walls, mask,
                        self.params.ray_range)

    def observe_at(self, state: Tensor, last_cmd: Tensor | None = None,
                   index: Tensor | None = None, robot_velocity: Tensor | None = None
                   ) -> tuple[Tensor, dict[str, Tensor]]:
        """The observation and lower-level context at a given (e.g. measured) state, the
        simulator untouched: how an outside world (MuJoCo, a real team) drives a policy
        trained here, through the same code as :meth:`step` and :meth:`reset`.

        Args:
            state: ``(B, 5)`` poses ``(x_p, y_p, θ_p, ψ₁, ψ₂)`` in the simulator's dtype and
                on its device.
            last_cmd: ``(B, 5)`` the command each team executed last (zeros at an
                episode's start); default the simulator's own (then ``B = num_envs``).
            index: ``(B,)`` integer instance indices into the pool (the map each team is
                in); default the simulator's own (then ``B = num_envs``).
            robot_velocity: ``(B, 2, 3)`` the robots' own-frame lag states, as
                :meth:`robot_velocity` returns them; read only where the context depends on
                them (a lower level that predicts the lag, :mod:`blct.lower.robust`, in a
                lagged world). Default: the simulator's own when ``B = num_envs`` after a
                reset, else required where read.

        Returns ``(obs (B, obs_dim), context)`` — equal to what :meth:`step` / :meth:`reset`
        return at the same state, command, instances and robot velocities, on either
        path. Inputs are validated as :meth:`step` validates the state (shape, dtype,
        device; finite and within ±STATE_LIMIT; indices within the pool): a ValueError /
        TypeError names what is wrong.
        """
        state = self._check_input("state", state, None)
        B = state.shape[0]
        if last_cmd is None or index is None:
            if B != self.num_envs or not self._ready:
                raise ValueError(
                    f"observe_at: without last_cmd and index the simulator's own are used, "
                    f"which needs a reset simulator and B = num_envs = {self.num_envs} "
                    f"(got B = {B}{'' if self._ready else ', not reset'}); pass both")
        last_cmd = self._check_input("last_cmd", self.last_cmd if last_cmd is None
                                     else last_cmd, B)
        index = self.index if index is None else torch.as_tensor(index, device=self.device)
        if (not isinstance(index, Tensor) or index.dtype == torch.bool
                or index.is_floating_point() or index.is_complex() or index.shape != (B,)):
            raise ValueError(f"index must be a ({B},) integer tensor, got "
                             f"{index.dtype} {tuple(index.shape)}")
        if index.device != self.device:
            raise ValueError(f"index is on {index.device}, the simulator on {self.device}")
        index = index.long()
        bad = (index < 0) | (index >= len(self.pool))
        if bool(bad.any()):
            envs = bad.nonzero().squeeze(-1).tolist()
            raise ValueError(f"instance indices {index[bad][:10].tolist()} of row(s) "
                             f"{envs[:10]} are out of range for this pool of {len(self.pool)}")
        robust = self.context_kind == "qp" and robust_lower.active(self.params)
        if robot_velocity is None and robust:
            if B != self.num_envs or not self._ready:
                raise ValueError(
                    "observe_at: this lower level reads the robots' lag states; pass "
                    f"robot_velocity ({B}, 2, 3) (the simulator's own need a reset "
                    f"simulator and B = num_envs = {self.num_envs})")
            robot_velocity = self.robot_velocity()
        if robot_velocity is not None:
            robot_velocity = self._check_input("robot_velocity", robot_velocity, B, (2, 3))
        walls, mask = self.pool.walls[index], self.pool.wall_mask[index]
        st = self._wrap(state)
        if self._world is not None:
            qp = self.context_kind == "qp"
            obs, context = self._world.observe_context(state, last_cmd, index, context=qp)
        else:
            obs = self._observe_rows(st, index, last_cmd, self.pool.goal[index], walls, mask)
            context = None
        if context is None:
            context = self._context_rows(st, walls, mask)
        if robust:
            assert robot_velocity is not None  # (required above)
            context = robust_lower.adjust_context(context, st, robot_velocity, self.params,
                                                  kernel=self._robust_kernel)
        assert obs is not None
        return obs, context

    def _observe_and_context(self) -> tuple[Tensor, dict[str, Tensor]]:
        if self._world is not None and self.context_kind == "qp":
            obs, context = self._world.observe_and_context(self.state, self.last_cmd,
                                                           self.index)
            return obs, self._robust(context)
        return self._observe(), self._context()
