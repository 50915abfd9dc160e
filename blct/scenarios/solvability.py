"""Geometric solvability pre-check of generated maps.

docs/design.md §4.7 asks for each instance to be tagged solvable by an offline planner. Until the
planners (A*, RRT*) exist this module supplies a conservative geometric stand-in; **a
planner-verified tag will replace it when the planners land** (the rule below stays as
the cheap pre-filter).

Rule (team dimensions from :data:`blct.scenarios.layout.TEAM`, margin ``m = 0.05`` m on
each side):

* *single file* (``0.30`` m wide, ``L + 0.65 = 1.75`` m long rectangle, robot headings
  along the payload) - the narrowest corridor width ``w_min >= 0.30 + 2 m``, and for a
  turn with corridor widths ``a, b`` the rectangle passes the 90 deg corner by the
  classical ladder-around-a-corner bound applied with the rectangle's width (and the
  margins) subtracted from both corridors::

      ((a - 0.30 - 2m)^(2/3) + (b - 0.30 - 2m)^(2/3))^(3/2) >= 1.75

  (a ladder of length ``l`` turns a corner between corridors ``a, b`` iff
  ``l <= (a^(2/3) + b^(2/3))^(3/2)``; shrinking both corridors by the rectangle's width
  is sufficient, not necessary, for a rectangle, so the check is conservative).
  ``solvable`` is this single-file test.
* *side by side* (``L + 0.30 = 1.40`` m wide, ``0.65`` m long, payload across the
  corridor) - ``w_min >= 1.40 + 2 m`` and, for a turn, the same corner bound with length
  0.65 and width 1.40 (the team turns 90 deg, ending across the second corridor). Stored
  as ``params["side_by_side"]``; instances where it fails force a reconfiguration.

Reconfiguring between the two needs no more width than side by side: with the robots
kept heading along the corridor and the payload rotating between across and along, the
team's extent across the corridor stays below ``max(L sin t + 0.30, 1.143) <= 1.40`` m.
"""

from __future__ import annotations

from typing import Any

from blct.scenarios.layout import TEAM, TeamGeometry

__all__ = ["MARGIN", "ladder_length", "corner_passable", "check_straight", "check_turn",
           "precheck"]

#: Clearance required on each side of the team (m).
MARGIN = 0.05


def ladder_length(a: float, b: float) -> float:
    """Longest ladder (zero width) that turns a 90 deg corner between corridors ``a``, ``b``."""
    a, b = max(a, 0.0), max(b, 0.0)
    return float((a ** (2.0 / 3.0) + b ** (2.0 / 3.0)) ** 1.5)


def corner_passable(
    a: float, b: float, length: float, width: float, margin: float = MARGIN
) -> bool:
    """Conservative test that a ``length x width`` rectangle turns the ``a``/``b`` corner."""
    shrink = width + 2.0 * margin
    if min(a, b) < shrink:
        return False
    return ladder_length(a - shrink, b - shrink) >= length


def check_straight(widths: tuple[float, ...], team: TeamGeometry = TEAM) -> tuple[bool, str, bool]:
    """``(solvable, reason, side_by_side)`` for a straight corridor of varying width."""
    w_min = min(widths)
    side = w_min >= team.side_by_side_width + 2.0 * MARGIN
    need = team.single_file_width + 2.0 * MARGIN
    if w_min < need:
        return False, f"narrowest width {w_min:.3f} < {need:.2f} (single file)", side
    return True, "ok", side


def check_turn(w1: float, w2: float, team: TeamGeometry = TEAM) -> tuple[bool, str, bool]:
    """``(solvable, reason, side_by_side)`` for a 90 deg turn between corridors ``w1``, ``w2``."""
    ok, reason, _ = check_straight((w1, w2), team)
    side = min(w1, w2) >= team.side_by_side_width + 2.0 * MARGIN and corner_passable(
        w1, w2, team.side_by_side_length, team.side_by_side_width
    )
    if not ok:
        return False, reason, side
    if not corner_passable(w1, w2, team.single_file_length, team.single_file_width):
        bound = ladder_length(
            w1 - team.single_file_width - 2 * MARGIN, w2 - team.single_file_width - 2 * MARGIN
        )
        return (
            False,
            f"corner too tight in single file: ladder bound {bound:.3f} "
            f"< {team.single_file_length:.2f}",
            side,
        )
    return True, "ok", side


def precheck(layout: Any, team: TeamGeometry = TEAM) -> tuple[bool, str, bool]:
    """The pre-check of a stored map ``layout`` for ``team`` (e.g. another robot body,
    :func:`blct.config.robot_team`): ``(solvable, reason, side_by_side)``. The maps were
    generated and tagged for the default :data:`TEAM`; this asks the same rule again for
    another footprint without regenerating them (forward: :func:`check_straight` on its
    widths; left / right: :func:`check_turn`)."""
    scenario = layout.scenario or layout.params.get("scenario", "")
    if scenario == "forward":
        return check_straight(tuple(layout.widths), team)
    if scenario in ("left", "right"):
        w1, w2 = layout.widths
        return check_turn(w1, w2, team)
    raise ValueError(f"no pre-check for scenario {scenario!r}")
