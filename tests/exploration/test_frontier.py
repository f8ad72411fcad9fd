"""The nearest-frontier baseline (Yamauchi 1997)."""

from __future__ import annotations

import numpy as np
import pytest

from tacflight.exploration.frontier import FrontierParams, FrontierSelector, frontier_mask
from tacflight.mapping import FREE, OCCUPIED, VoxelMap
from tacflight.params import MapParams


def _map() -> VoxelMap:
    return VoxelMap(MapParams(voxel_size_m=0.2).with_bounds((0, 0, 0), (4.0, 2.0, 1.0)))


def test_frontier_is_free_reachable_next_to_unexplored_sideways() -> None:
    vm = _map()
    _nx, ny, nz = vm.shape
    vm.set_state(np.argwhere(np.ones((10, ny, nz), dtype=bool)), FREE)  # x < 2 m explored
    reach = np.ones(vm.shape, dtype=bool)
    front = frontier_mask(vm.state, reach)
    assert front[9].all() and not front[:9].any() and not front[10:].any()
    assert not frontier_mask(vm.state, np.zeros(vm.shape, dtype=bool)).any()


def test_nearest_frontier_goal_then_covered() -> None:
    vm = _map()
    _nx, ny, nz = vm.shape
    vm.set_state(np.argwhere(np.ones((10, ny, nz), dtype=bool)), FREE)
    sel = FrontierSelector(vm.grid)
    trav = np.ones(vm.shape, dtype=bool)
    goal = sel.select(vm, np.array([0.5, 1.0, 0.5]), np.zeros(3), trav)
    assert goal is not None
    assert goal.goal_voxel[0] == 9
    assert goal.distance_m == pytest.approx(np.linalg.norm(goal.goal_enu_m - [0.5, 1.0, 0.5]))
    assert not sel.goal_detected(vm)
    # Everything seen: no frontier left.
    vm.set_state(np.argwhere(np.ones(vm.shape, dtype=bool)), FREE)
    assert sel.goal_detected(vm)
    assert sel.select(vm, np.array([0.5, 1.0, 0.5]), np.zeros(3), trav) is None


def test_a_stalled_attempt_gives_up_its_frontier() -> None:
    vm = _map()
    _nx, ny, nz = vm.shape
    vm.set_state(np.argwhere(np.ones((10, ny, nz), dtype=bool)), FREE)
    vm.set_state(np.array([[12, 5, 2]]), OCCUPIED)
    sel = FrontierSelector(vm.grid, FrontierParams(give_up_radius_m=0.4))
    trav = np.ones(vm.shape, dtype=bool)
    first = sel.select(vm, np.array([0.5, 1.0, 0.5]), np.zeros(3), trav)
    second = sel.select(vm, np.array([0.5, 1.0, 0.5]), np.zeros(3), trav)  # no progress
    assert first is not None and second is not None
    assert sel.give_ups == 1
    assert sel.ignored[tuple(first.goal_voxel)]
    assert not np.array_equal(first.goal_voxel, second.goal_voxel)


def test_params_name_the_field() -> None:
    with pytest.raises(ValueError, match="frontier.give_up_radius_m"):
        FrontierParams(give_up_radius_m=0.0)
