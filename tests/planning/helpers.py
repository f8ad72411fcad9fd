"""Shared helpers for the planner tests: random maps and an independent Dijkstra oracle."""

from __future__ import annotations

import itertools
import math

import numpy as np
from hypothesis import strategies as st
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from tacflight.mapping import OCCUPIED, VoxelMap
from tacflight.params import MapParams, PlanningParams

VOXEL = 0.2


def empty_map(shape: tuple[int, int, int], voxel: float = VOXEL) -> VoxelMap:
    return VoxelMap(
        MapParams(
            voxel_size_m=voxel,
            bounds_min_m=(0.0, 0.0, 0.0),
            bounds_max_m=tuple(float(s) * voxel for s in shape),
        )
    )


def random_map(rng: np.random.Generator, shape, density: float, voxel: float = VOXEL) -> VoxelMap:
    vm = empty_map(shape, voxel)
    occ = rng.random(shape) < density
    if occ.any():
        vm.set_state(np.argwhere(occ), OCCUPIED)
    return vm


def kappa_reference(alpha: float, p: PlanningParams) -> float:
    """Eq. (5) written out from the paper."""
    mu6, mu7, mu8 = p.shelter_min_m, p.shelter_max_m, p.shelter_cost_min
    if mu6 <= alpha <= mu7:
        return mu8 + 0.5 * (1 - mu8) * (1 + math.cos(2 * math.pi * (alpha - mu6) / (mu7 - mu6)))
    return 1.0


def oracle_costs(vm: VoxelMap, p: PlanningParams, start_ijk) -> np.ndarray:
    """Cost (3) of the cheapest path from ``start_ijk`` to every voxel (nx, ny, nz), by scipy's
    Dijkstra on a graph built here from scratch: 26-neighbour moves into voxels whose d2 is at
    least clearance + half a voxel, each costing κ(d2(head)) · length."""
    shape = vm.shape
    h = vm.voxel_size_m
    dist = vm.distance_grid()
    ok = dist >= p.clearance_m + 0.5 * h
    start = tuple(int(v) for v in start_ijk)
    flat = np.arange(np.prod(shape)).reshape(shape)
    kappa = np.vectorize(lambda a: kappa_reference(float(a), p))(dist)
    rows, cols, vals = [], [], []
    for d in itertools.product((-1, 0, 1), repeat=3):
        if d == (0, 0, 0):
            continue
        src = tuple(slice(max(0, -a), s - max(0, a)) for a, s in zip(d, shape, strict=True))
        dst = tuple(slice(max(0, a), s - max(0, -a)) for a, s in zip(d, shape, strict=True))
        tail_ok = ok.copy()
        tail_ok[start] = True
        valid = tail_ok[src] & ok[dst]
        rows.append(flat[src][valid])
        cols.append(flat[dst][valid])
        vals.append(kappa[dst][valid] * h * math.sqrt(sum(a * a for a in d)))
    n = int(np.prod(shape))
    graph = coo_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    ).tocsr()
    return dijkstra(graph, directed=True, indices=int(flat[start])).reshape(shape)


def free_voxels(vm: VoxelMap, p: PlanningParams) -> np.ndarray:
    """(K, 3) voxels that are traversable."""
    return np.argwhere(vm.distance_grid() >= p.clearance_m + 0.5 * vm.voxel_size_m)


def planning_params(
    mu6: tuple[float, float], width: tuple[float, float], mu8: tuple[float, float],
    radius: tuple[float, float],
) -> st.SearchStrategy[PlanningParams]:
    """PlanningParams with μ6, the band width μ7 - μ6, μ8 and the vehicle radius drawn from the
    given (low, high) ranges."""
    return st.builds(
        lambda a, w, m, r: PlanningParams(
            shelter_min_m=a, shelter_max_m=a + w, shelter_cost_min=m, vehicle_radius_m=r
        ),
        st.floats(*mu6),
        st.floats(*width),
        st.floats(*mu8),
        st.floats(*radius),
    )
