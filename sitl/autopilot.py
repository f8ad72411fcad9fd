"""A PX4-like autopilot: flight modes, arming, vehicle commands, parameters and failsafes.

Pure logic: no sockets, no clocks, no MAVLink codec. Time comes in as an argument (the sim
clock, seconds since boot) and every quantity is in the simulator's world frame, ENU z up,
body FLU (DESIGN.md); the MAVLink adapter (:mod:`sitl.mavlink_io`) converts NED, FRD and
geodetic coordinates before calling in, so nothing here knows about NED. What a MAVLink client
can observe is modelled on PX4 v1.14 (Commander, Navigator, the failsafe framework):

* Modes (:class:`FlightMode`), encoded as PX4's ``custom_mode = main << 16 | sub << 24`` with
  PX4's ``base_mode`` flags: POSCTL (the boot mode), HOLD (AUTO.LOITER), TAKEOFF, LAND, RTL,
  OFFBOARD. There is no RC: POSCTL flies MANUAL_CONTROL stick input (QGroundControl's virtual
  joystick) and holds position with centred or absent sticks. MANUAL, ALTCTL, STABILIZED, ACRO
  and MISSION are refused (TEMPORARILY_REJECTED), as PX4 refuses modes that cannot run.
* Commands (:meth:`Autopilot.handle_command`) answered with PX4's results: ARM_DISARM (21196
  forces), NAV_TAKEOFF (MIS_TAKEOFF_ALT above home unless an altitude is given), NAV_LAND,
  NAV_RETURN_TO_LAUNCH, DO_SET_MODE, DO_REPOSITION, DO_SET_HOME; anything else UNSUPPORTED.
* Offboard (:meth:`Autopilot.on_position_target`, :meth:`Autopilot.on_attitude_target`):
  OFFBOARD can be entered only while the last setpoint is younger than COM_OF_LOSS_T; when the
  setpoints stop for that long the failsafe action of COM_OBL_RC_ACT is taken and the heartbeat
  shows CRITICAL until the user picks a mode or disarms. A setpoint that is not finite, out of
  range or inconsistent is rejected with a STATUSTEXT (rate limited) and counted; in OFFBOARD
  the vehicle then holds where it is until a valid setpoint comes.
* Auto-disarm: COM_DISARM_PRFLT seconds after arming without a take-off, COM_DISARM_LAND
  seconds after landing (a value <= 0 disables either).
* Parameters (:class:`Parameters`): the PX4 parameters the SITL uses or clients read, with
  PX4's names, types and (where the SITL does not say otherwise) defaults.

The output of :meth:`Autopilot.update` is what the vehicle's position/attitude controller
(:class:`sitl.tracker.SetpointTracker`) should fly, or ``None`` when disarmed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum, IntEnum

import numpy as np

from sitl.tracker import AttitudeSetpoint, Idle, TrackerCommand, TrajectorySetpoint
from tacflight.messages import VehicleState, quat_to_euler
from tacflight.params import check_nonnegative, check_positive

# --------------------------------------------------------------------------------------------
# MAVLink enumerations used by the logic (values from MAVLink common.xml; kept here so that the
# logic does not depend on a codec)
# --------------------------------------------------------------------------------------------


class MavResult(IntEnum):
    """MAV_RESULT: the result of a command in COMMAND_ACK."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


class MavCmd(IntEnum):
    """The MAV_CMD ids the autopilot acts on."""

    NAV_RETURN_TO_LAUNCH = 20
    NAV_LAND = 21
    NAV_TAKEOFF = 22
    DO_SET_MODE = 176
    DO_SET_HOME = 179
    DO_REPOSITION = 192
    COMPONENT_ARM_DISARM = 400


class MavState(IntEnum):
    """MAV_STATE: HEARTBEAT system_status."""

    BOOT = 1
    STANDBY = 3
    ACTIVE = 4
    CRITICAL = 5
    FLIGHT_TERMINATION = 8


class LandedState(IntEnum):
    """MAV_LANDED_STATE: EXTENDED_SYS_STATE landed_state."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class Severity(IntEnum):
    """MAV_SEVERITY of a STATUSTEXT."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MODE_FLAG_AUTO_ENABLED = 4
MODE_FLAG_GUIDED_ENABLED = 8
MODE_FLAG_STABILIZE_ENABLED = 16
MODE_FLAG_MANUAL_INPUT_ENABLED = 64
MODE_FLAG_SAFETY_ARMED = 128

FORCE_MAGIC = 21196
"""ARM_DISARM param2 that forces arming or disarming (PX4, MAVLink)."""

REPOSITION_FLAG_CHANGE_MODE = 1
"""MAV_DO_REPOSITION_FLAGS_CHANGE_MODE: DO_REPOSITION switches to Hold."""


class Px4MainMode(IntEnum):
    """PX4_CUSTOM_MAIN_MODE: bits 16-23 of custom_mode."""

    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7


class Px4AutoSubMode(IntEnum):
    """PX4_CUSTOM_SUB_MODE_AUTO: bits 24-31 of custom_mode in AUTO."""

    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6


class FlightMode(Enum):
    """The modes the SITL flies, valued (PX4 main mode, sub mode)."""

    POSCTL = (Px4MainMode.POSCTL, 0)
    HOLD = (Px4MainMode.AUTO, Px4AutoSubMode.LOITER)
    TAKEOFF = (Px4MainMode.AUTO, Px4AutoSubMode.TAKEOFF)
    LAND = (Px4MainMode.AUTO, Px4AutoSubMode.LAND)
    RTL = (Px4MainMode.AUTO, Px4AutoSubMode.RTL)
    OFFBOARD = (Px4MainMode.OFFBOARD, 0)

    @property
    def custom_mode(self) -> int:
        """PX4's custom_mode: ``main << 16 | sub << 24``."""
        main, sub = self.value
        return (int(main) << 16) | (int(sub) << 24)

    def base_mode(self, armed: bool) -> int:
        """HEARTBEAT base_mode as PX4 sets it: custom mode enabled always, safety armed when
        armed, manual input in POSCTL, stabilize in every mode here, guided and auto in the
        AUTO modes (e.g. POSCTL disarmed 81, OFFBOARD armed 145, HOLD armed 157)."""
        flags = MODE_FLAG_CUSTOM_MODE_ENABLED | MODE_FLAG_STABILIZE_ENABLED
        if armed:
            flags |= MODE_FLAG_SAFETY_ARMED
        if self is FlightMode.POSCTL:
            flags |= MODE_FLAG_MANUAL_INPUT_ENABLED
        elif self.value[0] == Px4MainMode.AUTO:
            flags |= MODE_FLAG_GUIDED_ENABLED | MODE_FLAG_AUTO_ENABLED
        return flags

    @staticmethod
    def from_custom_mode(custom_mode: int) -> FlightMode | None:
        """The mode a custom_mode encodes, or ``None`` if the SITL does not fly it."""
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        for mode in FlightMode:
            if mode.value == (main, sub):
                return mode
        return None


