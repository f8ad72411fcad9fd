"""The daemon's link to the flight controller: :class:`VehicleLink`.

One asyncio object per flight controller. Bytes come from a transport (UDP, TCP, serial:
:mod:`~tacflight.service.mavlink.transport`), are parsed with pymavlink's codec
(:class:`~tacflight.service.mavlink.codec.PacketParser`, never ``recv_match``), checked for a
signature when a key is set, and acted on; nothing here blocks the event loop.

* **Discovery.** The vehicle is the first system whose component 1 sends a HEARTBEAT with
  autopilot PX4 (12) or ArduPilot (3) (ground-station and companion heartbeats are ignored);
  its dialect (:mod:`~tacflight.service.mavlink.dialects`) follows. ``connected`` while its
  heartbeat is younger than ``heartbeat_timeout_s`` vehicle seconds. For ``udpin`` we answer
  the address the vehicle's packets come from.
* **Streams.** On the first heartbeat, after every reconnection of the transport, after the
  heartbeat was lost and came back, and after a vehicle reboot, every stream the dialect needs
  is requested with SET_MESSAGE_INTERVAL (ArduPilot sends only HEARTBEAT and TIMESYNC to a new
  link).
* **State.** :class:`~tacflight.service.mavlink.model.VehicleModel` builds the state (ENU /
  FLU, on the vehicle clock) from ODOMETRY or LOCAL_POSITION_NED + ATTITUDE_QUATERNION,
  rejects non-finite input, and keeps the last ``pose_buffer_s`` for
  :meth:`VehicleLink.pose_at`; :meth:`VehicleLink.state` is ``None`` once the latest state is
  older than ``max_state_age_s``.
* **Time.** TIMESYNC requests at ``timesync_interval_s`` (a few quickly after discovery);
  the vehicle's own TIMESYNC requests are answered.
  :mod:`~tacflight.service.mavlink.timesync` turns the replies into the vehicle clock.
* **Commands.** COMMAND_LONG addressed to the vehicle; an answer counts only as a
  COMMAND_ACK from the vehicle addressed to us (or to everyone); ``command_retries`` tries of
  ``command_timeout_s`` each (the confirmation field counts them). One command of each id is
  in flight at a time.
* **Out.** Our HEARTBEAT once a vehicle second (MAV_TYPE_ONBOARD_CONTROLLER, autopilot
  INVALID); with a key every packet is signed, and only packets that verify are accepted
  (none unsigned, not even heartbeats).
* **Events.** :meth:`VehicleLink.subscribe` gives a bounded queue of :class:`LinkEvent`
  (STATUSTEXT, connected / disconnected, mode and arming changes, transport reconnections,
  vehicle reboots); STATUSTEXTs are also logged at their severity.

Times: "local" is the link's ``clock`` (default ``time.monotonic``), "vehicle" the flight
controller's (seconds since boot); ``time_scale`` is vehicle seconds per local second.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from tacflight.messages import Pose, Setpoint, VehicleState
from tacflight.service.frames import enu_to_ned, yaw_enu_to_ned
from tacflight.service.mavlink import dialects as d
from tacflight.service.mavlink.codec import BAD_DATA_ID, UNKNOWN_ID, PacketParser, mavlink2
from tacflight.service.mavlink.dialects import Dialect, Readiness
from tacflight.service.mavlink.model import VehicleModel
from tacflight.service.mavlink.transport import Transport, make_transport
from tacflight.service.mavlink.types import LinkEvent, LinkParams, LinkStats, VehicleStatus
from tacflight.service.mavlink.urls import DEFAULT_URL, LinkUrl, parse_link_url
from tacflight.service.signing import SignatureVerifier, next_signing_timestamp

log = logging.getLogger("tacflight.service.mavlink")
vehicle_log = logging.getLogger("tacflight.service.mavlink.vehicle")
"""STATUSTEXTs of the vehicle are logged here, at their severity."""

MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_IN_PROGRESS = 5
MAV_FRAME_LOCAL_NED = 1
FORCE_ARM_MAGIC = 21196
_CLOSED = -1
"""The "result" of a command still waiting when the link closes."""

MAV_RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED",
                    4: "FAILED", 5: "IN_PROGRESS", 6: "CANCELLED"}


def _result_name(result: int | None) -> str:
    return "no answer" if result is None else MAV_RESULT_NAMES.get(result, str(result))


def _severity_level(severity: int) -> int:
    """The logging level of a MAV_SEVERITY."""
    if severity <= 3:
        return logging.ERROR
    if severity == 4:
        return logging.WARNING
    if severity <= 6:
        return logging.INFO
    return logging.DEBUG


@dataclass
class _TextAssembly:
    severity: int
    parts: dict[int, str] = field(default_factory=dict)
    started: float = 0.0


class VehicleLink:
    """The MAVLink link to one flight controller (module docstring).

    ``url``: where (:func:`~tacflight.service.mavlink.urls.parse_link_url`; default
    ``udpin://127.0.0.1:14540``). ``system_id``, ``component_id``, ``time_scale``,
    ``max_state_age_s``: override the same fields of ``params`` (:class:`LinkParams`).
    ``signing_key``: 32-byte MAVLink 2 key (sign everything, accept only verified packets),
    or ``None``. ``clock``: local time [s], monotonic.

    ``await open()`` (UDP binds at once, ``OSError`` if the port is taken; TCP and serial
    connect in the background and keep reconnecting), ``await close()``; or ``async with``.
    """

    def __init__(self, url: str = DEFAULT_URL, *, system_id: int | None = None,
                 component_id: int | None = None, signing_key: bytes | None = None,
                 clock: Callable[[], float] = time.monotonic, time_scale: float | None = None,
                 max_state_age_s: float | None = None, params: LinkParams | None = None
                 ) -> None:
        overrides: dict[str, Any] = {k: v for k, v in (("system_id", system_id),
                                       ("component_id", component_id),
                                       ("time_scale", time_scale),
                                       ("max_state_age_s", max_state_age_s)) if v is not None}
        self.params = replace(params or LinkParams(), **overrides)
        self.url: LinkUrl = parse_link_url(url)
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError(f"mavlink.signing_key must be 32 bytes, got {len(signing_key)}")
        self._key = None if signing_key is None else bytes(signing_key)
        self._clock = clock
        self._scale = self.params.time_scale
        self._origin = np.asarray(self.params.origin_enu_m, dtype=float)
        self.stats = LinkStats()
        self._verifier = (None if self._key is None
                          else SignatureVerifier(self._key, unsigned_allowed=frozenset()))
        self._encoder = mavlink2.MAVLink(None, self.params.system_id, self.params.component_id)
        if self._key is not None:
            self._encoder.signing.secret_key = self._key
            self._encoder.signing.sign_outgoing = True
            self._encoder.signing.link_id = 0
        self._parser = PacketParser(datagram=self.url.is_datagram)
        self._transport: Transport | None = None
        self._tasks: list[asyncio.Task[Any]] = []
        self._stream_task: asyncio.Task[None] | None = None
        self._opened = False
        self.model = VehicleModel(self.params, self.stats)
        """What is known of the vehicle (:class:`~tacflight.service.mavlink.model.VehicleModel`)."""
        self.timesync = self.model.timesync
        """The vehicle-clock estimator (:class:`~tacflight.service.mavlink.timesync.TimeSync`)."""
        self._streams_due = True
        self.stream_results: dict[int, int | None] = {}
        """MAV_RESULT of the last SET_MESSAGE_INTERVAL per message id (None: no answer)."""
        self._timesync_burst = 0
        # commands, events, waiters
        self._pending: dict[int, asyncio.Future[int]] = {}
        self._command_locks: dict[int, asyncio.Lock] = {}
        self._subscribers: list[asyncio.Queue[LinkEvent]] = []
        self._texts: dict[int, _TextAssembly] = {}
        self._updated: asyncio.Event | None = None
        self._own_heartbeat = mavlink2.MAVLink_heartbeat_message(
            d.MAV_TYPE_ONBOARD_CONTROLLER, d.MAV_AUTOPILOT_INVALID, 0, 0, d.MAV_STATE_ACTIVE, 3)

    # ----------------------------------------------------------------------------------------
    # Life cycle
    # ----------------------------------------------------------------------------------------

    async def open(self) -> None:
        """Open the transport and start the background tasks (heartbeat, time sync,
        monitor). ``OSError`` if a UDP port cannot be bound."""
        if self._opened:
            return
        self._updated = asyncio.Event()
        self._transport = make_transport(self.url, self, backoff_min_s=self.params.reconnect_min_s,
                                         backoff_max_s=self.params.reconnect_max_s)
        await self._transport.start()
        self._opened = True
        loop = asyncio.get_running_loop()
        self._tasks = [loop.create_task(self._heartbeat_loop(), name="mavlink-heartbeat"),
                       loop.create_task(self._timesync_loop(), name="mavlink-timesync"),
                       loop.create_task(self._monitor_loop(), name="mavlink-monitor")]
        log.info("MAVLink link %s open (we are %d/%d%s)", self.url, self.params.system_id,
                 self.params.component_id, ", signing" if self._key else "")

    async def close(self) -> None:
        """Stop the tasks, fail pending commands, close the transport."""
        if not self._opened:
            return
        self._opened = False
        tasks = list(self._tasks)
        if self._stream_task is not None:
            tasks.append(self._stream_task)
            self._stream_task = None
        self._tasks = []
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        for fut in self._pending.values():
            if not fut.done():
                fut.set_result(_CLOSED)
        self._pending.clear()
        if self._transport is not None:
            await self._transport.stop()
        log.info("MAVLink link %s closed", self.url)

    async def __aenter__(self) -> VehicleLink:
        await self.open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    @property
    def link_up(self) -> bool:
        """Whether the transport is up (UDP: bound; TCP, serial: connected)."""
        return self._transport is not None and self._transport.up

    @property
    def local_address(self) -> tuple[str, int] | None:
        """Our bound (host, port) for UDP and TCP, once open (useful with ``udpin://...:0``)."""
        return None if self._transport is None else self._transport.local_address

    # ----------------------------------------------------------------------------------------
    # What we know
    # ----------------------------------------------------------------------------------------

    @property
    def dialect(self) -> Dialect | None:
        """The vehicle's :class:`~tacflight.service.mavlink.dialects.Dialect`, once found."""
        return self.model.dialect

    @property
    def autopilot(self) -> str | None:
        """``"px4"``, ``"ardupilot"`` or ``None`` before the first vehicle heartbeat."""
        return None if self.model.dialect is None else self.model.dialect.name

    @property
    def vehicle_id(self) -> tuple[int, int] | None:
        """The vehicle's (system id, component id), once found."""
        return self.model.vehicle

    @property
    def connected(self) -> bool:
        """Whether the vehicle's heartbeat is younger than ``heartbeat_timeout_s`` vehicle
        seconds (3)."""
        return self.model.connected(self._clock())

    @property
    def heartbeat(self) -> VehicleStatus | None:
        """The latest vehicle heartbeat, decoded (:class:`VehicleStatus`: armed, mode name,
        system_status, landed_state, ...), or ``None``."""
        return self.model.status(self._clock())

    @property
    def home_amsl_m(self) -> float | None:
        """Home altitude AMSL [m] from HOME_POSITION, once received."""
        return self.model.home_amsl_m

    @property
    def home_enu_m(self) -> np.ndarray | None:
        """Home (3,) in our ENU frame [m] from HOME_POSITION, once received."""
        return self.model.home_enu_m

    def readiness(self, now_local_s: float | None = None) -> Readiness:
        """What the ready-to-arm rule looks at now."""
        return self.model.readiness(self._clock() if now_local_s is None else now_local_s)

    @property
    def not_ready_reason(self) -> str | None:
        """Why the vehicle may not be armed now (``None``: it may)."""
        return self.model.not_ready_reason(self._clock())

    @property
    def ready_to_arm(self) -> bool:
        """Whether the vehicle may be armed now: PX4: heartbeat, a fresh local position, a
        valid state, STANDBY, no failsafe; ArduPilot: EKF_STATUS_REPORT good (attitude,
        horizontal velocity, relative horizontal and absolute vertical position; no constant
        position mode) and LOCAL_POSITION_NED flowing, STANDBY. Both: SYS_STATUS' pre-arm bit
        if reported."""
        return self.not_ready_reason is None

    def state(self, now_local_s: float | None = None) -> VehicleState | None:
        """The latest vehicle state (ENU / FLU, ``time_s`` on the vehicle clock [s since
        boot]), or ``None`` if there is none or it was received more than
        ``max_state_age_s`` vehicle seconds before ``now_local_s`` (default: now).
        Non-finite input never becomes a state (it is counted in ``stats.rejected_state``)."""
        return self.model.state(self._clock() if now_local_s is None else now_local_s)

    def pose_at(self, t_vehicle_s: float) -> Pose | None:
        """The pose at vehicle time ``t_vehicle_s`` [s since boot] interpolated from the
        recent states (``pose_buffer_s``, 3 s; linear position, slerp attitude), extrapolated
        at most ``max_extrapolation_s`` (0.1 s) past the newest; ``None`` outside, or across a
        gap of more than 0.5 s in the states."""
        return self.model.pose_at(t_vehicle_s)

    def state_at(self, t_vehicle_s: float) -> VehicleState | None:
        """The whole state at vehicle time ``t_vehicle_s`` (as :meth:`pose_at`)."""
        return self.model.state_at(t_vehicle_s)

    def vehicle_time_s(self, now_local_s: float | None = None) -> float | None:
        """The vehicle's clock at ``now_local_s`` (default now) [s since boot]: TIMESYNC
        (shortest recent round trip), else message stamps; ``None`` before anything came."""
        now = self._clock() if now_local_s is None else now_local_s
        return self.timesync.vehicle_time(now)

    # ----------------------------------------------------------------------------------------
    # Waiting and events
    # ----------------------------------------------------------------------------------------

    def _notify(self) -> None:
        ev = self._updated
        if ev is not None:
            self._updated = asyncio.Event()
            ev.set()

    async def wait_until(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Wait until ``predicate()`` holds (checked on every message and every 0.1 s) or
        ``timeout_s`` local seconds pass; returns whether it held."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while True:
            if predicate():
                return True
            remaining = deadline - loop.time()
            if remaining <= 0:
                return False
            ev = self._updated
            if ev is None:
                await asyncio.sleep(min(remaining, 0.1))
                continue
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(ev.wait(), min(remaining, 0.1))

    async def wait_connected(self, timeout_s: float) -> bool:
        """Wait for the vehicle's heartbeat [local s]; returns :attr:`connected`."""
        return await self.wait_until(lambda: self.connected, timeout_s)

    def subscribe(self, maxsize: int | None = None) -> asyncio.Queue[LinkEvent]:
        """A new queue that receives every :class:`LinkEvent` from now on (bounded: when
        full the oldest is dropped and counted)."""
        q: asyncio.Queue[LinkEvent] = asyncio.Queue(maxsize or self.params.event_queue_size)
        self._subscribers.append(q)
        return q

    def unsubscribe(self, queue: asyncio.Queue[LinkEvent]) -> None:
        """Stop feeding ``queue``."""
        with contextlib.suppress(ValueError):
            self._subscribers.remove(queue)

    def _emit(self, kind: str, text: str = "", severity: int | None = None) -> None:
        event = LinkEvent(kind, text, self._clock(), severity)
        for q in self._subscribers:
            if q.full():
                with contextlib.suppress(asyncio.QueueEmpty):
                    q.get_nowait()
                self.stats.events_dropped += 1
            q.put_nowait(event)

    # ----------------------------------------------------------------------------------------
    # Sending
    # ----------------------------------------------------------------------------------------

    def send_message(self, msg: Any) -> bool:
        """Pack ``msg`` (a pymavlink message) as our next MAVLink 2 packet (signed with a
        key) and send it; ``False`` if it could not be packed or sent."""
        if self._transport is None:
            self.stats.send_errors += 1
            return False
        enc = self._encoder
        try:
            if enc.signing.sign_outgoing:
                enc.signing.timestamp = next_signing_timestamp(enc.signing.timestamp)
            buf = msg.pack(enc)
        except Exception:  # an unpackable message (a value out of its field's range)
            self.stats.send_errors += 1
            log.exception("cannot pack %s", msg.get_type())
            return False
        enc.seq = (enc.seq + 1) % 256
        if self._transport.send(bytes(buf)):
            self.stats.sent += 1
            return True
        self.stats.send_errors += 1
        return False

    def _target(self) -> tuple[int, int] | None:
        return self.model.vehicle

    def _time_boot_ms(self) -> int:
        t = self.vehicle_time_s()
        return 0 if t is None or t < 0 else int(t * 1000.0) & 0xFFFFFFFF

    def send_setpoint(self, sp: Setpoint) -> bool:
        """Send SET_POSITION_TARGET_LOCAL_NED (frame LOCAL_NED) with ``sp``'s position,
        velocity, acceleration and yaw (and yaw rate on ArduPilot), converted ENU -> NED,
        addressed to the vehicle, ``time_boot_ms`` our estimate of its clock. Type mask:
        0x800 (PX4: yaw rate ignored), 0 on ArduPilot when the yaw rate is finite. Not sent
        (``False``, counted) before the vehicle is found or if a used field is not finite."""
        target, dialect = self._target(), self.model.dialect
        try:
            p = np.asarray(sp.position_enu_m, dtype=float).reshape(3) - self._origin
            v = np.asarray(sp.vel_enu_m_s, dtype=float).reshape(3)
            a = np.asarray(sp.acc_enu_m_s2, dtype=float).reshape(3)
            yaw = float(sp.yaw_rad)
            rate = float(sp.yaw_rate_rad_s)
        except (TypeError, ValueError):
            self.stats.dropped_setpoints += 1
            return False
        if target is None or dialect is None or not (
                np.all(np.isfinite(p)) and np.all(np.isfinite(v)) and np.all(np.isfinite(a))
                and math.isfinite(yaw)):
            self.stats.dropped_setpoints += 1
            return False
        with_rate = math.isfinite(rate)
        mask = dialect.setpoint_mask(with_rate)
        msg = mavlink2.MAVLink_set_position_target_local_ned_message(
            self._time_boot_ms(), target[0], target[1], MAV_FRAME_LOCAL_NED, mask,
            *enu_to_ned(p), *enu_to_ned(v), *enu_to_ned(a), yaw_enu_to_ned(yaw),
            -rate if with_rate and not mask & d.YAW_RATE_IGNORE else 0.0)
        ok = self.send_message(msg)
        if ok:
            self.stats.setpoints += 1
        return ok

    def send_hold(self, position_enu_m: np.ndarray | Iterable[float], yaw_rad: float) -> bool:
        """Send a position + yaw setpoint (type_mask 0x9F8, valid for PX4 and ArduPilot):
        hold at ``position_enu_m`` (3,) [m, our ENU] facing ``yaw_rad`` [rad, ENU]. As
        :meth:`send_setpoint` for what is not sent."""
        target = self._target()
        p = np.asarray(list(position_enu_m), dtype=float)
        if target is None or p.shape != (3,) or not np.all(np.isfinite(p)) or \
                not math.isfinite(yaw_rad):
            self.stats.dropped_setpoints += 1
            return False
        msg = mavlink2.MAVLink_set_position_target_local_ned_message(
            self._time_boot_ms(), target[0], target[1], MAV_FRAME_LOCAL_NED, d.MASK_POS_YAW,
            *enu_to_ned(p - self._origin), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            yaw_enu_to_ned(yaw_rad), 0.0)
        ok = self.send_message(msg)
        if ok:
            self.stats.setpoints += 1
        return ok

    # commands ---------------------------------------------------------------------------------

    async def command(self, command: int, params: Iterable[float] = (), *,
                      timeout_s: float | None = None, retries: int | None = None
                      ) -> int | None:
        """Send COMMAND_LONG ``command`` with ``params`` (up to 7; the rest 0) to the vehicle
        and return the MAV_RESULT of its COMMAND_ACK, or ``None`` without an answer after
        ``retries`` tries (default ``command_retries``) of ``timeout_s`` local seconds
        (default ``command_timeout_s``; IN_PROGRESS extends the wait tenfold)."""
        target = self._target()
        if target is None or not self._opened:
            return None
        p = [float(v) for v in params][:7]
        p += [0.0] * (7 - len(p))
        timeout = self.params.command_timeout_s if timeout_s is None else timeout_s
        tries = self.params.command_retries if retries is None else max(1, retries)
        lock = self._command_locks.setdefault(command, asyncio.Lock())
        loop = asyncio.get_running_loop()
        async with lock:
            for attempt in range(tries):
                fut: asyncio.Future[int] = loop.create_future()
                self._pending[command] = fut
                self.stats.commands += 1
                self.send_message(mavlink2.MAVLink_command_long_message(
                    target[0], target[1], command, min(attempt, 255), *p))
                wait = timeout
                try:
                    while True:
                        try:
                            result = await asyncio.wait_for(asyncio.shield(fut), wait)
                        except TimeoutError:
                            result = None
                            break
                        if result != MAV_RESULT_IN_PROGRESS:
                            break
                        fut = loop.create_future()
                        self._pending[command] = fut
                        wait = 10.0 * timeout
                finally:
                    if self._pending.get(command) is fut:
                        del self._pending[command]
                if result == _CLOSED or not self._opened:
                    return None
                if result is not None:
                    return result
            self.stats.command_timeouts += 1
            log.warning("command %d: no COMMAND_ACK after %d tries", command, tries)
            return None

    def _confirm_timeout(self) -> float:
        return max(self.params.confirm_timeout_s / self._scale, 2.0 * self.params.command_timeout_s)

    async def set_mode(self, name: str) -> bool:
        """Switch to mode ``name`` (:mod:`~tacflight.service.mavlink.dialects`: "offboard" /
        "guided" fly our setpoints on either autopilot, "hold", "land", "rtl", or any mode
        of the autopilot) with DO_SET_MODE and wait for the heartbeat to show it; tries
        ``command_retries`` times (TEMPORARILY_REJECTED and no answer are retried; DENIED,
        UNSUPPORTED and FAILED are not). ``ValueError`` for a mode the autopilot does not
        have; ``False`` without a vehicle."""
        dialect = self.model.dialect
        if dialect is None:
            return False
        request = dialect.resolve_mode(name)
        for attempt in range(self.params.command_retries):
            status = self.heartbeat
            if status is not None and status.mode == request.name:
                return True
            armed = bool(status is not None and status.armed)
            result = await self.command(MAV_CMD_DO_SET_MODE,
                                        dialect.set_mode_params(request, armed), retries=1)
            if result == MAV_RESULT_ACCEPTED:
                if await self.wait_until(lambda: self._mode_is(request.name),
                                         self._confirm_timeout()):
                    log.info("mode %s", request.name)
                    return True
                log.warning("mode %s accepted but the heartbeat does not show it", request.name)
            elif result is not None and result != MAV_RESULT_TEMPORARILY_REJECTED:
                log.warning("mode %s refused: %s", request.name, _result_name(result))
                return False
            if attempt + 1 < self.params.command_retries:
                await asyncio.sleep(self.params.command_timeout_s / 2.0)
        log.warning("mode %s not reached after %d tries", request.name,
                    self.params.command_retries)
        return False

    def _mode_is(self, name: str) -> bool:
        s = self.heartbeat
        return s is not None and s.mode == name

    def _armed_is(self, armed: bool) -> bool:
        s = self.heartbeat
        return s is not None and s.armed == armed

    async def arm(self) -> bool:
        """Arm (COMPONENT_ARM_DISARM 1) and wait for the heartbeat to show it; ``False`` if
        refused (a refusal is not retried: see :attr:`not_ready_reason`)."""
        return await self._arm_disarm(True, False)

    async def disarm(self, force: bool = False) -> bool:
        """Disarm (``force``: also in the air, param2 21196: the vehicle falls) and wait for
        the heartbeat to show it."""
        return await self._arm_disarm(False, force)

    async def _arm_disarm(self, arm: bool, force: bool) -> bool:
        if self.heartbeat is None:
            return False
        if self._armed_is(arm):
            return True
        result = await self.command(MAV_CMD_COMPONENT_ARM_DISARM,
                                    [1.0 if arm else 0.0, FORCE_ARM_MAGIC if force else 0.0])
        what = "arm" if arm else "disarm"
        if result != MAV_RESULT_ACCEPTED:
            log.warning("%s refused: %s", what, _result_name(result))
            return False
        if await self.wait_until(lambda: self._armed_is(arm), self._confirm_timeout()):
            log.info("%sed", what)
            return True
        log.warning("%s accepted but the heartbeat does not show it", what)
        return False

    async def takeoff(self, alt_m: float) -> bool:
        """MAV_CMD_NAV_TAKEOFF to ``alt_m`` [m] above home: ArduPilot param7 = ``alt_m``
        (armed, in GUIDED: the daemon sets GUIDED and arms first); PX4 param7 = home AMSL +
        ``alt_m`` if HOME_POSITION came, other params NaN (PX4 climbs at least to
        MIS_TAKEOFF_ALT). ``True`` if accepted."""
        if not (math.isfinite(alt_m) and alt_m > 0):
            raise ValueError(f"take-off altitude must be a finite number > 0, got {alt_m!r}")
        dialect = self.model.dialect
        if dialect is None:
            return False
        result = await self.command(MAV_CMD_NAV_TAKEOFF,
                                    dialect.takeoff_params(alt_m, self.model.home_amsl_m))
        if result != MAV_RESULT_ACCEPTED:
            log.warning("take-off refused: %s", _result_name(result))
            return False
        log.info("taking off to %.2f m", alt_m)
        return True

    async def land(self) -> bool:
        """Land where the vehicle is: PX4 MAV_CMD_NAV_LAND (every param NaN); ArduPilot the
        LAND mode. ``True`` once the vehicle is in its landing mode."""
        dialect = self.model.dialect
        if dialect is None:
            return False
        if dialect.land_with_mode:
            return await self.set_mode("land")
        if self._mode_is("LAND"):
            return True
        result = await self.command(MAV_CMD_NAV_LAND, [math.nan] * 7)
        if result != MAV_RESULT_ACCEPTED:
            log.warning("land refused: %s; trying the LAND mode", _result_name(result))
            return await self.set_mode("land")
        return await self.wait_until(lambda: self._mode_is("LAND"), self._confirm_timeout())

    # streams ----------------------------------------------------------------------------------

    def request_streams(self) -> None:
        """Ask (again) for every stream the dialect needs with SET_MESSAGE_INTERVAL, one
        request at a time in the background; the results land in :attr:`stream_results`
        and a ``"streams"`` event. Done by the link itself on discovery, after a transport
        reconnection, after the heartbeat was lost and came back, after a vehicle reboot, and
        again at the next heartbeat if a request went unanswered."""
        if not self._opened or self.model.dialect is None:
            self._streams_due = True
            return
        self._streams_due = False
        if self._stream_task is not None and not self._stream_task.done():
            self._stream_task.cancel()
        self._stream_task = asyncio.get_running_loop().create_task(
            self._request_streams(self.model.dialect), name="mavlink-streams")

    async def _request_streams(self, dialect: Dialect) -> None:
        self.stats.stream_requests += 1
        failed = []
        for msg_id, hz in dialect.streams_hz.items():
            interval_us = 1e6 / hz
            result = await self.command(MAV_CMD_SET_MESSAGE_INTERVAL,
                                        [float(msg_id), interval_us], retries=2)
            self.stream_results[msg_id] = result
            if result != MAV_RESULT_ACCEPTED:
                failed.append(f"{msg_id}: {_result_name(result)}")
        text = "all accepted" if not failed else "not accepted: " + ", ".join(failed)
        (log.info if not failed else log.warning)("stream requests %s", text)
        self._emit("streams", text)
        if any(self.stream_results.get(m) is None for m in dialect.streams_hz):
            self._streams_due = True  # unanswered: ask again at the next heartbeat

    # ----------------------------------------------------------------------------------------
    # Background tasks
    # ----------------------------------------------------------------------------------------

    async def _heartbeat_loop(self) -> None:
        period = self.params.heartbeat_interval_s / self._scale
        while True:
            if self._transport is not None and self._transport.can_send:
                self.send_message(self._own_heartbeat)
            await asyncio.sleep(period)

    async def _timesync_loop(self) -> None:
        while True:
            if self.model.vehicle is not None and self.connected:
                ts1 = self.timesync.request(self._clock())
                self.send_message(mavlink2.MAVLink_timesync_message(0, ts1))
            if self._timesync_burst > 0:
                self._timesync_burst -= 1
                await asyncio.sleep(min(0.1, self.params.timesync_interval_s))
            else:
                await asyncio.sleep(self.params.timesync_interval_s)

    async def _monitor_loop(self) -> None:
        while True:
            now = self._clock()
            if self.model.check_connection(now):
                self._streams_due = True
                log.warning("vehicle heartbeat lost")
                self._emit("disconnected", "heartbeat timed out")
            for key, part in list(self._texts.items()):
                if now - part.started > 1.0:
                    del self._texts[key]
                    self._statustext(part.severity, "".join(
                        part.parts[k] for k in sorted(part.parts)))
            await asyncio.sleep(0.1)

    # ----------------------------------------------------------------------------------------
    # Transport sink
    # ----------------------------------------------------------------------------------------

    def on_up(self) -> None:
        """The transport (re)connected: streams are asked for again at the next heartbeat."""
        self._parser.reset()
        self._streams_due = True
        if self._transport is not None:
            self.stats.reconnects = self._transport.reconnects
        self._emit("link_up", str(self.url))
        if self.model.vehicle is not None and self._opened and self.connected:
            self.request_streams()

    def on_down(self) -> None:
        """The transport lost its connection."""
        self._parser.reset()
        self._streams_due = True
        self._emit("link_down", str(self.url))

    def on_bytes(self, data: bytes, source: Any) -> None:
        """Parse, verify and handle received bytes."""
        now = self._clock()
        parser = self._parser
        before = parser.malformed + parser.truncated
        msgs = parser.feed(data)
        self.stats.malformed += parser.malformed + parser.truncated - before
        handled = False
        for msg in msgs:
            msg_id = msg.get_msgId()
            if msg_id == BAD_DATA_ID:
                self.stats.bad_data += 1
                continue
            if self._verifier is not None and not self._verifier.check(msg.get_msgbuf(), msg_id):
                self.stats.rejected_signature += 1
                continue
            if msg_id == UNKNOWN_ID:
                self.stats.unknown += 1
                continue
            src = (msg.get_srcSystem(), msg.get_srcComponent())
            if src == (self.params.system_id, self.params.component_id):
                continue  # our own packet, looped back
            self.stats.received += 1
            try:
                self._handle(msg, src, now, source)
            except Exception:  # bad input must never take the link down
                self.stats.handler_errors += 1
                log.exception("error handling %s", msg.get_type())
            handled = True
        if handled:
            self._notify()

    # ----------------------------------------------------------------------------------------
    # Handlers
    # ----------------------------------------------------------------------------------------

    def _handle(self, msg: Any, src: tuple[int, int], now: float, source: Any) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            notices = self.model.on_heartbeat(msg, src, now)
            if notices is not None:
                if self._transport is not None:
                    self._transport.set_peer(source)
                self._act(notices)
            return
        vehicle = self.model.vehicle
        if vehicle is None or src[0] != vehicle[0]:
            self.stats.ignored_other_system += 1
            return
        if self._transport is not None and src == vehicle:
            self._transport.set_peer(source)
        if kind == "STATUSTEXT":
            self._on_statustext(msg, now)
        elif kind == "COMMAND_ACK":
            self._on_command_ack(msg)
        elif src[1] != vehicle[1]:
            return  # state and time only from the autopilot itself
        elif kind == "TIMESYNC":
            self._on_timesync(msg, now)
        else:
            self._act(self.model.on_message(kind, msg, now))

    def _act(self, notices: list[tuple[str, str]]) -> None:
        """Announce what the model reports and do what follows from it."""
        for kind, text in notices:
            if kind == "found":
                self._timesync_burst = 5
                self.send_message(self._own_heartbeat)  # at once: the vehicle learns of us
            elif kind == "connected":
                self._streams_due = True
                self._emit(kind, text)
            elif kind == "reboot":
                self._timesync_burst = 5
                self._emit(kind, text)
                self.request_streams()
            else:
                self._emit(kind, text)
        if self._streams_due and self.model.vehicle is not None and self.connected:
            self.request_streams()

    def _on_command_ack(self, msg: Any) -> None:
        ours = (self.params.system_id, self.params.component_id)
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        if ts not in (0, ours[0]) or tc not in (0, ours[1]):
            return
        fut = self._pending.get(int(msg.command))
        if fut is not None and not fut.done():
            fut.set_result(int(msg.result))

    def _on_statustext(self, msg: Any, now: float) -> None:
        text = msg.text
        if isinstance(text, bytes):
            text = text.decode("ascii", "replace")
        text = str(text).split("\x00", 1)[0]
        chunk_id = int(getattr(msg, "id", 0))
        if chunk_id == 0:
            self._statustext(int(msg.severity), text)
            return
        part = self._texts.setdefault(chunk_id, _TextAssembly(int(msg.severity), started=now))
        part.parts[int(getattr(msg, "chunk_seq", 0))] = text
        if len(text) < 50:
            del self._texts[chunk_id]
            self._statustext(part.severity, "".join(part.parts[k] for k in sorted(part.parts)))

    def _statustext(self, severity: int, text: str) -> None:
        self.stats.statustexts += 1
        vehicle_log.log(_severity_level(severity), "%s", text)
        self._emit("statustext", text, severity)

    def _on_timesync(self, msg: Any, now: float) -> None:
        if int(msg.tc1) == 0:
            ts1 = int(msg.ts1)
            if ts1 > 0:
                self.timesync.on_vehicle_stamp(ts1 * 1e-9, now)
            self.send_message(mavlink2.MAVLink_timesync_message(
                max(1, int(now * 1e9)), ts1))
            self.stats.timesync_answered += 1
            return
        if self.timesync.on_reply(int(msg.ts1), int(msg.tc1), now):
            self.stats.timesync_samples += 1
