"""Dual-quadruped collaborative transport (DQCT): scenarios, batched simulator, adapters.

Importing :mod:`blct` registers the gymnasium environment ``"blct/DQCT-v0"`` (single env
:class:`blct.envs.DQCTEnv`, native vector env :class:`blct.envs.DQCTVectorEnv` for
``gym.make_vec(..., vectorization_mode="vector_entry_point")``). Registration is
idempotent, so re-importing or reloading the package does not warn.
"""

try:
    import gymnasium as _gym
except ModuleNotFoundError as _exc:  # the library alone was installed (pip install bilevel)
    raise ImportError(
        f"blct needs the application's packages ({_exc.name} is missing): "
        "pip install 'bilevel[blct]', or bash scripts/setup.sh for everything"
    ) from _exc

from blct.config import SimParams as _SimParams

ENV_ID = "blct/DQCT-v0"

if ENV_ID not in _gym.registry:
    _gym.register(
        id=ENV_ID,
        entry_point="blct.envs:DQCTEnv",
        vector_entry_point="blct.envs:DQCTVectorEnv",
        max_episode_steps=_SimParams().max_steps,
    )

__all__ = ["ENV_ID"]
