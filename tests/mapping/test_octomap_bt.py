"""The map as an OctoMap ``.bt`` file, against the OctoMap library's own writer and reader."""

from pathlib import Path

import numpy as np
import octomap
import pytest

from tacflight.mapping import FREE, OCCUPIED, UNEXPLORED, VoxelMap
from tacflight.mapping.octomap_bt import FILE_HEADER, encode_bt
from tacflight.params import MapParams

H = 0.2


def _grid(seed: int = 1) -> np.ndarray:
    """Random states with a free 8-voxel cube aligned to OctoMap's lattice (pruned into one
    leaf when the grid's origin is on the lattice) and a 2-voxel occupied cube."""
    rng = np.random.default_rng(seed)
    state = rng.choice([UNEXPLORED, FREE, OCCUPIED], size=(20, 14, 9),
                       p=[0.3, 0.5, 0.2]).astype(np.uint8)
    state[0:8, 0:8, 0:8] = FREE
    state[8:10, 8:10, 0:2] = OCCUPIED
    return state


def _centres(origin: np.ndarray, shape: tuple[int, ...], voxel: float = H) -> np.ndarray:
    ijk = np.stack(np.meshgrid(*(np.arange(n) for n in shape), indexing="ij"), -1)
    return origin + (ijk.reshape(-1, 3) + 0.5) * voxel


def _library_bt(state: np.ndarray, origin: np.ndarray, path: Path) -> bytes:
    """What OctoMap writes for the same voxels (log-odds driven to its clamping bounds)."""
    tree = octomap.OcTree(H)
    centres = _centres(origin, state.shape)
    for c, s in zip(centres, state.reshape(-1), strict=True):
        if s != UNEXPLORED:
            tree.updateNode(c, 10.0 if s == OCCUPIED else -10.0)
    tree.writeBinary(str(path).encode())
    return path.read_bytes()


def _fields(data: bytes) -> tuple[dict[str, str], bytes]:
    head, tree = data.split(b"\ndata\n", 1)
    lines = head.decode("ascii").splitlines()
    assert lines[0] == FILE_HEADER
    return dict(line.split(" ", 1) for line in lines if not line.startswith("#")), tree


def _read_states(path: Path, origin: np.ndarray, shape: tuple[int, ...],
                 voxel: float = H) -> np.ndarray:
    """The state OctoMap's reader gives each voxel centre of the grid (origin ``origin``,
    voxel edge ``voxel``, ``shape``) from the ``.bt`` file ``path``; a centre on a face of
    OctoMap's voxels is looked up in the voxel above it, where the writer puts it."""
    tree = octomap.OcTree(1.0)  # the file's resolution replaces it
    assert tree.readBinary(str(path).encode())  # False on a node count that does not add up
    assert tree.getResolution() == pytest.approx(voxel)
    assert tree.size() == int(_fields(path.read_bytes())[0]["size"])
    out = np.empty(int(np.prod(shape)), dtype=np.uint8)
    for n, c in enumerate(_centres(origin, shape, voxel) + 1e-3 * voxel):
        node = tree.search(c)
        try:
            out[n] = OCCUPIED if tree.isNodeOccupied(node) else FREE
        except octomap.NullPointerException:
            out[n] = UNEXPLORED
    return out.reshape(shape)


@pytest.mark.parametrize("origin", [(-1.6, -0.4, 0.0), (0.0, 0.0, 0.0), (4.0, 2.2, 0.4)])
def test_the_file_is_the_one_octomap_writes_for_the_same_voxels(tmp_path, origin) -> None:
    # On OctoMap's lattice the tree is OctoMap's own: the node count, the resolution and the
    # pruned tree's bytes (the first origin straddles 0, so the root has several children).
    state, origin = _grid(), np.array(origin)
    ours = encode_bt(state, origin, H)
    ref = _library_bt(state, origin, tmp_path / "ref.bt")
    (ours_fields, ours_tree), (ref_fields, ref_tree) = _fields(ours), _fields(ref)
    assert ours_fields == ref_fields
    assert ours_tree == ref_tree


