"""From a voxel path to the waypoint sequence {r̂_k} handed to the trajectory planner.

The voxel path of LPA* moves one voxel at a time. Consecutive moves along the same step
(the same Δijk) form a collinear run; only its end points are kept, so a straight corridor
becomes one segment. Pruning exactly collinear runs keeps the path's geometry (the segment
between the kept points passes through the same voxel centres, so its clearance and its cost
(3) are unchanged); nothing is shortcut across a turn, which would cut the shelter-hugging
corners the tactical cost chose. Segments longer than ``max_spacing_m`` are then split evenly
on the same line, so the MPC sees waypoints at most that far apart (paper III: the vehicle is
assumed to fly from r̂_k to r̂_{k+1} in one horizon n_t ΔT).
"""

from __future__ import annotations

import itertools
import math

import numpy as np


def prune_collinear(voxels: np.ndarray) -> np.ndarray:
    """Indices (M,) into a voxel path (N, 3) of the points to keep: the first, the last and
    every point where the step Δijk changes."""
    v = np.asarray(voxels, dtype=np.int64).reshape(-1, 3)
    n = len(v)
    if n <= 2:
        return np.arange(n)
    steps = np.diff(v, axis=0)
    turn = np.any(steps[1:] != steps[:-1], axis=1)
    return np.concatenate([[0], np.flatnonzero(turn) + 1, [n - 1]])


def densify(points_m: np.ndarray, max_spacing_m: float) -> np.ndarray:
    """Split every segment of a polyline (M, 3) [m] longer than ``max_spacing_m`` into equal
    parts no longer than it; 0 returns the points unchanged."""
    p = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    if max_spacing_m <= 0 or len(p) < 2:
        return p.copy()
    out = [p[:1]]
    for a, b in itertools.pairwise(p):
        length = float(np.linalg.norm(b - a))
        parts = max(1, math.ceil(length / max_spacing_m - 1e-9))
        t = (np.arange(1, parts + 1) / parts)[:, None]
        out.append(a + t * (b - a))
    return np.vstack(out)


def waypoints_from_path(
    centres_m: np.ndarray, voxels: np.ndarray, max_spacing_m: float
) -> np.ndarray:
    """The waypoints (K, 3) [m] of a voxel path: voxel centres (N, 3) [m] with voxel indices
    (N, 3); collinear runs pruned, then segments split to at most ``max_spacing_m``."""
    keep = prune_collinear(voxels)
    return densify(np.asarray(centres_m)[keep], max_spacing_m)
