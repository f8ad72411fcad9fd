"""``tacflight ground``: a ground-station view of the vehicles' zenoh telemetry.

The view-model, :class:`GroundView`, takes samples (``on_sample(key, payload)``) and
liveliness changes and keeps one :class:`VehicleView` per vehicle id: the latest state, phase,
coverage, goal, path, trajectory and health, the trail flown so far, and the voxel map
accumulated from the ``map`` updates (:class:`MapAccumulator`). It does no I/O, so it is
tested without a network; :func:`render_text` and :func:`format_line` turn it into text,
:func:`write_snapshot` into a PNG (matplotlib, the ``plot`` extra), and :func:`write_map_bt`
a vehicle's map into an OctoMap tree for ``octovis``.

The command (:func:`register`, :func:`run_ground`) opens a zenoh session
(:mod:`tacflight.service.zenoh_io`) to the given endpoints, subscribes to every telemetry topic
of one vehicle or of all (``tacflight/*/<topic>``: several vehicles on one network each appear
under their own id), and redraws the view about twice a second (ANSI redraw on a terminal, one
line per vehicle update otherwise). It can send a mission command (``--command``); the vehicle
obeys it only if the session authenticated as one of its ``zenoh.command_users``.

Text output goes to stdout (it is the tool's output); diagnostics go to the log.
"""

from __future__ import annotations

import argparse
import contextlib
import getpass
import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from tacflight.mapping.octomap_bt import encode_bt
from tacflight.mapping.voxel_map import FREE, OCCUPIED, UNEXPLORED
from tacflight.service.checkpoint import write_atomic
from tacflight.service.zenoh_io import (
    ALIVE_TOPIC,
    COMMANDS,
    DEFAULT_LISTEN,
    TELEMETRY_TOPICS,
    MapUpdateMessage,
    ZenohParams,
    decode_map_update,
    decode_telemetry,
    open_session,
    send_command,
    split_vehicle_key,
    vehicle_key,
)

log = logging.getLogger(__name__)

MAX_GROUND_MAP_VOXELS = 2**27
"""Largest map grid the ground station accumulates [voxels] (one byte each)."""

STALE_AFTER_S = 3.0
"""A vehicle with no sample for this long [s] is shown as stale."""

_RESET_SEQUENCE_GAP = 2**31
"""A map sequence this far behind the last one is taken as a restarted publisher."""


# ------------------------------------------------------------------------------------------
# The view-model
# ------------------------------------------------------------------------------------------


@dataclass
class MapAccumulator:
    """A vehicle's voxel map rebuilt from its map updates.

    ``shape`` (nx, ny, nz), ``origin_m`` (3,) ENU [m], ``voxel_size_m`` [m]: the grid.
    ``state``: (nx*ny*nz,) uint8 flat C-order voxel states (0 unexplored, 1 free, 2 occupied).
    ``updates``: updates applied; ``keyframes`` among them; ``gaps``: updates missed (from the
    sequence numbers); ``last_sequence``.
    """

    shape: tuple[int, int, int]
    origin_m: tuple[float, float, float]
    voxel_size_m: float
    state: np.ndarray
    updates: int = 0
    keyframes: int = 0
    gaps: int = 0
    last_sequence: int | None = None

    @staticmethod
    def for_update(msg: MapUpdateMessage) -> MapAccumulator:
        """An empty (all unexplored) map of the update's grid."""
        if msg.n_voxels > MAX_GROUND_MAP_VOXELS:
            raise ValueError(f"map grid of {msg.n_voxels} voxels is larger than the ground "
                             f"station keeps ({MAX_GROUND_MAP_VOXELS})")
        return MapAccumulator(shape=msg.shape, origin_m=msg.origin_m,
                              voxel_size_m=msg.voxel_size_m,
                              state=np.zeros(msg.n_voxels, dtype=np.uint8))

    def same_grid(self, msg: MapUpdateMessage) -> bool:
        """Whether ``msg`` describes this grid."""
        return (tuple(msg.shape) == tuple(self.shape) and msg.voxel_size_m == self.voxel_size_m
                and tuple(msg.origin_m) == tuple(self.origin_m))

    def apply(self, msg: MapUpdateMessage) -> None:
        """Apply an update of the same grid (a keyframe replaces the whole map)."""
        if msg.keyframe:
            self.state[:] = UNEXPLORED
            self.keyframes += 1
        if self.last_sequence is not None:
            gap = (msg.sequence - self.last_sequence - 1) % 2**32
            if gap < _RESET_SEQUENCE_GAP:
                self.gaps += gap
        self.last_sequence = msg.sequence
        self.state[msg.indices] = msg.states
        self.updates += 1

    @property
    def grid_state(self) -> np.ndarray:
        """The states as a (nx, ny, nz) view."""
        return self.state.reshape(self.shape)

    def counts(self) -> dict[str, int]:
        """Numbers of explored and occupied voxels."""
        return {"explored": int(np.count_nonzero(self.state)),
                "occupied": int(np.count_nonzero(self.state == OCCUPIED))}


