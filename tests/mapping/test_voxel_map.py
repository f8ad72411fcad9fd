"""VoxelMap: integration against hand-computed frames, log-odds overrides, bad input."""

import dataclasses
import math

import numpy as np
import pytest

from tacflight.mapping import FREE, OCCUPIED, UNEXPLORED, VoxelMap
from tacflight.messages import DepthFrame, Pose
from tacflight.params import CameraParams, MapParams

CAMERA = CameraParams(width_px=64, height_px=48, hfov_deg=90.0, max_range_m=8.0)


def make_map(lo=(0.0, 0.0, 0.0), hi=(10.0, 6.0, 3.0), voxel=0.2) -> VoxelMap:
    return VoxelMap(MapParams(voxel_size_m=voxel, bounds_min_m=lo, bounds_max_m=hi))


def wall_frame(depth_m: float, camera: CameraParams = CAMERA) -> DepthFrame:
    """A fronto-parallel wall ``depth_m`` ahead: every pixel has the same depth."""
    return DepthFrame(np.full((camera.height_px, camera.width_px), depth_m, np.float32), camera)


def empty_frame(camera: CameraParams = CAMERA) -> DepthFrame:
    return DepthFrame(np.full((camera.height_px, camera.width_px), np.nan, np.float32), camera)


def voxel_state(m: VoxelMap, point) -> int:
    ijk = m.grid.index_of(np.asarray(point, dtype=float)[None, :])[0]
    return int(m.state[tuple(ijk)])


def test_wall_ahead_marks_its_layer_occupied_and_the_space_before_it_free() -> None:
    m = make_map()
    pose = Pose.from_yaw([1.1, 3.1, 1.5], 0.0)
    update = m.integrate(wall_frame(4.0), pose)
    occupied = np.argwhere(m.state == OCCUPIED)
    # The wall is the plane x = 5.1, inside voxel layer i = 25 (5.0 .. 5.2).
    assert set(occupied[:, 0].tolist()) == {25}
    # At 4 m with a 90° x 73.7° field of view the wall spans y in [-0.9, 7.1] and z in [-1.5, 4.5]:
    # the whole cross-section of V.
    assert len(occupied) == m.shape[1] * m.shape[2]
    assert update.occupied_added.size == len(occupied)
    assert voxel_state(m, [3.1, 3.1, 1.5]) == FREE
    assert voxel_state(m, [5.0 - 0.1, 3.1, 1.5]) == FREE
    assert voxel_state(m, [5.3, 3.1, 1.5]) == UNEXPLORED  # behind the wall
    assert voxel_state(m, [0.5, 3.1, 1.5]) == UNEXPLORED  # behind the camera
    # Outside the horizontal field of view (45° half angle) near the camera.
    assert voxel_state(m, [1.5, 5.5, 1.5]) == UNEXPLORED
    assert voxel_state(m, [4.9, 5.5, 1.5]) == FREE
    # Everything explored is free except the wall; all of it lies in front of the wall.
    explored = np.argwhere(m.state == FREE)
    assert explored[:, 0].max() == 24
    assert update.changed.size == np.count_nonzero(m.state)


def test_the_same_frame_again_changes_nothing() -> None:
    m = make_map()
    pose = Pose.from_yaw([1.1, 3.1, 1.5], 0.0)
    m.integrate(wall_frame(4.0), pose)
    version = m.version
    update = m.integrate(wall_frame(4.0), pose)
    assert update.changed.size == 0
    assert m.version == version


def test_yawed_camera_sees_a_wall_along_y() -> None:
    m = make_map()
    pose = Pose.from_yaw([5.1, 1.1, 1.5], math.pi / 2)  # facing +y
    m.integrate(wall_frame(3.0), pose)
    occupied = np.argwhere(m.state == OCCUPIED)
    assert set(occupied[:, 1].tolist()) == {20}  # y = 4.1 lies in 4.0 .. 4.2
    assert voxel_state(m, [5.1, 3.0, 1.5]) == FREE


