"""Algorithm 1 and eq. (1): goal points from the partition of Algorithm 2 (paper II-B).

Given the leaves {P_i} of :func:`~tacflight.exploration.octree.partition`:

1. The *sufficiently unexplored* partitions P̃ are those with n_unexplored / n ≥ 1 - μ1 (and,
   an addition, n_unexplored ≥ ``min_unexplored_voxels``, at most ``min_unexplored_fraction``
   of the partition's voxels, so that a few dozen leftover voxels are not worth a flight; 0,
   the paper's rule, by default).
2. A partition is *accessible* when the planner can reach one of its unexplored voxels: some
   unexplored (and not retired, below) voxel of it lies in the connected component of the
   vehicle's voxel in the planner's graph (26-connected traversable voxels, unexplored ones
   included, as LPA* searches them; the same connectivity as
   :class:`~tacflight.planning.graph.VoxelGraph`). This is counted per partition in O(1) from a
   summed-area table of the reachable unexplored voxels. The paper says "reachable"; a
   partition reached only where it is already explored offers no goal whose mapping shows
   anything (the goal is detected when its voxel is mapped), and counting it accessible made
   such partitions stalled attempts at once, retired whole, with the parts of them the map did
   not yet connect: measured on a generated 17 x 18 m world (reckless), two such retirements
   26 s into the mission gave up 35,000 voxels, and the mission ended at 0.91 of the
   observable voxels. Such a partition waits, inaccessible, until the map connects the rest
   of it, or is aimed at from a viewpoint (below).
3. Among the accessible sufficiently unexplored partitions (inaccessible ones cannot be
   reached, so they are not aimed at):

   * **proximal** P_prox, "the closest to the UAV along its direction of motion": with d the
     distance from the vehicle to a barycenter and θ the angle between the direction of
     motion u and that barycenter, the one minimising d · (1 + w (1 - cos θ)), w =
     ``heading_weight`` (w = 1: straight ahead counts at its distance, abeam at twice, behind
     at three times). Without a direction of motion (zero vector) the nearest one. Ties go to
     the lower index.
   * **max** P_max: the one with the most unexplored voxels; ties go to the nearest. With
     ``max_tie_fraction`` f < 1 or ``max_tie_voxels`` n > 0 (additions; 1 and 0 are the
     paper's rule), every one with at least f times the most, or at most n fewer than the
     most, counts as tied.

4. Eq. (1): x = μ2 r̂_{P_prox} + (1 - μ2) r̂_{P_max}. The goal is the barycenter of the
   accessible sufficiently unexplored partition containing x. If x falls in a partition that
   is not one (explored enough, or inaccessible), the goal partition is the accessible
   sufficiently unexplored one whose barycenter is nearest to x (ties: lower index).
5. The goal point is that partition's barycenter, unless its voxel is not reachable or already
   explored (a barycenter inside a solid obstacle, or in a room corner seen from afar); then it
   is the centre of the reachable unexplored voxel of the partition nearest the barycenter
   (which an accessible partition has).

Coverage (Algorithm 1, line 2): the map is covered when no accessible partition has an explored
ratio below μ1 (among those that hold the floor of unexplored voxels of item 1).

Viewable partitions (addition, :class:`ViewCone`): the planner keeps the vehicle to a band of
heights, so in a hall taller than the band the partitions along the ceiling hold no reachable
voxel, or reachable voxels only in the band, where they are explored. They are still
observable, from below and at a distance, by a forward camera whose vertical field of view
reaches them. With a view cone, a sufficiently unexplored partition that is not accessible is
accessible when a *viewpoint* exists: a reachable voxel from which its *target* (the
unexplored, unretired voxel of the partition nearest its barycenter) lies inside the cone
(elevation within the cone's slope, within its range, at least ``min_horizontal_m`` away
horizontally) with no occupied voxel of the map on the line of sight. The goal point is then
the viewpoint (among those no more than ``ring_m`` beyond the nearest viewing distance, the
one nearest the vehicle, so the vehicle flies toward the target), and the goal voxel, whose
mapping ends the attempt, is the target (:class:`~tacflight.guidance.Guidance` turns the
vehicle to face it if it arrives with the target still unmapped). Viewable partitions are
considered only once every accessible partition is covered (Algorithm 1 as the paper has it
comes first; what can only be seen is the tail of the mission), then count in the coverage
criterion. They are taken nearest first, whatever μ2: the one whose viewpoint is P_prox's
(nearest along the direction of motion, on the viewpoints). Eq. (1) with the systematic
μ2 = 0 flew to the one with most unexplored voxels instead, across the hall and back for
each: measured on the hall (reckless), the last 200 s of the mission went on 13 viewpoint
goals 17-31 m away, for 0.009 of the observable voxels. One attempt on a viewpoint that
shows nothing new retires the partition (a second try from the same viewpoint would show the
same). A partition with no viewpoint stays inaccessible. Without viewpoints, measured on
generated worlds with ceilings of 3.7-4 m (flight band up to 2.2 m): missions ended "covered"
at 0.92-0.95 of the observable voxels, the rest along the ceiling, in partitions no reachable
voxel touched.

A viewpoint is taken only if the camera would see enough from it: its rays are cast from the
viewpoint, facing the target, through the map (unexplored voxels count as transparent, a ray
ends at the first occupied one; :func:`visible_unexplored`), and they must reach at least
(1 - μ1) n of the partition's unexplored voxels, the amount by which the partition is
sufficiently unexplored; otherwise the partition stays inaccessible. A line of sight to the
target alone is no test of that: a partition that a solid cuts through keeps its unmapped
interior for ever, and a target on an unmapped patch of its surface, or beside it, is in
sight. Measured against the code before, side by side in one install (seed 0; mission time
to coverage): hall tactical 460 → 342 s, reckless 520 → 405 s; warehouse 558 → 471 s and
667 → 578 s; coverage 0.999-1.000. Before, the last 220 s of the hall's reckless mission went
on 18 viewpoint goals for 0.0007 of coverage.

Termination with unobservable volumes (:class:`GoalSelector`): a reachable voxel may never be
mapped (seen only at grazing angles, or behind what the camera cannot resolve), so a
partition may never reach μ1. Each goal is an *attempt* on its partition; an attempt ends when
a new goal is selected (the goal voxel was mapped, the goal became unreachable, or the caller
gave up on it). An attempt that added fewer than ``min_progress_voxels`` explored voxels to its
partition is *stalled* if the vehicle reached the goal point (within ``ARRIVED_M``), and
*missed* if not: the path was dropped on the way (too many failed MPC solves, the goal found
unreachable or timed out), which says nothing about what can be seen from there.
Measured on generated world 8 (reckless): 21 of 29 viewpoint attempts that gained nothing ended
3-19 m from their viewpoint, eleven of them in a row within 3 s while the MPC could not start
from where the vehicle hovered, and each retired its partition. A box is retired after
``MAX_MISSED_ATTEMPTS`` misses. After ``max_stalled_attempts`` stalled attempts on the same box, its
reachable unexplored voxels (what the attempts aimed at) are *retired*: counted as explored by
Algorithms 1 and 2 from then on; the rest of the box (above the band, or not yet connected by
the map) stays in play. A stalled viewpoint attempt retires the box's unexplored voxels, none of
which is reachable. Each retirement removes at least one unexplored voxel from play (the goal
voxel), each attempt that gained explores at least one voxel, and the stalls and misses on a
box are bounded before its retirement, so the number of goals is finite and the loop
terminates.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage

from tacflight.exploration.octree import Partition, partition
from tacflight.mapping.grid import VoxelGrid
from tacflight.mapping.summed_area import box_sum as _box_sum
from tacflight.mapping.summed_area import summed_area as _summed
from tacflight.params import ExplorationParams

if TYPE_CHECKING:
    from tacflight.mapping import VoxelMap

_FULL_26 = np.ones((3, 3, 3), dtype=bool)

ARRIVED_M = 1.0
"""An attempt that ends with the vehicle farther than this [m] from its goal point is a
*miss*, not a stall (module docstring)."""
MAX_MISSED_ATTEMPTS = 4
"""Missed attempts on a box after which it is retired as a stalled one would be."""


@dataclass(frozen=True)
class GoalChoice:
    """One goal of Algorithm 1.

    ``goal_enu_m``: (3,) the goal point r̂_{P̃,q} [m], ENU. ``goal_voxel``: (3,) its voxel.
    ``partition_index``: index of P̃ in ``partition``; ``box_lo``/``box_hi``: (3,) its voxel box
    [lo, hi). ``proximal_index``/``max_index``: P_prox and P_max. ``blend_point_m``: (3,) the
    point x of eq. (1) [m]. ``contained``: whether x lies in P̃ itself (False: the nearest
    accessible candidate was taken). ``snapped``: whether the goal point was moved off the
    barycenter (step 5 of the module docstring).
    """

    goal_enu_m: np.ndarray
    goal_voxel: np.ndarray
    partition_index: int
    box_lo: np.ndarray
    box_hi: np.ndarray
    proximal_index: int
    max_index: int
    blend_point_m: np.ndarray
    contained: bool
    snapped: bool
    partition: Partition = field(repr=False)
    viewpoint: bool = False
    """Whether ``goal_enu_m`` is a viewpoint of a partition no reachable voxel touches (then
    ``goal_voxel`` is the target seen from there, not the goal point's voxel)."""
    view_estimate: int = -1
    """For a viewpoint: how many of the partition's unexplored voxels the camera would see
    from there (:func:`visible_unexplored`); -1 otherwise."""


@dataclass(frozen=True)
class ViewCone:
    """What the camera of a level vehicle sees (module docstring, viewable partitions): points
    within ``range_m`` [m] whose elevation |Δz| / Δh is at most ``slope`` (the tangent of the
    usable half vertical field of view) and at least ``min_horizontal_m`` [m] away
    horizontally. ``ring_m`` [m]: how far beyond the nearest viewing distance a viewpoint may
    lie."""

    slope: float
    range_m: float
    min_horizontal_m: float = 0.5
    ring_m: float = 1.0
    width_slope: float = 1.0
    """The tangent of the camera's half horizontal field of view (1: 90 degrees), for the
    estimate of what a viewpoint shows (:func:`visible_unexplored`)."""
    height_slope: float | None = None
    """The tangent of the camera's half vertical field of view for that estimate; None:
    ``slope``. The cone places the target inside the image; the camera sees all of it."""
    sight_range_m: float | None = None
    """The camera's range [m] for that estimate; None: ``range_m``."""

    def __post_init__(self) -> None:
        for name in ("slope", "range_m", "min_horizontal_m", "ring_m", "width_slope",
                     "height_slope", "sight_range_m"):
            value = getattr(self, name)
            if value is None and name in ("height_slope", "sight_range_m"):
                continue
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"ViewCone.{name} must be a finite number > 0, got {value!r}")
        if self.min_horizontal_m >= self.range_m:
            raise ValueError(f"ViewCone.min_horizontal_m ({self.min_horizontal_m}) must be "
                             f"below range_m ({self.range_m})")


