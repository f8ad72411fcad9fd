"""The regular voxel grid over the volume V (paper II-A): indexing and voxel centres.

A grid has an origin (the minimum corner of V, ENU metres), a voxel edge and a shape
(nx, ny, nz). Voxel (i, j, k) spans ``origin + [i, j, k] * voxel`` to
``origin + [i + 1, j + 1, k + 1] * voxel``; its centre ``r̂_p`` is the midpoint. Flat indices
are C order over the shape (``np.ravel_multi_index``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class VoxelGrid:
    """A regular grid of cubic voxels.

    ``origin_m``: (3,) minimum corner, ENU [m]. ``voxel_size_m``: edge [m].
    ``shape``: number of voxels along x, y, z.
    """

    origin_m: tuple[float, float, float]
    voxel_size_m: float
    shape: tuple[int, int, int]

    @staticmethod
    def covering(
        bounds_min_m: tuple[float, float, float] | np.ndarray,
        bounds_max_m: tuple[float, float, float] | np.ndarray,
        voxel_size_m: float,
    ) -> VoxelGrid:
        """The grid from ``bounds_min_m`` covering up to ``bounds_max_m`` (rounded up to whole
        voxels; a span within 1e-6 voxel of a whole number is not rounded up)."""
        lo = np.asarray(bounds_min_m, dtype=float)
        hi = np.asarray(bounds_max_m, dtype=float)
        span = (hi - lo) / voxel_size_m
        shape = tuple(max(1, math.ceil(s - 1e-6)) for s in span)
        return VoxelGrid(
            (float(lo[0]), float(lo[1]), float(lo[2])),
            float(voxel_size_m),
            (int(shape[0]), int(shape[1]), int(shape[2])),
        )

    @property
    def n_voxels(self) -> int:
        """Total number of voxels."""
        return self.shape[0] * self.shape[1] * self.shape[2]

    @property
    def origin(self) -> np.ndarray:
        """Minimum corner (3,) [m] as an array."""
        return np.asarray(self.origin_m, dtype=float)

    @property
    def max_corner(self) -> np.ndarray:
        """Maximum corner (3,) [m] of the last voxel."""
        return self.origin + np.asarray(self.shape, dtype=float) * self.voxel_size_m

    def index_of(self, points_m: np.ndarray) -> np.ndarray:
        """Integer voxel indices (N, 3) of points (N, 3) [m]; may lie outside the grid."""
        p = np.asarray(points_m, dtype=float)
        return np.floor((p - self.origin) / self.voxel_size_m).astype(np.int64)

    def in_bounds(self, ijk: np.ndarray) -> np.ndarray:
        """Boolean (N,): whether each index (N, 3) lies in the grid."""
        ijk = np.asarray(ijk)
        shape = np.asarray(self.shape)
        return np.all((ijk >= 0) & (ijk < shape), axis=-1)

    def contains(self, points_m: np.ndarray) -> np.ndarray:
        """Boolean (N,): whether each point (N, 3) [m] lies inside the grid's volume."""
        p = np.asarray(points_m, dtype=float)
        return np.all((p >= self.origin) & (p < self.max_corner), axis=-1)

    def center_of(self, ijk: np.ndarray) -> np.ndarray:
        """Centres (N, 3) [m] of voxels (N, 3)."""
        return self.origin + (np.asarray(ijk, dtype=float) + 0.5) * self.voxel_size_m

    def flat(self, ijk: np.ndarray) -> np.ndarray:
        """Flat C-order indices (N,) of in-bounds voxel indices (N, 3)."""
        ijk = np.asarray(ijk, dtype=np.int64)
        _, ny, nz = self.shape
        return (ijk[..., 0] * ny + ijk[..., 1]) * nz + ijk[..., 2]

    def unflat(self, flat: np.ndarray) -> np.ndarray:
        """Voxel indices (N, 3) of flat C-order indices (N,)."""
        return np.stack(np.unravel_index(np.asarray(flat, dtype=np.int64), self.shape), axis=-1)

    def centers(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Voxel centre coordinates along each axis: (nx,), (ny,), (nz,) [m]."""
        o = self.origin
        return tuple(  # type: ignore[return-value]
            o[a] + (np.arange(self.shape[a]) + 0.5) * self.voxel_size_m for a in range(3)
        )