def test_camera_looking_down_sees_the_floor() -> None:
    m = make_map()
    pose = Pose.from_yaw([5.1, 3.1, 2.05], 0.0, pitch_rad=math.pi / 2)
    m.integrate(wall_frame(1.55), pose)  # floor plane z = 0.5
    occupied = np.argwhere(m.state == OCCUPIED)
    assert set(occupied[:, 2].tolist()) == {2}
    assert voxel_state(m, [5.1, 3.1, 1.0]) == FREE
    assert voxel_state(m, [5.1, 3.1, 0.3]) == UNEXPLORED


def test_no_return_clears_up_to_max_range_only() -> None:
    m = make_map(hi=(12.0, 6.0, 3.0))
    pose = Pose.from_yaw([1.1, 3.1, 1.5], 0.0)
    update = m.integrate(empty_frame(), pose)
    assert update.occupied_added.size == 0
    assert not m.occupied.any()
    assert voxel_state(m, [1.1 + 7.7, 3.1, 1.5]) == FREE
    assert voxel_state(m, [1.1 + 8.3, 3.1, 1.5]) == UNEXPLORED
    # A finite depth beyond max range is no return as well.
    m2 = make_map(hi=(12.0, 6.0, 3.0))
    m2.integrate(wall_frame(9.5), pose)
    np.testing.assert_array_equal(m2.state, m.state)


def test_zero_depth_carries_no_measurement() -> None:
    m = make_map()
    update = m.integrate(wall_frame(0.0), Pose.from_yaw([1.1, 3.1, 1.5], 0.0))
    assert update.n_rays == 0
    assert not m.explored.any()


def test_an_obstacle_seen_through_turns_free_after_enough_misses() -> None:
    params = MapParams(bounds_min_m=(0, 0, 0), bounds_max_m=(12, 6, 3))
    m = VoxelMap(params)
    pose = Pose.from_yaw([1.1, 3.1, 1.5], 0.0)
    m.integrate(wall_frame(4.0), pose)
    wall = np.flatnonzero(m.occupied.reshape(-1))
    # The number of misses that undo one hit follows from the log-odds parameters.
    needed = math.floor(-params.log_odds_hit / params.log_odds_miss) + 1
    for n in range(1, needed + 1):
        update = m.integrate(empty_frame(), pose)
        if n < needed:
            assert update.occupied_removed.size == 0
            assert m.occupied.reshape(-1)[wall].all()
        else:
            np.testing.assert_array_equal(np.sort(update.occupied_removed), wall)
            assert not m.occupied.any()


def _axis_states(m: VoxelMap, xs) -> list[int]:
    """States of the voxels along the optical axis (y = 3.1, z = 1.5) at these x [m]."""
    return [voxel_state(m, [x, 3.1, 1.5]) for x in xs]


def test_a_noise_model_stops_clearing_short_of_a_return_and_drops_uncertain_hits() -> None:
    # σ(d) = 0.01 d²; on the optical axis range = depth. A wall at depth 2.1 (plane x = 3.2):
    # σ = 0.0441 m, within a quarter voxel, so it is a hit (layer 3.2-3.4); free space ends
    # 3 σ = 0.132 m short, at range 1.968 m, x = 3.068: the layer centred at 3.1 is not
    # cleared, the one at 2.9 is. Without the model both are free.
    noisy = MapParams(bounds_min_m=(0, 0, 0), bounds_max_m=(10, 6, 3), depth_noise_std_m=0.01)
    pose = Pose.from_yaw([1.1, 3.1, 1.5], 0.0)
    m = VoxelMap(noisy)
    m.integrate(wall_frame(2.1), pose)
    assert _axis_states(m, [2.9, 3.1, 3.3]) == [FREE, UNEXPLORED, OCCUPIED]
    exact = make_map()
    exact.integrate(wall_frame(2.1), pose)
    assert _axis_states(exact, [2.9, 3.1, 3.3]) == [FREE, FREE, OCCUPIED]
    # At depth 3.0 σ = 0.09 m, over a quarter voxel: no hit anywhere; free space up to range
    # 3.0 - 0.27 = 2.73 m (x = 3.83): the layer centred at 3.7 is free, the one at 3.9 not.
    m = VoxelMap(noisy)
    update = m.integrate(wall_frame(3.0), pose)
    assert update.n_hits == 0 and not m.occupied.any()
    assert _axis_states(m, [3.7, 3.9, 4.1]) == [FREE, UNEXPLORED, UNEXPLORED]
    # With a margin of 0 and a bound of 1 voxel the same frame is a hit, cleared up to it.
    loose = dataclasses.replace(noisy, depth_noise_margin_sigmas=0.0, max_hit_noise_voxels=1.0)
    m = VoxelMap(loose)
    m.integrate(wall_frame(3.0), pose)
    assert _axis_states(m, [3.7, 3.9, 4.1]) == [FREE, FREE, OCCUPIED]