# --------------------------------------------------------------------------------------------
# Pure steps
# --------------------------------------------------------------------------------------------


def unexplored_floor(part: Partition, params: ExplorationParams) -> np.ndarray:
    """(M,) the unexplored voxels a partition must hold to count (besides the ratio):
    ``min_unexplored_voxels``, at most ``min_unexplored_fraction`` of its voxels."""
    return np.minimum(float(params.min_unexplored_voxels),
                      params.min_unexplored_fraction * np.asarray(part.total, dtype=float))


def sufficiently_unexplored(part: Partition, params: ExplorationParams) -> np.ndarray:
    """(M,) bool: n_unexplored / n ≥ 1 - μ1, and n_unexplored ≥ :func:`unexplored_floor`."""
    unexplored = part.unexplored
    return ((unexplored >= (1.0 - params.coverage_ratio) * part.total)
            & (unexplored >= unexplored_floor(part, params)))


def proximal_rank(barycenters_m: np.ndarray, position_m: np.ndarray, direction: np.ndarray,
                  heading_weight: float) -> np.ndarray:
    """(M,) the rank of P_prox's rule (module docstring): d (1 + w (1 - cos θ)), or d without
    a direction of motion. ``barycenters_m``: (M, 3) [m]; ``position_m``: (3,) [m];
    ``direction``: (3,) any length, zero for none."""
    d_vec = np.asarray(barycenters_m, dtype=float) - np.asarray(position_m, dtype=float)
    dist = np.linalg.norm(d_vec, axis=1)
    u = np.asarray(direction, dtype=float)
    speed = float(np.linalg.norm(u))
    if speed > 0 and heading_weight > 0:
        with np.errstate(invalid="ignore", divide="ignore"):
            cos = np.where(dist > 0, (d_vec @ (u / speed)) / dist, 1.0)
        return dist * (1.0 + heading_weight * (1.0 - cos))
    return dist


