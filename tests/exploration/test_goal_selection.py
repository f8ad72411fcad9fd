"""Algorithm 1 and eq. (1): goal selection on hand-built partitions and maps."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tacflight.exploration import (
    GoalSelector,
    Partition,
    ViewCone,
    choose_partition,
    find_viewpoint,
    goal_in_partition,
    goal_selection,
    is_covered,
    proximal_index,
    reachable_mask,
    sufficiently_unexplored,
)
from tacflight.exploration.goal_selection import (
    ARRIVED_M,
    MAX_MISSED_ATTEMPTS,
    blend_point,
    first_in_sight,
    line_of_sight,
    unexplored_floor,
    visible_unexplored,
)
from tacflight.mapping import FREE, OCCUPIED, VoxelMap
from tacflight.params import ExplorationParams, MapParams, PlanningParams
from tacflight.planning import traversable

VOXEL = 0.25


def row_partition(explored: list[int], edge: int = 4) -> Partition:
    """Boxes of edge³ voxels in a row along x, with the given explored counts."""
    n = len(explored)
    lo = np.array([[edge * i, 0, 0] for i in range(n)])
    hi = lo + edge
    total = np.full(n, edge**3)
    return Partition(
        lo=lo,
        hi=hi,
        total=total,
        explored=np.asarray(explored),
        occupied=np.zeros(n, dtype=np.int64),
        depth=np.ones(n, dtype=np.int64),
        origin_m=np.zeros(3),
        voxel_size_m=VOXEL,
    )


# Row of 4 boxes (1 m each): box 0 explored (the vehicle is there), box 1 half explored
# (P_prox when moving +x), box 2 nearly explored, box 3 unexplored (P_max).
EXPLORED = [64, 32, 60, 0]
POSITION = np.array([0.5, 0.5, 0.5])
AHEAD = np.array([1.0, 0.0, 0.0])


@pytest.mark.parametrize(("mu2", "expected", "contained"), [(0.0, 3, True), (1.0, 1, True)])
def test_mu2_extremes_pick_max_and_proximal(mu2: float, expected: int, contained: bool) -> None:
    part = row_partition(EXPLORED)
    params = ExplorationParams(proximity_weight=mu2)
    got = choose_partition(part, np.ones(4, dtype=bool), params, POSITION, AHEAD)
    assert got is not None
    index, i_prox, i_max, x, inside = got
    assert (i_prox, i_max) == (1, 3)
    assert index == expected and inside == contained
    np.testing.assert_allclose(x, part.barycenters_m[expected])


def test_mu2_between_takes_the_partition_holding_the_blend_point() -> None:
    # x = 0.5 * 1.5 + 0.5 * 3.5 = 2.5 m lies in box 2, which is sufficiently unexplored
    # (60 / 64 = 0.94 explored <= μ1 = 0.97).
    part = row_partition(EXPLORED)
    params = ExplorationParams(proximity_weight=0.5)
    index, _, _, x, inside = choose_partition(part, np.ones(4, bool), params, POSITION, AHEAD)
    assert x[0] == pytest.approx(2.5)
    assert (index, inside) == (2, True)


@pytest.mark.parametrize(("mu2", "expected"), [(0.6, 1), (0.4, 3)])
def test_blend_point_in_an_explored_partition_falls_back_to_the_nearest_candidate(
    mu2: float, expected: int
) -> None:
    # Box 2 fully explored: not a candidate. x = 2.3 m (μ2 = 0.6) is nearer box 1's barycenter
    # (1.5) than box 3's (3.5); x = 2.7 m (μ2 = 0.4) the other way round.
    part = row_partition([64, 32, 64, 0])
    params = ExplorationParams(proximity_weight=mu2)
    index, _, _, x, inside = choose_partition(part, np.ones(4, bool), params, POSITION, AHEAD)
    assert not inside
    assert index == expected
    assert x[0] == pytest.approx(mu2 * 1.5 + (1 - mu2) * 3.5)


@pytest.mark.parametrize(("fraction", "expected"), [(1.0, 3), (0.8, 3), (0.5, 2), (0.2, 1)])
def test_max_tie_fraction_takes_the_nearest_of_the_nearly_largest(fraction: float,
                                                                  expected: int) -> None:
    # Unexplored 0, 14, 34, 44 in boxes 1.5, 2.5 and 3.5 m ahead of a vehicle in box 0: the
    # most is box 3's 44; at 0.5, box 2's 34 (>= 22) ties with it and is nearer; at 0.2, box
    # 1's 14 (>= 8.8) too. The paper's rule (1) takes box 3.
    part = row_partition([64, 50, 30, 20])
    params = ExplorationParams(proximity_weight=0.0, max_tie_fraction=fraction)
    index, _, i_max, _, _ = choose_partition(part, np.ones(4, bool), params, POSITION, AHEAD)
    assert i_max == index == expected


@pytest.mark.parametrize(("voxels", "fraction", "expected"),
                         [(0, 1.0, 3), (9, 1.0, 3), (10, 1.0, 2), (30, 1.0, 1), (10, 0.2, 1)])
def test_max_tie_voxels_takes_the_nearest_within_a_count_of_the_largest(
        voxels: int, fraction: float, expected: int) -> None:
    # Unexplored 14, 34, 44 as above: box 2 is 10 short of the most, box 1 30 short. Either
    # rule makes a tie: 10 voxels with a fraction of 0.2 ties box 1 as well.
    part = row_partition([64, 50, 30, 20])
    params = ExplorationParams(proximity_weight=0.0, max_tie_fraction=fraction,
                               max_tie_voxels=voxels)
    index, _, i_max, _, _ = choose_partition(part, np.ones(4, bool), params, POSITION, AHEAD)
    assert i_max == index == expected


def test_inaccessible_partitions_are_never_goals() -> None:
    part = row_partition(EXPLORED)
    accessible = np.array([True, True, True, False])
    params = ExplorationParams(proximity_weight=0.0)
    index, _, i_max, _, _ = choose_partition(part, accessible, params, POSITION, AHEAD)
    # P_max among the accessible ones is box 1 (32 unexplored) over box 2 (4).
    assert i_max == 1 and index == 1
    assert choose_partition(part, np.zeros(4, bool), params, POSITION, AHEAD) is None


def test_proximal_follows_the_direction_of_motion() -> None:
    part = row_partition([32, 64, 32])  # vehicle in the middle box, candidates either side
    position = part.barycenters_m[1]
    mask = sufficiently_unexplored(part, ExplorationParams())
    bary = part.barycenters_m
    assert proximal_index(bary, mask, position, np.array([1.0, 0, 0]), 1.0) == 2
    assert proximal_index(bary, mask, position, np.array([-1.0, 0, 0]), 1.0) == 0
    # No direction, or no weight on it: the nearest (a tie here, so the lower index).
    assert proximal_index(bary, mask, position, np.zeros(3), 1.0) == 0
    assert proximal_index(bary, mask, position, np.array([1.0, 0, 0]), 0.0) == 0


def test_proximal_ranks_distance_against_angle() -> None:
    # A candidate 2 m straight ahead against one 1.2 m abeam: with w = 1 abeam counts double
    # (2.4 m), so ahead wins; with w = 0.5 (1.8 m) abeam wins.
    bary = np.array([[2.0, 0.0, 0.0], [0.0, 1.2, 0.0]])
    mask = np.ones(2, dtype=bool)
    assert proximal_index(bary, mask, np.zeros(3), np.array([1.0, 0, 0]), 1.0) == 0
    assert proximal_index(bary, mask, np.zeros(3), np.array([1.0, 0, 0]), 0.5) == 1


def test_blend_point_is_eq_1() -> None:
    a, b = np.array([1.0, 2.0, 3.0]), np.array([5.0, -2.0, 0.0])
    for mu2 in (0.0, 0.25, 1.0):
        np.testing.assert_allclose(blend_point(a, b, mu2), mu2 * a + (1 - mu2) * b)


def test_coverage_ignores_inaccessible_partitions() -> None:
    part = row_partition([64, 63, 0])
    params = ExplorationParams(coverage_ratio=0.97)
    assert not is_covered(part, np.ones(3, bool), params)
    assert is_covered(part, np.array([True, True, False]), params)


def test_a_partition_with_fewer_unexplored_voxels_than_the_floor_is_no_goal() -> None:
    # Boxes of 8^3 = 512 voxels: 20, 40 and 300 unexplored; the ratio alone (0.03 of 512 =
    # 15.4) makes all three sufficiently unexplored.
    part = row_partition([492, 472, 212], edge=8)
    assert sufficiently_unexplored(part, ExplorationParams()).tolist() == [True, True, True]
    params = ExplorationParams(min_unexplored_voxels=40)
    assert sufficiently_unexplored(part, params).tolist() == [False, True, True]
    # The greedy choice from box 0 skips it for the nearest one at the floor or above.
    greedy = ExplorationParams(proximity_weight=1.0, min_unexplored_voxels=40)
    position = part.barycenters_m[0]
    index, _, _, _, _ = choose_partition(part, np.ones(3, bool), greedy, position, np.zeros(3))
    assert index == 1
    # Only box 0 accessible: covered with the floor, not without it.
    only_first = np.array([True, False, False])
    assert is_covered(part, only_first, params)
    assert not is_covered(part, only_first, ExplorationParams())
    with pytest.raises(ValueError, match="exploration.min_unexplored_voxels"):
        ExplorationParams(min_unexplored_voxels=-1)


def test_the_floor_scales_down_with_a_small_partition() -> None:
    # A 4^3 box (64 voxels) with 10 unexplored beside an 8^3 box (512) with 40 unexplored: a
    # floor of 50 at most 1/8 of a partition's voxels asks 8 of the small box (a goal) and 50
    # of the large one (no goal); the count alone asks 50 of both.
    part = Partition(lo=np.array([[0, 0, 0], [4, 0, 0]]), hi=np.array([[4, 4, 4], [12, 8, 8]]),
                     total=np.array([64, 512]), explored=np.array([54, 472]),
                     occupied=np.zeros(2, dtype=np.int64), depth=np.ones(2, dtype=np.int64),
                     origin_m=np.zeros(3), voxel_size_m=VOXEL)
    scaled = ExplorationParams(min_unexplored_voxels=50, min_unexplored_fraction=0.125)
    np.testing.assert_allclose(unexplored_floor(part, scaled), [8.0, 50.0])
    assert sufficiently_unexplored(part, scaled).tolist() == [True, False]
    count = ExplorationParams(min_unexplored_voxels=50)
    assert sufficiently_unexplored(part, count).tolist() == [False, False]
    assert not is_covered(part, np.ones(2, bool), scaled)
    assert is_covered(part, np.ones(2, bool), count)
    for bad in (0.0, -0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="exploration.min_unexplored_fraction"):
            ExplorationParams(min_unexplored_fraction=bad)


# --------------------------------------------------------------------------------------------
# On a real map
# --------------------------------------------------------------------------------------------


def octant_map() -> tuple[VoxelMap, np.ndarray]:
    """A 4 m cube of 0.25 m voxels whose partition is its 8 octants (μ4, μ5 never met).

    Octant (0,0,0) holds the vehicle and is explored; (1,0,0) has 112 unexplored voxels,
    (0,1,0) 312, (1,1,1) 512 (all); the others are explored.
    """
    vm = VoxelMap(MapParams(voxel_size_m=VOXEL, bounds_min_m=(0, 0, 0), bounds_max_m=(4, 4, 4)))
    explored = np.ones(vm.shape, dtype=bool)
    explored[8:, 8:, 8:] = False
    block = np.zeros((8, 8, 8), dtype=bool)
    block.reshape(-1)[400:] = True  # 112 unexplored in (1, 0, 0)
    explored[8:, :8, :8] &= ~block
    block = np.zeros((8, 8, 8), dtype=bool)
    block.reshape(-1)[200:] = True  # 312 unexplored in (0, 1, 0)
    explored[:8, 8:, :8] &= ~block
    vm.set_state(np.argwhere(explored), FREE)
    return vm, explored


OCTANT_PARAMS = {"split_min_explored_voxels": 10**6, "split_min_occupied_ratio": 0.99}


@pytest.mark.parametrize(
    ("mu2", "direction", "octant"),
    [
        (0.0, (1, 0, 0), (1, 1, 1)),  # P_max
        (1.0, (1, 0, 0), (1, 0, 0)),  # P_prox ahead
        (1.0, (-1, 0, 0), (0, 1, 0)),  # P_prox when flying away from (1, 0, 0)
        (0.6, (1, 0, 0), (1, 0, 0)),  # x = (3, 1.8, 1.8) m
        (0.3, (1, 0, 0), (1, 1, 1)),  # x = (3, 2.4, 2.4) m
    ],
)
def test_selector_on_a_hand_built_map(mu2, direction, octant) -> None:
    vm, _ = octant_map()
    params = ExplorationParams(proximity_weight=mu2, **OCTANT_PARAMS)
    selector = GoalSelector(params, vm.grid)
    trav = np.ones(vm.shape, dtype=bool)
    choice = selector.select(vm, np.array([1.0, 1.0, 1.0]), np.array(direction, float), trav)
    assert choice is not None
    assert len(choice.partition) == 8
    np.testing.assert_array_equal(choice.box_lo, np.array(octant) * 8)
    # Unexplored barycenter voxel: the goal is the barycenter itself.
    if not choice.snapped:
        np.testing.assert_allclose(choice.goal_enu_m, np.array(octant) * 2.0 + 1.0)
    assert not vm.explored[tuple(choice.goal_voxel)]
    assert np.all(choice.goal_voxel >= choice.box_lo) and np.all(choice.goal_voxel < choice.box_hi)


def test_goal_snaps_to_a_reachable_unexplored_voxel() -> None:
    vm, explored = octant_map()
    part = GoalSelector(ExplorationParams(**OCTANT_PARAMS), vm.grid).partition(vm)
    index = part.find(np.array([8, 0, 0]))  # octant (1, 0, 0): its barycenter voxel is explored
    reach = np.ones(vm.shape, dtype=bool)
    goal, ijk, snapped = goal_in_partition(part, index, reach, explored)
    assert snapped and not explored[tuple(ijk)]
    # No unexplored voxel nearer the barycenter (3, 1, 1) m than the chosen one.
    cells = np.argwhere(~explored[8:, :8, :8]) + np.array([8, 0, 0])
    dist = np.linalg.norm((cells + 0.5) * VOXEL - part.barycenters_m[index], axis=1)
    assert np.linalg.norm(goal - part.barycenters_m[index]) == pytest.approx(dist.min())


def test_covered_map_gives_no_goal() -> None:
    vm, _ = octant_map()
    vm.set_state(np.argwhere(np.ones(vm.shape, dtype=bool)), FREE)
    selector = GoalSelector(ExplorationParams(), vm.grid)
    assert selector.select(vm, np.ones(3), np.zeros(3), np.ones(vm.shape, bool)) is None


def test_walled_off_volume_is_inaccessible_and_does_not_block_coverage() -> None:
    # The vehicle's half is explored; a wall in O seals off the unexplored other half.
    vm = VoxelMap(MapParams(voxel_size_m=VOXEL, bounds_min_m=(0, 0, 0), bounds_max_m=(4, 4, 4)))
    ijk = np.argwhere(np.ones(vm.shape, dtype=bool))
    vm.set_state(ijk[ijk[:, 0] < 7], FREE)
    vm.set_state(ijk[ijk[:, 0] == 7], OCCUPIED)
    planning = PlanningParams()
    trav = traversable(vm.distance_grid(), planning, VOXEL)
    reach = reachable_mask(trav, np.array([2, 2, 2]))
    assert not reach[8:].any()
    selector = GoalSelector(ExplorationParams(), vm.grid)
    assert selector.select(vm, np.array([0.6, 0.6, 0.6]), np.zeros(3), trav) is None


def test_unobservable_interior_is_not_accessible_and_nothing_is_retired() -> None:
    # Everything explored but a solid block whose surface is in O and whose inside was never
    # seen: the partitions over it can never reach μ1, but no reachable voxel of them is
    # unexplored, so they are not accessible and the map is covered, without a goal.
    vm = VoxelMap(MapParams(voxel_size_m=VOXEL, bounds_min_m=(0, 0, 0), bounds_max_m=(4, 4, 4)))
    state = np.full(vm.shape, FREE)
    state[2:14, 2:14, 2:14] = OCCUPIED
    state[3:13, 3:13, 3:13] = 0  # unexplored interior
    for value in (FREE, OCCUPIED):
        vm.set_state(np.argwhere(state == value), value)
    params = ExplorationParams(split_min_explored_voxels=1, min_half_edge_m=1.0)
    selector = GoalSelector(params, vm.grid)
    trav = traversable(vm.distance_grid(), PlanningParams(), VOXEL)
    position = np.array([0.5, 0.5, 0.5])
    assert selector.partition(vm).explored_ratio.min() < 0.97
    assert selector.select(vm, position, np.zeros(3), trav) is None
    assert selector.goals_selected == 0 and not selector.retired.any()


def test_retirement_spares_what_is_out_of_reach() -> None:
    # A room explored but for a pocket within reach that is never mapped (the goal stalls)
    # and the space above the band (unexplored, out of reach). Retiring the partition gives
    # up the pocket only; the space above stays in play.
    vm = VoxelMap(MapParams(voxel_size_m=VOXEL, bounds_min_m=(0, 0, 0), bounds_max_m=(4, 4, 4)))
    state = np.full(vm.shape, FREE)
    state[:, :, 10:] = 0  # above the band: unexplored
    state[5:8, 5:8, 4:7] = 0  # a pocket in the band that the map never fills in
    vm.set_state(np.argwhere(state == FREE), FREE)
    trav = np.zeros(vm.shape, dtype=bool)
    trav[:, :, 2:10] = True
    params = ExplorationParams(split_min_explored_voxels=1, min_half_edge_m=2.0,
                               max_stalled_attempts=2)
    selector = GoalSelector(params, vm.grid)
    first = selector.select(vm, np.array([0.5, 0.5, 1.0]), np.zeros(3), trav)
    assert first is not None and 5 <= first.goal_voxel[0] < 8 and 4 <= first.goal_voxel[2] < 7
    # The vehicle gets to the goal point each time, and the pocket stays unmapped.
    second = selector.select(vm, first.goal_enu_m, np.zeros(3), trav)
    assert second is not None
    assert selector.select(vm, second.goal_enu_m, np.zeros(3), trav) is None  # retired: covered
    assert selector.boxes_retired == 1
    assert selector.retired[5:8, 5:8, 4:7].all()
    assert not selector.retired[:, :, 10:].any()
    # The partitions holding the space above are still sufficiently unexplored.
    part = selector.partition(vm)
    above = part.hi[:, 2] > 10
    assert above.any() and sufficiently_unexplored(part, params)[above].all()


def test_goal_that_never_gets_mapped_is_retired() -> None:
    # Each call ends the previous attempt; with no new voxel explored, after
    # max_stalled_attempts calls on the same partition its unexplored voxels are retired.
    vm, _ = octant_map()
    params = ExplorationParams(proximity_weight=0.0, max_stalled_attempts=2, **OCTANT_PARAMS)
    selector = GoalSelector(params, vm.grid)
    trav = np.ones(vm.shape, dtype=bool)
    # The vehicle reaches each goal point before the next call (a stall, not a miss).
    first = selector.select(vm, np.ones(3), np.zeros(3), trav)
    second = selector.select(vm, first.goal_enu_m, np.zeros(3), trav)
    np.testing.assert_array_equal(first.box_lo, second.box_lo)
    third = selector.select(vm, second.goal_enu_m, np.zeros(3), trav)
    assert selector.boxes_retired == 1
    assert not np.array_equal(third.box_lo, first.box_lo)
    # Progress resets the count: explore voxels of the goal's partition between calls.
    lo, hi = third.box_lo, third.box_hi
    vm.set_state(np.array([lo, hi - 1]), FREE)
    fourth = selector.select(vm, third.goal_enu_m, np.zeros(3), trav)
    assert selector.boxes_retired == 1
    assert fourth is not None


def test_a_goal_never_reached_is_a_miss_and_retires_only_after_several() -> None:
    # The same goal, ended each time with the vehicle still where it started, 2 m away (the
    # path dropped on the way): misses, not stalls. The box is retired only after
    # MAX_MISSED_ATTEMPTS of them, where two stalls would have retired it.
    vm, _ = octant_map()
    params = ExplorationParams(proximity_weight=0.0, max_stalled_attempts=2, **OCTANT_PARAMS)
    selector = GoalSelector(params, vm.grid)
    trav = np.ones(vm.shape, dtype=bool)
    start = np.ones(3)
    first = selector.select(vm, start, np.zeros(3), trav)
    assert np.linalg.norm(first.goal_enu_m - start) > ARRIVED_M
    for _ in range(MAX_MISSED_ATTEMPTS - 1):
        again = selector.select(vm, start, np.zeros(3), trav)
        np.testing.assert_array_equal(again.box_lo, first.box_lo)
    assert selector.boxes_retired == 0
    last = selector.select(vm, start, np.zeros(3), trav)
    assert selector.boxes_retired == 1 and not np.array_equal(last.box_lo, first.box_lo)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"coverage_ratio": 1.0}, "exploration.coverage_ratio"),
        ({"proximity_weight": 1.5}, "exploration.proximity_weight"),
        ({"min_half_edge_m": 0.0}, "exploration.min_half_edge_m"),
        ({"split_min_explored_voxels": -1}, "exploration.split_min_explored_voxels"),
        ({"split_min_occupied_ratio": 0.0}, "exploration.split_min_occupied_ratio"),
        ({"heading_weight": -1.0}, "exploration.heading_weight"),
        ({"min_progress_voxels": 0}, "exploration.min_progress_voxels"),
        ({"max_stalled_attempts": 0}, "exploration.max_stalled_attempts"),
    ],
)
def test_bad_exploration_params_name_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        ExplorationParams(**kwargs)


def test_exploration_table_loads_from_toml(tmp_path) -> None:
    from tacflight.params import load_config

    path = tmp_path / "c.toml"
    path.write_text("[exploration]\nproximity_weight = 1\n[planning]\nshelter_cost_min = 0.5\n")
    config = load_config(path)
    assert config.exploration.proximity_weight == 1.0
    assert config.planning.shelter_cost_min == 0.5
    path.write_text("[exploration]\ncoverage_ratio = 2.0\n")
    with pytest.raises(ValueError, match="exploration.coverage_ratio"):
        load_config(path)


# --------------------------------------------------------------------------------------------
# Viewable partitions (ViewCone): out of the planner's reach, seen from a viewpoint
# --------------------------------------------------------------------------------------------

TALL_CONE = ViewCone(slope=0.5, range_m=6.0, min_horizontal_m=0.5, ring_m=1.0)


def tall_hall() -> tuple[VoxelMap, np.ndarray]:
    """An 8 x 4 x 4 m hall of 0.25 m voxels, explored below 2 m, unexplored above; the planner
    may only fly below 1.5 m (the flight band), so nothing above is reachable."""
    vm = VoxelMap(MapParams(voxel_size_m=VOXEL, bounds_min_m=(0, 0, 0), bounds_max_m=(8, 4, 4)))
    ijk = np.argwhere(np.ones(vm.shape, dtype=bool))
    vm.set_state(ijk[ijk[:, 2] < 8], FREE)
    trav = np.zeros(vm.shape, dtype=bool)
    trav[:, :, 2:6] = True
    return vm, trav


def test_line_of_sight_is_blocked_by_an_occupied_voxel_only() -> None:
    occ = np.zeros((10, 3, 3), dtype=bool)
    a, b = np.array([0, 1, 1]), np.array([9, 1, 1])
    assert line_of_sight(occ, a, b)
    occ[5, 1, 1] = True
    assert not line_of_sight(occ, a, b)
    occ[5, 1, 1] = False
    occ[0, 1, 1] = occ[9, 1, 1] = True  # the ends themselves do not block
    assert line_of_sight(occ, a, b)


def _one_line_of_sight(occupied: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
    """The line-of-sight test written for one segment: quarter-voxel samples between the
    centres, the cells other than the two ends."""
    a, b = np.asarray(a), np.asarray(b)
    n = max(2, int(np.ceil(4.0 * np.max(np.abs(b - a))))) + 1
    f = np.linspace(0.0, 1.0, n)[1:-1, None]
    cells = np.unique(np.floor(a + 0.5 + f * (b - a)).astype(np.int64), axis=0)
    cells = cells[~((cells == a).all(axis=1) | (cells == b).all(axis=1))]
    return not bool(occupied[cells[:, 0], cells[:, 1], cells[:, 2]].any())


def test_the_batched_line_of_sight_test_agrees_with_the_single_one() -> None:
    # Random clutter, random starts and ends (some equal, some adjacent, some across the
    # grid): the batch names exactly the first start the one-segment test clears.
    rng = np.random.default_rng(7)
    for trial in range(60):
        occ = rng.random((24, 20, 12)) < rng.uniform(0.02, 0.3)
        target = rng.integers(0, occ.shape)
        starts = rng.integers(0, occ.shape, size=(int(rng.integers(1, 40)), 3))
        if trial % 5 == 0:
            starts[0] = target  # a start at the target itself
        if trial % 7 == 0:
            starts[-1] = np.minimum(target + 1, np.array(occ.shape) - 1)
        single = [_one_line_of_sight(occ, a, target) for a in starts]
        assert [line_of_sight(occ, a, target) for a in starts] == single
        expected = single.index(True) if any(single) else -1
        assert first_in_sight(occ, starts, target) == expected, trial
    assert first_in_sight(np.zeros((3, 3, 3), bool), np.zeros((0, 3), int),
                          np.array([1, 1, 1])) == -1


def test_viewpoint_sees_the_target_within_the_cone_nearest_the_vehicle() -> None:
    vm, trav = tall_hall()
    cells = np.argwhere(trav)
    centres = vm.grid.origin + (cells + 0.5) * VOXEL
    target = np.array([16, 8, 10])  # (4.1, 2.1, 2.6) m: seen from 2.5 m away or more
    vehicle = np.array([1.0, 2.0, 1.0])
    vp = find_viewpoint(TALL_CONE, target, cells, centres, vm.occupied, vm.grid.origin, VOXEL,
                        vehicle)
    assert vp is not None and trav[tuple(vp)]
    d = (target - vp) * VOXEL
    dh, dz = float(np.hypot(d[0], d[1])), abs(float(d[2]))
    assert dz <= TALL_CONE.slope * dh and dh <= dz / TALL_CONE.slope + TALL_CONE.ring_m
    assert vp[0] < target[0]  # on the vehicle's side of the target
    # No valid viewpoint in the ring is nearer the vehicle.
    dd = (target - cells) * VOXEL
    dh_all = np.hypot(dd[:, 0], dd[:, 1])
    dz_all = np.abs(dd[:, 2])
    ok = (dh_all >= 0.5) & (dz_all <= 0.5 * dh_all) & (dh_all <= dz_all / 0.5 + 1.0)
    best = np.linalg.norm(centres[ok] - vehicle, axis=1).min()
    assert np.linalg.norm(vm.grid.origin + (vp + 0.5) * VOXEL - vehicle) == pytest.approx(best)


def test_the_stands_within_reach_give_the_viewpoint_all_of_them_give() -> None:
    """``_Stands.within`` keeps the candidates whose x index lies within reach of the target's,
    in their order: find_viewpoint picks the same viewpoint from them as from all, for targets
    over the hall at every height (above, within and below the band's reach)."""
    import math

    from tacflight.exploration.goal_selection import _Stands

    vm, trav = tall_hall()
    stands = _Stands(trav, vm.grid)
    rng = np.random.default_rng(2)
    vehicle = np.array([1.0, 2.0, 1.0])
    found = 0
    for trial in range(60):
        target = rng.integers(0, vm.shape)
        cone = ViewCone(slope=0.5, range_m=float(rng.uniform(1.0, 4.0)), ring_m=1.0)
        reach = math.ceil(cone.range_m / VOXEL) + 1
        cells, centres = stands.for_target(target)
        near, near_m = stands.within(target, reach)
        np.testing.assert_array_equal(near, cells[np.abs(cells[:, 0] - target[0]) <= reach])
        args = (vm.occupied, vm.grid.origin, VOXEL, vehicle)
        full = find_viewpoint(cone, target, cells, centres, *args)
        cut = find_viewpoint(cone, target, near, near_m, *args)
        assert (full is None) == (cut is None), trial
        if full is not None:
            found += 1
            np.testing.assert_array_equal(full, cut)
    assert found >= 10


def test_no_viewpoint_through_a_wall_or_out_of_the_cone() -> None:
    vm, trav = tall_hall()
    cells = np.argwhere(trav)
    centres = vm.grid.origin + (cells + 0.5) * VOXEL
    target = np.array([16, 8, 10])
    narrow = ViewCone(slope=0.1, range_m=6.0)  # nothing that low sees 1.25 m up within 6 m
    assert find_viewpoint(narrow, target, cells, centres, vm.occupied, vm.grid.origin, VOXEL,
                          np.ones(3)) is None
    # A box of occupied voxels around the target hides it from everywhere.
    box = np.argwhere(np.ones((5, 5, 4), dtype=bool)) + np.array([14, 6, 8])
    shell = box[(np.abs(box[:, :2] - target[:2]) == 2).any(axis=1) | (box[:, 2] == 8)]
    vm.set_state(shell, OCCUPIED)
    assert find_viewpoint(TALL_CONE, target, cells, centres, vm.occupied, vm.grid.origin,
                          VOXEL, np.ones(3)) is None


def test_partition_out_of_reach_is_aimed_at_from_a_viewpoint() -> None:
    vm, trav = tall_hall()
    params = ExplorationParams(split_min_explored_voxels=1, min_half_edge_m=1.0)
    position = np.array([1.0, 2.0, 1.0])
    # Algorithm 1 alone: nothing unexplored is reachable, so the map counts as covered.
    assert GoalSelector(params, vm.grid).select(vm, position, np.zeros(3), trav) is None
    selector = GoalSelector(params, vm.grid, TALL_CONE)
    choice = selector.select(vm, position, np.zeros(3), trav)
    assert choice is not None and choice.viewpoint and selector.viewpoint_goals == 1
    goal_ijk = vm.grid.index_of(choice.goal_enu_m.reshape(1, 3))[0]
    assert trav[tuple(goal_ijk)]  # the goal point is one the planner can reach
    v = choice.goal_voxel  # the target, whose mapping ends the attempt, is in the partition
    assert np.all(v >= choice.box_lo) and np.all(v < choice.box_hi)
    assert not vm.explored[tuple(v)] and v[2] >= 8
    d = (v + 0.5) * VOXEL - choice.goal_enu_m
    assert abs(d[2]) <= TALL_CONE.slope * float(np.hypot(d[0], d[1]))
    assert not selector.goal_detected(vm)
    vm.set_state(v.reshape(1, 3), FREE)
    assert selector.goal_detected(vm)


def test_viewed_partitions_that_stay_unseen_are_retired_and_the_loop_terminates() -> None:
    vm, trav = tall_hall()
    params = ExplorationParams(split_min_explored_voxels=1, min_half_edge_m=1.0)
    selector = GoalSelector(params, vm.grid, TALL_CONE)
    position = np.array([1.0, 2.0, 1.0])
    results = [selector.select(vm, position, np.zeros(3), trav) for _ in range(400)]
    assert results[-1] is None
    assert selector.boxes_retired > 0 and selector.retired[:, :, 8:].any()
    assert not selector.retired[:, :, :8].any()


@pytest.mark.parametrize(("kwargs", "name"), [
    ({"slope": 0.0}, "slope"), ({"range_m": float("nan")}, "range_m"),
    ({"min_horizontal_m": 7.0}, "min_horizontal_m"), ({"ring_m": -1.0}, "ring_m"),
    ({"width_slope": 0.0}, "width_slope"), ({"height_slope": float("inf")}, "height_slope"),
    ({"sight_range_m": -2.0}, "sight_range_m")])
def test_bad_view_cone_names_the_field(kwargs: dict, name: str) -> None:
    base = {"slope": 0.5, "range_m": 6.0}
    with pytest.raises(ValueError, match=name):
        ViewCone(**(base | kwargs))


def test_viewable_partitions_are_taken_nearest_first_whatever_mu2() -> None:
    # Half the ceiling over the near half of the hall is mapped: the partitions with most
    # unexplored voxels are over the far half. The systematic μ2 = 0 aims eq. (1) at those;
    # a viewpoint goal is the nearest one still.
    vm, trav = tall_hall()
    ijk = np.argwhere(np.ones(vm.shape, dtype=bool))
    near_top = ijk[(ijk[:, 0] < 16) & (ijk[:, 2] >= 8) & (ijk.sum(axis=1) % 2 == 0)]
    vm.set_state(near_top, FREE)
    params = ExplorationParams(split_min_explored_voxels=1, min_half_edge_m=1.0,
                               proximity_weight=0.0)
    selector = GoalSelector(params, vm.grid, TALL_CONE)
    position = np.array([1.0, 2.0, 1.0])
    choice = selector.select(vm, position, np.zeros(3), trav)
    assert choice is not None and choice.viewpoint
    part = choice.partition
    assert part.lo[choice.max_index][0] >= 16  # P_max: over the far half
    assert choice.box_hi[0] <= 16 and choice.goal_enu_m[0] < 4.0
    # From the far end, the nearest viewpoint is in the far half.
    far = GoalSelector(params, vm.grid, TALL_CONE).select(vm, np.array([7.0, 2.0, 1.0]),
                                                         np.zeros(3), trav)
    assert far is not None and far.viewpoint
    assert far.goal_enu_m[0] > 4.0


def test_reachable_partitions_come_before_viewable_ones() -> None:
    vm, trav = tall_hall()
    ijk = np.argwhere(np.ones(vm.shape, dtype=bool))
    vm.set_state(ijk[(ijk[:, 0] >= 24) & (ijk[:, 2] < 8)], 0)  # the far end, within reach
    params = ExplorationParams(split_min_explored_voxels=1, min_half_edge_m=1.0)
    selector = GoalSelector(params, vm.grid, TALL_CONE)
    choice = selector.select(vm, np.array([1.0, 2.0, 1.0]), np.zeros(3), trav)
    assert choice is not None and not choice.viewpoint
    assert trav[tuple(choice.goal_voxel)] and choice.goal_voxel[0] >= 24


# --------------------------------------------------------------------------------------------
# What a viewpoint would show (visible_unexplored) and the viewpoints not worth a flight
# --------------------------------------------------------------------------------------------

WIDE_CONE = ViewCone(slope=0.5, range_m=4.0, width_slope=1.0, height_slope=0.5)


def _centres_seen(seen: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    return np.stack(np.unravel_index(seen, shape), axis=-1) + 0.5


def test_the_view_estimate_is_the_field_of_view_up_to_the_first_occupied_voxel() -> None:
    shape = (48, 48, 16)
    unexplored = np.ones(shape, dtype=bool)
    occupied = np.zeros(shape, dtype=bool)
    eye = np.array([24, 24, 8])
    reach = WIDE_CONE.range_m / VOXEL  # 16 voxels
    for target, axis in ((np.array([40, 24, 8]), 0), (np.array([24, 3, 9]), 1)):
        seen = visible_unexplored(WIDE_CONE, eye, target, unexplored, occupied, VOXEL)
        assert len(seen) > 500 and np.all(np.diff(seen) > 0)
        d = _centres_seen(seen, shape) - (eye + 0.5)
        forward = d[:, axis] * np.sign(target[axis] - eye[axis])
        across = d[:, 1 - axis]
        slack = 1.5  # a sample lies anywhere in its voxel: a voxel and a half of angle slack
        assert np.all(forward > 0)  # nothing behind the camera
        assert np.all(np.abs(across) <= WIDE_CONE.width_slope * forward + slack)
        assert np.all(np.abs(d[:, 2]) <= 0.5 * np.hypot(d[:, 0], d[:, 1]) + slack)
        assert np.all(np.linalg.norm(d, axis=1) <= reach + slack)
        assert tuple(eye) not in {tuple(v) for v in (d + eye + 0.5 - 0.5).astype(int)}
    # Explored voxels are not counted but seen through; an occupied wall ends every ray.
    seen_open = visible_unexplored(WIDE_CONE, eye, np.array([40, 24, 8]), unexplored, occupied,
                                   VOXEL)
    mapped = unexplored.copy()
    mapped[25:30] = False
    seen_mapped = visible_unexplored(WIDE_CONE, eye, np.array([40, 24, 8]), mapped, occupied,
                                     VOXEL)
    x_mapped = np.unravel_index(seen_mapped, shape)[0]
    assert not np.any((x_mapped >= 25) & (x_mapped < 30)) and x_mapped.max() >= 36
    assert set(seen_mapped) <= set(seen_open)
    occupied[30] = True
    walled = visible_unexplored(WIDE_CONE, eye, np.array([40, 24, 8]), unexplored, occupied,
                                VOXEL)
    assert 0 < len(walled) < len(seen_open)
    assert np.unravel_index(walled, shape)[0].max() < 30


@settings(max_examples=120, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.0, 0.2), st.floats(0.2, 0.9))
def test_the_view_estimate_in_a_box_is_the_whole_estimate_cut_to_the_box(
        seed: int, density: float, mapped: float) -> None:
    """``visible_unexplored(box=)`` casts only the rays through the box, each until it has
    left it: the voxels it finds are those of the whole estimate that lie in the box, for
    boxes around, beside, behind and enclosing the eye, with walls in the way."""
    rng = np.random.default_rng(seed)
    shape = (30, 26, 12)
    occupied = rng.random(shape) < density
    unexplored = (rng.random(shape) > mapped) & ~occupied
    eye = rng.integers(0, shape)
    occupied[tuple(eye)] = False
    target = rng.integers(0, shape)
    whole = visible_unexplored(WIDE_CONE, eye, target, unexplored, occupied, VOXEL)
    ijk = np.stack(np.unravel_index(whole, shape), axis=-1)
    for _ in range(4):
        lo = rng.integers(0, shape)
        hi = np.minimum(lo + rng.integers(1, 12, size=3), shape)
        in_box = whole[((ijk >= lo) & (ijk < hi)).all(axis=1)]
        got = visible_unexplored(WIDE_CONE, eye, target, unexplored, occupied, VOXEL,
                                 box=(lo, hi))
        np.testing.assert_array_equal(got, in_box)
    everything = visible_unexplored(WIDE_CONE, eye, target, unexplored, occupied, VOXEL,
                                    box=(np.zeros(3, dtype=np.int64), np.asarray(shape)))
    np.testing.assert_array_equal(everything, whole)


POCKET_FAR = (np.array([18, 4, 12]), np.array([24, 4, 12]))
"""A pocket's box (lo; 6 x 4 x 4 voxels) and its exposed voxel, in the octant x >= 4 m."""
POCKET_NEAR = (np.array([2, 4, 12]), np.array([8, 4, 12]))
"""The same in the octant x < 4 m, exposed beside its +x face (toward its viewpoints)."""


def _pocket_hall(sealed: bool, *more: tuple[np.ndarray, np.ndarray, bool]
                 ) -> tuple[VoxelMap, np.ndarray]:
    """The tall hall all mapped but for 16 unexplored voxels in a pocket under the ceiling
    and one exposed voxel beside it, nearest the partition's barycenter; ``sealed``: the
    pocket's walls are mapped occupied (as a solid's surface), else free. ``more``: other
    pockets (lo, exposed voxel, sealed)."""
    vm = VoxelMap(MapParams(voxel_size_m=VOXEL, bounds_min_m=(0, 0, 0), bounds_max_m=(8, 4, 4)))
    ijk = np.argwhere(np.ones(vm.shape, dtype=bool))
    vm.set_state(ijk, FREE)
    trav = np.zeros(vm.shape, dtype=bool)
    trav[:, :, 2:6] = True
    for lo, exposed, walled in ((*POCKET_FAR, sealed), *more):
        hi = lo + np.array([6, 4, 4])
        pocket = ijk[((ijk >= lo) & (ijk < hi)).all(axis=1)]
        inner = ((pocket > lo) & (pocket < hi - 1)).all(axis=1)
        if walled:
            vm.set_state(pocket[~inner], OCCUPIED)
        vm.set_state(pocket[inner], 0)
        vm.set_state(exposed[None, :], 0)
    return vm, trav


@pytest.mark.parametrize("sealed", [False, True])
def test_a_viewpoint_that_would_show_too_little_is_not_taken(sealed: bool) -> None:
    """The exposed voxel is the target and is in sight either way; sealed, it is all the
    camera would see of the partition's 17 unexplored voxels, fewer than (1 - μ1) n."""
    vm, trav = _pocket_hall(sealed)
    params = ExplorationParams(coverage_ratio=0.999, min_half_edge_m=2.0)
    cone = ViewCone(slope=0.5, range_m=6.0, height_slope=1.0)
    selector = GoalSelector(params, vm.grid, cone)
    part = selector.partition(vm)
    box = part.find(np.array([24, 4, 12]))
    assert part.unexplored[box] == 17 and part.unexplored[box] >= 0.001 * part.total[box]
    choice = selector.select(vm, np.array([1.0, 2.0, 1.0]), np.zeros(3), trav)
    if sealed:
        assert choice is None and selector.views_rejected == 1
    else:
        assert choice is not None and choice.viewpoint and selector.views_rejected == 0
        assert tuple(choice.goal_voxel) == (24, 4, 12)
        assert 0.001 * part.total[box] <= choice.view_estimate <= 17


@pytest.mark.parametrize(("x_m", "estimates"), [(1.0, 1), (7.0, 2)])
def test_view_estimates_are_made_nearest_viewpoint_first_until_one_passes(
        x_m: float, estimates: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two partitions with a viewpoint: the pocket in x >= 4 m open (its estimate passes),
    the one in x < 4 m sealed (it fails). Each is seen from the other half of the hall. From
    x = 1 m the open pocket's viewpoint ranks first: one estimate, none rejected. From x = 7 m
    the sealed one's does: it is estimated, rejected, and the open one is taken, as the
    whole set of estimates would choose."""
    vm, trav = _pocket_hall(False, (*POCKET_NEAR, True))
    params = ExplorationParams(coverage_ratio=0.999, min_half_edge_m=2.0)
    cone = ViewCone(slope=0.5, range_m=6.0, height_slope=1.0)
    selector = GoalSelector(params, vm.grid, cone)
    made: list[tuple[int, ...]] = []

    def counted(view: ViewCone, eye: np.ndarray, target: np.ndarray, *args, **kwargs):
        made.append(tuple(int(v) for v in target))
        return visible_unexplored(view, eye, target, *args, **kwargs)

    monkeypatch.setattr(goal_selection, "visible_unexplored", counted)
    choice = selector.select(vm, np.array([x_m, 2.0, 1.0]), np.zeros(3), trav)
    assert choice is not None and choice.viewpoint
    assert tuple(choice.goal_voxel) == tuple(POCKET_FAR[1])
    assert len(made) == estimates and selector.views_rejected == estimates - 1
    if estimates == 2:
        assert made[0] == tuple(POCKET_NEAR[1])
    part = choice.partition
    assert part.find(POCKET_NEAR[1]) != part.find(POCKET_FAR[1])