# --------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------


class ParamType(IntEnum):
    """MAV_PARAM_TYPE of a parameter."""

    INT32 = 6
    REAL32 = 9


@dataclass(frozen=True)
class ParamDef:
    """One parameter: ``name`` (PX4's, at most 16 characters), ``type``, ``default``, the
    accepted range ``[min_value, max_value]``, ``read_only`` (a set is refused) and a
    ``description`` with the unit."""

    name: str
    type: ParamType
    default: float
    min_value: float
    max_value: float
    description: str
    read_only: bool = False

    def __post_init__(self) -> None:
        if not (1 <= len(self.name) <= 16 and self.name.isascii()):
            raise ValueError(f"parameter name {self.name!r} must be 1-16 ASCII characters")
        if not self.min_value <= self.default <= self.max_value:
            raise ValueError(f"parameter {self.name}: default {self.default} is outside "
                             f"[{self.min_value}, {self.max_value}]")


PARAM_DEFS: tuple[ParamDef, ...] = (
    ParamDef("COM_DISARM_LAND", ParamType.REAL32, 2.0, -1.0, 20.0,
             "Auto-disarm this long after landing [s]; <= 0 disables. PX4 default 2."),
    ParamDef("COM_DISARM_PRFLT", ParamType.REAL32, 10.0, -1.0, 20.0,
             "Auto-disarm this long after arming without taking off [s]; <= 0 disables. "
             "PX4 default 10."),
    ParamDef("COM_OBL_RC_ACT", ParamType.INT32, 5, 0, 7,
             "Offboard-loss failsafe action: 0 Position, 1 Altitude, 2 Stabilized (all three "
             "fly as Position: the SITL has no RC), 3 Return, 4 Land, 5 Hold, 6 Terminate, "
             "7 Disarm. SITL default 5 (Hold, a companion-only set-up); PX4's is 0."),
    ParamDef("COM_OF_LOSS_T", ParamType.REAL32, 1.0, 0.0, 60.0,
             "Offboard setpoints older than this are lost [s]. PX4 default 1."),
    ParamDef("COM_RC_IN_MODE", ParamType.INT32, 1, 0, 4,
             "Manual control input: 1 = MAVLink joystick only (informational).", read_only=True),
    ParamDef("MAV_SYS_ID", ParamType.INT32, 1, 1, 250,
             "MAVLink system id (informational; set with --sysid).", read_only=True),
    ParamDef("MAV_TYPE", ParamType.INT32, 2, 0, 50, "MAV_TYPE: 2 = quadrotor.", read_only=True),
    ParamDef("MIS_TAKEOFF_ALT", ParamType.REAL32, 2.5, 0.1, 100.0,
             "Take-off altitude above home [m]. PX4 default 2.5."),
    ParamDef("MPC_LAND_SPEED", ParamType.REAL32, 0.7, 0.1, 3.0,
             "Descent speed when landing [m/s]. PX4 default 0.7."),
    ParamDef("MPC_TKO_SPEED", ParamType.REAL32, 1.5, 0.1, 5.0,
             "Climb speed when taking off [m/s]. PX4 default 1.5."),
    ParamDef("MPC_VEL_MANUAL", ParamType.REAL32, 10.0, 0.5, 20.0,
             "Horizontal speed at full stick in POSCTL [m/s]. PX4 default 10."),
    ParamDef("MPC_XY_CRUISE", ParamType.REAL32, 5.0, 0.5, 20.0,
             "Horizontal speed of RTL and DO_REPOSITION [m/s]. PX4 default 5."),
    ParamDef("MPC_Z_VEL_MAX_UP", ParamType.REAL32, 3.0, 0.5, 8.0,
             "Climb rate at full stick in POSCTL [m/s]. PX4 default 3."),
    ParamDef("RTL_RETURN_ALT", ParamType.REAL32, 2.0, 0.0, 150.0,
             "RTL climbs to at least this altitude above home before returning [m]. SITL "
             "default 2 (indoor worlds); PX4's is 60."),
    ParamDef("SYS_AUTOSTART", ParamType.INT32, 4001, 0, 9999999,
             "Airframe: 4001 = generic quadrotor X (informational).", read_only=True),
)
"""The parameters, sorted by name (the index order of the parameter protocol)."""


@dataclass(frozen=True)
class ParamSetOutcome:
    """What :meth:`Parameters.set` did: ``accepted``, the ``value`` now in force, and the
    ``reason`` a set was refused (``None`` if accepted)."""

    accepted: bool
    value: float
    reason: str | None = None


class Parameters:
    """The autopilot's parameter table (:data:`PARAM_DEFS`), values by name.

    ``overrides``: initial values replacing the defaults (validated like a set; a
    ``ValueError`` names the parameter). INT32 values are held as Python ints.
    """

    def __init__(self, overrides: Mapping[str, float] | None = None,
                 defs: Sequence[ParamDef] = PARAM_DEFS) -> None:
        self._defs = {d.name: d for d in sorted(defs, key=lambda d: d.name)}
        self._names = tuple(self._defs)
        self._values: dict[str, float] = {
            d.name: (int(d.default) if d.type is ParamType.INT32 else float(d.default))
            for d in self._defs.values()}
        for name, value in (overrides or {}).items():
            outcome = self.set(name, value, allow_read_only=True)
            if not outcome.accepted:
                raise ValueError(f"parameter {name}: {outcome.reason}")

    def __len__(self) -> int:
        return len(self._names)

    def __contains__(self, name: object) -> bool:
        return name in self._defs

    @property
    def names(self) -> tuple[str, ...]:
        """Parameter names in index order."""
        return self._names

    def definition(self, name: str) -> ParamDef:
        """The :class:`ParamDef` of ``name``; ``KeyError`` if unknown."""
        return self._defs[name]

    def index(self, name: str) -> int:
        """The protocol index of ``name``; ``KeyError`` if unknown."""
        return self._names.index(name)

    def get(self, name: str) -> float:
        """The value of ``name`` (an int for INT32); ``KeyError`` if unknown."""
        return self._values[name]

    def set(self, name: str, value: float, *, allow_read_only: bool = False) -> ParamSetOutcome:
        """Set ``name`` to ``value`` if it is known, writable, finite, in range and (INT32) a
        whole number; otherwise leave it and say why."""
        d = self._defs.get(name)
        if d is None:
            return ParamSetOutcome(False, math.nan, f"unknown parameter {name!r}")
        current = self._values[name]
        if d.read_only and not allow_read_only:
            return ParamSetOutcome(False, current, f"{name} is read-only in the SITL")
        try:
            v = float(value)
        except (TypeError, ValueError):
            return ParamSetOutcome(False, current, f"{name}: {value!r} is not a number")
        if not math.isfinite(v):
            return ParamSetOutcome(False, current, f"{name} must be finite, got {v}")
        if d.type is ParamType.INT32 and v != round(v):
            return ParamSetOutcome(False, current, f"{name} is an integer, got {v}")
        if not d.min_value <= v <= d.max_value:
            return ParamSetOutcome(False, current, f"{name} must lie in [{d.min_value:g}, "
                                                   f"{d.max_value:g}], got {v:g}")
        self._values[name] = round(v) if d.type is ParamType.INT32 else v
        return ParamSetOutcome(True, self._values[name])


