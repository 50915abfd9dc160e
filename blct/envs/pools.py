"""The map pools the gym environments draw from (built once per arguments, then cached),
and their :class:`~blct.config.SimParams` from gym keyword arguments."""

from __future__ import annotations

from functools import lru_cache
from typing import Any

from blct import scenarios
from blct.config import SimParams
from blct.scenarios import LayoutBatch

__all__ = ["SPLITS", "make_pool", "env_params"]

SPLITS = ("train", "test")


@lru_cache(maxsize=16)
def _cached_pool(scenario: str, split: str, pool_size: int, pool_seed: int) -> LayoutBatch:
    if split == "test":
        return scenarios.stack(scenarios.test_set(scenario))
    return scenarios.stack(scenarios.training_pool(scenario, pool_size, pool_seed))


def make_pool(
    scenario: str = "left", split: str = "train", pool_size: int = 64, pool_seed: int = 0
) -> LayoutBatch:
    """The map instances an env draws from (built once per arguments, then cached).

    ``split="train"``: ``pool_size`` training instances of stream ``pool_seed``;
    ``split="test"``: the scenario's fixed 100-instance test set (``pool_size`` and
    ``pool_seed`` are ignored). Unknown scenario names raise a ValueError listing the
    valid ones.
    """
    if scenario not in scenarios.SCENARIOS:
        raise ValueError(
            f"unknown scenario {scenario!r}; valid scenarios: {', '.join(scenarios.SCENARIOS)}"
        )
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; valid splits: {', '.join(SPLITS)}")
    if split == "test":
        pool_size, pool_seed = 0, 0
    elif not isinstance(pool_size, int) or pool_size < 1:
        raise ValueError(f"pool_size must be a positive int, got {pool_size!r}")
    elif not isinstance(pool_seed, int) or pool_seed < 0:
        raise ValueError(f"pool_seed must be a non-negative int, got {pool_seed!r}")
    return _cached_pool(scenario, split, pool_size, pool_seed)


def env_params(
    params: dict[str, Any] | SimParams | None, max_episode_steps: int | None = None
) -> SimParams:
    """The SimParams of an env's ``params=`` (a mapping of the ``sim`` fields, or
    SimParams); ``max_episode_steps`` (gymnasium's, if given) sets the time limit. (A run
    configuration's are :func:`blct.config.sim_params`'s.)

    Raises a ValueError when ``params`` sets a ``time_limit`` that disagrees with
    ``max_episode_steps``.
    """
    sp = params if isinstance(params, SimParams) else SimParams.from_dict(params)
    if max_episode_steps is None:
        return sp
    if not isinstance(max_episode_steps, int) or max_episode_steps < 1:
        raise ValueError(f"max_episode_steps must be a positive int, got {max_episode_steps!r}")
    explicit = isinstance(params, SimParams) or "time_limit" in (params or {})
    if explicit and sp.max_steps != max_episode_steps:
        raise ValueError(
            f"time_limit {sp.time_limit} s is {sp.max_steps} steps of dt={sp.dt}, but "
            f"max_episode_steps={max_episode_steps}; pass max_episode_steps={sp.max_steps} "
            "(gym.make / gym.make_vec) or drop time_limit"
        )
    return SimParams.from_dict({**sp.to_dict(), "time_limit": max_episode_steps * sp.dt})
