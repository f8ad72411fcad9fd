"""What differs between PX4 and ArduPilot Copter on the link, in two small classes.

:class:`Px4Dialect` (HEARTBEAT autopilot 12) and :class:`ArduPilotDialect` (autopilot 3)
each say how modes are named and commanded, which streams to ask for, when the vehicle is
ready to arm, how to take off and land, and which SET_POSITION_TARGET_LOCAL_NED type_mask to
use. The link picks one from the first vehicle heartbeat (:func:`dialect_for`).

Mode names given to :meth:`Dialect.resolve_mode` are case-insensitive; ``"offboard"``,
``"guided"`` and ``"external"`` all mean the mode in which the vehicle flies our setpoints
(PX4 OFFBOARD, ArduPilot GUIDED), ``"hold"`` the vehicle's own position hold (PX4
AUTO.LOITER, shown as HOLD; ArduPilot LOITER), ``"land"`` and ``"rtl"`` what they say. Any
other name the autopilot has (``"posctl"``, ``"brake"``, ``"poshold"``, ...) works too.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

# MAVLink enumerations (common.xml / ardupilotmega.xml)
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_INVALID = 8
MAV_AUTOPILOT_PX4 = 12
MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_STATE_CRITICAL = 5
MAV_STATE_EMERGENCY = 6
MAV_LANDED_STATE_UNDEFINED = 0
MAV_LANDED_STATE_ON_GROUND = 1
MAV_LANDED_STATE_IN_AIR = 2
MAV_LANDED_STATE_TAKEOFF = 3
MAV_LANDED_STATE_LANDING = 4
MAV_SYS_STATUS_PREARM_CHECK = 0x10000000

MSG_SYS_STATUS = 1
MSG_ATTITUDE = 30
MSG_ATTITUDE_QUATERNION = 31
MSG_LOCAL_POSITION_NED = 32
MSG_EKF_STATUS_REPORT = 193
MSG_HOME_POSITION = 242
MSG_EXTENDED_SYS_STATE = 245
MSG_ODOMETRY = 331

EKF_ATTITUDE = 1
EKF_VELOCITY_HORIZ = 2
EKF_VELOCITY_VERT = 4
EKF_POS_HORIZ_REL = 8
EKF_POS_HORIZ_ABS = 16
EKF_POS_VERT_ABS = 32
EKF_CONST_POS_MODE = 128
EKF_UNINITIALIZED = 1024
EKF_GPS_GLITCHING = 32768

EKF_REQUIRED = EKF_ATTITUDE | EKF_VELOCITY_HORIZ | EKF_POS_HORIZ_REL | EKF_POS_VERT_ABS
"""EKF_STATUS_REPORT flags that must be set before ArduPilot may arm for GUIDED flight."""
EKF_FORBIDDEN = EKF_CONST_POS_MODE | EKF_UNINITIALIZED
"""EKF_STATUS_REPORT flags that must be clear (no position: the EKF holds a constant one)."""

# SET_POSITION_TARGET_LOCAL_NED type_mask bits
POSITION_IGNORE = 0b111
VELOCITY_IGNORE = 0b111 << 3
ACCELERATION_IGNORE = 0b111 << 6
FORCE_SET = 1 << 9
YAW_IGNORE = 1 << 10
YAW_RATE_IGNORE = 1 << 11

MASK_POS_VEL_ACC_YAW = YAW_RATE_IGNORE
"""Position + velocity + acceleration + yaw (0x800, as MAVSDK sends it to PX4)."""
MASK_POS_VEL_ACC_YAW_RATE = 0
"""Position + velocity + acceleration + yaw + yaw rate (ArduPilot takes both yaw fields)."""
MASK_POS_YAW = VELOCITY_IGNORE | ACCELERATION_IGNORE | YAW_RATE_IGNORE
"""Position + yaw only (0x9F8): a hold."""


@dataclass(frozen=True)
class ModeRequest:
    """How to ask for a mode: ``name`` is what the heartbeat shows once in it; ``param2``,
    ``param3``: DO_SET_MODE's custom main / sub mode (param1 is the base mode, set by
    :meth:`Dialect.set_mode_params`)."""

    name: str
    param2: float
    param3: float = 0.0


@dataclass(frozen=True)
class Readiness:
    """What the ready-to-arm rules look at (times are vehicle seconds since receipt; None:
    never received).

    ``connected``; ``armed``; ``system_status`` (HEARTBEAT); ``position_age_s`` (the latest
    LOCAL_POSITION_NED or ODOMETRY); ``state_ok`` (a finite, fresh state is there);
    ``ekf_flags``, ``ekf_age_s`` (EKF_STATUS_REPORT); ``prearm_ok`` (SYS_STATUS' pre-arm
    check bit if the vehicle reports it, else None).
    """

    connected: bool
    armed: bool
    system_status: int | None
    position_age_s: float | None
    state_ok: bool
    ekf_flags: int | None = None
    ekf_age_s: float | None = None
    prearm_ok: bool | None = None


class Dialect:
    """The autopilot-specific rules (module docstring). Subclasses set the class attributes."""

    name: str = ""
    """``"px4"`` or ``"ardupilot"``."""
    autopilot_id: int = -1
    """HEARTBEAT autopilot value."""
    external_mode: str = ""
    """The mode that flies our setpoints, as the heartbeat names it."""
    streams_hz: Mapping[int, float] = {}
    """Message id -> rate [Hz of vehicle time] requested with SET_MESSAGE_INTERVAL."""
    land_with_mode: bool = False
    """Land by switching to LAND (else MAV_CMD_NAV_LAND)."""
    position_fresh_s: float = 1.0
    """LOCAL_POSITION_NED older than this [vehicle s] does not count for ready-to-arm."""

    _modes: Mapping[str, ModeRequest] = {}
    _aliases: Mapping[str, str] = {}

    def mode_name(self, base_mode: int, custom_mode: int) -> str:
        """The mode a heartbeat shows, upper case (``"UNKNOWN"`` without a custom mode)."""
        raise NotImplementedError

    def resolve_mode(self, name: str) -> ModeRequest:
        """The request for mode ``name`` (module docstring); ``ValueError`` for a name this
        autopilot does not have."""
        key = name.strip().upper()
        key = self._aliases.get(key, key)
        request = self._modes.get(key)
        if request is None:
            raise ValueError(f"{self.name} has no mode {name!r} (known: "
                             f"{', '.join(sorted(self._modes))})")
        return request

    def set_mode_params(self, request: ModeRequest, armed: bool) -> list[float]:
        """COMMAND_LONG DO_SET_MODE param1..param7 for ``request``."""
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        return [float(base), request.param2, request.param3, 0.0, 0.0, 0.0, 0.0]

    def takeoff_params(self, altitude_m: float, home_amsl_m: float | None) -> list[float]:
        """MAV_CMD_NAV_TAKEOFF param1..param7 to climb ``altitude_m`` [m] above home."""
        raise NotImplementedError

    def setpoint_mask(self, with_yaw_rate: bool) -> int:
        """type_mask of a position + velocity + acceleration + yaw setpoint (with the yaw
        rate as well if ``with_yaw_rate`` and the autopilot takes it)."""
        return MASK_POS_VEL_ACC_YAW

    def not_ready_reason(self, r: Readiness) -> str | None:
        """Why the vehicle may not be armed now, or ``None`` if it is ready."""
        raise NotImplementedError

    def _common_reason(self, r: Readiness) -> str | None:
        if not r.connected:
            return "no heartbeat"
        if r.armed:
            return "already armed"
        if r.position_age_s is None:
            return "no LOCAL_POSITION_NED yet"
        if r.position_age_s > self.position_fresh_s:
            return f"local position is {r.position_age_s:.1f} s old"
        if not r.state_ok:
            return "no valid vehicle state (position and attitude)"
        if r.prearm_ok is False:
            return "pre-arm checks failing (SYS_STATUS)"
        return None


# --------------------------------------------------------------------------------------------
# PX4
# --------------------------------------------------------------------------------------------

_PX4_NAMES: Mapping[tuple[int, int], str] = {
    (1, 0): "MANUAL", (2, 0): "ALTCTL", (3, 0): "POSCTL", (3, 1): "ORBIT",
    (3, 2): "POSCTL_SLOW", (4, 0): "MISSION", (4, 1): "READY", (4, 2): "TAKEOFF",
    (4, 3): "HOLD", (4, 4): "MISSION", (4, 5): "RTL", (4, 6): "LAND", (4, 8): "FOLLOW_TARGET",
    (4, 9): "PRECLAND", (4, 10): "VTOL_TAKEOFF", (5, 0): "ACRO", (6, 0): "OFFBOARD",
    (7, 0): "STABILIZED", (8, 0): "RATTITUDE", (9, 0): "TERMINATION",
}


class Px4Dialect(Dialect):
    """PX4 (v1.13+): custom_mode = main << 16 | sub << 24; OFFBOARD; ODOMETRY is streamed;
    ready to arm when STANDBY with a local position and no failsafe."""

    name = "px4"
    autopilot_id = MAV_AUTOPILOT_PX4
    external_mode = "OFFBOARD"
    streams_hz: Mapping[int, float] = {
        MSG_LOCAL_POSITION_NED: 30.0, MSG_ATTITUDE_QUATERNION: 50.0, MSG_ODOMETRY: 30.0,
        MSG_EXTENDED_SYS_STATE: 5.0, MSG_SYS_STATUS: 2.0, MSG_HOME_POSITION: 0.5,
    }
    land_with_mode = False
    _modes: Mapping[str, ModeRequest] = {
        "MANUAL": ModeRequest("MANUAL", 1), "ALTCTL": ModeRequest("ALTCTL", 2),
        "POSCTL": ModeRequest("POSCTL", 3), "MISSION": ModeRequest("MISSION", 4, 4),
        "TAKEOFF": ModeRequest("TAKEOFF", 4, 2), "HOLD": ModeRequest("HOLD", 4, 3),
        "RTL": ModeRequest("RTL", 4, 5), "LAND": ModeRequest("LAND", 4, 6),
        "ACRO": ModeRequest("ACRO", 5), "OFFBOARD": ModeRequest("OFFBOARD", 6),
        "STABILIZED": ModeRequest("STABILIZED", 7),
    }
    _aliases: Mapping[str, str] = {
        "GUIDED": "OFFBOARD", "EXTERNAL": "OFFBOARD", "LOITER": "HOLD", "POSITION": "POSCTL",
        "RETURN": "RTL", "ALTITUDE": "ALTCTL",
    }

    def mode_name(self, base_mode: int, custom_mode: int) -> str:
        if not base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return "UNKNOWN"
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        if main != 4:
            sub = sub if (main, sub) in _PX4_NAMES else 0
        return _PX4_NAMES.get((main, sub), f"PX4_{main}_{sub}")

    def set_mode_params(self, request: ModeRequest, armed: bool) -> list[float]:
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        return [float(base), request.param2, request.param3, 0.0, 0.0, 0.0, 0.0]

    def takeoff_params(self, altitude_m: float, home_amsl_m: float | None) -> list[float]:
        """Every param NaN (as MAVSDK) but param7 = the AMSL altitude [m] of ``altitude_m``
        above home when home is known (else NaN: PX4 climbs to MIS_TAKEOFF_ALT)."""
        alt = home_amsl_m + altitude_m if home_amsl_m is not None else math.nan
        return [math.nan] * 6 + [alt]

    def not_ready_reason(self, r: Readiness) -> str | None:
        reason = self._common_reason(r)
        if reason is not None:
            return reason
        if r.system_status in (MAV_STATE_CRITICAL, MAV_STATE_EMERGENCY):
            return "failsafe active (system_status CRITICAL/EMERGENCY)"
        if r.system_status != MAV_STATE_STANDBY:
            return f"system_status is {r.system_status}, not STANDBY"
        return None


# --------------------------------------------------------------------------------------------
# ArduPilot Copter
# --------------------------------------------------------------------------------------------

_COPTER_MODES: Mapping[int, str] = {
    0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
    7: "CIRCLE", 9: "LAND", 11: "DRIFT", 13: "SPORT", 14: "FLIP", 15: "AUTOTUNE",
    16: "POSHOLD", 17: "BRAKE", 18: "THROW", 19: "AVOID_ADSB", 20: "GUIDED_NOGPS",
    21: "SMART_RTL", 22: "FLOWHOLD", 23: "FOLLOW", 24: "ZIGZAG", 25: "SYSTEMID",
    26: "AUTOROTATE", 27: "AUTO_RTL",
}


class ArduPilotDialect(Dialect):
    """ArduPilot Copter: custom_mode is the mode number; GUIDED; every stream must be asked
    for; ready to arm when EKF_STATUS_REPORT is good and LOCAL_POSITION_NED (which appears
    only once the EKF origin is set) flows; take-off is NAV_TAKEOFF with param7 = altitude
    above home, armed, in GUIDED."""

    name = "ardupilot"
    autopilot_id = MAV_AUTOPILOT_ARDUPILOTMEGA
    external_mode = "GUIDED"
    streams_hz: Mapping[int, float] = {
        MSG_LOCAL_POSITION_NED: 30.0, MSG_ATTITUDE_QUATERNION: 50.0,
        MSG_EXTENDED_SYS_STATE: 5.0, MSG_SYS_STATUS: 2.0, MSG_EKF_STATUS_REPORT: 2.0,
        MSG_HOME_POSITION: 0.5,
    }
    land_with_mode = True
    ekf_fresh_s = 3.0
    """EKF_STATUS_REPORT older than this [vehicle s] does not count."""
    _modes: Mapping[str, ModeRequest] = {name: ModeRequest(name, number)
                                         for number, name in _COPTER_MODES.items()}
    _aliases: Mapping[str, str] = {
        "OFFBOARD": "GUIDED", "EXTERNAL": "GUIDED", "HOLD": "LOITER", "RETURN": "RTL",
        "POSCTL": "LOITER", "POSITION": "LOITER",
    }

    def mode_name(self, base_mode: int, custom_mode: int) -> str:
        if not base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return "UNKNOWN"
        return _COPTER_MODES.get(int(custom_mode), f"COPTER_{int(custom_mode)}")

    def takeoff_params(self, altitude_m: float, home_amsl_m: float | None) -> list[float]:
        """param7 = ``altitude_m`` above home [m]; the others 0."""
        return [0.0] * 6 + [float(altitude_m)]

    def setpoint_mask(self, with_yaw_rate: bool) -> int:
        return MASK_POS_VEL_ACC_YAW_RATE if with_yaw_rate else MASK_POS_VEL_ACC_YAW

    def not_ready_reason(self, r: Readiness) -> str | None:
        if not r.connected:
            return "no heartbeat"
        if r.armed:
            return "already armed"
        if r.ekf_flags is None or r.ekf_age_s is None:
            return "no EKF_STATUS_REPORT yet"
        if r.ekf_age_s > self.ekf_fresh_s:
            return f"EKF_STATUS_REPORT is {r.ekf_age_s:.1f} s old"
        missing = EKF_REQUIRED & ~r.ekf_flags
        if missing:
            return f"EKF not ready (flags 0x{r.ekf_flags:x}, missing 0x{missing:x})"
        if r.ekf_flags & EKF_FORBIDDEN:
            return f"EKF has no position (flags 0x{r.ekf_flags:x})"
        reason = self._common_reason(r)
        if reason is not None:
            return reason
        if r.system_status != MAV_STATE_STANDBY:
            return f"system_status is {r.system_status}, not STANDBY"
        return None


DIALECTS: Mapping[int, type[Dialect]] = {
    MAV_AUTOPILOT_PX4: Px4Dialect, MAV_AUTOPILOT_ARDUPILOTMEGA: ArduPilotDialect}
"""Dialect class by HEARTBEAT autopilot value."""


def dialect_for(autopilot: int) -> Dialect | None:
    """The dialect of a HEARTBEAT ``autopilot`` value, or ``None`` if we do not speak it."""
    cls = DIALECTS.get(int(autopilot))
    return None if cls is None else cls()