# --------------------------------------------------------------------------------------------
# Inputs and outputs
# --------------------------------------------------------------------------------------------


def _nan3() -> np.ndarray:
    return np.full(3, math.nan)


@dataclass(frozen=True)
class PositionTarget:
    """An offboard position / velocity / acceleration / yaw setpoint in the world frame.

    ``position_enu_m``, ``vel_enu_m_s``, ``acc_enu_m_s2`` (3,) ENU [m, m/s, m/s²]: NaN
    entries are not controlled (the MAVLink type_mask's ignore bits). ``yaw_rad``: heading, 0
    along +x (east), counter-clockwise positive [rad], NaN = not set. ``yaw_rate_rad_s``:
    about world +z [rad/s], NaN = not set. ``error``: set by the MAVLink adapter when a field
    the type_mask uses is not finite or the frame is unsupported; the setpoint is then
    rejected.
    """

    position_enu_m: np.ndarray = field(default_factory=_nan3)
    vel_enu_m_s: np.ndarray = field(default_factory=_nan3)
    acc_enu_m_s2: np.ndarray = field(default_factory=_nan3)
    yaw_rad: float = math.nan
    yaw_rate_rad_s: float = math.nan
    error: str | None = None


@dataclass(frozen=True)
class AttitudeTarget:
    """An offboard attitude (or body-rate) and thrust setpoint.

    ``quat_wxyz`` (4,): attitude body (FLU) to world (ENU), ``None`` = body-rate mode.
    ``body_rates_rad_s`` (3,): body FLU [rad/s] (used in body-rate mode). ``thrust_fraction``:
    collective thrust as a fraction of the maximum, in [0, 1] (MAVLink's normalized thrust).
    ``yaw_rate_rad_s``: yaw-rate feed-forward about world +z in attitude mode [rad/s], NaN =
    none. ``error``: set by the adapter for a field it could not use.
    """

    quat_wxyz: np.ndarray | None
    body_rates_rad_s: np.ndarray | None
    thrust_fraction: float
    yaw_rate_rad_s: float = math.nan
    error: str | None = None


@dataclass(frozen=True)
class ManualInput:
    """Normalized stick input (MANUAL_CONTROL), each in [-1, 1]: ``forward`` (pitch),
    ``left`` (roll), ``up`` (throttle, 0 = centre/hover), ``yaw_ccw`` (yaw stick,
    counter-clockwise seen from above positive)."""

    forward: float
    left: float
    up: float
    yaw_ccw: float


@dataclass(frozen=True)
class StatusText:
    """A STATUSTEXT to send: ``severity`` and ``text`` (ASCII; the adapter cuts it to 50
    characters)."""

    severity: Severity
    text: str


@dataclass(frozen=True)
class AutopilotStatus:
    """What the heartbeat, EXTENDED_SYS_STATE and HOME_POSITION report.

    ``armed``; ``mode``; ``base_mode``, ``custom_mode``, ``system_status`` (HEARTBEAT);
    ``landed_state`` (EXTENDED_SYS_STATE); ``failsafe``: a failsafe action is in force;
    ``home_enu_m`` (3,) ENU [m] and ``home_yaw_rad`` [rad]; ``target``: the command being
    flown (``None`` when disarmed).
    """

    armed: bool
    mode: FlightMode
    base_mode: int
    custom_mode: int
    system_status: MavState
    landed_state: LandedState
    failsafe: bool
    home_enu_m: np.ndarray
    home_yaw_rad: float
    target: TrackerCommand | None


@dataclass(frozen=True)
class AutopilotConfig:
    """Settings of :class:`Autopilot` that are not MAVLink parameters.

    ``max_thrust_n``: the collective thrust a normalized thrust of 1 means [N] (4 T_max of the
    vehicle). ``params``: initial parameter values replacing the defaults (name, value).
    ``manual_timeout_s``: MANUAL_CONTROL older than this counts as centred sticks [s].
    ``takeoff_tolerance_m``: take-off is complete this close below its altitude [m].
    ``home_radius_m``: RTL starts its descent this close to home horizontally [m].
    ``statustext_interval_s``: at most one rejected-setpoint STATUSTEXT per this interval [s].
    """

    max_thrust_n: float = 34.2
    params: tuple[tuple[str, float], ...] = ()
    manual_timeout_s: float = 0.5
    takeoff_tolerance_m: float = 0.15
    home_radius_m: float = 0.3
    statustext_interval_s: float = 1.0

    def __post_init__(self) -> None:
        check_positive("autopilot.max_thrust_n", self.max_thrust_n)
        check_positive("autopilot.manual_timeout_s", self.manual_timeout_s)
        check_positive("autopilot.takeoff_tolerance_m", self.takeoff_tolerance_m)
        check_positive("autopilot.home_radius_m", self.home_radius_m)
        check_nonnegative("autopilot.statustext_interval_s", self.statustext_interval_s)
        names = {d.name for d in PARAM_DEFS}
        for entry in self.params:
            if len(entry) != 2 or entry[0] not in names:
                raise ValueError(f"autopilot.params: {entry!r} is not (known name, value)")


# Sanity limits on offboard setpoints (beyond them a setpoint is rejected as out of range).
MAX_SETPOINT_POSITION_M = 1.0e4
MAX_SETPOINT_VELOCITY_M_S = 50.0
MAX_SETPOINT_ACCELERATION_M_S2 = 50.0
MAX_SETPOINT_YAW_RATE_RAD_S = 20.0
MAX_SETPOINT_BODY_RATE_RAD_S = 20.0

_DEADBAND = 0.05
_MAX_YAW_RATE_MANUAL_RAD_S = math.radians(150.0)


class _RtlPhase(Enum):
    CLIMB = 1
    RETURN = 2
    DESCEND = 3


def _lround(x: float) -> int | None:
    """C's lroundf (halves away from zero); ``None`` for a non-finite or huge value."""
    if not math.isfinite(x) or abs(x) > 2.0**31:
        return None
    return int(math.copysign(math.floor(abs(x) + 0.5), x))


