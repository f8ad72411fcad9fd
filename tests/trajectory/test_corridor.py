"""Collision half-spaces (17): fixed-normal corridors around path segments."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from tacflight.trajectory.corridor import (
    CorridorError,
    build_corridor,
    corridor_normals,
    corridor_query_box,
)

R = 0.35
W = 1.0


@pytest.mark.parametrize("n", [6, 14, 18, 26])
def test_normals_are_unit_and_distinct(n: int) -> None:
    d = corridor_normals(n)
    assert d.shape == (n, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    assert len({tuple(np.round(v, 9)) for v in d}) == n
    np.testing.assert_array_equal(d[:6], [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0],
                                          [0, 0, 1], [0, 0, -1]])


def _polytope_samples(corr, lo, hi, rng, n=4000):
    pts = rng.uniform(lo, hi, size=(n, 3))
    return pts[corr.contains(pts)]


coords = st.floats(-2.0, 2.0, allow_nan=False)


@given(st.tuples(coords, coords, coords), st.tuples(coords, coords, coords),
       st.integers(0, 2**31 - 1), st.sampled_from([6, 14, 26]))
def test_corridor_contains_segment_and_keeps_clear_of_every_point(a, b, seed, n_dir) -> None:
    a, b = np.array(a), np.array(b)
    rng = np.random.default_rng(seed)
    lo, hi = corridor_query_box(a, b, W, R)
    obstacles = rng.uniform(lo - 0.5, hi + 0.5, size=(300, 3))
    # Keep the segment itself clear (the planner's job): drop points within 0.05 m of it.
    d = b - a
    t = np.clip(((obstacles - a) @ d) / max(d @ d, 1e-12), 0, 1)
    obstacles = obstacles[np.linalg.norm(obstacles - (a + t[:, None] * d), axis=1) > 0.05]
    normals = corridor_normals(n_dir)
    try:
        corr = build_corridor(a, b, obstacles, normals, R, W)
    except CorridorError:
        # Only when some point lies in the segment's k-DOP hull (no fixed normal separates it).
        sep = obstacles @ normals.T - np.maximum(normals @ a, normals @ b)
        assert np.min(np.max(sep, axis=1)) <= 1e-6
        return
    seg = a + np.linspace(0, 1, 21)[:, None] * d
    assert np.all(corr.contains(seg, tol_m=1e-9))
    assert 0.0 < corr.clearance_m <= R
    inside = _polytope_samples(corr, lo, hi, rng)
    if len(inside):
        dist, _ = cKDTree(obstacles).query(inside)
        assert dist.min() >= corr.clearance_m - 1e-9
        # ... and within the segment's bounding box grown by the half-width
        assert np.all(inside >= np.minimum(a, b) - W - 1e-9)
        assert np.all(inside <= np.maximum(a, b) + W + 1e-9)


def test_far_points_keep_the_full_clearance_and_faces_are_tight_on_walls() -> None:
    a, b = np.array([0.0, 0.0, 1.0]), np.array([2.0, 0.0, 1.0])
    xs = np.arange(-1.5, 3.5, 0.2)
    zs = np.arange(0.0, 2.2, 0.2)
    x, z = np.meshgrid(xs, zs)
    wall = np.stack([x.ravel(), np.full(x.size, -0.8), z.ravel()], axis=1)  # y = -0.8
    corr = build_corridor(a, b, wall, corridor_normals(26), R, W)
    assert corr.clearance_m == pytest.approx(R)
    # The -y face sits at the wall plus the radius; +y is left at the box (no obstacle).
    assert corr.offsets[3] == pytest.approx(0.8 - R)  # -y <= 0.45  <=>  y >= -0.45
    assert corr.offsets[2] == pytest.approx(W)
    assert corr.n_faces_lowered >= 1 and corr.n_points == len(
        wall[np.all((wall >= corridor_query_box(a, b, W, R)[0])
                    & (wall <= corridor_query_box(a, b, W, R)[1]), axis=1)])


def test_a_segment_close_to_an_obstacle_gets_the_clearance_it_has() -> None:
    a, b = np.array([0.0, 0.0, 1.0]), np.array([2.0, 0.0, 1.0])
    corr = build_corridor(a, b, np.array([[1.0, -0.2, 1.0]]), corridor_normals(26), R, W)
    assert corr.clearance_m == pytest.approx(0.2)
    assert np.all(corr.contains(np.array([a, b, [1.0, 0.0, 1.0]])))
    assert not corr.contains(np.array([[1.0, -0.1, 1.0]]))[0]


def test_a_segment_through_an_obstacle_point_is_an_error() -> None:
    a, b = np.array([0.0, 0.0, 1.0]), np.array([2.0, 0.0, 1.0])
    with pytest.raises(CorridorError, match="passes through"):
        build_corridor(a, b, np.array([[1.0, 0.0, 1.0]]), corridor_normals(26), R, W)


def test_no_obstacles_gives_the_grown_box() -> None:
    a, b = np.array([0.0, 0.0, 1.0]), np.array([1.0, 2.0, 1.5])
    corr = build_corridor(a, b, np.zeros((0, 3)), corridor_normals(6), R, W)
    np.testing.assert_allclose(corr.offsets, [1 + W, W, 2 + W, W, 1.5 + W, -1 + W])
