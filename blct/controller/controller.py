"""The onboard controller: one decision for one team (or a batch) without the training stack.

``Controller.load(run_folder_or_checkpoint)`` reads a checkpoint (the actor's weights, the
observation normaliser, the run's stored configuration) and returns a callable

    command = controller(state, velocity)        # (5,) in, (5,) out, numpy float64

for one team: ``state = (x_p, y_p, θ_p, ψ₁, ψ₂)`` the payload pose and the two headings
(motion capture, odometry), ``velocity (2, 3)`` each robot's measured own-frame velocity
(forward, lateral, yaw rate — the locomotion controller's lag state, read only by the
robust lower level, :mod:`blct.lower.robust`), on the map set by :meth:`Controller.set_map`
(a :class:`~blct.scenarios.Layout`, or wall boxes and a goal). :meth:`Controller.batch` is
the same for ``B`` teams at once, each on one of the maps of :meth:`Controller.set_maps`.

One decision is what evaluation does (the deterministic policy), with nothing else: the
observation and the lower level's constraint rows are written in place by the
simulator's compiled kernels (:func:`blct.sim.world_kernels._observe_context_range`), the
robust lower level's adjustment (lag prediction, tube, rate rows) applied with the run's stored
locomotion preset, the observation normalised with the checkpoint's statistics, the
actor's mean computed (no critic, no distribution, no autograd), and the QP solved by the
compiled dual active-set kernel (:mod:`bilevel.qp.active_set`) directly. Only a *certified*
solve is executed; otherwise the command is the safe fallback, stop (zeros:
``z = 0`` satisfies every barrier row from the safe set), and :attr:`Controller.status`
says so (``fallback="solver"`` instead runs the training-time solver,
:func:`bilevel.qp.native.solve`, on those instances: its interior point and ℓ1 relaxation,
so that commands equal the training-time path's wherever that solver does not fail; its
failed points, which depend on the rest of the batch, are not executed: stop).

Backends of the actor: ``"numpy"`` (default: the MLP inside the same compiled function
as everything else, one call per decision), ``"onnx"`` (ONNX Runtime on the exported
actor, :func:`export_onnx`; the optional ``deploy`` extra) and ``"torch"`` (the
checkpoint's ``nn.Sequential`` under ``torch.inference_mode``). The commands equal the
training-time path (``DQCTSim.observe_at`` + ``PPO.predict``: policy mean + ``QPLayer``)
to ≤ 1e-6 (tests/test_controller.py): where it rounds to float32 (observation, rows,
normalised observation, QP data) this does too.

The last command (part of the observation) is kept by the controller: after a call it is
the command returned (zeros after :meth:`reset`); ``last_cmd=`` overrides it. Without a
lower level (a ``lower=none`` run) the command is the actor's mean, as the training-time
path hands it to the simulator (which saturates it to the robots' limits).

Not thread-safe: an instance reuses its buffers (one per thread).

The compiled kernels are :mod:`blct.controller.kernels`, the maps' arrays
:mod:`blct.controller.maps`, the checkpoint's actor :mod:`blct.controller.actor`, the ONNX
export :mod:`blct.controller.onnx_export`, the evaluation glue
:mod:`blct.controller.evaluation`.

Why one module of over 400 lines: :class:`Controller` is one object (its parameter
vectors, buffers and the validation of its inputs belong to the one decision they feed);
everything that is not the decision itself already lives in the modules above.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bilevel.qp.certify import CERTIFY_TOL
from bilevel.qp.options import NativeOptions
from blct.config import SimParams, world_params
from blct.controller.actor import Actor, read_checkpoint
from blct.controller.errors import ControllerError
from blct.controller.kernels import (
    _F_ACTION_SCALE,
    _F_ALPHA,
    _F_CERT_TOL,
    _F_CLIP,
    _F_D_SAFE,
    _F_DT,
    _F_FEAS_TOL,
    _F_GAINS,
    _F_HALF_LINK,
    _F_HALF_PAYLOAD,
    _F_HALF_ROBOT,
    _F_LIMITS,
    _F_LINK,
    _F_MARGIN_RHS,
    _F_POLICY_SCALE,
    _F_Q,
    _F_RATE,
    _F_RAY_RANGE,
    _F_SIZE,
    _F_STOP,
    _F_W,
    _I_K,
    _I_LAYERS,
    _I_MAX_STEPS,
    _I_NORM,
    _I_PREDICT,
    _I_QP,
    _I_RATE,
    _I_SIZES,
    decide_batch,
    prepare_batch,
    project_batch,
)
from blct.controller.maps import MapArrays, layout_from_walls, map_arrays, ray_directions
from blct.controller.onnx_export import export_onnx, onnx_session
from blct.lower import robust as robust_lower
from blct.lower.modes import lower_context, policy_gradient
from blct.lower.qp import check_reach, objective_matrix
from blct.run_config import ConfigError, RunConfig
from blct.sim import observation as obs_layout

BACKENDS = ("numpy", "onnx", "torch")
FALLBACKS = ("stop", "solver")
#: Status of a decision (:attr:`Controller.status`).
CERTIFIED = 0  # the QP's solution, certified (or no lower level: the actor's command)
STOPPED = 1  # the solve was not certified: the fallback command (stop) was returned
SOLVER = 2  # not certified by the kernel: the training-time solver's solved or relaxed
#            result (fallback="solver"; where that solver fails too, the command is stop)


class Controller:
    """A trained policy + lower level as one onboard decision (see the module docstring).

    Build with :meth:`load`; set the map(s), then call. Not thread-safe (it reuses its
    buffers); one instance per thread.
    """

    def __init__(self, params: SimParams, actor: Actor, obs_rms: dict[str, Any] | None,
                 clip_obs: float, mode: str, backend: str = "numpy", fallback: str = "stop",
                 config: RunConfig | None = None) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; choose one of {BACKENDS}")
        if fallback not in FALLBACKS:
            raise ValueError(f"unknown fallback {fallback!r}; choose one of {FALLBACKS}")
        check_reach(params)
        _check_lower_supported(params)
        self.params, self.actor, self.mode = params, actor, mode
        self.backend, self.fallback, self.config = backend, fallback, config
        self.uses_qp = mode != "none"
        sizes = actor.sizes
        self.obs_dim = obs_layout.obs_dim(params.payload_rays + 2 * params.robot_rays)
        if sizes[0] != self.obs_dim or sizes[-1] != 5:
            raise ControllerError(f"the actor maps {sizes[0]} → {sizes[-1]}, this "
                                  f"configuration observes {self.obs_dim} and commands 5")
        team, low = params.team, params.lower
        fp = np.zeros(_F_SIZE)
        fp[_F_HALF_LINK] = 0.5 * team.link_length
        fp[_F_HALF_PAYLOAD:_F_HALF_PAYLOAD + 2] = (0.5 * team.payload_length,
                                                   0.5 * team.payload_width)
        fp[_F_HALF_ROBOT:_F_HALF_ROBOT + 2] = 0.5 * team.robot_length, 0.5 * team.robot_width
        limits = np.array([team.vx_max, team.vy_max, team.omega_max, low.omega_payload_max])
        fp[_F_ACTION_SCALE:_F_ACTION_SCALE + 5] = limits[[0, 1, 3, 2, 2]]
        fp[_F_RAY_RANGE] = params.ray_range
        fp[_F_LIMITS:_F_LIMITS + 4] = limits
        alpha = robust_lower.barrier_rate(params)
        fp[_F_ALPHA], fp[_F_D_SAFE], fp[_F_DT] = alpha, low.d_safe, params.dt
        robust = robust_lower.active(params)
        predict = robust and low.predict_lag and robust_lower._has_lag(params)
        fp[_F_GAINS:_F_GAINS + 3] = robust_lower.nominal_gains(params)
        margin = robust_lower.tube_margin(params) if robust else 0.0
        fp[_F_MARGIN_RHS] = alpha * margin / params.dt if margin > 0 else 0.0
        fp[_F_LINK] = team.link_length
        rate = robust_lower.rate_rows_on(params)
        if rate:
            fp[_F_RATE:_F_RATE + 3] = robust_lower.rate_steps(params)
            fp[_F_STOP] = robust_lower.stopping_deceleration(params)
        fp[_F_CLIP] = clip_obs
        # The objective as the training-time builder forms it (float32 W, Q = WᵀW)
        W = objective_matrix(params, torch.float32)
        fp[_F_Q:_F_Q + 25] = (W.T @ W).double().numpy().ravel()
        fp[_F_W:_F_W + 30] = W.double().numpy().ravel()
        fp[_F_FEAS_TOL] = NativeOptions().active_set_tol
        fp[_F_CERT_TOL] = CERTIFY_TOL
        # the action scale the policy multiplies by (the checkpoint's float32 buffer)
        fp[_F_POLICY_SCALE:_F_POLICY_SCALE + 5] = actor.action_scale.astype(np.float64)
        self.fp = fp
        ip = np.zeros(_I_SIZES + len(sizes), np.int64)
        ip[_I_PREDICT] = int(predict)
        ip[_I_NORM] = int(obs_rms is not None)
        ip[_I_QP] = int(self.uses_qp)
        ip[_I_RATE] = int(rate)
        ip[_I_LAYERS] = len(sizes) - 1
        ip[_I_SIZES:] = sizes
        self.ip = ip
        self.norm = np.ones((2, self.obs_dim))
        if obs_rms is not None:
            self.norm[0] = obs_rms["mean"].double().numpy()
            self.norm[1] = torch.sqrt(obs_rms["var"].double() + 1e-8).numpy()
        self.weights, self.biases = actor.padded()
        rd = ray_directions(params)
        self.ray_box = rd[:, 0].long().numpy().copy()
        angle = rd[:, 1].double().numpy()
        self.rays = np.stack([np.cos(angle), np.sin(angle)])
        self._session: Any = None  # an onnxruntime.InferenceSession (backend "onnx")
        self._module: torch.nn.Sequential | None = None  # backend "torch"
        if backend == "onnx":
            self._session = onnx_session(export_onnx(actor))
        elif backend == "torch":
            self._module = actor.torch_module()
        self.maps: MapArrays | None = None
        self._buffers: dict[int, tuple[np.ndarray, ...]] = {}
        self._last = np.zeros((1, 5))
        self._zero_vel = np.zeros((1, 2, 3))
        self._index1 = np.zeros(1, np.int64)
        self.status = np.zeros(1, np.int64)

    # ---------------------------------------------------------------- construction
    @classmethod
    def load(cls, run_or_checkpoint: str | Path, backend: str = "numpy",
             fallback: str = "stop", map: Any | None = None,
             world: Any | None = None) -> Controller:
        """The controller of a run folder (its ``checkpoints/best.pt``, else ``last.pt``)
        or a checkpoint file, with the run's stored configuration (world, lower level,
        locomotion preset, robust lower level) and observation normaliser. ``world`` (a
        locomotion preset name or ``LocomotionParams``) replaces the stored world, so the
        robust lower level predicts that world's lag
        (:func:`blct.config.world_params`); the policy is unchanged."""
        stored, actor, obs_rms = read_checkpoint(run_or_checkpoint)
        stored_lower = stored.get("lower")
        # asked before the schema check: an NLS run's config is not one this controller reads
        if isinstance(stored_lower, Mapping) and lower_context(stored_lower) != "qp":
            raise ControllerError(f"{run_or_checkpoint}: lower={stored_lower.get('name')} (the "
                                  "NLS lower level) has no compiled controller; use "
                                  "blct.experiments.evaluate with the PPO policy")
        try:  # the controller runs on this machine's CPU whatever device trained the run
            cfg = RunConfig.from_dict({**stored, "device": "cpu"})
        except ConfigError as exc:
            raise ControllerError(f"{run_or_checkpoint}: its stored config: {exc}") from exc
        ppo = cfg.train.ppo
        if not ppo.norm_obs:
            obs_rms = None
        params = cfg.sim if world is None else world_params(cfg.sim, world)
        ctl = cls(params, actor, obs_rms, float(ppo.clip_obs), policy_gradient(cfg.lower),
                  backend, fallback, cfg)
        if map is not None:
            ctl.set_map(map)
        return ctl

    # ---------------------------------------------------------------- maps
    def set_map(self, layout: Any = None, *, walls: Any = None, goal: Any = None) -> None:
        """The map one team is in: a :class:`~blct.scenarios.Layout`, or wall boxes
        ``(W, 5)`` and a goal (their geodesic grid is computed, :func:`layout_from_walls`).
        Resets the last command."""
        if layout is None:
            if walls is None or goal is None:
                raise ControllerError("set_map needs a Layout, or walls= and goal=")
            layout = layout_from_walls(walls, goal)
        self.set_maps([layout])

    def set_maps(self, layouts: Sequence[Any]) -> None:
        """The maps of :meth:`batch` (team ``b`` in map ``index[b]``). Makes one decision
        at the first map's start (discarded), so the first real one finds its compiled code
        loaded (or compiled: ≈ 30 s without numba's cache) and its buffers allocated."""
        if len(layouts) == 0:
            raise ControllerError("set_maps needs at least one map")
        self.maps = map_arrays(layouts, self.params)
        self._buffers.clear()
        self._warm_state = np.asarray(getattr(layouts[0], "start", np.zeros(5)),
                                      np.float64).reshape(1, 5)
        self.prewarm()
        self.reset()

    def prewarm(self) -> None:
        """One throw-away decision (at the first map's start; the last command and status
        are left as they were, the diagnostic buffers ``last_obs`` are not): called shortly
        before a real one (e.g. 2 ms before a 10 Hz tick) it brings the code and data back
        into the caches that other processes emptied meanwhile (bench/deploy.py measured
        ≈ 180 µs → ≈ 46 µs CPU on a shared 2-core machine)."""
        status, obs, y = self.status, getattr(self, "last_obs", None), getattr(
            self, "last_desired", None)
        self._decide(self._warm_state, np.zeros((1, 5)), np.zeros((1, 2, 3)), self._index1)
        self.status, self.last_obs, self.last_desired = status, obs, y

    def reset(self) -> None:
        """Start of an episode: the last command is zero."""
        self._last = np.zeros((1, 5))

    # ---------------------------------------------------------------- decisions
    def __call__(self, state: Any, velocity: Any = None, last_cmd: Any = None) -> np.ndarray:
        """The command ``(5,)`` for one team at ``state (5,)`` with the robots' measured
        own-frame velocities ``velocity (2, 3)`` (zeros if not given; read only by the robust
        lower level), on the map of :meth:`set_map`. ``status[0]`` says how it was made."""
        st = np.asarray(state, np.float64).reshape(1, 5)
        vel = self._zero_vel if velocity is None else np.asarray(velocity, np.float64
                                                                  ).reshape(1, 2, 3)
        last = self._last if last_cmd is None else np.asarray(last_cmd, np.float64
                                                               ).reshape(1, 5)
        z = self._decide(st, last, vel, self._index1)
        self._last = z.copy() if self.uses_qp else self._saturated(st, z)
        return z[0]

    def _saturated(self, st: np.ndarray, z: np.ndarray) -> np.ndarray:
        """``z`` scaled into the robots' limits, as the simulator executes (and observes)
        an unprojected command (:func:`blct.model.kinematics.saturate`)."""
        from blct.model.kinematics import saturate

        p = self.params
        return saturate(torch.from_numpy(st).float(), torch.from_numpy(z).float(), p.team,
                        p.lower.omega_payload_max).double().numpy()

    def batch(self, state: Any, velocity: Any = None, last_cmd: Any = None,
              index: Any = None) -> np.ndarray:
        """Commands ``(B, 5)`` for ``B`` teams: ``state (B, 5)``, ``velocity (B, 2, 3)``,
        ``last_cmd (B, 5)`` (zeros if not given), ``index (B,)`` each team's map in
        :meth:`set_maps` (all 0 if not given). Stateless (no last command kept);
        :attr:`status` per team."""
        st = _rows(state, (5,), "state")
        B = st.shape[0]
        vel = np.zeros((B, 2, 3)) if velocity is None else _rows(velocity, (2, 3), "velocity")
        last = np.zeros((B, 5)) if last_cmd is None else _rows(last_cmd, (5,), "last_cmd")
        idx = np.zeros(B, np.int64) if index is None else _map_indices(index)
        if vel.shape[0] != B or last.shape[0] != B or idx.shape != (B,):
            raise ValueError(f"state, velocity, last_cmd and index need {B} rows, got "
                             f"{vel.shape[0]}, {last.shape[0]} and index of shape {idx.shape}")
        return self._decide(st, last, vel, idx)

    def _decide(self, st: np.ndarray, last: np.ndarray, vel: np.ndarray, idx: np.ndarray
                ) -> np.ndarray:
        mp = self.maps
        if mp is None:
            raise ControllerError("set the map first: controller.set_map(layout) (or "
                                  "set_maps(layouts) for batch)")
        B = st.shape[0]
        if B > 1 or idx[0] != 0:
            if idx.min() < 0 or idx.max() >= len(mp):
                bad = idx[(idx < 0) | (idx >= len(mp))]
                raise ValueError(f"map indices (index) must lie in 0..{len(mp) - 1} (the "
                                 f"maps of set_maps), got {bad[:5].tolist()}")
        bufs = self._buffers.get(B)
        if bufs is None:
            bufs = (np.empty((B, self.obs_dim), np.float32), np.empty((B, mp.rows, 5), np.float32),
                    np.empty((B, mp.rows), np.float32), np.empty((B, 5)), np.empty((B, 5)),
                    np.empty(B, np.int64))
            self._buffers[B] = bufs
            self.ip[_I_K] = mp.K
            self.ip[_I_MAX_STEPS] = 3 * (mp.rows + 5)  # as bilevel.qp.native._solve_active_set
        obs, G, h, y, z, status = bufs
        if self.backend == "numpy":
            ok = decide_batch(st, last, vel, idx, mp.frames, mp.corners, mp.wall_mask, mp.goal,
                         mp.fields, mp.origins, mp.resolution, self.rays, self.ray_box,
                         self.fp, self.ip, self.norm, self.weights, self.biases, obs, G, h, y, z,
                         status)
        else:
            ok = prepare_batch(st, last, vel, idx, mp.frames, mp.corners, mp.wall_mask,
                               mp.goal, mp.fields, mp.origins, mp.resolution, self.rays,
                               self.ray_box, self.fp, self.ip, self.norm, obs, G, h)
            if ok:
                y[:] = self._actor_mean(obs)
                project_batch(y, G, h, self.fp, self.ip, z, status)
        if not ok:
            raise ValueError(_invalid_input(st, vel, last))
        out = z.copy()
        self.status = status.copy()
        if self.fallback == "solver" and self.uses_qp and status.any():
            self._solver_fallback(out, y, G, h)
        self.last_obs, self.last_desired = obs, y
        return out

    def _actor_mean(self, obs: np.ndarray) -> np.ndarray:
        if self._session is not None:
            return self._session.run(None, {"obs": obs})[0]
        assert self._module is not None  # backend "torch" (the numpy one never gets here)
        with torch.inference_mode():
            return self._module(torch.from_numpy(obs)).numpy() * self.actor.action_scale

    def _solver_fallback(self, out: np.ndarray, y: np.ndarray, G: np.ndarray, h: np.ndarray
                         ) -> None:
        """The training-time solver (:func:`bilevel.qp.native.solve`: interior point, ℓ1
        relaxation) on the instances the kernel did not certify."""
        from bilevel import QP
        from bilevel.info import FAILED
        from bilevel.qp.native import solve
        from blct.lower.qp import DQCTLowerLevel

        idx = np.nonzero(self.status)[0]
        builder = DQCTLowerLevel(self.params, torch.float32)
        yt = torch.from_numpy(y[idx]).float()
        qp = builder(yt, {"G": torch.from_numpy(G[idx]), "h": torch.from_numpy(h[idx])})
        sol = solve(QP.trusted(qp.Q.expand(len(idx), 5, 5), qp.q, qp.G, qp.h), NativeOptions())
        usable = (sol.info.status != FAILED).numpy()  # a failed solve's point is no command
        out[idx[usable]] = sol.z.double().numpy()[usable]
        self.status[idx[usable]] = SOLVER


#: The lower level's options this controller implements (blct.lower.qp, robust_lower).
SUPPORTED_LOWER = ("alpha", "d_safe", "yaw_weight", "walls_per_body", "omega_payload_max",
                   "predict_lag", "tube", "lag_rate", "rate_rows", "rate_barrier", "stop_share",
                   "rate_linear", "rate_yaw")


def _check_lower_supported(params: SimParams) -> None:
    """Refuse a lower-level option this controller does not implement (set away from its
    default): its commands would silently differ from the training-time path's."""
    import dataclasses

    from blct.config import LowerParams

    default = LowerParams()
    extra = [f.name for f in dataclasses.fields(LowerParams) if f.name not in SUPPORTED_LOWER
             and getattr(params.lower, f.name) != getattr(default, f.name)]
    if extra:
        raise ControllerError(
            f"sim.lower.{extra[0]}={getattr(params.lower, extra[0])!r} is not implemented by "
            f"blct.controller (it implements {', '.join(SUPPORTED_LOWER)}); evaluate this "
            "run with the PPO policy (blct.experiments.evaluate.policy_controller)")


def _invalid_input(st: np.ndarray, vel: np.ndarray, last: np.ndarray) -> str:
    """The error for inputs the kernels refused: the first team and input with an entry
    that is NaN, inf or beyond the simulator's ±STATE_LIMIT. A state the simulator could
    never be in has no certified command (float32 geometry is meaningless beyond it, and
    overflows further out); like a NaN it is the caller's error, for the whole call."""
    from blct.sim.base import STATE_LIMIT

    for b in range(st.shape[0]):
        for name, a in (("state", st), ("velocity", vel), ("last_cmd", last)):
            row = a[b].ravel()
            bad = ~(np.abs(row) <= STATE_LIMIT)
            if bad.any():
                return (f"{name}[{b}] = {row.tolist()} is NaN, inf or beyond ±{STATE_LIMIT:g} "
                        "(the simulator's valid range): no command; inputs must be finite "
                        "and within it")
    return "state, velocity and last_cmd must be finite and within the simulator's range"


def _map_indices(index: Any) -> np.ndarray:
    """``index`` as int64 map numbers; a float (0.7 was cast to map 0), bool or string
    index is refused by name."""
    a = np.asarray(index)
    if a.dtype.kind not in "iu":
        raise ValueError(f"index must hold integers (map numbers of set_maps), got "
                         f"{a.dtype} {a.ravel()[:5].tolist()}")
    return np.ascontiguousarray(a.astype(np.int64))


def _rows(x: Any, tail: tuple[int, ...], name: str) -> np.ndarray:
    a = np.ascontiguousarray(np.asarray(x, np.float64))
    if a.ndim != 1 + len(tail) or a.shape[1:] != tail or a.shape[0] < 1:
        raise ValueError(f"{name} must have shape (B, {', '.join(map(str, tail))}), "
                         f"got {a.shape}")
    return a
