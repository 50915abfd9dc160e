"""Planning baselines of docs/design.md §5: A* and RRT*, and the one tracking controller they share.

>>> from blct.baselines import AStarPlanner, evaluate_planner
>>> result, plans = evaluate_planner(AStarPlanner(), "left")  # doctest: +SKIP
"""

from blct.baselines.astar import AStarConfig, AStarPlanner
from blct.baselines.footprint import CollisionChecker
from blct.baselines.lattice import Lattice
from blct.baselines.paths import PlanResult
from blct.baselines.rrtstar import RRTStarConfig, RRTStarPlanner, ompl_available
from blct.baselines.tracking import PathTracker, PlannedController, evaluate_planner, pose_from_obs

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
