"""The SITL's MAVLink edge: UDP endpoints, pymavlink's codec, signing, frames and messages.

Everything MAVLink-specific lives here; :mod:`sitl.autopilot` sees ENU, FLU and typed inputs.

* **Frames** (converted only here, with :mod:`tacflight.service.frames`): MAVLink's local
  frame is NED (x north, y east, z down) with its origin at the vehicle's resting position at
  boot (as PX4's EKF origin); the body frame is FRD. The simulator is ENU z up, body FLU. NED
  ``(n, e, d) = (y, x, -z)`` of an ENU vector, yaw_NED = π/2 - yaw_ENU, body rates FRD =
  (p, -q, -r) of FLU, and attitude quaternions ``q_NED_FRD = q_T ⊗ q_ENU_FLU ⊗ q_F`` with q_T
  the 180° rotation about (1, 1, 0)/√2 (ENU <-> NED) and q_F the 180° rotation about x
  (FLU <-> FRD). Geodetic positions use a flat-earth projection about a fixed home (PX4 SITL's
  default, 47.397742 N, 8.545594 E, 488 m AMSL).
* **Transport**: one :class:`MavlinkLink` (an asyncio datagram protocol) per UDP socket. Each
  datagram is parsed with pymavlink's ``parse_buffer`` (``robust_parsing``) and the parser is
  reset after it, so a truncated packet cannot swallow the next datagram. Messages go out
  packed by a per-link ``MAVLink`` codec (MAVLink 2, system 1, component 1) with
  ``transport.sendto``. Per-peer addressing: the link's configured remote and every address a
  valid packet came from (forgotten after :data:`PEER_TIMEOUT_S` of silence) get the
  telemetry streams; answers go to the address that asked, addressed (target_system /
  target_component) to the sender.
* **Signing** (:class:`SignatureVerifier`, from :mod:`tacflight.service.signing`): with a
  key, only signed packets whose signature verifies are acted on (HEARTBEAT, RADIO_STATUS,
  ADSB_VEHICLE and COLLISION may come unsigned, as in PX4), and only if their timestamp
  increases per (link id, system, component). The signature is checked before the timestamp
  is stored, so a forged packet with a future timestamp cannot lock the real sender out
  (pymavlink 2.4.50's own check stores it first). Outgoing packets are signed with a
  timestamp that follows the wall clock.
* **Streams**: PX4's default sets and rates ("onboard" for the offboard API link, "normal" for
  a ground station), in sim time, changeable per link with SET_MESSAGE_INTERVAL.

URL syntax of a link (``--mavlink``)::

    udp://HOST:PORT[?bind=HOST:PORT][&streams=onboard|normal|none]
        send to HOST:PORT (e.g. where MAVSDK listens); bind the local end to bind=
        (default: port 0 on the loopback or wildcard address matching HOST)
    udpin://HOST:PORT[?streams=...]
        bind HOST:PORT and answer whoever sends to it (no initial remote)

``streams`` defaults to ``onboard``. The PX4 SITL defaults (:data:`DEFAULT_LINKS`) are
``udp://127.0.0.1:14540?bind=127.0.0.1:14580&streams=onboard`` and
``udp://127.0.0.1:14550?bind=127.0.0.1:18570&streams=normal``.
"""

from __future__ import annotations

import asyncio
import logging
import math
import struct
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import parse_qs, urlsplit

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from sitl.autopilot import (
    AttitudeTarget,
    Autopilot,
    AutopilotStatus,
    ManualInput,
    MavCmd,
    MavResult,
    ParamType,
    PositionTarget,
    Severity,
    StatusText,
)
from sitl.tracker import AttitudeSetpoint, TrajectorySetpoint
from tacflight.messages import VehicleState, quat_to_euler, quat_to_matrix
from tacflight.service.frames import enu_to_ned as enu_to_ned
from tacflight.service.frames import ned_to_enu as ned_to_enu
from tacflight.service.frames import quat_enu_flu_to_ned_frd as quat_enu_flu_to_ned_frd
from tacflight.service.frames import quat_ned_frd_to_enu_flu as quat_ned_frd_to_enu_flu
from tacflight.service.frames import rates_flu_to_frd as rates_flu_to_frd
from tacflight.service.frames import wrap_pi as wrap_pi
from tacflight.service.frames import yaw_enu_to_ned as yaw_enu_to_ned
from tacflight.service.frames import yaw_ned_to_enu as yaw_ned_to_enu
from tacflight.service.signing import NEW_STREAM_MAX_LAG as NEW_STREAM_MAX_LAG
from tacflight.service.signing import SIGNATURE_LEN as SIGNATURE_LEN
from tacflight.service.signing import SIGNING_EPOCH_UNIX_S as SIGNING_EPOCH_UNIX_S
from tacflight.service.signing import UNSIGNED_ALLOWED_IDS as UNSIGNED_ALLOWED_IDS
from tacflight.service.signing import SignatureVerifier as SignatureVerifier
from tacflight.service.signing import SigningStats as SigningStats
from tacflight.service.signing import parse_signing_key as parse_signing_key
from tacflight.service.signing import signing_timestamp_now as signing_timestamp_now

log = logging.getLogger(__name__)

# --------------------------------------------------------------------------------------------
# Frames (the conversions live in tacflight.service.frames, shared with the onboard link)
# --------------------------------------------------------------------------------------------

EARTH_RADIUS_M = 6371000.0
"""Radius of the flat-earth projection [m] (PX4's CONSTANTS_RADIUS_OF_EARTH)."""


@dataclass(frozen=True)
class GeoFrame:
    """MAVLink's local and global frames against the simulator's world frame.

    ``origin_enu_m`` (3,): the world ENU point [m] that is the local NED origin (the
    vehicle's resting position at boot). ``lat_deg``, ``lon_deg``, ``alt_amsl_m``: the
    geodetic position of that origin [deg, deg, m AMSL]. Flat-earth projection.
    """

    origin_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_amsl_m: float = 488.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lat_deg) and -89.0 <= self.lat_deg <= 89.0):
            raise ValueError(f"home.lat_deg must lie in [-89, 89], got {self.lat_deg!r}")
        if not (math.isfinite(self.lon_deg) and -180.0 <= self.lon_deg <= 180.0):
            raise ValueError(f"home.lon_deg must lie in [-180, 180], got {self.lon_deg!r}")
        if not (math.isfinite(self.alt_amsl_m) and -500.0 <= self.alt_amsl_m <= 9000.0):
            raise ValueError(f"home.alt_amsl_m must lie in [-500, 9000], got "
                             f"{self.alt_amsl_m!r}")
        if len(self.origin_enu_m) != 3 or not all(math.isfinite(v) for v in self.origin_enu_m):
            raise ValueError(f"origin_enu_m must be 3 finite numbers, got {self.origin_enu_m!r}")

    def local_ned(self, world_enu_m: np.ndarray | Iterable[float]) -> np.ndarray:
        """Local NED position (3,) [m] of a world ENU point."""
        return enu_to_ned(np.asarray(list(world_enu_m), dtype=float) -
                          np.asarray(self.origin_enu_m))

    def world_enu(self, local_ned_m: np.ndarray | Iterable[float]) -> np.ndarray:
        """World ENU point (3,) [m] of a local NED position (NaN entries stay NaN)."""
        return ned_to_enu(local_ned_m) + np.asarray(self.origin_enu_m)

    def geodetic(self, world_enu_m: np.ndarray | Iterable[float]) -> tuple[float, float, float]:
        """(latitude [deg], longitude [deg], altitude AMSL [m]) of a world ENU point."""
        n, e, d = self.local_ned(world_enu_m)
        lat = self.lat_deg + math.degrees(n / EARTH_RADIUS_M)
        lon = self.lon_deg + math.degrees(e / (EARTH_RADIUS_M * math.cos(math.radians(
            self.lat_deg))))
        return lat, lon, self.alt_amsl_m - d

    def world_from_geodetic(self, lat_deg: float, lon_deg: float, alt_amsl_m: float
                            ) -> np.ndarray:
        """World ENU point (3,) [m] of a geodetic position; a NaN input gives NaN there
        (latitude and longitude together, altitude alone)."""
        if math.isfinite(lat_deg) and math.isfinite(lon_deg):
            n = math.radians(lat_deg - self.lat_deg) * EARTH_RADIUS_M
            e = math.radians(lon_deg - self.lon_deg) * EARTH_RADIUS_M * math.cos(
                math.radians(self.lat_deg))
        else:
            n = e = math.nan
        d = self.alt_amsl_m - alt_amsl_m if math.isfinite(alt_amsl_m) else math.nan
        return self.world_enu([n, e, d])

    def world_z_of_amsl(self, alt_amsl_m: float) -> float:
        """World ENU z [m] of an altitude AMSL [m]."""
        return float(self.origin_enu_m[2]) + (alt_amsl_m - self.alt_amsl_m)


