"""The incremental distance field against a full exact transform, and the map's copies."""

import copy

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from tacflight.mapping import OCCUPIED, VoxelMap
from tacflight.mapping.distance import DistanceField
from tacflight.params import MapParams

VOXEL = 0.2


def reference(occupied: np.ndarray) -> np.ndarray:
    """scipy's exact transform (+inf everywhere without obstacles)."""
    if not occupied.any():
        return np.full(occupied.shape, np.inf)
    return ndimage.distance_transform_edt(~occupied, sampling=VOXEL)


def check(field: DistanceField, occupied: np.ndarray) -> None:
    """Distances as scipy's (to rounding) and bit for bit as a full recompute's; each nearest
    voxel is in O at that distance."""
    np.testing.assert_allclose(field.distance, reference(occupied), rtol=1e-14, atol=0.0)
    full = DistanceField(occupied.shape, VOXEL)
    full.recompute(occupied)
    np.testing.assert_array_equal(field.distance, full.distance)
    if not occupied.any():
        assert np.all(field.nearest_flat == -1)
        return
    near = np.stack(np.unravel_index(field.nearest_flat, occupied.shape))
    assert occupied[tuple(near.reshape(3, -1))].all()
    own = np.indices(occupied.shape)
    d = VOXEL * np.sqrt(sum((near[a] - own[a]) ** 2 for a in range(3)))
    np.testing.assert_array_equal(d, field.distance)


def replay(field: DistanceField, steps, check_step) -> None:
    """Update ``field`` through the O grids ``steps`` from an empty O, with the voxels that
    changed each time, and ``check_step(field, occ)`` after every update."""
    prev = np.zeros(field.shape, dtype=bool)
    for occ in steps:
        field.update(occ, np.flatnonzero(occ != prev))
        check_step(field, occ)
        prev = occ


