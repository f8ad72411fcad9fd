"""The tactical cost of the path planner: the weighing function κ (5) and the heuristic (4).

Paper II-C. A path {r̂_k} through voxel centres costs (3)

    g_k = Σ_{p=1..k} κ(d2(r̂_p, O)) · d2(r̂_p, r̂_{p-1}),

where d2(r̂_p, O) is the distance from the centre of the voxel moved *into* to O, and

    κ(α) = μ8 + 0.5 (1 - μ8) [1 + cos(2π (α - μ6) / (μ7 - μ6))]   for α ∈ [μ6, μ7],
    κ(α) = 1                                                     otherwise,          (5)

so κ is continuous, equals 1 at both ends of the shelter band [μ6, μ7] and has its minimum μ8
at (μ6 + μ7) / 2. Since κ ≥ μ8, the heuristic (4)

    h(r) = μ8 · d2(r, r_target)

never overestimates the cost of an edge and is consistent by the triangle inequality:
h(a) ≤ μ8·|a - b| + h(b) ≤ c(a, b) + h(b).

Traversability: a voxel whose d2 to O (centre to centre) is below the hard clearance plus half
a voxel (the nearest O voxel's half-width) is blocked, so the vehicle's sphere of radius
``PlanningParams.clearance_m`` around a voxel centre stays clear of the faces of O's voxels.
O's own voxels (d2 = 0) are therefore always blocked.
"""

from __future__ import annotations

import math

import numpy as np

from tacflight.params import PlanningParams


def weighing(alpha_m: np.ndarray | float, params: PlanningParams) -> np.ndarray:
    """κ(α) of eq. (5), elementwise. ``alpha_m``: distances to O [m], any shape, may be inf.

    Returns float64 of the same shape, in [μ8, 1].
    """
    alpha = np.asarray(alpha_m, dtype=np.float64)
    mu6, mu7, mu8 = params.shelter_min_m, params.shelter_max_m, params.shelter_cost_min
    out = np.ones_like(alpha)
    band = (alpha >= mu6) & (alpha <= mu7)
    phase = 2.0 * math.pi * (alpha[band] - mu6) / (mu7 - mu6)
    out[band] = mu8 + 0.5 * (1.0 - mu8) * (1.0 + np.cos(phase))
    return out


def weighing_scalar(alpha_m: float, params: PlanningParams) -> float:
    """κ(α) of eq. (5) for one distance [m] (the reference the arrays are tested against)."""
    mu6, mu7, mu8 = params.shelter_min_m, params.shelter_max_m, params.shelter_cost_min
    if mu6 <= alpha_m <= mu7:
        return mu8 + 0.5 * (1.0 - mu8) * (
            1.0 + math.cos(2.0 * math.pi * (alpha_m - mu6) / (mu7 - mu6))
        )
    return 1.0


def heuristic(a_m: np.ndarray, b_m: np.ndarray, params: PlanningParams) -> np.ndarray:
    """h of eq. (4): μ8 · |a - b| [m], for points (..., 3) [m] (broadcast)."""
    diff = np.asarray(a_m, dtype=np.float64) - np.asarray(b_m, dtype=np.float64)
    return params.shelter_cost_min * np.sqrt(np.sum(diff * diff, axis=-1))


def blocking_distance_m(params: PlanningParams, voxel_size_m: float) -> float:
    """d2 [m] (voxel centre to nearest O voxel centre) below which a voxel is blocked:
    the hard clearance plus half a voxel."""
    return params.clearance_m + 0.5 * voxel_size_m


def traversable(distance_m: np.ndarray, params: PlanningParams, voxel_size_m: float) -> np.ndarray:
    """Boolean array, same shape as ``distance_m`` (d2 to O [m]): voxels the vehicle may occupy."""
    return np.asarray(distance_m) >= blocking_distance_m(params, voxel_size_m)


def node_weights(distance_m: np.ndarray, params: PlanningParams, voxel_size_m: float,
                 shelter_m: np.ndarray | None = None) -> np.ndarray:
    """Per-voxel factor of the cost of moving into a voxel: κ(d2) where traversable, +inf where
    blocked. Same shape as ``distance_m``, float64. ``shelter_m``: the distance κ is taken of
    (same shape; the distance to cover, :mod:`tacflight.mapping.cover`), if not ``distance_m``
    itself; blocking always follows ``distance_m``."""
    w = weighing(distance_m if shelter_m is None else shelter_m, params)
    w[~traversable(distance_m, params, voxel_size_m)] = np.inf
    return w