def test_with_the_noise_model_returns_past_a_surface_do_not_erase_it() -> None:
    # A wall at depth 2.0 (plane x = 3.1, voxel layer 3.0-3.2) is hit once; then three frames
    # whose depth noise carried every return 0.1 m (2.5 σ at 2 m) past it. Exact, the three
    # pass through the wall's voxel and undo the hit; with the model they stop 3 σ short.
    pose = Pose.from_yaw([1.1, 3.1, 1.5], 0.0)
    for noise, after in ((0.0, FREE), (0.01, OCCUPIED)):
        m = VoxelMap(MapParams(bounds_min_m=(0, 0, 0), bounds_max_m=(10, 6, 3),
                               depth_noise_std_m=noise))
        m.integrate(wall_frame(2.0), pose)
        assert voxel_state(m, [3.1, 3.1, 1.5]) == OCCUPIED
        for _ in range(3):
            m.integrate(wall_frame(2.1), pose)
        assert voxel_state(m, [3.1, 3.1, 1.5]) == after, noise


FAR = MapParams(bounds_min_m=(0, 0, 0), bounds_max_m=(10, 6, 3), depth_noise_std_m=0.01,
                far_hit_noise_voxels=0.75, far_hit_returns=12)


def test_far_returns_become_hits_once_a_voxel_has_gathered_enough() -> None:
    # A wall at depth 3.0 (plane x = 4.1): σ = 0.09 m = 0.45 voxel, past the hit bound
    # (0.25) and within the far bound (0.75). The voxel on the optical axis (y 3.0-3.2,
    # z 1.4-1.6: 0.1 m either side of the camera at 3 m, 1.07 px at 32 px per unit of
    # depth) holds the returns of 2 x 2 pixels a frame: 4, 8, then 12 = far_hit_returns
    # (and 12 is more than 3 √12 above the none behind it).
    pose = Pose.from_yaw([1.1, 3.1, 1.5], 0.0)
    m = VoxelMap(FAR)
    for _ in range(2):
        m.integrate(wall_frame(3.0), pose)
    assert _axis_states(m, [3.9, 4.1, 4.3]) == [UNEXPLORED] * 3
    update = m.integrate(wall_frame(3.0), pose)
    assert _axis_states(m, [3.9, 4.1, 4.3]) == [UNEXPLORED, OCCUPIED, UNEXPLORED]
    assert update.occupied_added.size > 0
    # Without far hits the same frames leave the wall unexplored.
    m = VoxelMap(dataclasses.replace(FAR, far_hit_noise_voxels=0.0))
    for _ in range(4):
        m.integrate(wall_frame(3.0), pose)
    assert not m.occupied.any()
    # What the map has seen is left to hits and misses: after a frame with nothing in range
    # (free to 8 m), the far wall leaves the voxel free.
    m = VoxelMap(FAR)
    m.integrate(empty_frame(), pose)
    for _ in range(4):
        m.integrate(wall_frame(3.0), pose)
    assert _axis_states(m, [4.1]) == [FREE]
    # Beyond the far bound (depth 4.0: σ = 0.16 m = 0.8 voxel) returns only clear.
    m = VoxelMap(FAR)
    for _ in range(4):
        m.integrate(wall_frame(4.0), pose)
    assert not m.occupied.any()


