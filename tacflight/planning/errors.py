"""Typed failures of the path planner (DESIGN.md, principle 6).

The guidance layer maps each to a fallback: :class:`StartOccupied` to hold (or back off),
:class:`GoalUnreachable` to a new goal from Algorithm 1, :class:`PlanTimeout` to keep the last
path and resume the search on the next call (the incremental search keeps its state).
"""

from __future__ import annotations


class PlanningError(Exception):
    """Base class of the planner's failures."""


class StartOccupied(PlanningError):
    """The vehicle's voxel is in O, or outside the map volume V: there is no start vertex."""


class GoalUnreachable(PlanningError):
    """The goal is outside V, in O or within the hard clearance of O, or no path of traversable
    voxels joins it to the vehicle."""


class PlanTimeout(PlanningError):
    """The search ran out of its expansion budget or past its deadline before it finished.

    ``expansions``: vertices expanded in the call that gave up.
    """

    def __init__(self, message: str, expansions: int = 0) -> None:
        super().__init__(message)
        self.expansions = expansions
