"""Left turn: a corridor along +x, a 90 deg corner, a second corridor along +y.

Geometry (before the random start jitter, all in metres, team starting at the origin)::

    corridor 1: y in [-w1/2, w1/2], x from -BACK (end cap) to the corner
    corridor 2: x in [xc - w2/2, xc + w2/2], y up to w1/2 + d_goal + END (end cap)
    corner:     centre-lines cross at (xc, 0) with xc = d_start;
                inner (convex) wall corner at (xc - w2/2, w1/2)
    start:      payload at the origin, side by side (payload across the corridor,
                headings +x) if w1 >= 1.40 + 2 * 0.10, else single file along +x
    goal:       (xc + goal_offset, w1/2 + d_goal), i.e. d_goal into corridor 2

Sampled: base width ``U[1.0, 2.5]``, ``w1, w2 = base + U[-0.25, 0.25]`` clipped to
``[0.9, 2.6]`` (correlated, so about half the instances are too narrow side by side while
about 97 % pass the single-file pre-check), ``d_start ~ U[1.5, 2.5]``,
``d_goal ~ U[1.0, 2.5]`` (centre-line path ``d_start + w1/2 + d_goal`` of 2.95-6.3 m, mean
~4.6 m, cf. the paper's 4.4-4.9 m), ``goal_offset`` across corridor 2 up to 0.2 m, and the
start jitter. Six walls, 0.2 m thick.

The ``"hard"`` regime (the hard test split, :func:`blct.scenarios.test_set` with
``split="hard"``) keeps everything but the widths and draws turns near the single-file
limit of the corner: with probability :data:`HARD_RECONFIGURE` a side-by-side start
(``w1 ~ U[1.60, 1.85]``, just above what a side-by-side start needs) into a second corridor
``w2 ~ U[0.44, 0.75]`` that only a single-file team passes (the team must reconfigure
before the corner), else a single-file start with both corridors about the corner's
single-file limit (``base ~ U[0.74, 0.95]``, ``w = base + U[-0.06, 0.06]``). The bands are
calibrated against the verifying A* (:data:`blct.experiments.solvability.VERIFY_CONFIG`): it turns
``0.80 / 0.80`` and ``1.70 / 0.45`` but not ``0.72 / 0.72``, ``0.76 / 0.76`` or
``1.60 / 0.44``; the geometric pre-check is conservative here, and the hard split's
rejection sampling keeps only instances the A* solves. Narrow goal corridors centre the
goal (the goal offset's amplitude shrinks to 0 as ``w2`` drops to 0.8 m).

:mod:`blct.scenarios.right` reuses this construction mirrored (``y -> -y``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from blct.scenarios._common import (
    BACK,
    END,
    START_SIDE_MARGIN,
    check_regime,
    goal_clear,
    grid_cells,
    make_layout,
    nominal_start,
    sample_jitter,
    start_mode,
)
from blct.scenarios._geometry import axis_box
from blct.scenarios.layout import TEAM, WALL_HALF_THICKNESS, Layout
from blct.scenarios.solvability import check_turn

__all__ = ["NAME", "GRID_SHAPE", "sample_params", "build", "generate"]

NAME = "left"

W_BASE = (1.0, 2.5)
W_DELTA = 0.25
W_CLIP = (0.9, 2.6)
D_START = (1.5, 2.5)
D_GOAL = (1.0, 2.5)
GOAL_OFFSET = 0.2

#: Hard regime: probability of a side-by-side start that must reconfigure.
HARD_RECONFIGURE = 0.6
#: Hard regime, side-by-side starts: first corridor just wide enough to start side by
#: side (the start rule's threshold, then up to 0.25 m more); second corridor single file.
HARD_W1_SIDE = (TEAM.side_by_side_width + 2 * START_SIDE_MARGIN, 1.85)
HARD_W2_SIDE = (0.44, 0.75)
#: Hard regime, single-file starts: both corridors about the corner's single-file limit.
HARD_W_BASE = (0.74, 0.95)
HARD_W_DELTA = 0.06

#: Grid shape (rows along y, columns along x) shared by every left/right instance.
GRID_SHAPE = (
    grid_cells(W_CLIP[1] + D_GOAL[1] + END),
    grid_cells(BACK + D_START[1] + 0.5 * W_CLIP[1]),
)


def _walls(w1: float, w2: float, xc: float, y_end: float) -> np.ndarray:
    """The six walls of the left-turn map (unmirrored)."""
    t = 2 * WALL_HALF_THICKNESS
    x0 = -BACK
    xi, xo = xc - 0.5 * w2, xc + 0.5 * w2  # inner / outer wall faces of corridor 2
    ys, yn = -0.5 * w1, 0.5 * w1  # outer (south) / inner (north) faces of corridor 1
    return np.array(
        [
            axis_box(x0 - t, xo + t, ys - t, ys),  # outer wall of corridor 1
            axis_box(x0 - t, xi, yn, yn + t),  # inner wall of corridor 1
            axis_box(x0 - t, x0, ys - t, yn + t),  # end cap behind the start
            axis_box(xo, xo + t, ys - t, y_end + t),  # outer wall of corridor 2
            axis_box(xi - t, xi, yn, y_end + t),  # inner wall of corridor 2
            axis_box(xi - t, xo + t, y_end, y_end + t),  # end cap beyond the goal
        ]
    )


def _geometry(p: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, float]:
    w1, w2 = p["w1"], p["w2"]
    y_goal = 0.5 * w1 + p["d_goal"]
    walls = _walls(w1, w2, p["d_start"], y_goal + END)
    goal = np.array([p["d_start"] + p["goal_offset"], y_goal])
    return walls, goal, y_goal + END


def _widths(rng: np.random.Generator, regime: str) -> tuple[float, float]:
    """``(w1, w2)`` of one instance of ``regime`` (see the module docstring)."""
    if check_regime(regime) == "hard":
        if rng.uniform() < HARD_RECONFIGURE:
            return float(rng.uniform(*HARD_W1_SIDE)), float(rng.uniform(*HARD_W2_SIDE))
        base = rng.uniform(*HARD_W_BASE)
        w1 = float(base + rng.uniform(-HARD_W_DELTA, HARD_W_DELTA))
        return w1, float(base + rng.uniform(-HARD_W_DELTA, HARD_W_DELTA))
    base = rng.uniform(*W_BASE)
    w1 = float(np.clip(base + rng.uniform(-W_DELTA, W_DELTA), *W_CLIP))
    return w1, float(np.clip(base + rng.uniform(-W_DELTA, W_DELTA), *W_CLIP))


def sample_params(
    rng: np.random.Generator, scenario: str = NAME, regime: str = "standard"
) -> dict[str, Any]:
    """Draw the parameters of one turn instance (``scenario`` is ``"left"`` or ``"right"``).

    ``regime`` picks the width distribution: ``"standard"`` (training pools and the
    standard test set) or ``"hard"`` (the hard test split); the rest is shared.
    """
    w1, w2 = _widths(rng, regime)
    d_start = float(rng.uniform(*D_START))
    d_goal = float(rng.uniform(*D_GOAL))
    amp = max(0.0, min(GOAL_OFFSET, 0.5 * w2 - 0.4))  # 0 in goal corridors under 0.8 m
    goal_offset = float(rng.uniform(-amp, amp))
    p: dict[str, Any] = {
        "scenario": scenario,
        "w1": w1,
        "w2": w2,
        "d_start": d_start,
        "d_goal": d_goal,
        "goal_offset": goal_offset,
    }
    walls, _, _ = _geometry(p)
    mode = start_mode(w1)
    p["start_mode"] = mode
    p["jitter"] = sample_jitter(rng, walls, mode)  # mirror-symmetric, so valid for "right"
    p["side_by_side"] = bool(check_turn(w1, w2)[2])
    return p


def build(params: dict[str, Any], with_field: bool = True) -> Layout:
    """Build the layout of a turn from its parameters (mirrored if ``scenario == "right"``).

    ``with_field=False`` skips the geodesic grid (zeros), for cheap geometric checks.
    """
    mirror = params["scenario"] == "right"
    walls, goal, y_top = _geometry(params)
    start = nominal_start(params["start_mode"]) + np.asarray(params["jitter"])
    if not goal_clear(goal, walls):
        raise ValueError(f"goal not in free space for params {params}")
    lower_left = (-BACK, -0.5 * params["w1"])
    if mirror:
        walls[:, 1] *= -1.0
        walls[:, 2] *= -1.0
        start[1:] *= -1.0  # y, theta_p, psi1, psi2
        goal[1] *= -1.0
        lower_left = (-BACK, -y_top)
    tag = check_turn(params["w1"], params["w2"])
    return make_layout(
        params["scenario"],
        walls,
        start,
        goal,
        (params["w1"], params["w2"]),
        params,
        tag,
        lower_left,
        GRID_SHAPE,
        with_field,
    )


def generate(rng: np.random.Generator, regime: str = "standard") -> Layout:
    """A random left-turn layout."""
    return build(sample_params(rng, NAME, regime))
