"""The link's public value types: :class:`LinkParams`, :class:`VehicleStatus`,
:class:`LinkEvent`, :class:`LinkStats`."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from tacflight.params import check_positive


@dataclass(frozen=True)
class LinkParams:
    """Tuning of :class:`VehicleLink` (defaults suit PX4 and ArduPilot; the daemon's config
    sets the ids).

    Vehicle-side durations are vehicle seconds (they scale with ``time_scale``); network
    waits are local seconds.
    """

    system_id: int = 1
    """Our MAVLink system id (a companion shares the vehicle's). 1-255. Default 1."""
    component_id: int = 191
    """Our component id: MAV_COMP_ID_ONBOARD_COMPUTER. 1-255. Default 191."""
    time_scale: float = 1.0
    """Vehicle seconds per local second (a sped-up SITL's speed-up). > 0. Default 1."""
    max_state_age_s: float = 0.5
    """:meth:`VehicleLink.state` gives ``None`` once the latest state was received longer ago
    than this [vehicle s]. > 0. Default 0.5."""
    heartbeat_timeout_s: float = 3.0
    """Disconnected after this long without a vehicle heartbeat [vehicle s]. Default 3."""
    command_timeout_s: float = 1.0
    """Wait for one COMMAND_ACK [local s]. > 0. Default 1."""
    command_retries: int = 3
    """Tries of a command before giving up. >= 1. Default 3."""
    confirm_timeout_s: float = 3.0
    """Wait for the heartbeat to show a commanded mode or arming state [vehicle s].
    Default 3."""
    pose_buffer_s: float = 3.0
    """States kept for :meth:`VehicleLink.pose_at` [vehicle s]. >= 2. Default 3."""
    max_extrapolation_s: float = 0.1
    """:meth:`VehicleLink.pose_at` extrapolates at most this far past the newest state
    [vehicle s]. >= 0. Default 0.1."""
    odometry_fresh_s: float = 0.2
    """ODOMETRY is preferred while the last one is younger than this [vehicle s]. Default
    0.2."""
    timesync_interval_s: float = 1.0
    """Period of our TIMESYNC requests [local s]. > 0. Default 1."""
    heartbeat_interval_s: float = 1.0
    """Period of our HEARTBEAT [vehicle s]. > 0. Default 1."""
    reconnect_min_s: float = 0.2
    """First back-off of a TCP / serial reconnection [local s]. > 0. Default 0.2."""
    reconnect_max_s: float = 5.0
    """Longest back-off [local s]. >= reconnect_min_s. Default 5."""
    origin_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Where the vehicle's local NED origin lies in our ENU frame [m] (added to every
    position received, subtracted from every position sent). Default (0, 0, 0)."""
    event_queue_size: int = 256
    """Capacity of each :meth:`VehicleLink.subscribe` queue (the oldest event is dropped
    when full). >= 1. Default 256."""

    def __post_init__(self) -> None:
        p = "mavlink"
        for name in ("system_id", "component_id"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 255:
                raise ValueError(f"{p}.{name} must be an integer in [1, 255], got {value!r}")
        for name in ("time_scale", "max_state_age_s", "heartbeat_timeout_s",
                     "command_timeout_s", "confirm_timeout_s", "odometry_fresh_s",
                     "timesync_interval_s", "heartbeat_interval_s", "reconnect_min_s"):
            check_positive(f"{p}.{name}", getattr(self, name))
        if not (isinstance(self.command_retries, int) and self.command_retries >= 1):
            raise ValueError(f"{p}.command_retries must be an integer >= 1, got "
                             f"{self.command_retries!r}")
        if not (math.isfinite(self.pose_buffer_s) and self.pose_buffer_s >= 2.0):
            raise ValueError(f"{p}.pose_buffer_s must be >= 2, got {self.pose_buffer_s!r}")
        if not (math.isfinite(self.max_extrapolation_s) and self.max_extrapolation_s >= 0):
            raise ValueError(f"{p}.max_extrapolation_s must be >= 0, got "
                             f"{self.max_extrapolation_s!r}")
        if not (math.isfinite(self.reconnect_max_s)
                and self.reconnect_max_s >= self.reconnect_min_s):
            raise ValueError(f"{p}.reconnect_max_s must be >= reconnect_min_s, got "
                             f"{self.reconnect_max_s!r}")
        if len(self.origin_enu_m) != 3 or not all(math.isfinite(v) for v in self.origin_enu_m):
            raise ValueError(f"{p}.origin_enu_m must be 3 finite numbers, got "
                             f"{self.origin_enu_m!r}")
        if not (isinstance(self.event_queue_size, int) and self.event_queue_size >= 1):
            raise ValueError(f"{p}.event_queue_size must be an integer >= 1, got "
                             f"{self.event_queue_size!r}")


@dataclass(frozen=True)
class VehicleStatus:
    """The vehicle's latest heartbeat, decoded.

    ``system_id``, ``component_id``: the vehicle's. ``autopilot``: ``"px4"`` or
    ``"ardupilot"``. ``vehicle_type``: MAV_TYPE (2 quadrotor, ...). ``armed``. ``mode``:
    upper-case mode name (PX4: OFFBOARD, HOLD, LAND, POSCTL, TAKEOFF, RTL, ...; ArduPilot:
    GUIDED, LOITER, LAND, BRAKE, ...). ``base_mode``, ``custom_mode``: as sent.
    ``system_status``: MAV_STATE (3 STANDBY, 4 ACTIVE, 5 CRITICAL, ...). ``landed_state``:
    MAV_LANDED_STATE (0 undefined, 1 on ground, 2 in air, 3 taking off, 4 landing) from
    EXTENDED_SYS_STATE when it is fresh, else inferred (``landed_state_inferred``): on the
    ground while disarmed; armed, in the air once 0.3 m above where it was disarmed.
    ``failsafe``: system_status CRITICAL or EMERGENCY. ``external_control``: in the mode that
    flies our setpoints (OFFBOARD / GUIDED). ``received_local_s``: when it came [local s].
    """

    system_id: int
    component_id: int
    autopilot: str
    vehicle_type: int
    armed: bool
    mode: str
    base_mode: int
    custom_mode: int
    system_status: int
    landed_state: int
    landed_state_inferred: bool
    failsafe: bool
    external_control: bool
    received_local_s: float


@dataclass(frozen=True)
class LinkEvent:
    """Something the daemon may want to log or react to.

    ``kind``: ``"statustext"`` (``severity`` MAV_SEVERITY 0 emergency .. 7 debug, ``text``),
    ``"connected"``, ``"disconnected"`` (the vehicle's heartbeat came / timed out),
    ``"mode"`` (``text`` the new mode), ``"armed"``, ``"disarmed"``, ``"link_up"``,
    ``"link_down"`` (the transport), ``"reboot"`` (the vehicle's clock went back),
    ``"streams"`` (the stream requests were answered; ``text`` summarises). ``time_local_s``:
    when [local s].
    """

    kind: str
    text: str
    time_local_s: float
    severity: int | None = None


@dataclass
class LinkStats:
    """Counters of a :class:`VehicleLink` (:meth:`as_dict` for telemetry)."""

    received: int = 0
    """Messages accepted (parsed, verified, not ours)."""
    bad_data: int = 0
    """Garbage and packets with a bad CRC or length (pymavlink's BAD_DATA)."""
    malformed: int = 0
    """Inputs the codec choked on, and truncated datagrams."""
    unknown: int = 0
    """Packets of message ids the codec does not know."""
    rejected_signature: int = 0
    """Packets that failed the signing check (unsigned, wrong key, replayed)."""
    ignored_other_system: int = 0
    """Messages from systems other than the vehicle, or before it was found."""
    other_heartbeats: int = 0
    """Heartbeats of ground stations, companions, other components."""
    heartbeats: int = 0
    """Vehicle heartbeats."""
    states: int = 0
    """Vehicle states built."""
    rejected_state: int = 0
    """State messages with non-finite values or a non-unit quaternion."""
    out_of_order: int = 0
    """State messages not newer than the latest state."""
    handler_errors: int = 0
    """Messages whose handling raised (logged)."""
    sent: int = 0
    """Packets sent."""
    send_errors: int = 0
    """Packets that could not be packed or sent (no peer, link down, full buffer)."""
    setpoints: int = 0
    """Setpoints sent."""
    dropped_setpoints: int = 0
    """Setpoints not sent: no vehicle yet, or a non-finite field."""
    commands: int = 0
    """COMMAND_LONGs sent (retries included)."""
    command_timeouts: int = 0
    """Commands that got no COMMAND_ACK after every try."""
    stream_requests: int = 0
    """Rounds of SET_MESSAGE_INTERVAL requests."""
    timesync_samples: int = 0
    """TIMESYNC replies kept as round-trip samples."""
    timesync_answered: int = 0
    """The vehicle's TIMESYNC requests we answered."""
    statustexts: int = 0
    """STATUSTEXTs received (after reassembly)."""
    events_dropped: int = 0
    """Events dropped from full subscriber queues."""
    reconnects: int = 0
    """Transport reconnections (TCP, serial)."""
    heartbeat_losses: int = 0
    """Times the vehicle's heartbeat timed out."""
    reboots: int = 0
    """Vehicle reboots seen (its clock went back)."""

    def as_dict(self) -> dict[str, int]:
        """The counters by name."""
        return asdict(self)
