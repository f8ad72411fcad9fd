"""Algorithm 2: the octree partition of P_0 (paper II-B).

P_0 is the smallest box containing V, i.e. the whole voxel grid. A box P_i is divided into 8
children (one octree level) when

    n_explored / n < μ1  and  ℓ_min / 2 ≥ μ3                                  (line 9)
    and ( n_explored ≥ μ4  or  n_occupied / n ≥ μ5 )                          (line 10)

where ℓ_min is the smallest edge [m]; P_0 itself is divided on the first condition's explored
ratio alone (lines 2-3). n_occupied counts voxels in O (the map knows no other occupied
voxels). The leaves are the partitions {P_1, ..., P_nP}.

Boxes are half-open ranges of voxel indices [lo, hi) on each axis, so every partition is a
union of whole voxels and the leaves tile the grid. Halving an edge of n voxels gives a lower
child of ⌊n/2⌋ and an upper child of ⌈n/2⌉ voxels: both are the nearest whole numbers to n/2,
so each child's edges stay within one voxel of P_0's aspect ratio scaled by 2^-depth. A box is
never divided unless every edge has at least 2 voxels (nothing is split below a whole voxel).

Counts come from an O(1) box-count function (``VoxelMap.box_counts``, 3-D summed-area tables)
and the recursion runs level by level with all the boxes of a level counted in one vectorised
call, so a full re-partition of a 10^6-voxel map costs a few milliseconds.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from tacflight.params import ExplorationParams

BoxCounts = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]
"""``counts(lo (M, 3), hi (M, 3)) -> (total, explored, occupied)``, each int (M,), over the
half-open voxel boxes [lo, hi)."""

_CHILD_BITS = ((np.arange(8)[:, None] >> np.arange(3)[None, :]) & 1).astype(bool)  # (8, 3)


@dataclass(frozen=True)
class Partition:
    """The leaves {P_i} of Algorithm 2, each a half-open box of voxel indices.

    ``lo``, ``hi``: (M, 3) int64 corners, box = [lo, hi). ``total``, ``explored``,
    ``occupied``: (M,) int64 counts of voxels, explored voxels and voxels in O. ``depth``:
    (M,) octree level (0 for P_0). ``origin_m``, ``voxel_size_m``: the grid's, to place the
    boxes in the world. The leaves tile the grid without overlap.
    """

    lo: np.ndarray
    hi: np.ndarray
    total: np.ndarray
    explored: np.ndarray
    occupied: np.ndarray
    depth: np.ndarray
    origin_m: np.ndarray
    voxel_size_m: float

    def __len__(self) -> int:
        return int(self.lo.shape[0])

    @property
    def unexplored(self) -> np.ndarray:
        """(M,) unexplored voxels per partition."""
        return self.total - self.explored

    @property
    def explored_ratio(self) -> np.ndarray:
        """(M,) n_explored / n."""
        return self.explored / self.total

    @property
    def barycenters_m(self) -> np.ndarray:
        """(M, 3) barycenters r̂_{P_i} of the boxes, ENU [m]."""
        return self.origin_m + 0.5 * (self.lo + self.hi) * self.voxel_size_m

    def find(self, ijk: np.ndarray) -> int:
        """Index of the partition holding voxel ``ijk`` (3,); -1 if none (outside the grid)."""
        v = np.asarray(ijk, dtype=np.int64).reshape(1, 3)
        inside = np.all((self.lo <= v) & (v < self.hi), axis=1)
        hits = np.flatnonzero(inside)
        return int(hits[0]) if hits.size else -1


def children(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 8 octree children of each box (M, 3) [lo, hi): (8M, 3) corners, 8 per parent in a row.

    The lower child on each axis gets ⌊n/2⌋ voxels, the upper ⌈n/2⌉.
    """
    lo = np.asarray(lo, dtype=np.int64).reshape(-1, 3)
    hi = np.asarray(hi, dtype=np.int64).reshape(-1, 3)
    mid = lo + (hi - lo) // 2
    c_lo = np.where(_CHILD_BITS[None], mid[:, None, :], lo[:, None, :]).reshape(-1, 3)
    c_hi = np.where(_CHILD_BITS[None], hi[:, None, :], mid[:, None, :]).reshape(-1, 3)
    return c_lo, c_hi


