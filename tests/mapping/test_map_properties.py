"""Property tests: box counts and the distance field of VoxelMap against brute force."""

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from tacflight.mapping import FREE, OCCUPIED, UNEXPLORED, VoxelMap
from tacflight.params import MapParams

VOXEL = 0.25


@st.composite
def maps(draw, max_side: int = 9):
    shape = tuple(draw(st.integers(1, max_side)) for _ in range(3))
    states = draw(arrays(np.uint8, shape, elements=st.sampled_from([UNEXPLORED, FREE, OCCUPIED])))
    lo = np.array(draw(st.tuples(*(st.integers(-3, 3) for _ in range(3)))), dtype=float) * VOXEL
    m = VoxelMap(
        MapParams(
            voxel_size_m=VOXEL,
            bounds_min_m=tuple(lo),
            bounds_max_m=tuple(lo + np.asarray(shape) * VOXEL),
        )
    )
    assert m.shape == shape
    for state in (FREE, OCCUPIED):
        m.set_state(np.argwhere(states == state), state)
    return m, states


@given(maps(), st.data())
def test_box_counts_match_brute_force(case, data) -> None:
    m, states = case
    shape = np.asarray(states.shape)
    boxes = data.draw(
        st.lists(
            st.tuples(
                *(st.integers(-2, int(s) + 2) for s in shape),
                *(st.integers(-2, int(s) + 2) for s in shape),
            ),
            min_size=1,
            max_size=6,
        )
    )
    lo = np.array([b[:3] for b in boxes])
    hi = np.array([b[3:] for b in boxes])
    total, explored, occupied = m.box_counts(lo, hi)
    for n, (a, b) in enumerate(zip(lo, hi, strict=True)):
        a, b = np.clip(a, 0, shape), np.clip(b, 0, shape)
        block = states[a[0] : max(a[0], b[0]), a[1] : max(a[1], b[1]), a[2] : max(a[2], b[2])]
        assert total[n] == block.size
        assert explored[n] == np.count_nonzero(block != UNEXPLORED)
        assert occupied[n] == np.count_nonzero(block == OCCUPIED)


@given(maps())
def test_distance_field_matches_brute_force(case) -> None:
    m, states = case
    centres = m.grid.center_of(np.argwhere(np.ones(states.shape, bool)))
    obstacles = m.grid.center_of(np.argwhere(states == OCCUPIED))
    distance = m.distance_grid().reshape(-1)
    if len(obstacles) == 0:
        assert np.all(np.isinf(distance))
        assert np.all(np.isnan(m.nearest_obstacle_point(centres)))
        return
    brute = np.linalg.norm(centres[:, None, :] - obstacles[None, :, :], axis=2).min(axis=1)
    np.testing.assert_allclose(distance, brute, atol=1e-9)
    # The nearest obstacle point is an obstacle centre at that distance.
    nearest = m.nearest_obstacle_point(centres)
    np.testing.assert_allclose(np.linalg.norm(nearest - centres, axis=1), brute, atol=1e-9)
    assert np.all(states[tuple(m.grid.index_of(nearest).T)] == OCCUPIED)
    np.testing.assert_allclose(m.obstacle_distance(centres), brute, atol=1e-9)


@given(maps(), st.data())
def test_obstacle_points_in_box_match_brute_force(case, data) -> None:
    m, states = case
    corner = st.floats(-2.0, 4.0, allow_nan=False)
    a = np.array(data.draw(st.tuples(corner, corner, corner)))
    b = np.array(data.draw(st.tuples(corner, corner, corner)))
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    got = m.obstacle_points_in_box(lo, hi)
    centres = m.grid.center_of(np.argwhere(states == OCCUPIED))
    inside = centres[np.all((centres >= lo) & (centres <= hi), axis=1)]
    assert sorted(map(tuple, np.round(got, 9))) == sorted(map(tuple, np.round(inside, 9)))


@given(maps())
def test_derived_state_follows_changes(case) -> None:
    """Counts and distances are recomputed after a change, not served stale from the cache."""
    m, states = case
    m.distance_grid()
    m.box_counts(np.zeros(3, int), np.asarray(states.shape))
    m.set_state(np.array([[0, 0, 0]]), OCCUPIED)
    _, explored, occupied = m.box_counts(np.zeros(3, int), np.asarray(states.shape))
    expected = states.copy()
    expected[0, 0, 0] = OCCUPIED
    assert occupied == np.count_nonzero(expected == OCCUPIED)
    assert explored == np.count_nonzero(expected != UNEXPLORED)
    assert m.distance_grid()[0, 0, 0] == 0.0
