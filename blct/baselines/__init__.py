"""Planning baselines of DESIGN §5: A* and RRT*, and the one tracking controller they share.

>>> from blct.baselines import AStarPlanner, evaluate_planner
>>> result, plans = evaluate_planner(AStarPlanner(), "left")  # doctest: +SKIP
"""

from .astar import AStarConfig, AStarPlanner, Lattice
from .footprint import CollisionChecker
from .paths import PlanResult
from .rrtstar import RRTStarConfig, RRTStarPlanner, ompl_available
from .tracking import PathTracker, PlannedController, evaluate_planner, pose_from_obs

__all__ = [
    "AStarConfig",
    "AStarPlanner",
    "Lattice",
    "CollisionChecker",
    "PlanResult",
    "RRTStarConfig",
    "RRTStarPlanner",
    "ompl_available",
    "PathTracker",
    "PlannedController",
    "evaluate_planner",
    "pose_from_obs",
]
