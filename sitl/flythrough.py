"""A deterministic, collision-free fly-through of a world, for benchmarks and replays.

The tour is planned on the cells of one horizontal layer of the world's map grid (the x, y
voxel centres of :meth:`sitl.world.World.grid`, at the flight height):

1. A cell is *clear* if its centre is at least ``clearance_m`` from every solid
   (:meth:`~sitl.world.World.obstacle_distance`); two 4-neighbouring clear cells are joined if
   the segment between their centres is clear too (exact, the segment is a degenerate box).
2. *Sites*, spread over everything reachable from the start: farthest-point sampling in the
   geodesic (shortest path through clear cells) metric, from the start, until every reachable
   cell lies within ``site_spacing_m`` of a site.
3. The sites are ordered into an open tour from the start: nearest neighbour, improved by 2-opt,
   both on geodesic distances; so the tour visits every region of the world, far-apart ones too.
4. Consecutive sites are joined by shortest grid paths, each straightened by string-pulling
   (a corner is dropped when the straight segment past it keeps the clearance,
   :meth:`~sitl.world.World.segment_clear`).
5. The polyline (starting at the world's start point) is resampled: every segment is cut into
   equal pieces no longer than ``step_m``. Every point of it is at least ``clearance_m`` from
   every solid, so is the straight line between consecutive points.

Poses are level (no roll, no pitch); the yaw looks along the direction of motion plus a slow
sinusoidal sweep (amplitude ``yaw_sweep_deg``, one period per ``sweep_period_m`` of path) so the
forward camera also sees the walls alongside.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from sitl.world import World
from tacflight.messages import Pose

_STRING_PULL_WINDOW = 256
"""How many path points ahead string-pulling looks from each corner."""


def flythrough_path(
    world: World,
    *,
    voxel_size_m: float = 0.2,
    clearance_m: float = 0.5,
    step_m: float = 0.5,
    height_m: float | None = None,
    max_poses: int | None = None,
    site_spacing_m: float = 3.0,
) -> np.ndarray:
    """Positions (K, 3), ENU [m], of a collision-free tour of ``world`` at one height.

    The first point is the start (at ``height_m``); consecutive points are at most ``step_m``
    [m] apart, and every point, and the straight line between consecutive points, keeps at least
    ``clearance_m`` [m] from every solid. ``voxel_size_m`` [m]: cell size of the planning grid
    (the world's map grid, :meth:`~sitl.world.World.grid`). ``height_m`` [m]: flight height,
    default the start's z. ``max_poses``: keep only the first so many points. ``site_spacing_m``
    [m]: every cell reachable from the start is within this geodesic distance of a visited site.
    Deterministic. Raises ``ValueError`` if the start does not have the clearance.
    """
    if not (math.isfinite(voxel_size_m) and voxel_size_m > 0):
        raise ValueError(f"voxel_size_m must be a finite number > 0, got {voxel_size_m!r}")
    if not (math.isfinite(clearance_m) and clearance_m >= 0):
        raise ValueError(f"clearance_m must be a finite number >= 0, got {clearance_m!r}")
    if not (math.isfinite(step_m) and step_m > 0):
        raise ValueError(f"step_m must be a finite number > 0, got {step_m!r}")
    if not (math.isfinite(site_spacing_m) and site_spacing_m > 0):
        raise ValueError(f"site_spacing_m must be a finite number > 0, got {site_spacing_m!r}")
    if max_poses is not None and max_poses < 1:
        raise ValueError(f"max_poses must be >= 1, got {max_poses!r}")
    z = float(world.start_m[2]) if height_m is None else float(height_m)
    start = np.array([world.start_m[0], world.start_m[1], z])
    if float(world.obstacle_distance(start)) < clearance_m:
        raise ValueError(
            f"{world.source}: the start {start.tolist()} is closer than clearance_m = "
            f"{clearance_m} m to an obstacle"
        )

    cells = _CellGraph(world, voxel_size_m, clearance_m, z)
    first = cells.entry_cell(start)
    sites = cells.sites(first, site_spacing_m)
    geo, pred = dijkstra(cells.graph, directed=False, indices=sites, return_predecessors=True)
    order = _tour_order(geo[:, sites])

    polyline = [start[None, :], cells.centres[first][None, :]]
    for a, b in itertools.pairwise(order):
        leg = _grid_path(pred[a], sites[a], sites[b])
        points = cells.centres[leg]
        polyline.append(_string_pull(world, points, clearance_m)[1:])
    path = _resample(np.concatenate(polyline), step_m)
    if max_poses is not None:
        path = path[:max_poses]
    low = world.obstacle_distance(path).min()
    if low < clearance_m - 1e-9:  # cannot happen by construction; guard the invariant
        raise RuntimeError(f"fly-through came within {low:.3f} m of an obstacle")
    return path


def flythrough_poses(
    world: World,
    *,
    voxel_size_m: float = 0.2,
    clearance_m: float = 0.5,
    step_m: float = 0.5,
    height_m: float | None = None,
    max_poses: int | None = None,
    yaw_sweep_deg: float = 45.0,
    sweep_period_m: float = 8.0,
    site_spacing_m: float = 3.0,
) -> list[Pose]:
    """Level camera/body poses along :func:`flythrough_path` (same arguments, same positions).

    Yaw [rad] at each point: the heading of the path segment leaving it (the last point keeps
    the previous one's), plus ``yaw_sweep_deg`` [deg] · sin(2π s / ``sweep_period_m``) with s
    [m] the distance along the path. Deterministic.
    """
    if not math.isfinite(yaw_sweep_deg):
        raise ValueError(f"yaw_sweep_deg must be finite, got {yaw_sweep_deg!r}")
    if not (math.isfinite(sweep_period_m) and sweep_period_m > 0):
        raise ValueError(f"sweep_period_m must be a finite number > 0, got {sweep_period_m!r}")
    path = flythrough_path(
        world,
        voxel_size_m=voxel_size_m,
        clearance_m=clearance_m,
        step_m=step_m,
        height_m=height_m,
        max_poses=max_poses,
        site_spacing_m=site_spacing_m,
    )
    delta = np.diff(path, axis=0)
    if len(delta):
        heading = np.arctan2(delta[:, 1], delta[:, 0])
        heading = np.append(heading, heading[-1])
    else:
        heading = np.array([world.start_yaw_rad])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(delta, axis=1))])
    yaw = heading + math.radians(yaw_sweep_deg) * np.sin(2.0 * math.pi * s / sweep_period_m)
    yaw = np.angle(np.exp(1j * yaw))  # wrap to (-pi, pi]
    return [Pose.from_yaw(p, float(y)) for p, y in zip(path, yaw, strict=True)]


# --------------------------------------------------------------------------------------------


class _CellGraph:
    """Clear cells of one horizontal layer and the 4-neighbour graph between them."""

    def __init__(self, world: World, voxel_size_m: float, clearance_m: float, z_m: float):
        self.world = world
        self.clearance_m = clearance_m
        grid = world.grid(voxel_size_m)
        xs, ys, _ = grid.centers()
        self.shape = (len(xs), len(ys))
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        centres = np.stack([gx, gy, np.full_like(gx, z_m)], axis=-1).reshape(-1, 3)
        self.centres = centres
        self.voxel_size_m = voxel_size_m
        clear = world.obstacle_distance(centres) >= clearance_m
        self.clear = clear
        index = np.arange(len(centres)).reshape(self.shape)
        rows, cols = [], []
        for a, b in ((index[:-1, :], index[1:, :]), (index[:, :-1], index[:, 1:])):
            a, b = a.ravel(), b.ravel()
            both = clear[a] & clear[b]
            a, b = a[both], b[both]
            ok = _axis_segments_clear(world, centres[a], centres[b], clearance_m)
            rows.append(a[ok])
            cols.append(b[ok])
        r = np.concatenate(rows)
        c = np.concatenate(cols)
        n = len(centres)
        weights = np.full(len(r), voxel_size_m)
        self.graph = coo_matrix((weights, (r, c)), shape=(n, n)).tocsr()

    def entry_cell(self, start: np.ndarray) -> int:
        """The clear cell nearest to ``start`` (3,) [m] that a clear segment reaches."""
        d = np.linalg.norm(self.centres[:, :2] - start[:2], axis=1)
        near = np.flatnonzero(self.clear & (d <= 3.0 * self.voxel_size_m))
        near = near[np.argsort(d[near], kind="stable")]
        if len(near):
            ok = self.world.segment_clear(
                np.broadcast_to(start, (len(near), 3)), self.centres[near], self.clearance_m
            )
            if ok.any():
                return int(near[np.argmax(ok)])
        raise ValueError(
            f"{self.world.source}: no cell near the start {start.tolist()} keeps the clearance"
        )

    def sites(self, first: int, spacing_m: float) -> np.ndarray:
        """Farthest-point sampling from ``first`` until every reachable cell is within
        ``spacing_m`` [m] (geodesic) of a site; indices (S,) of the cells, ``first`` first."""
        sites = [first]
        dist = dijkstra(self.graph, directed=False, indices=first)
        dist = np.where(np.isfinite(dist), dist, -1.0)  # unreachable cells never get picked
        while True:
            far = int(np.argmax(dist))
            if dist[far] <= spacing_m:
                return np.asarray(sites)
            sites.append(far)
            new = dijkstra(self.graph, directed=False, indices=far, limit=dist[far])
            dist = np.where(dist >= 0, np.minimum(dist, new), dist)


def _axis_segments_clear(
    world: World, a: np.ndarray, b: np.ndarray, clearance_m: float
) -> np.ndarray:
    """Clearance test (N,) for axis-aligned segments a→b (N, 3): such a segment is a box, and
    its distance to a box is the norm of the per-axis gaps; to the bounds, an end point's."""
    ok = np.minimum(world.obstacle_distance(a), world.obstacle_distance(b)) >= clearance_m
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    for box_lo, box_hi in zip(*world.box_arrays, strict=True):
        gap = np.maximum(np.maximum(box_lo - hi, lo - box_hi), 0.0)
        ok &= np.einsum("ij,ij->i", gap, gap) >= clearance_m * clearance_m
    return ok


def _tour_order(dist: np.ndarray) -> list[int]:
    """An open tour (list of indices, starting at 0) through all points of the symmetric
    distance matrix ``dist`` (S, S): nearest neighbour, then 2-opt with a free end."""
    n = len(dist)
    order = [0]
    left = np.ones(n, dtype=bool)
    left[0] = False
    while left.any():
        row = np.where(left, dist[order[-1]], np.inf)
        nxt = int(np.argmin(row))
        order.append(nxt)
        left[nxt] = False
    tour = np.asarray(order)
    improved = True
    while improved:
        improved = False
        for i in range(1, n - 1):
            # Reverse tour[i:j+1]: replaces edges (i-1, i) and (j, j+1) by (i-1, j) and (i, j+1);
            # with j the last point there is no (j, j+1) edge (free end).
            a = tour[i - 1]
            b = tour[i]
            js = np.arange(i + 1, n)
            c = tour[js]
            d_next = np.append(tour[js[:-1] + 1], -1)
            old = dist[a, b] + np.where(d_next >= 0, dist[c, np.maximum(d_next, 0)], 0.0)
            new = dist[a, c] + np.where(d_next >= 0, dist[b, np.maximum(d_next, 0)], 0.0)
            gain = old - new
            best = int(np.argmax(gain))
            if gain[best] > 1e-9:
                j = int(js[best])
                tour[i : j + 1] = tour[i : j + 1][::-1].copy()
                improved = True
    return [int(t) for t in tour]


def _grid_path(pred_row: np.ndarray, source: int, target: int) -> np.ndarray:
    """Cell indices from ``source`` to ``target`` along a Dijkstra predecessor row."""
    path = [target]
    while path[-1] != source:
        p = int(pred_row[path[-1]])
        if p < 0:
            raise RuntimeError(f"cell {target} is not reachable from {source}")
        path.append(p)
    return np.asarray(path[::-1])


def _string_pull(world: World, points: np.ndarray, clearance_m: float) -> np.ndarray:
    """Drop corners of a clear polyline (N, 3) while each straight segment stays clear: from
    each kept point, jump to the last point before the first one a clear segment cannot reach."""
    if len(points) <= 2:
        return points
    kept = [0]
    n = len(points)
    while kept[-1] < n - 1:
        i = kept[-1]
        ahead = np.arange(i + 1, min(n, i + 1 + _STRING_PULL_WINDOW))
        ok = world.segment_clear(
            np.broadcast_to(points[i], (len(ahead), 3)), points[ahead], clearance_m
        )
        blocked = np.flatnonzero(~ok)
        j = int(ahead[-1]) if not len(blocked) else int(ahead[max(blocked[0] - 1, 0)])
        kept.append(j)
    return points[kept]


def _resample(polyline: np.ndarray, step_m: float) -> np.ndarray:
    """Cut each segment of ``polyline`` (N, 3) into equal pieces no longer than ``step_m``;
    the vertices are kept, zero-length segments dropped. Returns (K, 3)."""
    out = [polyline[:1]]
    for a, b in itertools.pairwise(polyline):
        length = float(np.linalg.norm(b - a))
        if length <= 1e-12:
            continue
        pieces = max(1, math.ceil(length / step_m - 1e-9))
        t = np.arange(1, pieces + 1)[:, None] / pieces
        out.append(a + t * (b - a))
    return np.concatenate(out)
