"""Parameters of the DQCT team, the lower level and the reward, validated on construction;
the simulator parameters of a run config (:func:`sim_params`) and the same parameters in
another locomotion world (:func:`world_params`), read alike by the onboard controller and
the experiments.

A *locomotion world* is the model the commands are executed through: a preset name of
:mod:`blct.model.locomotion` (``"ideal"``, ``"go1"``, ``"go1_rough"``, ``"go1_walking"``)
or a :class:`~blct.model.locomotion.LocomotionParams`. (The simulators a team runs in —
kinematic, planar MuJoCo, walking — are :class:`blct.worlds.World`.)
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from blct.model.locomotion import LocomotionParams, preset

#: a locomotion world: a preset name (str) or a LocomotionParams
LocomotionWorld = Any


def _is_real(value: Any) -> bool:
    """A finite int or float, not a bool (``True`` is an int to Python, never a speed here)."""
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value))


def _is_count(value: Any) -> bool:
    """An int that is not a bool."""
    return isinstance(value, int) and not isinstance(value, bool)


def _positive(obj: Any, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not _is_real(value) or value <= 0:
            raise ValueError(f"{type(obj).__name__}.{name} must be > 0, got {value!r}")


def _non_negative(obj: Any, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not _is_real(value) or value < 0:
            raise ValueError(f"{type(obj).__name__}.{name} must be ≥ 0, got {value!r}")


@dataclass(frozen=True)
class TeamParams:
    """Robot team (docs/design.md §4.6 defaults): link, footprints and anisotropic velocity limits.

    The one description of the team's dimensions: the simulator, the lower level, the map
    generators and the solvability pre-check (there under its old name
    :class:`blct.scenarios.layout.TeamGeometry`, an alias) all read it. Link length ``L``
    between the robot centres, Go1-like robot footprint, the paper's 45 x 4 in payload.
    The robot box (``robot_length`` × ``robot_width``, centred on the robot's position,
    along its heading) is a robot body of :data:`ROBOTS`, chosen by the ``robot`` config
    group (``robot=go1_box``, the default, or ``robot=go1_trot``; :func:`robot_params`).
    """

    link_length: float = 1.10  # L, distance between the robot centres (m)
    payload_length: float = 1.143  # 45 in
    payload_width: float = 0.102  # 4 in
    robot_length: float = 0.65  # Go1 body
    robot_width: float = 0.30
    vx_max: float = 0.8  # forward speed limit in each robot's frame (m/s)
    vy_max: float = 0.4  # lateral speed limit (2:1, CHAMP Go1 gait config)
    omega_max: float = 1.0  # yaw-rate limit of each robot and heading rate (rad/s)

    def __post_init__(self) -> None:
        _positive(self, *(f.name for f in fields(self)))
        if self.robot_length >= self.link_length:
            raise ValueError(
                f"TeamParams.robot_length must be < link_length ({self.link_length}), got "
                f"{self.robot_length}: the two robots' boxes would overlap in single file")

    @property
    def side_by_side_width(self) -> float:
        """Extent across the direction of travel side by side (``L + robot width``)."""
        return self.link_length + self.robot_width

    @property
    def side_by_side_length(self) -> float:
        """Extent along the direction of travel side by side (a robot's length)."""
        return self.robot_length

    @property
    def single_file_width(self) -> float:
        """Extent across the direction of travel in single file (a robot's width)."""
        return self.robot_width

    @property
    def single_file_length(self) -> float:
        """Extent along the direction of travel in single file (``L + robot length``)."""
        return self.link_length + self.robot_length


#: Robot bodies: the box every consumer of :class:`TeamParams` models a robot as (m), by
#: the name of its ``robot`` config group option (``configs/dqct/robot/<name>.yaml``, which
#: sets ``sim.team.robot_length`` / ``robot_width``; tests/test_robot_footprint.py checks the
#: files against this table). ``go1_box``: the Go1 standing (its trunk, hips and legs,
#: 0.276 m ahead of the trunk's origin, 0.362 m behind, ±0.150 m; the default of every
#: result). ``go1_trot``: the swept extent of the trotting Go1 in the MuJoCo walking world,
#: twice the p99 of its collision geoms' reach from the trunk in its heading frame (feet,
#: legs, trunk sway), rounded up to the centimetre — reach ahead / behind / left / right
#: p99 0.318 / 0.409 / 0.219 / 0.219 m, p95 0.292 / 0.404 / 0.201 / 0.201, max 0.365 /
#: 0.412 / 0.266 / 0.263, over 26 points of the velocity box held 5 s each and 3 random
#: 60 s command sequences (``bench/go1_walking_footprint.py --measure``,
#: results/physics/go1_footprint.json; docs/physics.md). The box is centred, so its
#: length is twice the rear reach (the rear knees), 9 cm more ahead than the feet need.
ROBOTS: dict[str, dict[str, float]] = {
    "go1_box": {"robot_length": 0.65, "robot_width": 0.30},
    "go1_trot": {"robot_length": 0.82, "robot_width": 0.44},
}


def robot_team(robot: str, team: TeamParams | None = None) -> TeamParams:
    """``team`` (default :class:`TeamParams`) with the robot box of body ``robot``."""
    if robot not in ROBOTS:
        raise ValueError(f"unknown robot {robot!r}; choose from {sorted(ROBOTS)}")
    return dataclasses.replace(team or TeamParams(), **ROBOTS[robot])


def robot_params(params: SimParams, robot: str) -> SimParams:
    """``params`` with the robot box of body ``robot`` (what ``robot=<name>`` does to a
    run's ``sim.team``; for scripts that build their parameters without Hydra)."""
    return dataclasses.replace(params, team=robot_team(robot, params.team))


def robot_name(team: TeamParams) -> str:
    """The :data:`ROBOTS` name of ``team``'s robot box, or ``"custom"``."""
    for name, box in ROBOTS.items():
        if all(getattr(team, k) == v for k, v in box.items()):
            return name
    return "custom"


#: the fewest ``walls_per_body`` the command-rate rows run with: with their small barrier
#: rate a wall ahead needs a row from far away, and 2 walls' worth of the closest pairs
#: (the side walls of a corridor) left it out (go1_walking, forward, noise free, a
#: scripted driver: relaxed QPs 3.6 % with 2, 0.6 % with 4, 0 with 6)
RATE_ROWS_WALLS = 6

#: how the barrier rows respect the command-rate rows' limit (LowerParams.rate_barrier)
RATE_BARRIERS = ("stopping", "proportional")


@dataclass(frozen=True)
class LowerParams:
    """The DQCT lower-level QP (docs/design.md §4.2)."""

    alpha: float = 0.5  # control-barrier rate: n·v ≥ −α (d − d_safe)/Δt
    d_safe: float = 0.05  # safety margin kept from walls (m)
    # ε, weight of the robots' own yaw-rate tracking. Large on purpose: with a small ε
    # (the first choice, 0.05) turning a robot is the cheapest way out of a barrier row, so the
    # QP swings robots broadside at a neck's mouth, where the turn back is then forbidden
    # (deadlock). With ε = 10 it slows the team instead and the heading stays the policy's
    # (docs/robustness.md, "The lower level's yaw weight").
    yaw_weight: float = 10.0
    walls_per_body: int = 2  # nearest walls given collision rows, per body
    omega_payload_max: float = 1.0  # limit on the payload's turn rate (rad/s)
    # barrier rows for the velocity the robots will execute under the world's nominal
    # locomotion lag, (1 − g)·u + g·v(z), u the lag state (blct.lower.robust); off: for z
    predict_lag: bool = True
    # noise tube k ≥ 0: keep d_safe + k·Δt·σ_v from walls, σ_v the world preset's
    # unpredictable velocity error (noise, sway, bias/drift share; blct.lower.robust)
    tube: float = 1.0
    # cap each barrier row's approach speed at √(2·a·gap), a the world preset's linear
    # acceleration limit (its gentlest draw): a robot can stop before the margin
    brake: bool = False
    # cap the barrier rate α at the lag's per-step response g = 1 − exp(−Δt/τ) of the
    # world's nominal preset (its slowest axis): a lagged robot sheds only the share g of
    # its approach speed per step, so rows with α > g can become infeasible a step later
    # (blct.lower.robust.barrier_rate); no-op in the ideal world
    lag_rate: bool = True
    # command-rate rows: each robot's own-frame command stays within a·Δt/g of the team
    # command its lag state amounts to, per axis (a the rate limit, g the lag's per-step
    # response), so its executed velocity changes by at most a·Δt a step; and the barrier
    # rows are made braking-aware (rate_barrier; blct.lower.robust.rate_steps, barrier_rate)
    rate_rows: bool = False
    # how the barrier rows respect the rate limit with rate_rows: "stopping" caps each
    # row's approach speed at the speed from which a rate-limited brake stops before the
    # margin (a per-row stopping distance); "proportional" caps α at the share a braking
    # team sheds per step, Δt/N_max (provably feasible for a translating team, and slow)
    rate_barrier: str = "stopping"
    # the share of the rate rows' linear limit the stopping barrier plans to brake with;
    # the rest of each step's a·Δt is left for what the rows do not predict (noise, a
    # turn, several rows binding at once)
    stop_share: float = 0.5
    # the rate rows' limits: linear (m/s², per own-frame axis) and yaw (rad/s²); 0 = the
    # world preset's locomotion.accel_max at its gentlest randomised draw
    rate_linear: float = 0.0
    rate_yaw: float = 0.0

    def __post_init__(self) -> None:
        _positive(self, "alpha", "d_safe", "yaw_weight", "omega_payload_max")
        _non_negative(self, "tube", "rate_linear", "rate_yaw")
        if not isinstance(self.rate_rows, bool):
            raise ValueError(
                f"LowerParams.rate_rows must be true or false, got {self.rate_rows!r}")
        if not isinstance(self.lag_rate, bool):
            raise ValueError(
                f"LowerParams.lag_rate must be true or false, got {self.lag_rate!r}")
        if not isinstance(self.brake, bool):
            raise ValueError(f"LowerParams.brake must be true or false, got {self.brake!r}")
        if not _is_real(self.stop_share) or not 0 < self.stop_share <= 1:
            raise ValueError(f"LowerParams.stop_share must be in (0, 1], got {self.stop_share!r}")
        if self.rate_barrier not in RATE_BARRIERS:
            raise ValueError(f"LowerParams.rate_barrier must be one of {RATE_BARRIERS}, got "
                             f"{self.rate_barrier!r}")
        if not isinstance(self.predict_lag, bool):
            raise ValueError(
                f"LowerParams.predict_lag must be true or false, got {self.predict_lag!r}")
        if self.alpha > 1:
            raise ValueError(f"LowerParams.alpha must be in (0, 1], got {self.alpha}")
        if not _is_count(self.walls_per_body) or self.walls_per_body < 1:
            raise ValueError(
                f"LowerParams.walls_per_body must be a positive int, got {self.walls_per_body!r}"
            )
        if self.rate_rows and self.walls_per_body < RATE_ROWS_WALLS:
            raise ValueError(
                f"LowerParams.rate_rows needs walls_per_body ≥ {RATE_ROWS_WALLS} (got "
                f"{self.walls_per_body}): a rate-limited team needs ~1 m to stop, so a wall "
                "far ahead must have a row before the team is too fast to stop for it "
                "(docs/design.md §7); set sim.lower.walls_per_body="
                f"{RATE_ROWS_WALLS}")


@dataclass(frozen=True)
class RewardParams:
    """Dense version of the paper's Eq. 6: −time + λ₁ progress + λ₂ Σ(vₓ − |v_y|)."""

    time_penalty: float = 0.02  # per step
    progress: float = 10.0  # λ₁ per metre of geodesic progress
    forward_motion: float = 0.02  # λ₂ per (m/s) of Σ_k (v_x,k − |v_y,k|), per step
    success_bonus: float = 10.0
    collision_penalty: float = 10.0

    def __post_init__(self) -> None:
        _non_negative(self, *(f.name for f in fields(self)))


@dataclass(frozen=True)
class SimParams:
    """Simulation settings.

    Two ways to model the locomotion controller, one at a time: ``locomotion`` (the model
    of :mod:`blct.model.locomotion`: per-axis lag in each robot's own frame, acceleration
    limits, drift, bias, noise, gait sway, yaw-rate error, domain randomisation; a preset
    by ``locomotion=go1`` on the command line), or the plain model that came first,
    ``tracking_tau`` / ``tracking_noise``: one first-order lag of both robots' linear
    velocities in the payload frame and white noise added to them (the noise persists in
    the lag state), yaw rates executed exactly. Setting both is refused: they would
    describe the same controller twice.
    """

    dt: float = 0.1  # 10 Hz, as the paper
    time_limit: float = 30.0  # s
    goal_tolerance: float = 0.2  # m
    tracking_tau: float = 0.0  # plain model: lag of the robots' payload-frame velocity (s)
    tracking_noise: float = 0.0  # plain model: std of the velocity noise per step (m/s)
    ray_range: float = 3.0  # m
    payload_rays: int = 16
    robot_rays: int = 8
    team: TeamParams = field(default_factory=TeamParams)
    lower: LowerParams = field(default_factory=LowerParams)
    reward: RewardParams = field(default_factory=RewardParams)
    locomotion: LocomotionParams = field(default_factory=LocomotionParams)

    def __post_init__(self) -> None:
        _positive(self, "dt", "time_limit", "goal_tolerance", "ray_range")
        _non_negative(self, "tracking_tau", "tracking_noise")
        if not isinstance(self.locomotion, LocomotionParams):
            raise ValueError("SimParams.locomotion must be a LocomotionParams, got "
                             f"{type(self.locomotion).__name__}")
        if self.tracking and self.locomotion.active:
            raise ValueError(
                "set either the locomotion model (sim.locomotion, e.g. locomotion=go1, the "
                "default) or the plain tracking model (locomotion=ideal with sim.tracking_tau "
                "/ sim.tracking_noise), not both: "
                f"got tracking_tau={self.tracking_tau}, tracking_noise={self.tracking_noise} "
                "with an active locomotion model")
        for name in ("payload_rays", "robot_rays"):
            value = getattr(self, name)
            if not _is_count(value) or value < 0:
                raise ValueError(f"SimParams.{name} must be an int ≥ 0, got {value!r}")

    @property
    def tracking(self) -> bool:
        """Whether the plain tracking model (lag and noise) is on."""
        return self.tracking_tau > 0 or self.tracking_noise > 0

    @property
    def max_steps(self) -> int:
        return int(round(self.time_limit / self.dt))

    @classmethod
    def from_dict(cls, cfg: dict[str, Any] | None) -> SimParams:
        """Build from a (Hydra) mapping; unknown keys raise with the valid ones listed."""
        cfg = dict(cfg or {})
        nested = {"team": TeamParams, "lower": LowerParams, "reward": RewardParams}
        kwargs: dict[str, Any] = {}
        valid = {f.name for f in fields(cls)}
        for key, value in cfg.items():
            if key not in valid:
                raise ValueError(f"unknown sim parameter {key!r}; valid: {sorted(valid)}")
            if key == "locomotion":
                kwargs[key] = (value if isinstance(value, LocomotionParams)
                               else LocomotionParams.from_dict(value))
            elif key in nested:
                sub = nested[key]
                if key == "lower":
                    value = _without_removed_lower(value)
                sub_valid = {f.name for f in fields(sub)}
                bad = set(value) - sub_valid
                if bad:
                    raise ValueError(
                        f"unknown {key} parameter(s) {sorted(bad)}; valid: {sorted(sub_valid)}"
                    )
                kwargs[key] = sub(**dict(value))
            else:
                kwargs[key] = value
        return cls(**kwargs)

    def to_dict(self) -> dict[str, Any]:
        """Plain values (tuples as lists), as ``configs/dqct/sim/default.yaml`` holds them."""
        out = asdict(self)
        out["locomotion"] = self.locomotion.to_dict()
        return out


#: ``sim.lower`` options removed after they were measured as no gain (docs/robustness.md),
#: with the value every stored run that predates the removal holds: such a run's
#: ``config.yaml`` / checkpoint still reads, anything else names the removal
REMOVED_LOWER = {"lag_objective": False}


def _without_removed_lower(lower: Any) -> dict[str, Any]:
    out = dict(lower)
    for key, off in REMOVED_LOWER.items():
        if key in out:
            if out.pop(key) != off:
                raise ValueError(f"sim.lower.{key} was removed (measured no gain: "
                                 "docs/robustness.md); drop the override")
    return out


def sim_params(cfg: dict[str, Any]) -> SimParams:
    """The simulator parameters of run config ``cfg`` (its ``sim`` block)."""
    return SimParams.from_dict(cfg.get("sim") or {})


def world_name(world: LocomotionWorld) -> str:
    """A locomotion world's preset name, or ``"custom"``."""
    return world if isinstance(world, str) else "custom"


def world_params(params: SimParams, world: LocomotionWorld) -> SimParams:
    """``params`` with its locomotion replaced by ``world`` (and the plain tracking lag /
    noise of ``sim.tracking_*`` cleared: the world defines the whole locomotion)."""
    loco = preset(world) if isinstance(world, str) else world
    if not isinstance(loco, LocomotionParams):
        raise TypeError(f"a world is a preset name or a LocomotionParams, got {world!r}")
    return dataclasses.replace(params, tracking_tau=0.0, tracking_noise=0.0, locomotion=loco)


def is_ideal(world: LocomotionWorld) -> bool:
    """Whether ``world`` executes commands exactly."""
    loco = preset(world) if isinstance(world, str) else world
    return bool(loco == preset("ideal"))
