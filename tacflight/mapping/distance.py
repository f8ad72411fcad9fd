"""The exact Euclidean distance field of the obstacle set O, kept up to date incrementally.

:class:`DistanceField` holds, for every voxel of a grid, the distance from its centre to the
nearest O voxel centre (d2(r̂_p, O) of eqs. (3)-(5), (24)) and which voxel that is (r_O of eq.
(22)). :meth:`DistanceField.recompute` is a full exact Euclidean distance transform
(``scipy.ndimage``'s feature transform); :meth:`DistanceField.update` brings the field to a
new O from the voxels that entered or left O since, recomputing only a box of the grid, and
gives the same distances as a full recompute, bit for bit: a distance is h √(di² + dj² + dk²)
of the integer offsets to the nearest voxel, which does not depend on which of several
equally near voxels was found (the one recorded as nearest may differ).

Why the box is enough (voxel indices, distances between voxel centres; A the voxels that
entered O, R those that left, P the voxels whose nearest O voxel is in R):

* A voxel outside P keeps its nearest old obstacle; only a voxel of A can now be nearer.
  Let the box B contain A, and let every voxel q of B's boundary layer satisfy
  ``D_old(q) + √3 h <= dist(q, bbox(A))``. The old distance extended to all of space is
  1-Lipschitz, and any segment from a voxel p outside B to a voxel a of A crosses B's surface
  at a point c within √3/2 h of a boundary voxel centre, so
  ``|p - a| = |p - c| + |c - a| >= |p - c| + D_old(c) >= D_old(p)``: nothing outside B
  changes. Inside B, ``min(D_old, d_B)`` is exact, with d_B the transform of O ∩ B alone
  (d_B >= d(O) everywhere, and d_B <= d(A)).
* For a voxel p of P (whose old distance is void), d_B(p) is exact when it is at most the
  distance from p to the nearest voxel outside B: then no obstacle outside B can be nearer.
  The box is grown until that holds for every voxel of P.

When the box would cover most of the grid, a full recompute is done instead.

A field may be *capped* (``cap_m``): it then keeps only the distances up to the cap, and holds
+inf (nearest -1) where the nearest obstacle is farther, as where O is empty. Readers that only
tell distances apart up to some reach (the planner's weights, the MPC's distance bands) see
the same values from a field capped at that reach, and the boxes of its updates shrink to the
changes plus the cap. The proofs above carry over with D_old replaced by min(D_old, cap): it is
1-Lipschitz as well, and "beyond the cap" is monotone (min(a, b) is beyond it only when both
are), so a voxel outside the box stays where it was, inside the box the minimum is exact, and
an orphan is certified when its box distance is exact or both it and the distance to the
outside of the box lie beyond the cap.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

FULL_FRACTION = 0.85
"""Default of ``DistanceField(full_fraction=)``: a box larger than this fraction of the grid
is not worth it, the whole field is recomputed instead."""

_SHELL_SLACK_VOXELS = math.sqrt(3.0) * (1.0 + 1e-9)
"""Slack [voxels] in the boundary test for added obstacles: 2 · √3/2, twice the farthest a
point of the box's surface can be from the nearest voxel centre of its boundary layer."""

_MIN_GROWTH_VOXELS = 2
"""A box face that fails its test moves out by at least this many voxels (and by half its
distance from the added obstacles)."""


