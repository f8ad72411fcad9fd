"""Algorithm 2 (octree partition) against a brute-force recursion on random maps."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tacflight.exploration.octree import children, partition, split_mask
from tacflight.mapping import OCCUPIED, UNEXPLORED, VoxelMap
from tacflight.params import ExplorationParams, MapParams


def brute_force_leaves(state: np.ndarray, params: ExplorationParams, voxel: float) -> list:
    """Algorithm 2 written out recursively, counting by summing the state array directly."""
    leaves = []

    def counts(lo, hi):
        block = state[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
        return block.size, int(np.sum(block != UNEXPLORED)), int(np.sum(block == OCCUPIED))

    def divide(lo, hi, depth):
        mid = [lo[a] + (hi[a] - lo[a]) // 2 for a in range(3)]
        for bits in range(8):
            c_lo = [mid[a] if bits >> a & 1 else lo[a] for a in range(3)]
            c_hi = [hi[a] if bits >> a & 1 else mid[a] for a in range(3)]
            n, e, o = counts(c_lo, c_hi)
            edges = [c_hi[a] - c_lo[a] for a in range(3)]
            line9 = (
                e / n < params.coverage_ratio and min(edges) * voxel / 2 >= params.min_half_edge_m
            )
            line10 = (
                e >= params.split_min_explored_voxels or o / n >= params.split_min_occupied_ratio
            )
            if line9 and line10 and min(edges) >= 2:
                divide(c_lo, c_hi, depth + 1)
            else:
                leaves.append((tuple(c_lo), tuple(c_hi), n, e, o))

    lo, hi = [0, 0, 0], list(state.shape)
    n, e, o = counts(lo, hi)
    if e / n < params.coverage_ratio and min(hi) >= 2:
        divide(lo, hi, 1)
    else:
        leaves.append((tuple(lo), tuple(hi), n, e, o))
    return sorted(leaves)


def make_map(rng: np.random.Generator, shape, voxel: float, p_explored: float, p_occ: float):
    vm = VoxelMap(
        MapParams(
            voxel_size_m=voxel,
            bounds_min_m=(0.0, 0.0, 0.0),
            bounds_max_m=tuple(float(s) * voxel for s in shape),
        )
    )
    assert vm.shape == tuple(shape)
    # Clustered exploration, so that every branch of Algorithm 2 is taken.
    centre = rng.uniform(0, shape)
    ijk = np.argwhere(np.ones(shape, dtype=bool))
    d = np.linalg.norm(ijk - centre, axis=1) / max(shape)
    explored = rng.random(len(ijk)) < p_explored * (1.5 - d)
    occ = explored & (rng.random(len(ijk)) < p_occ)
    vm.set_state(ijk[explored & ~occ], 1)
    vm.set_state(ijk[occ], OCCUPIED)
    return vm


@settings(max_examples=40)
@given(
    seed=st.integers(0, 2**31),
    shape=st.tuples(st.integers(1, 24), st.integers(1, 24), st.integers(1, 12)),
    p_explored=st.floats(0.0, 1.0),
    p_occ=st.floats(0.0, 0.5),
    mu1=st.floats(0.3, 0.99),
    mu3=st.sampled_from([0.1, 0.2, 0.3, 0.5]),
    mu4=st.integers(0, 40),
    mu5=st.floats(0.01, 0.6),
)
def test_partition_matches_brute_force(seed, shape, p_explored, p_occ, mu1, mu3, mu4, mu5):
    rng = np.random.default_rng(seed)
    voxel = 0.2
    vm = make_map(rng, shape, voxel, p_explored, p_occ)
    params = ExplorationParams(
        coverage_ratio=mu1,
        min_half_edge_m=mu3,
        split_min_explored_voxels=mu4,
        split_min_occupied_ratio=mu5,
    )
    part = partition(vm.shape, vm.box_counts, params, voxel)
    got = sorted(
        (tuple(lo), tuple(hi), int(n), int(e), int(o))
        for lo, hi, n, e, o in zip(
            part.lo.tolist(),
            part.hi.tolist(),
            part.total,
            part.explored,
            part.occupied,
            strict=True,
        )
    )
    assert got == brute_force_leaves(vm.state, params, voxel)
    # The leaves tile the grid: every voxel lies in exactly one.
    cover = np.zeros(vm.shape, dtype=int)
    for lo, hi in zip(part.lo, part.hi, strict=True):
        cover[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]] += 1
    assert np.all(cover == 1)


def test_children_halve_odd_edges_floor_then_ceil() -> None:
    lo, hi = children(np.array([[0, 2, 4]]), np.array([[7, 4, 9]]))
    sizes = hi - lo
    assert set(map(tuple, sizes.tolist())) == {
        (a, b, c) for a in (3, 4) for b in (1,) for c in (2, 3)
    }
    # The lower child on each axis gets floor(n / 2).
    assert tuple(sizes[0]) == (3, 1, 2)
    assert tuple(sizes[-1]) == (4, 1, 3)
    assert np.all(sizes > 0)


def test_children_keep_the_aspect_ratio_within_a_voxel() -> None:
    shape = np.array([100, 60, 16])
    lo, hi = np.zeros((1, 3), dtype=np.int64), shape[None, :]
    for depth in range(1, 4):
        lo, hi = children(lo, hi)
        assert np.all(np.abs((hi - lo) - shape / 2**depth) < 1.0)


def test_never_splits_below_a_whole_voxel() -> None:
    params = ExplorationParams(min_half_edge_m=0.01, split_min_explored_voxels=0)
    edges = np.array([[1, 8, 8], [2, 2, 2]])
    split = split_mask(np.array([64, 8]), np.zeros(2), np.zeros(2), edges, 0.2, params)
    assert split.tolist() == [False, True]


def test_unexplored_map_is_one_partition_per_root_split() -> None:
    # Nothing explored: P_0 is divided (line 2) but no child meets line 10.
    vm = make_map(np.random.default_rng(0), (16, 16, 8), 0.2, 0.0, 0.0)
    part = partition(vm.shape, vm.box_counts, ExplorationParams(), 0.2)
    assert len(part) == 8
    assert np.all(part.depth == 1)


def test_fully_explored_map_is_not_divided() -> None:
    vm = make_map(np.random.default_rng(0), (8, 8, 4), 0.2, 0.0, 0.0)
    vm.set_state(np.argwhere(np.ones(vm.shape, dtype=bool)), 1)
    part = partition(vm.shape, vm.box_counts, ExplorationParams(), 0.2)
    assert len(part) == 1 and part.depth[0] == 0


def test_counts_are_asked_once_per_level() -> None:
    # The recursion is vectorised level by level, so a re-partition makes O(depth) calls to the
    # O(1)-per-box count function whatever the number of boxes.
    vm = make_map(np.random.default_rng(3), (64, 64, 32), 0.2, 0.6, 0.1)
    calls = []

    def counts(lo, hi):
        calls.append(len(lo))
        return vm.box_counts(lo, hi)

    params = ExplorationParams(min_half_edge_m=0.2, split_min_explored_voxels=5)
    part = partition(vm.shape, counts, params, 0.2)
    assert len(part) > 100
    assert len(calls) == int(part.depth.max()) + 1


@pytest.mark.parametrize("mu1", [0.5, 0.97])
def test_leaves_that_were_not_split_fail_a_condition(mu1: float) -> None:
    vm = make_map(np.random.default_rng(5), (32, 24, 12), 0.2, 0.7, 0.1)
    params = ExplorationParams(coverage_ratio=mu1, split_min_explored_voxels=10)
    part = partition(vm.shape, vm.box_counts, params, 0.2)
    again = split_mask(part.total, part.explored, part.occupied, part.hi - part.lo, 0.2, params)
    assert not again[part.depth > 0].any()
