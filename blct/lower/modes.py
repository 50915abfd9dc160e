"""What a run's ``lower`` config asks of the policy (its :class:`bilevel.BilevelPolicy`
mode) and of the simulator (the context its rows are built from): read by the training run
and the onboard controller alike."""

from __future__ import annotations

from typing import Any, cast

from bilevel.rl.policy import Mode

__all__ = ["LOWER_MODES", "policy_mode", "lower_context"]

LOWER_MODES = ("detached", "straight_through", "implicit")


def policy_mode(lower: dict[str, Any]) -> Mode:
    """The :class:`BilevelPolicy` mode a ``lower`` config asks for (validated)."""
    if lower["name"] == "none":
        return "none"
    gradient = lower["gradient"]
    if gradient not in LOWER_MODES:
        raise ValueError(
            f"lower.gradient={gradient!r} is not valid; choose one of {LOWER_MODES} "
            "(or lower=none for the plain-RL baseline)"
        )
    return cast(Mode, gradient)  # one of LOWER_MODES, checked above


def lower_context(lower: dict[str, Any]) -> str:
    """The simulator context (``DQCTSim(context=...)``) a ``lower`` config needs."""
    return "nls" if lower["name"] == "nls" else "qp"
