"""Exploration (paper II-B): Algorithm 2 (octree partition) and Algorithm 1 (goal points).

* :mod:`~tacflight.exploration.octree`: Algorithm 2, the partition of P_0.
* :mod:`~tacflight.exploration.goal_selection`: Algorithm 1 and eq. (1), accessibility,
  coverage and the retirement of partitions that stop progressing.
"""

from tacflight.exploration.goal_selection import (
    GoalChoice,
    GoalSelector,
    ViewCone,
    choose_partition,
    find_viewpoint,
    goal_in_partition,
    is_covered,
    max_unexplored_index,
    proximal_index,
    reachable_mask,
    sufficiently_unexplored,
)
from tacflight.exploration.octree import Partition, children, partition, split_mask

__all__ = [
    "GoalChoice",
    "GoalSelector",
    "Partition",
    "ViewCone",
    "children",
    "choose_partition",
    "find_viewpoint",
    "goal_in_partition",
    "is_covered",
    "max_unexplored_index",
    "partition",
    "proximal_index",
    "reachable_mask",
    "split_mask",
    "sufficiently_unexplored",
]
