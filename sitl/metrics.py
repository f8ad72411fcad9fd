"""The figures of the paper's Table I, from a flown track, the map and the world's ground truth.

* ``coverage``: explored observable voxels over the observable voxels
  (:meth:`sitl.world.World.observable`); ``covered_volume_m3`` the explored observable volume.
* ``distance_m``, ``mission_time_s``: flown from take-off to coverage, as the paper counts them;
  ``total_time_s``: from take-off to touchdown back at the start.
* ``mean_obstacle_distance_m``, ``std_obstacle_distance_m``: the paper's "avg. dist. from O",
  the exact distance from the vehicle's centre to the nearest solid *other than the floor*
  (walls, ceiling, boxes; the floor is always ~1.2 m below at flight height and would mask the
  shelter-seeking), over the track samples from take-off to coverage. The track must be
  sampled at fixed time steps (the mission records it so), so these are time averages.
* ``min_clearance_m``: the least such distance over the whole track (take-off to touchdown);
  ``min_clearance_time_s`` the sample's time (the first, if tied; None without a track).
* ``free_space_obstacle_distance_m`` (:func:`free_space_distance_m`): the same distance
  averaged over the world's free space at flight height, what a vehicle that spent equal time
  everywhere it can fly at that height would score. A property of the world, not of a flight:
  it tells how far from O a mission there can keep on average (the bundled worlds at 1.2 m,
  with the planner's clearance of 0.4 m: office 0.92 m, hall 1.48 m, warehouse 1.31 m; no
  flight in them comes near the paper's 3.92 m, whose world must have been far more open).
  Nor is it a matter of taking O as the paper defines it, the occupied voxels explored so
  far: against the map's O at each sample (the floor layer left out), the office's Table I
  missions score 0.75 m (tactical) and 1.00 m (reckless), the same ratio as here (0.69 and
  0.93 m); the camera maps the walls around the vehicle long before it flies past them.
* ``exploration_rate_*``: the explored observable voxels (volume) per second of mission time.
* ``heading_reversals``: reversals of the horizontal direction of travel (> 135° over 1 m
  windows) from take-off to coverage.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from sitl.world import World

_FLOOR_DROP_M = 1.0e3


@dataclass(frozen=True)
class Track:
    """A flown track sampled at fixed time steps: ``times_s`` (K,) [s], ``positions_enu_m``
    (K, 3) [m]."""

    times_s: np.ndarray
    positions_enu_m: np.ndarray

    def between(self, t0_s: float, t1_s: float) -> Track:
        """The samples with t0 <= t <= t1."""
        keep = (self.times_s >= t0_s - 1e-9) & (self.times_s <= t1_s + 1e-9)
        return Track(self.times_s[keep], self.positions_enu_m[keep])


def without_floor(world: World) -> World:
    """A copy of ``world`` whose floor is moved far down (distances ignore the floor)."""
    lo = world.bounds_min_m
    return dataclasses.replace(world, bounds_min_m=(lo[0], lo[1], lo[2] - _FLOOR_DROP_M))


def free_space_distance_m(world: World, height_m: float, spacing_m: float,
                          clearance_m: float) -> float:
    """The mean distance [m] from the solids other than the floor (as
    ``mean_obstacle_distance_m``) over the points of a horizontal grid at ``height_m`` [m]
    (cell centres every ``spacing_m`` [m] from the bounds' corner) that lie at least
    ``clearance_m`` [m] from every solid, the floor included: the free space a vehicle can
    fly through at that height. NaN if there is none."""
    if not spacing_m > 0.0:
        raise ValueError(f"spacing_m must be > 0, got {spacing_m!r}")
    lo, hi = world.bounds_min_m, world.bounds_max_m
    xs = lo[0] + (np.arange(math.floor((hi[0] - lo[0]) / spacing_m)) + 0.5) * spacing_m
    ys = lo[1] + (np.arange(math.floor((hi[1] - lo[1]) / spacing_m)) + 0.5) * spacing_m
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    points = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, float(height_m))], axis=-1)
    free = world.obstacle_distance(points) >= clearance_m
    if not free.any():
        return math.nan
    return float(without_floor(world).obstacle_distance(points[free]).mean())


def path_length_m(positions_enu_m: np.ndarray) -> float:
    """Length of a polyline (K, 3) [m]."""
    p = np.asarray(positions_enu_m, dtype=float).reshape(-1, 3)
    if len(p) < 2:
        return 0.0
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))


def heading_reversals(track_m: np.ndarray, spacing_m: float = 0.25, window_m: float = 1.0,
                      angle_deg: float = 135.0) -> int:
    """Number of reversals of the horizontal direction of travel along a track (K, 3) [m].

    The xy track is resampled every ``spacing_m`` of arc length; at each sample the direction
    over the last ``window_m`` is compared with the direction over the next ``window_m``; a
    reversal is a maximal run of samples where they differ by more than ``angle_deg`` (the
    measure the greedy/systematic test of the exploration issue uses).
    """
    xy = np.asarray(track_m, dtype=float).reshape(-1, 3)[:, :2]
    if len(xy) < 2:
        return 0
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] < 2 * window_m:
        return 0
    grid = np.arange(0.0, s[-1], spacing_m)
    pts = np.stack([np.interp(grid, s, xy[:, 0]), np.interp(grid, s, xy[:, 1])], axis=-1)
    k = max(1, round(window_m / spacing_m))
    if len(pts) <= 2 * k:
        return 0
    before = pts[k:-k] - pts[: -2 * k]
    after = pts[2 * k:] - pts[k:-k]
    nb = np.linalg.norm(before, axis=1)
    na = np.linalg.norm(after, axis=1)
    ok = (nb > 0.5 * window_m) & (na > 0.5 * window_m)
    cos = np.einsum("ij,ij->i", before, after) / np.maximum(nb * na, 1e-12)
    flag = ok & (cos < math.cos(math.radians(angle_deg)))
    if not flag.size:
        return 0
    return int(np.count_nonzero(flag[1:] & ~flag[:-1]) + int(flag[0]))


def coverage_counts(world: World, explored: np.ndarray, grid: object) -> tuple[int, int]:
    """(explored observable voxels, observable voxels) of a map's ``explored`` grid."""
    free_obs, occ_obs = world.observable(grid)  # type: ignore[arg-type]
    observable = free_obs | occ_obs
    return int(np.count_nonzero(observable & np.asarray(explored))), int(
        np.count_nonzero(observable))


def mission_metrics(world: World, track: Track, *, explored_observable: int, observable: int,
                    voxel_size_m: float, t_takeoff_s: float, t_covered_s: float | None,
                    t_end_s: float) -> dict[str, float | int | None]:
    """The Table I figures (module docstring) of one mission.

    ``track``: the whole flight, fixed time steps. ``explored_observable``/``observable``:
    voxel counts (:func:`coverage_counts`) at the end of exploration. ``t_takeoff_s``: when the
    take-off began; ``t_covered_s``: when coverage was declared (``None``: never, then the end
    of the track counts); ``t_end_s``: touchdown back at the start (or the end of the run).
    """
    t_cov = t_end_s if t_covered_s is None else t_covered_s
    mission = track.between(t_takeoff_s, t_cov)
    whole = track.between(t_takeoff_s, t_end_s)
    solid = without_floor(world)
    dist = solid.obstacle_distance(mission.positions_enu_m) if len(mission.times_s) else \
        np.zeros(0)
    dist_all = solid.obstacle_distance(whole.positions_enu_m) if len(whole.times_s) else \
        np.zeros(0)
    mission_time = max(0.0, t_cov - t_takeoff_s)
    vol = voxel_size_m ** 3
    return {
        "coverage": explored_observable / max(1, observable),
        "covered_volume_m3": explored_observable * vol,
        "min_clearance_m": float(dist_all.min()) if dist_all.size else math.inf,
        "min_clearance_time_s": float(whole.times_s[int(np.argmin(dist_all))])
        if dist_all.size else None,
        "mean_obstacle_distance_m": float(dist.mean()) if dist.size else math.nan,
        "std_obstacle_distance_m": float(dist.std()) if dist.size else math.nan,
        "distance_m": path_length_m(mission.positions_enu_m),
        "mission_time_s": mission_time,
        "total_time_s": max(0.0, t_end_s - t_takeoff_s),
        "exploration_rate_voxels_per_s": explored_observable / mission_time if mission_time
        else 0.0,
        "exploration_rate_m3_per_s": explored_observable * vol / mission_time if mission_time
        else 0.0,
        "heading_reversals": heading_reversals(mission.positions_enu_m),
    }