def proximal_index(
    barycenters_m: np.ndarray,
    mask: np.ndarray,
    position_m: np.ndarray,
    direction: np.ndarray,
    heading_weight: float,
) -> int:
    """Index of P_prox among ``mask`` (see the module docstring); -1 if the mask is empty.

    ``barycenters_m``: (M, 3) [m]. ``position_m``: (3,) the vehicle [m]. ``direction``: (3,)
    the direction of motion (any length; zero for none).
    """
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return -1
    rank = proximal_rank(barycenters_m[idx], position_m, direction, heading_weight)
    return int(idx[int(np.argmin(rank))])


def max_unexplored_index(part: Partition, mask: np.ndarray, position_m: np.ndarray,
                         tie_fraction: float = 1.0, tie_voxels: int = 0) -> int:
    """Index of P_max among ``mask``: most unexplored voxels, ties to the nearest; -1 if empty.
    Those with at least ``tie_fraction`` of the most, or at most ``tie_voxels`` fewer than
    the most, count as tied (1 and 0: exact ties only)."""
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return -1
    unexplored = part.unexplored[idx]
    most = int(unexplored.max())
    best = idx[(unexplored >= tie_fraction * most)  # 1.0 and 0: the exact ties
               | (unexplored >= most - tie_voxels)]
    dist = np.linalg.norm(part.barycenters_m[best] - np.asarray(position_m, dtype=float), axis=1)
    return int(best[int(np.argmin(dist))])


def blend_point(r_prox_m: np.ndarray, r_max_m: np.ndarray, proximity_weight: float) -> np.ndarray:
    """Eq. (1): μ2 r̂_{P_prox} + (1 - μ2) r̂_{P_max}, (3,) [m]."""
    return proximity_weight * np.asarray(r_prox_m) + (1.0 - proximity_weight) * np.asarray(r_max_m)


def reachable_mask(traversable: np.ndarray, start_ijk: np.ndarray) -> np.ndarray:
    """Voxels the planner can reach from the vehicle's voxel: its 26-connected component of
    ``traversable`` (nx, ny, nz) bool, the start voxel itself counted traversable."""
    trav = np.array(traversable, dtype=bool, copy=True)
    s = tuple(int(v) for v in np.asarray(start_ijk).reshape(3))
    trav[s] = True
    labels, _ = ndimage.label(trav, structure=_FULL_26)
    return labels == labels[s]