def test_a_uniform_cube_on_the_lattice_is_pruned_into_one_leaf() -> None:
    # 8 x 8 x 8 free voxels from 0: keys 32768-32775, the subtree of one node 13 levels below
    # the root; pruned, that node is a free leaf, with one inner node per level above it.
    state = np.full((8, 8, 8), FREE, dtype=np.uint8)
    fields, tree_bytes = _fields(encode_bt(state, (0.0, 0.0, 0.0), H))
    assert fields["size"] == "14"
    # The root's child 7 (all three keys >= 32768) is inner; then child 0 down to depth 12,
    # whose child 0 is the free leaf (its bit 0 alone).
    words = np.frombuffer(tree_bytes, dtype="<u2")
    assert words.tolist() == [3 << 14] + [3] * 11 + [1]
    # One voxel unknown: its parent (7 leaves) and that parent's parent and grandparent (one
    # inner child each) stay; their other children are pruned leaves. The root, depths 1-13,
    # 8 nodes at depth 14, 8 at depth 15, 7 leaves at depth 16: 1 + 13 + 8 + 8 + 7.
    state[7, 7, 7] = UNEXPLORED
    assert _fields(encode_bt(state, (0.0, 0.0, 0.0), H))[0]["size"] == "37"


def test_octomaps_reader_gives_every_voxel_its_state(tmp_path) -> None:
    state, origin = _grid(seed=2), np.array([-1.6, -0.4, 0.0])
    path = tmp_path / "map.bt"
    path.write_bytes(encode_bt(state, origin, H))
    np.testing.assert_array_equal(_read_states(path, origin, state.shape), state)


@pytest.mark.parametrize("origin", [(0.05, -0.13, 0.09), (-1.5, -3.0, 0.1)])
def test_an_origin_off_the_lattice_puts_each_voxel_where_its_centre_is(tmp_path, origin) -> None:
    # The grid's voxels straddle OctoMap's; each lands in the one holding its centre. Half a
    # voxel off (the second origin, in x and z), every centre is on a face of OctoMap's voxels,
    # and each voxel goes to the one above: still one voxel each, and a tree OctoMap reads.
    state, origin = _grid(seed=3), np.array(origin)
    path = tmp_path / "map.bt"
    path.write_bytes(encode_bt(state, origin, H))
    np.testing.assert_array_equal(_read_states(path, origin, state.shape), state)


def test_a_map_with_nothing_known_is_an_empty_tree(tmp_path) -> None:
    state = np.full((4, 4, 4), UNEXPLORED, dtype=np.uint8)
    fields, tree_bytes = _fields(encode_bt(state, (0.0, 0.0, 0.0), H))
    ref_fields, ref_bytes = _fields(_library_bt(state, np.zeros(3), tmp_path / "ref.bt"))
    assert fields == ref_fields == {"id": "OcTree", "size": "0", "res": "0.2"}
    assert tree_bytes == ref_bytes == b""


def test_bad_input_is_named() -> None:
    with pytest.raises(ValueError, match="3-D grid"):
        encode_bt(np.zeros((4, 4), dtype=np.uint8), (0.0, 0.0, 0.0), H)
    with pytest.raises(ValueError, match="voxel_size_m"):
        encode_bt(np.zeros((2, 2, 2), dtype=np.uint8), (0.0, 0.0, 0.0), 0.0)
    far = np.full((2, 2, 2), FREE, dtype=np.uint8)
    with pytest.raises(ValueError, match="key range"):
        encode_bt(far, (7000.0, 0.0, 0.0), H)  # 35,000 voxels from 0


def test_save_map_writes_a_voxel_map_as_bt(tmp_path) -> None:
    from tacflight.guidance import save_map

    m = VoxelMap(MapParams(voxel_size_m=H, bounds_min_m=(0.0, 0.0, 0.0),
                           bounds_max_m=(2.0, 1.6, 1.0)))
    ijk = np.array([[1, 2, 3], [4, 5, 1], [9, 7, 4]])
    m.set_state(ijk, OCCUPIED)
    m.set_state(np.array([[0, 0, 0], [2, 2, 2]]), FREE)
    written = save_map(m, tmp_path / "out" / "map.bt")
    assert written == tmp_path / "out" / "map.bt"
    np.testing.assert_array_equal(_read_states(written, m.grid.origin, m.state.shape), m.state)
