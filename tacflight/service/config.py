"""The daemon's configuration file: the guidance presets plus ``[service]``, ``[mavlink]`` and
``[zenoh]`` tables, loaded and validated at start-up.

A daemon config is a tacflight config (``extends`` a preset such as ``tactical-greedy``; its
``[map]``, ``[planning]``, ... tables as in :mod:`tacflight.params`) with three more tables::

    extends = "tactical-greedy"

    [service]
    vehicle_id = "uav1"
    map_min_m = [-2.0, -2.0, -0.4]      # the volume to explore, local ENU from the take-off spot
    map_max_m = [20.0, 12.0, 3.0]
    checkpoint_dir = "/var/lib/tacflight"

    [mavlink]
    url = "udpin://127.0.0.1:14540"

    [zenoh]
    connect = ["tcp/127.0.0.1:7447"]

Every field has a default except where the vehicle's space must be said (the map volume has
a default, 20 m x 20 m x 3.4 m around the take-off spot, so that the SITL flies without a file).
A bad field fails at start-up with its dotted name (``service.setpoint_rate_hz must be >= 20,
got 5``). Key material (the MAVLink signing key, zenoh passwords) is never part of a repr or a
log line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tacflight.params import (
    Config,
    _check_int,
    check_nonnegative,
    check_positive,
    check_vector,
    from_table,
    read_table,
    resolve_config_path,
)
from tacflight.service.zenoh_io import ZenohParams

DEFAULT_CONFIG_PATH = Path("/etc/tacflight/tacflight.toml")
"""Where ``tacflight run`` looks for its config when given none (falls back to the defaults
if the file does not exist)."""


MAX_PLANNER_FAILURES = 1000
"""Upper bound of ``service.planner_failures_to_hold`` (50 s of failures in a row at the
default 20 Hz guidance rate)."""


def _check_key_segment(name: str, value: str) -> None:
    if not value or any(c in value for c in "/*$?# "):
        raise ValueError(f"{name} must be a non-empty key segment without / * $ ? # or "
                         f"spaces, got {value!r}")


@dataclass(frozen=True)
class ServiceParams:
    """The daemon: mission, rates, failsafes and persistence. Times are on the vehicle's
    clock [s] (the same as wall seconds unless ``time_scale`` says the vehicle is a sped-up
    simulator)."""

    vehicle_id: str = "uav1"
    """This vehicle's id: the ``<vehicle-id>`` of the zenoh keys and the checkpoint's name.
    A key segment (no ``/ * $ ? #`` or spaces). Default "uav1"."""
    map_min_m: tuple[float, float, float] = (-10.0, -10.0, -0.4)
    """Minimum corner (3,) of the volume to map, local ENU [m] from the take-off spot (the
    EKF origin). Default (-10, -10, -0.4)."""
    map_max_m: tuple[float, float, float] = (10.0, 10.0, 3.0)
    """Maximum corner (3,) [m]; each coordinate > the minimum's. Default (10, 10, 3)."""
    takeoff_altitude_m: float = 1.2
    """Height of the home point above the take-off spot [m]: take-off climbs to it, the
    mission returns to it and lands below it. > 0. Default 1.2."""
    auto_start: bool = True
    """Start the first mission as soon as the vehicle is healthy (true), or wait for a
    ``start`` command from the ground station (false); either way a failed arming is tried
    again until the mission flies (or a ``pause`` or ``land`` command withdraws the start),
    and the missions after it wait for ``start``. Default true."""
    exit_when_done: bool = False
    """Exit (status 0) once the mission has landed, instead of waiting for the next
    ``start``. Default false."""
    setpoint_rate_hz: float = 20.0
    """Rate [Hz] of SET_POSITION_TARGET_LOCAL_NED to the flight controller. >= 20 (PX4
    needs > 2). Default 20."""
    guidance_rate_hz: float = 20.0
    """Rate [Hz] at which the guidance loop is stepped (off the event loop). > 0. Default 20."""
    telemetry_rate_hz: float = 5.0
    """Rate [Hz] of the zenoh telemetry (state goes at twice this). > 0. Default 5."""
    state_timeout_s: float = 0.5
    """A vehicle state older than this [s] is stale: failsafe. > 0. Default 0.5."""
    depth_timeout_s: float = 1.5
    """No depth frame for this long [s]: failsafe (hold). > 0. Default 1.5."""
    planner_timeout_s: float = 2.0
    """No fresh guidance output for this long [s] (a planner stuck or failing): failsafe.
    > 0. Default 2."""
    slow_tick_s: float = 0.5
    """A guidance tick (a frame's integration and a step, on the worker thread) that takes
    longer than this [s] is logged as a WARNING naming the stages it spent its time in and the
    guidance counters it moved (``mpc_recovery_solves +1``...), at most one such line a second
    (the others are counted in the next, and every one in the ``slow_ticks`` counter). >= 0;
    0: never logged. Default 0.5 (five MPC periods, a quarter of ``planner_timeout_s``)."""
    planner_failures_to_hold: int = 10
    """MPC failures in a row after which the planner counts as failing. Integer in [1, 1000].
    Default 10."""
    failsafe_land_after_s: float = 20.0
    """A failsafe hold that lasts this long [s] becomes a landing. > 0. Default 20."""
    arm_timeout_s: float = 120.0
    """Give up waiting for a healthy vehicle / arming after this long [s] (logged, retried).
    > 0. Default 120."""
    takeoff_timeout_s: float = 30.0
    """Take-off must reach the home height within this time [s], or the daemon lands.
    > 0. Default 30."""
    checkpoint_dir: str = "/var/lib/tacflight"
    """Directory of the checkpoints (systemd's StateDirectory), and of the map saved on landing
    (``<vehicle-id>.bt``, OctoMap's format). Default /var/lib/tacflight."""
    checkpoint_interval_s: float = 5.0
    """Checkpoint period [s, wall]; a crash loses at most this much map. > 0. Default 5."""
    resume: bool = True
    """On start-up, resume from the checkpoint if the vehicle is in the air (true). Default
    true."""
    shutdown_deadline_s: float = 5.0
    """On SIGTERM, tasks get this long [s, wall] to finish before they are cancelled. > 0.
    Default 5."""
    time_scale: float = 1.0
    """Vehicle seconds per wall second: 1 for a real vehicle; a SITL run with ``--speedup K``
    needs K. In (0, 1000]. Default 1."""

    def __post_init__(self) -> None:
        p = "service"
        _check_key_segment(f"{p}.vehicle_id", self.vehicle_id)
        check_vector(f"{p}.map_min_m", self.map_min_m, 3)
        check_vector(f"{p}.map_max_m", self.map_max_m, 3)
        for i, (lo, hi) in enumerate(zip(self.map_min_m, self.map_max_m, strict=True)):
            if not hi > lo:
                raise ValueError(f"{p}.map_max_m[{i}] must be > map_min_m[{i}] ({lo!r}), got "
                                 f"{hi!r}")
        for name in ("takeoff_altitude_m", "guidance_rate_hz", "telemetry_rate_hz",
                     "state_timeout_s", "depth_timeout_s", "planner_timeout_s",
                     "failsafe_land_after_s", "arm_timeout_s", "takeoff_timeout_s",
                     "checkpoint_interval_s", "shutdown_deadline_s", "time_scale"):
            check_positive(f"{p}.{name}", getattr(self, name))
        check_nonnegative(f"{p}.slow_tick_s", self.slow_tick_s)
        if not (math.isfinite(self.setpoint_rate_hz) and self.setpoint_rate_hz >= 20.0):
            raise ValueError(f"{p}.setpoint_rate_hz must be >= 20, got "
                             f"{self.setpoint_rate_hz!r}")
        if self.time_scale > 1000.0:
            raise ValueError(f"{p}.time_scale must be <= 1000, got {self.time_scale!r}")
        _check_int(f"{p}.planner_failures_to_hold", self.planner_failures_to_hold, 1,
                   MAX_PLANNER_FAILURES)
        if not self.checkpoint_dir:
            raise ValueError(f"{p}.checkpoint_dir must not be empty")
        if not (self.map_min_m[2] < 0.0 < self.map_max_m[2]):
            raise ValueError(f"{p}.map_min_m[2] must be < 0 < map_max_m[2] (the take-off "
                             f"spot's floor lies inside the map), got {self.map_min_m[2]!r}, "
                             f"{self.map_max_m[2]!r}")
        if not self.takeoff_altitude_m < self.map_max_m[2]:
            raise ValueError(f"{p}.takeoff_altitude_m must be < map_max_m[2] "
                             f"({self.map_max_m[2]!r}), got {self.takeoff_altitude_m!r}")


@dataclass(frozen=True)
class MavlinkParams:
    """The link to the flight controller."""

    url: str = "udpin://127.0.0.1:14540"
    """Where the flight controller is: ``udpin://HOST:PORT`` (listen, as MAVSDK; PX4 SITL
    sends to 14540), ``udpout://HOST:PORT``, ``tcp://HOST:PORT`` (ArduPilot SITL 5760) or
    ``serial:///dev/ttyACM0:921600``. Default udpin://127.0.0.1:14540."""
    system_id: int = 1
    """Our MAVLink system id (a companion computer shares the vehicle's). Integer in [1, 255]
    (a uint8 on the wire). Default 1."""
    component_id: int = 191
    """Our MAVLink component id (MAV_COMP_ID_ONBOARD_COMPUTER). Integer in [1, 255] (a uint8 on
    the wire). Default 191."""
    signing_key_file: str = ""
    """File holding the 32-byte MAVLink 2 signing key as 64 hex digits (empty: no signing).
    Readable by the service only. Default empty."""
    signing_key_hex: str = field(default="", repr=False)
    """The key inline, 64 hex digits (prefer ``signing_key_file``). Never logged. Default
    empty."""

    def __post_init__(self) -> None:
        p = "mavlink"
        if not self.url:
            raise ValueError(f"{p}.url must not be empty")
        from tacflight.service.mavlink import parse_link_url

        try:
            parse_link_url(self.url)
        except ValueError as exc:
            raise ValueError(f"{p}.url: {exc}") from None
        for name in ("system_id", "component_id"):
            _check_int(f"{p}.{name}", getattr(self, name), 1, 255)
        if self.signing_key_file and self.signing_key_hex:
            raise ValueError(f"{p}.signing_key_file and {p}.signing_key_hex are exclusive")
        if self.signing_key_hex:
            _parse_key(f"{p}.signing_key_hex", self.signing_key_hex)

    def signing_key(self) -> bytes | None:
        """The signing key (32 bytes), or ``None`` without signing. Reads the key file;
        ``ValueError`` names the field if it is missing or malformed (never the key)."""
        if self.signing_key_hex:
            return _parse_key("mavlink.signing_key_hex", self.signing_key_hex)
        if not self.signing_key_file:
            return None
        try:
            text = Path(self.signing_key_file).read_text().strip()
        except OSError as exc:
            raise ValueError(f"mavlink.signing_key_file: cannot read "
                             f"{self.signing_key_file!r}: {exc.strerror}") from None
        return _parse_key("mavlink.signing_key_file", text)


def _parse_key(name: str, text: str) -> bytes:
    text = text.strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise ValueError(f"{name} must hold 64 hex digits (the value is not shown)") from None
    if len(key) != 32:
        raise ValueError(f"{name} must hold 64 hex digits (32 bytes), got {len(key)} bytes")
    return key


SERVICE_TABLES = ("service", "mavlink", "zenoh")
"""The tables a daemon config adds to a tacflight config."""


@dataclass(frozen=True)
class DaemonConfig:
    """Everything ``tacflight run`` needs: the guidance ``core`` config and the daemon's
    ``service``, ``mavlink`` and ``zenoh`` parameters. ``source``: the file it came from."""

    core: Config = field(default_factory=Config)
    service: ServiceParams = field(default_factory=ServiceParams)
    mavlink: MavlinkParams = field(default_factory=MavlinkParams)
    zenoh: ZenohParams = field(default_factory=ZenohParams)
    source: str = ""


def daemon_config_from_table(table: dict[str, Any], source: str = "") -> DaemonConfig:
    """A :class:`DaemonConfig` from a merged TOML table; ``ValueError`` names the field."""
    table = dict(table)
    parts = {name: table.pop(name, {}) for name in SERVICE_TABLES}
    for name, value in parts.items():
        if not isinstance(value, dict):
            raise ValueError(f"{name} must be a table, got {type(value).__name__}")
    core = from_table(Config, table, "")
    service = from_table(ServiceParams, parts["service"], "service")
    mavlink = from_table(MavlinkParams, parts["mavlink"], "mavlink")
    zenoh = from_table(ZenohParams, parts["zenoh"], "zenoh")
    return DaemonConfig(core=core, service=service, mavlink=mavlink, zenoh=zenoh,
                        source=source)


def load_daemon_config(name_or_path: str | Path | None = None) -> DaemonConfig:
    """Load a daemon config from a TOML file (or a bundled one by name). ``None``: the
    defaults with the ``tactical-greedy`` preset. Raises ``ValueError`` with the file and the
    dotted field name."""
    if name_or_path is None:
        path = resolve_config_path("tactical-greedy")
        table: dict[str, Any] = read_table(path)
        return daemon_config_from_table(table, source="(defaults)")
    path = resolve_config_path(name_or_path)
    try:
        return daemon_config_from_table(read_table(path), source=str(path))
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