def box_sums(mask: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Number of True voxels of ``mask`` in each half-open box [lo, hi) (M, 3): (M,) int64."""
    return _box_sum(_summed(np.asarray(mask, dtype=bool)), lo, hi)


def choose_partition(
    part: Partition,
    accessible: np.ndarray,
    params: ExplorationParams,
    position_m: np.ndarray,
    direction: np.ndarray,
) -> tuple[int, int, int, np.ndarray, bool] | None:
    """Steps 1-4: (goal partition, P_prox, P_max, x of eq. (1), x in the goal partition).

    ``accessible``: (M,) bool. ``None`` when no accessible sufficiently unexplored partition
    exists.
    """
    cand = sufficiently_unexplored(part, params) & np.asarray(accessible, dtype=bool)
    if not cand.any():
        return None
    bary = part.barycenters_m
    i_prox = proximal_index(bary, cand, position_m, direction, params.heading_weight)
    i_max = max_unexplored_index(part, cand, position_m, params.max_tie_fraction,
                                 params.max_tie_voxels)
    x = blend_point(bary[i_prox], bary[i_max], params.proximity_weight)
    x_ijk = np.floor((x - part.origin_m) / part.voxel_size_m).astype(np.int64)
    x_ijk = np.clip(x_ijk, part.lo.min(axis=0), part.hi.max(axis=0) - 1)
    holder = part.find(x_ijk)
    if holder >= 0 and cand[holder]:
        return holder, i_prox, i_max, x, True
    idx = np.flatnonzero(cand)
    nearest = idx[int(np.argmin(np.linalg.norm(bary[idx] - x, axis=1)))]
    return int(nearest), i_prox, i_max, x, False


def goal_in_partition(
    part: Partition,
    index: int,
    reachable: np.ndarray,
    explored: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Step 5: (goal point (3,) [m], goal voxel (3,), snapped) for partition ``index``.

    ``reachable``, ``explored``: (nx, ny, nz) bool grids. The partition must hold a reachable
    voxel.
    """
    bary = part.barycenters_m[index]
    lo, hi = part.lo[index], part.hi[index]
    b_ijk = np.floor((bary - part.origin_m) / part.voxel_size_m).astype(np.int64)
    b_ijk = np.clip(b_ijk, lo, hi - 1)
    bt = tuple(int(v) for v in b_ijk)
    if reachable[bt] and not explored[bt]:
        return bary.copy(), b_ijk, False
    sl = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))
    reach = reachable[sl]
    options = reach & ~explored[sl]
    if not options.any():
        options = reach
    cells = np.argwhere(options) + lo
    if cells.size == 0:
        raise ValueError(f"partition {index} holds no reachable voxel")
    centres = part.origin_m + (cells + 0.5) * part.voxel_size_m
    best = int(np.argmin(np.linalg.norm(centres - bary, axis=1)))
    return centres[best], cells[best], True


def is_covered(part: Partition, accessible: np.ndarray, params: ExplorationParams) -> bool:
    """Algorithm 1, line 2 negated: no accessible partition has explored ratio < μ1 (and at
    least :func:`unexplored_floor` unexplored voxels)."""
    below = ((part.explored < params.coverage_ratio * part.total)
             & (part.unexplored >= unexplored_floor(part, params)))
    return not bool(np.any(below & np.asarray(accessible, dtype=bool)))


def line_of_sight(occupied: np.ndarray, a_ijk: np.ndarray, b_ijk: np.ndarray) -> bool:
    """Whether the segment between the centres of voxels ``a_ijk`` and ``b_ijk`` passes no
    occupied voxel (both ends excluded), sampled at a quarter voxel."""
    return first_in_sight(occupied, np.asarray(a_ijk).reshape(1, 3), b_ijk) == 0


def first_in_sight(occupied: np.ndarray, from_ijk: np.ndarray, to_ijk: np.ndarray) -> int:
    """The index of the first of the voxels ``from_ijk`` (C, 3) with a line of sight to
    ``to_ijk`` (3,), or -1. Each segment between voxel centres is sampled at a quarter voxel
    (n = max(2, ⌈4 max|Δ|⌉) + 1 points, ends included) and its cells other than the two ends
    are looked up in ``occupied``; all C segments at once, one batch instead of C calls (the
    viewpoint search at a mission's tail made ~5,000 checks a goal selection, 90 % of its time
    one by one)."""
    a = np.asarray(from_ijk, dtype=np.int64).reshape(-1, 3)
    b = np.asarray(to_ijk, dtype=np.int64)
    if len(a) == 0:
        return -1
    delta = (b - a).astype(float)
    n = np.maximum(2, np.ceil(4.0 * np.max(np.abs(delta), axis=1)).astype(np.int64)) + 1
    k = np.arange(1, int(n.max()) - 1, dtype=float)  # interior samples (at least one)
    f = k[None, :] * (1.0 / (n[:, None] - 1))  # as np.linspace(0, 1, n)[1:-1], row by row
    cells = np.floor(a[:, None, :] + 0.5 + f[:, :, None] * delta[:, None, :]).astype(np.int64)
    ends = (cells == a[:, None, :]).all(axis=2) | (cells == b).all(axis=2)
    check = (k[None, :] <= (n[:, None] - 2)) & ~ends
    cells = np.where(check[:, :, None], cells, a[:, None, :])  # unchecked: a cell in bounds
    hit = occupied[cells[..., 0], cells[..., 1], cells[..., 2]] & check
    clear = np.flatnonzero(~hit.any(axis=1))
    return int(clear[0]) if clear.size else -1


