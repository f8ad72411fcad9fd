"""The misses of a frame: the culled computation against the same rule applied to every voxel."""

import math

import numpy as np
import pytest

from tacflight.mapping import VoxelMap
from tacflight.mapping.projection import pixel_rays
from tacflight.messages import Pose
from tacflight.params import CameraParams, MapParams

CAMERA = CameraParams(width_px=40, height_px=30, hfov_deg=90.0, max_range_m=4.0)


def brute_force_free(m: VoxelMap, free_range: np.ndarray, pose: Pose) -> set[int]:
    """Every voxel centre of the grid through the rule of ``VoxelMap._free_voxels`` (module
    docstring of voxel_map): in front, in range, and either inside the image at a range below
    its pixel's free range, or outside it with the border ray through the clamped pixel passing
    through the voxel's cube (and below that pixel's free range)."""
    grid, cam, h = m.grid, CAMERA, m.voxel_size_m
    rot = pose.rotation()
    ijk = np.argwhere(np.ones(grid.shape, dtype=bool))
    p = (grid.center_of(ijk) - pose.position_enu_m) @ rot  # camera frame
    x, y, z = p.T
    dist = np.linalg.norm(p, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.maximum(x, 1e-9)
        u = np.rint(cam.cx_px - cam.fx_px * y * inv)
        v = np.rint(cam.cy_px - cam.fx_px * z * inv)
    inside = (u >= 0) & (u < cam.width_px) & (v >= 0) & (v < cam.height_px) & (x > 0)
    uc = np.clip(u, 0, cam.width_px - 1).astype(int)
    vc = np.clip(v, 0, cam.height_px - 1).astype(int)
    ray = pixel_rays(cam)[vc, uc]
    s = np.maximum(np.sum(ray * p, axis=1) / np.sum(ray * ray, axis=1), 0.0)
    through = np.max(np.abs((ray * s[:, None] - p) @ rot.T), axis=1) <= 0.5 * h
    ok = (x > -0.5 * h) & (dist < cam.max_range_m) & (inside | through)
    ok &= dist < free_range[vc * cam.width_px + uc]
    return set(grid.flat(ijk[ok]).tolist())


@pytest.mark.parametrize("seed", range(12))
def test_culled_misses_equal_the_rule_on_every_voxel(seed: int) -> None:
    """Random poses (tilted, rolled, near and outside the map's edges) and free ranges (hits,
    no returns, no data): the same set of voxels."""
    rng = np.random.default_rng(seed)
    m = VoxelMap(MapParams(voxel_size_m=0.25, bounds_min_m=(0.0, 0.0, 0.0),
                           bounds_max_m=(6.0, 5.0, 2.5)))
    pos = rng.uniform([-0.5, -0.5, -0.3], [6.5, 5.5, 2.8])
    pose = Pose.from_yaw(pos, rng.uniform(-math.pi, math.pi), rng.uniform(-1.2, 1.2),
                         rng.uniform(-0.8, 0.8))
    free_range = rng.uniform(0.0, 1.3 * CAMERA.max_range_m, CAMERA.width_px * CAMERA.height_px)
    free_range[rng.random(free_range.size) < 0.2] = 0.0  # no data
    free_range = np.minimum(free_range, CAMERA.max_range_m).astype(np.float32)
    cache = m._camera_cache(CAMERA)
    got = m._free_voxels(CAMERA, cache, free_range, pose.rotation(),
                         np.asarray(pose.position_enu_m, dtype=float))
    assert len(set(got.tolist())) == len(got)
    assert set(got.tolist()) == brute_force_free(m, free_range, pose)
