"""Cover: the part of the obstacle set O that can shelter the vehicle, and its distance field.

The shelter terms of the method (κ of eqs. (3)/(5) in the path cost, r_O of eq. (22) and the
distance bands of (24)-(26) in the MPC) measure the distance to O. Taken literally, O includes
the floor, which a forward camera maps all around the vehicle: at a flight height of 1.2 m the
floor is 1.2-1.4 m away everywhere, inside the usual shelter band [μ6, μ7], so κ is near its
minimum over the whole floor plan and nothing pulls a path toward a wall. :class:`CoverField`
keeps the exact distance field of O restricted to a slab of layers (the guidance's flight
band): walls, furniture and pillars at the heights the vehicle flies count as cover, the floor
and the ceiling do not. It is kept up to date incrementally from the map
(:class:`tacflight.mapping.distance.DistanceField` on the slab), and :meth:`CoverField.view`
gives a frozen copy for a planner working on a map snapshot.
"""

from __future__ import annotations

import math

import numpy as np

from tacflight.mapping.distance import DistanceField
from tacflight.mapping.grid import VoxelGrid
from tacflight.mapping.voxel_map import OCCUPIED, VoxelMap


class CoverView:
    """A frozen cover field: the nearest cover voxel of points (r_O of (22)).

    Made by :meth:`CoverField.view`; the arrays are never written after that."""

    def __init__(self, grid: VoxelGrid, k0: int, nearest_flat: np.ndarray) -> None:
        self.grid = grid
        self.k0 = k0
        self._nearest = nearest_flat
        self._slab_shape = nearest_flat.shape

    def nearest_obstacle_point(self, points_m: np.ndarray) -> np.ndarray:
        """Centre (N, 3) [m] of the cover voxel nearest to each point's voxel (a point above
        or below the slab uses the slab's nearest layer; outside V, the nearest voxel of V).
        NaN rows when there is no cover."""
        ijk = self.grid.index_of(np.asarray(points_m, dtype=float).reshape(-1, 3))
        hi = np.asarray(self._slab_shape) - 1
        ijk[:, 2] -= self.k0
        ijk = np.clip(ijk, 0, hi)
        flat = self._nearest[ijk[:, 0], ijk[:, 1], ijk[:, 2]]
        local = np.stack(np.unravel_index(np.maximum(flat, 0), self._slab_shape), axis=-1)
        local[:, 2] += self.k0
        out = self.grid.center_of(local)
        out[flat < 0] = np.nan
        return out


class CoverField:
    """The exact distance field of cover = O within the layers ``k0 .. k1 - 1`` of ``grid``.

    :meth:`sync` brings it up to a map (incrementally: only the slab voxels that entered or
    left O since the last sync are handed to the distance field). ``k0 < k1`` must lie in
    ``0 .. grid.shape[2]``; ``ValueError`` otherwise. ``cap_m``: keep distances up to this
    [m] only, +inf (no nearest cover) beyond (:class:`DistanceField`; default +inf: all).
    """

    def __init__(self, grid: VoxelGrid, k0: int, k1: int, cap_m: float = math.inf) -> None:
        nz = grid.shape[2]
        if not 0 <= k0 < k1 <= nz:
            raise ValueError(f"cover layers {k0}..{k1} must satisfy 0 <= k0 < k1 <= {nz}")
        self.grid = grid
        self.k0, self.k1 = int(k0), int(k1)
        self._field = DistanceField((grid.shape[0], grid.shape[1], self.k1 - self.k0),
                                    grid.voxel_size_m, cap_m=cap_m)
        self._occupied = np.zeros(self._field.shape, dtype=bool)
        self._full: tuple[int, np.ndarray] | None = None
        self.version = 0
        """Incremented by every sync that changed the cover."""

    def sync(self, voxel_map: VoxelMap) -> bool:
        """Bring the field up to ``voxel_map`` (same grid; any map, not only the last one: the
        slab is compared voxel by voxel, 0.1-0.3 ms); returns whether the cover changed."""
        if voxel_map.grid.shape != self.grid.shape:
            raise ValueError(
                f"map grid {voxel_map.grid.shape} is not the cover's {self.grid.shape}")
        now = voxel_map.state[:, :, self.k0:self.k1] == OCCUPIED
        changed = np.flatnonzero(now != self._occupied)
        if changed.size == 0:
            return False
        self._field.update(now, changed)
        self._occupied = now
        self.version += 1
        return True

    def distance_grid(self) -> np.ndarray:
        """Distance [m] (nx, ny, nz) from each voxel centre of the slab to the nearest cover
        voxel centre; +inf outside the slab, everywhere when there is no cover, and beyond the
        cap. Read-only."""
        if self._full is None or self._full[0] != self.version:
            full = np.full(self.grid.shape, np.inf)
            full[:, :, self.k0:self.k1] = self._field.distance
            full.setflags(write=False)
            self._full = (self.version, full)
        return self._full[1]

    def view(self) -> CoverView:
        """A frozen copy of the field as it is now (the distance field replaces its arrays
        on update, never writes them, so this shares them)."""
        return CoverView(self.grid, self.k0, self._field.nearest_flat)