def find_viewpoint(
    view: ViewCone,
    target_ijk: np.ndarray,
    reachable_ijk: np.ndarray,
    reachable_m: np.ndarray,
    occupied: np.ndarray,
    origin_m: np.ndarray,
    voxel_m: float,
    position_m: np.ndarray,
    max_checks: int = 48,
) -> np.ndarray | None:
    """A viewpoint voxel (3,) of ``target_ijk`` (module docstring), or None.

    ``reachable_ijk``/``reachable_m``: (K, 3) the reachable voxels and their centres [m].
    ``occupied``: the map's occupied voxels. ``position_m``: (3,) the vehicle [m]. At most
    ``max_checks`` candidates are tested for line of sight: the half nearest the vehicle
    first, then the rest spread evenly over the others by distance, so that a wall on the
    vehicle's side of the target does not hide the viewpoints on the other sides (nearest
    only, measured on generated world 8: the ceiling partitions past a wall had no viewpoint
    and the mission ended "covered" at 0.935).
    """
    target_m = np.asarray(origin_m) + (np.asarray(target_ijk) + 0.5) * voxel_m
    d = target_m - reachable_m
    dh = np.hypot(d[:, 0], d[:, 1])
    dz = np.abs(d[:, 2])
    ok = (dh >= view.min_horizontal_m) & (dz <= view.slope * dh) & (
        dh * dh + dz * dz <= view.range_m * view.range_m)
    if not ok.any():
        return None
    idx = np.flatnonzero(ok)
    need = np.maximum(view.min_horizontal_m, dz[idx] / view.slope)
    ring = dh[idx] <= need + view.ring_m
    if ring.any():
        idx = idx[ring]
    dist = np.linalg.norm(reachable_m[idx] - np.asarray(position_m, dtype=float), axis=1)
    order = idx[np.argsort(dist, kind="stable")]
    if order.size > max_checks:  # the nearest half, then the rest spread over all of them
        near = max_checks // 2
        spread = np.linspace(near, order.size - 1, max_checks - near).round().astype(np.int64)
        order = np.concatenate([order[:near], order[np.unique(spread)]])
    first = first_in_sight(occupied, reachable_ijk[order], target_ijk)
    return None if first < 0 else reachable_ijk[order[first]].copy()


VIEW_RAYS = (32, 24)
"""Rays (across, up) of the estimate of what a viewpoint shows (:func:`visible_unexplored`)."""


def visible_unexplored(
    view: ViewCone,
    eye_ijk: np.ndarray,
    target_ijk: np.ndarray,
    unexplored: np.ndarray,
    occupied: np.ndarray,
    voxel_m: float,
    rays: tuple[int, int] = VIEW_RAYS,
    box: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """The voxels of ``unexplored`` a level camera at the centre of ``eye_ijk``, turned to face
    ``target_ijk``, would see: (K,) flat indices (C order), sorted, unique.

    The camera's field of view (``view.width_slope`` across, ``view.height_slope`` up and
    down, out to ``view.sight_range_m``) is swept with ``rays`` = (across, up) rays, each
    sampled at half a voxel; a ray ends at the first voxel of ``occupied`` or at the grid's
    edge, and unexplored voxels count as transparent (they may be free), as next-best-view
    planners estimate a view's gain. The eye's own voxel is not counted. An estimate, not a
    promise: an unmapped patch of a solid's surface lets the rays into its interior.

    ``box`` = (lo, hi) voxel indices (3,) each: only the seen voxels in the box [lo, hi), the
    same ones as those of the whole result that lie in it, found by casting only the rays
    that pass through the box, and each only until it has left it (a ray leaves a box once;
    what it meets beyond cannot hide what it saw inside). A goal selection at a mission's
    tail asks this of ~50 viewpoints, each for its partition's box alone.
    """
    shape = np.asarray(unexplored.shape)
    eye = np.asarray(eye_ijk, dtype=float).reshape(3) + 0.5
    d = np.asarray(target_ijk, dtype=float).reshape(3) + 0.5 - eye
    yaw = math.atan2(d[1], d[0])
    az = yaw + np.linspace(-1.0, 1.0, rays[0]) * math.atan(view.width_slope)
    height = view.slope if view.height_slope is None else view.height_slope
    reach = view.range_m if view.sight_range_m is None else view.sight_range_m
    el = np.linspace(-1.0, 1.0, rays[1]) * math.atan(height)
    a, e = np.meshgrid(az, el, indexing="ij")
    dirs = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)],
                    axis=-1).reshape(-1, 3)
    t = np.arange(0.5, reach / voxel_m + 1e-9, 0.5)
    if box is not None:
        lo_b, hi_b = (np.asarray(v, dtype=float).reshape(3) for v in box)
        t_end = _exit_along(eye, dirs, lo_b, hi_b)
        keep = t_end >= t[0]
        dirs, t_end = dirs[keep], t_end[keep]
        if dirs.shape[0] == 0:
            return np.zeros(0, dtype=np.int64)
        t = t[: int(np.searchsorted(t, float(t_end.max()), side="right"))]
    cells = np.floor(eye + t[None, :, None] * dirs[:, None, :]).astype(np.int64)  # (R, S, 3)
    inside = ((cells >= 0) & (cells < shape)).all(axis=2)
    cells = np.where(inside[..., None], cells, 0)
    i, j, k = cells[..., 0], cells[..., 1], cells[..., 2]
    stop = occupied[i, j, k] | ~inside
    seen = ~np.logical_or.accumulate(stop, axis=1) & unexplored[i, j, k]
    seen &= ~(cells == np.floor(eye).astype(np.int64)).all(axis=2)  # not the eye's own voxel
    if box is not None:
        lo_i, hi_i = (np.asarray(v, dtype=np.int64).reshape(3) for v in box)
        seen &= ((cells >= lo_i) & (cells < hi_i)).all(axis=2)
    flat = np.ravel_multi_index((i[seen], j[seen], k[seen]), unexplored.shape)
    return np.unique(flat)


