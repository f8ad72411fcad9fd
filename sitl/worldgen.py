"""Seeded random indoor worlds for soak tests: rooms, doorways, furniture, pillars, beams.

:func:`generate_world` draws a :class:`~sitl.world.World` (DESIGN.md, "World files") from a
seed; the same seed and parameters give the identical world. :func:`to_toml` writes it in the
world-file format, so that a failing seed can be saved and replayed with
``tacflight sim --world FILE`` (or ``python -m sitl.worldgen SEED -o FILE``).

A world is built on a plan grid of ``grid_m`` (0.2 m, the map's voxel), in ENU metres, z up:

1. **Shell**: x extent in ``length_m``, y extent in ``width_m``, height in ``height_m``; the
   bounds' faces are the floor, ceiling and outer walls.
2. **Rooms**: the floor is cut by binary space partition into rooms no narrower than
   ``min_room_side_m``; each cut is a ``wall_thickness_m`` wall from floor to ceiling with one
   or two doorways ``door_width_m`` wide (never under 1.2 m, the vehicle's passage), a lintel
   above the door height if the ceiling is higher. A later wall never meets an earlier one
   within ``door_margin_m`` of a doorway, so by induction over the partition every room is
   connected to every other.
3. **Furniture**, per room: low boxes (desks, crates, counters; at most 1 m high, seen from
   above at flight height), tall boxes (floor-to-ceiling cupboards, flush against a wall),
   pillars (floor-to-ceiling, free-standing, sometimes a regular grid in a hall) and ceiling
   beams (underside no lower than 2.4 m). Every box is either flush against a wall or at least
   ``passage_m`` from it, at least ``passage_m`` from every other box (on some axis), and
   outside the approach zone in front of every doorway: no box closes a pocket off, nothing
   leaves a slot the vehicle cannot fly through, and (as in the bundled worlds) every
   observable surface can be seen from about 1.2 m.
4. **Start**: a point at ``start_height_m`` at least ``start_clearance_m`` from every solid.
5. **Check**: on the ground truth at ``grid_m`` voxels, the fraction of the free voxels that
   are 6-connected to the start (:meth:`~sitl.world.World.observable`) must be at least
   ``min_reachable_fraction``; a room holding unreachable voxels is furnished again (at last
   emptied), and the whole layout is drawn again if that does not help.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sitl.world import Box, World
from tacflight.params import check_positive, check_range

log = logging.getLogger(__name__)

MIN_DOOR_WIDTH_M = 1.2
"""The narrowest doorway a generated world may have [m] (the vehicle's passage)."""

Rect = tuple[int, int, int, int]
"""A plan rectangle ``(x0, y0, x1, y1)`` in grid units, ``x0 < x1``, ``y0 < y1``."""


@dataclass(frozen=True)
class WorldGenParams:
    """What :func:`generate_world` draws from. Ranges are ``(min, max)`` pairs.

    ``length_m``: x extent [m] (8-30). ``width_m``: y extent [m] (6-20). ``height_m``: floor to
    ceiling [m] (2.5-4). ``grid_m``: the plan quantum every wall, door and box edge lies on
    [m] (0.2, the presets' voxel). ``wall_thickness_m``: interior walls [m] (0.2).
    ``min_room_side_m``: narrowest room [m] (3). ``room_area_m2``: a room larger than a value
    drawn from this range is split again [m²] (12-45); ``hall_probability``: the chance that a
    world draws large halls instead (room areas 60-250 m²). ``door_width_m``: doorway widths
    [m] (1.2-1.6, never below 1.2). ``door_height_m``: doorway heights [m] (2.2-2.4; a lintel
    fills the wall above when the ceiling is higher). ``door_margin_m``: a doorway's minimum
    distance from a wall end or a wall that meets it [m] (0.6). ``passage_m``: the minimum gap
    between a box and a wall it is not flush against, or between two boxes [m] (1.2).
    ``furniture_per_m2``: mean number of furniture items per m² of room (1/10).
    ``start_height_m``: the start's height [m] (1.2). ``start_clearance_m``: its minimum
    distance from every solid [m] (1.0). ``min_reachable_fraction``: the fraction of free
    voxels that must be connected to the start (0.995). ``max_attempts``: how many times a
    room is furnished again, and a layout drawn again, before giving up (8).
    """

    length_m: tuple[float, float] = (8.0, 30.0)
    width_m: tuple[float, float] = (6.0, 20.0)
    height_m: tuple[float, float] = (2.5, 4.0)
    grid_m: float = 0.2
    wall_thickness_m: float = 0.2
    min_room_side_m: float = 3.0
    room_area_m2: tuple[float, float] = (12.0, 45.0)
    hall_probability: float = 0.15
    door_width_m: tuple[float, float] = (1.2, 1.6)
    door_height_m: tuple[float, float] = (2.2, 2.4)
    door_margin_m: float = 0.6
    passage_m: float = 1.2
    furniture_per_m2: float = 0.1
    start_height_m: float = 1.2
    start_clearance_m: float = 1.0
    min_reachable_fraction: float = 0.995
    max_attempts: int = 8

    def __post_init__(self) -> None:
        for name in ("length_m", "width_m", "height_m", "room_area_m2", "door_width_m",
                     "door_height_m"):
            value = getattr(self, name)
            if len(value) != 2:
                raise ValueError(f"worldgen.{name} must be a (min, max) pair, got {value!r}")
            check_positive(f"worldgen.{name}[0]", value[0])
            check_positive(f"worldgen.{name}[1]", value[1])
            if value[0] > value[1]:
                raise ValueError(f"worldgen.{name} must have min <= max, got {value!r}")
        for name in ("grid_m", "wall_thickness_m", "min_room_side_m", "door_margin_m",
                     "passage_m", "start_height_m", "start_clearance_m"):
            check_positive(f"worldgen.{name}", getattr(self, name))
        check_range("worldgen.hall_probability", self.hall_probability, 0.0, 1.0)
        check_range("worldgen.furniture_per_m2", self.furniture_per_m2, 0.0, 1.0)
        check_range("worldgen.min_reachable_fraction", self.min_reachable_fraction, 0.0, 1.0)
        if isinstance(self.max_attempts, bool) or not isinstance(self.max_attempts, int) or \
                self.max_attempts < 1:
            raise ValueError(f"worldgen.max_attempts must be an integer >= 1, got "
                             f"{self.max_attempts!r}")
        if self.door_width_m[0] < MIN_DOOR_WIDTH_M:
            raise ValueError(f"worldgen.door_width_m must not go below {MIN_DOOR_WIDTH_M} m "
                             f"(the vehicle's passage), got {self.door_width_m!r}")
        if self.min_room_side_m < self.door_width_m[1] + 2 * self.door_margin_m:
            raise ValueError(f"worldgen.min_room_side_m ({self.min_room_side_m}) must hold the "
                             f"widest doorway and its margins ({self.door_width_m[1]} + 2 x "
                             f"{self.door_margin_m})")
        if self.length_m[0] < self.min_room_side_m or self.width_m[0] < self.min_room_side_m:
            raise ValueError("worldgen.length_m and worldgen.width_m must not go below "
                             f"min_room_side_m ({self.min_room_side_m})")
        if self.start_height_m < self.start_clearance_m or \
                self.height_m[0] - self.start_height_m < self.start_clearance_m:
            raise ValueError(f"worldgen.start_height_m ({self.start_height_m}) must leave "
                             f"start_clearance_m ({self.start_clearance_m}) to the floor and to "
                             f"the lowest ceiling ({self.height_m[0]})")
        for name in ("length_m", "width_m"):
            lo = getattr(self, name)[0]
            if lo < 2 * self.start_clearance_m + self.grid_m:
                raise ValueError(f"worldgen.{name} must leave room for the start's clearance")


SIZES: dict[str, WorldGenParams] = {
    "small": WorldGenParams(length_m=(8.0, 12.0), width_m=(6.0, 9.0), height_m=(2.5, 3.0)),
    "medium": WorldGenParams(length_m=(12.0, 20.0), width_m=(8.0, 14.0)),
    "large": WorldGenParams(length_m=(20.0, 30.0), width_m=(14.0, 20.0)),
    "any": WorldGenParams(),
}
"""Named parameter sets for :func:`generate_world`'s ``size``."""


# --------------------------------------------------------------------------------------------
# Plan geometry in grid units
# --------------------------------------------------------------------------------------------


def _overlap(a: Rect, b: Rect) -> bool:
    """Whether two rectangles share positive area."""
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _grow(r: Rect, d: int) -> Rect:
    return (r[0] - d, r[1] - d, r[2] + d, r[3] + d)


def _touches(door: Rect, room: Rect) -> bool:
    """Whether a doorway opening shares a boundary segment of positive length with a room."""
    x_overlap = min(door[2], room[2]) - max(door[0], room[0])
    y_overlap = min(door[3], room[3]) - max(door[1], room[1])
    on_x_side = (door[2] == room[0] or door[0] == room[2]) and y_overlap > 0
    on_y_side = (door[3] == room[1] or door[1] == room[3]) and x_overlap > 0
    return on_x_side or on_y_side


@dataclass
class _Solid:
    """A box in grid units (plan) and metres (height)."""

    rect: Rect
    z0_m: float
    z1_m: float


@dataclass
class _Layout:
    nx: int
    ny: int
    height_m: float
    rooms: list[Rect]
    walls: list[_Solid]
    doors: list[Rect]


class _Units:
    """Conversions between grid units and metres."""

    def __init__(self, p: WorldGenParams) -> None:
        self.g = p.grid_m
        self.p = p

    def n(self, metres: float) -> int:
        """Metres -> whole grid units, rounded up (a minimum stays a minimum)."""
        return max(1, math.ceil(metres / self.g - 1e-9))

    def m(self, units: int) -> float:
        return round(units * self.g, 6)

    def draw(self, rng: np.random.Generator, lo_m: float, hi_m: float) -> int:
        """A whole number of units uniformly in [lo_m, hi_m]."""
        lo = self.n(lo_m)
        hi = max(lo, math.floor(hi_m / self.g + 1e-9))
        return int(rng.integers(lo, hi + 1))


# --------------------------------------------------------------------------------------------
# Rooms and doorways
# --------------------------------------------------------------------------------------------


def _layout(rng: np.random.Generator, p: WorldGenParams) -> _Layout:
    u = _Units(p)
    nx = u.draw(rng, *p.length_m)
    ny = u.draw(rng, *p.width_m)
    height = round(float(rng.uniform(*p.height_m)), 1)
    height = min(max(height, p.height_m[0]), p.height_m[1])
    hall = bool(rng.random() < p.hall_probability)
    area_range = (60.0, 250.0) if hall else p.room_area_m2
    t = u.n(p.wall_thickness_m)
    side = u.n(p.min_room_side_m)
    margin = u.n(p.door_margin_m)
    rooms: list[Rect] = []
    walls: list[_Solid] = []
    doors: list[Rect] = []
    pending: list[Rect] = [(0, 0, nx, ny)]
    while pending:
        region = pending.pop()
        x0, y0, x1, y1 = region
        w, h = x1 - x0, y1 - y0
        target = float(rng.uniform(*area_range))
        if w * h * p.grid_m**2 <= target:
            rooms.append(region)
            continue
        axes = [0, 1] if w >= h else [1, 0]
        if rng.random() < 0.2:
            axes.reverse()
        for axis in axes:
            cut = _choose_cut(rng, region, axis, doors, t, side, margin)
            if cut is None:
                continue
            a, b, wall_rect = _split(region, axis, cut, t)
            walls_new, doors_new = _wall_with_doors(rng, wall_rect, axis, height, p, u, margin)
            walls.extend(walls_new)
            doors.extend(doors_new)
            pending.extend((b, a))
            break
        else:
            rooms.append(region)
    rooms.sort()
    return _Layout(nx, ny, height, rooms, walls, doors)


def _choose_cut(rng: np.random.Generator, region: Rect, axis: int, doors: list[Rect], t: int,
                side: int, margin: int) -> int | None:
    """Where a wall splitting ``region`` across ``axis`` (0: a wall at x = cut) may start, or
    None: both rooms at least ``side`` wide, the wall at least ``margin`` from every doorway
    on the region's boundary."""
    lo_a, hi_a = (region[0], region[2]) if axis == 0 else (region[1], region[3])
    first, last = lo_a + side, hi_a - side - t
    if last < first:
        return None
    allowed = np.ones(last - first + 1, dtype=bool)
    for door in doors:
        if not _touches(door, region):
            continue
        d0, d1 = (door[0], door[2]) if axis == 0 else (door[1], door[3])
        # A wall [c, c + t] must keep `margin` from the opening [d0, d1].
        bad_lo, bad_hi = d0 - margin - t, d1 + margin
        i0, i1 = max(bad_lo + 1, first), min(bad_hi - 1, last)
        if i1 >= i0:
            allowed[i0 - first : i1 - first + 1] = False
    options = np.flatnonzero(allowed)
    if not len(options):
        return None
    return int(first + options[rng.integers(len(options))])


def _split(region: Rect, axis: int, cut: int, t: int) -> tuple[Rect, Rect, Rect]:
    x0, y0, x1, y1 = region
    if axis == 0:
        return (x0, y0, cut, y1), (cut + t, y0, x1, y1), (cut, y0, cut + t, y1)
    return (x0, y0, x1, cut), (x0, cut + t, x1, y1), (x0, cut, x1, cut + t)


def _wall_with_doors(rng: np.random.Generator, wall: Rect, axis: int, height_m: float,
                     p: WorldGenParams, u: _Units, margin: int
                     ) -> tuple[list[_Solid], list[Rect]]:
    """The boxes of a wall with one or two doorways (lintels above), and the openings."""
    lo, hi = (wall[1], wall[3]) if axis == 0 else (wall[0], wall[2])
    n_doors = 2 if (hi - lo) * p.grid_m > 10.0 and rng.random() < 0.5 else 1
    spans: list[tuple[int, int]] = []
    free_lo = lo + margin
    for k in range(n_doors):
        width = u.draw(rng, *p.door_width_m)
        room_left = (hi - margin) - free_lo - width
        if room_left < 0:
            break
        # One door: anywhere; the first of two: in the first half of the wall.
        reach = room_left if k == n_doors - 1 else min(room_left, (hi - lo) // 2 - width)
        start = free_lo + int(rng.integers(0, max(0, reach) + 1))
        spans.append((start, start + width))
        free_lo = start + width + u.n(1.0)
    door_top = round(float(rng.uniform(*p.door_height_m)), 1)
    solids: list[_Solid] = []
    openings: list[Rect] = []

    def rect(a: int, b: int) -> Rect:
        return (wall[0], a, wall[2], b) if axis == 0 else (a, wall[1], b, wall[3])

    edge = lo
    for a, b in spans:
        if a > edge:
            solids.append(_Solid(rect(edge, a), 0.0, height_m))
        if height_m - door_top >= 0.1:
            solids.append(_Solid(rect(a, b), door_top, height_m))
        openings.append(rect(a, b))
        edge = b
    if hi > edge:
        solids.append(_Solid(rect(edge, hi), 0.0, height_m))
    return solids, openings


# --------------------------------------------------------------------------------------------
# Furniture
# --------------------------------------------------------------------------------------------


def _door_zones(room: Rect, doors: list[Rect], u: _Units) -> list[Rect]:
    """Keep-out rectangles in front of each doorway of ``room`` (inside it): the door's width
    plus ``door_margin_m`` either side, ``passage_m + 0.4 m`` deep."""
    depth = u.n(u.p.passage_m + 0.4)
    side = u.n(u.p.door_margin_m)
    zones = []
    for d in doors:
        if not _touches(d, room):
            continue
        if d[2] == room[0]:  # door on the west side
            zones.append((room[0], d[1] - side, room[0] + depth, d[3] + side))
        elif d[0] == room[2]:  # east
            zones.append((room[2] - depth, d[1] - side, room[2], d[3] + side))
        elif d[3] == room[1]:  # south
            zones.append((d[0] - side, room[1], d[2] + side, room[1] + depth))
        else:  # north
            zones.append((d[0] - side, room[3] - depth, d[2] + side, room[3]))
    return zones


def _wall_gap_ok(a0: int, a1: int, lo: int, hi: int, passage: int) -> bool:
    """An interval [a0, a1] inside [lo, hi] is flush with each end or ``passage`` from it."""
    return (a0 == lo or a0 - lo >= passage) and (a1 == hi or hi - a1 >= passage)


def _furnish(rng: np.random.Generator, room: Rect, doors: list[Rect], height_m: float,
             p: WorldGenParams, u: _Units) -> list[_Solid]:
    """Furniture, pillars and beams for one room (module docstring, step 3)."""
    x0, y0, x1, y1 = room
    w, h = x1 - x0, y1 - y0
    area = w * h * p.grid_m**2
    passage = u.n(p.passage_m)
    zones = _door_zones(room, doors, u)
    items: list[_Solid] = []

    def fits(r: Rect) -> bool:
        if not (x0 <= r[0] < r[2] <= x1 and y0 <= r[1] < r[3] <= y1):
            return False
        if not (_wall_gap_ok(r[0], r[2], x0, x1, passage)
                and _wall_gap_ok(r[1], r[3], y0, y1, passage)):
            return False
        if any(_overlap(r, z) for z in zones):
            return False
        grown = _grow(r, passage)
        return not any(_overlap(grown, it.rect) for it in items if it.z0_m < 1e-9)

    # A regular grid of pillars in a large room.
    if area > 60.0 and rng.random() < 0.6:
        spacing = u.draw(rng, 3.6, 6.0)
        size = u.draw(rng, 0.3, 0.6)
        off_x = passage + int(rng.integers(0, max(1, spacing // 2)))
        off_y = passage + int(rng.integers(0, max(1, spacing // 2)))
        for px in range(x0 + off_x, x1 - passage - size + 1, spacing):
            for py in range(y0 + off_y, y1 - passage - size + 1, spacing):
                r = (px, py, px + size, py + size)
                if fits(r):
                    items.append(_Solid(r, 0.0, height_m))

    n_items = int(rng.poisson(area * p.furniture_per_m2))
    kinds = ("desk", "crate", "counter", "cupboard", "pillar")
    weights = np.array([0.3, 0.15, 0.15, 0.2, 0.2])
    for _ in range(n_items):
        kind = kinds[int(rng.choice(len(kinds), p=weights))]
        for _try in range(25):
            candidate, z1 = _draw_item(rng, kind, room, height_m, u)
            if candidate is not None and fits(candidate):
                items.append(_Solid(candidate, 0.0, z1))
                break

    # Ceiling beams across the room, parallel to its shorter side.
    if height_m >= 2.8 and rng.random() < 0.35:
        depth_m = round(float(rng.uniform(0.2, min(0.5, height_m - 2.4))), 1)
        if depth_m >= 0.1:
            thick = u.draw(rng, 0.2, 0.4)
            across_x = w <= h  # the beam runs along x when the room is narrower in x
            span_lo, span_hi = (y0, y1) if across_x else (x0, x1)
            count = 1 + int(rng.integers(0, 2))
            placed: list[int] = []
            for _ in range(count):
                pos = int(rng.integers(span_lo + passage, max(span_lo + passage + 1,
                                                              span_hi - passage - thick + 1)))
                if pos + thick > span_hi - passage or any(abs(pos - q) < thick + passage
                                                          for q in placed):
                    continue
                placed.append(pos)
                r = (x0, pos, x1, pos + thick) if across_x else (pos, y0, pos + thick, y1)
                items.append(_Solid(r, round(height_m - depth_m, 6), height_m))
    return items


def _draw_item(rng: np.random.Generator, kind: str, room: Rect, height_m: float, u: _Units
               ) -> tuple[Rect | None, float]:
    """A candidate rectangle and top height [m] for one furniture item."""
    x0, y0, x1, y1 = room
    passage = u.n(u.p.passage_m)
    if kind == "pillar":
        s = u.draw(rng, 0.3, 0.6)
        return _free_rect(rng, room, s, s, passage), height_m
    if kind == "desk":
        a, b = u.draw(rng, 1.0, 2.4), u.draw(rng, 0.6, 1.2)
        top = round(float(rng.uniform(0.7, 0.9)), 1)
    elif kind == "crate":
        a = b = u.draw(rng, 0.6, 1.4)
        top = round(float(rng.uniform(0.5, 1.0)), 1)
    elif kind == "counter":
        a, b = u.draw(rng, 1.6, 4.0), u.draw(rng, 0.6, 0.8)
        top = 0.9
    else:  # cupboard, floor to ceiling, always against a wall
        a, b = u.draw(rng, 0.8, 2.4), u.draw(rng, 0.4, 0.8)
        top = height_m
    if rng.random() < 0.5:
        a, b = b, a
    against_wall = kind in ("cupboard", "counter") or rng.random() < 0.5
    if not against_wall:
        return _free_rect(rng, room, a, b, passage), top
    # Flush against one wall: the long side along it.
    side = int(rng.integers(4))
    along, depth = max(a, b), min(a, b)
    if side in (0, 1):  # west / east walls: along y
        if along > (y1 - y0) - passage:
            return None, top
        py = _along_wall(rng, y0, y1, along, passage)
        px = x0 if side == 0 else x1 - depth
        return (px, py, px + depth, py + along), top
    if along > (x1 - x0) - passage:
        return None, top
    px = _along_wall(rng, x0, x1, along, passage)
    py = y0 if side == 2 else y1 - depth
    return (px, py, px + along, py + depth), top


def _along_wall(rng: np.random.Generator, lo: int, hi: int, length: int, passage: int) -> int:
    """A start along a wall: in a corner, or at least ``passage`` from both corners."""
    r = rng.random()
    if r < 0.25:
        return lo
    if r < 0.5:
        return hi - length
    first, last = lo + passage, hi - passage - length
    if last < first:
        return lo
    return int(rng.integers(first, last + 1))


def _free_rect(rng: np.random.Generator, room: Rect, a: int, b: int, passage: int
               ) -> Rect | None:
    """A free-standing rectangle ``a`` x ``b`` at least ``passage`` from the room's walls."""
    x0, y0, x1, y1 = room
    if x1 - x0 < a + 2 * passage or y1 - y0 < b + 2 * passage:
        return None
    px = int(rng.integers(x0 + passage, x1 - passage - a + 1))
    py = int(rng.integers(y0 + passage, y1 - passage - b + 1))
    return (px, py, px + a, py + b)


# --------------------------------------------------------------------------------------------
# The world
# --------------------------------------------------------------------------------------------


def _build(name: str, layout: _Layout, furniture: list[list[_Solid]], start: tuple[float, ...],
           yaw_deg: float, u: _Units) -> World:
    boxes = []
    for solid in [*layout.walls, *(s for room in furniture for s in room)]:
        r = solid.rect
        boxes.append(Box((u.m(r[0]), u.m(r[1]), round(solid.z0_m, 6)),
                         (u.m(r[2]), u.m(r[3]), round(solid.z1_m, 6))))
    return World(name=name, bounds_min_m=(0.0, 0.0, 0.0),
                 bounds_max_m=(u.m(layout.nx), u.m(layout.ny), layout.height_m),
                 start_m=(start[0], start[1], start[2]), start_yaw_deg=yaw_deg,
                 boxes=tuple(boxes), source=f"<generated {name}>")


def _clearance(points: np.ndarray, extent_m: np.ndarray, lo: np.ndarray, hi: np.ndarray
               ) -> np.ndarray:
    """Distances (N,) [m] from points (N, 3) to the nearest solid: the faces of the bounds
    (0, 0, 0)..``extent_m`` and the boxes ``lo``..``hi`` (B, 3); as
    :meth:`sitl.world.World.obstacle_distance`."""
    dist = np.maximum(np.minimum(points, extent_m - points).min(axis=1), 0.0)
    for a, b in zip(lo, hi, strict=True):
        gap = np.maximum(np.maximum(a - points, points - b), 0.0)
        np.minimum(dist, np.sqrt(np.einsum("ij,ij->i", gap, gap)), out=dist)
    return dist


def _choose_start(rng: np.random.Generator, layout: _Layout, furniture: list[list[_Solid]],
                  u: _Units) -> tuple[float, float, float] | None:
    """A start at ``start_height_m`` with ``start_clearance_m`` to every solid, in a random
    room (the rooms tried in a random order), or None."""
    p = u.p
    solids = [*layout.walls, *(s for room in furniture for s in room)]
    lo = np.array([(u.m(s.rect[0]), u.m(s.rect[1]), s.z0_m) for s in solids]).reshape(-1, 3)
    hi = np.array([(u.m(s.rect[2]), u.m(s.rect[3]), s.z1_m) for s in solids]).reshape(-1, 3)
    extent = np.array([u.m(layout.nx), u.m(layout.ny), layout.height_m])
    for index in rng.permutation(len(layout.rooms)):
        x0, y0, x1, y1 = layout.rooms[int(index)]
        xs = (np.arange(x0, x1) + 0.5) * p.grid_m
        ys = (np.arange(y0, y1) + 0.5) * p.grid_m
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        pts = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, p.start_height_m)], axis=1)
        ok = np.flatnonzero(_clearance(pts, extent, lo, hi) >= p.start_clearance_m)
        if len(ok):
            pt = pts[ok[rng.integers(len(ok))]]
            return (round(float(pt[0]), 6), round(float(pt[1]), 6), round(float(pt[2]), 6))
    return None


def reachable_fraction(world: World, voxel_size_m: float = 0.2) -> float:
    """The fraction of the free ground-truth voxels at ``voxel_size_m`` [m] that are
    6-connected to the start's voxel (1.0: nothing is walled off)."""
    grid = world.grid(voxel_size_m)
    occ = world.occupied(grid)
    free_obs, _ = world.observable(grid, occ)
    return int(np.count_nonzero(free_obs)) / max(1, int(np.count_nonzero(~occ)))


def _unreachable_rooms(world: World, layout: _Layout, u: _Units) -> list[int]:
    """Indices of the rooms holding free voxels not connected to the start."""
    grid = world.grid(u.p.grid_m)
    occ = world.occupied(grid)
    free_obs, _ = world.observable(grid, occ)
    lost = np.argwhere(~occ & ~free_obs)
    if not len(lost):
        return []
    centres = grid.center_of(lost)
    out = []
    for i, (x0, y0, x1, y1) in enumerate(layout.rooms):
        inside = ((centres[:, 0] > u.m(x0)) & (centres[:, 0] < u.m(x1))
                  & (centres[:, 1] > u.m(y0)) & (centres[:, 1] < u.m(y1)))
        if np.any(inside):
            out.append(i)
    return out or list(range(len(layout.rooms)))


def generate_world(seed: int, *, size: str = "any", params: WorldGenParams | None = None,
                   name: str | None = None) -> World:
    """A random indoor world drawn from ``seed`` (module docstring); same arguments, same world.

    ``seed``: an integer >= 0. ``size``: a key of :data:`SIZES` (``small`` 8-12 x 6-9 m,
    ``medium`` 12-20 x 8-14 m, ``large`` 20-30 x 14-20 m, ``any`` 8-30 x 6-20 m), ignored if
    ``params`` is given. ``name``: the world's name (default ``gen-SIZE-SEED``). The world's
    bounds run from (0, 0, 0) to its extent, ENU [m]. Raises ``ValueError`` for a bad seed or
    size, ``RuntimeError`` if no valid world was found within ``max_attempts`` layouts (which
    the construction rules out; it would be a bug).
    """
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    if params is None:
        if size not in SIZES:
            raise ValueError(f"size must be one of {', '.join(SIZES)}, got {size!r}")
        params = SIZES[size]
    p = params
    u = _Units(p)
    name = name or f"gen-{size if params is SIZES.get(size) else 'custom'}-{seed}"
    rng = np.random.default_rng(int(seed))
    for layout_try in range(p.max_attempts):
        layout = _layout(rng, p)
        furniture = [_furnish(rng, r, layout.doors, layout.height_m, p, u) for r in layout.rooms]
        for furnish_try in range(p.max_attempts + 1):
            start = _choose_start(rng, layout, furniture, u)
            if start is None:
                # Empty the most crowded room and look again.
                busiest = max(range(len(furniture)), key=lambda i: len(furniture[i]))
                furniture[busiest] = []
                continue
            yaw = float(rng.integers(-179, 181))
            world = _build(name, layout, furniture, start, yaw, u)
            fraction = reachable_fraction(world, p.grid_m)
            if fraction >= p.min_reachable_fraction:
                return world
            rooms = _unreachable_rooms(world, layout, u)
            log.debug("seed %d: layout %d furnishing %d reaches %.4f of the free voxels; "
                      "refurnishing rooms %s", seed, layout_try, furnish_try, fraction, rooms)
            last = furnish_try >= p.max_attempts - 1
            for i in rooms:
                furniture[i] = [] if last else _furnish(rng, layout.rooms[i], layout.doors,
                                                        layout.height_m, p, u)
        log.debug("seed %d: layout %d rejected", seed, layout_try)
    raise RuntimeError(f"worldgen: no valid world for seed {seed} within {p.max_attempts} "
                       f"layouts")


# --------------------------------------------------------------------------------------------
# Writing worlds
# --------------------------------------------------------------------------------------------


def _toml_float(value: float) -> str:
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"cannot write the non-finite number {v!r} to a world file")
    return repr(v)


def _toml_vec(values: Sequence[float]) -> str:
    return "[" + ", ".join(_toml_float(v) for v in values) + "]"


def to_toml(world: World, *, comment: str | None = None) -> str:
    """The world as a world file (DESIGN.md, "World files"): ``load_world`` of the text gives
    back an equal world (floats are written exactly). ``comment``: lines put first as TOML
    comments (e.g. how the world was generated)."""
    lines: list[str] = []
    if comment:
        lines.extend(f"# {line}".rstrip() for line in comment.splitlines())
    lines += [
        f"name = {json.dumps(world.name)}",
        f"bounds_min = {_toml_vec(world.bounds_min_m)}",
        f"bounds_max = {_toml_vec(world.bounds_max_m)}",
        f"start = {_toml_vec(world.start_m)}",
        f"start_yaw_deg = {_toml_float(world.start_yaw_deg)}",
    ]
    for box in world.boxes:
        lines += ["", "[[boxes]]", f"min = {_toml_vec(box.min_m)}", f"max = {_toml_vec(box.max_m)}"]
    return "\n".join(lines) + "\n"


def save_world(world: World, path: str | Path, *, comment: str | None = None) -> Path:
    """Write :func:`to_toml` of ``world`` to ``path`` (parents created); returns the path."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(to_toml(world, comment=comment))
    return out


def generated_comment(seed: int, size: str) -> str:
    """The header :func:`main` and the soak write above a generated world."""
    return (f"Generated by sitl.worldgen: generate_world({seed}, size={size!r}).\n"
            f"Replay: tacflight sim --world THIS_FILE")


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m sitl.worldgen SEED [--size S] [-o FILE]``: write a generated world."""
    parser = argparse.ArgumentParser(prog="python -m sitl.worldgen",
                                     description="Write a seeded random indoor world file.")
    parser.add_argument("seed", type=int, help="the seed (an integer >= 0)")
    parser.add_argument("--size", default="any", choices=sorted(SIZES),
                        help="size class (default any)")
    parser.add_argument("-o", "--output", metavar="FILE",
                        help="write here (default: standard output)")
    args = parser.parse_args(argv)
    try:
        world = generate_world(args.seed, size=args.size)
    except ValueError as exc:
        parser.error(str(exc))
    comment = generated_comment(args.seed, args.size)
    if args.output:
        save_world(world, args.output, comment=comment)
    else:
        sys.stdout.write(to_toml(world, comment=comment))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
