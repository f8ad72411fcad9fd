"""The map as an OctoMap binary tree (``.bt``), the file ``octovis`` and ``octomap_server`` load.

:func:`encode_bt` turns the voxel states (unexplored, free, occupied) into the bytes OctoMap's
``OcTree::writeBinary`` writes for the same voxels, on numpy alone: the onboard computer needs
no OctoMap library to save its map. Writing them is the callers' (``guidance.save_map``, the
daemon, the ground station): the mapping does no I/O.

The format (OctoMap's ``OccupancyOcTreeBase::writeBinaryNode``, checked against the library's
own reader and writer in ``tests/mapping/test_octomap_bt.py``):

* a text header: the line ``# Octomap OcTree binary file``, comment lines starting with ``#``,
  then ``id OcTree``, ``size N`` (the number of nodes of the tree, the root included),
  ``res R`` (the voxel edge [m], as C++ prints a double) and ``data``, each on its own line;
* the tree depth first, from the root: each inner node is two bytes, 2 bits per child
  (children 0-3 in the first byte, 4-7 in the second; child i's bits are bits 2i and 2i + 1
  of its byte, bit 0 the lowest: neither set, no child (unknown); bit 2i alone, a free leaf;
  bit 2i + 1 alone, an occupied leaf; both, an inner node, whose own two bytes follow those
  of its earlier siblings' subtrees, in child order).

The tree is OctoMap's: 16 levels below the root, a voxel's key along each axis
``floor(x / res) + 32768``, the child index at each level ``bx + 2 by + 4 bz`` from that
level's bit of the three keys. As OctoMap writes it, the tree is pruned first: eight leaf
children of equal state become one leaf of their parent (a free room's interior is a few
large cubes). The binary format holds states, not probabilities: a reader gives a free leaf
OctoMap's lower clamping log-odds and an occupied one its upper.

The map's frame is ENU [m], as the octree's (OctoMap has no frame of its own; ROS's ``map``
frame is ENU too). OctoMap's voxels are those of the lattice through 0; a voxel of this map
goes to the OctoMap voxel its centre lies in, which is itself when the grid's origin lies on
that lattice (a multiple of the voxel edge, as for the bundled worlds); otherwise the saved
map is shifted by at most half a voxel along each axis where it is not (by exactly half, up,
when the origin lies half a voxel off the lattice, as the daemon's map volume does when the
vehicle boots at such an offset).
"""

from __future__ import annotations

import numpy as np

from tacflight.mapping.voxel_map import FREE, OCCUPIED

TREE_DEPTH = 16
"""OctoMap's levels below the root."""

KEY_OFFSET = 1 << (TREE_DEPTH - 1)
"""OctoMap's key of the voxel whose minimum corner is at 0 (``tree_max_val``)."""

FILE_HEADER = "# Octomap OcTree binary file"
"""The first line OctoMap's reader requires."""

_TIE_VOXELS = 1e-6
"""A voxel centre within this many voxels below a face of OctoMap's voxels counts as on it."""

_FREE_CODE, _OCCUPIED_CODE, _INNER_CODE = 1, 2, 3
"""A child's 2-bit code, as the integer value of its two bits (low bit first)."""


