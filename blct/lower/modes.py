"""What a run's ``lower`` config asks of the policy (its :class:`bilevel.BilevelPolicy`
mode) and of the simulator (the context its rows are built from): read by the training run
and the onboard controller alike."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, cast

from bilevel.rl.policy import Mode

__all__ = ["LOWER_MODES", "policy_mode", "lower_context"]

LOWER_MODES = ("detached", "straight_through", "implicit")


def _get(lower: Any, key: str) -> Any:
    return lower[key] if isinstance(lower, Mapping) else getattr(lower, key)


def policy_mode(lower: Any) -> Mode:
    """The :class:`BilevelPolicy` mode a ``lower`` config asks for (validated): the typed
    one of a run (``RunConfig.lower``) or the dict a saved checkpoint holds."""
    if _get(lower, "name") == "none":
        return "none"
    gradient = _get(lower, "gradient")
    if gradient not in LOWER_MODES:
        raise ValueError(
            f"lower.gradient={gradient!r} is not valid; choose one of {LOWER_MODES} "
            "(or lower=none for the plain-RL baseline)"
        )
    return cast(Mode, gradient)  # one of LOWER_MODES, checked above


def lower_context(lower: Any) -> str:
    """The simulator context (``DQCTSim(context=...)``) a ``lower`` config (typed or a
    dict) needs."""
    return "nls" if _get(lower, "name") == "nls" else "qp"