def _exit_along(eye: np.ndarray, dirs: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """For rays from ``eye`` (3,) along ``dirs`` (R, 3) (voxel units), how far (R,) each runs
    before it has left the box [lo, hi) for good, with a voxel to spare; -inf for a ray that
    never enters it (slab test on the box grown by a voxel, so that rounding cannot drop a
    sample that lies in the box)."""
    lo_g, hi_g = lo - 1.0, hi + 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        t0 = (lo_g - eye) * inv
        t1 = (hi_g - eye) * inv
    near = np.where(dirs == 0.0, np.where((eye >= lo_g) & (eye <= hi_g), -np.inf, np.inf),
                    np.minimum(t0, t1))
    far = np.where(dirs == 0.0, np.where((eye >= lo_g) & (eye <= hi_g), np.inf, -np.inf),
                   np.maximum(t0, t1))
    t_in, t_out = near.max(axis=1), far.min(axis=1)
    return np.where((t_in <= t_out) & (t_out >= 0.0), t_out + 1.0, -np.inf)


def view_target(part: Partition, index: int, unexplored: np.ndarray) -> np.ndarray | None:
    """The target of partition ``index``: its voxel in ``unexplored`` (unexplored and not
    retired) nearest its barycenter, (3,), or None if it has none."""
    lo, hi = part.lo[index], part.hi[index]
    sl = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))
    cells = np.argwhere(unexplored[sl])
    if cells.size == 0:
        return None
    cells += lo
    centres = part.origin_m + (cells + 0.5) * part.voxel_size_m
    return cells[int(np.argmin(np.linalg.norm(centres - part.barycenters_m[index], axis=1)))]


# --------------------------------------------------------------------------------------------
# The stateful selector (Algorithm 1's loop)
# --------------------------------------------------------------------------------------------


@dataclass
class _Attempt:
    choice: GoalChoice
    key: tuple[int, ...]
    explored_at_start: int
    max_stalls: int  # stalled attempts after which the box is retired
    reachable: np.ndarray | None  # the reachable voxels when chosen; None: retire the whole box


