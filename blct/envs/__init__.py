"""Gymnasium adapters over :class:`~blct.sim.simulator.DQCTSim`: a single env and a native vector
env.

Both take the *desired* team command ``y`` in normalised units, ``Box(-1, 1, (5,))``, scaled
by ``sim.action_scale`` = ``(v_x,max, v_y,max, ω_p,max, ω_max, ω_max)``. With
``lower_level=True`` (the default) the environment projects it through the DQCT lower level
(:class:`~blct.lower.qp.DQCTLowerLevel` solved by ``QPLayer("native", "detached")``)
before stepping: the QP is part of the environment, so a plain gym agent gets the safe
environment. Should the solver flag an instance ``FAILED`` (untrusted point) the team
stops (``z = 0``, feasible whenever the clearance is at least ``d_safe``). With
``lower_level=False`` the command is only saturated to the robots' velocity limits by the
simulator (the plain-RL baseline).

* :class:`DQCTEnv` — one environment, numpy in and out. ``reset(seed=s)`` seeds the env's
  ``np_random``, from which the instance draw (and any tracking noise) is seeded: the same
  seed gives the same episode. ``reset(options={"instance": k})`` runs pool instance ``k``.
  Time-limit truncation is done by the simulator (and, registered with
  ``max_episode_steps``, also by gymnasium's ``TimeLimit`` at the same step).
* :class:`DQCTVectorEnv` — ``num_envs`` environments in one batched simulator (no Python
  loop over environments), ``AutoresetMode.SAME_STEP`` with ``infos["final_obs"]``.

Both are registered as ``"blct/DQCT-v0"`` when :mod:`blct` is imported::

    import gymnasium as gym, blct
    env = gym.make("blct/DQCT-v0", scenario="right", render_mode="rgb_array")
    vec = gym.make_vec("blct/DQCT-v0", num_envs=256, vectorization_mode="vector_entry_point")

A different time limit needs ``max_episode_steps`` too (``gym.make(...,
max_episode_steps=600, params={"time_limit": 60.0})``), or gymnasium's ``TimeLimit`` cuts
episodes at the registered 300 steps; the vector env checks that the two agree.

Observation bounds are finite (tight where the quantity is bounded: unit vectors, ranges,
commands) so gymnasium's checker has nothing to warn about; see :func:`observation_bounds`.

The parts: :mod:`.single` (the single env), :mod:`.vector` (the native vector env),
:mod:`.projector` (the lower level run outside the simulator), :mod:`.bounds` (observation
bounds), :mod:`.pools` (the cached instance pools, parameters) and :mod:`.helpers`.
"""

from blct.envs.bounds import observation_bounds
from blct.envs.pools import SPLITS, env_params, make_pool
from blct.envs.projector import LowerLevelProjector
from blct.envs.single import DQCTEnv
from blct.envs.vector import DQCTVectorEnv

__all__ = [
    "SPLITS",
    "DQCTEnv",
    "DQCTVectorEnv",
    "LowerLevelProjector",
    "make_pool",
    "observation_bounds",
    "env_params",
]
