"""What the MPC asks of the map: obstacle points near a segment, the nearest obstacle point
r_O of (22) and the distance d2(·, O) of (24).

:class:`tacflight.mapping.VoxelMap` answers these three questions (its obstacle points are the
centres of the voxels in O). :class:`PointObstacles` answers them for a plain array of points,
for tests and for callers without a map.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from scipy.spatial import cKDTree


class ObstacleQuery(Protocol):
    """The map queries the trajectory planner uses (all ENU [m])."""

    def obstacle_points_in_box(self, lo_m: np.ndarray, hi_m: np.ndarray) -> np.ndarray:
        """Obstacle points (K, 3) lying in the axis-aligned box lo (3,) .. hi (3,)."""
        ...

    def nearest_obstacle_point(self, points_m: np.ndarray) -> np.ndarray:
        """The nearest obstacle point (N, 3) to each point (N, 3); NaN rows if there is none."""
        ...

    def obstacle_distance(self, points_m: np.ndarray) -> np.ndarray:
        """Distance (N,) [m] from each point (N, 3) to the nearest obstacle point; inf if none."""
        ...


class PointObstacles:
    """:class:`ObstacleQuery` over a fixed array of obstacle points (K, 3) ENU [m] (KD-tree).

    Immutable: ``version`` is always 0 (the MPC caches corridors while a map's ``version``
    stays the same, as :class:`tacflight.mapping.VoxelMap` increments it on every change).
    """

    version = 0

    def __init__(self, points_m: np.ndarray) -> None:
        pts = np.asarray(points_m, dtype=float).reshape(-1, 3)
        if not np.all(np.isfinite(pts)):
            raise ValueError("obstacle points must be finite")
        self._points = pts
        self._tree = cKDTree(pts) if len(pts) else None

    @property
    def points_m(self) -> np.ndarray:
        """The obstacle points (K, 3) [m]."""
        return self._points

    def obstacle_points_in_box(self, lo_m: np.ndarray, hi_m: np.ndarray) -> np.ndarray:
        """Obstacle points (K, 3) with lo <= p <= hi on every axis."""
        lo = np.asarray(lo_m, dtype=float)
        hi = np.asarray(hi_m, dtype=float)
        inside = np.all((self._points >= lo) & (self._points <= hi), axis=1)
        return self._points[inside]

    def nearest_obstacle_point(self, points_m: np.ndarray) -> np.ndarray:
        """Nearest obstacle point (N, 3) to each point (N, 3); NaN if there are none."""
        q = np.atleast_2d(np.asarray(points_m, dtype=float))
        if self._tree is None:
            return np.full(q.shape, np.nan)
        _, idx = self._tree.query(q)
        return self._points[idx]

    def obstacle_distance(self, points_m: np.ndarray) -> np.ndarray:
        """Distance (N,) [m] to the nearest obstacle point; inf if there are none."""
        q = np.atleast_2d(np.asarray(points_m, dtype=float))
        if self._tree is None:
            return np.full(len(q), np.inf)
        dist, _ = self._tree.query(q)
        return np.asarray(dist, dtype=float)
