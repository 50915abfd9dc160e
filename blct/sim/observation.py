"""The observation vector's layout: one definition for every reader and writer.

The simulator's torch path (:meth:`blct.sim.simulator.DQCTSim.observe`), its compiled kernel
(:func:`blct.sim.world_kernels._observe_context_range`), the gym bounds
(:func:`blct.envs.bounds.observation_bounds`), the planners' pose recovery
(:func:`blct.baselines.tracking.pose_from_obs`) and the onboard controller all index the
observation through these names. The offsets are plain module-level ints, so numba folds
them into the compiled kernels as constants (no cost per access). numba's on-disk cache
keys a kernel on its own file only; every kernel module that reads these offsets watches
this file and drops its cache when it changes (:mod:`blct.model.kernel_cache`).

Layout of a row (everything rotation-invariant, in the payload frame):

=============  ==========================================================  ============
entries        quantity                                                    bounds
=============  ==========================================================  ============
``GOAL``       goal − payload position, payload frame, / 5 (saturated)     ±GOAL_OBS_MAX
``DIST``       geodesic distance to the goal / 5                           [0, 100]
``HEADING``    ``(cos θ_p, sin θ_p)``                                      unit
``DESCENT``    unit direction of steepest geodesic descent, payload frame  unit
``REL_COS``    ``cos(ψ_k − θ_p)``, k = 1, 2                                unit
``REL_SIN``    ``sin(ψ_k − θ_p)``, k = 1, 2                                unit
``LAST_CMD``   last executed command / ``action_scale``                    ±4
``RAYS``       range readings / ``ray_range`` (payload's, then robots')    [0, 1]
=============  ==========================================================  ============
"""

from __future__ import annotations

__all__ = [
    "DESCENT", "DESCENT_AT", "DIST", "DIST_AT", "GEODESIC_EPS", "GEODESIC_FLAT", "GOAL",
    "GOAL_AT", "GOAL_OBS_MAX", "GOAL_SCALE", "HEADING", "HEADING_AT", "LAST_CMD",
    "LAST_CMD_AT", "N_FIXED", "RAYS", "RAYS_AT", "REL_COS", "REL_COS_AT", "REL_SIN",
    "REL_SIN_AT", "obs_dim",
]

# Offsets (first entry) of each part; numba reads these as compile-time constants.
GOAL_AT = 0  # 2 entries
DIST_AT = 2  # 1 entry
HEADING_AT = 3  # 2 entries
DESCENT_AT = 5  # 2 entries
REL_COS_AT = 7  # 2 entries (robot 1, robot 2)
REL_SIN_AT = 9  # 2 entries
LAST_CMD_AT = 11  # 5 entries
RAYS_AT = 16  # one per ray, to the end
N_FIXED = RAYS_AT  # entries before the rays

# The same parts as slices, for array code.
GOAL = slice(GOAL_AT, GOAL_AT + 2)
DIST = DIST_AT
HEADING = slice(HEADING_AT, HEADING_AT + 2)
DESCENT = slice(DESCENT_AT, DESCENT_AT + 2)
REL_COS = slice(REL_COS_AT, REL_COS_AT + 2)
REL_SIN = slice(REL_SIN_AT, REL_SIN_AT + 2)
LAST_CMD = slice(LAST_CMD_AT, LAST_CMD_AT + 5)
RAYS = slice(RAYS_AT, None)

GOAL_SCALE = 5.0  # m per unit of the goal vector and the geodesic distance
GOAL_OBS_MAX = 100.0  # max-norm of the observed goal vector (in 5 m): it saturates at 500 m
GEODESIC_EPS = 0.1  # m, central-difference step of the observed geodesic direction
# Central differences of the geodesic field at most this large are rounding noise of a flat
# field (saturated at 100 m, inside walls: ~1e-13 in float64 lookups), not a direction.
GEODESIC_FLAT = 1e-9


def obs_dim(n_rays: int) -> int:
    """Length of an observation row with ``n_rays`` range readings."""
    return N_FIXED + n_rays
