"""The VoxelMap against a world's ground truth after a scripted sweep with the simulated camera."""

import numpy as np
import pytest
from scipy import ndimage

from sitl.camera import DepthCamera
from sitl.flythrough import flythrough_poses
from sitl.world import load_world
from tacflight.mapping import FREE, OCCUPIED, VoxelGrid, VoxelMap
from tacflight.messages import Pose
from tacflight.params import CameraParams, MapParams

VOXEL = 0.2


def solid_voxels(world, grid: VoxelGrid) -> np.ndarray:
    """Voxels entirely inside obstacles: all 8 half-size sub-voxels are occupied."""
    fine = VoxelGrid(grid.origin_m, grid.voxel_size_m / 2, tuple(2 * s for s in grid.shape))
    sub = world.occupied(fine)
    return sub.reshape(grid.shape[0], 2, grid.shape[1], 2, grid.shape[2], 2).all(axis=(1, 3, 5))


def sweep(world, max_poses: int | None, camera_params: CameraParams | None = None) -> VoxelMap:
    """A spin on the spot at the start, then the bundled fly-through."""
    vmap = VoxelMap(MapParams(voxel_size_m=VOXEL).with_bounds(*world.map_bounds(VOXEL)))
    camera = DepthCamera(camera_params or CameraParams(), world, seed=7)
    start = np.asarray(world.start_m)
    poses = [Pose.from_yaw(start, world.start_yaw_rad + a) for a in np.arange(12) * np.pi / 6]
    poses += flythrough_poses(world, voxel_size_m=VOXEL, max_poses=max_poses)
    for pose in poses:
        vmap.integrate(camera.frame(pose), pose)
    return vmap


@pytest.mark.parametrize(("name", "max_poses"), [("test_room", None), ("office", None)])
def test_sweep_agrees_with_ground_truth(name: str, max_poses: int | None) -> None:
    world = load_world(name)
    vmap = sweep(world, max_poses)
    truth = world.occupied(vmap.grid)
    occupied = vmap.state == OCCUPIED
    free = vmap.state == FREE
    # Every explored-occupied voxel is within one voxel of a true obstacle.
    near_truth = ndimage.binary_dilation(truth, structure=np.ones((3, 3, 3), bool))
    assert not np.any(occupied & ~near_truth)
    # No true obstacle surface voxel in view is explored-free: a voxel wholly inside an
    # obstacle that the map explored is never free. (A voxel an obstacle covers only in part
    # is free space in part: the map may call it either.)
    assert not np.any(solid_voxels(world, vmap.grid) & free)
    # The sweep saw a good part of what there is to see, obstacles and free space.
    free_obs, occ_obs = world.observable(vmap.grid)
    assert np.count_nonzero(occupied & occ_obs) > 0.5 * np.count_nonzero(occ_obs)
    assert np.count_nonzero(free & free_obs) > 0.5 * np.count_nonzero(free_obs)
    assert not np.any(free & ~free_obs & ~truth)  # nothing free outside the reachable space


@pytest.mark.parametrize(
    ("noise_std_m", "max_range_m"),
    [
        (0.005, 4.0),  # a RealSense D435-like stereo error (8 cm at 4 m), range cut at 4 m
        (0.002, 8.0),  # a better sensor (3 cm at 4 m, 13 cm at 8 m) at the full 8 m
    ],
)
def test_noisy_sweep_stays_close_to_ground_truth(noise_std_m: float, max_range_m: float) -> None:
    """With stereo-like noise σ = c·d² the log-odds keep the map sound: every occupied voxel
    lies within one voxel of a true obstacle and no solid voxel is called free. (Noisier long
    returns than these do put phantom voxels in front of walls: cut the range instead.)"""
    world = load_world("test_room")
    params = CameraParams(noise_std_m=noise_std_m, max_range_m=max_range_m)
    vmap = sweep(world, None, params)
    truth = world.occupied(vmap.grid)
    occupied = vmap.state == OCCUPIED
    near_truth = ndimage.binary_dilation(truth, structure=np.ones((3, 3, 3), bool))
    assert not np.any(occupied & ~near_truth)
    assert not np.any(solid_voxels(world, vmap.grid) & (vmap.state == FREE))
    _, occ_obs = world.observable(vmap.grid)
    assert np.count_nonzero(occupied & occ_obs) > 0.8 * np.count_nonzero(occ_obs)