class _Stands:
    """The reachable voxels a viewpoint may be chosen among: all of them (indices and centres
    [m]), and the top and bottom one of each column (for targets above or below all of them,
    the best view is from the top or bottom of the band, and a column holds one of each)."""

    def __init__(self, reachable: np.ndarray, grid: VoxelGrid) -> None:
        centres = grid.center_of
        self.all = np.argwhere(reachable)
        self.all_m = centres(self.all)
        cols = np.argwhere(reachable.any(axis=2))
        nz = reachable.shape[2]
        col = reachable[cols[:, 0], cols[:, 1]]
        top = nz - 1 - np.argmax(col[:, ::-1], axis=1)
        bottom = np.argmax(col, axis=1)
        self.top = np.column_stack([cols, top])
        self.top_m = centres(self.top)
        self.bottom = np.column_stack([cols, bottom])
        self.bottom_m = centres(self.bottom)
        self.z_range = (int(bottom.min()), int(top.max())) if cols.size else (0, -1)

    def for_target(self, target_ijk: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The candidates for a target voxel: (K, 3) indices and (K, 3) centres [m]."""
        z = int(target_ijk[2])
        if z > self.z_range[1]:
            return self.top, self.top_m
        if z < self.z_range[0]:
            return self.bottom, self.bottom_m
        return self.all, self.all_m

    def within(self, target_ijk: np.ndarray, reach: int) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`for_target`'s candidates whose x index is within ``reach`` voxels of the
        target's, in the same order: a contiguous run of them, since every set is in C order
        (x index first). What :func:`find_viewpoint` keeps of the candidates is the same when
        ``reach`` covers the cone's range, found without measuring the whole band."""
        cells, centres = self.for_target(target_ijk)
        x = cells[:, 0]
        i = int(target_ijk[0])
        a = int(np.searchsorted(x, i - reach, side="left"))
        b = int(np.searchsorted(x, i + reach, side="right"))
        return cells[a:b], centres[a:b]


class GoalSelector:
    """Algorithm 1 over a growing map, with retirement of partitions that stop progressing.

    Usage: call :meth:`select` for the first goal and again whenever :meth:`goal_detected` is
    true (the voxel holding the goal has been mapped), or the planner reports the goal
    unreachable; ``None`` means the map is covered.

    ``params``: μ1-μ5 and the retirement rule. ``grid``: the map's grid. ``view``: the
    camera's view cone, which makes partitions out of the planner's reach viewable (module
    docstring); None: only partitions holding a reachable voxel are accessible.
    """

    def __init__(self, params: ExplorationParams, grid: VoxelGrid,
                 view: ViewCone | None = None) -> None:
        self.params = params
        self.grid = grid
        self.view = view
        self.viewpoint_goals = 0
        """Goals that were viewpoints of partitions out of the planner's reach."""
        self.views_rejected = 0
        """Viewpoints found but not taken: the camera would see too little from them."""
        self.retired = np.zeros(grid.shape, dtype=bool)
        """Voxels given up as unobservable (counted as explored by Algorithms 1 and 2)."""
        self.stalls: dict[tuple[int, ...], int] = {}
        """Stalled attempts per box (lo + hi as a tuple)."""
        self.misses: dict[tuple[int, ...], int] = {}
        """Missed attempts per box (ended with nothing gained, the goal point not reached)."""
        self.current: GoalChoice | None = None
        self.goals_selected = 0
        self.boxes_retired = 0
        self._attempt: _Attempt | None = None

    # ----------------------------------------------------------------------------------------

    def counts_function(
        self, voxel_map: VoxelMap
    ) -> Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """The box-count function of Algorithm 2 with retired voxels counted as explored."""
        box_counts = voxel_map.box_counts
        if not self.retired.any():
            return box_counts
        extra = _summed(self.retired & ~np.asarray(voxel_map.explored))

        def counts(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            total, explored, occupied = box_counts(lo, hi)
            return total, explored + _box_sum(extra, lo, hi), occupied

        return counts

    def partition(self, voxel_map: VoxelMap) -> Partition:
        """Algorithm 2 on ``voxel_map`` (retired voxels counted as explored)."""
        return partition(
            self.grid.shape,
            self.counts_function(voxel_map),
            self.params,
            self.grid.voxel_size_m,
            self.grid.origin,
        )

    def goal_detected(self, voxel_map: VoxelMap) -> bool:
        """Whether the voxel holding the current goal has been mapped (or there is none)."""
        if self.current is None:
            return True
        v = self.current.goal_voxel
        return bool(voxel_map.state[v[0], v[1], v[2]] != 0)

    def select(
        self,
        voxel_map: VoxelMap,
        position_m: np.ndarray,
        direction: np.ndarray,
        traversable: np.ndarray,
    ) -> GoalChoice | None:
        """End the current attempt and choose the next goal; ``None`` when covered.

        ``voxel_map``: a ``VoxelMap``. ``position_m``: (3,) the vehicle [m], ENU.
        ``direction``: (3,) its direction of motion (velocity, or heading; zero for none).
        ``traversable``: (nx, ny, nz) bool, the planner's traversable voxels
        (``LpaStarPlanner.graph.traversable_grid()``, or
        :func:`tacflight.planning.cost.traversable` of the map's distance field), so that
        "accessible" means exactly "the planner can reach it".
        """
        explored = np.asarray(voxel_map.explored)
        self._end_attempt(voxel_map, position_m)
        start = self.grid.index_of(np.asarray(position_m, dtype=float).reshape(1, 3))[0]
        start = np.clip(start, 0, np.asarray(self.grid.shape) - 1)
        reachable = reachable_mask(traversable, start)
        done = explored | self.retired
        part = self.partition(voxel_map)
        accessible = box_sums(reachable & ~done, part.lo, part.hi) > 0
        view: tuple[np.ndarray, np.ndarray, int] | None = None
        chosen = None
        if self.view is not None and is_covered(part, accessible, self.params):
            # What the planner can reach is covered: now what can only be seen.
            found = self._nearest_view(part, accessible, voxel_map,
                                       _Stands(reachable, self.grid), position_m, direction)
            if found is not None:
                chosen, view = found
        elif not is_covered(part, accessible, self.params):
            chosen = choose_partition(part, accessible, self.params, position_m, direction)
        if chosen is None:
            self.current = None
            return None
        index, i_prox, i_max, x, contained = chosen
        if view is not None:
            target, viewpoint, view_estimate = view
            goal = self.grid.center_of(viewpoint)
            goal_ijk, snapped = target, True
            self.viewpoint_goals += 1
        else:
            view_estimate = -1
            goal, goal_ijk, snapped = goal_in_partition(part, index, reachable, done)
        choice = GoalChoice(
            goal_enu_m=goal,
            goal_voxel=goal_ijk,
            partition_index=index,
            box_lo=part.lo[index].copy(),
            box_hi=part.hi[index].copy(),
            proximal_index=i_prox,
            max_index=i_max,
            blend_point_m=x,
            contained=contained,
            snapped=snapped,
            partition=part,
            viewpoint=view is not None,
            view_estimate=view_estimate,
        )
        self.goals_selected += 1
        _, explored_now, _ = voxel_map.box_counts(choice.box_lo, choice.box_hi)
        self._attempt = _Attempt(choice, _key(choice), int(explored_now),
                                 1 if choice.viewpoint else self.params.max_stalled_attempts,
                                 None if choice.viewpoint else reachable)
        self.current = choice
        return choice

    def _nearest_view(self, part: Partition, reached: np.ndarray, voxel_map: VoxelMap,
                      stands: _Stands, position_m: np.ndarray, direction: np.ndarray
                      ) -> tuple[tuple[int, int, int, np.ndarray, bool],
                                 tuple[np.ndarray, np.ndarray, int]] | None:
        """The viewable partition (module docstring) whose viewpoint is the proximal one
        (P_prox's rule on the viewpoints, whatever μ2), as :func:`choose_partition`'s tuple
        (P_max: the one with a viewpoint and most unexplored voxels; x: the viewpoint) with
        (target voxel, viewpoint voxel, estimate); None if no partition is viewable.

        A partition is viewable when it is sufficiently unexplored, holds no reachable voxel,
        has a viewpoint, and the camera would see at least (1 - μ1) n of its unexplored
        voxels from there (the estimate: :func:`visible_unexplored` within its box). The
        estimates are made nearest viewpoint first, until one passes: the choice is the one
        the whole set would give (the lowest rank among those that pass, ties to the lower
        index, as a stable order keeps them), and ``views_rejected`` counts only the
        estimates made (warehouse, tactical: 2,647 estimates took 4.8 s of 72.5 s, each
        selection estimating every candidate when one was flown to)."""
        assert self.view is not None
        todo = np.flatnonzero(sufficiently_unexplored(part, self.params) & ~reached)
        if todo.size == 0 or stands.all.size == 0:
            return None
        unexplored = ~(np.asarray(voxel_map.explored) | self.retired)
        occupied = np.asarray(voxel_map.occupied)
        need = (1.0 - self.params.coverage_ratio) * part.total
        reach = math.ceil(self.view.range_m / self.grid.voxel_size_m) + 1
        found: list[tuple[int, np.ndarray, np.ndarray]] = []
        for i in todo:
            target = view_target(part, int(i), unexplored)
            if target is None:
                continue
            cells, centres = stands.within(target, reach)
            viewpoint = find_viewpoint(self.view, target, cells, centres, occupied,
                                       self.grid.origin, self.grid.voxel_size_m, position_m)
            if viewpoint is not None:
                found.append((int(i), target, viewpoint))
        if not found:
            return None
        points = self.grid.center_of(np.stack([v for _, _, v in found]))
        rank = proximal_rank(points, position_m, direction, self.params.heading_weight)
        for k in np.argsort(rank, kind="stable"):
            index, target, viewpoint = found[int(k)]
            in_box = int(visible_unexplored(self.view, viewpoint, target, unexplored, occupied,
                                            self.grid.voxel_size_m,
                                            box=(part.lo[index], part.hi[index])).size)
            if in_box < max(self.params.min_progress_voxels, need[index]):
                self.views_rejected += 1
                continue
            with_view = np.zeros(part.total.shape, dtype=bool)
            with_view[[j for j, _, _ in found]] = True
            i_max = max_unexplored_index(part, with_view, position_m)
            return ((index, index, i_max, points[int(k)].copy(), True),
                    (target, viewpoint, in_box))
        return None

    def _end_attempt(self, voxel_map: VoxelMap, position_m: np.ndarray) -> None:
        attempt = self._attempt
        self._attempt = None
        if attempt is None:
            return
        lo, hi = attempt.choice.box_lo, attempt.choice.box_hi
        _, explored_now, _ = voxel_map.box_counts(lo, hi)
        gained = int(explored_now) - attempt.explored_at_start
        if gained >= self.params.min_progress_voxels:
            self.stalls.pop(attempt.key, None)
            self.misses.pop(attempt.key, None)
            return
        away = float(np.linalg.norm(np.asarray(position_m, dtype=float)
                                    - attempt.choice.goal_enu_m))
        if away > ARRIVED_M:  # a miss: the goal was not reached, so not tried
            misses = self.misses.get(attempt.key, 0) + 1
            self.misses[attempt.key] = misses
            if misses >= MAX_MISSED_ATTEMPTS:
                self._retire(attempt, voxel_map)
            return
        stalls = self.stalls.get(attempt.key, 0) + 1
        self.stalls[attempt.key] = stalls
        if stalls >= attempt.max_stalls:
            self._retire(attempt, voxel_map)

    def _retire(self, attempt: _Attempt, voxel_map: VoxelMap) -> None:
        """Give up the attempt's box (module docstring): its reachable unexplored voxels and
        the goal voxel, or all its unexplored voxels for a viewpoint attempt."""
        lo, hi = attempt.choice.box_lo, attempt.choice.box_hi
        sl = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))
        give_up = ~np.asarray(voxel_map.explored)[sl]
        if attempt.reachable is not None:  # what is out of reach stays in play
            goal = tuple(attempt.choice.goal_voxel - lo)
            unmapped = bool(give_up[goal])
            give_up &= attempt.reachable[sl]
            give_up[goal] = unmapped
        self.retired[sl] |= give_up
        self.boxes_retired += 1
        self.stalls.pop(attempt.key, None)
        self.misses.pop(attempt.key, None)


def _key(choice: GoalChoice) -> tuple[int, ...]:
    return tuple(int(v) for v in (*choice.box_lo, *choice.box_hi))
