"""What a run's ``lower`` config asks of the policy (its :class:`bilevel.BilevelPolicy`
``gradient``, the config's ``lower.gradient``) and of the simulator (the context its rows
are built from): read by the training run and the onboard controller alike."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, cast

from bilevel.rl.policy import PolicyGradient

__all__ = ["LOWER_GRADIENTS", "policy_gradient", "lower_context"]

LOWER_GRADIENTS = ("detached", "straight_through", "implicit")


def _get(lower: Any, key: str) -> Any:
    return lower[key] if isinstance(lower, Mapping) else getattr(lower, key)


def policy_gradient(lower: Any) -> PolicyGradient:
    """The :class:`BilevelPolicy` ``gradient`` a ``lower`` config asks for (validated): the typed
    one of a run (``RunConfig.lower``) or the dict a saved checkpoint holds."""
    if _get(lower, "name") == "none":
        return "none"
    gradient = _get(lower, "gradient")
    if gradient not in LOWER_GRADIENTS:
        raise ValueError(
            f"lower.gradient={gradient!r} is not valid; choose one of {LOWER_GRADIENTS} "
            "(or lower=none for the plain-RL baseline)"
        )
    return cast(PolicyGradient, gradient)  # one of LOWER_GRADIENTS, checked above


def lower_context(lower: Any) -> str:
    """The simulator context (``DQCTSim(context=...)``) a ``lower`` config (typed or a
    dict) needs."""
    return "nls" if _get(lower, "name") == "nls" else "qp"
