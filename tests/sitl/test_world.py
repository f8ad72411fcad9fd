"""World files: parsing and validation, ground-truth occupancy, observable voxels, distances."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy import ndimage

from sitl.world import DEFAULT_WORLD, WORLDS_DIR, Box, World, load_world, world_path
from tacflight.mapping.grid import VoxelGrid
from tacflight.params import MapParams

BUNDLED = ("test_room", "office", "warehouse", "hall")


def table(**over):
    """A valid world table (6 x 4 x 2 m, one box), with keys replaced or removed (None)."""
    base = {
        "name": "t",
        "bounds_min": [0.0, 0.0, 0.0],
        "bounds_max": [6.0, 4.0, 2.0],
        "start": [1.0, 1.0, 1.0],
        "start_yaw_deg": 0.0,
        "boxes": [{"min": [3.0, 1.0, 0.0], "max": [4.0, 2.0, 1.0]}],
    }
    for key, value in over.items():
        if value is None:
            base.pop(key)
        else:
            base[key] = value
    return base


# --------------------------------------------------------------------------------------------
# Parsing and validation
# --------------------------------------------------------------------------------------------


def test_from_table_builds_the_world():
    w = World.from_table(table(start_yaw_deg=90), source="x.toml")
    assert w.name == "t"
    assert w.bounds_max_m == (6.0, 4.0, 2.0)
    assert w.start_m == (1.0, 1.0, 1.0)
    assert w.start_yaw_rad == pytest.approx(math.pi / 2)
    assert w.boxes == (Box((3.0, 1.0, 0.0), (4.0, 2.0, 1.0)),)
    assert w.source == "x.toml"
    pose = w.start_pose()
    assert np.allclose(pose.rotation() @ [1, 0, 0], [0, 1, 0])


def test_optional_keys_default():
    w = World.from_table(table(start_yaw_deg=None, boxes=None))
    assert w.start_yaw_deg == 0.0
    assert w.boxes == ()


@pytest.mark.parametrize(
    ("over", "expected"),
    [
        ({"colour": "red"}, "'colour' is not a world key"),
        ({"bounds_min": None}, "missing required key 'bounds_min'"),
        ({"name": 3}, "name must be a non-empty string"),
        ({"bounds_max": [6.0, 4.0]}, "bounds_max must have 3 entries"),
        ({"bounds_max": "6 4 2"}, "bounds_max must be an array"),
        ({"start": [1.0, "a", 1.0]}, "start[1] must be a number"),
        ({"start": [1.0, True, 1.0]}, "start[1] must be a number"),
        ({"start": [1.0, float("nan"), 1.0]}, "start[1] must be finite"),
        ({"bounds_max": [6.0, float("inf"), 2.0]}, "bounds_max[1] must be finite"),
        ({"start_yaw_deg": "east"}, "start_yaw_deg must be a number"),
        ({"start_yaw_deg": float("inf")}, "start_yaw_deg must be finite"),
        ({"bounds_max": [6.0, 0.0, 2.0]}, "bounds_min must be < bounds_max"),
        ({"start": [7.0, 1.0, 1.0]}, "start (7.0, 1.0, 1.0) is not strictly inside the bounds"),
        ({"start": [0.0, 1.0, 1.0]}, "is not strictly inside the bounds"),
        ({"start": [3.5, 1.5, 0.5]}, "lies in the obstacle boxes[0]"),
        ({"boxes": {"min": [0, 0, 0]}}, "boxes must be an array of tables"),
    ],
)
def test_from_table_rejects(over, expected):
    with pytest.raises(ValueError, match="^bad.toml: ") as err:
        World.from_table(table(**over), source="bad.toml")
    assert expected in str(err.value)


@pytest.mark.parametrize(
    ("box", "expected"),
    [
        ({"min": [1, 1, 0], "max": [2, 2, 1], "name": "desk"}, "boxes[1]: 'name' is not a box key"),
        ({"min": [1, 1, 0]}, "boxes[1]: missing required key 'max'"),
        ({"min": [1, 1, 0], "max": [2, 2]}, "boxes[1].max must have 3 entries"),
        ({"min": [1, 1, 0], "max": [2, "2", 1]}, "boxes[1].max[1] must be a number"),
        ({"min": [1, 1, float("nan")], "max": [2, 2, 1]}, "boxes[1].min[2] must be finite"),
        ({"min": [1, 1, 0], "max": [2, 1, 1]}, "boxes[1]: min must be < max"),
        (
            {"min": [1, 1, 0], "max": [2, 2, 2.5]},
            "boxes[1] ((1.0, 1.0, 0.0) .. (2.0, 2.0, 2.5)) is not inside the bounds",
        ),
        ({"min": [-0.1, 1, 0], "max": [2, 2, 1]}, "is not inside the bounds"),
        ([1, 2, 3], "boxes[1] must be a table"),
    ],
)
def test_from_table_rejects_bad_boxes(box, expected):
    boxes = [{"min": [3.0, 1.0, 0.0], "max": [4.0, 2.0, 1.0]}, box]
    with pytest.raises(ValueError, match="^bad.toml: ") as err:
        World.from_table(table(boxes=boxes), source="bad.toml")
    assert expected in str(err.value)


def test_box_touching_the_bounds_is_fine():
    w = World.from_table(table(boxes=[{"min": [0, 0, 0], "max": [6, 0.2, 2]}]))
    assert len(w.boxes) == 1


def test_load_world_names_the_file(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text(
        'name = "g"\nbounds_min = [0, 0, 0]\nbounds_max = [4, 4, 2]\nstart = [1, 1, 1]\n'
        "[[boxes]]\nmin = [2, 2, 0]\nmax = [3, 3, 2]\n"
    )
    w = load_world(good)
    assert w.name == "g" and w.boxes == (Box((2.0, 2.0, 0.0), (3.0, 3.0, 2.0)),)
    assert w.source == str(good)

    bad = tmp_path / "bad.toml"
    bad.write_text('name = "b"\nbounds_min = [0, 0, 0\n')
    with pytest.raises(ValueError, match=r"bad\.toml: not valid TOML"):
        load_world(bad)

    unknown = tmp_path / "unknown.toml"
    unknown.write_text(good.read_text() + "colour = 3\n")
    with pytest.raises(ValueError, match=r"unknown\.toml: .*'colour' is not a box key"):
        load_world(unknown)  # after [[boxes]], a key belongs to the box table

    with pytest.raises(ValueError, match="not found"):
        load_world(tmp_path / "missing.toml")


def test_bundled_worlds_resolve():
    assert DEFAULT_WORLD == "office"
    assert world_path(DEFAULT_WORLD) == WORLDS_DIR / "office.toml"
    for name in BUNDLED:
        assert load_world(name).name == name
        assert load_world(world_path(name)).name == name
    with pytest.raises(ValueError, match="no bundled world 'moon'.*office"):
        world_path("moon")


# --------------------------------------------------------------------------------------------
# Occupancy
# --------------------------------------------------------------------------------------------


def brute_force_occupied(world: World, grid) -> np.ndarray:
    """Reference: voxel by voxel, positive-volume overlap with a box or with the outside."""
    occ = np.zeros(grid.shape, dtype=bool)
    v = grid.voxel_size_m
    eps = 1e-9
    lo_b, hi_b = np.asarray(world.bounds_min_m), np.asarray(world.bounds_max_m)
    for ijk in itertools.product(*(range(n) for n in grid.shape)):
        lo = grid.origin + np.asarray(ijk) * v
        hi = lo + v
        outside = np.any(lo < lo_b - eps) or np.any(hi > hi_b + eps)
        hit = any(
            np.all(lo < np.asarray(b.max_m) - eps) and np.all(hi > np.asarray(b.min_m) + eps)
            for b in world.boxes
        )
        occ[ijk] = outside or hit
    return occ


def test_grid_is_the_bounds_padded_by_one_voxel():
    w = World.from_table(table(boxes=None))
    g = w.grid(0.2)
    assert g.origin_m == pytest.approx((-0.2, -0.2, -0.2))
    assert g.shape == (32, 22, 12)  # 6/0.2 + 2, 4/0.2 + 2, 2/0.2 + 2
    lo, hi = w.map_bounds(0.2)
    assert lo == pytest.approx((-0.2, -0.2, -0.2)) and hi == pytest.approx((6.2, 4.2, 2.2))
    params = MapParams().with_bounds(lo, hi)
    assert params.bounds_max_m == pytest.approx((6.2, 4.2, 2.2))
    occ = w.occupied(g)
    inner = np.zeros(g.shape, dtype=bool)
    inner[1:-1, 1:-1, 1:-1] = True
    assert np.array_equal(occ, ~inner)  # exactly the padding layer is solid


def test_occupied_uses_overlap_not_centres():
    # A 0.1 m wall at x [2.0, 2.1] claims exactly the 0.2 m voxel column x [2.0, 2.2]; a box
    # whose faces lie on voxel faces claims no neighbour.
    w = World.from_table(
        table(
            boxes=[
                {"min": [2.0, 0.0, 0.0], "max": [2.1, 4.0, 2.0]},
                {"min": [4.0, 1.0, 0.0], "max": [5.0, 2.0, 1.0]},
            ]
        )
    )
    g = w.grid(0.2)
    occ = w.occupied(g)
    inside = occ[1:-1, 1:-1, 1:-1]
    wall_i = 10  # x [2.0, 2.2] is voxel 11 of the padded grid, 10 of the inside
    assert inside[wall_i].all()
    assert not inside[wall_i - 1].any() and not inside[wall_i + 1].any()
    box = np.zeros(inside.shape, dtype=bool)
    box[20:25, 5:10, 0:5] = True  # x 4..5, y 1..2, z 0..1 in 0.2 m voxels
    rest = inside.copy()
    rest[wall_i] = False
    assert np.array_equal(rest, box)


@pytest.mark.parametrize("voxel", [0.2, 0.25, 0.3, 0.45])
def test_occupied_matches_brute_force(voxel):
    rng = np.random.default_rng(int(voxel * 100))
    boxes = []
    for _ in range(8):
        lo = np.round(rng.uniform([0.3, 0.3, 0.3], [5.5, 3.5, 1.5]), 1)
        hi = np.minimum(np.round(lo + rng.uniform(0.1, 1.5, 3), 1), [6.0, 4.0, 2.0])
        boxes.append({"min": lo.tolist(), "max": hi.tolist()})
    w = World.from_table(table(boxes=boxes, start=[0.05, 0.05, 0.05]))
    # Also a grid that does not start on the bounds: a different origin.
    offset = VoxelGrid.covering((-0.33, -0.1, 0.07), (6.4, 4.3, 2.1), voxel)
    for grid in (w.grid(voxel), offset):
        assert np.array_equal(w.occupied(grid), brute_force_occupied(w, grid))


# --------------------------------------------------------------------------------------------
# Observable voxels
# --------------------------------------------------------------------------------------------


def test_observable_counts_by_hand():
    # 6 x 6 x 2 m at 0.5 m voxels: 12 x 12 x 4 inside, padded to 14 x 14 x 6.
    # A sealed 2 x 2 m ring of 0.5 m walls at x, y in [3, 5] (its 1 x 1 m inside is free but
    # unreachable) and a solid 1.5 m cube on the floor at x, y in [0.5, 2.0].
    boxes = [
        {"min": [3.0, 3.0, 0.0], "max": [5.0, 3.5, 2.0]},
        {"min": [3.0, 4.5, 0.0], "max": [5.0, 5.0, 2.0]},
        {"min": [3.0, 3.5, 0.0], "max": [3.5, 4.5, 2.0]},
        {"min": [4.5, 3.5, 0.0], "max": [5.0, 4.5, 2.0]},
        {"min": [0.5, 0.5, 0.0], "max": [2.0, 2.0, 1.5]},
    ]
    w = World.from_table(table(bounds_max=[6.0, 6.0, 2.0], start=[0.25, 5.0, 1.0], boxes=boxes))
    g = w.grid(0.5)
    assert g.shape == (14, 14, 6)
    free_obs, occ_obs = w.observable(g)
    # Free inside: 576 voxels, less the ring's 4 x 4 footprint x 4 layers, less the cube's 27.
    assert free_obs.sum() == 576 - 64 - 27
    # Not reached: the ring's inside, 2 x 2 x 4.
    assert (~w.occupied(g) & ~free_obs).sum() == 16
    floor = 144 - 16 - 9  # under the free part: not under the ring nor under the cube
    ceiling = 144 - 16  # the cube does not reach the ceiling
    outer_walls = 4 * 12 * 4
    ring = 12 * 4  # every ring voxel has a face outside the ring
    cube = 27 - 2  # all but the centres of its bottom and middle layers
    assert occ_obs.sum() == floor + ceiling + outer_walls + ring + cube
    assert not (free_obs & occ_obs).any()
    # The ring's inside is free but unreached; the ring's west wall is seen from outside.
    inner = tuple(g.index_of(np.array([[3.75, 3.75, 1.0]]))[0])
    assert not free_obs[inner] and not occ_obs[inner] and not w.occupied(g)[inner]
    west_ring = tuple(g.index_of(np.array([[3.25, 3.75, 1.0]]))[0])
    assert occ_obs[west_ring]


def test_observable_rejects_an_occupied_start_voxel():
    w = World.from_table(
        table(start=[1.1, 1.0, 1.0], boxes=[{"min": [1.2, 0.0, 0.0], "max": [2.0, 4.0, 2.0]}])
    )
    w.observable(w.grid(0.1))  # start voxel x [1.1, 1.2] is free at 0.1 m
    with pytest.raises(ValueError, match="start's voxel .* is occupied at 0.5 m"):
        w.observable(w.grid(0.5))


# --------------------------------------------------------------------------------------------
# Distances
# --------------------------------------------------------------------------------------------


def test_obstacle_distance_by_hand():
    w = World.from_table(table())  # box x [3, 4], y [1, 2], z [0, 1]; bounds 6 x 4 x 2
    points = np.array(
        [
            [1.0, 1.0, 1.0],  # 1 m from the west wall, the south wall, the ceiling, the floor
            [2.5, 1.5, 0.5],  # 0.5 m in front of the box's west face
            [2.7, 0.7, 1.3],  # off the box's corner by (0.3, 0.3, 0.3); walls 0.7 away
            [3.5, 1.5, 0.5],  # inside the box
            [3.5, 1.5, 1.0],  # on its top face
            [5.9, 3.0, 1.0],  # 0.1 m from the east wall
            [7.0, 3.0, 1.0],  # outside the bounds
            [3.0, 2.0, 1.8],  # 0.2 from the ceiling, 0.8 above the box's edge
        ]
    )
    expected = [1.0, 0.5, math.sqrt(0.27), 0.0, 0.0, 0.1, 0.0, 0.2]
    assert w.obstacle_distance(points) == pytest.approx(expected, abs=1e-12)
    assert w.obstacle_distance(points.reshape(2, 4, 3)).shape == (2, 4)
    assert float(w.obstacle_distance(points[1])) == pytest.approx(0.5)


def test_segment_distance_is_exact():
    w = load_world("test_room")
    rng = np.random.default_rng(7)
    a = rng.uniform([0.2, 0.2, 0.2], [7.8, 5.8, 2.8], (400, 3))
    b = a + rng.normal(0.0, 1.5, (400, 3))
    b[:40] = a[:40]  # degenerate segments
    b[40:80, 1:] = a[40:80, 1:]  # axis-aligned segments
    exact = w.segment_distance(a, b)
    t = np.linspace(0.0, 1.0, 2001)
    sampled = w.obstacle_distance(a[:, None] + t[None, :, None] * (b - a)[:, None]).min(axis=1)
    # The sampled minimum is an upper bound, and within (step / 2) of the exact one.
    step = np.linalg.norm(b - a, axis=1) / 2000
    assert np.all(exact <= sampled + 1e-12)
    assert np.all(sampled - exact <= step / 2 + 1e-9)
    assert np.array_equal(exact[:40], w.obstacle_distance(a[:40]))
    for clearance in (0.0, 0.3, 0.6, 1.0):
        assert np.array_equal(w.segment_clear(a, b, clearance), exact >= clearance)


def test_segment_distance_by_hand():
    w = World.from_table(table())  # box x [3, 4], y [1, 2], z [0, 1]
    a = np.array([[2.0, 3.0, 1.0], [1.0, 1.5, 1.4], [1.0, 0.7, 1.0]])
    b = np.array([[5.0, 3.0, 1.0], [5.0, 1.5, 1.4], [2.9, 0.7, 1.0]])
    # 1 m north of the box (and 1 m from the north wall, floor, ceiling); 0.4 m above the box;
    # ending 0.1 m short of the box's west face and 0.3 m south of its south face.
    assert w.segment_distance(a, b) == pytest.approx([1.0, 0.4, math.hypot(0.1, 0.3)])


# --------------------------------------------------------------------------------------------
# The bundled worlds
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", BUNDLED)
def test_bundled_world_is_sound(name):
    w = load_world(name)
    coords = np.array([c for b in w.boxes for c in (*b.min_m, *b.max_m)])
    assert np.allclose(coords * 10, np.round(coords * 10), atol=1e-9)  # on 0.1 m multiples
    assert float(w.obstacle_distance(np.asarray(w.start_m))) >= 1.0  # start well clear
    g = w.grid(0.2)
    occ = w.occupied(g)
    free_obs, occ_obs = w.observable(g, occ)
    # No sealed pockets: every free voxel is connected to the start.
    assert np.array_equal(free_obs, ~occ)
    assert not (occ_obs & ~occ).any() and not occ_obs[0, 0, 0]  # a corner of the padding
    # Everything is reachable at flight height with 0.4 m clearance (4-connected cells).
    xs, ys, _ = g.centers()
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    layer = np.stack([gx, gy, np.full_like(gx, w.start_m[2])], axis=-1)
    clear = w.obstacle_distance(layer) >= 0.4
    _, n = ndimage.label(clear)
    assert n == 1, f"{n} separate regions at flight height"
    if name != "test_room":
        floor_m2 = w.extent_m[0] * w.extent_m[1]
        assert 300 <= floor_m2 <= 1000
        assert 3.0 <= w.extent_m[2] <= 4.0
        assert 1e5 <= g.n_voxels <= 1e6
        # Real rooms: some of the flight layer is far from walls, some of it is not.
        assert 0.3 < clear.mean() < 0.9