class DistanceField:
    """The distance field of O over a grid of ``shape`` (nx, ny, nz) voxels of edge
    ``voxel_size_m`` [m]. Starts with O empty (every distance +inf, nearest -1).
    ``full_fraction``: an update whose box would exceed this fraction of the grid recomputes
    the whole field instead (in (0, 1]; 1: never, except from an empty O). ``cap_m``: keep
    distances up to this [m] only, +inf beyond (module docstring; > 0, default +inf: all)."""

    def __init__(self, shape: tuple[int, int, int], voxel_size_m: float,
                 full_fraction: float = FULL_FRACTION, cap_m: float = math.inf) -> None:
        if not 0.0 < full_fraction <= 1.0:
            raise ValueError(f"full_fraction must lie in (0, 1], got {full_fraction!r}")
        if not voxel_size_m > 0.0:
            raise ValueError(f"voxel_size_m must be > 0, got {voxel_size_m!r}")
        if not cap_m > 0.0:
            raise ValueError(f"cap_m must be > 0, got {cap_m!r}")
        self.cap_m = float(cap_m)
        self.shape = (int(shape[0]), int(shape[1]), int(shape[2]))
        self.h = float(voxel_size_m)
        self.full_fraction = float(full_fraction)
        n = self.shape[0] * self.shape[1] * self.shape[2]
        if n >= 2**31:
            raise ValueError(f"grid of {n} voxels: at most 2^31 - 1 are supported")
        self.n_voxels = n
        # h √k for every squared index distance k in the grid.
        k_max = sum((s - 1) ** 2 for s in self.shape)
        self._dist_of_sq = np.sqrt(np.arange(k_max + 1, dtype=np.float64)) * self.h
        self._distance = _read_only(np.full(self.shape, np.inf))
        self._nearest = _read_only(np.full(self.shape, -1, dtype=np.int32))
        self._empty = True
        self.full_updates = 0
        """How many full recomputes so far."""
        self.box_updates = 0
        """How many incremental updates so far."""
        self.box_voxels = 0
        """Voxels recomputed by the incremental updates so far."""

    @property
    def distance(self) -> np.ndarray:
        """d2(r̂_p, O) (nx, ny, nz) [m]; 0 in O, +inf everywhere when O is empty, and beyond
        :attr:`cap_m`. Read-only."""
        return self._distance

    @property
    def nearest_flat(self) -> np.ndarray:
        """Flat (C-order) index (nx, ny, nz) int32 of each voxel's nearest O voxel; -1 when O is
        empty, and beyond :attr:`cap_m`. Read-only."""
        return self._nearest

    # ---------------------------------------------------------------------------------------

    def recompute(self, occupied: np.ndarray) -> None:
        """The exact field of O = ``occupied`` (nx, ny, nz) bool, from scratch."""
        occupied = np.asarray(occupied, dtype=bool)
        if occupied.shape != self.shape:
            raise ValueError(f"occupied grid has shape {occupied.shape}, the field {self.shape}")
        self.full_updates += 1
        if not occupied.any():
            self._distance = _read_only(np.full(self.shape, np.inf))
            self._nearest = _read_only(np.full(self.shape, -1, dtype=np.int32))
            self._empty = True
            return
        zero = (0, 0, 0)
        distance, nearest = self._transform(occupied, zero, self.shape)
        self._distance = _read_only(distance)
        self._nearest = _read_only(nearest)
        self._empty = False

    def update(self, occupied: np.ndarray, changed_flat: np.ndarray) -> None:
        """Bring the field to O = ``occupied`` (nx, ny, nz) bool, given the flat indices
        ``changed_flat`` (K,) of every voxel that entered or left O since the last update (a
        superset does no harm; a voxel missing from it makes the field wrong). Exact."""
        occupied = np.asarray(occupied, dtype=bool)
        if occupied.shape != self.shape:
            raise ValueError(f"occupied grid has shape {occupied.shape}, the field {self.shape}")
        if self._empty:
            self.recompute(occupied)
            return
        changed = np.unique(np.asarray(changed_flat, dtype=np.int64).reshape(-1))
        if changed.size == 0:
            return
        old_d = self._distance.reshape(-1)
        now = occupied.reshape(-1)[changed]
        was = old_d[changed] == 0.0
        added = changed[now & ~was]
        removed = changed[was & ~now]
        if added.size == 0 and removed.size == 0:
            return
        if not occupied.any():
            self.recompute(occupied)
            return
        shape = np.asarray(self.shape, dtype=np.int64)
        lo = np.full(3, np.iinfo(np.int64).max, dtype=np.int64)
        hi = np.zeros(3, dtype=np.int64)
        if added.size:
            a_lo, a_hi = self._added_box(added)
            lo, hi = np.minimum(lo, a_lo), np.maximum(hi, a_hi)
        orphans = None
        if removed.size:
            mark = np.zeros(self.n_voxels, dtype=bool)
            mark[removed] = True
            # (nx, ny, nz): the nearest obstacle was removed (-1, beyond the cap: none).
            orphans = mark[self._nearest]
            if self.cap_m < math.inf:
                orphans &= self._nearest >= 0
            p_lo, p_hi = _bbox(orphans)
            margin = self._orphan_margin(orphans)
        while True:
            b_lo, b_hi = lo.copy(), hi.copy()
            if orphans is not None:
                b_lo = np.minimum(b_lo, np.maximum(p_lo - margin, 0))
                b_hi = np.maximum(b_hi, np.minimum(p_hi + margin, shape))
            volume = int(np.prod(b_hi - b_lo))
            if volume > self.full_fraction * self.n_voxels:
                self.recompute(occupied)
                return
            sl = tuple(slice(int(a), int(b)) for a, b in zip(b_lo, b_hi, strict=True))
            sub = occupied[sl]
            if sub.any():
                d_box, n_box = self._transform(sub, tuple(b_lo.tolist()), tuple(b_hi.tolist()))
            else:
                d_box = np.full(sub.shape, np.inf)
                n_box = np.full(sub.shape, -1, dtype=np.int32)
            if orphans is None:
                break
            o_box = orphans[sl]
            if self._certified(d_box[o_box], np.argwhere(o_box) + b_lo, b_lo, b_hi):
                break
            margin = max(2 * margin, _MIN_GROWTH_VOXELS)
        self.box_updates += 1
        self.box_voxels += volume
        distance = self._distance.copy()
        nearest = self._nearest.copy()
        d_old = distance[sl]
        better = d_box < d_old
        if orphans is not None:
            better |= orphans[sl]
        d_old[better] = d_box[better]
        nearest[sl][better] = n_box[better]
        self._distance = _read_only(distance)
        self._nearest = _read_only(nearest)

    # ---------------------------------------------------------------------------------------

    def _transform(self, occupied: np.ndarray, lo: tuple[int, ...],
                   hi: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        """Distances (box shape) [m] and global flat nearest indices (int32) of the exact
        transform of ``occupied`` (the box [lo, hi) of the grid), O outside the box ignored;
        +inf and -1 beyond the cap."""
        ft = ndimage.distance_transform_edt(~occupied, sampling=self.h, return_distances=False,
                                            return_indices=True)
        ny, nz = self.shape[1], self.shape[2]
        sq = np.zeros(occupied.shape, dtype=np.int32)
        tmp = np.empty(occupied.shape, dtype=np.int32)
        for a in range(3):
            own = np.arange(hi[a] - lo[a], dtype=np.int32).reshape([-1 if b == a else 1
                                                                    for b in range(3)])
            np.subtract(ft[a], own, out=tmp)
            np.multiply(tmp, tmp, out=tmp)
            sq += tmp
        dist = np.take(self._dist_of_sq, sq)
        nearest = tmp
        # Global flat index of the nearest voxel: ((i + lo0) ny + j + lo1) nz + k + lo2.
        np.add(ft[0], lo[0], out=nearest)
        nearest *= ny
        nearest += ft[1]
        nearest += lo[1]
        nearest *= nz
        nearest += ft[2]
        nearest += lo[2]
        if self.cap_m < math.inf:
            beyond = dist > self.cap_m
            dist[beyond] = np.inf
            nearest[beyond] = -1
        return dist, nearest

    def _orphan_margin(self, orphans: np.ndarray) -> int:
        """First guess [voxels] of how far beyond the orphans' box their new nearest obstacles
        lie: their largest old distance (an orphan's cell in the old field is bounded by
        voxels whose other nearest obstacles are that close), plus a little. The box grows
        until the guess is proven."""
        return _MIN_GROWTH_VOXELS + math.ceil(float(self._distance[orphans].max()) / self.h)

    def _added_box(self, added: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A box [lo, hi) around the added obstacles outside which the field cannot change:
        each face not on the grid's border passes the boundary test of the module docstring."""
        shape = np.asarray(self.shape, dtype=np.int64)
        ijk = np.stack(np.unravel_index(added, self.shape), axis=-1)
        a_min = ijk.min(axis=0)
        a_max = ijk.max(axis=0)
        # First guess: the old distances around the new obstacles bound how far they reach.
        reach = min(float(self._distance.reshape(-1)[added].max()), self.cap_m)
        m = _MIN_GROWTH_VOXELS + math.ceil(reach / self.h)
        lo = np.maximum(a_min - m, 0)
        hi = np.minimum(a_max + 1 + m, shape)
        # Squared index gap to bbox(A) along each axis, for every index of the grid (exact
        # small integers as floats): a voxel's squared gap is the sum over its three indices.
        gap_sq = []
        for b in range(3):
            idx = np.arange(self.shape[b])
            g = np.maximum(np.maximum(a_min[b] - idx, idx - a_max[b]), 0).astype(np.float64)
            gap_sq.append(g * g)
        while True:
            if int(np.prod(hi - lo)) > self.full_fraction * self.n_voxels:
                return lo, hi  # the caller recomputes everything
            failed = False
            for axis in range(3):
                for side in (0, 1):
                    layer = int(lo[axis]) if side == 0 else int(hi[axis]) - 1
                    if (side == 0 and lo[axis] == 0) or (side == 1 and hi[axis] == shape[axis]):
                        continue
                    if self._face_ok(axis, layer, lo, hi, gap_sq):
                        continue
                    failed = True
                    if side == 0:
                        step = max(_MIN_GROWTH_VOXELS, int(a_min[axis] - lo[axis]) // 2)
                        lo[axis] = max(int(lo[axis]) - step, 0)
                    else:
                        step = max(_MIN_GROWTH_VOXELS, int(hi[axis] - 1 - a_max[axis]) // 2)
                        hi[axis] = min(int(hi[axis]) + step, int(shape[axis]))
            if not failed:
                return lo, hi

    def _face_ok(self, axis: int, layer: int, lo: np.ndarray, hi: np.ndarray,
                 gap_sq: list[np.ndarray]) -> bool:
        """Whether every voxel q of the box's layer ``layer`` along ``axis`` has
        D_old(q) + slack <= dist(q, bbox(A)); ``gap_sq``: per axis, the squared index gap of
        every grid index to bbox(A) (:meth:`_added_box`)."""
        sl = [slice(int(lo[b]), int(hi[b])) for b in range(3)]
        sl[axis] = slice(layer, layer + 1)
        d_old = np.minimum(self._distance[tuple(sl)], self.cap_m)
        gap2 = gap_sq[0][sl[0]].reshape(-1, 1, 1) + gap_sq[1][sl[1]].reshape(1, -1, 1)
        gap2 = gap2 + gap_sq[2][sl[2]].reshape(1, 1, -1)
        gap = np.sqrt(gap2) * self.h
        return bool(np.all(d_old + _SHELL_SLACK_VOXELS * self.h <= gap))

    def _certified(self, d_box: np.ndarray, ijk: np.ndarray, lo: np.ndarray,
                   hi: np.ndarray) -> bool:
        """Whether each voxel ``ijk`` (M, 3) with box distance ``d_box`` (M,) is no farther
        from its box obstacle than from any voxel outside the box [lo, hi)."""
        if ijk.size == 0:
            return True
        out = np.full(len(ijk), np.inf)
        for a in range(3):
            if lo[a] > 0:
                out = np.minimum(out, (ijk[:, a] - lo[a] + 1) * self.h)
            if hi[a] < self.shape[a]:
                out = np.minimum(out, (hi[a] - ijk[:, a]) * self.h)
        return bool(np.all((d_box <= out) | ((d_box > self.cap_m) & (out > self.cap_m))))


def _bbox(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index box [lo, hi) (3,) of the True voxels of a non-empty 3-D mask."""
    ijk = np.stack(np.unravel_index(np.flatnonzero(mask), mask.shape), axis=-1)
    return ijk.min(axis=0).astype(np.int64), ijk.max(axis=0).astype(np.int64) + 1


def _read_only(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a
