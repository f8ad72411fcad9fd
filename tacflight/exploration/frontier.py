"""The nearest-frontier explorer (Yamauchi 1997), the baseline the goal selection must beat.

Yamauchi, "A frontier-based approach for autonomous exploration" (CIRA 1997): a *frontier*
is the boundary between explored free space and unexplored space; the robot flies to the
closest frontier region, looks, and repeats until no accessible frontier is left.

Here, on the same :class:`~tacflight.mapping.VoxelMap` and planner graph as Algorithm 1:

* a *frontier voxel* is an explored free voxel, reachable by the planner (in the connected
  component of the vehicle's voxel among the traversable voxels, 26-connected, the
  accessibility of :func:`~tacflight.exploration.goal_selection.reachable_mask`), with an
  unexplored horizontal neighbour (±x, ±y: a forward-facing camera sees sideways, not up or
  down);
* frontier voxels are grouped into *regions* (26-connected components); regions smaller than
  ``min_region_voxels`` are noise and ignored;
* the goal is the frontier voxel (of a large enough region) nearest to the vehicle
  (Euclidean; ties go to the lower flat index), and its centre the goal point;
* the goal is *detected* (a new one is due) once the goal voxel is no longer a frontier;
* an attempt that ends with fewer than ``min_progress_voxels`` newly explored voxels within
  ``give_up_radius_m`` of its goal *gives up* the frontier voxels within that radius for the
  rest of the mission (an unexplored neighbour that the camera cannot see from there would
  otherwise hold the explorer forever);
* the map is covered when no frontier voxel is left.

Pure: numpy and scipy only, no clock. :class:`FrontierSelector` has the interface of
:class:`~tacflight.exploration.GoalSelector` (``select``, ``goal_detected``), so the guidance
can use either.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage

from tacflight.exploration.goal_selection import reachable_mask
from tacflight.mapping.grid import VoxelGrid
from tacflight.params import _check_int, check_positive

if TYPE_CHECKING:
    from tacflight.mapping import VoxelMap

_UNEXPLORED = 0
_FREE = 1


@dataclass(frozen=True)
class FrontierParams:
    """Parameters of the nearest-frontier baseline."""

    min_region_voxels: int = 4
    """Frontier regions with fewer voxels are ignored. Integer >= 1. Default 4."""
    give_up_radius_m: float = 0.6
    """Radius [m] around a goal whose frontier voxels are given up after an attempt without
    progress, and in which progress is counted. > 0. Default 0.6."""
    min_progress_voxels: int = 1
    """An attempt that explores fewer voxels within the radius gives up. Integer >= 1.
    Default 1."""

    def __post_init__(self) -> None:
        _check_int("frontier.min_region_voxels", self.min_region_voxels, 1)
        check_positive("frontier.give_up_radius_m", self.give_up_radius_m)
        _check_int("frontier.min_progress_voxels", self.min_progress_voxels, 1)


@dataclass(frozen=True)
class FrontierGoal:
    """One goal: ``goal_enu_m`` (3,) [m] ENU, ``goal_voxel`` (3,) its voxel, ``region_voxels``
    the size of its frontier region, ``distance_m`` from the vehicle [m]."""

    goal_enu_m: np.ndarray
    goal_voxel: np.ndarray
    region_voxels: int
    distance_m: float


def frontier_mask(state: np.ndarray, reachable: np.ndarray) -> np.ndarray:
    """Frontier voxels (nx, ny, nz) bool: reachable free voxels of ``state`` (the map's
    UNEXPLORED / FREE / OCCUPIED grid) with an unexplored ±x or ±y neighbour."""
    unexplored = np.asarray(state) == _UNEXPLORED
    side = np.zeros_like(unexplored)
    side[1:] |= unexplored[:-1]
    side[:-1] |= unexplored[1:]
    side[:, 1:] |= unexplored[:, :-1]
    side[:, :-1] |= unexplored[:, 1:]
    return (np.asarray(state) == _FREE) & np.asarray(reachable, dtype=bool) & side


class FrontierSelector:
    """Nearest-frontier goals over a growing map (module docstring).

    ``grid``: the map's grid. ``params``: :class:`FrontierParams` (defaults if ``None``).
    """

    def __init__(self, grid: VoxelGrid, params: FrontierParams | None = None) -> None:
        self.grid = grid
        self.params = params if params is not None else FrontierParams()
        self.ignored = np.zeros(grid.shape, dtype=bool)
        """Frontier voxels given up (module docstring)."""
        self.current: FrontierGoal | None = None
        self.goals_selected = 0
        self.give_ups = 0
        self._attempt: tuple[np.ndarray, np.ndarray, int] | None = None

    def _box(self, voxel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = int(np.ceil(self.params.give_up_radius_m / self.grid.voxel_size_m))
        lo = np.maximum(voxel - r, 0)
        hi = np.minimum(voxel + r + 1, np.asarray(self.grid.shape))
        return lo, hi

    def goal_detected(self, voxel_map: VoxelMap) -> bool:
        """Whether the current goal voxel is no longer a frontier (or there is no goal)."""
        if self.current is None:
            return True
        i, j, k = (int(v) for v in self.current.goal_voxel)
        state = np.asarray(voxel_map.state)
        nx, ny, _ = state.shape
        for a, b in ((i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1)):
            if 0 <= a < nx and 0 <= b < ny and state[a, b, k] == _UNEXPLORED:
                return False
        return True

    def select(self, voxel_map: VoxelMap, position_m: np.ndarray, direction: np.ndarray,
               traversable: np.ndarray) -> FrontierGoal | None:
        """End the current attempt and return the nearest frontier goal; ``None`` when no
        frontier is left. ``direction`` is ignored (the baseline ranks by distance alone);
        ``traversable`` as for :meth:`GoalSelector.select`."""
        del direction
        self._end_attempt(voxel_map)
        pos = np.asarray(position_m, dtype=float).reshape(3)
        start = self.grid.index_of(pos.reshape(1, 3))[0]
        start = np.clip(start, 0, np.asarray(self.grid.shape) - 1)
        reachable = reachable_mask(traversable, start)
        front = frontier_mask(voxel_map.state, reachable) & ~self.ignored
        if not front.any():
            self.current = None
            return None
        labels, n = ndimage.label(front, structure=np.ones((3, 3, 3), dtype=bool))
        sizes = np.bincount(labels.ravel(), minlength=n + 1)
        big = sizes >= self.params.min_region_voxels
        big[0] = False
        keep = big[labels]
        if not keep.any():
            self.current = None
            return None
        ijk = np.argwhere(keep)  # C order: ties go to the lower flat index
        centres = self.grid.center_of(ijk)
        dist = np.linalg.norm(centres - pos, axis=1)
        best = int(np.argmin(dist))
        voxel = ijk[best]
        goal = FrontierGoal(centres[best].copy(), voxel.copy(),
                            int(sizes[labels[tuple(voxel)]]), float(dist[best]))
        lo, hi = self._box(voxel)
        _, explored, _ = voxel_map.box_counts(lo, hi)
        self._attempt = (lo, hi, int(explored))
        self.current = goal
        self.goals_selected += 1
        return goal

    def _end_attempt(self, voxel_map: VoxelMap) -> None:
        attempt = self._attempt
        self._attempt = None
        if attempt is None:
            return
        lo, hi, before = attempt
        _, explored, _ = voxel_map.box_counts(lo, hi)
        if int(explored) - before < self.params.min_progress_voxels:
            sl = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))
            self.ignored[sl] = True
            self.give_ups += 1
