"""Waypoints, the path clock and the final-acceleration rule (24)-(26)."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tacflight.params import TrajectoryParams
from tacflight.trajectory.reference import (
    PathClock,
    WaypointPath,
    f_sat,
    final_accel_direction,
    final_accel_magnitude,
    final_acceleration,
)

P = TrajectoryParams(shelter_distance_m=0.6, open_distance_m=1.5, open_final_accel_m_s2=1.2)


def test_final_accel_magnitude_has_the_three_bands_of_25() -> None:
    lo, hi, top = P.shelter_distance_m, P.open_distance_m, P.open_final_accel_m_s2
    # sheltered: keep speed
    for d in (0.0, 0.3, lo):
        assert final_accel_magnitude(d, P) == 0.0
    # ramp: linear from 0 to μ17
    assert final_accel_magnitude((lo + hi) / 2, P) == pytest.approx(top / 2)
    d1, d2 = lo + 0.2, lo + 0.5
    slope = (final_accel_magnitude(d2, P) - final_accel_magnitude(d1, P)) / (d2 - d1)
    assert slope == pytest.approx(top / (hi - lo))
    # open: μ17
    for d in (hi, hi + 0.1, 10.0, math.inf):
        assert final_accel_magnitude(d, P) == top
    # continuous at both band edges
    for edge in (lo, hi):
        assert final_accel_magnitude(edge - 1e-9, P) == pytest.approx(
            final_accel_magnitude(edge + 1e-9, P), abs=1e-6)


def test_final_accel_direction_blends_26() -> None:
    prev, here, nxt = np.array([0.0, 0, 1]), np.array([1.0, 0, 1]), np.array([1.0, 1, 1])
    one = TrajectoryParams(final_accel_direction_blend=1.0)
    zero = TrajectoryParams(final_accel_direction_blend=0.0)
    half = TrajectoryParams(final_accel_direction_blend=0.5)
    np.testing.assert_allclose(final_accel_direction(prev, here, nxt, one), [1, 0, 0])
    np.testing.assert_allclose(final_accel_direction(prev, here, nxt, zero), [0, 1, 0])
    np.testing.assert_allclose(final_accel_direction(prev, here, nxt, half), [0.5, 0.5, 0])
    np.testing.assert_allclose(final_accel_direction(prev, here, None, zero), [1, 0, 0])
    acc = final_acceleration(prev, here, nxt, 5.0, one)
    np.testing.assert_allclose(acc, [one.open_final_accel_m_s2, 0, 0])


def test_f_sat() -> None:
    assert f_sat(np.array([0.3, 0.4, 0.0])) == 1.0
    assert f_sat(np.array([3.0, 4.0, 0.0])) == pytest.approx(0.2)
    assert f_sat(np.zeros(3)) == 1.0


def test_waypoint_path_arc_length() -> None:
    path = WaypointPath(np.array([[0.0, 0, 1], [0, 0, 1], [2, 0, 1], [2, 3, 1]]))
    assert path.n_segments == 2 and path.length_m == pytest.approx(5.0)  # duplicate dropped
    np.testing.assert_allclose(path.at(1.0), [1, 0, 1])
    np.testing.assert_allclose(path.at(3.5), [2, 1.5, 1])
    np.testing.assert_allclose(path.at(-1.0), [0, 0, 1])
    np.testing.assert_allclose(path.at(99.0), [2, 3, 1])
    np.testing.assert_array_equal(path.segment_index(np.array([0.0, 1.9, 2.0, 4.0, 9.0])),
                                  [0, 0, 1, 1, 1])
    with pytest.raises(ValueError):
        WaypointPath(np.zeros((0, 3)))


def test_clock_slows_at_corners_and_is_invertible() -> None:
    path = WaypointPath(np.array([[0.0, 0, 1], [6, 0, 1], [6, 6, 1], [0, 6, 1.0], [6, 6, 1]]))
    clock = PathClock(path, 1.0, 0.5, 0.25)
    assert clock.speed_at(3.0) == pytest.approx(1.0)
    assert clock.speed_at(6.0) == pytest.approx(0.5, abs=0.01)  # 90° turn: half speed
    assert clock.speed_at(18.0) == pytest.approx(0.25, abs=0.01)  # U-turn: the floor
    assert clock.speed_at(0.0) == pytest.approx(0.25)
    assert clock.duration_s > path.length_m  # slower than 1 m/s on average
    s = np.linspace(0, path.length_m, 37)
    np.testing.assert_allclose(clock.s_at(clock.time_at(s)), s, atol=1e-9)
    assert np.all(np.diff(clock.time_at(s)) > 0)


def test_clock_goes_down_steep_segments_within_the_descent_rate() -> None:
    # Level, then down at 60° below the horizontal (sink 0.87 of the speed), then up again.
    drop = 4.0 * math.tan(math.radians(60.0))
    path = WaypointPath(np.array([[0.0, 0, 8], [6, 0, 8], [10, 0, 8 - drop], [16, 0, 10]]))
    clock = PathClock(path, 1.0, 0.5, 0.25, descent_m_s=0.5)
    a, b = path.cum_m[1], path.cum_m[2]
    s = np.linspace(a, b, 50)
    assert np.all(clock.speed_at(s) * math.sin(math.radians(60.0)) <= 0.5 + 1e-9)
    assert clock.speed_at(3.0) == pytest.approx(1.0)  # level: the nominal speed
    assert clock.speed_at(b + 3.0) == pytest.approx(1.0)  # climbing: not limited
    with pytest.raises(ValueError, match="descent"):
        PathClock(path, 1.0, 0.5, 0.25, descent_m_s=0.0)


@given(st.floats(0.2, 3.0), st.floats(0.1, 2.0), st.floats(0.05, 1.0))
def test_clock_respects_its_ramps(speed: float, accel: float, frac: float) -> None:
    path = WaypointPath(np.array([[0.0, 0, 1], [4, 0, 1], [4, 4, 1]]))
    clock = PathClock(path, speed, accel, frac)
    s = np.linspace(0, path.length_m, 161)  # the clock's own 5 cm grid
    v = clock.speed_at(s)
    assert np.all(v <= speed + 1e-12) and np.all(v >= frac * speed - 1e-12)
    dv2 = np.abs(np.diff(v**2)) / np.diff(s)
    assert np.all(dv2 <= 2 * accel * (1 + 1e-9))  # v² changes at most 2 a per metre


def test_project_finds_the_nearest_arc_length_within_a_stretch() -> None:
    # An L: 4 m along x, then 3 m along y. A point beside the second leg projects onto it; the
    # same point looked for only along the first leg lands at that leg's nearest point.
    path = WaypointPath(np.array([[0.0, 0.0, 1.0], [4.0, 0.0, 1.0], [4.0, 3.0, 1.0]]))
    q = np.array([4.3, 2.0, 1.2])
    assert path.project(q) == pytest.approx(6.0)
    assert path.project(q, 0.0, 3.5) == pytest.approx(3.5)
    assert path.project(q, 5.0) == pytest.approx(6.0)
    assert path.project(np.array([-1.0, 0.0, 1.0])) == 0.0
    assert path.project(np.array([9.0, 9.0, 1.0])) == pytest.approx(7.0)
    assert WaypointPath(np.array([[1.0, 1.0, 1.0]])).project(q) == 0.0
