"""What the link knows of the vehicle, built from its messages: :class:`VehicleModel`.

Pure: no sockets, no asyncio; every method takes the local time ``now`` [s] it applies to,
and the vehicle's messages (pymavlink objects) as they come. The link
(:class:`~tacflight.service.mavlink.link.VehicleLink`) feeds it and acts on what it reports.

* **Identity.** The vehicle is the first system whose component 1 sends a HEARTBEAT with
  autopilot PX4 (12) or ArduPilot (3), not typed as a ground station or companion; its
  dialect follows. Heartbeats of other components and systems are counted and ignored.
* **State.** ODOMETRY (frame LOCAL_NED, child BODY_FRD or LOCAL_NED; PX4 streams it) is one
  consistent sample and is used while it keeps coming (within ``odometry_fresh_s``);
  otherwise LOCAL_POSITION_NED (position, velocity) paired with the latest
  ATTITUDE_QUATERNION (or, without it, ATTITUDE) stamped within 0.2 s. NED / FRD become ENU /
  FLU (:mod:`tacflight.service.frames`), positions shifted by ``origin_enu_m``; ``time_s``
  is the vehicle's stamp. A message with a non-finite value or a non-unit quaternion is
  rejected and counted. A stamp more than 1 s behind the newest means the vehicle rebooted:
  its state and clock are forgotten.
* **Status.** EXTENDED_SYS_STATE (landed state), SYS_STATUS (the pre-arm bit),
  EKF_STATUS_REPORT, HOME_POSITION; readiness to arm by the dialect's rule.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from tacflight.messages import Pose, VehicleState, quat_from_euler, quat_to_matrix
from tacflight.service.frames import ned_to_enu, quat_ned_frd_to_enu_flu, rates_frd_to_flu
from tacflight.service.mavlink import dialects as d
from tacflight.service.mavlink.dialects import Dialect, Readiness, dialect_for
from tacflight.service.mavlink.state import StateBuffer
from tacflight.service.mavlink.timesync import TimeSync
from tacflight.service.mavlink.types import LinkParams, LinkStats, VehicleStatus

log = logging.getLogger("tacflight.service.mavlink")

MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_FRD = 12
VEHICLE_COMPONENT = 1
ATTITUDE_PAIRING_S = 0.2
"""Attitude stamped further than this [vehicle s] from the position is not paired with it."""
QUAT_NORM_TOL = 0.01
"""A received quaternion whose norm is further than this from 1 is rejected."""
REBOOT_JUMP_S = 1.0
"""A vehicle stamp this far [s] behind the newest one means the vehicle rebooted."""
AIRBORNE_HEIGHT_M = 0.3
"""Inferred landed state: armed and this far above where it was disarmed is in the air [m]."""

Notice = tuple[str, str]
"""(kind, text) of something the link should act on or announce: ``found``, ``connected``,
``mode``, ``armed``, ``disarmed``, ``reboot``."""


@dataclass
class _Position:
    t: float
    pos_ned: np.ndarray
    vel_ned: np.ndarray
    received: float


@dataclass
class _Attitude:
    t: float
    q_ned_frd: np.ndarray
    rates_frd: np.ndarray
    received: float
    quaternion: bool


class VehicleModel:
    """The vehicle as its messages describe it (module docstring).

    ``params``: the link's :class:`~tacflight.service.mavlink.types.LinkParams`; ``stats``:
    the counters to update (shared with the link).
    """

    def __init__(self, params: LinkParams, stats: LinkStats) -> None:
        self.params = params
        self.stats = stats
        self._scale = params.time_scale
        self._origin = np.asarray(params.origin_enu_m, dtype=float)
        self.vehicle: tuple[int, int] | None = None
        """The vehicle's (system id, component id), once found."""
        self.dialect: Dialect | None = None
        """Its dialect, once found."""
        self.timesync = TimeSync(self._scale)
        """The vehicle-clock estimator (fed here with stamps, by the link with TIMESYNC)."""
        self._hb: Any = None
        self._hb_local: float | None = None
        self._was_connected = False
        self._last_mode: str | None = None
        self._last_armed: bool | None = None
        self._ext_state: tuple[int, float] | None = None
        self._sys_status: tuple[int, int, float] | None = None
        self._ekf: tuple[int, float] | None = None
        self.home_amsl_m: float | None = None
        """Home altitude AMSL [m] from HOME_POSITION."""
        self._home_ned: np.ndarray | None = None
        self._ground_z_ned: float | None = None
        self._position: _Position | None = None
        self._attitude: _Attitude | None = None
        self._odometry_local: float | None = None
        self._latest_stamp: float | None = None
        self._latest: tuple[VehicleState, float] | None = None
        self.buffer = StateBuffer(params.pose_buffer_s,
                                  max_extrapolation_s=params.max_extrapolation_s)
        """Recent states (:class:`~tacflight.service.mavlink.state.StateBuffer`)."""

    # ----------------------------------------------------------------------------------------
    # Queries
    # ----------------------------------------------------------------------------------------

    def age(self, since_local: float | None, now: float) -> float | None:
        """Vehicle seconds from local time ``since_local`` to ``now`` (``None`` if never)."""
        return None if since_local is None else (now - since_local) * self._scale

    def connected(self, now: float) -> bool:
        """Whether the vehicle's heartbeat is younger than ``heartbeat_timeout_s``."""
        age = self.age(self._hb_local, now)
        return age is not None and age <= self.params.heartbeat_timeout_s

    def status(self, now: float) -> VehicleStatus | None:
        """The latest heartbeat decoded (:class:`VehicleStatus`), or ``None``."""
        hb, dialect, vehicle = self._hb, self.dialect, self.vehicle
        if hb is None or dialect is None or vehicle is None or self._hb_local is None:
            return None
        armed = bool(hb.base_mode & d.MAV_MODE_FLAG_SAFETY_ARMED)
        mode = dialect.mode_name(hb.base_mode, hb.custom_mode)
        landed, inferred = self._landed_state(armed, now)
        return VehicleStatus(
            system_id=vehicle[0], component_id=vehicle[1], autopilot=dialect.name,
            vehicle_type=int(hb.type), armed=armed, mode=mode, base_mode=int(hb.base_mode),
            custom_mode=int(hb.custom_mode), system_status=int(hb.system_status),
            landed_state=landed, landed_state_inferred=inferred,
            failsafe=int(hb.system_status) in (d.MAV_STATE_CRITICAL, d.MAV_STATE_EMERGENCY),
            external_control=mode == dialect.external_mode, received_local_s=self._hb_local)

    def _landed_state(self, armed: bool, now: float) -> tuple[int, bool]:
        ext = self._ext_state
        if ext is not None and (self.age(ext[1], now) or 0.0) <= self.params.heartbeat_timeout_s:
            return ext[0], False
        if not armed:
            return d.MAV_LANDED_STATE_ON_GROUND, True
        pos = self._position
        if pos is not None and self._ground_z_ned is not None and \
                self._ground_z_ned - float(pos.pos_ned[2]) > AIRBORNE_HEIGHT_M:
            return d.MAV_LANDED_STATE_IN_AIR, True
        return d.MAV_LANDED_STATE_ON_GROUND, True

    @property
    def home_enu_m(self) -> np.ndarray | None:
        """Home (3,) in our ENU frame [m] from HOME_POSITION."""
        return None if self._home_ned is None else ned_to_enu(self._home_ned) + self._origin

    def state(self, now: float) -> VehicleState | None:
        """The latest state, or ``None`` if none or older than ``max_state_age_s``."""
        if self._latest is None:
            return None
        state, received = self._latest
        age = self.age(received, now)
        if age is None or age > self.params.max_state_age_s:
            return None
        return state

    def pose_at(self, t_vehicle_s: float) -> Pose | None:
        """The pose at a vehicle time (:meth:`StateBuffer.pose_at`)."""
        return self.buffer.pose_at(t_vehicle_s)

    def state_at(self, t_vehicle_s: float) -> VehicleState | None:
        """The state at a vehicle time (:meth:`StateBuffer.state_at`)."""
        return self.buffer.state_at(t_vehicle_s)

    def readiness(self, now: float) -> Readiness:
        """What the dialect's ready-to-arm rule looks at."""
        hb = self._hb
        armed = bool(hb is not None and hb.base_mode & d.MAV_MODE_FLAG_SAFETY_ARMED)
        pos_local = self._position.received if self._position is not None else None
        prearm = None
        if self._sys_status is not None:
            present, health, _t = self._sys_status
            if present & d.MAV_SYS_STATUS_PREARM_CHECK:
                prearm = bool(health & d.MAV_SYS_STATUS_PREARM_CHECK)
        return Readiness(
            connected=self.connected(now), armed=armed,
            system_status=None if hb is None else int(hb.system_status),
            position_age_s=self.age(pos_local, now), state_ok=self.state(now) is not None,
            ekf_flags=None if self._ekf is None else self._ekf[0],
            ekf_age_s=None if self._ekf is None else self.age(self._ekf[1], now),
            prearm_ok=prearm)

    def not_ready_reason(self, now: float) -> str | None:
        """Why the vehicle may not be armed now (``None``: it may)."""
        if self.dialect is None:
            return "no vehicle heartbeat yet"
        return self.dialect.not_ready_reason(self.readiness(now))

    # ----------------------------------------------------------------------------------------
    # Input
    # ----------------------------------------------------------------------------------------

    def on_heartbeat(self, msg: Any, src: tuple[int, int], now: float) -> list[Notice] | None:
        """A HEARTBEAT from ``src`` (system, component); ``None`` if it is not the
        vehicle's, else what changed (``found``, ``connected``, ``mode``, ``armed``,
        ``disarmed``)."""
        vehicle = self.vehicle
        is_autopilot = (src[1] == VEHICLE_COMPONENT and msg.autopilot != d.MAV_AUTOPILOT_INVALID
                        and msg.type not in (d.MAV_TYPE_GCS, d.MAV_TYPE_ONBOARD_CONTROLLER))
        if not is_autopilot or (vehicle is not None and src != vehicle):
            if vehicle is not None and src[0] != vehicle[0] and is_autopilot:
                self.stats.ignored_other_system += 1
            else:
                self.stats.other_heartbeats += 1
            return None
        notices: list[Notice] = []
        if vehicle is None:
            dialect = dialect_for(msg.autopilot)
            if dialect is None:
                self.stats.other_heartbeats += 1
                return None
            self.vehicle, self.dialect = src, dialect
            log.info("vehicle found: %s, system %d", dialect.name, src[0])
            notices.append(("found", f"{dialect.name} system {src[0]}"))
        self.stats.heartbeats += 1
        self._hb, self._hb_local = msg, now
        if not self._was_connected:
            self._was_connected = True
            notices.append(("connected", f"{self.dialect.name if self.dialect else ''} "
                                         f"system {src[0]}"))
        status = self.status(now)
        if status is not None:
            if status.mode != self._last_mode:
                if self._last_mode is not None:
                    log.info("vehicle mode %s -> %s", self._last_mode, status.mode)
                self._last_mode = status.mode
                notices.append(("mode", status.mode))
            if status.armed != self._last_armed:
                if self._position is not None and (not status.armed
                                                   or self._ground_z_ned is None):
                    self._ground_z_ned = float(self._position.pos_ned[2])
                if self._last_armed is not None:
                    log.info("vehicle %s", "armed" if status.armed else "disarmed")
                self._last_armed = status.armed
                notices.append(("armed" if status.armed else "disarmed", ""))
        return notices

    def check_connection(self, now: float) -> bool:
        """``True`` once when the heartbeat has just timed out (counted)."""
        lost = self._was_connected and not self.connected(now)
        if lost:
            self._was_connected = False
            self.stats.heartbeat_losses += 1
        return lost

    def on_message(self, kind: str, msg: Any, now: float) -> list[Notice]:
        """A state or status message of the vehicle's autopilot (other kinds are ignored);
        returns ``[("reboot", ...)]`` when its stamp shows the vehicle rebooted."""
        handler = _HANDLERS.get(kind)
        if handler is None:
            return []
        return handler(self, msg, now) or []

    def _stamp(self, t: float, now: float) -> list[Notice]:
        notices: list[Notice] = []
        last = self._latest_stamp
        if last is not None and t < last - REBOOT_JUMP_S:
            self.stats.reboots += 1
            log.warning("vehicle clock went back from %.1f s to %.1f s: reboot", last, t)
            self._latest = None
            self._position = None
            self._attitude = None
            self._odometry_local = None
            self.buffer.clear()
            self.timesync.reset()
            notices.append(("reboot", f"clock {last:.1f} s -> {t:.1f} s"))
            self._latest_stamp = t
        elif last is None or t > last:
            self._latest_stamp = t
        self.timesync.on_vehicle_stamp(t, now)
        return notices

    def _on_local_position(self, msg: Any, now: float) -> list[Notice]:
        t = msg.time_boot_ms * 1e-3
        pos = np.array([msg.x, msg.y, msg.z], dtype=float)
        vel = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))):
            self.stats.rejected_state += 1
            return []
        notices = self._stamp(t, now)
        self._position = _Position(t, pos, vel, now)
        odometry_age = self.age(self._odometry_local, now)
        if odometry_age is not None and odometry_age <= self.params.odometry_fresh_s:
            return notices  # ODOMETRY is coming: it makes the states
        att = self._attitude
        if att is not None and abs(att.t - t) <= ATTITUDE_PAIRING_S:
            self._push_state(t, pos, vel, att.q_ned_frd, att.rates_frd, now)
        return notices

    def _attitude_ok(self, q: np.ndarray, rates: np.ndarray) -> bool:
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(rates))
                and abs(float(np.linalg.norm(q)) - 1.0) <= QUAT_NORM_TOL):
            self.stats.rejected_state += 1
            return False
        return True

    def _on_attitude_quaternion(self, msg: Any, now: float) -> list[Notice]:
        q = np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=float)
        rates = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=float)
        if not self._attitude_ok(q, rates):
            return []
        t = msg.time_boot_ms * 1e-3
        notices = self._stamp(t, now)
        self._attitude = _Attitude(t, q / np.linalg.norm(q), rates, now, True)
        return notices

    def _on_attitude(self, msg: Any, now: float) -> list[Notice]:
        att = self._attitude
        if att is not None and att.quaternion and (self.age(att.received, now) or 0.0) <= 0.5:
            return []  # ATTITUDE_QUATERNION is coming: it is used
        euler = np.array([msg.roll, msg.pitch, msg.yaw], dtype=float)
        rates = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=float)
        if not (np.all(np.isfinite(euler)) and np.all(np.isfinite(rates))):
            self.stats.rejected_state += 1
            return []
        t = msg.time_boot_ms * 1e-3
        notices = self._stamp(t, now)
        self._attitude = _Attitude(t, quat_from_euler(*euler), rates, now, False)
        return notices

    def _on_odometry(self, msg: Any, now: float) -> list[Notice]:
        if int(msg.frame_id) != MAV_FRAME_LOCAL_NED or \
                int(msg.child_frame_id) not in (MAV_FRAME_BODY_FRD, MAV_FRAME_LOCAL_NED):
            return []  # a frame we do not use (e.g. vision odometry in LOCAL_FRD)
        pos = np.array([msg.x, msg.y, msg.z], dtype=float)
        vel = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))):
            self.stats.rejected_state += 1
            return []
        q = np.array(msg.q, dtype=float)
        rates = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=float)
        if not self._attitude_ok(q, rates):
            return []
        q = q / np.linalg.norm(q)
        if int(msg.child_frame_id) == MAV_FRAME_BODY_FRD:
            vel = quat_to_matrix(q) @ vel  # body FRD -> NED
        t = msg.time_usec * 1e-6
        notices = self._stamp(t, now)
        self._odometry_local = now
        self._position = _Position(t, pos, vel, now)
        self._push_state(t, pos, vel, q, rates, now)
        return notices

    def _push_state(self, t: float, pos_ned: np.ndarray, vel_ned: np.ndarray,
                    q_ned_frd: np.ndarray, rates_frd: np.ndarray, now: float) -> None:
        state = VehicleState(
            time_s=t, position_enu_m=ned_to_enu(pos_ned) + self._origin,
            vel_enu_m_s=ned_to_enu(vel_ned), quat_wxyz=quat_ned_frd_to_enu_flu(q_ned_frd),
            body_rates_rad_s=rates_frd_to_flu(rates_frd))
        if not self.buffer.append(state):
            self.stats.out_of_order += 1
            return
        self.stats.states += 1
        self._latest = (state, now)

    def _on_extended_sys_state(self, msg: Any, now: float) -> None:
        self._ext_state = (int(msg.landed_state), now)

    def _on_sys_status(self, msg: Any, now: float) -> None:
        self._sys_status = (int(msg.onboard_control_sensors_present),
                            int(msg.onboard_control_sensors_health), now)

    def _on_ekf_status(self, msg: Any, now: float) -> None:
        self._ekf = (int(msg.flags), now)

    def _on_home_position(self, msg: Any, now: float) -> None:
        alt = msg.altitude * 1e-3
        self.home_amsl_m = float(alt) if math.isfinite(alt) else None
        home = np.array([msg.x, msg.y, msg.z], dtype=float)
        self._home_ned = home if np.all(np.isfinite(home)) else None


_HANDLERS: dict[str, Any] = {
    "LOCAL_POSITION_NED": VehicleModel._on_local_position,
    "ATTITUDE_QUATERNION": VehicleModel._on_attitude_quaternion,
    "ATTITUDE": VehicleModel._on_attitude,
    "ODOMETRY": VehicleModel._on_odometry,
    "EXTENDED_SYS_STATE": VehicleModel._on_extended_sys_state,
    "SYS_STATUS": VehicleModel._on_sys_status,
    "EKF_STATUS_REPORT": VehicleModel._on_ekf_status,
    "HOME_POSITION": VehicleModel._on_home_position,
}
