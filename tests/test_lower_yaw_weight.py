"""The lower level's yaw weight ε: a binding barrier row slows the team, it does not spin
a robot (blct.lower.qp; why ε = 10 and not the first 0.05: docs/design.md §4.2)."""

from __future__ import annotations

import pytest
import torch

from bilevel import QPLayer
from blct.config import LowerParams, SimParams
from blct.lower.qp import DQCTLowerLevel, constraint_rows

# The team in file along +x (payload and both robots heading 0), robot 1's front at x =
# 0.875. A neck face 7.5 cm ahead of its left front corner only (y ≥ 0.05), a wall far
# behind. Turning robot 1 to the left pulls that corner back, so a cheap yaw rate buys
# forward speed: exactly how robots ended broadside at a neck's mouth.
STATE = torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
WALLS = torch.tensor([[[1.0, 1.05, 0.0, 0.05, 1.0], [-3.0, 0.0, 0.0, 0.05, 2.0]]],
                     dtype=torch.float64)
FORWARD = torch.tensor([[0.8, 0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)


def _executed(yaw_weight: float | None) -> torch.Tensor:
    lower = LowerParams() if yaw_weight is None else LowerParams(yaw_weight=yaw_weight)
    params = SimParams(lower=lower)
    ctx = constraint_rows(STATE, WALLS, torch.ones(1, 2, dtype=torch.bool), params)
    z, info = QPLayer("native", "detached")(DQCTLowerLevel(params)(FORWARD, ctx))
    assert int(info.status[0]) == 0
    return z[0]


def test_default_slows_the_team_and_keeps_the_commanded_headings():
    z = _executed(None)
    assert LowerParams().yaw_weight >= 1.0
    assert abs(float(z[3])) < 0.05 and abs(float(z[4])) < 0.05  # ω₁, ω₂ as commanded (0)
    # the row's bound α(d − d_safe)/Δt = 0.5 · 0.025 / 0.1 for the corner's approach
    assert float(z[0]) == pytest.approx(0.125, abs=0.01)


def test_a_small_yaw_weight_spins_the_robot_to_gain_speed():
    """The first ε = 0.05 (docs/design.md §4.2): robot 1 turns at full yaw rate for 5 cm/s."""
    z = _executed(0.05)
    assert float(z[3]) > 0.9
    assert float(z[0]) > 0.15