@st.composite
def histories(draw):
    """A grid shape and a sequence of O grids, each a few boxes and voxels away from the last:
    walls appearing, parts seen through, everything cleared."""
    shape = tuple(draw(st.integers(3, 24)) for _ in range(3))
    steps = []
    occ = np.zeros(shape, dtype=bool)
    for _ in range(draw(st.integers(1, 8))):
        occ = occ.copy()
        kind = draw(st.sampled_from(["add_box", "remove_box", "flip", "clear"]))
        if kind == "clear":
            occ[:] = False
        elif kind == "flip":
            n = draw(st.integers(1, 6))
            for _ in range(n):
                idx = tuple(draw(st.integers(0, s - 1)) for s in shape)
                occ[idx] = not occ[idx]
        else:
            lo = [draw(st.integers(0, s - 1)) for s in shape]
            hi = [draw(st.integers(a + 1, min(s, a + 6))) for a, s in zip(lo, shape, strict=True)]
            occ[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = kind == "add_box"
        steps.append(occ)
    return shape, steps


@settings(max_examples=150, deadline=None)
@given(histories(), st.sampled_from([1.0, 0.85, 0.3]))
def test_incremental_updates_equal_a_full_transform(case, full_fraction) -> None:
    """Exact after every update; with ``full_fraction`` 1 every update after the first is a
    box update (the box may grow to the whole grid)."""
    shape, steps = case
    replay(DistanceField(shape, VOXEL, full_fraction), steps, check)


def test_a_small_change_in_a_large_map_recomputes_a_box() -> None:
    """Walls around a room, then one new obstacle in a corner: a box update, not a full one,
    and exact."""
    shape = (60, 40, 10)
    occ = np.zeros(shape, dtype=bool)
    occ[0, :, :] = occ[-1, :, :] = occ[:, 0, :] = occ[:, -1, :] = True
    occ[20:22, 1:15, :] = True  # a partition
    field = DistanceField(shape, VOXEL)
    field.update(occ, np.flatnonzero(occ))
    assert field.full_updates == 1
    new = occ.copy()
    new[5:7, 5:7, 2:4] = True  # a box near the corner
    field.update(new, np.flatnonzero(new != occ))
    assert field.box_updates == 1 and field.full_updates == 1
    assert field.box_voxels < 0.5 * new.size
    check(field, new)
    # Seen through again: removals are exact too.
    field.update(occ, np.flatnonzero(new != occ))
    check(field, occ)


@settings(max_examples=60, deadline=None)
@given(histories())
def test_a_box_too_small_for_the_orphans_is_grown(case) -> None:
    """With no margin at all around the voxels whose nearest obstacle was removed, the box
    must grow until their new distances are proven: still exact."""
    shape, steps = case
    field = DistanceField(shape, VOXEL, full_fraction=1.0)
    field._orphan_margin = lambda orphans: 0  # type: ignore[method-assign]
    replay(field, steps, check)


def check_capped(field: DistanceField, occupied: np.ndarray) -> None:
    """The uncapped field's distances where they are within the cap, bit for bit, +inf and
    nearest -1 beyond it; each nearest voxel within the cap is in O at that distance."""
    full = DistanceField(occupied.shape, VOXEL)
    full.recompute(occupied)
    beyond = full.distance > field.cap_m
    np.testing.assert_array_equal(field.distance, np.where(beyond, np.inf, full.distance))
    assert np.all(field.nearest_flat[beyond] == -1)
    near_flat = field.nearest_flat[~beyond]
    assert np.all(near_flat >= 0)
    near = np.stack(np.unravel_index(near_flat, occupied.shape))
    assert occupied[tuple(near)].all()
    own = np.stack([a[~beyond] for a in np.indices(occupied.shape)])
    d = VOXEL * np.sqrt(((near - own) ** 2).sum(axis=0))
    np.testing.assert_array_equal(d, field.distance[~beyond])


@settings(max_examples=150, deadline=None)
@given(histories(), st.sampled_from([0.2, 0.5, 1.1]), st.sampled_from([1.0, 0.85]),
       st.booleans())
def test_a_capped_field_is_the_full_one_up_to_its_cap(case, cap, full_fraction,
                                                       no_margin) -> None:
    """Capped: exact up to the cap, +inf beyond, after every update; also with the orphans'
    box grown from no margin at all."""
    shape, steps = case
    field = DistanceField(shape, VOXEL, full_fraction, cap_m=cap)
    if no_margin:
        field._orphan_margin = lambda orphans: 0  # type: ignore[method-assign]
    replay(field, steps, check_capped)


def test_a_capped_field_recomputes_a_smaller_box() -> None:
    """A new obstacle in a room: the capped field's box reaches the cap around it, the
    uncapped one's as far as the old distances there reach."""
    shape = (60, 40, 10)
    occ = np.zeros(shape, dtype=bool)
    occ[0, :, :] = occ[-1, :, :] = occ[:, 0, :] = occ[:, -1, :] = True
    new = occ.copy()
    new[28:30, 18:20, 4:6] = True  # a pillar stub in the middle, far from the walls
    boxes = []
    for cap in (np.inf, 0.6):
        field = DistanceField(shape, VOXEL, cap_m=cap)
        field.update(occ, np.flatnonzero(occ))
        field.update(new, np.flatnonzero(new != occ))
        assert field.box_updates == 1
        boxes.append(field.box_voxels)
        if cap < np.inf:
            check_capped(field, new)
    assert boxes[1] < 0.25 * boxes[0]


def test_a_field_rejects_a_cap_that_is_not_positive() -> None:
    for cap in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="cap_m"):
            DistanceField((4, 4, 4), VOXEL, cap_m=cap)


def test_update_rejects_a_grid_of_the_wrong_shape() -> None:
    field = DistanceField((4, 4, 4), VOXEL)
    with pytest.raises(ValueError, match="shape"):
        field.update(np.zeros((4, 4, 5), dtype=bool), np.zeros(0, dtype=np.int64))


def make_map(shape=(30, 20, 8)) -> VoxelMap:
    hi = tuple(float(s) * VOXEL for s in shape)
    return VoxelMap(MapParams(voxel_size_m=VOXEL, bounds_min_m=(0.0, 0.0, 0.0), bounds_max_m=hi))


