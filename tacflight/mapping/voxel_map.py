"""The voxel map over V: depth-frame integration, box counts, distance field (paper II-A).

Each voxel of V is unexplored, explored-free or explored-occupied; the obstacles' set
O = V_occupied ∩ V_explored is the set of explored-occupied voxels.

How a frame is integrated
-------------------------
:meth:`VoxelMap.integrate` has the semantics of ray casting every pixel, as OctoMap's
``insertPointCloud`` does, computed in the way that scales:

* The voxel a ray ends in (the measured range plus ``MapParams.hit_offset_m``) becomes a *hit*.
* A voxel a ray passes before its end, or before ``max_range_m`` when the pixel has no return
  (NaN or +inf, or a finite depth beyond the range), becomes a *miss*. Instead of walking every
  ray through the grid, each voxel in the camera's frustum is projected into the image: it is a
  miss when its centre lies in the field of view at a range shorter than its pixel's free range
  (the measured range, or ``max_range_m`` for no return). Voxels whose centre projects just
  outside the image are kept when the nearest border ray passes through them. This visits every
  voxel of the frustum once instead of every ray's voxels once per ray, so its cost does not grow
  with the image resolution.
* A pixel of depth 0, or closer than ``min_range_m``, carries no measurement (depth cameras
  report 0 where they have no data) and clears nothing.
* With a depth noise model (``MapParams.depth_noise_std_m``; off by default), a return clears
  free space only up to its range less ``depth_noise_margin_sigmas`` standard deviations of
  its noise, and is a hit only while that deviation is at most ``max_hit_noise_voxels``
  voxels. A stereo camera's noise grows with the square of the depth: without the margin,
  the returns that noise carries past a surface clear the surface's voxel; without the
  bound, far returns scatter phantom obstacles over open space and doorways (the office,
  tactical, with a D435's noise: 18 % of the occupied voxels 85 s into the flight lay more
  than a voxel from any solid, against 0.7 % with the model).
* *Far returns* (``MapParams.far_hit_noise_voxels``; off by default), those past the hit
  bound but within that one, are no hits one by one: noise spreads a surface's returns along
  the rays over a few voxels, densest at the surface. Each voxel counts the far returns that
  fall in it, and a miss resets its count. An unexplored voxel is a hit once its count n
  reaches ``far_hit_returns``, is at least half the mean count of the voxels one voxel of
  range in front of its returns along their rays, exceeds the mean count m of the voxels as
  far behind them by two standard deviations of the difference (n - m > 2 √(n + m)), and
  none of those voxels is occupied (a surface there explains the returns beside it): the
  surface's voxel, not the ones beside it, which a looser hit bound marks (see
  ``max_hit_noise_voxels``). A surface on a voxel face splits its returns evenly between the
  two voxels; the rules give it to the voxel behind, as ``hit_offset_m`` does an exact
  return. Far returns only ever mark unexplored voxels: what the map has seen is updated by
  hits and misses alone.
* In one frame each voxel is updated at most once, and a hit wins over a miss (OctoMap's rule,
  so that grazing rays do not punch holes into surfaces).

How a later observation overrides an earlier one
-------------------------------------------------
Each voxel keeps a clamped occupancy log-odds (``MapParams``): a hit adds ``log_odds_hit``, a
miss adds ``log_odds_miss``, the sum is clamped to ``[log_odds_min, log_odds_max]``. A voxel is
explored once it has been hit or missed at least once, and it is occupied while its log-odds is
> 0. So an obstacle seen once and then seen through turns free after a few frames, and a voxel
long seen free needs several hits to turn occupied: isolated noise neither erases a wall nor
creates a phantom obstacle. Explored voxels never become unexplored again.

What later stages get
---------------------
* :meth:`box_counts`: numbers of voxels, explored voxels and occupied voxels (in O) in any
  axis-aligned box of voxels, O(1) per box from 3-D summed-area tables (Algorithm 2).
* :meth:`distance_grid`, :meth:`obstacle_distance`, :meth:`nearest_obstacle_point`: the distance
  field d2(r̂_p, O) of eqs. (3)-(5) and (24), and the nearest obstacle point r_O of eq. (22), from an
  exact Euclidean distance transform between voxel centres
  (:class:`tacflight.mapping.distance.DistanceField`), updated only in the part of the grid that
  the voxels which entered or left O since the last query can reach.
* :meth:`obstacle_points_in_box`: the obstacle points near a segment, for the MPC's collision
  constraints (17).
* :class:`MapUpdate`: the voxels whose state changed in the last update, and which of them
  entered or left O (incremental LPA*).

The summed-area tables and the distance field are derived state: they are brought up to date on
first use after the map (for the distance field: O) changed, and cached until it changes again.
They are never written in place, so copies of the map (``copy.deepcopy``) share them.

The map has no clock and does no I/O.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from tacflight.mapping.distance import DistanceField
from tacflight.mapping.grid import VoxelGrid
from tacflight.mapping.projection import pixel_rays, range_per_depth
from tacflight.mapping.summed_area import box_sum, summed_area
from tacflight.messages import DepthFrame, Pose
from tacflight.params import CameraParams, MapParams

UNEXPLORED = 0
"""State of a voxel never observed."""
FREE = 1
"""State of an explored voxel that is not occupied."""
OCCUPIED = 2
"""State of an explored, occupied voxel: a member of O."""

_EMPTY = np.zeros(0, dtype=np.int64)
_EMPTY.setflags(write=False)


@dataclass(frozen=True)
class MapUpdate:
    """What one map update changed.

    ``changed``: flat (C-order) indices, shape (K,), of voxels whose state changed.
    ``occupied_added`` / ``occupied_removed``: the flat indices among them that entered / left O.
    ``n_rays``: pixels that carried a measurement; ``n_hits``: rays that ended inside V.
    """

    changed: np.ndarray
    occupied_added: np.ndarray
    occupied_removed: np.ndarray
    n_rays: int = 0
    n_hits: int = 0


@dataclass(frozen=True)
class _CameraCache:
    """Per-camera constants: pixel rays, range per depth, the border rays."""

    rays: np.ndarray  # (H, W, 3) camera axes, x = 1
    rays_t: np.ndarray  # (3, H*W) float32, the same rays as columns
    range_scale: np.ndarray  # (H*W,) float32, range per metre of depth
    offset_per_depth: np.ndarray  # (H*W,) float32, hit offset along the ray in depth units
    far_corners: np.ndarray  # (4, 3) corner rays scaled to depth max_range, camera axes


class VoxelMap:
    """The voxel map over the box V given by ``params.bounds_min_m`` .. ``bounds_max_m``.

    V is covered by a :class:`VoxelGrid` of ``params.voxel_size_m`` voxels from
    ``bounds_min_m``; the maximum corner is rounded up to whole voxels.
    ``distance_cap_m``: the distance field of O keeps distances up to this [m] only and is
    +inf beyond it (:class:`~tacflight.mapping.distance.DistanceField`); a reader that tells
    distances apart only up to some reach gets the same answers from a map capped there, and
    the field's updates cost less. Default +inf: the whole field.
    """

    def __init__(self, params: MapParams, distance_cap_m: float = math.inf) -> None:
        if params.bounds_min_m is None:
            raise ValueError("map.bounds_min_m is not set: the map needs the volume V")
        if params.bounds_max_m is None:
            raise ValueError("map.bounds_max_m is not set: the map needs the volume V")
        self.params = params
        self.grid = VoxelGrid.covering(
            params.bounds_min_m, params.bounds_max_m, params.voxel_size_m
        )
        if self.grid.n_voxels >= 2**31:
            raise ValueError(
                f"map.voxel_size_m {params.voxel_size_m} gives {self.grid.n_voxels} voxels over V; "
                "at most 2^31 - 1 are supported"
            )
        shape = self.grid.shape
        self._log_odds = np.zeros(shape, dtype=np.float32)
        self._state = np.zeros(shape, dtype=np.uint8)
        self._mark = np.zeros(self.grid.n_voxels, dtype=bool)  # scratch, always all False
        # The far returns each voxel has gathered since its last miss (far hits on only).
        self._far_counts: np.ndarray | None = None
        if params.depth_noise_std_m > 0.0 and params.far_hit_noise_voxels > 0.0:
            self._far_counts = np.zeros(self.grid.n_voxels, dtype=np.uint16)
        self._version = 0
        self._cameras: dict[CameraParams, _CameraCache] = {}
        # Derived state, rebuilt on first use after a change: (version, tables).
        self._sat: tuple[int, np.ndarray, np.ndarray] = (-1, _EMPTY, _EMPTY)
        # The distance field of O, brought up to date on first use after O changed, from the
        # voxels that entered or left O since (None: too many, recompute it all).
        self._o_version = 0
        self._o_pending: list[np.ndarray] | None = []
        self._o_pending_size = 0
        self._field = DistanceField(shape, self.grid.voxel_size_m, cap_m=distance_cap_m)
        self._field_version = 0
        self._index_grid: tuple[int, np.ndarray] = (-1, _EMPTY)

    # ---------------------------------------------------------------------------------------
    # State
    # ---------------------------------------------------------------------------------------

    @property
    def shape(self) -> tuple[int, int, int]:
        """Number of voxels along x, y, z."""
        return self.grid.shape

    @property
    def voxel_size_m(self) -> float:
        """Voxel edge [m]."""
        return self.grid.voxel_size_m

    @property
    def version(self) -> int:
        """Incremented by every update that changed the state of at least one voxel."""
        return self._version

    @property
    def state(self) -> np.ndarray:
        """Voxel states (nx, ny, nz) uint8: UNEXPLORED, FREE or OCCUPIED. Read-only view."""
        view = self._state.view()
        view.setflags(write=False)
        return view

    @property
    def occupied(self) -> np.ndarray:
        """O as a boolean grid (nx, ny, nz): explored and occupied. A new array."""
        return self._state == OCCUPIED

    @property
    def explored(self) -> np.ndarray:
        """V_explored as a boolean grid (nx, ny, nz). A new array."""
        return self._state != UNEXPLORED

    @property
    def log_odds(self) -> np.ndarray:
        """Occupancy log-odds (nx, ny, nz) float32 (0 where unexplored). Read-only view."""
        view = self._log_odds.view()
        view.setflags(write=False)
        return view

    def __deepcopy__(self, memo: dict[int, Any]) -> VoxelMap:
        """An independent copy (voxel states and log-odds copied). The derived state (box
        tables, distance field, camera constants) is shared: it is never written in place,
        only replaced, so sharing it is safe and saves copying several grids."""
        new = object.__new__(type(self))
        memo[id(self)] = new
        new.__dict__.update(self.__dict__)
        new._log_odds = self._log_odds.copy()
        new._state = self._state.copy()
        new._mark = np.zeros_like(self._mark)
        new._far_counts = None if self._far_counts is None else self._far_counts.copy()
        new._cameras = dict(self._cameras)
        new._o_pending = None if self._o_pending is None else list(self._o_pending)
        new._field = copy.copy(self._field)
        return new

    def counts(self) -> tuple[int, int, int]:
        """(voxels, explored voxels, occupied voxels in O) over the whole of V."""
        explored = int(np.count_nonzero(self._state))
        occupied = int(np.count_nonzero(self._state == OCCUPIED))
        return self.grid.n_voxels, explored, occupied

    # ---------------------------------------------------------------------------------------
    # Updates
    # ---------------------------------------------------------------------------------------

    def integrate(self, frame: DepthFrame, pose: Pose) -> MapUpdate:
        """Ray-cast one depth frame taken from ``pose`` into the map.

        ``frame.depth_m`` (H, W), float32 or float64, metres along the optical axis; NaN or +inf
        where nothing was hit within range. ``pose``: the camera's pose in the world (ENU),
        with the body's axes (x the optical axis, y left, z up); it must lie inside V.

        Raises ``ValueError`` naming the problem, with the map unchanged, for a frame of the
        wrong shape or dtype, negative depths, a non-finite or non-unit quaternion, a
        non-finite position or a position outside V.
        """
        depth, camera = self._validated(frame, pose)
        cache = self._camera_cache(camera)
        rotation = pose.rotation()
        origin = np.asarray(pose.position_enu_m, dtype=float)

        depth = depth.astype(np.float32, copy=False).reshape(-1)
        max_range = np.float32(camera.max_range_m)
        with np.errstate(invalid="ignore"):
            # Comparisons with NaN are false: NaN is no return, +inf has an infinite range.
            ranges = depth * cache.range_scale
            hit = (depth > 0) & (ranges >= np.float32(camera.min_range_m)) & (ranges <= max_range)
            no_return = np.isnan(depth) | (ranges > max_range)
        # Free range per pixel: up to the return, or up to max range when there is none.
        returned, free_to = hit, ranges
        far = None
        noise = self.params.depth_noise_std_m
        if noise > 0.0:
            # The camera's noise model: a return clears only up to n sigma short of its range,
            # and is a hit only while sigma stays within the hit bound (module docstring).
            with np.errstate(invalid="ignore"):
                sigma = np.float32(noise) * depth * depth * cache.range_scale
                free_to = np.maximum(
                    ranges - np.float32(self.params.depth_noise_margin_sigmas) * sigma,
                    np.float32(0))
                hit = returned & (sigma <= np.float32(self.params.max_hit_noise_voxels *
                                                      self.grid.voxel_size_m))
                if self._far_counts is not None:
                    far = returned & ~hit & (sigma <= np.float32(
                        self.params.far_hit_noise_voxels * self.grid.voxel_size_m))
        free_range = np.where(returned, free_to, np.where(no_return, max_range, np.float32(0)))
        n_rays = int(np.count_nonzero(free_range))

        hit_flat = self._hit_voxels(cache, depth, hit, rotation, origin)
        mark = self._mark
        mark[hit_flat] = True
        try:
            free_flat = self._free_voxels(camera, cache, free_range, rotation, origin)
            free_flat = free_flat[~mark[free_flat]]
        finally:
            mark[hit_flat] = False
        if far is not None:
            hit_flat = self._far_hits(self._far_cells(cache, depth, far, rotation, origin),
                                      hit_flat, free_flat)
        update = self._apply(hit_flat, free_flat)
        return MapUpdate(
            update.changed,
            update.occupied_added,
            update.occupied_removed,
            n_rays=n_rays,
            n_hits=int(np.count_nonzero(hit)),
        )

    def set_state(self, ijk: np.ndarray, state: int) -> MapUpdate:
        """Set voxels (N, 3) to ``state`` (UNEXPLORED, FREE or OCCUPIED) directly.

        For tests, hand-built maps and checkpoints. The log-odds becomes the clamp value on the
        state's side (0 for UNEXPLORED). Raises ``ValueError`` for an index outside the grid or
        an unknown state, with the map unchanged.
        """
        if state not in (UNEXPLORED, FREE, OCCUPIED):
            raise ValueError(f"unknown voxel state {state!r}")
        ijk = np.asarray(ijk, dtype=np.int64).reshape(-1, 3)
        if not np.all(self.grid.in_bounds(ijk)):
            bad = ijk[~self.grid.in_bounds(ijk)][0]
            raise ValueError(f"voxel index {bad.tolist()} is outside the grid {self.shape}")
        flat = np.unique(self.grid.flat(ijk))
        before = self._state.reshape(-1)[flat].copy()
        value = {
            UNEXPLORED: 0.0,
            FREE: self.params.log_odds_min,
            OCCUPIED: self.params.log_odds_max,
        }[state]
        self._log_odds.reshape(-1)[flat] = value
        self._state.reshape(-1)[flat] = state
        if self._far_counts is not None:
            self._far_counts[flat] = 0
        return self._changes(flat, before)

    def _validated(self, frame: DepthFrame, pose: Pose) -> tuple[np.ndarray, CameraParams]:
        if not isinstance(frame, DepthFrame):
            raise ValueError(f"frame must be a DepthFrame, got {type(frame).__name__}")
        camera = frame.camera
        if not isinstance(camera, CameraParams):
            raise ValueError(f"frame.camera must be CameraParams, got {type(camera).__name__}")
        depth = frame.depth_m
        if not isinstance(depth, np.ndarray):
            raise ValueError(f"frame.depth_m must be a numpy array, got {type(depth).__name__}")
        if depth.dtype not in (np.float32, np.float64):
            raise ValueError(f"frame.depth_m must be float32 or float64, got {depth.dtype}")
        expected = (camera.height_px, camera.width_px)
        if depth.shape != expected:
            raise ValueError(
                f"frame.depth_m has shape {depth.shape}, the camera gives (height, width) "
                f"{expected}"
            )
        with np.errstate(invalid="ignore"):
            negative = int(np.count_nonzero(depth < 0))
        if negative:
            raise ValueError(f"frame.depth_m has {negative} negative depths")
        pose.validate()
        position = np.asarray(pose.position_enu_m, dtype=float)
        if not bool(self.grid.contains(position[None, :])[0]):
            raise ValueError(
                f"pose position {position.tolist()} is outside the map volume "
                f"{self.grid.origin.tolist()} .. {self.grid.max_corner.tolist()}"
            )
        return depth, camera

    def _camera_cache(self, camera: CameraParams) -> _CameraCache:
        cache = self._cameras.get(camera)
        if cache is None:
            rays = pixel_rays(camera)
            corners = rays[[0, 0, -1, -1], [0, -1, 0, -1]] * camera.max_range_m
            scale = range_per_depth(camera).reshape(-1)
            cache = _CameraCache(
                rays,
                np.ascontiguousarray(rays.reshape(-1, 3).T, dtype=np.float32),
                scale.astype(np.float32),
                (self.params.hit_offset_m / scale).astype(np.float32),
                corners,
            )
            self._cameras[camera] = cache
        return cache

    def _hit_voxels(
        self,
        cache: _CameraCache,
        depth: np.ndarray,
        hit: np.ndarray,
        rotation: np.ndarray,
        origin: np.ndarray,
    ) -> np.ndarray:
        """Flat indices (unique) of the voxels the rays end in, inside V.

        ``depth``, ``hit``: (H*W,) float32 depths and the pixels that hit within range.
        """
        if not hit.any():
            return _EMPTY
        with np.errstate(invalid="ignore"):
            flat, inside = self._end_cells(cache.rays_t, depth + cache.offset_per_depth,
                                           rotation, origin)
        flat = flat[hit & inside]
        if flat.size == 0:
            return _EMPTY
        # Unique and sorted, through the scratch marks (cheaper than sorting), scanning only
        # the span of flat indices the hits cover.
        lo, hi = int(flat.min()), int(flat.max()) + 1
        span = self._mark[lo:hi]
        span[flat - lo] = True
        unique = np.flatnonzero(span)
        span[unique] = False
        unique += lo
        return unique

    def _end_cells(self, rays_t: np.ndarray, t: np.ndarray, rotation: np.ndarray,
                   origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat indices of the voxels at depth ``t`` (n,) along the rays ``rays_t`` (3, n)
        (camera axes, x = 1), and whether each lies inside V (the index is garbage where
        not)."""
        grid = self.grid
        inv_h = 1.0 / grid.voxel_size_m
        # All pixels at once, in voxel units and float32 (exact to ~1e-5 voxel over a thousand
        # voxels): cells = floor(R d t / h + start).
        # Row by row rather than one 3x3 @ 3xN product: BLAS would start threads for it,
        # which costs more than it saves on a loaded 2-core companion computer.
        m = (rotation * inv_h).astype(np.float32)
        cells = np.empty_like(rays_t)
        for a in range(3):
            row = cells[a]
            np.multiply(rays_t[1], m[a, 1], out=row)
            row += rays_t[2] * m[a, 2]
            row += m[a, 0]
            row *= t
        cells += ((origin - grid.origin) * inv_h).astype(np.float32)[:, None]
        np.floor(cells, out=cells)
        # Row by row: a reduction across the rows of a (3, n) array is several times slower.
        inside = cells[0] >= 0
        for a in range(3):
            if a:
                inside &= cells[a] >= 0
            inside &= cells[a] < np.float32(grid.shape[a])
        # Integer cells of every pixel (garbage where not inside); the caller keeps the ones
        # it wants: a boolean compress of one row is much cheaper than gathering columns.
        i, j, k = cells.astype(np.int32)
        return (i * grid.shape[1] + j) * grid.shape[2] + k, inside

    def _far_cells(self, cache: _CameraCache, depth: np.ndarray, far: np.ndarray,
                   rotation: np.ndarray, origin: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For each of one frame's far returns (``far``, (H*W,) pixels) that ends inside V:
        the flat index of the voxel it ends in, and of the voxels one voxel of range in front
        of and behind that point along its ray (-1 outside V)."""
        idx = np.flatnonzero(far)
        rays = cache.rays_t[:, idx]
        t = depth[idx] + cache.offset_per_depth[idx]
        step = np.float32(self.grid.voxel_size_m) / cache.range_scale[idx]  # one voxel of range
        with np.errstate(invalid="ignore"):
            at, inside = self._end_cells(rays, t, rotation, origin)
            front, front_in = self._end_cells(rays, t - step, rotation, origin)
            back, back_in = self._end_cells(rays, t + step, rotation, origin)
        return (at[inside].astype(np.int64), np.where(front_in, front, -1)[inside],
                np.where(back_in, back, -1)[inside])

    def _far_hits(self, cells: tuple[np.ndarray, np.ndarray, np.ndarray],
                  hit_flat: np.ndarray, free_flat: np.ndarray) -> np.ndarray:
        """Count one frame's far returns into their voxels (a miss resets a voxel's count,
        this frame's misses included: a ray passed through it), and return the hits with the
        unexplored voxels added that are the densest of far returns along their rays (the
        module docstring)."""
        counts = self._far_counts
        assert counts is not None
        at, front, back = cells
        if at.size:
            voxels, which, n = np.unique(at, return_inverse=True, return_counts=True)
            counts[voxels] = np.minimum(counts[voxels].astype(np.int64) + n, 65535)
        if free_flat.size:
            counts[free_flat] = 0
        if not at.size:
            return hit_flat
        # Per voxel: its count, the mean count of the voxels in front of and behind its
        # returns along their rays, and whether one of those is occupied.
        here = counts[voxels].astype(np.float64)
        state = self._state.reshape(-1)
        beside_mean = []
        blocked = np.zeros(voxels.size, dtype=bool)
        for beside in (front, back):
            inside = beside >= 0
            c = np.where(inside, counts[np.maximum(beside, 0)], 0).astype(np.float64)
            beside_mean.append(np.bincount(which, weights=c, minlength=voxels.size) / n)
            occupied = inside & (state[np.maximum(beside, 0)] == OCCUPIED)
            blocked |= np.bincount(which, weights=occupied, minlength=voxels.size) > 0
        in_front, behind = beside_mean
        # Ties go to the voxel behind, as the hit offset sends an exact return on a face:
        # noise splits the returns of a surface on a voxel face evenly between the two.
        densest = ((here >= self.params.far_hit_returns) & (2.0 * here >= in_front)
                   & (here > behind) & ((here - behind) ** 2 > 4.0 * (here + behind)))
        densest &= ~blocked & (state[voxels] == UNEXPLORED)
        if not densest.any():
            return hit_flat
        return np.union1d(hit_flat, voxels[densest])

    def _free_voxels(
        self,
        camera: CameraParams,
        cache: _CameraCache,
        free_range: np.ndarray,
        rotation: np.ndarray,
        origin: np.ndarray,
    ) -> np.ndarray:
        """Flat indices of the voxels of the frustum that some ray passes before its end."""
        grid = self.grid
        h = grid.voxel_size_m
        r_max = camera.max_range_m
        # The pyramid with its far plane at depth max_range contains every point in range.
        corners = np.vstack([np.zeros(3), cache.far_corners]) @ rotation.T + origin
        lo = np.maximum(corners.min(axis=0), origin - r_max)
        hi = np.minimum(corners.max(axis=0), origin + r_max)
        lo_ijk = np.maximum(np.floor((lo - grid.origin) / h).astype(np.int64) - 1, 0)
        hi_ijk = np.minimum(
            np.floor((hi - grid.origin) / h).astype(np.int64) + 2, np.asarray(grid.shape)
        )
        if np.any(hi_ijk <= lo_ijk):
            return _EMPTY
        axes = [
            grid.origin[a] + (np.arange(lo_ijk[a], hi_ijk[a]) + 0.5) * h - origin[a]
            for a in range(3)
        ]
        # Camera-frame coordinates x = R^T (c - t) of the candidate centres, column by column:
        # the part from the column's (i, j), plus the part from k. Columns (their centres
        # from k_lo to k_hi, a segment) that lie wholly behind the camera, beyond range or
        # outside the field of view by more than a voxel's reach are dropped first.
        rt = rotation.T
        col = [rt[row, 0] * axes[0][:, None] + rt[row, 1] * axes[1][None, :] for row in range(3)]
        up = [rt[row, 2] * axes[2] for row in range(3)]  # (nz,) per camera axis
        cols = self._columns_in_view(camera, col, up, (axes[0][:, None], axes[1][None, :]), h)
        if cols.size == 0:
            return _EMPTY
        # The candidates are laid out k-major, (nk, n_cols) flattened, so that the broadcast
        # runs along the long axis; every test below is per candidate, and the result is put
        # back in column-major order (by column, then k) at the end.
        nk = len(axes[2])
        n = cols.size * nk
        x, y, z = (np.add(u[:, None], c.reshape(-1)[cols][None, :]).reshape(n)
                   for c, u in zip(col, up, strict=True))
        # Every candidate is carried to the end (no compaction: nearly all of them lie in
        # front and in range). Centres beyond range can't be missed: in_range. Centres behind
        # the camera can't be missed either, except within half a voxel of it in x, where the
        # border test below may keep the voxels the camera sits in or next to.
        d2 = x * x
        tmp = y * y
        d2 += tmp
        np.multiply(z, z, out=tmp)
        d2 += tmp
        dist = np.sqrt(d2, out=d2)
        in_range = dist < r_max
        fx = camera.fx_px
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = np.maximum(x, 1e-9)
            np.divide(1.0, inv, out=inv)
            # u = rint(cx - fx y / x), v = rint(cy - fx z / x), in place.
            u = np.multiply(y, fx)
            u *= inv
            np.subtract(camera.cx_px, u, out=u)
            np.rint(u, out=u)
            v = np.multiply(z, fx)
            v *= inv
            np.subtract(camera.cy_px, v, out=v)
            np.rint(v, out=v)
        width, height = camera.width_px, camera.height_px
        inside = u >= 0
        inside &= u < width
        inside &= v >= 0
        inside &= v < height
        inside &= x > 0
        np.clip(u, 0, width - 1, out=u)
        np.clip(v, 0, height - 1, out=v)
        pixel = np.multiply(v, width, out=tmp)
        pixel += u
        pixel = pixel.astype(np.int64)
        # Centres outside the image: keep the voxel when the border ray through the clamped pixel
        # passes within it (its closest point to the centre lies inside the cube).
        maybe = ~inside
        maybe &= in_range
        maybe &= x > -0.5 * h
        outside = np.flatnonzero(maybe)
        if outside.size:
            outside = self._near_border(camera, outside, x, y, z, u, v, h)
        if outside.size:
            p = np.stack([x[outside], y[outside], z[outside]], axis=-1)
            ray = cache.rays.reshape(-1, 3)[pixel[outside]]
            s = np.einsum("ij,ij->i", ray, p) / np.einsum("ij,ij->i", ray, ray)
            offset = ray * np.maximum(s, 0.0)[:, None] - p
            offset_world = np.einsum("ij,kj->ik", offset, rotation)  # no BLAS threads
            np.abs(offset_world, out=offset_world)
            reach = np.maximum(offset_world[:, 0], offset_world[:, 1])
            np.maximum(reach, offset_world[:, 2], out=reach)
            inside[outside] = reach <= 0.5 * h
        free = inside
        free &= in_range
        free &= dist < free_range[pixel]
        # Index among the candidates -> flat index into the grid.
        _, ny, nz = grid.shape
        column_base = (np.arange(lo_ijk[0], hi_ijk[0])[:, None] * ny
                       + np.arange(lo_ijk[1], hi_ijk[1])[None, :]) * nz
        free = np.flatnonzero(free.reshape(nk, cols.size).T)
        column, k = np.divmod(free, nk)
        return column_base.reshape(-1)[cols[column]] + (k + lo_ijk[2])

    @staticmethod
    def _columns_in_view(
        camera: CameraParams,
        col: list[np.ndarray],
        up: list[np.ndarray],
        world_xy: tuple[np.ndarray, np.ndarray],
        h: float,
    ) -> np.ndarray:
        """Flat indices into the (ni, nj) candidate columns of those whose centres can be
        missed by a ray. ``col``: camera-frame x, y, z (ni, nj) of each column's (i, j) part;
        ``up``: the k part (nk,) per axis, so a column's centres lie on the segment from
        ``col + up[0]`` to ``col + up[-1]``; ``world_xy``: the columns' world x (ni, 1) and
        y (1, nj) offsets from the camera [m]. A centre can be missed only with camera x >
        -h/2, within range, and either inside the field of view (the wedge between the planes
        of the image's outer pixel edges) or within √3/2 h of a border ray (so within that of
        the wedge): a column whose segment is farther than that outside one of the four
        planes, wholly at x <= -h/2 or horizontally beyond range is dropped. A linear function
        is least at an end of a segment."""
        reach = 0.5 * math.sqrt(3.0) * h * (1.0 + 1e-6) + 1e-9
        ends = [[c + u[0] for c, u in zip(col, up, strict=True)],
                [c + u[-1] for c, u in zip(col, up, strict=True)]]
        ok = np.maximum(ends[0][0], ends[1][0]) > -0.5 * h
        fx = camera.fx_px
        # (slope, coordinate, sign): the plane coordinate = slope · x, outside where
        # sign · (coordinate - slope · x) > 0.
        planes = (
            ((camera.cx_px + 0.5) / fx, 1, 1.0),  # left edge, u = -0.5
            ((camera.cx_px - camera.width_px + 0.5) / fx, 1, -1.0),  # right edge
            ((camera.cy_px + 0.5) / fx, 2, 1.0),  # top edge, v = -0.5
            ((camera.cy_px - camera.height_px + 0.5) / fx, 2, -1.0),  # bottom edge
        )
        for slope, axis, sign in planes:
            limit = reach * math.sqrt(1.0 + slope * slope)
            s0 = sign * (ends[0][axis] - slope * ends[0][0])
            s1 = sign * (ends[1][axis] - slope * ends[1][0])
            ok &= np.minimum(s0, s1) <= limit
        # Beyond range: a column's horizontal distance from the camera is a lower bound.
        r_max = camera.max_range_m
        dx, dy = world_xy
        ok &= dx * dx + dy * dy < (r_max * r_max) * (1.0 + 1e-6)
        return np.flatnonzero(ok)

    @staticmethod
    def _near_border(
        camera: CameraParams,
        outside: np.ndarray,
        x: np.ndarray,
        y: np.ndarray,
        z: np.ndarray,
        u: np.ndarray,
        v: np.ndarray,
        h: float,
    ) -> np.ndarray:
        """The candidates among ``outside`` (indices of centres projecting outside the image)
        that the border-ray test could keep. The ray through pixel (u, v) lies in the plane of
        its column, y = a x with a = (cx - u) / fx, and of its row, z = b x with
        b = (cy - v) / fx: a centre farther than √3/2 h from either plane is farther than that
        from the ray, so the ray cannot pass through its cube. (The plane distances are
        |a x - y| / √(1 + a²) and |b x - z| / √(1 + b²); the tests use the largest |a|, |b|
        over the image, which only keeps a few more.)"""
        reach = 0.5 * math.sqrt(3.0) * h * (1.0 + 1e-6)
        fx = camera.fx_px
        a_max = max(camera.cx_px, camera.width_px - 1 - camera.cx_px) / fx
        b_max = max(camera.cy_px, camera.height_px - 1 - camera.cy_px) / fx
        xo = x[outside]
        near = np.abs((camera.cx_px - u[outside]) * (xo / fx) - y[outside]) <= (
            reach * math.sqrt(1.0 + a_max * a_max))
        near &= np.abs((camera.cy_px - v[outside]) * (xo / fx) - z[outside]) <= (
            reach * math.sqrt(1.0 + b_max * b_max))
        return outside[near]

    def _apply(self, hit_flat: np.ndarray, free_flat: np.ndarray) -> MapUpdate:
        """Add the log-odds of one frame's hits and misses; return what changed."""
        p = self.params
        log_odds = self._log_odds.reshape(-1)
        state = self._state.reshape(-1)
        touched = np.concatenate([hit_flat, free_flat])  # no duplicates: hits are unique,
        before = state[touched]  # and misses exclude them
        if free_flat.size:
            log_odds[free_flat] = np.maximum(log_odds[free_flat] + p.log_odds_miss, p.log_odds_min)
        if hit_flat.size:
            log_odds[hit_flat] = np.minimum(log_odds[hit_flat] + p.log_odds_hit, p.log_odds_max)
        after = np.where(log_odds[touched] > 0, OCCUPIED, FREE).astype(np.uint8)
        state[touched] = after
        return self._changes(touched, before, after)

    def _changes(self, flat: np.ndarray, before: np.ndarray,
                 after: np.ndarray | None = None) -> MapUpdate:
        """What changed between the states ``before`` and ``after`` (default: the states now)
        of the voxels ``flat``; counts the versions and queues the O changes."""
        if after is None:
            after = self._state.reshape(-1)[flat]
        moved = before != after
        if not moved.any():
            return MapUpdate(_EMPTY, _EMPTY, _EMPTY)
        self._version += 1
        changed = flat[moved]
        was, now = before[moved], after[moved]
        added = changed[(now == OCCUPIED) & (was != OCCUPIED)]
        removed = changed[(was == OCCUPIED) & (now != OCCUPIED)]
        if added.size or removed.size:
            self._o_version += 1
            if self._o_pending is not None:
                self._o_pending += [added, removed]
                self._o_pending_size += added.size + removed.size
                if self._o_pending_size > self.grid.n_voxels // 8:
                    self._o_pending = None
        return MapUpdate(changed, added, removed)

    # ---------------------------------------------------------------------------------------
    # Box counts (Algorithm 2)
    # ---------------------------------------------------------------------------------------

    def _tables(self) -> tuple[np.ndarray, np.ndarray]:
        if self._sat[0] != self._version:
            # Both tables from one: the occupied count in the high 32 bits, the explored count
            # in the low ones (a count never exceeds the grid's < 2^31 voxels, so neither part
            # carries into the other).
            both = (self._state == OCCUPIED).astype(np.int64)
            both <<= 32
            both += self._state != UNEXPLORED
            explored = summed_area(both)
            occupied = explored >> 32
            explored &= 0xFFFFFFFF
            explored.setflags(write=False)
            occupied.setflags(write=False)
            self._sat = (self._version, explored, occupied)
        return self._sat[1], self._sat[2]

    def box_counts(
        self, lo_ijk: np.ndarray, hi_ijk: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Voxel, explored and occupied (in O) counts in half-open boxes of voxel indices.

        ``lo_ijk``, ``hi_ijk``: (3,) or (M, 3) integer corners, box = [lo, hi) on each axis,
        clipped to the grid. Returns three int64 arrays (M,) (shape () for a single box): the
        number of voxels, of explored voxels and of voxels in O. O(1) per box.
        """
        sat_e, sat_o = self._tables()
        shape = np.asarray(self.grid.shape)
        lo = np.clip(np.asarray(lo_ijk, dtype=np.int64), 0, shape)
        hi = np.clip(np.asarray(hi_ijk, dtype=np.int64), 0, shape)
        hi = np.maximum(hi, lo)
        total = np.prod(hi - lo, axis=-1)
        return total, box_sum(sat_e, lo, hi), box_sum(sat_o, lo, hi)

    # ---------------------------------------------------------------------------------------
    # Distance field (eqs. 3-5, 22, 24) and obstacle points (17)
    # ---------------------------------------------------------------------------------------

    def _distance_field(self) -> DistanceField:
        if self._field_version != self._o_version:
            occupied = self._state == OCCUPIED
            if self._o_pending is None:
                self._field.recompute(occupied)
            else:
                self._field.update(occupied, np.concatenate([_EMPTY, *self._o_pending]))
            self._o_pending, self._o_pending_size = [], 0
            self._field_version = self._o_version
        return self._field

    def distance_grid(self) -> np.ndarray:
        """d2(r̂_p, O) (nx, ny, nz) [m]: from each voxel centre to the nearest O voxel centre.

        0 in O, +inf everywhere when O is empty, and beyond the distance cap. Read-only;
        brought up to date on first use after O changed (an exact Euclidean distance
        transform, recomputed only in the part of the grid the change can reach:
        :mod:`tacflight.mapping.distance`).
        """
        return self._distance_field().distance

    def nearest_obstacle_index_grid(self) -> np.ndarray:
        """Voxel index (nx, ny, nz, 3) int32 of the nearest O voxel of each voxel; -1 if O is
        empty, or beyond the distance cap. Read-only."""
        field = self._distance_field()
        if self._index_grid[0] != self._field_version:
            flat = field.nearest_flat
            none = flat < 0
            grid = np.stack(np.unravel_index(np.where(none, 0, flat), self.grid.shape),
                            axis=-1).astype(np.int32)
            grid[none] = -1
            grid.setflags(write=False)
            self._index_grid = (self._field_version, grid)
        return self._index_grid[1]

    def _clamped_index(self, points_m: np.ndarray) -> np.ndarray:
        ijk = self.grid.index_of(np.asarray(points_m, dtype=float).reshape(-1, 3))
        return np.clip(ijk, 0, np.asarray(self.grid.shape) - 1)

    def nearest_obstacle_point(self, points_m: np.ndarray) -> np.ndarray:
        """r_O of eq. (22): centre (N, 3) [m] of the O voxel nearest to each point's voxel.

        ``points_m``: (N, 3) ENU [m]; a point outside V uses the nearest voxel of V. NaN rows
        when O is empty, or its voxel is farther from O than the distance cap.
        """
        nearest = self._distance_field().nearest_flat
        ijk = self._clamped_index(points_m)
        flat = nearest[ijk[:, 0], ijk[:, 1], ijk[:, 2]]
        out = self.grid.center_of(self.grid.unflat(np.maximum(flat, 0)))
        out[flat < 0] = np.nan
        return out

    def obstacle_distance(self, points_m: np.ndarray) -> np.ndarray:
        """Distance (N,) [m] from each point (N, 3) to :meth:`nearest_obstacle_point`.

        +inf when O is empty, or the point's voxel is farther from O than the distance cap
        (the point itself then lies at least the cap less √3/2 voxel from O).
        """
        points = np.asarray(points_m, dtype=float).reshape(-1, 3)
        nearest = self.nearest_obstacle_point(points)
        d = np.linalg.norm(points - nearest, axis=1)
        return np.where(np.isnan(d), np.inf, d)

    def obstacle_points_in_box(self, lo_m: np.ndarray, hi_m: np.ndarray) -> np.ndarray:
        """Centres (K, 3) [m] of the O voxels whose centre lies in the box ``lo_m``..``hi_m``."""
        return self.points_in_box(lo_m, hi_m, OCCUPIED)

    def points_in_box(self, lo_m: np.ndarray, hi_m: np.ndarray, state: int,
                      layers: np.ndarray | None = None) -> np.ndarray:
        """Centres (K, 3) [m] of the voxels in ``state`` (UNEXPLORED, FREE or OCCUPIED) whose
        centre lies in the box ``lo_m``..``hi_m``; with ``layers`` (nz,) bool, only those of
        the layers it marks."""
        grid = self.grid
        h = grid.voxel_size_m
        lo = np.clip(np.ceil((np.asarray(lo_m) - grid.origin) / h - 0.5), 0, grid.shape)
        hi = np.clip(np.floor((np.asarray(hi_m) - grid.origin) / h - 0.5) + 1, 0, grid.shape)
        lo, hi = lo.astype(np.int64), hi.astype(np.int64)
        if np.any(hi <= lo):
            return np.zeros((0, 3))
        block = self._state[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]] == state
        if layers is not None:
            block &= np.asarray(layers, dtype=bool)[None, None, lo[2] : hi[2]]
        return grid.center_of(np.argwhere(block) + lo)
