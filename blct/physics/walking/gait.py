"""The trot's timing and swing-foot curves: a phase generator and Bézier swing profiles.

CHAMP's scheme in outline (the implementation is this project's own): one gait clock;
each leg is in stance for ``stance_duration`` then in swing for ``swing_duration``; a trot
puts the diagonal pairs (FL+RR, FR+RL) half a cycle apart. A swing foot travels from its
lift-off point to its touchdown target along a degree-5 Bézier curve whose repeated end
control points give zero velocity and acceleration at both ends (no scuffing at lift-off,
no stamping at touchdown), and rises along a second Bézier curve to ``swing_height``.

Ground-speed matching (this project's addition): in the trunk frame a stance foot moves at
``−v`` (the sweep) while the trunk walks at ``v``; a swing curve that starts and ends at
rest *in the trunk frame* therefore lifts off and lands moving at ``v`` over the ground,
and the landing foot brakes the robot through friction at every touchdown. Given the
stance feet's displacement over one swing (``drift = −v·T_sw``), :func:`swing_point`
adds ``drift·s`` to the curve and takes it off the Bézier's span, so the foot leaves and
lands at the stance feet's trunk-frame velocity, i.e. at rest on the ground.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Phase offsets of FL, FR, RL, RR in a trot (fraction of a cycle).
TROT_OFFSETS = np.array([0.0, 0.5, 0.5, 0.0])
_BINOM5 = np.array([1.0, 5.0, 10.0, 10.0, 5.0, 1.0])


def bezier5(control: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Degree-5 Bézier curve with ``control (..., 6)`` evaluated at ``s (...)`` in [0, 1]."""
    s = np.clip(np.asarray(s, dtype=float), 0.0, 1.0)[..., None]
    k = np.arange(6)
    basis = _BINOM5 * s**k * (1.0 - s) ** (5 - k)
    return (basis * control).sum(-1)


#: Horizontal progress 0 → 1 (ends held: zero velocity and acceleration at lift-off
#: and touchdown).
PROGRESS = np.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0])
#: Height profile with peak 1 at mid-swing (the middle four points weigh 30/32 at s = ½):
#: it leaves the ground steeply (44 % of the height at s = 0.1) so a foot whose stance
#: leg sagged under load does not drag, and lands with a downward speed for firm contact.
LIFT = np.array([0.0, 1.0, 1.0, 1.0, 1.0, 0.0]) * (32.0 / 30.0)


@dataclass(frozen=True)
class GaitParams:
    """Timing and shape of the trot (s, m).

    0.2 s stance + 0.2 s swing (a 2.5 Hz stride), not CHAMP's Go1 0.25 + 0.25: at the
    team's top speed with a turn (0.8 m/s, 0.3 m/s, 0.6 rad/s) the 0.5 s stride needs
    touchdown points beyond the legs' comfortable reach and measured 0.25 m/s (10 Hz std)
    forward velocity ripple and 0.3 m/s foot slip; the 0.4 s stride measured 0.05 and 0.15.
    """

    stance_duration: float = 0.2
    swing_duration: float = 0.2
    swing_height: float = 0.06

    @property
    def period(self) -> float:
        """One gait cycle (s)."""
        return self.stance_duration + self.swing_duration

    @property
    def duty(self) -> float:
        """Share of the cycle a leg is on the ground."""
        return self.stance_duration / self.period


class PhaseGenerator:
    """The gait clock: per leg, whether it is in stance and how far through its phase."""

    def __init__(self, params: GaitParams, offsets: np.ndarray = TROT_OFFSETS) -> None:
        self.params = params
        self.offsets = np.asarray(offsets, dtype=float)
        self.time = 0.0

    def reset(self) -> None:
        """Restart the clock (both diagonals at the start of a phase)."""
        self.time = 0.0

    def advance(self, dt: float) -> None:
        """Move the clock on by ``dt`` seconds."""
        self.time += dt

    def phases(self) -> tuple[np.ndarray, np.ndarray]:
        """``(stance (4,) bool, progress (4,) in [0, 1))``: progress through the current
        stance or swing of each leg."""
        p = self.params
        cycle = (self.time / p.period + self.offsets) % 1.0
        stance = cycle < p.duty
        progress = np.where(stance, cycle / p.duty, (cycle - p.duty) / (1.0 - p.duty))
        return stance, progress


def swing_point(start: np.ndarray, end: np.ndarray, ground: np.ndarray, height: float,
                s: np.ndarray, drift: np.ndarray | None = None) -> np.ndarray:
    """Swing-foot positions ``(4, 3)``: horizontally from ``start`` to ``end`` (``(4, 3)``,
    only x, y read), vertically ``ground (4,)`` plus the lift profile times ``height``,
    at progress ``s (4,)``.

    ``drift (4, 2)``: the horizontal displacement of a stance foot over one swing (trunk
    frame); the curve ``start + drift·s + B(s)·(end − start − drift)`` then leaves
    ``start`` and reaches ``end`` with velocity ``drift`` per unit of ``s`` (ground-speed
    matching, module doc). ``None``: at rest at both ends (``B`` alone).
    """
    b = bezier5(PROGRESS, s)[:, None]
    if drift is None:
        xy = start[:, :2] + b * (end[:, :2] - start[:, :2])
    else:
        lin = np.clip(np.asarray(s, dtype=float), 0.0, 1.0)[:, None]
        xy = start[:, :2] + lin * drift + b * (end[:, :2] - start[:, :2] - drift)
    z = ground + height * bezier5(LIFT, s)
    return np.concatenate([xy, z[:, None]], -1)