# --------------------------------------------------------------------------------------------
# Links
# --------------------------------------------------------------------------------------------

ONBOARD_STREAMS_HZ: Mapping[int, float] = {
    0: 1.0,      # HEARTBEAT
    30: 100.0,   # ATTITUDE
    31: 50.0,    # ATTITUDE_QUATERNION
    105: 50.0,   # HIGHRES_IMU
    33: 50.0,    # GLOBAL_POSITION_INT
    32: 30.0,    # LOCAL_POSITION_NED
    331: 30.0,   # ODOMETRY
    141: 10.0,   # ALTITUDE
    111: 10.0,   # TIMESYNC
    85: 10.0,    # POSITION_TARGET_LOCAL_NED
    83: 10.0,    # ATTITUDE_TARGET
    74: 10.0,    # VFR_HUD
    245: 5.0,    # EXTENDED_SYS_STATE
    1: 5.0,      # SYS_STATUS
    24: 5.0,     # GPS_RAW_INT
    2: 1.0,      # SYSTEM_TIME
    242: 0.5,    # HOME_POSITION
    147: 0.5,    # BATTERY_STATUS
}
"""PX4's "onboard" stream set (the offboard API link) [Hz of sim time]."""

NORMAL_STREAMS_HZ: Mapping[int, float] = {
    0: 1.0,      # HEARTBEAT
    30: 15.0,    # ATTITUDE
    31: 10.0,    # ATTITUDE_QUATERNION
    33: 5.0,     # GLOBAL_POSITION_INT
    32: 1.0,     # LOCAL_POSITION_NED
    24: 5.0,     # GPS_RAW_INT
    74: 4.0,     # VFR_HUD
    245: 1.0,    # EXTENDED_SYS_STATE
    1: 1.0,      # SYS_STATUS
    141: 1.0,    # ALTITUDE
    2: 1.0,      # SYSTEM_TIME
    242: 0.5,    # HOME_POSITION
    147: 0.5,    # BATTERY_STATUS
}
"""PX4's "normal" stream set (a ground station) [Hz of sim time]."""

STREAM_SETS: Mapping[str, Mapping[int, float]] = {
    "onboard": ONBOARD_STREAMS_HZ, "normal": NORMAL_STREAMS_HZ, "none": {0: 1.0}}
"""Stream sets by name (``none`` still sends the heartbeat)."""

PEER_TIMEOUT_S = 10.0
"""A peer that has sent nothing valid for this long [s, wall clock] stops getting streams."""

MAX_PEERS = 16
"""At most this many peers per link (the longest silent is dropped first)."""


