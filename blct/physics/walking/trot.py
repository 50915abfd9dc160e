"""The trot controller: a body velocity command in, 12 joint position targets out.

CHAMP's model-based scheme (the code is this project's own): a gait clock
(:class:`~.gait.PhaseGenerator`) says which legs are on the ground; a stance foot is swept
backwards under the trunk at the commanded body velocity, ``ṗ = −(v + ω × p)`` in the trunk
frame, so that the ground-fixed foot pushes the trunk at ``(v, ω)``; a swing foot flies
along Bézier curves (:func:`~.gait.swing_point`) to its next touchdown point, chosen by
Raibert's rule ``p_td = p_nom + ½ T_st v_h + k (v̂_h − v_h)`` (``v_h = v + ω × p_nom`` the
hip's commanded velocity, ``v̂_h`` its measured one: a robot going or turning too fast steps
further out and brakes); the feet go through the
leg inverse kinematics (:mod:`.legs`) to joint targets that the joint-PD actuators
(:class:`~.model.JointPD`) track.

The body twist the feet are swept at is the command (saturated to ``vel_limits``, its
rate limited to ``accel_limit``: :func:`limit_rate`) plus an integral loop on the
velocity error that removes slip and sag; the *sum* is kept inside the velocity box
(``vel_limits``), and the integral is clamped back to what the box leaves it
(back-calculation anti-windup), so the feet are never swept faster than the robot's
velocity limits and a saturated loop stores nothing that it would release later. A swing
foot lifts off and lands at ground speed (:func:`~.gait.swing_point`'s ``drift``), so
touchdown does not brake the robot.

Targets are in the trunk frame, so the four stance feet define the trunk's attitude (the
support keeps it parallel to the ground, as far as the stance legs' PD stiffness holds
it); ``level_gain`` adds an attitude feedback: a stance foot's height is moved by the
roll/pitch error times its lever arm (the leg on the high side shortened, on the low side
lengthened). The measured velocity is the trunk's own, low-pass filtered over
``velocity_filter`` seconds: a state estimator's output on the real robot, the
simulator's here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from blct.physics.walking import legs
from blct.physics.walking.gait import GaitParams, PhaseGenerator, swing_point
from blct.physics.walking.model import HOME, LegGeometry


@dataclass(frozen=True)
class TrotParams:
    """Parameters of the trot controller (SI units)."""

    gait: GaitParams = field(default_factory=GaitParams)
    height: float = 0.27  # nominal trunk height over the foot centres (m)
    stance_width: float = 0.0  # extra lateral offset of the feet beyond the hips (m)
    raibert_gain: float = 0.15  # k of Raibert's rule (s)
    # attitude feedback (m of foot height per rad of tilt per m of lever arm), tuned on
    # command reversals at full forward speed (docs/physics.md, the trot's stress waves)
    level_gain: float = 0.5
    velocity_filter: float = 0.05  # time constant of the measured-velocity filter (s)
    press_rate: float = 0.5  # speed at which a landed foot is pressed to nominal (m/s)
    # the stance legs' share of the weight, as a feedforward in the PD targets
    # (q += −Jᵀ f / k_p, f the foot's share of m·g): the legs do not sag or splay under
    # load, so the two feet of a diagonal do not fight (that gave a yaw wobble of
    # ±0.35 rad/s in place); 0 turns it off
    support_mass: float = 12.74  # kg: the Go1 of go1.xml (a payload share adds to it)
    kp: float = 150.0  # the actuators' k_p (model.JointPD), to turn torques into targets
    max_step: float = 0.15  # limit on a touchdown point's distance from nominal (m)
    vel_limits: tuple[float, float, float] = (0.8, 0.4, 1.0)  # saturation of the command
    # integral velocity feedback (1/s) per axis: the sweep speed is the command plus
    # k_i ∫(command − measured), the sum kept inside vel_limits (module doc); removes the
    # slow bias of slip and leg sag
    integral_gain: tuple[float, float, float] = (1.0, 1.0, 1.0)
    integral_limit: tuple[float, float, float] = (0.3, 0.2, 0.5)  # its clamp (m/s, rad/s)
    # the command is followed at most this fast (linear m/s² in norm, yaw rad/s²): a step
    # from standstill to full speed would throw the trunk off its feet
    accel_limit: tuple[float, float] = (1.5, 3.0)


class TrotController:
    """One Go1's trot: :meth:`update` turns a command and measured state into joint targets."""

    def __init__(self, geom: LegGeometry, params: TrotParams = TrotParams()) -> None:
        self.geom = geom
        self.params = params
        self.clock = PhaseGenerator(params.gait)
        sides = np.array([geom.side(i) for i in range(4)])
        self.nominal = geom.hips.copy()
        self.nominal[:, 1] += sides * (geom.offset + params.stance_width)
        self.nominal[:, 2] = -params.height
        self.reset()

    def reset(self) -> None:
        """Stand at the nominal posture, clock at zero."""
        self.clock.reset()
        self.feet = self.nominal.copy()
        self.liftoff = self.nominal.copy()
        self.was_stance = np.ones(4, dtype=bool)
        self.v_meas = np.zeros(3)
        self.integral = np.zeros(3)
        self.cmd = np.zeros(3)
        self.twist = np.zeros(3)  # the body twist the stance feet were last swept at

    def stand_targets(self) -> np.ndarray:
        """Joint targets ``(12,)`` of the nominal standing posture."""
        return legs.inverse(self.geom, self.nominal).ravel()

    def update(self, command: np.ndarray, velocity: np.ndarray, tilt: np.ndarray,
               dt: float, joints: np.ndarray | None = None) -> np.ndarray:
        """Advance by ``dt`` and return joint targets ``(12,)``.

        ``command`` ``(v_x, v_y, ω)`` and ``velocity`` (measured, the same axes) are in the
        trunk's heading frame; ``tilt`` is ``(roll, pitch)`` in radians; ``joints`` the
        measured joint angles ``(12,)``: the stance feet's measured height (where the
        ground is, after the stance legs' sag under load) is the swing curves' base.
        """
        p = self.params
        box = np.array(p.vel_limits)
        goal = np.clip(np.asarray(command, dtype=float), -box, box)
        self.cmd = cmd = limit_rate(self.cmd, goal, p.accel_limit, dt)
        a = dt / max(p.velocity_filter, dt)
        self.v_meas += a * (np.asarray(velocity, dtype=float) - self.v_meas)
        self.clock.advance(dt)
        stance, s = self.clock.phases()
        lim = np.array(p.integral_limit)
        integral = np.clip(self.integral + np.array(p.integral_gain) * (cmd - self.v_meas)
                           * dt, -lim, lim)
        # command + correction inside the box; the integral keeps only what is applied
        self.integral = np.clip(integral, -box - cmd, box - cmd)
        self.twist = cmd + self.integral
        vx, vy, wz = self.twist
        # stance sweep: ground-fixed feet move backwards in the trunk frame
        sweep = np.stack([vx - wz * self.feet[:, 1], vy + wz * self.feet[:, 0]], -1)
        # Raibert touchdown target
        nom = self.nominal
        v_nom = np.stack([vx - wz * nom[:, 1], vy + wz * nom[:, 0]], -1)
        vm, wm = self.v_meas[:2], self.v_meas[2]
        v_hip = np.stack([vm[0] - wm * nom[:, 1], vm[1] + wm * nom[:, 0]], -1)
        reach = 0.5 * p.gait.stance_duration * v_nom + p.raibert_gain * (v_hip - v_nom)
        norm = np.linalg.norm(reach, axis=-1, keepdims=True)
        reach *= np.minimum(1.0, p.max_step / np.maximum(norm, 1e-9))
        target = nom.copy()
        target[:, :2] += reach
        lifting = ~stance & self.was_stance
        self.liftoff[lifting] = self.feet[lifting]
        feet = self.feet.copy()
        feet[stance, :2] -= sweep[stance] * dt
        # a foot lands where the ground is (the stance legs' sagged height) and is then
        # pressed to the nominal height at ``press_rate``: no step in the PD target
        feet[stance, 2] = np.maximum(-p.height, feet[stance, 2] - p.press_rate * dt)
        ground = -p.height
        if joints is not None and stance.any():
            ground = float(legs.forward(self.geom, joints)[stance, 2].mean())
        # a swing foot leaves and lands at the stance feet's trunk-frame velocity (−v_nom)
        fly = swing_point(self.liftoff, target, np.full(4, ground), p.gait.swing_height, s,
                          -v_nom * p.gait.swing_duration)
        feet[~stance] = fly[~stance]
        self.feet = feet
        self.was_stance = stance
        out = feet.copy()
        if p.level_gain:
            roll, pitch = tilt
            out[stance, 2] += p.level_gain * (roll * feet[stance, 1]
                                              - pitch * feet[stance, 0])
        q = legs.inverse(self.geom, out)
        if p.support_mass > 0 and stance.any():
            force = np.array([0.0, 0.0, 9.81 * p.support_mass / stance.sum()])
            jac = legs.jacobian(self.geom, q)
            q[stance] -= np.einsum("lij,i->lj", jac[stance], force) / p.kp
        return q.ravel()


def limit_rate(previous: np.ndarray, goal: np.ndarray, accel_limit: tuple[float, float],
               dt: float) -> np.ndarray:
    """One control period of the command's rate limit: ``previous (3,)`` moved towards
    ``goal (3,)`` by at most ``accel_limit[0]·dt`` in the norm of (v_x, v_y) and
    ``accel_limit[1]·dt`` in ω."""
    step = np.asarray(goal, dtype=float) - previous
    lin = np.linalg.norm(step[:2])
    if lin > accel_limit[0] * dt:
        step[:2] *= accel_limit[0] * dt / lin
    step[2] = np.clip(step[2], -accel_limit[1] * dt, accel_limit[1] * dt)
    return previous + step


def home_targets() -> np.ndarray:
    """go1.xml's home posture as joint targets ``(12,)``."""
    return np.tile(HOME, 4)
