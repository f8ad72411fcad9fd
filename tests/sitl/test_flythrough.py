"""The fly-through: collision-free, evenly stepped, deterministic, covering the world."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from sitl.flythrough import flythrough_path, flythrough_poses
from sitl.world import World, load_world


@pytest.fixture(scope="module")
def office():
    return load_world("office")


@pytest.fixture(scope="module")
def office_poses(office):
    return flythrough_poses(office)


def positions(poses):
    return np.array([p.position_enu_m for p in poses])


def clear_layer(world: World, clearance_m: float, z_m: float, spacing_m: float = 0.2):
    """Points of a horizontal layer (spacing_m grid) at least clearance_m from every solid."""
    lo, hi = np.asarray(world.bounds_min_m), np.asarray(world.bounds_max_m)
    xs = np.arange(lo[0] + spacing_m / 2, hi[0], spacing_m)
    ys = np.arange(lo[1] + spacing_m / 2, hi[1], spacing_m)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    pts = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z_m)], axis=-1)
    return pts[world.obstacle_distance(pts) >= clearance_m]


def check_tour(world: World, path: np.ndarray, clearance_m: float, step_m: float) -> None:
    assert path.ndim == 2 and path.shape[1] == 3 and len(path) > 2
    assert world.obstacle_distance(path).min() >= clearance_m - 1e-9
    # The straight line between consecutive poses keeps the clearance too.
    assert world.segment_clear(path[:-1], path[1:], clearance_m - 1e-9).all()
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert steps.max() <= step_m + 1e-9
    assert steps.min() > 1e-6  # no repeated points


@pytest.mark.parametrize("name", ["test_room", "office", "warehouse", "hall"])
def test_tour_is_clear_stepped_and_covers_the_world(name, office, office_poses):
    world = office if name == "office" else load_world(name)
    path = positions(office_poses) if name == "office" else flythrough_path(world)
    check_tour(world, path, 0.5, 0.5)
    assert np.allclose(path[0], world.start_m)
    assert np.allclose(path[:, 2], world.start_m[2])
    span = path[:, :2].max(axis=0) - path[:, :2].min(axis=0)
    assert np.all(span >= 0.8 * world.extent_m[:2])
    # Every point of the flight layer that has the clearance is within the site spacing
    # (3 m, geodesic, so at least as much in a straight line) of the path.
    targets = clear_layer(world, 0.5, world.start_m[2])
    gap, _ = cKDTree(path).query(targets)
    assert gap.max() <= 3.0 + 0.2


def test_tour_goes_through_a_doorway():
    # Two rooms, x [0, 5] and [5.2, 10], joined by a 1.4 m doorway at y [4, 5.4].
    world = World.from_table(
        {
            "name": "two_rooms",
            "bounds_min": [0.0, 0.0, 0.0],
            "bounds_max": [10.0, 8.0, 3.0],
            "start": [1.0, 1.0, 1.2],
            "boxes": [
                {"min": [5.0, 0.0, 0.0], "max": [5.2, 4.0, 3.0]},
                {"min": [5.0, 5.4, 0.0], "max": [5.2, 8.0, 3.0]},
            ],
        }
    )
    path = flythrough_path(world, step_m=0.3)
    check_tour(world, path, 0.5, 0.3)
    assert path[:, 0].max() > 8.0  # the far room is visited
    crossing = np.flatnonzero(np.diff(np.sign(path[:, 0] - 5.1)) != 0)
    assert len(crossing)
    for i in crossing:
        y = 0.5 * (path[i, 1] + path[i + 1, 1])
        assert 4.5 - 1e-9 <= y <= 4.9 + 1e-9  # through the door, 0.5 m from its jambs


def test_deterministic(office, office_poses):
    again = flythrough_poses(office)
    assert len(again) == len(office_poses)
    for a, b in zip(again, office_poses, strict=True):
        assert np.array_equal(a.position_enu_m, b.position_enu_m)
        assert np.array_equal(a.quat_wxyz, b.quat_wxyz)


def test_yaw_follows_the_motion_plus_a_sweep(office, office_poses):
    path = positions(office_poses)
    heading_dirs = np.diff(path, axis=0)[:, :2]
    heading = np.arctan2(heading_dirs[:, 1], heading_dirs[:, 0])
    forward = np.array([p.rotation() @ [1.0, 0.0, 0.0] for p in office_poses])
    up = np.array([p.rotation() @ [0.0, 0.0, 1.0] for p in office_poses])
    assert np.allclose(up, [0.0, 0.0, 1.0])  # level
    yaw = np.arctan2(forward[:, 1], forward[:, 0])
    offset = np.angle(np.exp(1j * (yaw[:-1] - heading)))
    assert np.abs(offset).max() <= math.radians(45.0) + 1e-9
    assert np.abs(offset).max() >= math.radians(40.0)  # it does sweep
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    assert np.allclose(offset, math.radians(45.0) * np.sin(2 * math.pi * s[:-1] / 8.0))

    still = flythrough_poses(office, yaw_sweep_deg=0.0, max_poses=50)
    fwd = np.array([p.rotation() @ [1.0, 0.0, 0.0] for p in still])
    d = np.diff(positions(still), axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    assert np.allclose(fwd[:-1], d, atol=1e-9)  # looks where it goes


def test_options(office, office_poses):
    full = positions(office_poses)
    head = flythrough_path(office, max_poses=25)
    assert np.array_equal(head, full[:25])
    high = flythrough_path(office, height_m=1.6, clearance_m=0.6, step_m=0.8)
    check_tour(office, high, 0.6, 0.8)
    assert np.allclose(high[:, 2], 1.6)
    coarse = flythrough_path(office, voxel_size_m=0.3, clearance_m=0.45)
    check_tour(office, coarse, 0.45, 0.5)


def test_rejects_a_start_without_clearance(office):
    with pytest.raises(ValueError, match="closer than clearance_m"):
        flythrough_path(office, clearance_m=1.5)  # the corridor is 2.8 m wide
    with pytest.raises(ValueError, match="step_m"):
        flythrough_path(office, step_m=0.0)