def _host_port(text: str, what: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise ValueError(f"{what} must be HOST:PORT, got {text!r}")
    try:
        number = int(port)
    except ValueError:
        raise ValueError(f"{what} port must be a number, got {port!r}") from None
    if not 0 <= number <= 65535:
        raise ValueError(f"{what} port must lie in [0, 65535], got {number}")
    return host.strip("[]"), number


@dataclass(frozen=True)
class LinkConfig:
    """One MAVLink UDP endpoint.

    ``bind``: local (host, port) (port 0: any). ``remote``: where to send before anyone has
    talked to us, or ``None`` (``udpin``). ``streams``: the stream set name
    (:data:`STREAM_SETS`).
    """

    bind: tuple[str, int]
    remote: tuple[str, int] | None = None
    streams: str = "onboard"

    def __post_init__(self) -> None:
        if self.streams not in STREAM_SETS:
            raise ValueError(f"link streams must be one of {', '.join(STREAM_SETS)}, got "
                             f"{self.streams!r}")
        for name in ("bind", "remote"):
            value = getattr(self, name)
            if value is None:
                continue
            if len(value) != 2 or not isinstance(value[1], int) or not 0 <= value[1] <= 65535:
                raise ValueError(f"link {name} must be (host, port 0-65535), got {value!r}")
        if self.remote is not None and self.remote[1] == 0:
            raise ValueError("link remote port must not be 0")

    @staticmethod
    def parse(url: str) -> LinkConfig:
        """A link from its URL (module docstring); ``ValueError`` naming what is wrong."""
        parts = urlsplit(url)
        if parts.scheme not in ("udp", "udpin"):
            raise ValueError(f"MAVLink URL must start with udp:// or udpin://, got {url!r}")
        address = _host_port(parts.netloc, "MAVLink URL address")
        query = parse_qs(parts.query, keep_blank_values=True)
        unknown = sorted(set(query) - {"bind", "streams"})
        if unknown:
            raise ValueError(f"MAVLink URL option {unknown[0]!r} is unknown (known: bind, "
                             f"streams)")
        streams = query.get("streams", ["onboard"])[-1]
        if parts.scheme == "udpin":
            if "bind" in query:
                raise ValueError("udpin:// binds its own address; bind= is for udp://")
            return LinkConfig(bind=address, remote=None, streams=streams)
        if "bind" in query:
            bind = _host_port(query["bind"][-1], "MAVLink URL bind")
        else:
            loopback = address[0] in ("127.0.0.1", "localhost") or address[0].startswith("127.")
            bind = ("127.0.0.1" if loopback else "0.0.0.0", 0)
        return LinkConfig(bind=bind, remote=address, streams=streams)


DEFAULT_LINKS: tuple[LinkConfig, ...] = (
    LinkConfig(bind=("127.0.0.1", 14580), remote=("127.0.0.1", 14540), streams="onboard"),
    LinkConfig(bind=("127.0.0.1", 18570), remote=("127.0.0.1", 14550), streams="normal"),
)
"""PX4 SITL's two links: the offboard API (14580 -> 14540) and a ground station
(18570 -> 14550), loopback only."""


@dataclass
class LinkStats:
    """Counters of one link."""

    datagrams: int = 0
    messages: int = 0
    bad_data: int = 0
    unknown_messages: int = 0
    truncated: int = 0
    parse_errors: int = 0
    handler_errors: int = 0
    sent: int = 0
    send_errors: int = 0


class MavlinkLink(asyncio.DatagramProtocol):
    """One MAVLink endpoint on a UDP socket (module docstring, "Transport").

    ``config``: the endpoint; ``link_id``: its signing link id; ``system_id``,
    ``component_id``: who we are; ``on_message(link, message, address)``: called for every
    message that passed the signing check; ``verifier``: the shared
    :class:`SignatureVerifier` (``None``: no signing); ``wall_clock``: a monotonic clock [s]
    for peer expiry.
    """

    def __init__(self, config: LinkConfig, *, link_id: int, system_id: int, component_id: int,
                 on_message: Callable[[MavlinkLink, Any, tuple[str, int]], None],
                 verifier: SignatureVerifier | None = None,
                 wall_clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self.link_id = link_id
        self._on_message = on_message
        self._verifier = verifier
        self._wall_clock = wall_clock
        self._decoder = mavlink2.MAVLink(None)
        self._decoder.robust_parsing = True
        self._encoder = mavlink2.MAVLink(None, system_id, component_id)
        if verifier is not None:
            self._encoder.signing.secret_key = verifier.key
            self._encoder.signing.sign_outgoing = True
            self._encoder.signing.link_id = link_id & 0xFF
        self._transport: asyncio.DatagramTransport | None = None
        self._peers: dict[tuple[str, int], float] = {}
        self.stats = LinkStats()
        self.streams = StreamSchedule(STREAM_SETS[config.streams])

    # ----------------------------------------------------------------------------------------

    async def open(self) -> None:
        """Bind the socket (``OSError`` if the port is taken)."""
        loop = asyncio.get_running_loop()
        await loop.create_datagram_endpoint(lambda: self, local_addr=self.config.bind)

    def close(self) -> None:
        """Close the socket."""
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    @property
    def local_address(self) -> tuple[str, int] | None:
        """The bound (host, port), once open."""
        if self._transport is None:
            return None
        return self._transport.get_extra_info("sockname")[:2]

    @property
    def peers(self) -> list[tuple[str, int]]:
        """Addresses that get the streams now: the configured remote and recent senders."""
        now = self._wall_clock()
        for addr, seen in list(self._peers.items()):
            if now - seen > PEER_TIMEOUT_S:
                del self._peers[addr]
        out = []
        if self.config.remote is not None:
            host, port = self.config.remote
            out.append(("127.0.0.1" if host == "localhost" else host, port))
        out.extend(a for a in self._peers if a not in out)
        return out

    # asyncio.DatagramProtocol -----------------------------------------------------------------

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self._transport = transport  # type: ignore[assignment]

    def connection_lost(self, exc: Exception | None) -> None:
        self._transport = None

    def error_received(self, exc: Exception) -> None:
        log.debug("link %s: %s", self.config.bind, exc)

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.stats.datagrams += 1
        addr = (addr[0], addr[1])
        try:
            messages = self._decoder.parse_buffer(bytearray(data)) or []
        except Exception:  # bad input must never stop the SITL
            self.stats.parse_errors += 1
            messages = []
        if self._decoder.buf_len() > 0:
            self.stats.truncated += 1
        self._reset_decoder()
        for msg in messages:
            self._dispatch(msg, addr)

    def _reset_decoder(self) -> None:
        """Drop any partial packet: UDP datagrams carry whole packets."""
        d = self._decoder
        d.buf = bytearray()
        d.buf_index = 0
        d.expected_length = mavlink2.HEADER_LEN_V1 + 2
        d.have_prefix_error = False

    def _dispatch(self, msg: Any, addr: tuple[str, int]) -> None:
        msg_id = msg.get_msgId()
        if msg_id == mavlink2.MAVLINK_MSG_ID_BAD_DATA:
            self.stats.bad_data += 1
            return
        if self._verifier is not None and not self._verifier.check(msg.get_msgbuf(), msg_id):
            return
        if msg_id == mavlink2.MAVLINK_MSG_ID_UNKNOWN or isinstance(msg, mavlink2.MAVLink_unknown):
            self.stats.unknown_messages += 1
            self._note_peer(addr)
            return
        if msg.get_srcSystem() == self._encoder.srcSystem and \
                msg.get_srcComponent() == self._encoder.srcComponent:
            return  # our own packets, looped back
        self.stats.messages += 1
        self._note_peer(addr)
        try:
            self._on_message(self, msg, addr)
        except Exception:  # bad input must never stop the SITL
            self.stats.handler_errors += 1
            log.exception("error handling %s from %s", msg.get_type(), addr)

    def _note_peer(self, addr: tuple[str, int]) -> None:
        if addr not in self._peers and len(self._peers) >= MAX_PEERS:
            del self._peers[min(self._peers, key=self._peers.__getitem__)]
        self._peers[addr] = self._wall_clock()

    # sending ----------------------------------------------------------------------------------

    def pack(self, msg: Any) -> bytes:
        """Pack ``msg`` as our next MAVLink 2 packet (signed if signing is on)."""
        enc = self._encoder
        if enc.signing.sign_outgoing:
            enc.signing.timestamp = max(enc.signing.timestamp + 1, signing_timestamp_now())
        buf = msg.pack(enc)
        enc.seq = (enc.seq + 1) % 256
        return buf

    def send(self, msg: Any, addr: tuple[str, int] | None = None) -> None:
        """Send ``msg`` to ``addr``, or to every peer (:attr:`peers`) if ``None``."""
        if self._transport is None:
            return
        targets = [addr] if addr is not None else self.peers
        if not targets:
            return
        try:
            buf = self.pack(msg)
        except Exception:  # an unpackable message is dropped
            self.stats.send_errors += 1
            log.exception("cannot pack %s", msg.get_type())
            return
        for target in targets:
            try:
                self._transport.sendto(buf, target)
                self.stats.sent += 1
            except OSError:
                self.stats.send_errors += 1


class StreamSchedule:
    """Which messages a link streams and when, in sim time.

    ``defaults``: message id -> rate [Hz]. :meth:`set_interval` overrides one
    (SET_MESSAGE_INTERVAL); :meth:`due` returns the ids whose time has come.
    """

    def __init__(self, defaults: Mapping[int, float]) -> None:
        self._defaults = {k: 1.0 / v for k, v in defaults.items() if v > 0}
        self._intervals = dict(self._defaults)
        self._next: dict[int, float] = {}

    def interval_s(self, msg_id: int) -> float | None:
        """The interval of ``msg_id`` [s], ``None`` if it is not streamed."""
        return self._intervals.get(msg_id)

    def set_interval(self, msg_id: int, interval_us: float, now_s: float) -> None:
        """SET_MESSAGE_INTERVAL: ``interval_us`` > 0 sets it [µs], 0 restores the default, -1
        (or any negative) stops the stream."""
        if interval_us == 0:
            if msg_id in self._defaults:
                self._intervals[msg_id] = self._defaults[msg_id]
            else:
                self._intervals.pop(msg_id, None)
        elif interval_us < 0:
            self._intervals.pop(msg_id, None)
        else:
            self._intervals[msg_id] = interval_us * 1e-6
        self._next.pop(msg_id, None)
        if msg_id in self._intervals:
            self._next[msg_id] = now_s

    def due(self, now_s: float) -> list[int]:
        """Message ids due at ``now_s`` [s]; each is rescheduled one interval on (or from now,
        if it fell more than an interval behind)."""
        out = []
        for msg_id, interval in self._intervals.items():
            nxt = self._next.get(msg_id)
            if nxt is None:
                nxt = now_s
            if now_s + 1e-9 >= nxt:
                out.append(msg_id)
                nxt += interval
                if nxt <= now_s:
                    nxt = now_s + interval
            self._next[msg_id] = nxt
        return out


# --------------------------------------------------------------------------------------------
# The vehicle's MAVLink face
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Telemetry:
    """One snapshot of the simulated vehicle for the message builders.

    ``time_s``: sim time since boot [s]. ``state``: ground truth, world ENU / body FLU.
    ``landed``: resting on the floor. ``status``: the autopilot's. ``throttle``: collective
    thrust as a fraction of the maximum. ``ground_z_m``: world z of the floor under the
    vehicle [m]. Battery: ``battery_voltage_v`` [V], ``battery_current_a`` [A],
    ``battery_consumed_mah`` [mAh], ``battery_remaining`` in [0, 1].
    """

    time_s: float
    state: VehicleState
    landed: bool
    status: AutopilotStatus
    throttle: float = 0.0
    ground_z_m: float = 0.0
    battery_voltage_v: float = 16.2
    battery_current_a: float = 0.0
    battery_consumed_mah: float = 0.0
    battery_remaining: float = 1.0


@dataclass(frozen=True)
class VehicleIdentity:
    """Who the SITL is on MAVLink: ``system_id``, ``component_id`` (1 = autopilot), the
    ``flight_sw_version`` it reports (PX4's encoding: major << 24 | minor << 16 | patch << 8 |
    255 for a release; default v1.14.0) and a 64-bit ``uid``."""

    system_id: int = 1
    component_id: int = 1
    flight_sw_version: int = (1 << 24) | (14 << 16) | (0 << 8) | 255
    uid: int = 0x7AC_F116_5171

    def __post_init__(self) -> None:
        if not 1 <= self.system_id <= 250:
            raise ValueError(f"system_id must lie in [1, 250], got {self.system_id!r}")
        if not 1 <= self.component_id <= 255:
            raise ValueError(f"component_id must lie in [1, 255], got {self.component_id!r}")


CAPABILITIES = (
    mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)
"""AUTOPILOT_VERSION capabilities (no FTP, no terrain, no missions beyond an empty list)."""

_SENSORS = (
    mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink2.MAV_SYS_STATUS_SENSOR_GPS | mavlink2.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink2.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink2.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink2.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink2.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink2.MAV_SYS_STATUS_AHRS
    | mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY | mavlink2.MAV_SYS_STATUS_PREARM_CHECK
)

_LINK_COMMANDS = frozenset({
    mavlink2.MAV_CMD_REQUEST_MESSAGE, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
    mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL, mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
    mavlink2.MAV_CMD_GET_HOME_POSITION, mavlink2.MAV_CMD_REQUEST_PROTOCOL_VERSION})

_GLOBAL_FRAMES_AMSL = frozenset({mavlink2.MAV_FRAME_GLOBAL, mavlink2.MAV_FRAME_GLOBAL_INT})
_GLOBAL_FRAMES_RELATIVE = frozenset({mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                     mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})

_POS_IGNORE = 0b111
_VEL_IGNORE = 0b111 << 3
_ACC_IGNORE = 0b111 << 6
_FORCE_SET = 1 << 9
_YAW_IGNORE = 1 << 10
_YAW_RATE_IGNORE = 1 << 11

_ATT_ROLL_RATE_IGNORE = 1
_ATT_PITCH_RATE_IGNORE = 2
_ATT_YAW_RATE_IGNORE = 4
_ATT_THRUST_BODY_SET = 32
_ATT_THROTTLE_IGNORE = 64
_ATT_ATTITUDE_IGNORE = 128

_INT16_MAX = 32767


@dataclass
class BridgeStats:
    """Counters of :class:`MavlinkBridge`."""

    commands: int = 0
    setpoints: int = 0
    ignored_other_target: int = 0
    unhandled: dict[str, int] = field(default_factory=dict)


def _masked(values: Iterable[float], mask: int, first_bit: int) -> np.ndarray:
    """The three values with NaN where their ignore bit (from ``first_bit``) is set."""
    return np.array([math.nan if mask & (1 << (first_bit + i)) else float(v)
                     for i, v in enumerate(values)])


def _used_finite(values: Iterable[float], mask: int, first_bit: int) -> bool:
    return all(math.isfinite(float(v)) for i, v in enumerate(values)
               if not mask & (1 << (first_bit + i)))


def _text(value: object) -> str:
    """A MAVLink char[] field as text (pymavlink gives str or bytes)."""
    if isinstance(value, bytes):
        return value.split(b"\x00", 1)[0].decode("ascii", "replace")
    return str(value).split("\x00", 1)[0]


class MavlinkBridge:
    """The vehicle on MAVLink: message handlers into the :class:`~sitl.autopilot.Autopilot`,
    message builders from :class:`Telemetry`, streams per link.

    ``autopilot``: the logic; ``geo``: frames; ``identity``: ids and version; ``clock``: the
    sim time now [s]; ``unix_time_at_boot_s``: SYSTEM_TIME's Unix time at sim time 0.
    Attach links with :meth:`add_link` (or pass :meth:`handle` as their ``on_message``) and
    call :meth:`publish` after every controller step.
    """

    def __init__(self, autopilot: Autopilot, geo: GeoFrame, identity: VehicleIdentity, *,
                 clock: Callable[[], float], unix_time_at_boot_s: float | None = None) -> None:
        self.autopilot = autopilot
        self.geo = geo
        self.identity = identity
        self._clock = clock
        self._unix_at_boot = time.time() if unix_time_at_boot_s is None else unix_time_at_boot_s
        self.links: list[MavlinkLink] = []
        self._telemetry: Telemetry | None = None
        self._text_id = 0
        self.stats = BridgeStats()
        self._builders: dict[int, Callable[[Telemetry], Any | None]] = {
            0: self._heartbeat, 1: self._sys_status, 2: self._system_time, 24: self._gps_raw_int,
            30: self._attitude, 31: self._attitude_quaternion, 32: self._local_position_ned,
            33: self._global_position_int, 49: self._gps_global_origin, 74: self._vfr_hud,
            83: self._attitude_target, 85: self._position_target_local_ned,
            105: self._highres_imu, 111: self._timesync, 141: self._altitude,
            147: self._battery_status, 148: self._autopilot_version, 242: self._home_position,
            245: self._extended_sys_state, 331: self._odometry,
        }
        self._handlers: dict[str, Callable[[MavlinkLink, Any, tuple[str, int]], None]] = {
            "HEARTBEAT": lambda *a: None,
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_position_target_local,
            "SET_POSITION_TARGET_GLOBAL_INT": self._on_position_target_global,
            "SET_ATTITUDE_TARGET": self._on_attitude_target,
            "MANUAL_CONTROL": self._on_manual_control,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
            "MISSION_COUNT": self._on_mission_count,
            "MISSION_CLEAR_ALL": self._on_mission_clear_all,
            "MISSION_REQUEST_INT": self._on_mission_request,
            "MISSION_REQUEST": self._on_mission_request,
            "TIMESYNC": self._on_timesync,
            "PING": self._on_ping,
        }

    def add_link(self, link: MavlinkLink) -> None:
        """Serve ``link``."""
        self.links.append(link)

    @property
    def system_id(self) -> int:
        """Our MAVLink system id."""
        return self.identity.system_id

    # ----------------------------------------------------------------------------------------
    # Out
    # ----------------------------------------------------------------------------------------

    def publish(self, telemetry: Telemetry) -> None:
        """Record the latest snapshot, send queued STATUSTEXTs to every link and the streams
        due at ``telemetry.time_s`` on each link."""
        self._telemetry = telemetry
        for text in self.autopilot.pop_status_texts():
            self.say(text)
        for link in self.links:
            for msg_id in link.streams.due(telemetry.time_s):
                msg = self.build(msg_id, telemetry)
                if msg is not None:
                    link.send(msg)

    def broadcast(self, msg: Any) -> None:
        """Send ``msg`` to every peer of every link."""
        for link in self.links:
            link.send(msg)

    def build(self, msg_id: int, telemetry: Telemetry | None = None) -> Any | None:
        """The message ``msg_id`` now, or ``None`` if we cannot build it (unknown id, no
        snapshot yet, nothing to report)."""
        builder = self._builders.get(msg_id)
        t = telemetry if telemetry is not None else self._telemetry
        if builder is None or t is None:
            return None
        return builder(t)

    def can_build(self, msg_id: int) -> bool:
        """Whether ``msg_id`` is a message this SITL sends."""
        return msg_id in self._builders

    def say(self, text: StatusText) -> None:
        """Send a STATUSTEXT to every peer; a text over 50 characters goes in chunks (same
        ``id``, rising ``chunk_seq``, the last one shorter than 50 or empty), which MAVSDK and
        QGroundControl put back together."""
        for msg in self._statustexts(text):
            self.broadcast(msg)

    def _statustexts(self, text: StatusText) -> list[Any]:
        data = text.text.encode("ascii", "replace")
        if len(data) <= 50:
            return [mavlink2.MAVLink_statustext_message(int(text.severity), data, 0, 0)]
        self._text_id = self._text_id % 65535 + 1
        chunks = [data[i:i + 50] for i in range(0, len(data), 50)]
        if len(chunks[-1]) == 50:
            chunks.append(b"")
        return [mavlink2.MAVLink_statustext_message(int(text.severity), chunk, self._text_id, k)
                for k, chunk in enumerate(chunks)]

    def _boot_ms(self, t: Telemetry) -> int:
        return int(t.time_s * 1000.0) & 0xFFFFFFFF

    def _heartbeat(self, t: Telemetry) -> Any:
        s = t.status
        return mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, s.base_mode, s.custom_mode,
            int(s.system_status), 3)

    def _sys_status(self, t: Telemetry) -> Any:
        return mavlink2.MAVLink_sys_status_message(
            _SENSORS, _SENSORS, _SENSORS, 250, int(t.battery_voltage_v * 1000),
            int(t.battery_current_a * 100), round(t.battery_remaining * 100), 0, 0, 0, 0, 0, 0)

    def _system_time(self, t: Telemetry) -> Any:
        return mavlink2.MAVLink_system_time_message(
            int((self._unix_at_boot + t.time_s) * 1e6), self._boot_ms(t))

    def _ned(self, t: Telemetry) -> tuple[np.ndarray, np.ndarray]:
        return self.geo.local_ned(t.state.position_enu_m), enu_to_ned(t.state.vel_enu_m_s)

    def _attitude_ned(self, t: Telemetry) -> tuple[np.ndarray, np.ndarray]:
        return (quat_enu_flu_to_ned_frd(t.state.quat_wxyz),
                rates_flu_to_frd(t.state.body_rates_rad_s))

    def _attitude(self, t: Telemetry) -> Any:
        q, w = self._attitude_ned(t)
        roll, pitch, yaw = quat_to_euler(q)
        return mavlink2.MAVLink_attitude_message(self._boot_ms(t), roll, pitch, yaw, *w)

    def _attitude_quaternion(self, t: Telemetry) -> Any:
        q, w = self._attitude_ned(t)
        return mavlink2.MAVLink_attitude_quaternion_message(self._boot_ms(t), *q, *w)

    def _local_position_ned(self, t: Telemetry) -> Any:
        p, v = self._ned(t)
        return mavlink2.MAVLink_local_position_ned_message(self._boot_ms(t), *p, *v)

    def _global_position_int(self, t: Telemetry) -> Any:
        lat, lon, alt = self.geo.geodetic(t.state.position_enu_m)
        home_alt = self.geo.geodetic(t.status.home_enu_m)[2]
        v = enu_to_ned(t.state.vel_enu_m_s)
        yaw = yaw_enu_to_ned(quat_to_euler(t.state.quat_wxyz)[2])
        hdg = round(math.degrees(yaw) % 360.0 * 100) % 36000
        return mavlink2.MAVLink_global_position_int_message(
            self._boot_ms(t), round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
            round((alt - home_alt) * 1000), *(_clip_i16(c * 100) for c in v), hdg)

    def _gps_raw_int(self, t: Telemetry) -> Any:
        lat, lon, alt = self.geo.geodetic(t.state.position_enu_m)
        v = enu_to_ned(t.state.vel_enu_m_s)
        speed = math.hypot(v[0], v[1])
        cog = round(math.degrees(math.atan2(v[1], v[0])) % 360.0 * 100) % 36000 \
            if speed > 0.1 else 65535
        return mavlink2.MAVLink_gps_raw_int_message(
            int(t.time_s * 1e6), mavlink2.GPS_FIX_TYPE_3D_FIX, round(lat * 1e7), round(lon * 1e7),
            round(alt * 1000), 70, 90, round(speed * 100), cog, 14)

    def _gps_global_origin(self, t: Telemetry) -> Any:
        g = self.geo
        return mavlink2.MAVLink_gps_global_origin_message(
            round(g.lat_deg * 1e7), round(g.lon_deg * 1e7), round(g.alt_amsl_m * 1000),
            int(t.time_s * 1e6))

    def _vfr_hud(self, t: Telemetry) -> Any:
        v = enu_to_ned(t.state.vel_enu_m_s)
        alt = self.geo.geodetic(t.state.position_enu_m)[2]
        heading = round(math.degrees(yaw_enu_to_ned(quat_to_euler(t.state.quat_wxyz)[2]))
                        % 360.0) % 360
        speed = math.hypot(v[0], v[1])
        return mavlink2.MAVLink_vfr_hud_message(speed, speed, heading,
                                                round(100 * min(max(t.throttle, 0.0), 1.0)),
                                                alt, -v[2])

    def _altitude(self, t: Telemetry) -> Any:
        alt = self.geo.geodetic(t.state.position_enu_m)[2]
        home_alt = self.geo.geodetic(t.status.home_enu_m)[2]
        local = -self.geo.local_ned(t.state.position_enu_m)[2]
        clearance = float(t.state.position_enu_m[2]) - t.ground_z_m
        return mavlink2.MAVLink_altitude_message(int(t.time_s * 1e6), alt, alt, local,
                                                 alt - home_alt, math.nan, clearance)

    def _odometry(self, t: Telemetry) -> Any:
        p, _ = self._ned(t)
        q, w = self._attitude_ned(t)
        v_body = rates_flu_to_frd(quat_to_matrix(t.state.quat_wxyz).T @ np.asarray(
            t.state.vel_enu_m_s, dtype=float))
        cov = [math.nan] + [0.0] * 20
        return mavlink2.MAVLink_odometry_message(
            int(t.time_s * 1e6), mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD,
            *p, list(q), *v_body, *w, cov, cov, 0, mavlink2.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100)

    def _highres_imu(self, t: Telemetry) -> Any:
        acc = np.zeros(3) if t.state.acc_enu_m_s2 is None else np.asarray(t.state.acc_enu_m_s2)
        specific = quat_to_matrix(t.state.quat_wxyz).T @ (acc + np.array([0.0, 0.0, 9.80665]))
        a = rates_flu_to_frd(specific)
        w = rates_flu_to_frd(t.state.body_rates_rad_s)
        alt = self.geo.geodetic(t.state.position_enu_m)[2]
        pressure_hpa = 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588
        return mavlink2.MAVLink_highres_imu_message(
            int(t.time_s * 1e6), *a, *w, 0.21, 0.0, 0.42, pressure_hpa, 0.0, alt, 25.0,
            0b1_1111_1111_1111)

    def _timesync(self, t: Telemetry) -> Any:
        return mavlink2.MAVLink_timesync_message(0, int(t.time_s * 1e9))

    def _battery_status(self, t: Telemetry) -> Any:
        cell_mv = round(t.battery_voltage_v / 4.0 * 1000)
        cells = [cell_mv] * 4 + [65535] * 6
        return mavlink2.MAVLink_battery_status_message(
            0, mavlink2.MAV_BATTERY_FUNCTION_ALL, mavlink2.MAV_BATTERY_TYPE_LIPO, 32767, cells,
            round(t.battery_current_a * 100), round(t.battery_consumed_mah), -1,
            round(t.battery_remaining * 100), 0, mavlink2.MAV_BATTERY_CHARGE_STATE_OK)

    def _autopilot_version(self, t: Telemetry) -> Any:
        ident = self.identity
        return mavlink2.MAVLink_autopilot_version_message(
            CAPABILITIES, ident.flight_sw_version, ident.flight_sw_version, 0, 0,
            [0] * 8, [0] * 8, [0] * 8, 0, 0, ident.uid)

    def _home_position(self, t: Telemetry) -> Any:
        home = t.status.home_enu_m
        lat, lon, alt = self.geo.geodetic(home)
        x, y, z = self.geo.local_ned(home)
        yaw = yaw_enu_to_ned(t.status.home_yaw_rad)
        q = [math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)]
        return mavlink2.MAVLink_home_position_message(
            round(lat * 1e7), round(lon * 1e7), round(alt * 1000), x, y, z, q, 0.0, 0.0, 0.0,
            int(t.time_s * 1e6))

    def _extended_sys_state(self, t: Telemetry) -> Any:
        return mavlink2.MAVLink_extended_sys_state_message(
            mavlink2.MAV_VTOL_STATE_UNDEFINED, int(t.status.landed_state))

    def _position_target_local_ned(self, t: Telemetry) -> Any | None:
        target = t.status.target
        if not isinstance(target, TrajectorySetpoint):
            return None
        p = self.geo.local_ned(target.position_enu_m)
        v = enu_to_ned(target.vel_enu_m_s)
        a = enu_to_ned(target.acc_enu_m_s2)
        mask = 0
        for first, arr in ((0, p), (3, v), (6, a)):
            for i in range(3):
                if not math.isfinite(arr[i]):
                    mask |= 1 << (first + i)
        yaw = yaw_enu_to_ned(target.yaw_rad) if math.isfinite(target.yaw_rad) else math.nan
        rate = -target.yaw_rate_rad_s
        mask |= (_YAW_IGNORE if not math.isfinite(yaw) else 0) | (
            _YAW_RATE_IGNORE if not math.isfinite(rate) else 0)
        return mavlink2.MAVLink_position_target_local_ned_message(
            self._boot_ms(t), mavlink2.MAV_FRAME_LOCAL_NED, mask, *p, *v, *a, yaw, rate)

    def _attitude_target(self, t: Telemetry) -> Any | None:
        target = t.status.target
        if not isinstance(target, AttitudeSetpoint):
            return None
        mask = 0
        if target.quat_wxyz is None:
            q = [1.0, 0.0, 0.0, 0.0]
            mask |= _ATT_ATTITUDE_IGNORE
        else:
            q = list(quat_enu_flu_to_ned_frd(target.quat_wxyz))
        w = rates_flu_to_frd(target.body_rates_rad_s) if target.body_rates_rad_s is not None \
            else np.zeros(3)
        thrust = target.thrust_n / self.autopilot.config.max_thrust_n
        return mavlink2.MAVLink_attitude_target_message(self._boot_ms(t), mask, q, *w, thrust)

    # ----------------------------------------------------------------------------------------
    # In
    # ----------------------------------------------------------------------------------------

    def handle(self, link: MavlinkLink, msg: Any, addr: tuple[str, int]) -> None:
        """Act on one message that passed the link's checks (``on_message`` of the links)."""
        handler = self._handlers.get(msg.get_type())
        if handler is None:
            name = msg.get_type()
            self.stats.unhandled[name] = self.stats.unhandled.get(name, 0) + 1
            return
        handler(link, msg, addr)

    def _for_us(self, target_system: int, target_component: int | None = None) -> bool:
        ok = target_system in (0, self.identity.system_id) and (
            target_component is None or target_component in (0, self.identity.component_id))
        if not ok:
            self.stats.ignored_other_target += 1
        return ok

    def _ack(self, link: MavlinkLink, msg: Any, addr: tuple[str, int], command: int,
             result: int) -> None:
        link.send(mavlink2.MAVLink_command_ack_message(
            command, int(result), 0, 0, msg.get_srcSystem(), msg.get_srcComponent()), addr)

    def _on_command_long(self, link: MavlinkLink, msg: Any, addr: tuple[str, int]) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                  msg.param7]
        self._command(link, msg, addr, int(msg.command), params, mavlink2.MAV_FRAME_GLOBAL,
                      params[4], params[5], params[6])

    def _on_command_int(self, link: MavlinkLink, msg: Any, addr: tuple[str, int]) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        params = [msg.param1, msg.param2, msg.param3, msg.param4, math.nan, math.nan, msg.z]
        lat = msg.x * 1e-7 if msg.x != 0 or msg.y != 0 else math.nan
        lon = msg.y * 1e-7 if msg.x != 0 or msg.y != 0 else math.nan
        self._command(link, msg, addr, int(msg.command), params, int(msg.frame), lat, lon, msg.z)

    def _command(self, link: MavlinkLink, msg: Any, addr: tuple[str, int], command: int,
                 params: list[float], frame: int, lat: float, lon: float, alt: float) -> None:
        self.stats.commands += 1
        now = self._clock()
        if command in _LINK_COMMANDS:
            self._ack(link, msg, addr, command, self._link_command(link, addr, command, params,
                                                                   now))
            return
        target = None
        yaw = math.nan
        if command in (MavCmd.NAV_TAKEOFF, MavCmd.DO_REPOSITION, MavCmd.DO_SET_HOME):
            target = self._command_position(frame, lat, lon, alt)
            if math.isfinite(params[3]):
                yaw = yaw_ned_to_enu(math.radians(params[3]))
        result = self.autopilot.handle_command(command, params, now, target_enu_m=target,
                                               yaw_enu_rad=yaw)
        self._ack(link, msg, addr, command, result)

    def _command_position(self, frame: int, lat: float, lon: float, alt: float) -> np.ndarray:
        lat = float(lat) if math.isfinite(lat) else math.nan
        lon = float(lon) if math.isfinite(lon) else math.nan
        alt = float(alt) if math.isfinite(alt) else math.nan
        if frame in _GLOBAL_FRAMES_RELATIVE and math.isfinite(alt):
            alt += self.geo.geodetic(self.autopilot.home_enu_m)[2]
        elif frame not in _GLOBAL_FRAMES_AMSL and frame not in _GLOBAL_FRAMES_RELATIVE:
            return np.full(3, math.nan)
        return self.geo.world_from_geodetic(lat, lon, alt)

    def _link_command(self, link: MavlinkLink, addr: tuple[str, int], command: int,
                      params: list[float], now: float) -> MavResult:
        p1 = params[0]
        if command == mavlink2.MAV_CMD_REQUEST_PROTOCOL_VERSION:
            return MavResult.UNSUPPORTED  # PROTOCOL_VERSION is not in pymavlink's dialects
        if command == mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return self._send_requested(link, addr, mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        if command == mavlink2.MAV_CMD_GET_HOME_POSITION:
            return self._send_requested(link, addr, mavlink2.MAVLINK_MSG_ID_HOME_POSITION)
        if not (math.isfinite(p1) and 0 <= p1 < 2**24):
            return MavResult.DENIED
        msg_id = round(p1)
        if command == mavlink2.MAV_CMD_REQUEST_MESSAGE:
            return self._send_requested(link, addr, msg_id)
        if command == mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL:
            interval = link.streams.interval_s(msg_id)
            value = -1 if interval is None else round(interval * 1e6)
            if not self.can_build(msg_id):
                value = 0
            link.send(mavlink2.MAVLink_message_interval_message(msg_id, value), addr)
            return MavResult.ACCEPTED
        # SET_MESSAGE_INTERVAL (PX4 answers FAILED for a message it cannot stream)
        interval_us = params[1]
        if not self.can_build(msg_id) or not math.isfinite(interval_us):
            return MavResult.FAILED
        link.streams.set_interval(msg_id, interval_us, now)
        return MavResult.ACCEPTED

    def _send_requested(self, link: MavlinkLink, addr: tuple[str, int], msg_id: int
                        ) -> MavResult:
        msg = self.build(msg_id)
        if msg is None:
            return MavResult.DENIED  # PX4: a message it cannot send is DENIED
        link.send(msg, addr)
        return MavResult.ACCEPTED

    def _on_set_mode(self, link: MavlinkLink, msg: Any, addr: tuple[str, int]) -> None:
        if not self._for_us(msg.target_system):
            return
        custom = int(msg.custom_mode)
        result = self.autopilot.set_mode(int(msg.base_mode), (custom >> 16) & 0xFF,
                                         (custom >> 24) & 0xFF, self._clock())
        self._ack(link, msg, addr, MavCmd.DO_SET_MODE, result)

    # setpoints --------------------------------------------------------------------------------

    def _yaw_now(self) -> float:
        t = self._telemetry
        return 0.0 if t is None else quat_to_euler(t.state.quat_wxyz)[2]

    def _on_position_target_local(self, link: MavlinkLink, msg: Any, addr: tuple[str, int]
                                  ) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        mask = int(msg.type_mask)
        pos = (msg.x, msg.y, msg.z)
        vel = (msg.vx, msg.vy, msg.vz)
        acc = (msg.afx, msg.afy, msg.afz)
        frame = int(msg.coordinate_frame)
        error = None
        if frame == mavlink2.MAV_FRAME_LOCAL_NED:
            p_ned, v_ned, a_ned = _masked(pos, mask, 0), _masked(vel, mask, 3), _masked(
                acc, mask, 6)
            position = self.geo.world_enu(p_ned)
            velocity, accel = ned_to_enu(v_ned), ned_to_enu(a_ned)
        elif frame == mavlink2.MAV_FRAME_BODY_NED:
            # PX4: body velocity rotated by the heading, body acceleration by the attitude,
            # positions ignored
            position = np.full(3, math.nan)
            yaw_ned = yaw_enu_to_ned(self._yaw_now())
            if mask & _VEL_IGNORE:
                velocity = np.full(3, math.nan)
            else:
                v = np.nan_to_num(_masked(vel, mask, 3), nan=0.0)
                c, s = math.cos(yaw_ned), math.sin(yaw_ned)
                velocity = ned_to_enu([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])
            if mask & _ACC_IGNORE:
                accel = np.full(3, math.nan)
            else:
                a = rates_flu_to_frd(np.nan_to_num(_masked(acc, mask, 6), nan=0.0))
                t = self._telemetry
                rot = np.eye(3) if t is None else quat_to_matrix(t.state.quat_wxyz)
                accel = rot @ a  # FRD -> FLU (the involution) then body -> world
        else:
            position = velocity = accel = np.full(3, math.nan)
            error = f"coordinate frame {frame} unsupported"
        if error is None:
            pos_ok = frame != mavlink2.MAV_FRAME_LOCAL_NED or _used_finite(pos, mask, 0)
            if not (pos_ok and _used_finite(vel, mask, 3) and _used_finite(acc, mask, 6)):
                error = "a used field is not finite"
        if error is None and mask & _FORCE_SET and (mask & _ACC_IGNORE) != _ACC_IGNORE:
            error = "force setpoints are not supported"
        yaw = math.nan if mask & _YAW_IGNORE else yaw_ned_to_enu(float(msg.yaw))
        rate = math.nan if mask & _YAW_RATE_IGNORE else -float(msg.yaw_rate)
        if error is None and ((not mask & _YAW_IGNORE and not math.isfinite(float(msg.yaw)))
                              or (not mask & _YAW_RATE_IGNORE
                                  and not math.isfinite(float(msg.yaw_rate)))):
            error = "yaw or yaw rate is not finite"
        self.stats.setpoints += 1
        self.autopilot.on_position_target(
            PositionTarget(position, velocity, accel, yaw, rate, error), self._clock())

    def _on_position_target_global(self, link: MavlinkLink, msg: Any, addr: tuple[str, int]
                                   ) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        mask = int(msg.type_mask)
        frame = int(msg.coordinate_frame)
        error = None
        position = np.full(3, math.nan)
        if (mask & _POS_IGNORE) != _POS_IGNORE:
            alt = float(msg.alt)
            if frame in _GLOBAL_FRAMES_RELATIVE:
                alt += self.geo.geodetic(self.autopilot.home_enu_m)[2]
            elif frame not in _GLOBAL_FRAMES_AMSL:
                error = f"coordinate frame {frame} unsupported"
            if not math.isfinite(alt):
                error = error or "a used field is not finite"
            position = self.geo.world_from_geodetic(msg.lat_int * 1e-7, msg.lon_int * 1e-7, alt)
            position = np.where(np.array([mask & 1, mask & 1, mask & 4]) != 0, math.nan,
                                position)
        vel = (msg.vx, msg.vy, msg.vz)
        acc = (msg.afx, msg.afy, msg.afz)
        if not (_used_finite(vel, mask, 3) and _used_finite(acc, mask, 6)):
            error = error or "a used field is not finite"
        yaw = math.nan if mask & _YAW_IGNORE else yaw_ned_to_enu(float(msg.yaw))
        rate = math.nan if mask & _YAW_RATE_IGNORE else -float(msg.yaw_rate)
        self.stats.setpoints += 1
        self.autopilot.on_position_target(
            PositionTarget(position, ned_to_enu(_masked(vel, mask, 3)),
                           ned_to_enu(_masked(acc, mask, 6)), yaw, rate, error), self._clock())

    def _on_attitude_target(self, link: MavlinkLink, msg: Any, addr: tuple[str, int]) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        mask = int(msg.type_mask)
        error = None
        quat = None
        rates = None
        if not mask & _ATT_ATTITUDE_IGNORE:
            q = np.array(msg.q, dtype=float)
            if np.all(np.isfinite(q)) and float(np.linalg.norm(q)) > 0.5:
                quat = quat_ned_frd_to_enu_flu(q / np.linalg.norm(q))
            else:
                error = "attitude quaternion is not a finite unit quaternion"
        elif not (mask & _ATT_ROLL_RATE_IGNORE or mask & _ATT_PITCH_RATE_IGNORE):
            frd = [msg.body_roll_rate, msg.body_pitch_rate,
                   0.0 if mask & _ATT_YAW_RATE_IGNORE else msg.body_yaw_rate]
            rates = rates_flu_to_frd(frd) if all(math.isfinite(v) for v in frd) else None
            if rates is None:
                error = "body rates are not finite"
        else:
            error = "neither attitude nor body rates are set"
        thrust = 0.0 if mask & _ATT_THROTTLE_IGNORE else float(msg.thrust)
        yaw_rate = math.nan
        if quat is not None and not mask & _ATT_YAW_RATE_IGNORE:
            yaw_rate = -float(msg.body_yaw_rate)
        self.stats.setpoints += 1
        self.autopilot.on_attitude_target(
            AttitudeTarget(quat, rates, thrust, yaw_rate, error), self._clock())

    def _on_manual_control(self, link: MavlinkLink, msg: Any, addr: tuple[str, int]) -> None:
        if not self._for_us(msg.target):
            return

        def axis(v: int, centre: float = 0.0, half: float = 1000.0) -> float:
            return 0.0 if v == _INT16_MAX else (float(v) - centre) / half

        self.autopilot.on_manual_control(
            ManualInput(forward=axis(msg.x), left=-axis(msg.y), up=axis(msg.z, 500.0, 500.0),
                        yaw_ccw=-axis(msg.r)), self._clock())

    # parameters -------------------------------------------------------------------------------

    def _param_value(self, name: str) -> Any:
        params = self.autopilot.params
        d = params.definition(name)
        value = params.get(name)
        if d.type is ParamType.INT32:
            # PX4 encodes integers bytewise into the float field
            wire = struct.unpack("<f", struct.pack("<i", int(value)))[0]
        else:
            wire = float(value)
        return mavlink2.MAVLink_param_value_message(name.encode("ascii"), wire, int(d.type),
                                                    len(params), params.index(name))

    def _on_param_request_list(self, link: MavlinkLink, msg: Any, addr: tuple[str, int]
                               ) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        for name in self.autopilot.params.names:
            link.send(self._param_value(name), addr)

    def _on_param_request_read(self, link: MavlinkLink, msg: Any, addr: tuple[str, int]
                               ) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        params = self.autopilot.params
        index = int(msg.param_index)
        if index >= 0:
            if index >= len(params):
                return
            name = params.names[index]
        else:
            name = _text(msg.param_id)
            if name not in params:
                return
        link.send(self._param_value(name), addr)

    def _on_param_set(self, link: MavlinkLink, msg: Any, addr: tuple[str, int]) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        params = self.autopilot.params
        name = _text(msg.param_id)
        if name not in params:
            return  # PX4 does not answer for a parameter it does not have
        raw = float(msg.param_value)
        value: float = raw
        if params.definition(name).type is ParamType.INT32:
            value = _decode_int_param(raw, int(msg.param_type))
        outcome = params.set(name, value)
        if not outcome.accepted and outcome.reason:
            self.say(StatusText(Severity.WARNING, f"Param not set: {outcome.reason}"))
        if outcome.accepted:
            self.broadcast(self._param_value(name))
        else:
            link.send(self._param_value(name), addr)

    # missions (an empty plan: enough for ground stations to finish connecting) --------------

    def _on_mission_request_list(self, link: MavlinkLink, msg: Any, addr: tuple[str, int]
                                 ) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        link.send(mavlink2.MAVLink_mission_count_message(
            msg.get_srcSystem(), msg.get_srcComponent(), 0, int(msg.mission_type)), addr)

    def _mission_ack(self, link: MavlinkLink, msg: Any, addr: tuple[str, int], result: int
                     ) -> None:
        link.send(mavlink2.MAVLink_mission_ack_message(
            msg.get_srcSystem(), msg.get_srcComponent(), result,
            int(getattr(msg, "mission_type", 0))), addr)

    def _on_mission_count(self, link: MavlinkLink, msg: Any, addr: tuple[str, int]) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        if int(msg.count) == 0:
            self._mission_ack(link, msg, addr, mavlink2.MAV_MISSION_ACCEPTED)
        else:
            self.say(StatusText(Severity.WARNING, "Missions are not supported by the SITL"))
            self._mission_ack(link, msg, addr, mavlink2.MAV_MISSION_UNSUPPORTED)

    def _on_mission_clear_all(self, link: MavlinkLink, msg: Any, addr: tuple[str, int]
                              ) -> None:
        if self._for_us(msg.target_system, msg.target_component):
            self._mission_ack(link, msg, addr, mavlink2.MAV_MISSION_ACCEPTED)

    def _on_mission_request(self, link: MavlinkLink, msg: Any, addr: tuple[str, int]) -> None:
        if self._for_us(msg.target_system, msg.target_component):
            self._mission_ack(link, msg, addr, mavlink2.MAV_MISSION_INVALID_SEQUENCE)

    # time -------------------------------------------------------------------------------------

    def _on_timesync(self, link: MavlinkLink, msg: Any, addr: tuple[str, int]) -> None:
        if int(msg.tc1) == 0:
            now_ns = max(1, int(self._clock() * 1e9))  # tc1 = 0 would read as a request
            link.send(mavlink2.MAVLink_timesync_message(now_ns, int(msg.ts1)), addr)

    def _on_ping(self, link: MavlinkLink, msg: Any, addr: tuple[str, int]) -> None:
        if msg.target_system == 0 and msg.target_component == 0:
            link.send(mavlink2.MAVLink_ping_message(int(msg.time_usec), int(msg.seq),
                                                    msg.get_srcSystem(), msg.get_srcComponent()),
                      addr)


def _decode_int_param(raw: float, param_type: int) -> float:
    """An INT32 parameter's value from PARAM_SET's float field: bytewise (PX4, MAVSDK, QGC)
    unless the float already holds a whole number (a client that casts, like MAVProxy's
    ``param set`` on some set-ups); a bytewise-encoded small integer is a denormal float, so the
    two cannot be confused for values below 2^23."""
    if math.isfinite(raw) and raw == round(raw) and (raw == 0.0 or abs(raw) >= 1.0):
        return raw
    if param_type in (mavlink2.MAV_PARAM_TYPE_INT32, mavlink2.MAV_PARAM_TYPE_UINT32,
                      mavlink2.MAV_PARAM_TYPE_INT16, mavlink2.MAV_PARAM_TYPE_UINT16,
                      mavlink2.MAV_PARAM_TYPE_INT8, mavlink2.MAV_PARAM_TYPE_UINT8):
        return float(struct.unpack("<i", struct.pack("<f", raw))[0])
    return raw


def _clip_i16(value: float) -> int:
    return int(min(max(round(value), -32768), 32767))