def split_mask(
    total: np.ndarray,
    explored: np.ndarray,
    occupied: np.ndarray,
    edges_vox: np.ndarray,
    voxel_size_m: float,
    params: ExplorationParams,
) -> np.ndarray:
    """Lines 9-10 of Algorithm 2 for boxes with the given counts (M,) and edges (M, 3) in
    voxels: which are divided. Includes the whole-voxel guard (every edge ≥ 2 voxels)."""
    total = np.asarray(total)
    ratio_e = explored / total
    ratio_o = occupied / total
    l_min = edges_vox.min(axis=1) * voxel_size_m
    first = (ratio_e < params.coverage_ratio) & (l_min / 2.0 >= params.min_half_edge_m)
    second = (explored >= params.split_min_explored_voxels) | (
        ratio_o >= params.split_min_occupied_ratio
    )
    return first & second & (edges_vox.min(axis=1) >= 2)


def partition(
    shape: tuple[int, int, int],
    counts: BoxCounts,
    params: ExplorationParams,
    voxel_size_m: float,
    origin_m: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 0.0),
    max_depth: int = 64,
) -> Partition:
    """Algorithm 2: partition P_0 = the grid ``shape`` (nx, ny, nz) into the leaves {P_i}.

    ``counts``: the box-count function (e.g. ``VoxelMap.box_counts``). ``voxel_size_m`` [m]
    sets the edge lengths ℓ compared with μ3; ``origin_m`` (3,) [m] places the boxes.
    ``max_depth`` only guards against runaway recursion (the whole-voxel guard stops far
    earlier: a depth d box has edges of about n/2^d voxels).
    """
    root_lo = np.zeros((1, 3), dtype=np.int64)
    root_hi = np.asarray(shape, dtype=np.int64).reshape(1, 3)
    total, explored, occupied = (np.asarray(c).reshape(1) for c in counts(root_lo, root_hi))
    leaves: list[tuple[np.ndarray, ...]] = []
    root_split = (explored / total < params.coverage_ratio) & (root_hi.min(axis=1) >= 2)
    depth = 0
    if not bool(root_split[0]):
        leaves.append((root_lo, root_hi, total, explored, occupied, np.zeros(1, dtype=np.int64)))
        front_lo = front_hi = np.zeros((0, 3), dtype=np.int64)
    else:
        front_lo, front_hi = children(root_lo, root_hi)
    while front_lo.shape[0]:
        depth += 1
        total, explored, occupied = (
            np.asarray(c, dtype=np.int64).reshape(-1) for c in counts(front_lo, front_hi)
        )
        if depth >= max_depth:
            split = np.zeros(front_lo.shape[0], dtype=bool)
        else:
            split = split_mask(total, explored, occupied, front_hi - front_lo, voxel_size_m, params)
        keep = ~split
        leaves.append(
            (
                front_lo[keep],
                front_hi[keep],
                total[keep],
                explored[keep],
                occupied[keep],
                np.full(int(keep.sum()), depth, dtype=np.int64),
            )
        )
        front_lo, front_hi = children(front_lo[split], front_hi[split])
    cols = list(zip(*leaves, strict=True))
    return Partition(
        lo=np.concatenate(cols[0]),
        hi=np.concatenate(cols[1]),
        total=np.concatenate(cols[2]),
        explored=np.concatenate(cols[3]),
        occupied=np.concatenate(cols[4]),
        depth=np.concatenate(cols[5]),
        origin_m=np.asarray(origin_m, dtype=np.float64),
        voxel_size_m=float(voxel_size_m),
    )
