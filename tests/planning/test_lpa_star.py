"""LPA* against A* and an independent Dijkstra, on random maps and through map changes."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from tacflight.mapping import FREE, OCCUPIED
from tacflight.params import PlanningParams
from tacflight.planning import (
    GoalUnreachable,
    LpaStarPlanner,
    PlanTimeout,
    StartOccupied,
    VoxelGraph,
    astar_plan,
)

from .helpers import VOXEL, empty_map, free_voxels, oracle_costs, planning_params, random_map

REL = 1e-9

params_strategy = planning_params((0.1, 1.0), (0.2, 2.0), (0.05, 0.99), (0.05, 0.2))


def centre(vm, ijk) -> np.ndarray:
    return vm.grid.center_of(np.asarray(ijk)[None])[0]


def check_path(vm, planner: LpaStarPlanner, plan, start_ijk, goal_ijk) -> None:
    """The plan is a chain of 26-neighbours from start to goal through traversable voxels, its
    cost is (3) along it, and its waypoints lie on it."""
    vox = plan.voxels
    assert tuple(vox[0]) == tuple(start_ijk) and tuple(vox[-1]) == tuple(goal_ijk)
    steps = np.abs(np.diff(vox, axis=0))
    assert np.all(steps.max(axis=1) == 1)
    d = vm.distance_grid()
    p = planner.params
    assert np.all(d[tuple(vox[1:].T)] >= p.clearance_m + 0.5 * VOXEL)
    from .helpers import kappa_reference

    cost = sum(
        kappa_reference(float(d[tuple(b)]), p) * VOXEL * math.sqrt(float(np.sum((b - a) ** 2)))
        for a, b in itertools.pairwise(vox)
    )
    assert plan.cost == pytest.approx(cost, rel=REL, abs=1e-12)
    wp = plan.waypoints_enu_m
    np.testing.assert_allclose(wp[0], centre(vm, start_ijk))
    np.testing.assert_allclose(wp[-1], centre(vm, goal_ijk))
    if p.max_waypoint_spacing_m > 0:
        assert np.all(
            np.linalg.norm(np.diff(wp, axis=0), axis=1) <= p.max_waypoint_spacing_m + 1e-9
        )
    # Every waypoint lies on the polyline through the voxel centres.
    c = vm.grid.center_of(vox)
    if len(c) == 1:
        np.testing.assert_allclose(wp, c)
        return
    for w in wp:
        a, b = c[:-1], c[1:]
        t = np.clip(
            np.einsum("ij,ij->i", w - a, b - a)
            / np.maximum(np.einsum("ij,ij->i", b - a, b - a), 1e-12),
            0,
            1,
        )
        assert np.min(np.linalg.norm(a + t[:, None] * (b - a) - w, axis=1)) < 1e-9


def pick(rng, vm, p, n=2):
    free = free_voxels(vm, p)
    if len(free) < n:
        return None
    return free[rng.choice(len(free), n, replace=False)]


@settings(max_examples=30)
@given(
    seed=st.integers(0, 2**31),
    shape=st.tuples(st.integers(3, 14), st.integers(3, 12), st.integers(2, 7)),
    density=st.floats(0.0, 0.2),
    p=params_strategy,
)
def test_cost_equals_astar_and_dijkstra_on_random_maps(seed, shape, density, p) -> None:
    rng = np.random.default_rng(seed)
    vm = random_map(rng, shape, density)
    ends = pick(rng, vm, p)
    if ends is None:
        return
    s, t = ends
    planner = LpaStarPlanner(vm.grid, p)
    planner.update_from_map(vm)
    truth = oracle_costs(vm, p, s)[tuple(t)]
    if not np.isfinite(truth):
        with pytest.raises(GoalUnreachable):
            planner.plan(centre(vm, s), centre(vm, t))
        with pytest.raises(GoalUnreachable):
            astar_plan(planner.graph, centre(vm, s), centre(vm, t))
        return
    plan = planner.plan(centre(vm, s), centre(vm, t))
    base = astar_plan(planner.graph, centre(vm, s), centre(vm, t))
    event("compared a path")
    assert plan.cost == pytest.approx(truth, rel=REL)
    assert base.cost == pytest.approx(truth, rel=REL)
    check_path(vm, planner, plan, s, t)


@settings(max_examples=25)
@given(
    seed=st.integers(0, 2**31),
    shape=st.tuples(st.integers(6, 14), st.integers(5, 12), st.integers(3, 6)),
    density=st.floats(0.0, 0.12),
    p=params_strategy,
    n_changes=st.integers(1, 8),
)
def test_incremental_replans_match_fresh_search_through_map_changes(
    seed, shape, density, p, n_changes
) -> None:
    rng = np.random.default_rng(seed)
    vm = random_map(rng, shape, density)
    ends = pick(rng, vm, p)
    if ends is None:
        return
    s, t = ends
    planner = LpaStarPlanner(vm.grid, p)
    planner.update_from_map(vm)
    position = centre(vm, s)
    goal = centre(vm, t)
    for _ in range(n_changes):
        # The vehicle moves a few voxels along its path (D* Lite's k_m) ...
        try:
            plan = planner.plan(position, goal)
            position = plan.waypoints_enu_m[min(1, len(plan.waypoints_enu_m) - 1)]
            s = vm.grid.index_of(position[None])[0]
        except GoalUnreachable:
            pass
        # ... and the map changes: a cluster of new obstacles, some removed, some freed.
        c = rng.integers(0, shape)
        cluster = np.clip(
            c + rng.integers(-1, 2, size=(rng.integers(1, 6), 3)), 0, np.array(shape) - 1
        )
        cluster = cluster[np.any(cluster != s, axis=1)]
        state = OCCUPIED if rng.random() < 0.7 else FREE
        update = vm.set_state(cluster, state) if len(cluster) else None
        if update is not None:
            planner.update_from_map(vm, update)
        if vm.state[tuple(s)] == OCCUPIED:
            with pytest.raises(StartOccupied):
                planner.plan(position, goal)
            return
        truth = oracle_costs(vm, p, s)[tuple(t)]
        d_goal = vm.distance_grid()[tuple(t)]
        if d_goal < p.clearance_m + 0.5 * VOXEL or not np.isfinite(truth):
            with pytest.raises(GoalUnreachable):
                planner.plan(position, goal)
            with pytest.raises(GoalUnreachable):
                astar_plan(planner.graph, position, goal)
            continue
        plan = planner.plan(position, goal)
        base = astar_plan(planner.graph, position, goal)
        event("compared a replan")
        assert plan.cost == pytest.approx(truth, rel=REL)
        assert base.cost == pytest.approx(plan.cost, rel=REL)
        check_path(vm, planner, plan, s, t)
    # The incremental weights equal a graph built from the final map in one go.
    fresh = VoxelGraph(vm.grid, p)
    fresh.update(vm.distance_grid())
    np.testing.assert_array_equal(fresh.weight_np, planner.graph.weight_np)


def test_repair_is_cheaper_than_a_new_search() -> None:
    rng = np.random.default_rng(7)
    vm = random_map(rng, (40, 30, 8), 0.02)
    p = PlanningParams(vehicle_radius_m=0.1)
    planner = LpaStarPlanner(vm.grid, p)
    planner.update_from_map(vm)
    start, goal = np.array([0.3, 0.3, 0.7]), np.array([7.7, 5.7, 0.9])
    first = planner.plan(start, goal)
    # A far-away obstacle off the path: nothing, or little, to re-expand.
    update = vm.set_state(np.array([[39, 0, 7]]), OCCUPIED)
    planner.update_from_map(vm, update)
    again = planner.plan(start, goal)
    assert again.expansions < first.expansions / 10
    # Same start and goal, nothing changed: no work at all.
    assert planner.plan(start, goal).expansions == 0


def test_neighbour_groups_partition_the_neighbours_by_length() -> None:
    graph = VoxelGraph(empty_map((4, 3, 3)).grid, PlanningParams())
    lengths = [length for length, _ in graph.neighbour_groups]
    assert lengths == sorted(set(graph.lengths_m.tolist())) and len(lengths) == 3
    grouped = sorted((off, length) for length, offs in graph.neighbour_groups for off in offs)
    assert grouped == sorted(graph.neighbours)
    assert [len(offs) for _, offs in graph.neighbour_groups] == [6, 12, 8]


def test_heuristic_memo_is_the_heuristic_to_the_current_start() -> None:
    """The memo the search keeps of h(x) = μ8 |x - start| holds exactly that for the vertices
    it has set (and nothing else) while the vehicle moves and the goal changes."""
    rng = np.random.default_rng(3)
    vm = random_map(rng, (24, 18, 6), 0.03)
    p = PlanningParams(vehicle_radius_m=0.1)
    planner = LpaStarPlanner(vm.grid, p)
    planner.update_from_map(vm)
    graph = planner.graph
    ends = pick(rng, vm, p, n=3)
    position, goals = centre(vm, ends[0]), [centre(vm, ends[1]), centre(vm, ends[2])]
    checked = 0
    for step in range(6):
        try:
            plan = planner.plan(position, goals[step // 3])
        except GoalUnreachable:
            continue
        position = plan.waypoints_enu_m[min(1, len(plan.waypoints_enu_m) - 1)]
        memo = np.asarray(planner._h_np)
        s = planner._start
        assert planner._h_start == s
        set_ids = np.flatnonzero(memo >= 0.0)
        assert sorted(planner._h_set) == set_ids.tolist()
        assert np.all(memo[memo < 0.0] == -1.0)
        for x in set_ids[:: max(1, set_ids.size // 200)].tolist():
            assert memo[x] == graph.heuristic(int(x), s)
        checked += 1
    assert checked >= 2


def test_start_in_obstacle_or_outside_raises_start_occupied() -> None:
    vm = empty_map((10, 10, 5))
    vm.set_state(np.array([[2, 2, 2]]), OCCUPIED)
    planner = LpaStarPlanner(vm.grid, PlanningParams())
    planner.update_from_map(vm)
    goal = centre(vm, (8, 8, 2))
    with pytest.raises(StartOccupied):
        planner.plan(centre(vm, (2, 2, 2)), goal)
    with pytest.raises(StartOccupied):
        planner.plan(np.array([-1.0, 0.5, 0.5]), goal)
    with pytest.raises(StartOccupied):
        astar_plan(planner.graph, centre(vm, (2, 2, 2)), goal)


def test_start_inside_the_clearance_band_may_leave_it() -> None:
    vm = empty_map((10, 10, 5))
    vm.set_state(np.array([[2, 2, 2]]), OCCUPIED)
    p = PlanningParams(vehicle_radius_m=0.25)
    planner = LpaStarPlanner(vm.grid, p)
    planner.update_from_map(vm)
    start = centre(vm, (3, 2, 2))  # 0.2 m from O: blocked, but not in O
    assert planner.graph.blocked(int(planner.graph.vertex_of_point(start)))
    plan = planner.plan(start, centre(vm, (8, 8, 2)))
    base = astar_plan(planner.graph, start, centre(vm, (8, 8, 2)))
    assert plan.cost == pytest.approx(base.cost, rel=REL)


def test_unreachable_goals_raise_goal_unreachable() -> None:
    vm = empty_map((12, 12, 10))
    shell = np.argwhere(np.ones((5, 5, 5), dtype=bool)) + 4
    inner = np.all((shell > 4) & (shell < 8), axis=1)
    vm.set_state(shell[~inner], OCCUPIED)  # a closed box of O around (6, 6, 6)
    vm.set_state(np.array([[1, 10, 1]]), OCCUPIED)
    p = PlanningParams(vehicle_radius_m=0.05)
    planner = LpaStarPlanner(vm.grid, p)
    planner.update_from_map(vm)
    start = centre(vm, (1, 1, 1))
    sealed = centre(vm, (6, 6, 6))
    assert not planner.graph.blocked(int(planner.graph.vertex_of_point(sealed)))
    with pytest.raises(GoalUnreachable):  # in O
        planner.plan(start, centre(vm, (1, 10, 1)))
    with pytest.raises(GoalUnreachable):  # outside V
        planner.plan(start, np.array([0.5, 0.5, 9.0]))
    with pytest.raises(GoalUnreachable):  # sealed off
        planner.plan(start, sealed)
    with pytest.raises(GoalUnreachable):
        astar_plan(planner.graph, start, sealed)
    # The planner still works for a reachable goal afterwards.
    plan = planner.plan(start, centre(vm, (10, 10, 8)))
    assert plan.cost == pytest.approx(
        astar_plan(planner.graph, start, centre(vm, (10, 10, 8))).cost, rel=REL
    )


def test_goal_within_clearance_is_unreachable() -> None:
    vm = empty_map((10, 10, 5))
    vm.set_state(np.array([[5, 5, 2]]), OCCUPIED)
    planner = LpaStarPlanner(vm.grid, PlanningParams(vehicle_radius_m=0.25))
    planner.update_from_map(vm)
    with pytest.raises(GoalUnreachable):
        planner.plan(centre(vm, (0, 0, 2)), centre(vm, (6, 5, 2)))


def test_expansion_budget_and_deadline_raise_plan_timeout_and_resume() -> None:
    vm = random_map(np.random.default_rng(1), (30, 30, 6), 0.03)
    p = PlanningParams(vehicle_radius_m=0.1)
    planner = LpaStarPlanner(vm.grid, p)
    planner.update_from_map(vm)
    start, goal = np.array([0.3, 0.3, 0.5]), np.array([5.7, 5.7, 0.7])
    with pytest.raises(PlanTimeout) as info:
        planner.plan(start, goal, max_expansions=50)
    assert info.value.expansions == 50
    with pytest.raises(PlanTimeout):
        astar_plan(planner.graph, start, goal, max_expansions=50)
    # An injected clock: each read advances 1 s, the deadline is 2 s away.
    ticks = iter(range(10**6))
    with pytest.raises(PlanTimeout):
        planner.plan(start, goal, deadline_s=2.0, clock=lambda: float(next(ticks)))
    # The search keeps its state: the next call finishes it, with A*'s cost.
    plan = planner.plan(start, goal)
    assert plan.cost == pytest.approx(astar_plan(planner.graph, start, goal).cost, rel=REL)
    fresh = LpaStarPlanner(vm.grid, p)
    fresh.update_from_map(vm)
    assert plan.expansions < fresh.plan(start, goal).expansions


def test_new_goal_starts_a_new_search() -> None:
    vm = random_map(np.random.default_rng(2), (16, 16, 5), 0.05)
    p = PlanningParams(vehicle_radius_m=0.1)
    planner = LpaStarPlanner(vm.grid, p)
    planner.update_from_map(vm)
    ends = pick(np.random.default_rng(3), vm, p, 3)
    a, b, c = (centre(vm, e) for e in ends)
    for goal in (b, c, b):
        try:
            plan = planner.plan(a, goal)
        except GoalUnreachable:
            with pytest.raises(GoalUnreachable):
                astar_plan(planner.graph, a, goal)
            continue
        assert plan.cost == pytest.approx(astar_plan(planner.graph, a, goal).cost, rel=REL)


def test_tactical_cost_pulls_the_path_towards_obstacles() -> None:
    # A wall along y = 0 at one side of an open room: with a small μ8 the path from one end to
    # the other runs in the shelter band near the wall, with μ8 near 1 it runs straight.
    vm = empty_map((30, 15, 3))
    wall = np.argwhere(np.ones((30, 1, 3), dtype=bool))
    vm.set_state(wall, OCCUPIED)
    start, goal = centre(vm, (1, 12, 1)), centre(vm, (28, 12, 1))
    mean_d = {}
    for mu8 in (0.2, 0.99):
        p = PlanningParams(
            vehicle_radius_m=0.2, shelter_min_m=0.4, shelter_max_m=2.0, shelter_cost_min=mu8
        )
        planner = LpaStarPlanner(vm.grid, p)
        planner.update_from_map(vm)
        plan = planner.plan(start, goal)
        d = vm.distance_grid()[tuple(plan.voxels.T)]
        mean_d[mu8] = float(d.mean())
    assert mean_d[0.2] < 1.6 < mean_d[0.99]


@pytest.mark.parametrize("seed", [17, 20, 22, 30])
def test_replans_along_a_wall_at_the_shelter_distance(seed: int) -> None:
    # A path parallel to a wall at (μ6 + μ7) / 2 runs where κ = μ8: the heuristic is exact,
    # f is constant along the path and its vertices tie with the vehicle's key up to rounding.
    # LPA* must expand those ties, not stop on them (a regression: it returned a too-cheap g
    # and a path it could not trace, or a worse path than A*).
    rng = np.random.default_rng(seed)
    vm = empty_map((60, 20, 6))
    vm.set_state(np.argwhere(np.ones((60, 1, 6), dtype=bool)), OCCUPIED)
    p = PlanningParams(
        vehicle_radius_m=0.1, shelter_min_m=0.4, shelter_max_m=2.0, shelter_cost_min=0.3
    )
    planner = LpaStarPlanner(vm.grid, p)
    planner.update_from_map(vm)
    goal = centre(vm, (58, 6, 3))
    position = centre(vm, (1, 6 + int(rng.integers(-2, 3)), 3))
    for _ in range(25):
        cell = rng.integers([0, 8, 0], [60, 20, 6])
        planner.update_from_map(vm, vm.set_state(cell[None], OCCUPIED))
        try:
            base = astar_plan(planner.graph, position, goal)
        except GoalUnreachable:
            with pytest.raises(GoalUnreachable):
                planner.plan(position, goal)
            continue
        plan = planner.plan(position, goal)
        assert plan.cost == pytest.approx(base.cost, rel=REL)
        position = np.clip(position + rng.uniform(-0.3, 0.3, 3), 0.1, [11.9, 3.9, 1.1])
        if vm.distance_grid()[tuple(vm.grid.index_of(position[None])[0])] == 0:
            position = base.waypoints_enu_m[0]


def test_traversable_grid_is_the_cost_modules_mask() -> None:
    from tacflight.planning import traversable

    vm = random_map(np.random.default_rng(4), (12, 10, 6), 0.05)
    p = PlanningParams(vehicle_radius_m=0.2)
    graph = VoxelGraph(vm.grid, p)
    graph.update(vm.distance_grid())
    full = traversable(vm.distance_grid(), p, vm.voxel_size_m)
    np.testing.assert_array_equal(graph.traversable_grid(), full)
    lo, hi = np.array([0, 3, 2]), np.array([5, 10, 4])
    np.testing.assert_array_equal(graph.traversable_grid(lo, hi), full[0:5, 3:10, 2:4])


def test_a_block_transform_weighs_the_box_as_the_transformed_grid_does() -> None:
    """``VoxelGraph.update(..., block=f)`` applies f to the recomputed box only: the weights
    equal those of the grid transformed whole, through map changes in a corner and in the
    middle (a transform that depends on where the box lies, as the guidance's band does)."""
    rng = np.random.default_rng(9)
    vm = random_map(rng, (16, 12, 8), 0.04)
    p = PlanningParams(vehicle_radius_m=0.2)
    lowered = rng.random(vm.shape) < 0.2  # voxels the transform pulls below the clearance

    def f(d: np.ndarray, sl: tuple[slice, ...]) -> np.ndarray:
        out = np.maximum(d - 0.1, 1e-3)
        out[d == 0.0] = 0.0
        return np.where(lowered[sl], np.minimum(out, 1e-3), out)

    whole = tuple(slice(0, n) for n in vm.shape)
    boxed, reference = VoxelGraph(vm.grid, p), VoxelGraph(vm.grid, p)
    boxed.update(vm.distance_grid(), None, block=f)
    reference.update(f(vm.distance_grid(), whole))
    for ijk in ([1, 1, 1], [8, 6, 4]):
        before = vm.state == OCCUPIED
        vm.set_state(np.array([ijk]), OCCUPIED)
        changed = np.flatnonzero(before != (vm.state == OCCUPIED))
        a = boxed.update(vm.distance_grid(), changed, block=f)
        b = reference.update(f(vm.distance_grid(), whole), changed)
        assert a.size > 0
        np.testing.assert_array_equal(np.sort(a), np.sort(b))
        np.testing.assert_array_equal(boxed.weight_np, reference.weight_np)


def test_planning_bench_runs_on_the_test_room() -> None:
    import argparse

    import sitl.bench.planning as bench

    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    result = bench.run(
        parser.parse_args(
            ["--world", "test_room", "--frames", "12", "--width", "64", "--height", "48"]
        )
    )
    assert result["replans"] + result["unreachable"] == 12
    assert result["replans"] > 0
    assert result["cost_mismatches"] == 0
    assert result["speedup"] == pytest.approx(result["astar_median_ms"] / result["lpa_median_ms"])
