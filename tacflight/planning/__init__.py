"""Path planning (paper II-C): LPA* over the 26-connected voxel graph with the tactical cost.

* :mod:`~tacflight.planning.cost`: the weighing function κ (5), the heuristic (4), clearance.
* :mod:`~tacflight.planning.graph`: the voxel graph and its incremental weight updates.
* :mod:`~tacflight.planning.lpa_star`: LPA* rooted at the goal, repaired as the map grows.
* :mod:`~tacflight.planning.astar`: from-scratch A* on the same graph (baseline, tests).
* :mod:`~tacflight.planning.waypoints`: voxel path to waypoints {r̂_k}.
"""

from tacflight.planning.astar import astar_plan
from tacflight.planning.cost import heuristic, node_weights, traversable, weighing
from tacflight.planning.errors import GoalUnreachable, PlanningError, PlanTimeout, StartOccupied
from tacflight.planning.graph import VoxelGraph
from tacflight.planning.lpa_star import LpaStarPlanner, Plan

__all__ = [
    "GoalUnreachable",
    "LpaStarPlanner",
    "Plan",
    "PlanTimeout",
    "PlanningError",
    "StartOccupied",
    "VoxelGraph",
    "astar_plan",
    "heuristic",
    "node_weights",
    "traversable",
    "weighing",
]