def floor_projection(state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project a (nx, ny, nz) voxel-state grid onto the floor: ``(explored, occupied)``, two
    (nx, ny) boolean grids.

    A column is explored if any of its voxels is; occupied if it has an occupied voxel in a
    layer that is not a floor or ceiling. A floor/ceiling layer is one where more than half of
    the explored voxels are occupied (the floor seen from above, the ceiling from below):
    without this rule every explored column would show as an obstacle. If every layer is
    such a layer, all of them count.
    """
    s = np.asarray(state)
    explored = s != UNEXPLORED
    occupied = s == OCCUPIED
    explored_per_layer = explored.sum(axis=(0, 1))
    occupied_per_layer = occupied.sum(axis=(0, 1))
    slab = occupied_per_layer * 2 > np.maximum(explored_per_layer, 1)
    keep = ~slab if np.any(~slab & (explored_per_layer > 0)) else np.ones_like(slab)
    return explored.any(axis=2), occupied[:, :, keep].any(axis=2)


@dataclass
class VehicleView:
    """What the ground station knows about one vehicle (the fields of the latest sample of each
    topic, as :func:`tacflight.service.zenoh_io.decode_telemetry` returns them).

    ``alive``: from the liveliness token (``None`` unknown). ``last_seen_s``: ground clock
    [s] of the last sample. ``time_s``: the vehicle-clock time of the last state [s].
    ``position_enu_m``, ``vel_enu_m_s`` (3,) and ``yaw_rad`` of the last state; ``trail``:
    positions flown so far ((N, 3) ENU [m], decimated). ``phase``, ``phase_detail``;
    ``coverage``, ``health`` (dicts); ``goal_enu_m``; ``path`` (waypoints) and
    ``trajectory`` (MPC positions) as lists of [x, y, z]; ``map``. ``samples`` accepted,
    ``bad`` rejected; ``version`` counts changes (for redraws).
    """

    vehicle_id: str
    alive: bool | None = None
    last_seen_s: float | None = None
    time_s: float | None = None
    position_enu_m: list[float] | None = None
    vel_enu_m_s: list[float] | None = None
    yaw_rad: float | None = None
    trail: list[tuple[float, float, float]] = field(default_factory=list)
    phase: str | None = None
    phase_detail: str | None = None
    coverage: dict[str, Any] | None = None
    goal_enu_m: list[float] | None = None
    path: list[list[float]] | None = None
    trajectory: list[list[float]] = field(default_factory=list)
    health: dict[str, Any] | None = None
    map: MapAccumulator | None = None
    samples: int = 0
    bad: int = 0
    version: int = 0

    @property
    def speed_m_s(self) -> float | None:
        """Horizontal-and-vertical speed [m/s] of the last state."""
        if self.vel_enu_m_s is None or any(v is None for v in self.vel_enu_m_s):
            return None
        return float(np.linalg.norm(np.asarray(self.vel_enu_m_s, dtype=float)))

    def trail_array(self) -> np.ndarray:
        """The trail as an (N, 3) array [m]."""
        return np.asarray(self.trail, dtype=float).reshape(-1, 3)


class GroundView:
    """Per-vehicle telemetry state, fed by :meth:`on_sample` and :meth:`on_liveliness` (from
    zenoh's callback threads: every method takes the lock; read a consistent state inside
    ``with view.lock:``).

    ``vehicle_filter``: accept only this vehicle id (``None``: every vehicle). ``clock``: the
    ground clock [s] (``time.monotonic``). ``trail_step_m``: a state is added to the trail
    when it is this far [m] from the last trail point. ``max_trail``: trail points kept (the
    trail is halved by decimation when full). Counters: ``samples``, ``bad``, ``ignored``
    (another vehicle, an unknown topic).
    """

    def __init__(self, vehicle_filter: str | None = None, *,
                 clock: Callable[[], float] = time.monotonic, trail_step_m: float = 0.05,
                 max_trail: int = 20000) -> None:
        self.vehicle_filter = vehicle_filter
        self.clock = clock
        self.trail_step_m = float(trail_step_m)
        self.max_trail = max(2, int(max_trail))
        self.vehicles: dict[str, VehicleView] = {}
        self.lock = threading.RLock()
        self.samples = 0
        self.bad = 0
        self.ignored = 0
        self.last_error: str | None = None

    def _vehicle(self, vehicle_id: str) -> VehicleView:
        view = self.vehicles.get(vehicle_id)
        if view is None:
            view = self.vehicles[vehicle_id] = VehicleView(vehicle_id)
        return view

    def vehicle_ids(self) -> list[str]:
        """The ids seen so far, sorted."""
        with self.lock:
            return sorted(self.vehicles)

    def get(self, vehicle_id: str) -> VehicleView | None:
        """The view of one vehicle (``None`` if never seen)."""
        with self.lock:
            return self.vehicles.get(vehicle_id)

    def on_liveliness(self, key: str, alive: bool) -> str | None:
        """A liveliness token ``tacflight/<id>/alive`` appeared (``alive``) or went away;
        returns the vehicle id, or ``None`` for a key it ignores."""
        parsed = split_vehicle_key(key)
        if parsed is None or parsed[1] != ALIVE_TOPIC or (
                self.vehicle_filter is not None and parsed[0] != self.vehicle_filter):
            with self.lock:
                self.ignored += 1
            return None
        with self.lock:
            v = self._vehicle(parsed[0])
            v.alive = bool(alive)
            v.version += 1
        return parsed[0]

    def on_sample(self, key: str, payload: bytes | bytearray | memoryview, *,
                  now_s: float | None = None) -> str | None:
        """Take one telemetry sample on ``key`` (``tacflight/<id>/<topic>``); returns the
        vehicle id it updated, or ``None`` if it was ignored (another vehicle, not a telemetry
        topic) or rejected as bad (counted, never raises). ``now_s``: ground time [s]
        (default ``clock()``)."""
        parsed = split_vehicle_key(key)
        if parsed is None or parsed[1] not in TELEMETRY_TOPICS or (
                self.vehicle_filter is not None and parsed[0] != self.vehicle_filter):
            with self.lock:
                self.ignored += 1
            return None
        vid, topic = parsed
        now = self.clock() if now_s is None else now_s
        try:
            if topic == "map":
                msg = decode_map_update(payload)
                obj: dict[str, Any] = {}
            else:
                obj = decode_telemetry(topic, payload)
                msg = None
        except ValueError as exc:
            self._reject(vid, topic, exc)
            return None
        with self.lock:
            v = self._vehicle(vid)
            try:
                if msg is not None:
                    self._apply_map(v, msg)
                else:
                    self._apply_json(v, topic, obj)
            except ValueError as exc:
                self._reject(vid, topic, exc)
                return None
            v.samples += 1
            v.version += 1
            v.last_seen_s = now
            self.samples += 1
        return vid

    def _reject(self, vid: str, topic: str, exc: Exception) -> None:
        with self.lock:
            self.bad += 1
            self._vehicle(vid).bad += 1
            self.last_error = f"{vid}/{topic}: {exc}"
            first = self.bad == 1
        (log.warning if first else log.debug)("bad %s sample from %s: %s", topic, vid, exc)

    def _apply_map(self, v: VehicleView, msg: MapUpdateMessage) -> None:
        if v.map is None or not v.map.same_grid(msg):
            v.map = MapAccumulator.for_update(msg)
        v.map.apply(msg)

    def _apply_json(self, v: VehicleView, topic: str, obj: dict[str, Any]) -> None:
        if topic == "state":
            v.time_s = obj.get("time_s")
            v.position_enu_m = obj["position_enu_m"]
            v.vel_enu_m_s = obj["vel_enu_m_s"]
            v.yaw_rad = obj["yaw_rad"]
            self._extend_trail(v, v.position_enu_m)
        elif topic == "phase":
            v.phase, v.phase_detail = obj["phase"], obj.get("detail")
        elif topic == "coverage":
            v.coverage = {k: obj[k] for k in obj if k not in ("v", "vehicle")}
        elif topic == "goal":
            v.goal_enu_m = obj["goal_enu_m"]
        elif topic == "path":
            v.path = obj["waypoints_enu_m"]
        elif topic == "trajectory":
            v.trajectory = obj["positions_enu_m"]
        elif topic == "health":
            v.health = obj["counters"]

    def _extend_trail(self, v: VehicleView, position: list[float] | None) -> None:
        if position is None or any(p is None for p in position):
            return
        p = (float(position[0]), float(position[1]), float(position[2]))
        if v.trail:
            last = v.trail[-1]
            if math.dist(p, last) < self.trail_step_m:
                return
        v.trail.append(p)
        if len(v.trail) > self.max_trail:
            v.trail = v.trail[::-2][::-1]  # every other point, the newest kept


# ------------------------------------------------------------------------------------------
# Text
# ------------------------------------------------------------------------------------------


def _fmt_vec(vec: list[float] | None, digits: int = 2) -> str:
    if vec is None:
        return "-"
    return "(" + ", ".join("?" if x is None else f"{x:.{digits}f}" for x in vec) + ")"


def _flatten(counters: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for key, value in counters.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.extend(_flatten(value, f"{name}."))
        else:
            out.append((name, value))
    return out


def _fmt_health(health: dict[str, Any] | None, limit: int = 12) -> str:
    if not health:
        return "-"
    items = [(k, v) for k, v in _flatten(health) if v not in (0, None, False, "")]
    text = " ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                    for k, v in items[:limit])
    if len(items) > limit:
        text += f" (+{len(items) - limit})"
    return text or "all zero"


def _fmt_coverage(c: dict[str, Any] | None) -> str:
    if not c:
        return "-"
    frac = c.get("fraction")
    pct = "?" if frac is None else f"{100.0 * frac:.1f} %"
    return f"{pct} ({c.get('explored_voxels')}/{c.get('map_voxels')} voxels)"


def _status(v: VehicleView, now_s: float) -> str:
    if v.alive is False:
        return "GONE"
    if v.last_seen_s is None:
        return "alive" if v.alive else "?"
    age = now_s - v.last_seen_s
    return f"stale {age:.0f}s" if age > STALE_AFTER_S else "live"


def format_line(v: VehicleView, now_s: float) -> str:
    """One line about a vehicle (the non-terminal output)."""
    yaw = "-" if v.yaw_rad is None else f"{math.degrees(v.yaw_rad):.0f}"
    return (f"{v.vehicle_id} [{_status(v, now_s)}] phase={v.phase or '-'}"
            f"{'(' + v.phase_detail + ')' if v.phase_detail else ''} t={_fmt_t(v.time_s)}"
            f" pos={_fmt_vec(v.position_enu_m)} yaw={yaw} coverage={_fmt_coverage(v.coverage)}"
            f" goal={_fmt_vec(v.goal_enu_m, 1)} health: {_fmt_health(v.health, 6)}")


def _fmt_t(t: float | None) -> str:
    return "-" if t is None else f"{t:.1f}s"


def render_text(view: GroundView, now_s: float | None = None, width: int = 100) -> str:
    """The terminal view of every vehicle (a block of lines each)."""
    now = view.clock() if now_s is None else now_s
    with view.lock:
        ids = sorted(view.vehicles)
        lines = [f"tacflight ground: {len(ids)} vehicle{'s' if len(ids) != 1 else ''}, "
                 f"{view.samples} samples, {view.bad} bad    {time.strftime('%H:%M:%S')}"]
        if not ids:
            lines.append("  (waiting for telemetry)")
        for vid in ids:
            v = view.vehicles[vid]
            yaw = "-" if v.yaw_rad is None else f"{math.degrees(v.yaw_rad):6.1f} deg"
            speed = v.speed_m_s
            lines.append("")
            lines.append(f"{vid:<12} [{_status(v, now)}]  phase {v.phase or '-'}"
                         f"{'  (' + v.phase_detail + ')' if v.phase_detail else ''}"
                         f"  vehicle time {_fmt_t(v.time_s)}")
            lines.append(f"  position {_fmt_vec(v.position_enu_m)} m   yaw {yaw}   speed "
                         f"{'-' if speed is None else f'{speed:.2f} m/s'}")
            n_wp = 0 if v.path is None else len(v.path)
            lines.append(f"  coverage {_fmt_coverage(v.coverage)}   goal "
                         f"{_fmt_vec(v.goal_enu_m, 1)}   path {n_wp} waypoints")
            if v.map is not None:
                c = v.map.counts()
                lines.append(f"  map {c['explored']} explored, {c['occupied']} occupied voxels "
                             f"({v.map.updates} updates, {v.map.gaps} missed)")
            lines.append(f"  health {_fmt_health(v.health)}")
    return "\n".join(line[:width] if len(line) > width else line for line in lines)


# ------------------------------------------------------------------------------------------
# Snapshot (matplotlib)
# ------------------------------------------------------------------------------------------


def _matplotlib() -> Any:
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise RuntimeError("writing a snapshot needs matplotlib: pip install "
                           "'tacflight[plot]'") from None
    return Figure, FigureCanvasAgg


_COLOURS = {UNEXPLORED: (0.82, 0.82, 0.82), FREE: (1.0, 1.0, 1.0), OCCUPIED: (0.12, 0.12, 0.12)}


def write_snapshot(view: GroundView, path: str | Path, *, vehicle_id: str | None = None,
                   dpi: int = 100) -> Path:
    """Write a PNG of the map (floor projection, :func:`floor_projection`: grey unexplored,
    white free, black obstacles) and of the trail flown, planned path, MPC trajectory, goal
    and position of every vehicle (or of ``vehicle_id``), one panel each, to ``path``.
    Returns the path. ``RuntimeError`` without matplotlib; ``ValueError`` for an unknown
    ``vehicle_id``."""
    figure_cls, canvas_cls = _matplotlib()
    with view.lock:
        ids = [vehicle_id] if vehicle_id is not None else sorted(view.vehicles)
        if vehicle_id is not None and vehicle_id not in view.vehicles:
            raise ValueError(f"no telemetry from vehicle {vehicle_id!r}")
        panels = []
        for vid in ids:
            v = view.vehicles[vid]
            m = v.map
            panels.append({
                "vid": vid, "phase": v.phase, "coverage": v.coverage,
                "trail": v.trail_array(), "position": v.position_enu_m, "yaw": v.yaw_rad,
                "goal": v.goal_enu_m, "path": None if v.path is None else list(v.path),
                "trajectory": list(v.trajectory),
                "map": None if m is None else (m.grid_state.copy(), m.origin_m, m.voxel_size_m)})
    n = max(1, len(panels))
    cols = min(n, 3)
    rows = (n + cols - 1) // cols
    fig = figure_cls(figsize=(6.0 * cols, 5.0 * rows), dpi=dpi)
    canvas_cls(fig)
    if not panels:
        ax = fig.add_subplot(1, 1, 1)
        ax.text(0.5, 0.5, "no telemetry received", ha="center", va="center")
        ax.set_axis_off()
    for i, p in enumerate(panels):
        ax = fig.add_subplot(rows, cols, i + 1)
        _draw_panel(ax, p)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, format="png")
    return out


def write_map_bt(view: GroundView, path: str | Path, *, vehicle_id: str | None = None) -> Path:
    """Write the map received from ``vehicle_id`` (None: from the only vehicle that sent one)
    as an OctoMap ``.bt`` tree (:mod:`tacflight.mapping.octomap_bt`; the suffix is made
    ``.bt``), atomically. Returns the path. ``ValueError`` naming what is missing: no
    telemetry or no map from that vehicle, or maps from several vehicles and none chosen."""
    with view.lock:
        if vehicle_id is not None:
            v = view.vehicles.get(vehicle_id)
            if v is None:
                raise ValueError(f"no telemetry from vehicle {vehicle_id!r}")
            m = v.map
            if m is None:
                raise ValueError(f"no map from vehicle {vehicle_id!r} yet")
        else:
            maps = {vid: v.map for vid, v in view.vehicles.items() if v.map is not None}
            if len(maps) != 1:
                raise ValueError("no map received yet" if not maps else
                                 f"maps from {len(maps)} vehicles ({', '.join(sorted(maps))}): "
                                 f"choose one with --vehicle")
            (m,) = maps.values()
        state, origin, voxel = m.grid_state.copy(), m.origin_m, m.voxel_size_m
    out = Path(path)
    return write_atomic(out if out.suffix == ".bt" else out.with_suffix(".bt"),
                        encode_bt(state, origin, voxel))


def _points_xy(points: Any) -> np.ndarray:
    arr = np.asarray([[np.nan if c is None else c for c in p] for p in points], dtype=float)
    return arr.reshape(-1, 3)


def _draw_panel(ax: Any, p: dict[str, Any]) -> None:
    if p["map"] is not None:
        state, origin, size = p["map"]
        explored, occupied = floor_projection(state)
        img = np.empty((*explored.shape, 3))
        img[:] = _COLOURS[UNEXPLORED]
        img[explored] = _COLOURS[FREE]
        img[occupied] = _COLOURS[OCCUPIED]
        nx, ny = explored.shape
        extent = (origin[0], origin[0] + nx * size, origin[1], origin[1] + ny * size)
        ax.imshow(np.transpose(img, (1, 0, 2)), origin="lower", extent=extent,
                  interpolation="nearest")
    trail = p["trail"]
    if len(trail):
        ax.plot(trail[:, 0], trail[:, 1], "-", color="tab:blue", lw=1.5, label="flown")
    if p["path"]:
        pts = _points_xy(p["path"])
        ax.plot(pts[:, 0], pts[:, 1], "--", color="tab:orange", lw=1.2, label="path")
    if p["trajectory"]:
        pts = _points_xy(p["trajectory"])
        ax.plot(pts[:, 0], pts[:, 1], "-", color="tab:green", lw=1.0, label="MPC")
    if p["goal"] is not None and None not in p["goal"]:
        ax.plot(p["goal"][0], p["goal"][1], "*", color="tab:red", ms=14, label="goal")
    pos = p["position"]
    if pos is not None and None not in pos:
        ax.plot(pos[0], pos[1], "o", color="tab:blue", ms=7)
        if p["yaw"] is not None:
            ax.annotate("", xy=(pos[0] + 0.6 * math.cos(p["yaw"]),
                                pos[1] + 0.6 * math.sin(p["yaw"])),
                        xytext=(pos[0], pos[1]),
                        arrowprops={"arrowstyle": "->", "color": "tab:blue"})
    cov = p["coverage"]
    frac = None if not cov else cov.get("fraction")
    ax.set_title(f"{p['vid']}: {p['phase'] or '-'}"
                 + ("" if frac is None else f", coverage {100 * frac:.1f} %"))
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_aspect("equal", adjustable="datalim")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize="small")


# ------------------------------------------------------------------------------------------
# Wiring to zenoh
# ------------------------------------------------------------------------------------------


def subscribe_view(session: Any, view: GroundView, vehicle_id: str | None = None) -> list[Any]:
    """Subscribe ``view`` to every telemetry topic of ``vehicle_id`` (``None``: of every
    vehicle) and to their liveliness tokens; returns the subscribers (undeclare them, or close
    the session, to stop). One subscriber per topic (``tacflight/*/<topic>``), which the
    vehicles' access control admits."""
    vid = "*" if vehicle_id is None else vehicle_id

    def on_sample(sample: Any) -> None:
        try:
            view.on_sample(str(sample.key_expr), sample.payload.to_bytes())
        except Exception:  # never into zenoh's thread
            log.exception("ground view failed on a sample")

    def on_alive(sample: Any) -> None:
        import zenoh

        view.on_liveliness(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    subs = [session.declare_subscriber(vehicle_key(vid, topic), on_sample)
            for topic in TELEMETRY_TOPICS]
    subs.append(session.liveliness().declare_subscriber(vehicle_key(vid, ALIVE_TOPIC),
                                                        on_alive, history=True))
    return subs


def ground_params(args: argparse.Namespace) -> ZenohParams:
    """The ground station's zenoh parameters from its command line (``ValueError`` for a bad
    flag): peer mode, the given endpoints, open must reach every ``--connect`` endpoint."""
    if args.password_file is not None and args.user is None:
        raise ValueError("--password-file needs --user")
    password = None
    if args.user is not None and args.password_file is None:
        if not sys.stdin.isatty():
            raise ValueError("--user needs --password-file (no terminal to ask for it)")
        password = getpass.getpass(f"zenoh password for {args.user}: ")
    mtls = args.tls_cert is not None
    return ZenohParams(
        mode="peer", listen=tuple(args.listen), connect=tuple(args.connect or [DEFAULT_LISTEN]),
        connect_required=True, connect_timeout_s=args.connect_timeout,
        username=args.user, password=password, password_file=args.password_file,
        tls_root_ca=args.tls_root_ca, tls_certificate=args.tls_cert,
        tls_private_key=args.tls_key, tls_enable_mtls=mtls, access_control=False)


def _wanted_ready(view: GroundView, vehicle_id: str | None, need_map: bool) -> bool:
    with view.lock:
        ids = [vehicle_id] if vehicle_id is not None else list(view.vehicles)
        vs = [view.vehicles.get(i) for i in ids]
        return bool(vs) and all(v is not None and v.position_enu_m is not None
                                and (not need_map or v.map is not None) for v in vs)


def run_ground(args: argparse.Namespace, *, out: TextIO | None = None,
               stop: threading.Event | None = None) -> int:
    """Run the ground station as ``args`` say (:func:`register` lists the flags); returns the
    exit status: 0, or 1 when the session cannot be opened, ``--once`` received nothing,
    ``--command`` found no vehicle listening or ``--save-map`` had no map to save. ``out``:
    where the view goes (stdout); ``stop``: set it to end the run (SIGINT and SIGTERM set it
    too)."""
    out = sys.stdout if out is None else out
    stop = threading.Event() if stop is None else stop
    if args.command is not None and args.vehicle is None:
        raise ValueError("--command needs --vehicle")
    if args.refresh_hz <= 0 or not math.isfinite(args.refresh_hz):
        raise ValueError(f"--refresh-hz must be > 0, got {args.refresh_hz}")
    if args.duration is not None and not (args.duration > 0):
        raise ValueError(f"--duration must be > 0, got {args.duration}")
    if args.snapshot is not None:
        _matplotlib()  # fail now, not after the run
    params = ground_params(args)
    try:
        session = open_session(params)
    except ConnectionError as exc:
        log.error("%s (wrong endpoint, vehicle not up, or credentials refused)", exc)
        return 1
    view = GroundView(args.vehicle)
    subs: list[Any] = []
    status = 0
    restore = _install_signal_handlers(stop)
    try:
        subs = subscribe_view(session, view, args.vehicle)
        if args.command is not None:
            matched = send_command(session, args.vehicle, args.command)
            out.write(f"command {args.command} {'sent to' if matched else 'NOT delivered to'} "
                      f"{args.vehicle}" + ("" if matched else " (no such vehicle, or this user "
                                           "may not command it)") + "\n")
            out.flush()
            status = 0 if matched else 1
            if not args.once and args.duration is None:
                return status
        status = max(status, _view_loop(view, args, out, stop))
        if args.snapshot is not None:
            written = write_snapshot(view, args.snapshot, vehicle_id=args.vehicle
                                     if args.vehicle in view.vehicles else None)
            log.info("snapshot written to %s", written)
        if args.save_map is not None:
            try:
                written = write_map_bt(view, args.save_map, vehicle_id=args.vehicle)
            except ValueError as exc:
                log.error("map not saved: %s", exc)
                status = 1
            else:
                log.info("map written to %s", written)
    finally:
        restore()
        for sub in subs:
            with contextlib.suppress(Exception):
                sub.undeclare()
        with contextlib.suppress(Exception):
            session.close()
    return status


def _view_loop(view: GroundView, args: argparse.Namespace, out: TextIO,
               stop: threading.Event) -> int:
    tty = bool(getattr(out, "isatty", lambda: False)())
    period = 1.0 / args.refresh_hz
    duration = args.duration if args.duration is not None else (10.0 if args.once else None)
    end = None if duration is None else time.monotonic() + duration
    printed: dict[str, int] = {}
    while not stop.is_set():
        remaining = None if end is None else end - time.monotonic()
        if remaining is not None and remaining <= 0:
            break
        stop.wait(period if remaining is None else min(period, remaining))
        if args.once:
            need_map = args.snapshot is not None or args.save_map is not None
            if _wanted_ready(view, args.vehicle, need_map):
                out.write(render_text(view) + "\n")
                out.flush()
                return 0
            continue
        if tty:
            out.write("\x1b[H\x1b[2J" + render_text(view) + "\n")
        else:
            now = view.clock()
            with view.lock:
                for vid, v in sorted(view.vehicles.items()):
                    if printed.get(vid) != v.version:
                        printed[vid] = v.version
                        out.write(format_line(v, now) + "\n")
        out.flush()
    if args.once:
        out.write(render_text(view) + "\n")
        out.flush()
        return 0 if _wanted_ready(view, args.vehicle, False) else 1
    return 0


def _install_signal_handlers(stop: threading.Event) -> Callable[[], None]:
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, lambda *_: stop.set())

    def restore() -> None:
        for sig, handler in previous.items():
            signal.signal(sig, handler)

    return restore


def _main(args: argparse.Namespace) -> int:
    try:
        return run_ground(args)
    except RuntimeError as exc:  # matplotlib missing
        log.error("%s", exc)
        return 1


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``ground`` to the ``tacflight`` command line."""
    p = subparsers.add_parser(
        "ground", help="ground-station view of the vehicles' zenoh telemetry; sends mission "
                       "commands",
        description="Subscribe to the telemetry of one vehicle or of every vehicle on the "
                    "zenoh network and show it live (phase, position, coverage, goal, "
                    "health); optionally send a mission command or write a PNG snapshot of "
                    "the map and trajectory.")
    p.add_argument("--vehicle", metavar="ID", default=None,
                   help="show only this vehicle (default: every vehicle)")
    p.add_argument("--connect", metavar="ENDPOINT", action="append", default=None,
                   help=f"zenoh endpoint of a vehicle, repeatable (default {DEFAULT_LISTEN}, "
                        f"the daemon's)")
    p.add_argument("--listen", metavar="ENDPOINT", action="append", default=[],
                   help="zenoh endpoint to listen on, repeatable (default: none)")
    p.add_argument("--connect-timeout", metavar="S", type=float, default=5.0,
                   help="give up connecting after S seconds (default 5)")
    p.add_argument("--user", metavar="U", default=None,
                   help="zenoh user name (user/password authentication)")
    p.add_argument("--password-file", metavar="F", default=None,
                   help="file holding the zenoh password for --user")
    p.add_argument("--tls-root-ca", metavar="PEM", default=None,
                   help="CA certificate for tls/ endpoints")
    p.add_argument("--tls-cert", metavar="PEM", default=None,
                   help="client certificate for mutual TLS (with --tls-key)")
    p.add_argument("--tls-key", metavar="PEM", default=None,
                   help="private key of --tls-cert")
    p.add_argument("--snapshot", metavar="PATH", default=None,
                   help="at the end, write a PNG of the map and trajectory so far")
    p.add_argument("--save-map", metavar="PATH", default=None,
                   help="at the end, write the map received so far as an OctoMap tree "
                        "(PATH.bt, for octovis; --vehicle when several vehicles report)")
    p.add_argument("--once", action="store_true",
                   help="print the view once telemetry (and, with --snapshot or --save-map, "
                        "a map) has arrived, then exit (waits at most --duration, default "
                        "10 s)")
    p.add_argument("--duration", metavar="S", type=float, default=None,
                   help="run for S seconds (default: until Ctrl-C)")
    p.add_argument("--refresh-hz", metavar="HZ", type=float, default=2.0,
                   help="redraw rate (default 2)")
    p.add_argument("--command", choices=COMMANDS, default=None,
                   help="send this mission command to --vehicle (then exit, unless --once "
                        "or --duration)")
    p.set_defaults(func=_main)


__all__ = ["MAX_GROUND_MAP_VOXELS", "GroundView", "MapAccumulator",
           "VehicleView", "floor_projection", "format_line", "ground_params", "register",
           "render_text", "run_ground", "subscribe_view", "write_map_bt", "write_snapshot"]
