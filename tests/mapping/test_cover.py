"""Cover (the part of O in a slab of layers): its distance field against brute force, kept up
to date through additions and removals, and the frozen view the MPC queries."""

import numpy as np
import pytest

from tacflight.mapping import FREE, OCCUPIED, VoxelMap
from tacflight.mapping.cover import CoverField
from tacflight.params import MapParams

VOXEL = 0.2


def make_map() -> VoxelMap:
    return VoxelMap(MapParams(voxel_size_m=VOXEL, bounds_min_m=(0.0, 0.0, 0.0),
                              bounds_max_m=(3.0, 2.4, 2.0)))


def brute(vm: VoxelMap, k0: int, k1: int) -> np.ndarray:
    """Distance from every voxel centre of layers k0..k1-1 to the nearest O voxel centre in
    those layers (+inf without one)."""
    occ = vm.occupied.copy()
    occ[:, :, :k0] = False
    occ[:, :, k1:] = False
    pts = np.argwhere(occ) * VOXEL
    own = np.indices(vm.shape)[:, :, :, k0:k1].reshape(3, -1).T * VOXEL
    if len(pts) == 0:
        return np.full(own.shape[0], np.inf).reshape(vm.shape[0], vm.shape[1], k1 - k0)
    d = np.sqrt(((own[:, None, :] - pts[None, :, :]) ** 2).sum(-1)).min(axis=1)
    return d.reshape(vm.shape[0], vm.shape[1], k1 - k0)


def test_cover_excludes_floor_and_ceiling() -> None:
    vm = make_map()
    nx, ny, nz = vm.shape
    floor = np.argwhere(np.ones((nx, ny, 1), dtype=bool))
    vm.set_state(floor, OCCUPIED)  # layer 0
    ceiling = floor.copy()
    ceiling[:, 2] = nz - 1
    vm.set_state(ceiling, OCCUPIED)
    wall = np.argwhere(np.ones((1, ny, nz), dtype=bool))  # x layer 0, every height
    vm.set_state(wall, OCCUPIED)
    cover = CoverField(vm.grid, 3, 7)
    assert cover.sync(vm)
    point = vm.grid.center_of(np.array([[10, 5, 4]]))
    # To all of O the floor is nearest (4 layers down); to cover, the wall (10 voxels west).
    assert vm.obstacle_distance(point)[0] == pytest.approx(4 * VOXEL)
    view = cover.view()
    assert np.linalg.norm(view.nearest_obstacle_point(point) - point) == pytest.approx(10 * VOXEL)
    np.testing.assert_allclose(view.nearest_obstacle_point(point),
                               vm.grid.center_of(np.array([[0, 5, 4]])))
    full = cover.distance_grid()
    assert np.isinf(full[:, :, :3]).all() and np.isinf(full[:, :, 7:]).all()
    assert full[10, 5, 5] == pytest.approx(10 * VOXEL)


def test_cover_follows_additions_and_removals_exactly() -> None:
    vm = make_map()
    rng = np.random.default_rng(4)
    k0, k1 = 2, 8
    cover = CoverField(vm.grid, k0, k1)
    assert not cover.sync(vm)  # nothing in O yet
    assert np.isinf(cover.distance_grid()[:, :, k0:k1]).all()
    for step in range(12):
        ijk = np.stack([rng.integers(0, s, 6) for s in vm.shape], axis=1)
        vm.set_state(ijk, FREE if step % 3 == 2 else OCCUPIED)
        version = cover.version
        changed = cover.sync(vm)
        assert cover.version == version + int(changed)
        np.testing.assert_allclose(cover.distance_grid()[:, :, k0:k1], brute(vm, k0, k1),
                                   rtol=1e-12)


def test_view_is_frozen_and_clamps_points_to_the_slab() -> None:
    vm = make_map()
    vm.set_state(np.array([[4, 4, 4]]), OCCUPIED)
    cover = CoverField(vm.grid, 3, 6)
    cover.sync(vm)
    view = cover.view()
    above = vm.grid.center_of(np.array([[4, 4, 9]]))  # above the slab: uses layer 5
    np.testing.assert_allclose(view.nearest_obstacle_point(above),
                               vm.grid.center_of(np.array([[4, 4, 4]])))
    assert np.linalg.norm(view.nearest_obstacle_point(above) - above) == pytest.approx(5 * VOXEL)
    vm.set_state(np.array([[4, 4, 4]]), FREE)
    assert cover.sync(vm)
    assert np.isnan(cover.view().nearest_obstacle_point(above)).all()
    # The earlier view still answers for the map it was taken of.
    np.testing.assert_allclose(view.nearest_obstacle_point(above),
                               vm.grid.center_of(np.array([[4, 4, 4]])))


def test_bad_layers_and_grids_are_refused() -> None:
    vm = make_map()
    with pytest.raises(ValueError, match="cover layers"):
        CoverField(vm.grid, 5, 5)
    with pytest.raises(ValueError, match="cover layers"):
        CoverField(vm.grid, 0, vm.shape[2] + 1)
    other = VoxelMap(MapParams(voxel_size_m=VOXEL, bounds_min_m=(0.0, 0.0, 0.0),
                               bounds_max_m=(1.0, 1.0, 1.0)))
    with pytest.raises(ValueError, match="not the cover's"):
        CoverField(vm.grid, 0, 3).sync(other)


def test_sync_follows_another_map_of_the_same_version() -> None:
    # Two maps with the same version counter but different obstacles: the cover follows
    # whichever it is synced to.
    a, b = make_map(), make_map()
    a.set_state(np.array([[2, 2, 4]]), OCCUPIED)
    b.set_state(np.array([[12, 9, 4]]), OCCUPIED)
    assert a.version == b.version
    cover = CoverField(a.grid, 3, 6)
    cover.sync(a)
    np.testing.assert_allclose(cover.distance_grid()[:, :, 3:6], brute(a, 3, 6), rtol=1e-12)
    assert cover.sync(b)
    np.testing.assert_allclose(cover.distance_grid()[:, :, 3:6], brute(b, 3, 6), rtol=1e-12)