@pytest.mark.parametrize("depth", [3.0, 2.9])
def test_far_hits_mark_where_noisy_returns_lie_densest_not_the_layers_beside_it(depth) -> None:
    # The wall through the camera's noise model (σ = 0.09 m on the axis, seeded): the returns
    # scatter over the wall's voxel layer and the ones in front and behind. At depth 3.0 the
    # wall (x = 4.1) is mid-layer, 13 % of the returns fall in front of the layer 4.0-4.2 and
    # 13 % behind; at 2.9 it lies on the layer's face (x = 4.0) and splits its returns evenly
    # with the layer in front, and goes, as an exact return would, to the layer behind it.
    # The bundled camera (160 x 120 pixels, 90°: some 20 returns a frame per voxel of the
    # layer) and the default far_hit_returns.
    camera = CameraParams(max_range_m=8.0)
    pose = Pose.from_yaw([1.1, 3.1, 1.5], 0.0)
    rng = np.random.default_rng(3)
    m = VoxelMap(dataclasses.replace(FAR, far_hit_returns=MapParams().far_hit_returns))
    for _ in range(12):
        noise = rng.standard_normal((camera.height_px, camera.width_px)) * 0.01 * depth ** 2
        m.integrate(DepthFrame((depth + noise).astype(np.float32), camera), pose)
    # The layers x = 3.8-4.0, 4.0-4.2 and 4.2-4.4 where the camera sees them (|y - 3.1|
    # and |z - 1.5| within 1.9 m and 1.4 m of the axis).
    i = m.grid.index_of(np.array([[3.9, 0, 0], [4.1, 0, 0], [4.3, 0, 0]]))[:, 0]
    j0, j1 = m.grid.index_of(np.array([[0, 1.2, 0.1], [0, 5.0, 2.9]]))[:, 1]
    k0, k1 = m.grid.index_of(np.array([[0, 0, 0.1], [0, 0, 2.9]]))[:, 2]
    occupied = [float(m.occupied[x, j0:j1, k0:k1].mean()) for x in i]
    # (Without the rules on the voxels in front and behind: 54 % in front and 100 % behind
    # at depth 3.0, 98 % in front at 2.9; measured with them: under 1 % at 3.0, 5 % in
    # front at 2.9.)
    assert occupied[1] > 0.85, occupied
    assert occupied[0] < 0.1 and occupied[2] < 0.1, occupied


def test_a_miss_resets_the_far_returns_a_voxel_has_gathered() -> None:
    # On the optical axis, 4 returns a frame per voxel (far_hit_returns = 12). F = x 3.8-4.0
    # gathers far returns while already free; S = x 4.0-4.2 behind it, unexplored, then
    # gathers 12: it is a hit only if F's count was reset by the miss between, else F's 28
    # outnumber it more than twice. A wall at depth 3.3 (x = 4.4) clears up to 3 σ short,
    # x = 4.07: F's centre (3.9) is missed, S's (4.1) is not.
    pose = Pose.from_yaw([1.1, 3.1, 1.5], 0.0)
    for miss, after in ((True, OCCUPIED), (False, UNEXPLORED)):
        m = VoxelMap(FAR)
        m.integrate(wall_frame(3.3), pose)
        for _ in range(7):
            m.integrate(wall_frame(2.85), pose)  # x = 3.95, in F; clears up to x = 3.71
        assert _axis_states(m, [3.9, 4.1]) == [FREE, UNEXPLORED]
        if miss:
            m.integrate(wall_frame(3.3), pose)
        for _ in range(3):
            m.integrate(wall_frame(2.95), pose)  # x = 4.05, in S
        assert _axis_states(m, [3.9, 4.1]) == [FREE, after], miss


def test_hit_wins_over_miss_within_one_frame() -> None:
    """A voxel that some rays end in while another ray passes through it counts as hit only.

    The camera at y = 3.0 sees a near wall (depth 1.95, plane x = 3.05) in the image columns
    u < 30 (camera y >= 0.152 m at that depth) and a far wall beyond. Voxel
    [3.0, 3.2]^2 x [1.4, 1.6] holds near-wall hits at y in (3.152, 3.2), while the ray through
    its centre (column 30) goes on to the far wall.
    """
    params = MapParams(bounds_min_m=(0, 0, 0), bounds_max_m=(10, 6, 3))
    m = VoxelMap(params)
    depth = np.full((CAMERA.height_px, CAMERA.width_px), 4.0, np.float32)
    depth[:, :30] = 1.95
    m.integrate(DepthFrame(depth, CAMERA), Pose.from_yaw([1.1, 3.0, 1.5], 0.0))
    ijk = tuple(m.grid.index_of(np.array([[3.1, 3.1, 1.5]]))[0])
    assert m.state[ijk] == OCCUPIED
    assert m.log_odds[ijk] == pytest.approx(params.log_odds_hit)
    # Its neighbour towards -y holds no hit and is passed: a miss.
    assert voxel_state(m, [3.1, 2.9, 1.5]) == FREE