def _yaw_of(q: np.ndarray) -> float:
    return quat_to_euler(q)[2]


def _hold(position_enu_m: np.ndarray, yaw_rad: float,
          vel_enu_m_s: np.ndarray | None = None,
          acc_enu_m_s2: np.ndarray | None = None) -> TrajectorySetpoint:
    return TrajectorySetpoint(position_enu_m=np.asarray(position_enu_m, dtype=float),
                              vel_enu_m_s=_nan3() if vel_enu_m_s is None else vel_enu_m_s,
                              acc_enu_m_s2=_nan3() if acc_enu_m_s2 is None else acc_enu_m_s2,
                              yaw_rad=yaw_rad)


class _Ramp:
    """Moves a setpoint to a goal along a straight line with a trapezoidal speed profile
    (bounded speed and acceleration, braking to stop at the goal), so that the controller is
    given positions with a velocity feed-forward it can follow without overshoot."""

    def __init__(self) -> None:
        self.speed = 0.0

    def reset(self) -> None:
        """Start from rest."""
        self.speed = 0.0

    def step(self, current: np.ndarray, goal: np.ndarray, max_speed: float, accel: float,
             dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The next setpoint (3,), its velocity (3,) and acceleration (3,) after ``dt`` [s];
        the goal and zeros once there."""
        delta = goal - current
        dist = float(np.linalg.norm(delta))
        previous = self.speed
        if dist < 1e-6 or dt <= 0.0:
            self.speed = 0.0 if dist < 1e-6 else self.speed
            return (goal.copy() if dist < 1e-6 else current.copy()), np.zeros(3), np.zeros(3)
        self.speed = min(previous + accel * dt, max_speed, math.sqrt(2.0 * accel * dist))
        step = self.speed * dt
        if step >= dist:
            self.speed = 0.0
            return goal.copy(), np.zeros(3), np.zeros(3)
        direction = delta / dist
        return (current + direction * step, direction * self.speed,
                direction * ((self.speed - previous) / dt))


RAMP_ACCEL_M_S2 = 1.0
"""Acceleration of the take-off, RTL and reposition setpoint ramps [m/s²] (PX4 shapes these
with its jerk-limited trajectory generator; a trapezoid is enough here)."""


class Autopilot:
    """The PX4-like autopilot logic (module docstring).

    ``config``: :class:`AutopilotConfig`. ``now_s``: the boot time on the sim clock [s].
    ``home_enu_m`` (3,) and ``home_yaw_rad``: the initial home (the vehicle's resting pose).
    Feed it the vehicle's state with :meth:`update` at the controller rate and MAVLink input
    through the ``handle_*`` / ``on_*`` methods; every call takes the current sim time.
    """

    def __init__(self, config: AutopilotConfig | None = None, *, now_s: float = 0.0,
                 home_enu_m: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0),
                 home_yaw_rad: float = 0.0
                 ) -> None:
        self.config = config if config is not None else AutopilotConfig()
        self.params = Parameters(dict(self.config.params))
        self._armed = False
        self._mode = FlightMode.POSCTL
        self._failsafe = False
        self._terminated = False
        self._home = np.array(home_enu_m, dtype=float)
        self._home_yaw = float(home_yaw_rad)
        self._state: VehicleState | None = None
        self._landed = True
        self._armed_at = -math.inf
        self._airborne_since_arming = False
        self._landed_at: float | None = None
        self._hold_pos = self._home.copy()
        self._hold_yaw = self._home_yaw
        self._goal: np.ndarray | None = None
        self._goal_speed = 0.0
        self._ramp = _Ramp()
        self._takeoff_z = 0.0
        self._takeoff_request = math.nan
        self._requested_takeoff_z = math.nan
        self._rtl_phase = _RtlPhase.CLIMB
        self._rtl_z = 0.0
        self._offboard_sp: PositionTarget | AttitudeTarget | None = None
        self._offboard_sp_time = -math.inf
        self._offboard_invalid = False
        self._manual: ManualInput | None = None
        self._manual_time = -math.inf
        self._last_update: float | None = None
        self._last_reject_text = -math.inf
        self._texts: list[StatusText] = []
        self._target: TrackerCommand | None = None
        self.rejected_setpoints = 0
        """How many offboard setpoints were rejected (not finite, out of range, ...)."""
        self.accepted_setpoints = 0
        """How many offboard setpoints were accepted."""

    # ----------------------------------------------------------------------------------------
    # State
    # ----------------------------------------------------------------------------------------

    @property
    def armed(self) -> bool:
        """Whether the motors are armed."""
        return self._armed

    @property
    def mode(self) -> FlightMode:
        """The flight mode."""
        return self._mode

    @property
    def failsafe(self) -> bool:
        """Whether a failsafe action is in force (cleared by a user mode change or disarm)."""
        return self._failsafe

    @property
    def home_enu_m(self) -> np.ndarray:
        """Home position (3,) ENU [m] (a copy)."""
        return self._home.copy()

    @property
    def home_yaw_rad(self) -> float:
        """Heading at home [rad]."""
        return self._home_yaw

    @property
    def landed_state(self) -> LandedState:
        """MAV_LANDED_STATE as EXTENDED_SYS_STATE reports it."""
        if self._landed:
            return LandedState.ON_GROUND
        if not self._armed:
            return LandedState.IN_AIR
        if self._mode is FlightMode.TAKEOFF:
            return LandedState.TAKEOFF
        if self._mode is FlightMode.LAND or (self._mode is FlightMode.RTL
                                             and self._rtl_phase is _RtlPhase.DESCEND):
            return LandedState.LANDING
        return LandedState.IN_AIR

    @property
    def system_status(self) -> MavState:
        """HEARTBEAT system_status: STANDBY disarmed, ACTIVE armed, CRITICAL during a
        failsafe, FLIGHT_TERMINATION after termination."""
        if self._terminated:
            return MavState.FLIGHT_TERMINATION
        if self._failsafe:
            return MavState.CRITICAL
        return MavState.ACTIVE if self._armed else MavState.STANDBY

    def status(self) -> AutopilotStatus:
        """The :class:`AutopilotStatus` now."""
        return AutopilotStatus(
            armed=self._armed, mode=self._mode, base_mode=self._mode.base_mode(self._armed),
            custom_mode=self._mode.custom_mode, system_status=self.system_status,
            landed_state=self.landed_state, failsafe=self._failsafe,
            home_enu_m=self._home.copy(), home_yaw_rad=self._home_yaw, target=self._target)

    def pop_status_texts(self) -> list[StatusText]:
        """The STATUSTEXTs queued since the last call (and forget them)."""
        texts, self._texts = self._texts, []
        return texts

    def offboard_signal_ok(self, now_s: float) -> bool:
        """Whether the last valid offboard setpoint is younger than COM_OF_LOSS_T."""
        return (self._offboard_sp is not None
                and now_s - self._offboard_sp_time <= float(self.params.get("COM_OF_LOSS_T")))

    def _say(self, severity: Severity, text: str) -> None:
        self._texts.append(StatusText(severity, text))

    def _position(self) -> np.ndarray:
        if self._state is None:
            return self._home.copy()
        return np.asarray(self._state.position_enu_m, dtype=float).copy()

    def _yaw(self) -> float:
        if self._state is None:
            return self._home_yaw
        return _yaw_of(np.asarray(self._state.quat_wxyz, dtype=float))

    # ----------------------------------------------------------------------------------------
    # Modes
    # ----------------------------------------------------------------------------------------

    def _set_mode(self, mode: FlightMode, *, user: bool) -> None:
        """Enter ``mode`` (from its current state); a user request ends a failsafe."""
        if user:
            self._failsafe = False
        self._mode = mode
        pos, yaw = self._position(), self._yaw()
        self._hold_pos, self._hold_yaw = pos, yaw
        self._goal = None
        self._ramp.reset()
        if mode is FlightMode.TAKEOFF:
            self._takeoff_request = self._requested_takeoff_z
            self._requested_takeoff_z = math.nan
            self._takeoff_z = self._takeoff_altitude(say=True)
            if not self._landed and pos[2] >= self._takeoff_z - self.config.takeoff_tolerance_m:
                self._say(Severity.INFO, "Already higher than takeoff altitude")
                self._mode = FlightMode.HOLD
        elif mode is FlightMode.RTL:
            self._rtl_phase = _RtlPhase.CLIMB
            self._rtl_z = max(float(pos[2]),
                              float(self._home[2]) + float(self.params.get("RTL_RETURN_ALT")))
        elif mode is FlightMode.OFFBOARD:
            self._offboard_invalid = False

    def _takeoff_altitude(self, *, say: bool = False) -> float:
        """World z [m] to take off to: the requested one, but at least MIS_TAKEOFF_ALT above
        home (PX4 raises a lower request to that minimum and says so)."""
        minimum = float(self._home[2]) + float(self.params.get("MIS_TAKEOFF_ALT"))
        z = self._takeoff_request
        if not math.isfinite(z):
            return minimum
        if z < minimum - 0.1 and say:
            self._say(Severity.CRITICAL, f"Using minimum takeoff altitude: "
                                         f"{float(self.params.get('MIS_TAKEOFF_ALT')):.2f} m")
        return max(z, minimum)

    def _mode_refusal(self, mode: FlightMode, now_s: float) -> str | None:
        """Why ``mode`` cannot be entered now (``None``: it can)."""
        if mode is FlightMode.OFFBOARD and not self.offboard_signal_ok(now_s):
            return "Switching to Offboard is currently not available: no offboard signal"
        return None

    def _request_mode(self, mode: FlightMode, now_s: float) -> MavResult:
        refusal = self._mode_refusal(mode, now_s)
        if refusal is not None:
            self._say(Severity.CRITICAL, refusal)
            return MavResult.TEMPORARILY_REJECTED
        if mode is not self._mode or self._failsafe:
            self._set_mode(mode, user=True)
        return MavResult.ACCEPTED

    # ----------------------------------------------------------------------------------------
    # Commands
    # ----------------------------------------------------------------------------------------

    def handle_command(self, command: int, params: Sequence[float], now_s: float, *,
                       target_enu_m: Sequence[float] | np.ndarray | None = None,
                       yaw_enu_rad: float = math.nan) -> MavResult:
        """Act on a vehicle command and return its MAV_RESULT, as PX4's Commander does.

        ``command``: the MAV_CMD id. ``params``: its seven parameters (param1..param7; NaN
        where unset). ``target_enu_m`` (3,) ENU [m]: the position the adapter converted from
        param5..param7 (latitude, longitude, altitude AMSL) for NAV_TAKEOFF (only z),
        DO_REPOSITION and DO_SET_HOME; NaN entries were not given. ``yaw_enu_rad``: the
        heading the adapter converted from param4 of DO_REPOSITION and DO_SET_HOME (NaN: keep
        the current one). Commands this autopilot does not know are UNSUPPORTED.
        """
        p = [float(v) for v in (list(params) + [math.nan] * 7)[:7]]
        target = None if target_enu_m is None else np.asarray(target_enu_m, dtype=float)
        if command == MavCmd.COMPONENT_ARM_DISARM:
            return self._cmd_arm_disarm(p, now_s)
        if command == MavCmd.DO_SET_MODE:
            return self._cmd_set_mode(p, now_s)
        if command == MavCmd.NAV_TAKEOFF:
            if target is not None and math.isfinite(float(target[2])):
                self._requested_takeoff_z = float(target[2])
            if self._mode is FlightMode.TAKEOFF:
                self._set_mode(FlightMode.TAKEOFF, user=True)
                return MavResult.ACCEPTED
            return self._request_mode(FlightMode.TAKEOFF, now_s)
        if command == MavCmd.NAV_LAND:
            result = self._request_mode(FlightMode.LAND, now_s)
            if result is MavResult.ACCEPTED:
                self._say(Severity.INFO, "Landing at current position")
            return result
        if command == MavCmd.NAV_RETURN_TO_LAUNCH:
            result = self._request_mode(FlightMode.RTL, now_s)
            if result is MavResult.ACCEPTED:
                self._say(Severity.INFO, "Returning to launch")
            return result
        if command == MavCmd.DO_REPOSITION:
            return self._cmd_reposition(p, target, yaw_enu_rad, now_s)
        if command == MavCmd.DO_SET_HOME:
            return self._cmd_set_home(p, target, yaw_enu_rad)
        return MavResult.UNSUPPORTED

    def _cmd_arm_disarm(self, p: list[float], now_s: float) -> MavResult:
        action = _lround(p[0])
        if action not in (0, 1):
            self._say(Severity.CRITICAL, f"Unsupported ARM_DISARM param: {p[0]:.3f}")
            return MavResult.UNSUPPORTED
        forced = _lround(p[1]) == FORCE_MAGIC
        if action == 1:
            return self.arm(now_s, forced=forced)
        return self.disarm(now_s, forced=forced)

    def arm(self, now_s: float, *, forced: bool = False) -> MavResult:
        """Arm (PX4's rules: not after termination, not in LAND or RTL, in OFFBOARD only with
        an offboard signal; ``forced`` skips the mode checks). Sets home to the current pose
        when landed."""
        if self._armed:
            return MavResult.ACCEPTED
        if self._terminated:
            self._say(Severity.CRITICAL, "Arming denied: flight termination active, restart "
                                         "the SITL")
            return MavResult.TEMPORARILY_REJECTED
        if not forced:
            if self._mode in (FlightMode.LAND, FlightMode.RTL):
                self._say(Severity.CRITICAL, "Arming denied: switch to a mode that allows "
                                             "arming")
                return MavResult.TEMPORARILY_REJECTED
            if self._mode is FlightMode.OFFBOARD and not self.offboard_signal_ok(now_s):
                self._say(Severity.CRITICAL, "Arming denied: no offboard signal")
                return MavResult.TEMPORARILY_REJECTED
        self._armed = True
        self._armed_at = float(now_s)
        self._airborne_since_arming = not self._landed
        self._landed_at = None
        if self._landed:
            self._home = self._position()
            self._home_yaw = self._yaw()
        self._hold_pos, self._hold_yaw = self._position(), self._yaw()
        if self._mode is FlightMode.TAKEOFF:
            self._takeoff_z = self._takeoff_altitude()  # home moved to here
        self._say(Severity.INFO, "Armed by external command")
        return MavResult.ACCEPTED

    def disarm(self, now_s: float, *, forced: bool = False, reason: str = "external command"
               ) -> MavResult:
        """Disarm: refused in the air unless ``forced`` (the motors stop, it falls). Ends a
        failsafe; TAKEOFF, LAND and RTL give way to HOLD."""
        if not self._armed:
            return MavResult.ACCEPTED
        if not self._landed and not forced:
            self._say(Severity.CRITICAL, "Disarming denied: not landed")
            return MavResult.TEMPORARILY_REJECTED
        self._armed = False
        self._failsafe = False
        self._target = None
        if self._mode in (FlightMode.TAKEOFF, FlightMode.LAND, FlightMode.RTL):
            self._set_mode(FlightMode.HOLD, user=False)
        self._say(Severity.INFO, f"Disarmed by {reason}")
        return MavResult.ACCEPTED

    def _cmd_set_mode(self, p: list[float], now_s: float) -> MavResult:
        base = int(p[0]) & 0xFF if math.isfinite(p[0]) else 0
        main = int(p[1]) & 0xFF if math.isfinite(p[1]) else 0
        sub = int(p[2]) & 0xFF if math.isfinite(p[2]) else 0
        return self.set_mode(base, main, sub, now_s)

    def set_mode(self, base_mode: int, main_mode: int, sub_mode: int, now_s: float) -> MavResult:
        """DO_SET_MODE / SET_MODE with PX4's decoding: the custom main and sub modes when
        ``base_mode`` has MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, else the base-mode flags (auto:
        MISSION, manual input + guided: POSCTL). AUTO with sub mode 0 is MISSION. Modes the
        SITL does not fly are TEMPORARILY_REJECTED, as PX4 rejects a mode that cannot run."""
        wanted = _decode_mode(base_mode, main_mode, sub_mode)
        if isinstance(wanted, FlightMode):
            return self._request_mode(wanted, now_s)
        self._say(Severity.CRITICAL, wanted)
        return MavResult.TEMPORARILY_REJECTED

    def _cmd_reposition(self, p: list[float], target: np.ndarray | None, yaw: float,
                        now_s: float) -> MavResult:
        flags = int(p[1]) if math.isfinite(p[1]) else 0
        if flags & REPOSITION_FLAG_CHANGE_MODE:
            result = self._request_mode(FlightMode.HOLD, now_s)
            if result is not MavResult.ACCEPTED:
                return result
        if self._mode is not FlightMode.HOLD:
            return MavResult.ACCEPTED  # PX4: acted on only in Hold
        pos = self._hold_pos
        goal = pos.copy()
        if target is not None:
            goal = np.where(np.isfinite(target), target, pos)
        if not np.all(np.isfinite(goal)):
            return MavResult.DENIED
        self._goal = goal
        speed = p[0]
        self._goal_speed = speed if math.isfinite(speed) and speed > 0 else float(
            self.params.get("MPC_XY_CRUISE"))
        if math.isfinite(yaw):
            self._hold_yaw = float(yaw)
        return MavResult.ACCEPTED

    def _cmd_set_home(self, p: list[float], target: np.ndarray | None, yaw: float
                      ) -> MavResult:
        if math.isfinite(p[0]) and p[0] > 0.5:
            self._home = self._position()
            self._home_yaw = self._yaw()
            return MavResult.ACCEPTED
        if target is None or not np.all(np.isfinite(target)):
            return MavResult.DENIED
        self._home = np.array(target, dtype=float)
        if math.isfinite(yaw):
            self._home_yaw = float(yaw)
        return MavResult.ACCEPTED

    # ----------------------------------------------------------------------------------------
    # Offboard and manual input
    # ----------------------------------------------------------------------------------------

    def on_position_target(self, target: PositionTarget, now_s: float) -> bool:
        """Take an offboard position/velocity/acceleration setpoint; returns whether it was
        accepted. A rejected one is counted, reported (STATUSTEXT) and, in OFFBOARD, makes the
        vehicle hold where it is; it does not refresh the offboard signal."""
        problem = target.error or _check_position_target(target)
        if problem is not None:
            self._reject(problem, now_s)
            return False
        self._accept(target, now_s)
        return True

    def on_attitude_target(self, target: AttitudeTarget, now_s: float) -> bool:
        """Take an offboard attitude or body-rate setpoint with thrust (as
        :meth:`on_position_target`)."""
        problem = target.error or _check_attitude_target(target)
        if problem is not None:
            self._reject(problem, now_s)
            return False
        self._accept(target, now_s)
        return True

    def _accept(self, target: PositionTarget | AttitudeTarget, now_s: float) -> None:
        self.accepted_setpoints += 1
        self._offboard_sp = target
        self._offboard_sp_time = float(now_s)
        self._offboard_invalid = False

    def _reject(self, problem: str, now_s: float) -> None:
        self.rejected_setpoints += 1
        if self._mode is FlightMode.OFFBOARD and not self._offboard_invalid:
            self._offboard_invalid = True
            self._hold_pos, self._hold_yaw = self._position(), self._yaw()
        if now_s - self._last_reject_text >= self.config.statustext_interval_s:
            self._last_reject_text = float(now_s)
            self._say(Severity.WARNING, f"Setpoint rejected: {problem}")

    def on_manual_control(self, manual: ManualInput, now_s: float) -> None:
        """Take stick input (flown in POSCTL); non-finite values count as centred."""
        vals = [v if math.isfinite(v) else 0.0 for v in
                (manual.forward, manual.left, manual.up, manual.yaw_ccw)]
        vals = [min(max(v, -1.0), 1.0) for v in vals]
        self._manual = ManualInput(*vals)
        self._manual_time = float(now_s)

    # ----------------------------------------------------------------------------------------
    # The periodic update
    # ----------------------------------------------------------------------------------------

    def update(self, now_s: float, state: VehicleState, landed: bool) -> TrackerCommand | None:
        """Advance the logic to ``now_s`` [s] with the vehicle's ``state`` and whether it is
        ``landed`` (resting on the ground), and return what the controller should fly:
        ``None`` when disarmed, :class:`~sitl.tracker.Idle` on the ground, else a
        :class:`~sitl.tracker.TrajectorySetpoint` or :class:`~sitl.tracker.AttitudeSetpoint`.
        """
        now_s = float(now_s)
        dt = 0.0 if self._last_update is None else min(max(now_s - self._last_update, 0.0), 0.1)
        self._last_update = now_s
        self._state = state
        self._landed = bool(landed)
        if self._armed:
            if not self._landed:
                self._airborne_since_arming = True
                self._landed_at = None
            elif self._airborne_since_arming and self._landed_at is None:
                self._landed_at = now_s
        self._check_offboard_loss(now_s)
        self._check_auto_disarm(now_s)
        if not self._armed:
            self._target = None
            return None
        self._target = self._fly(now_s, dt)
        return self._target

    def _check_offboard_loss(self, now_s: float) -> None:
        if self._mode is not FlightMode.OFFBOARD or self.offboard_signal_ok(now_s):
            return
        if not self._armed:
            self._set_mode(FlightMode.HOLD, user=False)
            return
        action = int(self.params.get("COM_OBL_RC_ACT"))
        names = {0: "Position", 1: "Position", 2: "Position", 3: "Return", 4: "Land",
                 5: "Hold", 6: "Terminate", 7: "Disarm"}
        self._say(Severity.CRITICAL, f"Failsafe activated: no offboard signal, "
                                     f"{names.get(action, 'Hold')}")
        if action in (6, 7):
            if action == 6:
                self._terminated = True
            self.disarm(now_s, forced=True, reason="failsafe")
            self._set_mode(FlightMode.HOLD, user=False)
            return
        mode = {3: FlightMode.RTL, 4: FlightMode.LAND, 5: FlightMode.HOLD}.get(
            action, FlightMode.POSCTL)
        self._set_mode(mode, user=False)
        self._failsafe = True

    def _check_auto_disarm(self, now_s: float) -> None:
        if not self._armed or not self._landed:
            return
        if not self._airborne_since_arming:
            limit = float(self.params.get("COM_DISARM_PRFLT"))
            if limit > 0 and now_s - self._armed_at >= limit:
                self.disarm(now_s, reason="auto preflight disarming")
        elif self._landed_at is not None:
            limit = float(self.params.get("COM_DISARM_LAND"))
            if limit > 0 and now_s - self._landed_at >= limit:
                self.disarm(now_s, reason="auto disarm on land")

    def _fly(self, now_s: float, dt: float) -> TrackerCommand:
        mode = self._mode
        if mode is FlightMode.OFFBOARD:
            return self._fly_offboard()
        if mode is FlightMode.TAKEOFF:
            return self._fly_takeoff(dt)
        if mode is FlightMode.LAND:
            return self._fly_land(self._hold_pos)
        if mode is FlightMode.RTL:
            return self._fly_rtl(dt)
        if mode is FlightMode.POSCTL:
            return self._fly_posctl(now_s, dt)
        return self._fly_hold(dt)

    def _fly_hold(self, dt: float) -> TrackerCommand:
        if self._landed:
            return Idle()
        vel = acc = None
        if self._goal is not None:
            self._hold_pos, vel, acc = self._ramp.step(self._hold_pos, self._goal,
                                                       self._goal_speed, RAMP_ACCEL_M_S2, dt)
            if not np.any(vel):
                self._goal = None
        return _hold(self._hold_pos, self._hold_yaw, vel, acc)

    def _fly_takeoff(self, dt: float) -> TrackerCommand:
        target_z = self._takeoff_z
        reached = self._position()[2] >= target_z - self.config.takeoff_tolerance_m
        if self._hold_pos[2] >= target_z - 1e-9 and reached and not self._landed:
            self._hold_pos[2] = target_z
            self._mode = FlightMode.HOLD  # take-off done: Hold at the take-off point
            self._say(Severity.INFO, "Takeoff complete")
            return _hold(self._hold_pos, self._hold_yaw)
        goal = np.array([self._hold_pos[0], self._hold_pos[1], max(target_z, self._hold_pos[2])])
        self._hold_pos, vel, acc = self._ramp.step(self._hold_pos, goal,
                                                   float(self.params.get("MPC_TKO_SPEED")),
                                                   RAMP_ACCEL_M_S2, dt)
        return _hold(self._hold_pos, self._hold_yaw, vel, acc)

    def _fly_land(self, over: np.ndarray) -> TrackerCommand:
        if self._landed:
            return Idle()
        speed = float(self.params.get("MPC_LAND_SPEED"))
        return TrajectorySetpoint(position_enu_m=np.array([over[0], over[1], math.nan]),
                                  vel_enu_m_s=np.array([math.nan, math.nan, -speed]),
                                  yaw_rad=self._hold_yaw)

    def _fly_rtl(self, dt: float) -> TrackerCommand:
        if self._landed and self._rtl_phase is not _RtlPhase.DESCEND:
            return Idle()
        if self._rtl_phase is _RtlPhase.CLIMB:
            goal = np.array([self._hold_pos[0], self._hold_pos[1], self._rtl_z])
            self._hold_pos, vel, acc = self._ramp.step(self._hold_pos, goal,
                                                       float(self.params.get("MPC_TKO_SPEED")),
                                                       RAMP_ACCEL_M_S2, dt)
            if not np.any(vel) and self._position()[2] >= self._rtl_z - \
                    self.config.takeoff_tolerance_m:
                self._rtl_phase = _RtlPhase.RETURN
                self._ramp.reset()
            return _hold(self._hold_pos, self._hold_yaw, vel, acc)
        if self._rtl_phase is _RtlPhase.RETURN:
            goal = np.array([self._home[0], self._home[1], self._rtl_z])
            self._hold_pos, vel, acc = self._ramp.step(self._hold_pos, goal,
                                                       float(self.params.get("MPC_XY_CRUISE")),
                                                       RAMP_ACCEL_M_S2, dt)
            horizontal = float(np.linalg.norm(self._position()[:2] - self._home[:2]))
            if not np.any(vel) and horizontal <= self.config.home_radius_m:
                self._rtl_phase = _RtlPhase.DESCEND
            return _hold(self._hold_pos, self._hold_yaw, vel, acc)
        return self._fly_land(self._home)

    def _fly_posctl(self, now_s: float, dt: float) -> TrackerCommand:
        manual = self._manual if now_s - self._manual_time <= self.config.manual_timeout_s \
            else None
        sticks = [0.0, 0.0, 0.0, 0.0] if manual is None else [
            0.0 if abs(v) < _DEADBAND else v
            for v in (manual.forward, manual.left, manual.up, manual.yaw_ccw)]
        if not any(sticks):
            if self._landed:
                return Idle()
            return _hold(self._hold_pos, self._hold_yaw)
        forward, left, up, yaw_ccw = sticks
        if self._landed and up <= 0.0:
            return Idle()
        yaw = self._yaw()
        speed = float(self.params.get("MPC_VEL_MANUAL"))
        climb = float(self.params.get("MPC_Z_VEL_MAX_UP"))
        c, s = math.cos(yaw), math.sin(yaw)
        vel = np.array([(c * forward - s * left) * speed, (s * forward + c * left) * speed,
                        up * climb])
        self._hold_pos = self._position()
        self._hold_yaw = self._yaw()
        yaw_rate = yaw_ccw * _MAX_YAW_RATE_MANUAL_RAD_S
        return TrajectorySetpoint(vel_enu_m_s=vel,
                                  yaw_rate_rad_s=yaw_rate if yaw_rate else math.nan)

    def _fly_offboard(self) -> TrackerCommand:
        sp = self._offboard_sp
        if self._offboard_invalid or sp is None:
            if self._landed:
                return Idle()
            return _hold(self._hold_pos, self._hold_yaw)
        if isinstance(sp, AttitudeTarget):
            return AttitudeSetpoint(thrust_n=sp.thrust_fraction * self.config.max_thrust_n,
                                    quat_wxyz=sp.quat_wxyz, body_rates_rad_s=sp.body_rates_rad_s,
                                    yaw_rate_rad_s=sp.yaw_rate_rad_s)
        return TrajectorySetpoint(position_enu_m=sp.position_enu_m, vel_enu_m_s=sp.vel_enu_m_s,
                                  acc_enu_m_s2=sp.acc_enu_m_s2, yaw_rad=sp.yaw_rad,
                                  yaw_rate_rad_s=sp.yaw_rate_rad_s)


def _decode_mode(base_mode: int, main_mode: int, sub_mode: int) -> FlightMode | str:
    """The mode DO_SET_MODE asks for (PX4's decoding), or why it cannot be flown."""
    if base_mode & MODE_FLAG_CUSTOM_MODE_ENABLED:
        if main_mode == Px4MainMode.AUTO:
            if sub_mode in (0, Px4AutoSubMode.MISSION):
                return "Switching to Mission is currently not possible: no mission"
            mode = FlightMode.from_custom_mode((main_mode << 16) | (sub_mode << 24))
            return mode if mode is not None else "Unsupported auto mode"
        if main_mode in (Px4MainMode.POSCTL, Px4MainMode.OFFBOARD):
            mode = FlightMode.from_custom_mode(main_mode << 16)
            if mode is not None:
                return mode
        if main_mode in (Px4MainMode.MANUAL, Px4MainMode.ALTCTL, Px4MainMode.ACRO,
                         Px4MainMode.STABILIZED):
            name = Px4MainMode(main_mode).name.capitalize()
            return f"Switching to {name} is currently not possible: no manual control"
        return f"Unsupported main mode {main_mode}"
    if base_mode & MODE_FLAG_AUTO_ENABLED:
        return "Switching to Mission is currently not possible: no mission"
    if base_mode & MODE_FLAG_MANUAL_INPUT_ENABLED and base_mode & MODE_FLAG_GUIDED_ENABLED:
        return FlightMode.POSCTL
    return "Switching to Manual is currently not possible: no manual control"


def _check_position_target(sp: PositionTarget) -> str | None:
    """Why the tracker cannot fly ``sp`` (``None`` if it can)."""
    arrays = {"position": (sp.position_enu_m, MAX_SETPOINT_POSITION_M),
              "velocity": (sp.vel_enu_m_s, MAX_SETPOINT_VELOCITY_M_S),
              "acceleration": (sp.acc_enu_m_s2, MAX_SETPOINT_ACCELERATION_M_S2)}
    controlled = np.zeros(3, dtype=bool)
    for name, (value, limit) in arrays.items():
        arr = np.asarray(value, dtype=float).reshape(-1)
        if arr.shape != (3,):
            return f"{name} must have 3 entries"
        if np.any(np.isinf(arr)):
            return f"{name} is not finite"
        if np.nanmax(np.abs(arr), initial=0.0) > limit:
            return f"{name} out of range (> {limit:g})"
        finite = np.isfinite(arr)
        if finite[0] != finite[1]:
            return f"{name}: x and y must be set together"
        controlled |= finite
    if not np.any(controlled):
        return "no position, velocity or acceleration is set"
    if not np.all(controlled):
        return f"axis {'xyz'[int(np.flatnonzero(~controlled)[0])]} is not controlled"
    if math.isinf(sp.yaw_rad) or (math.isfinite(sp.yaw_rad) and abs(sp.yaw_rad) > 1.0e3):
        return "yaw is out of range"
    if math.isinf(sp.yaw_rate_rad_s) or abs(sp.yaw_rate_rad_s) > MAX_SETPOINT_YAW_RATE_RAD_S:
        return "yaw rate is out of range"
    return None


def _check_attitude_target(sp: AttitudeTarget) -> str | None:
    """Why the tracker cannot fly ``sp`` (``None`` if it can)."""
    if not (math.isfinite(sp.thrust_fraction) and 0.0 <= sp.thrust_fraction <= 1.0):
        return f"thrust {sp.thrust_fraction!r} is not in [0, 1]"
    if sp.quat_wxyz is None and sp.body_rates_rad_s is None:
        return "neither attitude nor body rates are set"
    if sp.quat_wxyz is not None:
        q = np.asarray(sp.quat_wxyz, dtype=float).reshape(-1)
        if q.shape != (4,) or not np.all(np.isfinite(q)):
            return "attitude quaternion is not finite"
        if abs(float(np.linalg.norm(q)) - 1.0) > 0.1:
            return "attitude quaternion is not a unit quaternion"
    if sp.body_rates_rad_s is not None:
        w = np.asarray(sp.body_rates_rad_s, dtype=float).reshape(-1)
        if w.shape != (3,) or not np.all(np.isfinite(w)):
            return "body rates are not finite"
        if float(np.max(np.abs(w))) > MAX_SETPOINT_BODY_RATE_RAD_S:
            return "body rates are out of range"
    if math.isinf(sp.yaw_rate_rad_s) or abs(sp.yaw_rate_rad_s) > MAX_SETPOINT_YAW_RATE_RAD_S:
        return "yaw rate is out of range"
    return None