def encode_bt(state: np.ndarray, origin_m: np.ndarray | tuple[float, float, float],
              voxel_size_m: float) -> bytes:
    """The ``.bt`` file (bytes) of the voxel ``state`` grid (nx, ny, nz) (``UNEXPLORED``,
    ``FREE``, ``OCCUPIED``) whose minimum corner is ``origin_m`` (3,) [m, ENU] and voxel edge
    ``voxel_size_m`` [m] (module docstring). Unexplored voxels are left out (unknown to
    OctoMap); a map with no known voxel gives an empty tree (``size 0``, no data).

    Raises ``ValueError`` for a grid that is not 3-D, a voxel edge that is not a positive
    finite number, or a map reaching beyond OctoMap's key range (±32768 voxels from 0)."""
    state = np.asarray(state)
    if state.ndim != 3:
        raise ValueError(f"state must be a 3-D grid of voxel states, got shape {state.shape}")
    h = float(voxel_size_m)
    if not (np.isfinite(h) and h > 0.0):
        raise ValueError(f"voxel_size_m must be a positive finite number, got {voxel_size_m!r}")
    origin = np.asarray(origin_m, dtype=float).reshape(3)
    occupied = state == OCCUPIED
    known = occupied | (state == FREE)
    ijk = np.argwhere(known)
    if len(ijk) == 0:
        return _header(0, h)
    # One integer shift for the whole grid, the OctoMap key of voxel (0, 0, 0): the voxel its
    # centre lies in (a centre on a face of OctoMap's voxels, as when the origin is half a
    # voxel off the lattice, goes to the voxel above the face). Per voxel, floor(centre / h)
    # would round such centres either way, and two voxels could share a key.
    shift = np.floor(origin / h + 0.5 + _TIE_VOXELS).astype(np.int64) + KEY_OFFSET
    keys = ijk + shift
    if keys.min() < 0 or keys.max() >= 2 * KEY_OFFSET:
        lo, hi = origin + (ijk.min(axis=0) + 0.5) * h, origin + (ijk.max(axis=0) + 0.5) * h
        raise ValueError(
            f"the map spans {lo.round(2).tolist()} to {hi.round(2).tolist()} m: beyond OctoMap's "
            f"key range, ±{KEY_OFFSET * h:g} m from 0 at a voxel of {h:g} m")
    codes = _morton(keys)
    kinds = np.where(occupied[known], _OCCUPIED_CODE, _FREE_CODE).astype(np.int64)
    order = np.argsort(codes, kind="stable")
    codes, kinds = codes[order], kinds[order]

    # Bottom-up, one level at a time: group the nodes of a level by parent; a parent of eight
    # leaves of one state is pruned into a leaf of that state, any other is an inner node with
    # the 2-bit codes of its children. (OctoMap never prunes the root; nor can this: eight
    # uniform leaves under the root would be a grid of 65,536 voxels a side.)
    inner_depth: list[np.ndarray] = []
    inner_code: list[np.ndarray] = []
    inner_word: list[np.ndarray] = []
    n_nodes = 1  # the root
    for depth in range(TREE_DEPTH, 0, -1):
        parent = codes >> 3
        child = codes & 7
        starts = np.flatnonzero(np.r_[True, parent[1:] != parent[:-1]])
        uniq = parent[starts]
        count = np.diff(np.r_[starts, len(parent)])
        leaf = kinds != _INNER_CODE
        all_leaves = np.add.reduceat(leaf.astype(np.int64), starts) == count
        lo_kind = np.minimum.reduceat(kinds, starts)
        hi_kind = np.maximum.reduceat(kinds, starts)
        prune = (count == 8) & all_leaves & (lo_kind == hi_kind)
        word = np.add.reduceat(kinds << (2 * child), starts)
        keep = ~prune
        inner_depth.append(np.full(int(keep.sum()), depth - 1, dtype=np.int64))
        inner_code.append(uniq[keep])
        inner_word.append(word[keep])
        n_nodes += int(count[keep].sum())
        codes = uniq
        kinds = np.where(prune, lo_kind, _INNER_CODE)

    # Depth first from the root: a node before its subtree, siblings in child order, which is
    # the order of the node codes padded to the leaf level (a node before its descendants).
    depths = np.concatenate(inner_depth)
    padded = np.concatenate(inner_code) << (3 * (TREE_DEPTH - depths))
    words = np.concatenate(inner_word)[np.lexsort((depths, padded))]
    return _header(n_nodes, h) + words.astype("<u2").tobytes()


def _morton(keys: np.ndarray) -> np.ndarray:
    """(K,) int64: the keys' (K, 3) bits interleaved, level by level from the root, 3 bits per
    level (x the lowest): the path of child indices from the root to the voxel."""
    code = np.zeros(len(keys), dtype=np.int64)
    for b in range(TREE_DEPTH):
        for axis in range(3):
            code |= ((keys[:, axis] >> b) & 1) << (3 * b + axis)
    return code


def _header(n_nodes: int, voxel_size_m: float) -> bytes:
    # ``res`` as C++'s default stream formatting of a double prints it (6 significant digits,
    # like %g), so that the reader gets the resolution OctoMap would have written.
    return (f"{FILE_HEADER}\n# written by tacflight: frame ENU [m]\n"
            f"id OcTree\nsize {n_nodes}\nres {voxel_size_m:g}\ndata\n").encode("ascii")