def test_set_state_and_its_update() -> None:
    m = make_map()
    ijk = np.array([[1, 2, 3], [4, 5, 6]])
    update = m.set_state(ijk, OCCUPIED)
    assert sorted(update.occupied_added.tolist()) == sorted(m.grid.flat(ijk).tolist())
    update = m.set_state(ijk[:1], FREE)
    assert update.occupied_removed.tolist() == [int(m.grid.flat(ijk[:1])[0])]
    with pytest.raises(ValueError, match="outside the grid"):
        m.set_state(np.array([[100, 0, 0]]), FREE)


def snapshot(m: VoxelMap):
    return m.state.copy(), m.log_odds.copy(), m.version


@pytest.mark.parametrize(
    ("frame", "pose", "match"),
    [
        (wall_frame(4.0, CameraParams(width_px=32, height_px=24)), None, None),
        (DepthFrame(np.full((48, 64), 4.0, np.float32), CAMERA), None, None),
    ],
)
def test_good_frames_are_accepted(frame, pose, match) -> None:
    make_map().integrate(frame, pose or Pose.from_yaw([1.1, 3.1, 1.5], 0.0))


BAD_CASES = [
    (DepthFrame(np.full((47, 64), 4.0, np.float32), CAMERA), None, "shape"),
    (DepthFrame(np.full((48, 64), 4, np.int16), CAMERA), None, "float32 or float64"),
    (DepthFrame(np.full((48, 64), -1.0, np.float32), CAMERA), None, "negative"),
    (DepthFrame([[1.0]], CAMERA), None, "numpy array"),  # type: ignore[arg-type]
    (wall_frame(4.0), Pose(np.array([1.1, 3.1, 1.5]), np.array([np.nan, 0, 0, 0])), "finite"),
    (wall_frame(4.0), Pose(np.array([1.1, 3.1, 1.5]), np.array([0.9, 0, 0, 0])), "unit"),
    (wall_frame(4.0), Pose(np.array([1.1, np.inf, 1.5]), np.array([1.0, 0, 0, 0])), "finite"),
    (wall_frame(4.0), Pose.from_yaw([-1.0, 3.1, 1.5], 0.0), "outside the map volume"),
    (wall_frame(4.0), Pose(np.array([1.1, 3.1]), np.array([1.0, 0, 0, 0])), "shape"),
]


@pytest.mark.parametrize(("frame", "pose", "match"), BAD_CASES)
def test_bad_input_is_rejected_and_the_map_is_unchanged(frame, pose, match) -> None:
    m = make_map()
    good_pose = Pose.from_yaw([1.1, 3.1, 1.5], 0.0)
    m.integrate(wall_frame(3.0), good_pose)
    before = snapshot(m)
    with pytest.raises(ValueError, match=match):
        m.integrate(frame, pose or good_pose)
    after = snapshot(m)
    np.testing.assert_array_equal(before[0], after[0])
    np.testing.assert_array_equal(before[1], after[1])
    assert before[2] == after[2]


def test_map_needs_bounds() -> None:
    with pytest.raises(ValueError, match="map.bounds_min_m"):
        VoxelMap(MapParams())


def test_resolution_does_not_change_the_map_much() -> None:
    """The default 160x120 camera maps a wall like 640x480 does (the reason for the default)."""
    pose = Pose.from_yaw([1.1, 3.1, 1.5], 0.3)
    small, large = make_map(), make_map()
    small.integrate(wall_frame(4.0, CameraParams()), pose)
    large.integrate(wall_frame(4.0, CameraParams(width_px=640, height_px=480)), pose)
    for state in (FREE, OCCUPIED):
        a, b = small.state == state, large.state == state
        iou = np.count_nonzero(a & b) / np.count_nonzero(a | b)
        assert iou > 0.97, (state, iou)
