"""The weighing function κ (5), the heuristic (4) and its consistency, traversability."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tacflight.params import PlanningParams
from tacflight.planning import VoxelGraph, heuristic, node_weights, weighing
from tacflight.planning.cost import blocking_distance_m, weighing_scalar

from .helpers import VOXEL, kappa_reference, oracle_costs, planning_params, random_map

params_strategy = planning_params((0.05, 2.0), (0.05, 3.0), (0.0, 0.99), (0.05, 0.3))


@settings(max_examples=60)
@given(p=params_strategy, alpha=st.lists(st.floats(0.0, 8.0), min_size=1, max_size=50))
def test_kappa_is_eq_5(p: PlanningParams, alpha: list[float]) -> None:
    got = weighing(np.array(alpha), p)
    want = np.array([kappa_reference(a, p) for a in alpha])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert [weighing_scalar(a, p) for a in alpha] == pytest.approx(want.tolist(), abs=1e-12)
    assert np.all(got >= p.shelter_cost_min - 1e-12) and np.all(got <= 1.0 + 1e-12)


@settings(max_examples=30)
@given(p=params_strategy)
def test_kappa_landmarks(p: PlanningParams) -> None:
    mu6, mu7, mu8 = p.shelter_min_m, p.shelter_max_m, p.shelter_cost_min
    k = weighing(np.array([0.0, mu6, 0.5 * (mu6 + mu7), mu7, mu7 + 1.0, np.inf]), p)
    np.testing.assert_allclose(k, [1.0, 1.0, mu8, 1.0, 1.0, 1.0], atol=1e-12)
    # Continuous at the ends of the band, minimum at its middle.
    eps = 1e-7 * (mu7 - mu6)
    near = weighing(np.array([mu6 - eps, mu6 + eps, mu7 - eps, mu7 + eps]), p)
    np.testing.assert_allclose(near, 1.0, atol=1e-9)
    grid = np.linspace(0, mu7 + 1, 2001)
    assert weighing(grid, p).min() >= mu8 - 1e-12


def test_heuristic_is_eq_4() -> None:
    p = PlanningParams(shelter_cost_min=0.3)
    a = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 2.0]])
    b = np.array([3.0, 4.0, 0.0])
    np.testing.assert_allclose(heuristic(a, b, p), 0.3 * np.array([5.0, math.sqrt(12.0)]))


@settings(max_examples=15)
@given(p=params_strategy, seed=st.integers(0, 2**31))
def test_heuristic_is_consistent_and_admissible_on_the_graph(p: PlanningParams, seed: int) -> None:
    rng = np.random.default_rng(seed)
    vm = random_map(rng, (9, 8, 5), 0.08)
    graph = VoxelGraph(vm.grid, p)
    graph.update(vm.distance_grid())
    # Consistency, both edge directions: h(x) <= c(x, y) + h(y) towards any target vertex.
    inside = np.argwhere(np.ones(vm.shape, dtype=bool))
    verts = graph.vertex_of_ijk(inside)
    target = int(verts[rng.integers(len(verts))])
    for x in verts[rng.choice(len(verts), 40, replace=False)].tolist():
        hx = graph.heuristic(x, target)
        for off, length in graph.neighbours:
            y = x + off
            if graph.weight[y] == math.inf or graph.ijk_of_vertex(np.array([y]))[0].min() < 0:
                continue
            assert hx <= graph.weight[y] * length + graph.heuristic(y, target) + 1e-12
            if graph.weight[x] != math.inf:
                assert graph.heuristic(y, target) <= graph.weight[x] * length + hx + 1e-12
    # Admissibility: never above the true cost (3) of reaching the target.
    start = inside[rng.integers(len(inside))]
    costs = oracle_costs(vm, p, start)
    centres = vm.grid.center_of(inside)
    h = heuristic(centres, vm.grid.center_of(start[None])[0], p)
    finite = np.isfinite(costs.reshape(-1))
    assert np.all(h[finite] <= costs.reshape(-1)[finite] + 1e-9)


def test_clearance_blocks_voxels_near_obstacles() -> None:
    p = PlanningParams(vehicle_radius_m=0.25, clearance_margin_m=0.05)
    threshold = blocking_distance_m(p, VOXEL)
    assert threshold == pytest.approx(0.25 + 0.05 + 0.1)
    d = np.array([0.0, 0.2, 0.39, 0.4, 0.41, np.inf])
    w = node_weights(d, p, VOXEL)
    assert np.isinf(w[:3]).all() and np.isfinite(w[3:]).all()


def test_shelter_min_can_harden_the_clearance() -> None:
    soft = PlanningParams(vehicle_radius_m=0.2, shelter_min_m=0.6, shelter_max_m=2.0)
    hard = PlanningParams(
        vehicle_radius_m=0.2, shelter_min_m=0.6, shelter_max_m=2.0, shelter_min_is_hard=True
    )
    assert soft.clearance_m == pytest.approx(0.2)
    assert hard.clearance_m == pytest.approx(0.6)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"shelter_min_m": 1.0, "shelter_max_m": 0.5}, "planning.shelter_max_m"),
        ({"shelter_cost_min": 1.0}, "planning.shelter_cost_min"),
        ({"vehicle_radius_m": 0.0}, "planning.vehicle_radius_m"),
        ({"max_expansions": 0}, "planning.max_expansions"),
        ({"max_waypoint_spacing_m": -1.0}, "planning.max_waypoint_spacing_m"),
    ],
)
def test_bad_planning_params_name_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        PlanningParams(**kwargs)
