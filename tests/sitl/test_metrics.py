"""Table I figures against a hand-built trajectory."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl.metrics import (
    Track,
    free_space_distance_m,
    heading_reversals,
    mission_metrics,
    path_length_m,
)
from sitl.world import World


def _box_world() -> World:
    return World.from_table({"name": "box", "bounds_min": [0.0, 0.0, 0.0],
                             "bounds_max": [10.0, 4.0, 3.0], "start": [1.0, 2.0, 1.2],
                             "start_yaw_deg": 0.0})


def test_metrics_of_a_straight_line_and_back() -> None:
    world = _box_world()
    # 1 m/s east along y = 2 (2 m from the side walls, 1.2 m above the floor), sampled at 10 Hz,
    # from t = 0 (take-off) to t = 8 (covered), then back west to t = 16.
    t = np.arange(0.0, 16.01, 0.1)
    x = np.where(t <= 8.0, 1.0 + t, 9.0 - (t - 8.0))
    pos = np.stack([x, np.full_like(t, 2.0), np.full_like(t, 1.2)], axis=-1)
    f = mission_metrics(world, Track(t, pos), explored_observable=800, observable=1000,
                        voxel_size_m=0.2, t_takeoff_s=0.0, t_covered_s=8.0, t_end_s=16.0)
    assert f["coverage"] == pytest.approx(0.8)
    assert f["covered_volume_m3"] == pytest.approx(800 * 0.008)
    assert f["distance_m"] == pytest.approx(8.0)
    assert f["mission_time_s"] == pytest.approx(8.0)
    assert f["total_time_s"] == pytest.approx(16.0)
    assert f["exploration_rate_voxels_per_s"] == pytest.approx(100.0)
    # Distance to the nearest solid other than the floor: the side walls (2 m) or the end
    # walls (x = 1 .. 9: 1 m at both ends), the ceiling 1.8 m away.
    d = np.minimum.reduce([np.full_like(x, 2.0), x, 10.0 - x, np.full_like(x, 1.8)])
    d = d[t <= 8.0 + 1e-9]
    assert f["mean_obstacle_distance_m"] == pytest.approx(d.mean())
    assert f["std_obstacle_distance_m"] == pytest.approx(d.std())
    assert f["min_clearance_m"] == pytest.approx(1.0)
    assert f["min_clearance_time_s"] == pytest.approx(0.0)  # x = 1 at the start (and end)
    assert f["heading_reversals"] == 0  # the reversal is after coverage
    # Stopped 0.4 m short of the far wall and back: the nearest point is there, at t = 8.
    x2 = np.where(t <= 8.0, 1.5 + 0.9 * t, 8.7 - 0.9 * (t - 8.0))
    pos2 = np.stack([x2, np.full_like(t, 2.0), np.full_like(t, 1.2)], axis=-1)
    f2 = mission_metrics(world, Track(t, pos2), explored_observable=800, observable=1000,
                         voxel_size_m=0.2, t_takeoff_s=0.0, t_covered_s=8.0, t_end_s=16.0)
    assert f2["min_clearance_m"] == pytest.approx(10.0 - 8.7)
    assert f2["min_clearance_time_s"] == pytest.approx(8.0)


def test_heading_reversals_and_length() -> None:
    xs = np.concatenate([np.linspace(0, 5, 51), np.linspace(5, 0, 51)[1:],
                         np.linspace(0, 5, 51)[1:]])
    track = np.stack([xs, np.zeros_like(xs), np.zeros_like(xs)], axis=-1)
    assert heading_reversals(track) == 2
    assert path_length_m(track) == pytest.approx(15.0)
    assert heading_reversals(track[:3]) == 0


def test_free_space_distance_is_the_mean_over_the_flyable_points_at_that_height() -> None:
    world = _box_world()  # 10 x 4 x 3 m, no boxes
    got = free_space_distance_m(world, 1.2, 0.2, 0.3)
    # By hand: cell centres 0.1 .. 9.9 (x) and 0.1 .. 3.9 (y); a point's distance to the
    # nearest solid but the floor is that to the nearest wall or to the ceiling (1.8 m above);
    # the points nearer than 0.3 m to a wall (or the floor, 1.2 m below) are left out.
    x, y = np.meshgrid(0.1 + 0.2 * np.arange(50), 0.1 + 0.2 * np.arange(20), indexing="ij")
    wall = np.minimum.reduce([x, 10.0 - x, y, 4.0 - y])
    d = np.minimum(wall, 1.8)[wall >= 0.3]
    assert got == pytest.approx(d.mean())
    assert got < 1.8
    # A box in the middle: the points inside it are not free, those around it nearer to O.
    boxed = World.from_table({"name": "boxed", "bounds_min": [0.0, 0.0, 0.0],
                              "bounds_max": [10.0, 4.0, 3.0], "start": [1.0, 2.0, 1.2],
                              "start_yaw_deg": 0.0,
                              "boxes": [{"min": [4.0, 1.0, 0.0], "max": [6.0, 3.0, 3.0]}]})
    assert free_space_distance_m(boxed, 1.2, 0.2, 0.3) < got
    assert math.isnan(free_space_distance_m(world, 1.2, 0.2, 5.0))  # nowhere 5 m from a wall
    with pytest.raises(ValueError, match="spacing_m"):
        free_space_distance_m(world, 1.2, 0.0, 0.3)
