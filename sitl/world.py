"""World files and ground truth: occupancy, observable voxels, distance to obstacles.

A world (DESIGN.md, "World files") is a TOML file in ENU metres, z up::

    name = "example"
    bounds_min = [0.0, 0.0, 0.0]
    bounds_max = [20.0, 12.0, 3.0]
    start = [1.0, 1.0, 1.2]          # take-off / initial hover point
    start_yaw_deg = 0.0              # 0 = facing +x (east), counter-clockwise positive
    [[boxes]]
    min = [4.0, 0.0, 0.0]
    max = [4.2, 8.0, 3.0]

The faces of the bounds are solid (floor, ceiling, outer walls) and so is everything outside
them; each box is a solid axis-aligned obstacle. ``name``, ``bounds_min``, ``bounds_max`` and
``start`` are required, ``start_yaw_deg`` defaults to 0 and ``boxes`` to none. Unknown keys,
wrong types, non-finite numbers, empty boxes, boxes outside the bounds and a start outside the
bounds or in an obstacle are errors (``ValueError`` naming the file and the box).

Ground truth at a voxel size: :meth:`World.grid` is the default map volume (the bounds padded
by one voxel, so that floor, ceiling and outer walls appear as occupied voxels);
:meth:`World.occupied` marks every voxel whose cube overlaps a solid with positive volume;
:meth:`World.observable` gives the voxels coverage is measured against (DESIGN.md): free voxels
6-connected to the start's voxel and occupied voxels sharing a face with one of them.
"""

from __future__ import annotations

import functools
import math
import sys
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

from tacflight.mapping.grid import VoxelGrid
from tacflight.messages import Pose
from tacflight.params import CONFIG_DIR

WORLDS_DIR = CONFIG_DIR / "worlds"
"""Where the bundled worlds live (``config/worlds/NAME.toml``)."""

DEFAULT_WORLD = "office"
"""The bundled world used when none is named."""

_TOP_KEYS = ("name", "bounds_min", "bounds_max", "start", "start_yaw_deg", "boxes")
_REQUIRED_KEYS = ("name", "bounds_min", "bounds_max", "start")
_BOX_KEYS = ("min", "max")

_INDEX_EPS = 1e-6
"""Tolerance, in voxels, when deciding which voxels a box face cuts (a face within 1e-6 voxel
of a voxel face is taken to lie on it, so it does not claim a sliver of the next voxel)."""

Vec3 = tuple[float, float, float]


def _vec3(name: str, value: Any) -> Vec3:
    """Check a TOML value is an array of three finite numbers and convert it."""
    if not isinstance(value, list | tuple):
        raise ValueError(
            f"{name} must be an array of 3 numbers, got {type(value).__name__} {value!r}"
        )
    if len(value) != 3:
        raise ValueError(f"{name} must have 3 entries, got {len(value)}: {value!r}")
    out = []
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ValueError(f"{name}[{i}] must be a number, got {type(v).__name__} {v!r}")
        if isinstance(v, int) and abs(v) > sys.float_info.max:
            raise ValueError(f"{name}[{i}] must be finite, got an integer beyond float range")
        if not math.isfinite(v):
            raise ValueError(f"{name}[{i}] must be finite, got {v!r}")
        out.append(float(v))
    return (out[0], out[1], out[2])


@dataclass(frozen=True)
class Box:
    """A solid axis-aligned box obstacle.

    ``min_m``, ``max_m``: (3,) its minimum and maximum corners, ENU [m]; ``min_m < max_m`` on
    every axis (a box has positive volume).
    """

    min_m: Vec3
    max_m: Vec3

    def __post_init__(self) -> None:
        for label, corner in (("min", self.min_m), ("max", self.max_m)):
            if len(corner) != 3 or not all(math.isfinite(float(c)) for c in corner):
                raise ValueError(f"{label} must be 3 finite numbers, got {corner!r}")
        bad = [a for a in range(3) if not self.min_m[a] < self.max_m[a]]
        if bad:
            axis = "xyz"[bad[0]]
            raise ValueError(
                f"min must be < max on every axis, but on {axis} min = {self.min_m[bad[0]]} and "
                f"max = {self.max_m[bad[0]]}"
            )

    @property
    def size_m(self) -> np.ndarray:
        """Edge lengths (3,) [m]."""
        return np.asarray(self.max_m) - np.asarray(self.min_m)

    @property
    def corners_m(self) -> np.ndarray:
        """The 8 corners (8, 3), ENU [m]; corner ``c`` takes max on axis ``a`` iff bit ``a`` of
        ``c`` is set."""
        lo, hi = np.asarray(self.min_m), np.asarray(self.max_m)
        bits = (np.arange(8)[:, None] >> np.arange(3)[None, :]) & 1
        return np.where(bits == 1, hi, lo)


