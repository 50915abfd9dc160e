"""The simulator's dynamics: saturation, the tracking / locomotion models, and one step's
integration and reward (batched torch, or the compiled kernels)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from blct.model.kinematics import (
    integrate,
    payload_frame_velocities,
    payload_twist_from_robots,
    robot_frame_velocities,
    saturate,
)
from blct.model.locomotion import advance as locomotion_advance
from blct.model.locomotion import coefficients, step_draws
from blct.sim.validation import Validated


class Dynamics(Validated):
    """What a command does: saturated, executed (tracking or locomotion model),
    integrated and scored; and the robots' velocity state."""

    def saturate(self, z: Tensor) -> Tensor:
        """Scale commands uniformly so every robot's own-frame limits hold.

        Saturation is homogeneous in ``z``, so a command beyond the rescale magnitude
        (:func:`blct.sim.compiled_world.saturation_rescale`, where it still binds) is scaled
        down to it first: the same result, without overflowing intermediate velocities
        (a float32 command of 3e38 would otherwise give 0·inf = NaN).
        """
        m = z.abs().amax(-1, keepdim=True)
        huge = self._huge_command
        z = torch.where(m > huge, z / m.clamp_min(huge) * huge, z)
        return saturate(self._wrapped(), z, self.params.team,
                        self.params.lower.omega_payload_max)

    def _track(self, z: Tensor) -> Tensor:
        """The executed command for the saturated command ``z``: ``z`` itself (ideal), or
        what a locomotion model makes of it (:meth:`_locomote`, or the plain model: one
        first-order lag of the robots' payload-frame velocities plus white noise)."""
        p = self.params
        if p.locomotion.active:
            return self._locomote(z)
        if not p.tracking:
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

    def _locomote(self, z: Tensor) -> Tensor:
        """The locomotion model (:mod:`blct.model.locomotion`): ``z`` → each robot's commanded
        own-frame (v_x, v_y, ω) at the current pose → executed (lag, acceleration limit,
        drift, bias, yaw-rate error, noise, sway) → payload-frame velocities → the payload
        twist fitted to them by least squares (the link stays rigid), and each heading
        turned at its robot's executed yaw rate."""
        p = self.params
        L = p.team.link_length
        st = self._wrapped()
        command = torch.cat([robot_frame_velocities(st, z, L), z[:, 3:5, None]], -1)
        executed, self.loco_vel, self.loco_drift, self.loco_phase = locomotion_advance(
            p.locomotion, command, self.loco_vel, self.loco_drift, self.loco_bias,
            self.loco_yaw_error, self.loco_phase, self.loco_params,
            coefficients(self.loco_params, p.dt).to(self.dtype), p.dt,
            step_draws(p.locomotion, self.num_envs, self.generator))
        twist = payload_twist_from_robots(payload_frame_velocities(st, executed[..., :2]), L)
        return torch.cat([twist, executed[..., 2]], -1)

    def robot_velocity(self) -> Tensor:
        """``(N, 2, 3)``: each robot's own-frame velocity (forward, lateral in m/s, yaw rate
        in rad/s) as its locomotion controller holds it now — the lag state, which the
        robot knows — in the frame of its current heading.

        With the locomotion model on, this is the model's lag state ``u``: next step the
        robot executes ``u + (1 − e^{−Δt/τ})·(target − u)`` (acceleration-limited) plus
        noise and sway, which do not persist (:mod:`blct.model.locomotion`); a lower level
        predicting the next pose under lag starts from it. With the plain tracking model
        it is that model's payload-frame lag state in each robot's frame (yaw rates exact:
        the last command's); ideal, the last command's own-frame velocities (what the
        robots move at, at the end of the step). A copy, computed without validation: a
        few tensor operations.
        """
        self._require_ready()
        if self.params.locomotion.active:
            return self.loco_vel.clone()
        st = self._wrapped()
        if self.params.tracking:
            rel = st[:, 3:5] - st[:, 2:3]
            c, s = torch.cos(rel), torch.sin(rel)
            v = self.robot_vel
            lin = torch.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]],
                              -1)
        else:
            lin = robot_frame_velocities(st, self.last_cmd, self.params.team.link_length)
        return torch.cat([lin, self.last_cmd[:, 3:5, None]], -1)

    def _advance(self, action: Tensor) -> tuple[Tensor, ...]:
        """Saturate, execute, integrate and score in batched torch (the reference path).
        Returns the saturated command, distance moved, geodesic distance, success,
        collision and reward."""
        p = self.params
        z = self.saturate(action)
        z_exec = self._track(z)
        old_xy = self.state[:, :2]
        self.state = integrate(self._wrapped(), z_exec, p.dt)
        moved = (self.state[:, :2] - old_xy).norm(dim=-1)
        dist = self.pool.geodesic(self.index, self.state[:, :2])
        to_goal = (self._instances()[2] - self.state[:, :2]).norm(dim=-1)
        success = to_goal <= p.goal_tolerance
        collision = self._collided() & ~success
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
        """:meth:`_advance` in compiled passes: the locomotion model compiled too (its
        draws from the simulator's generator, in the torch path's order and shapes, so both
        paths draw the same numbers), the plain tracking model in torch."""
        p = self.params
        world = self._world
        assert world is not None  # (the simulator's compiled path)
        z_exec = None
        if p.tracking:
            action = self.saturate(action)
            z_exec = self._track(action)
        elif p.locomotion.active:
            xi_drift, xi_noise = step_draws(p.locomotion, self.num_envs, self.generator)
            loco = world.locomote(self.state, action, {
                "vel": self.loco_vel, "drift": self.loco_drift, "bias": self.loco_bias,
                "yaw_error": self.loco_yaw_error, "phase": self.loco_phase,
                "params": self.loco_params, "coef": coefficients(self.loco_params, p.dt),
                "xi_drift": xi_drift, "xi_noise": xi_noise})
            self.loco_vel, self.loco_drift, self.loco_phase = (loco["vel"], loco["drift"],
                                                               loco["phase"])
            action, z_exec = loco["z"], loco["z_exec"]
        out = world.step(self.state, action, self.index, self.prev_dist, z_exec)
        self.state = out["state"]
        return (out["z"], out["moved"], out["dist"], out["success"], out["collision"],
                out["reward"])
