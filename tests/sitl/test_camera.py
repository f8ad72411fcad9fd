"""The depth camera against hand-computed depths and a brute-force ray caster."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl.camera import DepthCamera
from sitl.flythrough import flythrough_poses
from sitl.world import World, load_world
from tacflight.mapping.projection import pixel_rays, range_per_depth
from tacflight.messages import DepthFrame, Pose
from tacflight.params import CameraParams

ROOM = World.from_table(
    {
        "name": "room",
        "bounds_min": [0.0, 0.0, 0.0],
        "bounds_max": [10.0, 10.0, 4.0],
        "start": [2.0, 5.0, 2.0],
    }
)
"""An empty 10 x 10 x 4 m room."""


def with_boxes(world: World, *boxes: tuple[list[float], list[float]]) -> World:
    return World.from_table(
        {
            "name": world.name,
            "bounds_min": list(world.bounds_min_m),
            "bounds_max": list(world.bounds_max_m),
            "start": list(world.start_m),
            "boxes": [{"min": lo, "max": hi} for lo, hi in boxes],
        }
    )


def odd_camera(**kw) -> CameraParams:
    """A camera with an odd image size, so that a pixel lies exactly on the optical axis."""
    kw.setdefault("width_px", 81)
    kw.setdefault("height_px", 61)
    kw.setdefault("max_range_m", 30.0)
    return CameraParams(**kw)


def centre(img: np.ndarray) -> float:
    h, w = img.shape
    assert h % 2 and w % 2
    return float(img[h // 2, w // 2])


# --------------------------------------------------------------------------------------------
# Hand-computed depths
# --------------------------------------------------------------------------------------------


def test_facing_a_wall_every_pixel_has_the_perpendicular_distance():
    cam = DepthCamera(odd_camera(hfov_deg=60.0), ROOM)
    depth = cam.render(Pose.from_yaw([2.0, 5.0, 2.0], 0.0))
    assert depth.shape == (61, 81) and depth.dtype == np.float32
    assert centre(depth) == pytest.approx(8.0)
    # The wall x = 10 fills the middle row (|y| <= 8 tan 30° < 5): fronto-parallel, so every
    # pixel's depth is 8 although its range is 8 |d|.
    row = depth[30]
    assert np.allclose(row, 8.0, atol=1e-5)
    rays = pixel_rays(cam.params)
    corner_range = 8.0 * np.linalg.norm(rays[30, 0])
    assert corner_range > 8.5  # so depth, not range, is what the image holds


def test_a_box_in_front_of_the_far_wall():
    # Full-height box, front face x = 6, y in [4, 6]; camera at y = 5 facing +x from x = 2.
    world = with_boxes(ROOM, ([6.0, 4.0, 0.0], [7.0, 6.0, 4.0]))
    cam = DepthCamera(odd_camera(hfov_deg=60.0), world)
    depth = cam.render(Pose.from_yaw([2.0, 5.0, 2.0], 0.0))
    assert centre(depth) == pytest.approx(4.0)
    slope = pixel_rays(cam.params)[30, :, 1]  # lateral offset per metre of depth
    # At depth 4 the box spans |slope| <= 1/4; its side faces face away from the camera.
    expected = np.where(np.abs(slope) <= 0.25, 4.0, 8.0)
    assert np.abs(np.abs(slope) - 0.25).min() > 1e-6  # no pixel exactly on the edge
    assert np.allclose(depth[30], expected, atol=1e-5)
    assert (expected == 4.0).sum() > 5 and (expected == 8.0).sum() > 5
    # The box is full-height: the whole centre column sees its face.
    assert np.allclose(depth[:, 40], 4.0, atol=1e-5)


def test_yaw_turns_the_view():
    cam = DepthCamera(odd_camera(hfov_deg=40.0), ROOM)
    x, y = 5.0, 3.0  # the wall ahead fills the middle row at every heading
    for yaw_deg, expected in ((0, 10 - x), (90, 10 - y), (180, x), (-90, y)):
        depth = cam.render(Pose.from_yaw([x, y, 2.0], math.radians(yaw_deg)))
        assert centre(depth) == pytest.approx(expected), yaw_deg
        # A fronto-parallel wall: every pixel of the middle row has the same depth.
        assert np.allclose(depth[30], expected, atol=1e-5), yaw_deg


@pytest.mark.parametrize(("pitch_deg", "expected"), [(90.0, 1.5), (-90.0, 2.5)])
def test_pitch_looks_at_the_floor_or_ceiling(pitch_deg, expected):
    # Positive pitch is nose down (3-2-1 angles, body y left): at 90° the optical axis is -z.
    cam = DepthCamera(odd_camera(hfov_deg=60.0), ROOM)
    pose = Pose.from_yaw([5.0, 5.0, 1.5], 0.3, pitch_rad=math.radians(pitch_deg))
    depth = cam.render(pose)
    assert centre(depth) == pytest.approx(expected)
    assert np.allclose(depth, expected, atol=1e-5)  # the floor/ceiling fills the view


def beam_depth(up_slope: np.ndarray) -> np.ndarray:
    """Depth along rays in the x-z plane from (2, ·, 2) facing +x, rising ``up_slope`` metres
    per metre of depth (|slope| < 0.5), with a beam x [6, 7], z [3, 4] under the ceiling z = 4,
    the floor z = 0 and the wall x = 10: the nearest of the beam's front face, its bottom face,
    the floor and the wall."""
    s = np.asarray(up_slope, dtype=float)
    assert np.all(np.abs(s) < 0.5)
    with np.errstate(divide="ignore"):
        t_floor = np.where(s < 0, -2.0 / s, np.inf)
    out = np.minimum(8.0, t_floor)  # the far wall or the floor
    front = (s * 4.0 >= 1.0) & (s * 4.0 <= 2.0)
    with np.errstate(divide="ignore"):
        t_bottom = np.where(s > 0, 1.0 / s, np.inf)
    bottom = (t_bottom >= 4.0) & (t_bottom <= 5.0)
    out = np.where(bottom, t_bottom, out)
    return np.where(front, 4.0, out)


def test_roll_turns_the_image():
    world = with_boxes(ROOM, ([6.0, 0.0, 3.0], [7.0, 10.0, 4.0]))
    cam = DepthCamera(odd_camera(hfov_deg=50.0, height_px=81), world)
    rays = pixel_rays(cam.params)
    level = cam.render(Pose.from_yaw([2.0, 5.0, 2.0], 0.0))
    # Level: the beam is above the optical axis, so in the top rows of the centre column.
    up = rays[:, 40, 2]
    assert np.allclose(level[:, 40], beam_depth(up), atol=1e-5)
    assert (beam_depth(up) < 8.0).sum() > 5
    # Rolled 90° right wing down: body y (image left) points up, so the beam moves to the
    # left columns of the centre row; the optical axis (centre pixel) does not move.
    rolled = cam.render(Pose.from_yaw([2.0, 5.0, 2.0], 0.0, roll_rad=math.radians(90.0)))
    left = rays[40, :, 1]
    assert np.allclose(rolled[40], beam_depth(left), atol=1e-5)
    assert centre(rolled) == pytest.approx(centre(level))


def test_range_limits_act_on_range_not_depth():
    # Wall 7 m ahead, max range 7.5 m: pixels whose range 7 |d| exceeds 7.5 are NaN.
    params = odd_camera(hfov_deg=60.0, max_range_m=7.5)
    depth = DepthCamera(params, ROOM).render(Pose.from_yaw([3.0, 5.0, 2.0], 0.0))
    rng = 7.0 * range_per_depth(params)[30]
    assert np.array_equal(np.isnan(depth[30]), rng > 7.5)
    assert np.isnan(depth[30]).sum() > 5 and np.isfinite(depth[30]).sum() > 5
    assert np.allclose(depth[30][rng <= 7.5], 7.0)

    far = DepthCamera(odd_camera(max_range_m=6.0), ROOM).render(Pose.from_yaw([2.0, 5, 2], 0.0))
    assert np.isnan(centre(far))  # the wall at 8 m is beyond range

    # Wall 0.45 m ahead, min range 0.5 m: the centre is 0 (no data, not "no return"), the
    # corners (range 0.45 |d| >= 0.5) see the wall at depth 0.45.
    params = CameraParams(width_px=161, height_px=121, hfov_deg=90.0, min_range_m=0.5)
    depth = DepthCamera(params, ROOM).render(Pose.from_yaw([9.55, 5.0, 2.0], 0.0))
    near_range = 0.45 * range_per_depth(params)
    assert np.array_equal(depth == 0, near_range < 0.5)
    assert not np.isnan(depth).any()
    assert depth[60, 80] == 0 and depth[0, 0] == pytest.approx(0.45)


def test_inside_a_solid_sees_nothing():
    world = with_boxes(ROOM, ([4.0, 4.0, 0.0], [6.0, 6.0, 3.0]))
    cam = DepthCamera(odd_camera(), world)
    # No data anywhere (0), never "no return" (NaN), which would clear space through the solid.
    assert (cam.render(Pose.from_yaw([5.0, 5.0, 1.0], 0.0)) == 0).all()
    assert (cam.render(Pose.from_yaw([11.0, 5.0, 1.0], 0.0)) == 0).all()  # outside bounds


# --------------------------------------------------------------------------------------------
# Noise
# --------------------------------------------------------------------------------------------


def test_noise_statistics_and_determinism():
    params = odd_camera(width_px=201, height_px=151, hfov_deg=30.0, noise_std_m=0.01)
    pose = Pose.from_yaw([6.0, 5.0, 2.0], 0.0)  # wall 4 m ahead fills the view
    cam = DepthCamera(params, ROOM, seed=3)
    depth = cam.render(pose).astype(float)
    assert np.isfinite(depth).all()
    sigma = 0.01 * 4.0**2  # σ(d) = noise_std_m · d²
    n = depth.size
    assert abs(depth.mean() - 4.0) < 4 * sigma / math.sqrt(n)
    assert depth.std() == pytest.approx(sigma, rel=0.03)
    again = DepthCamera(params, ROOM, seed=3)
    assert np.array_equal(again.render(pose), depth.astype(np.float32))
    assert not np.array_equal(cam.render(pose), depth.astype(np.float32))  # a new draw
    other = DepthCamera(params, ROOM, seed=4).render(pose)
    assert not np.array_equal(other, depth.astype(np.float32))
    clean = DepthCamera(odd_camera(width_px=201, height_px=151, hfov_deg=30.0), ROOM, seed=3)
    assert np.allclose(clean.render(pose), 4.0)


def test_noise_respects_the_range_limits():
    # Wall at 7.9 m, max range 8 m, σ = 0.02 · 7.9² ≈ 1.25 m: much of it leaves the range.
    params = odd_camera(hfov_deg=10.0, max_range_m=8.0, min_range_m=7.0, noise_std_m=0.02)
    depth = DepthCamera(params, ROOM, seed=0).render(Pose.from_yaw([2.1, 5.0, 2.0], 0.0))
    ok = np.isfinite(depth) & (depth > 0)
    assert 0.1 < ok.mean() < 0.9
    assert (depth == 0).any() and np.isnan(depth).any()  # too close: no data; too far: NaN
    rng = depth[ok] * range_per_depth(params)[ok]
    assert rng.max() <= 8.0 + 1e-5 and rng.min() >= 7.0 - 1e-5


def test_frame_wraps_the_render():
    cam = DepthCamera(CameraParams(), ROOM)
    frame = cam.frame(Pose.from_yaw([2.0, 5.0, 2.0], 0.0), stamp_s=1.25)
    assert isinstance(frame, DepthFrame)
    assert frame.depth_m.shape == (120, 160) and frame.depth_m.dtype == np.float32
    assert frame.camera is cam.params and frame.stamp_s == 1.25


# --------------------------------------------------------------------------------------------
# Against a brute-force ray caster (every box on every pixel, no culling)
# --------------------------------------------------------------------------------------------


def brute_force_depth(world: World, params: CameraParams, pose: Pose) -> np.ndarray:
    """Reference: the slab test of every box on every pixel, then the range limits."""
    d = pixel_rays(params).reshape(-1, 3) @ pose.rotation().T  # (N, 3) world rays
    o = np.asarray(pose.position_enu_m, dtype=float)
    lo_b, hi_b = np.asarray(world.bounds_min_m), np.asarray(world.bounds_max_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        exits = np.where(d > 0, (hi_b - o) / d, np.where(d < 0, (lo_b - o) / d, np.inf))
        best = exits.min(axis=1)
        for box in world.boxes:
            t0 = (np.asarray(box.min_m) - o) / d
            t1 = (np.asarray(box.max_m) - o) / d
            near = np.nanmax(np.minimum(t0, t1), axis=1)
            far = np.nanmin(np.maximum(t0, t1), axis=1)
            hit = (near <= far) & (far >= 0)
            best = np.where(hit, np.minimum(best, np.maximum(near, 0.0)), best)
    depth = best.reshape(params.height_px, params.width_px)
    rng = depth * range_per_depth(params)
    return np.where((rng >= params.min_range_m) & (rng <= params.max_range_m), depth, np.nan)


def test_matches_brute_force_in_the_office():
    world = load_world("office")
    params = CameraParams(width_px=64, height_px=48, max_range_m=12.0)
    cam = DepthCamera(params, world)
    poses = flythrough_poses(world)[::25]
    poses.append(Pose.from_yaw([15.0, 10.0, 1.2], 0.4, pitch_rad=0.5, roll_rad=-0.3))
    poses.append(Pose.from_yaw([4.0, 4.0, 2.5], -2.0, pitch_rad=-0.7, roll_rad=1.0))
    for pose in poses:
        got = cam.render(pose).astype(float)
        want = brute_force_depth(world, params, pose)
        assert np.array_equal(np.isnan(got), np.isnan(want))
        ok = np.isfinite(want)
        assert np.allclose(got[ok], want[ok], rtol=1e-6, atol=1e-6)


def test_renders_640x480():
    world = load_world("office")
    cam = DepthCamera(CameraParams(width_px=640, height_px=480), world)
    depth = cam.render(world.start_pose())
    assert depth.shape == (480, 640)
    assert np.isfinite(depth).mean() > 0.5


def test_noise_keeps_no_return_pixels_nan():
    """Pixels with nothing in range stay NaN (no return) under noise, never 0 (no data)."""
    noiseless = DepthCamera(odd_camera(max_range_m=5.0, hfov_deg=20.0), ROOM)
    noisy = DepthCamera(odd_camera(max_range_m=5.0, hfov_deg=20.0, noise_std_m=0.001), ROOM, seed=3)
    pose = Pose.from_yaw([2.0, 5.0, 2.0], 0.0)  # the far wall is 8 m away: beyond range
    clean = noiseless.render(pose)
    assert np.isnan(clean).all()
    assert np.isnan(noisy.render(pose)).all()