@dataclass(frozen=True)
class World:
    """A simulated indoor world: a solid-walled volume with box obstacles inside.

    ``bounds_min_m``, ``bounds_max_m``: (3,) corners of the flyable volume, ENU [m]; its faces
    and everything outside are solid. ``start_m``: (3,) take-off / initial hover point, ENU
    [m], strictly inside the bounds and outside every box. ``start_yaw_deg``: initial heading
    [deg], 0 along +x, counter-clockwise positive. ``boxes``: the obstacles, each inside the
    bounds. ``source``: where the world came from (a file path), used in error messages.
    """

    name: str
    bounds_min_m: Vec3
    bounds_max_m: Vec3
    start_m: Vec3
    start_yaw_deg: float = 0.0
    boxes: tuple[Box, ...] = ()
    source: str = "<table>"

    def __post_init__(self) -> None:
        where = self.source
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"{where}: name must be a non-empty string, got {self.name!r}")
        lo = np.asarray(self.bounds_min_m, dtype=float)
        hi = np.asarray(self.bounds_max_m, dtype=float)
        start = np.asarray(self.start_m, dtype=float)
        for label, vec in (("bounds_min", lo), ("bounds_max", hi), ("start", start)):
            if vec.shape != (3,) or not np.all(np.isfinite(vec)):
                raise ValueError(f"{where}: {label} must be 3 finite numbers, got {vec!r}")
        if not math.isfinite(self.start_yaw_deg):
            raise ValueError(f"{where}: start_yaw_deg must be finite, got {self.start_yaw_deg}")
        for a in range(3):
            if not lo[a] < hi[a]:
                raise ValueError(
                    f"{where}: bounds_min must be < bounds_max on every axis, but on "
                    f"{'xyz'[a]} bounds_min = {lo[a]} and bounds_max = {hi[a]}"
                )
        for i, box in enumerate(self.boxes):
            if not isinstance(box, Box):
                raise ValueError(f"{where}: boxes[{i}] must be a Box, got {type(box).__name__}")
            outside = np.any(np.asarray(box.min_m) < lo - 1e-9)
            outside = outside or np.any(np.asarray(box.max_m) > hi + 1e-9)
            if outside:
                raise ValueError(
                    f"{where}: boxes[{i}] ({box.min_m} .. {box.max_m}) is not inside the bounds "
                    f"({self.bounds_min_m} .. {self.bounds_max_m})"
                )
        if not (np.all(start > lo) and np.all(start < hi)):
            raise ValueError(
                f"{where}: start {self.start_m} is not strictly inside the bounds "
                f"({self.bounds_min_m} .. {self.bounds_max_m})"
            )
        for i, box in enumerate(self.boxes):
            if np.all(start >= np.asarray(box.min_m)) and np.all(start <= np.asarray(box.max_m)):
                raise ValueError(
                    f"{where}: start {self.start_m} lies in the obstacle boxes[{i}] "
                    f"({box.min_m} .. {box.max_m})"
                )

    # ----------------------------------------------------------------------------------------
    # Construction
    # ----------------------------------------------------------------------------------------

    @staticmethod
    def from_table(table: Mapping[str, Any], source: str = "<table>") -> World:
        """Build a world from a parsed TOML table (the format in the module docstring).

        ``source`` names the origin in error messages. Raises ``ValueError`` naming the source
        and the key or box (``office.toml: boxes[3].max[2] must be a number``) for an unknown
        or missing key, a wrong type or length, a non-finite number, ``min >= max``, a box
        outside the bounds, or a start outside the bounds or inside an obstacle.
        """
        if not isinstance(table, Mapping):
            raise ValueError(f"{source}: a world must be a table, got {type(table).__name__}")
        unknown = sorted(set(table) - set(_TOP_KEYS))
        if unknown:
            raise ValueError(
                f"{source}: {unknown[0]!r} is not a world key (known: {', '.join(_TOP_KEYS)})"
            )
        missing = [k for k in _REQUIRED_KEYS if k not in table]
        if missing:
            raise ValueError(f"{source}: missing required key {missing[0]!r}")
        try:
            name = table["name"]
            if not isinstance(name, str) or not name:
                raise ValueError(f"name must be a non-empty string, got {name!r}")
            bounds_min = _vec3("bounds_min", table["bounds_min"])
            bounds_max = _vec3("bounds_max", table["bounds_max"])
            start = _vec3("start", table["start"])
            yaw = table.get("start_yaw_deg", 0.0)
            if isinstance(yaw, bool) or not isinstance(yaw, int | float):
                raise ValueError(
                    f"start_yaw_deg must be a number, got {type(yaw).__name__} {yaw!r}"
                )
            if (isinstance(yaw, int) and abs(yaw) > sys.float_info.max) or not math.isfinite(yaw):
                raise ValueError(f"start_yaw_deg must be finite, got {yaw!r}")
            raw_boxes = table.get("boxes", [])
            if not isinstance(raw_boxes, list | tuple):
                raise ValueError(
                    f"boxes must be an array of tables ([[boxes]]), got {type(raw_boxes).__name__}"
                )
        except ValueError as exc:
            raise ValueError(f"{source}: {exc}") from None
        boxes = []
        for i, raw in enumerate(raw_boxes):
            label = f"boxes[{i}]"
            if not isinstance(raw, Mapping):
                raise ValueError(f"{source}: {label} must be a table, got {type(raw).__name__}")
            unknown = sorted(set(raw) - set(_BOX_KEYS))
            if unknown:
                raise ValueError(
                    f"{source}: {label}: {unknown[0]!r} is not a box key (known: min, max)"
                )
            for key in _BOX_KEYS:
                if key not in raw:
                    raise ValueError(f"{source}: {label}: missing required key {key!r}")
            try:
                boxes.append(
                    Box(_vec3(f"{label}.min", raw["min"]), _vec3(f"{label}.max", raw["max"]))
                )
            except ValueError as exc:
                msg = str(exc)
                prefix = "" if msg.startswith(label) else f"{label}: "
                raise ValueError(f"{source}: {prefix}{msg}") from None
        return World(
            name=name,
            bounds_min_m=bounds_min,
            bounds_max_m=bounds_max,
            start_m=start,
            start_yaw_deg=float(yaw),
            boxes=tuple(boxes),
            source=source,
        )

    # ----------------------------------------------------------------------------------------
    # Geometry helpers
    # ----------------------------------------------------------------------------------------

    @property
    def start_yaw_rad(self) -> float:
        """Initial heading [rad], 0 along +x, counter-clockwise positive."""
        return math.radians(self.start_yaw_deg)

    def start_pose(self) -> Pose:
        """The take-off pose: at :attr:`start_m`, level, heading :attr:`start_yaw_rad`."""
        return Pose.from_yaw(np.asarray(self.start_m, dtype=float), self.start_yaw_rad)

    @property
    def extent_m(self) -> np.ndarray:
        """Size (3,) of the bounds [m]."""
        return np.asarray(self.bounds_max_m) - np.asarray(self.bounds_min_m)

    @functools.cached_property
    def box_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """Minimum and maximum corners of all boxes, each (B, 3) ENU [m]. Read-only."""
        lo = np.array([b.min_m for b in self.boxes], dtype=float).reshape(-1, 3)
        hi = np.array([b.max_m for b in self.boxes], dtype=float).reshape(-1, 3)
        lo.setflags(write=False)
        hi.setflags(write=False)
        return lo, hi

    # ----------------------------------------------------------------------------------------
    # Ground truth on a voxel grid
    # ----------------------------------------------------------------------------------------

    def map_bounds(self, voxel_size_m: float) -> tuple[Vec3, Vec3]:
        """The default map volume V: the bounds padded by one voxel on every side, as
        ``(min, max)`` ENU [m] tuples for :meth:`tacflight.params.MapParams.with_bounds`."""
        if not (math.isfinite(voxel_size_m) and voxel_size_m > 0):
            raise ValueError(f"voxel_size_m must be a finite number > 0, got {voxel_size_m!r}")
        lo = tuple(float(v) - voxel_size_m for v in self.bounds_min_m)
        hi = tuple(float(v) + voxel_size_m for v in self.bounds_max_m)
        return (lo[0], lo[1], lo[2]), (hi[0], hi[1], hi[2])

    def grid(self, voxel_size_m: float) -> VoxelGrid:
        """The default map grid at ``voxel_size_m`` [m]: :meth:`map_bounds`, rounded up to whole
        voxels at the maximum corner. Floor, ceiling and outer walls fall in its outer layer."""
        lo, hi = self.map_bounds(voxel_size_m)
        return VoxelGrid.covering(lo, hi, voxel_size_m)

    def occupied(self, grid: VoxelGrid) -> np.ndarray:
        """Ground-truth occupancy, bool array ``grid.shape``.

        A voxel is occupied if its cube overlaps a box with positive volume, or if any part of
        it lies outside the bounds. Overlap, not the centre, decides, so a 0.1 m wall still
        shows at 0.2 m voxels. Cost: one slice assignment per box.
        """
        shape = grid.shape
        occ = np.zeros(shape, dtype=bool)
        lo_b = np.asarray(self.bounds_min_m)
        hi_b = np.asarray(self.bounds_max_m)
        a = (lo_b - grid.origin) / grid.voxel_size_m
        b = (hi_b - grid.origin) / grid.voxel_size_m
        # Voxels lying wholly inside the bounds: [ceil(a), floor(b)) per axis.
        inside_lo = np.clip(np.ceil(a - _INDEX_EPS), 0, shape).astype(int)
        inside_hi = np.clip(np.floor(b + _INDEX_EPS), 0, shape).astype(int)
        occ[:] = True
        if np.all(inside_hi > inside_lo):
            occ[
                inside_lo[0] : inside_hi[0],
                inside_lo[1] : inside_hi[1],
                inside_lo[2] : inside_hi[2],
            ] = False
        boxes_lo, boxes_hi = self.box_arrays
        i0 = np.floor((boxes_lo - grid.origin) / grid.voxel_size_m + _INDEX_EPS)
        i1 = np.ceil((boxes_hi - grid.origin) / grid.voxel_size_m - _INDEX_EPS)
        i0 = np.clip(i0, 0, shape).astype(int)
        i1 = np.clip(i1, 0, shape).astype(int)
        for s, e in zip(i0, i1, strict=True):
            if np.all(e > s):
                occ[s[0] : e[0], s[1] : e[1], s[2] : e[2]] = True
        return occ

    def start_voxel(self, grid: VoxelGrid) -> tuple[int, int, int]:
        """Index (i, j, k) of the voxel holding the start point. Raises ``ValueError`` if the
        grid does not contain it."""
        ijk = grid.index_of(np.asarray(self.start_m)[None, :])[0]
        if not grid.in_bounds(ijk[None, :])[0]:
            raise ValueError(f"{self.source}: start {self.start_m} is outside the grid {grid}")
        return int(ijk[0]), int(ijk[1]), int(ijk[2])

    def observable(
        self, grid: VoxelGrid, occupied: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The voxels coverage is measured against, each a bool array ``grid.shape``.

        ``free_obs``: free voxels 6-connected to the voxel holding the start. ``occ_obs``:
        occupied voxels sharing a face with a voxel of ``free_obs``; the interior of a solid
        never counts. ``occupied`` may pass a precomputed :meth:`occupied` of the same grid.
        Raises ``ValueError`` if the start's voxel is occupied at this voxel size.
        """
        occ = self.occupied(grid) if occupied is None else np.asarray(occupied, dtype=bool)
        if occ.shape != grid.shape:
            raise ValueError(f"occupied has shape {occ.shape}, the grid {grid.shape}")
        start = self.start_voxel(grid)
        if occ[start]:
            raise ValueError(
                f"{self.source}: the start's voxel {start} is occupied at "
                f"{grid.voxel_size_m} m voxels; move the start further from obstacles"
            )
        labels, _ = ndimage.label(~occ)  # default structure: 6-connectivity
        free_obs = labels == labels[start]
        cross = ndimage.generate_binary_structure(3, 1)
        occ_obs = occ & ndimage.binary_dilation(free_obs, structure=cross)
        return free_obs, occ_obs

    # ----------------------------------------------------------------------------------------
    # Exact distances
    # ----------------------------------------------------------------------------------------

    def _bounds_distance(self, flat: np.ndarray) -> np.ndarray:
        """Distance (N,) [m] from points (N, 3) to the outside of the bounds; 0 outside."""
        lo_b = np.asarray(self.bounds_min_m)
        hi_b = np.asarray(self.bounds_max_m)
        return np.maximum(np.minimum(flat - lo_b, hi_b - flat).min(axis=1), 0.0)

    def obstacle_distance(self, points_m: np.ndarray) -> np.ndarray:
        """Euclidean distance [m] from each point to the nearest solid, shape ``points.shape[:-1]``.

        ``points_m``: (..., 3) ENU [m]. Solids are the boxes and the outside of the bounds (the
        bound faces). 0 inside or on a solid. Exact; vectorized over points, one pass per box.
        """
        p = np.asarray(points_m, dtype=float)
        if p.shape[-1] != 3:
            raise ValueError(f"points_m must have shape (..., 3), got {p.shape}")
        flat = p.reshape(-1, 3)
        dist = self._bounds_distance(flat)
        boxes_lo, boxes_hi = self.box_arrays
        for lo, hi in zip(boxes_lo, boxes_hi, strict=True):
            gap = np.maximum(np.maximum(lo - flat, flat - hi), 0.0)
            np.minimum(dist, np.sqrt(np.einsum("ij,ij->i", gap, gap)), out=dist)
        return dist.reshape(p.shape[:-1])

    def segment_distance(self, a_m: np.ndarray, b_m: np.ndarray) -> np.ndarray:
        """Exact distance [m] from each segment a→b to the nearest solid, shape ``a.shape[:-1]``.

        ``a_m``, ``b_m``: (..., 3) end points, ENU [m]. 0 if a segment touches a solid. The
        distance to the bound faces is smallest at an end point; the distance to a box is a
        convex piecewise-quadratic function of the segment parameter, minimized in closed form
        on each piece, and only worked out for the boxes whose bounding-box distance to the
        segment is below the end points' distance to the nearest solid.
        """
        a, b, out_shape = self._segments(a_m, b_m)
        dist = np.minimum(self.obstacle_distance(a), self.obstacle_distance(b))
        seg, box = self._candidate_pairs(a, b, dist)
        if len(seg):
            d = _segment_box_distance(a[seg], b[seg], *(arr[box] for arr in self.box_arrays))
            np.minimum.at(dist, seg, d)
        return dist.reshape(out_shape)

    def segment_clear(self, a_m: np.ndarray, b_m: np.ndarray, clearance_m: float) -> np.ndarray:
        """Whether each segment a→b keeps at least ``clearance_m`` [m] from every solid.

        ``a_m``, ``b_m``: (..., 3) ENU [m]; returns bool ``a.shape[:-1]``. Equivalent to
        ``segment_distance(a, b) >= clearance_m``, but skips the boxes farther than the
        clearance.
        """
        a, b, out_shape = self._segments(a_m, b_m)
        ok = np.minimum(self._bounds_distance(a), self._bounds_distance(b)) >= clearance_m
        seg, box = self._candidate_pairs(a, b, np.full(len(a), float(clearance_m)))
        if len(seg):
            d = _segment_box_distance(a[seg], b[seg], *(arr[box] for arr in self.box_arrays))
            ok[seg[d < clearance_m]] = False
        return ok.reshape(out_shape)

    @staticmethod
    def _segments(
        a_m: np.ndarray, b_m: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
        a = np.asarray(a_m, dtype=float)
        b = np.asarray(b_m, dtype=float)
        if a.shape != b.shape or a.shape[-1:] != (3,):
            raise ValueError(
                f"a_m and b_m must have the same shape (..., 3), got {a.shape} and {b.shape}"
            )
        return a.reshape(-1, 3), b.reshape(-1, 3), a.shape[:-1]

    def _candidate_pairs(
        self, a: np.ndarray, b: np.ndarray, threshold: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(segment, box) index pairs whose bounding boxes are closer than ``threshold`` (S,)
        [m]: the only boxes that can bring a segment's distance below it."""
        boxes_lo, boxes_hi = self.box_arrays
        if not len(boxes_lo) or not len(a):
            return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
        segs, boxes = [], []
        chunk = max(1, 1_000_000 // (3 * len(boxes_lo)))  # bound the (chunk, B, 3) temporaries
        for s in range(0, len(a), chunk):
            seg_lo = np.minimum(a[s : s + chunk], b[s : s + chunk])[:, None, :]
            seg_hi = np.maximum(a[s : s + chunk], b[s : s + chunk])[:, None, :]
            gap = np.maximum(np.maximum(boxes_lo[None] - seg_hi, seg_lo - boxes_hi[None]), 0.0)
            lower = np.sqrt(np.einsum("sbx,sbx->sb", gap, gap))  # lower bounds on the distance
            seg, box = np.nonzero(lower < threshold[s : s + chunk, None])
            segs.append(seg + s)
            boxes.append(box)
        return np.concatenate(segs), np.concatenate(boxes)


def _segment_box_distance(
    a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> np.ndarray:
    """Exact distances (N,) [m] from segments a→b to boxes lo..hi, all (N, 3), pairwise.

    Along a segment p(t) = a + t (b - a), t in [0, 1], the squared distance to a box is
    Σ_axis gap(t)², with gap(t) = max(lo - p, 0, p - hi): convex, and quadratic between the (at
    most 6) parameters where p crosses a box face. Its minimum is at a piece's end or at the
    vertex of the piece's quadratic clipped to the piece; all 15 candidates are evaluated.
    """
    d = b - a
    with np.errstate(divide="ignore", invalid="ignore"):
        breaks = np.concatenate([(lo - a) / d, (hi - a) / d], axis=-1)  # (N, 6)
    breaks = np.where(np.isfinite(breaks), np.clip(breaks, 0.0, 1.0), 0.0)
    n = len(a)
    knots = np.concatenate([np.zeros((n, 1)), breaks, np.ones((n, 1))], axis=-1)  # (N, 8)
    knots.sort(axis=-1)
    mid = 0.5 * (knots[:, :-1] + knots[:, 1:])  # (N, 7)
    a3, d3, lo3, hi3 = a[:, None, :], d[:, None, :], lo[:, None, :], hi[:, None, :]
    p_mid = a3 + mid[..., None] * d3  # (N, 7, 3)
    below = p_mid < lo3
    above = p_mid > hi3
    # On a piece, the gap on each active axis is alpha + beta t (0 on the others).
    alpha = np.where(below, lo3 - a3, np.where(above, a3 - hi3, 0.0))
    beta = np.where(below, -d3, np.where(above, d3, 0.0))
    num = -(alpha * beta).sum(axis=-1)
    den = (beta * beta).sum(axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        vertex = np.where(den > 0, num / den, mid)
    vertex = np.clip(vertex, knots[:, :-1], knots[:, 1:])
    cand = np.concatenate([knots, vertex], axis=-1)  # (N, 15)
    p = a3 + cand[..., None] * d3  # (N, 15, 3)
    gap = np.maximum(np.maximum(lo3 - p, p - hi3), 0.0)
    return np.sqrt(np.einsum("nkx,nkx->nk", gap, gap).min(axis=-1))


def world_path(name: str) -> Path:
    """The file of the bundled world ``name`` (``config/worlds/NAME.toml``).

    Raises ``ValueError`` listing the bundled worlds if there is none of that name.
    """
    path = WORLDS_DIR / f"{name}.toml"
    if not path.is_file():
        known = sorted(p.stem for p in WORLDS_DIR.glob("*.toml"))
        raise ValueError(f"no bundled world {name!r} in {WORLDS_DIR} (known: {', '.join(known)})")
    return path


def load_world(path_or_name: str | Path) -> World:
    """Load a world from a TOML file, or a bundled world by name (see :func:`world_path`).

    An existing file takes precedence over a bundled name. Raises ``ValueError`` naming the
    file for a missing file, invalid TOML, or any problem :meth:`World.from_table` finds.
    """
    path = Path(path_or_name)
    if not path.is_file():
        if isinstance(path_or_name, str) and path.suffix == "" and len(path.parts) == 1:
            path = world_path(path_or_name)
        else:
            raise ValueError(f"world file {str(path_or_name)!r} not found")
    try:
        with path.open("rb") as fh:
            table = tomllib.load(fh)
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise ValueError(f"{path}: not valid TOML: {type(exc).__name__}: {exc}"[:400]) from None
    return World.from_table(table, source=str(path))