def test_map_distance_follows_set_state_incrementally() -> None:
    m = make_map()
    rng = np.random.default_rng(3)
    for _ in range(12):
        ijk = np.stack([rng.integers(0, s, 5) for s in m.shape], axis=-1)
        m.set_state(ijk, OCCUPIED if rng.random() < 0.7 else 1)
        np.testing.assert_allclose(m.distance_grid(), reference(m.state == OCCUPIED),
                                   rtol=1e-14, atol=0.0)
        grid = m.nearest_obstacle_index_grid()
        assert grid.shape == (*m.shape, 3)
        if np.any(m.state == OCCUPIED):
            assert np.all(m.state[tuple(grid.reshape(-1, 3).T)] == OCCUPIED)
        else:
            assert np.all(grid == -1)


def test_a_capped_map_answers_as_the_full_one_within_its_cap() -> None:
    """A map with a distance cap: its grid, nearest voxels and point distances equal the
    uncapped map's where the nearest obstacle is within the cap, and say "none" beyond."""
    shape, cap = (30, 20, 8), 0.9
    hi = tuple(float(s) * VOXEL for s in shape)
    params = MapParams(voxel_size_m=VOXEL, bounds_min_m=(0.0, 0.0, 0.0), bounds_max_m=hi)
    full, capped = VoxelMap(params), VoxelMap(params, distance_cap_m=cap)
    rng = np.random.default_rng(5)
    points = rng.uniform((0.0, 0.0, 0.0), hi, size=(400, 3))
    for _ in range(10):
        ijk = np.stack([rng.integers(0, s, 4) for s in shape], axis=-1)
        state = OCCUPIED if rng.random() < 0.7 else 1
        full.set_state(ijk, state)
        capped.set_state(ijk, state)
        d = full.distance_grid()
        within = d <= cap
        np.testing.assert_array_equal(capped.distance_grid(), np.where(within, d, np.inf))
        grid = capped.nearest_obstacle_index_grid()
        assert np.all(grid[~within] == -1)
        assert np.all(capped.state[tuple(grid[within].T)] == OCCUPIED)
        # A point's nearest obstacle is one nearest to its voxel (of several equally near,
        # the two maps may record different ones), none beyond the cap.
        vox = capped.grid.index_of(points)
        d_vox = d[tuple(vox.T)]
        r_o = capped.nearest_obstacle_point(points)
        near = d_vox <= cap
        assert np.all(np.isnan(r_o[~near])) and not np.any(np.isnan(r_o[near]))
        np.testing.assert_allclose(
            np.linalg.norm(r_o[near] - capped.grid.center_of(vox[near]), axis=1), d_vox[near],
            rtol=1e-12)
        dp = capped.obstacle_distance(points)
        np.testing.assert_allclose(dp[near], np.linalg.norm(points[near] - r_o[near], axis=1))
        assert np.all(np.isinf(dp[~near]))
        # Beyond the cap a point is at least the cap less half a voxel's diagonal from O.
        assert np.all(full.obstacle_distance(points[~near]) >= cap - np.sqrt(3.0) / 2 * VOXEL)


def test_deep_copy_is_independent_and_keeps_the_field() -> None:
    m = make_map()
    m.set_state(np.array([[3, 3, 3], [10, 5, 2]]), OCCUPIED)
    d = m.distance_grid()
    snap = copy.deepcopy(m)
    assert snap.distance_grid() is d  # carried over, not recomputed
    m.set_state(np.array([[20, 10, 4]]), OCCUPIED)
    assert snap.state[20, 10, 4] != OCCUPIED
    np.testing.assert_array_equal(snap.distance_grid(), d)
    np.testing.assert_allclose(m.distance_grid(), reference(m.state == OCCUPIED), rtol=1e-14)
    snap.set_state(np.array([[0, 0, 0]]), OCCUPIED)
    assert m.state[0, 0, 0] != OCCUPIED
    np.testing.assert_allclose(snap.distance_grid(), reference(snap.state == OCCUPIED),
                               rtol=1e-14)
