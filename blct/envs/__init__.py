"""gymnasium environments over the batched simulator: the single env (:mod:`.single`), the
native vector env (:mod:`.vector`), the projector that runs the lower level outside the
simulator (:mod:`.projector`), observation bounds (:mod:`.bounds`) and the cached instance
pools (:mod:`.pools`). :mod:`.gym_env` keeps the names of the former single module.
"""

from blct import ENV_ID
from blct.envs.bounds import observation_bounds
from blct.envs.pools import SPLITS, env_params, make_pool
from blct.envs.projector import LowerLevelProjector
from blct.envs.single import DQCTEnv
from blct.envs.vector import DQCTVectorEnv

__all__ = [
    "ENV_ID",
    "SPLITS",
    "DQCTEnv",
    "DQCTVectorEnv",
    "LowerLevelProjector",
    "make_pool",
    "observation_bounds",
    "env_params",
]

# private helpers of the former single module, importable from here as before (old code and
# tests import them; not part of the API)
from blct.envs.helpers import _check_actions, _fps, _RecordingSim, _seed_int  # noqa: E402, F401
from blct.envs.pools import _cached_pool  # noqa: E402, F401
