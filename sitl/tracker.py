"""A PX4-like setpoint tracker: the multicopter position, attitude and rate controllers and the
mixer of PX4, from a position / velocity / acceleration / attitude setpoint to rotor thrusts.

The cascade (one :meth:`SetpointTracker.update` per control tick, time passed in)::

    position P ─► velocity PID ─► acceleration ─► thrust vector ─► attitude (quaternion P)
      (+ velocity feed-forward)  (+ acceleration feed-forward)       ─► body-rate PID
      ─► normalized torques ─► moments ─► mixer (7) with PX4's sequential desaturation
      ─► rotor thrusts T₁..T₄ [N]

It follows PX4's ``PositionControl`` (v1.14), ``AttitudeControl``, ``RateControl`` and
``ControlAllocationSequentialDesaturation`` (airmode off), written in ENU z up / body FLU
instead of NED / FRD, and with two deliberate differences:

* thrust is physical: the collective thrust is m ‖a + g e₃‖ [N] from the vehicle's mass (PX4
  scales by an estimated normalized hover thrust), and PX4's normalized limits
  (MPC_THR_MIN, MPC_THR_MAX, MPC_THR_XY_MARG) are fractions of the maximum collective thrust
  4 T_max;
* the acceleration setpoint (PID + feed-forward) is clipped to ``max_acc_xy_m_s2`` and
  [-``max_acc_down_m_s2``, ``max_acc_up_m_s2``] (PX4 applies MPC_ACC_* in its setpoint
  generators, which an offboard setpoint bypasses); the horizontal tracking anti-windup sees
  the clip like any other saturation.

The rate controller's output is PX4's normalized torque; it becomes a moment [N m] through
PX4's normalization of the quad-X allocation (``CA_..._NORMALIZE_RPY``): a unit roll or pitch
torque moves each rotor's thrust by ±T_max/√2 (2 l T_max N m for a quad X), a unit yaw torque
by ±T_max (4 (k_m/k_f) T_max N m). This is what makes PX4's rate gains (MC_ROLLRATE_P 0.15 …)
meaningful here.

The D terms act on derivatives of the measurements, as in PX4: the velocity D term on the
finite-differenced velocity through a first-order low-pass (MPC_VELD_LP), the rate D term on
the differenced body rates (IMU_DGYRO_CUTOFF); ``VehicleState.acc_enu_m_s2`` is not needed.
With PX4's PI gains, a large velocity or rate step overshoots a little and the integrator then
unwinds with a time constant of a few seconds (velocity) or about a second (rates); position
setpoints with feed-forward, the guidance's normal use, are tracked tightly.

Modes (the command passed to :meth:`SetpointTracker.update`):

* :class:`TrajectorySetpoint`: position, velocity and acceleration, each per axis optional
  (NaN = not controlled, as PX4's ``trajectory_setpoint``); position + yaw hold, position with
  velocity and acceleration feed-forward (a :class:`tacflight.messages.Setpoint`), velocity
  only, acceleration only; yaw (with the yaw rate as feed-forward) or yaw rate only;
* :class:`AttitudeSetpoint`: attitude quaternion + collective thrust (SET_ATTITUDE_TARGET), or
  body rates + thrust when the attitude is left out;
* :class:`Idle`: armed, every rotor at T_min (integrators reset). Disarming is the vehicle's
  (:meth:`sitl.quadrotor.Quadrotor.disarm`).

Pure numpy, no clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tacflight.messages import Setpoint, VehicleState, quat_multiply, quat_to_matrix
from tacflight.params import VehicleParams, check_nonnegative, check_positive, check_range
from tacflight.trajectory.flatness import GRAVITY_M_S2, mixer_matrix

_E3 = np.array([0.0, 0.0, 1.0])
_NAN3 = (math.nan, math.nan, math.nan)
_MAX_DT_S = 0.1
"""A gap between updates longer than this [s] restarts the filters and skips integration."""
_RATE_I_RELAX_RAD_S = math.radians(400.0)
"""PX4 RateControl: the I gain is scaled by max(0, 1 - (e / 400°/s)²) for a rate error e."""
_MIN_YAW_MARGIN = 0.15
"""PX4 mixer: yaw may push the rotors this fraction of the range above T_max before the
thrust is reduced."""


# --------------------------------------------------------------------------------------------
# Gains
# --------------------------------------------------------------------------------------------


def _check_triple(name: str, value: tuple[float, float, float], positive: bool) -> None:
    if len(value) != 3:
        raise ValueError(f"{name} must have 3 entries (roll, pitch, yaw), got {value!r}")
    for i, v in enumerate(value):
        (check_positive if positive else check_nonnegative)(f"{name}[{i}]", v)


@dataclass(frozen=True)
class TrackerGains:
    """Gains and limits of :class:`SetpointTracker`, PX4 parameter names in brackets.

    The defaults are PX4's multicopter defaults (v1.14), which fly the default
    :class:`~tacflight.params.VehicleParams` (an x500-like 1.5 kg quad) well; the triples are
    (roll, pitch, yaw) i.e. body (x, y, z).
    """

    pos_xy_p: float = 0.95
    """Horizontal position gain [1/s] (MPC_XY_P). > 0. Default 0.95."""
    pos_z_p: float = 1.0
    """Vertical position gain [1/s] (MPC_Z_P). > 0. Default 1.0."""
    vel_xy_p: float = 1.8
    """Horizontal velocity P gain [(m/s²)/(m/s)] (MPC_XY_VEL_P_ACC). > 0. Default 1.8."""
    vel_xy_i: float = 0.4
    """Horizontal velocity I gain [(m/s²)/m] (MPC_XY_VEL_I_ACC). >= 0. Default 0.4."""
    vel_xy_d: float = 0.2
    """Horizontal velocity D gain [(m/s²)/(m/s²)] (MPC_XY_VEL_D_ACC). >= 0. Default 0.2."""
    vel_z_p: float = 4.0
    """Vertical velocity P gain [(m/s²)/(m/s)] (MPC_Z_VEL_P_ACC). > 0. Default 4.0."""
    vel_z_i: float = 2.0
    """Vertical velocity I gain [(m/s²)/m] (MPC_Z_VEL_I_ACC). >= 0. Default 2.0."""
    vel_z_d: float = 0.0
    """Vertical velocity D gain [(m/s²)/(m/s²)] (MPC_Z_VEL_D_ACC). >= 0. Default 0."""
    vel_deriv_cutoff_hz: float = 5.0
    """Cut-off of the low-pass filter on the velocity derivative used by the D terms [Hz]
    (MPC_VELD_LP). > 0. Default 5."""
    max_vel_xy_m_s: float = 12.0
    """Horizontal speed limit [m/s] (MPC_XY_VEL_MAX). > 0. Default 12."""
    max_vel_up_m_s: float = 3.0
    """Climb rate limit [m/s] (MPC_Z_VEL_MAX_UP). > 0. Default 3."""
    max_vel_down_m_s: float = 1.5
    """Descent rate limit [m/s] (MPC_Z_VEL_MAX_DN). > 0. Default 1.5."""
    max_acc_xy_m_s2: float = 5.0
    """Horizontal acceleration limit [m/s²] (the role of MPC_ACC_HOR_MAX). > 0. Default 5."""
    max_acc_up_m_s2: float = 4.0
    """Upward acceleration limit [m/s²] (MPC_ACC_UP_MAX). > 0. Default 4."""
    max_acc_down_m_s2: float = 3.0
    """Downward acceleration limit [m/s²] (MPC_ACC_DOWN_MAX). > 0. Default 3."""
    max_tilt_rad: float = math.radians(45.0)
    """Largest angle between body z and the vertical [rad] (MPC_TILTMAX_AIR). In (0, π/2).
    Default 45°."""
    thrust_min_fraction: float = 0.05
    """Least collective thrust in position modes, a fraction of 4 T_max (MPC_THR_MIN); never
    below 4 T_min. In [0, 1). Default 0.05."""
    thrust_max_fraction: float = 1.0
    """Largest collective thrust, a fraction of 4 T_max (MPC_THR_MAX). In (0, 1]. Default 1."""
    thrust_xy_margin_fraction: float = 0.3
    """Horizontal thrust kept free when the vertical thrust saturates, a fraction of 4 T_max
    (MPC_THR_XY_MARG). In [0, 0.5]. Default 0.3."""
    decouple_acc: bool = False
    """Tilt from the horizontal acceleration and g only, ignoring the vertical acceleration
    setpoint (MPC_ACC_DECOUPLE). Default false: the exact inversion of (8b), so acceleration
    feed-forward from the planner is flown as planned."""
    attitude_p: tuple[float, float, float] = (6.5, 6.5, 2.8)
    """Attitude P gains [(rad/s)/rad] (MC_ROLL_P, MC_PITCH_P, MC_YAW_P). > 0.
    Default (6.5, 6.5, 2.8)."""
    yaw_weight: float = 0.4
    """Weight of the yaw error against roll/pitch in the attitude error (MC_YAW_WEIGHT): the
    yaw part of a large attitude error is corrected after the tilt. In (0, 1]. Default 0.4."""
    max_rates_rad_s: tuple[float, float, float] = (
        math.radians(220.0), math.radians(220.0), math.radians(200.0))
    """Body rate limits [rad/s] (MC_ROLLRATE_MAX, MC_PITCHRATE_MAX, MC_YAWRATE_MAX). > 0.
    Default (220, 220, 200) °/s."""
    rate_p: tuple[float, float, float] = (0.15, 0.15, 0.2)
    """Rate P gains [normalized torque/(rad/s)] (MC_ROLLRATE_P, MC_PITCHRATE_P, MC_YAWRATE_P).
    > 0. Default (0.15, 0.15, 0.2)."""
    rate_i: tuple[float, float, float] = (0.2, 0.2, 0.1)
    """Rate I gains [normalized torque/rad] (MC_*RATE_I). >= 0. Default (0.2, 0.2, 0.1)."""
    rate_d: tuple[float, float, float] = (0.003, 0.003, 0.0)
    """Rate D gains [normalized torque/(rad/s²)] (MC_*RATE_D). >= 0. Default
    (0.003, 0.003, 0)."""
    rate_ff: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Rate feed-forward gains [normalized torque/(rad/s)] (MC_*RATE_FF). >= 0. Default 0."""
    rate_int_limit: tuple[float, float, float] = (0.3, 0.3, 0.3)
    """Rate integrator limits [normalized torque] (MC_RR_INT_LIM, MC_PR_INT_LIM,
    MC_YR_INT_LIM). >= 0. Default 0.3."""
    rate_deriv_cutoff_hz: float = 30.0
    """Cut-off of the low-pass filter on the body-rate derivative used by the D terms [Hz]
    (IMU_DGYRO_CUTOFF). > 0. Default 30."""

    def __post_init__(self) -> None:
        p = "tracker"
        for name in ("pos_xy_p", "pos_z_p", "vel_xy_p", "vel_z_p", "vel_deriv_cutoff_hz",
                     "max_vel_xy_m_s", "max_vel_up_m_s", "max_vel_down_m_s", "max_acc_xy_m_s2",
                     "max_acc_up_m_s2", "max_acc_down_m_s2", "rate_deriv_cutoff_hz"):
            check_positive(f"{p}.{name}", getattr(self, name))
        for name in ("vel_xy_i", "vel_xy_d", "vel_z_i", "vel_z_d"):
            check_nonnegative(f"{p}.{name}", getattr(self, name))
        check_range(f"{p}.max_tilt_rad", self.max_tilt_rad, 0.0, math.pi / 2,
                    lo_open=True, hi_open=True)
        check_range(f"{p}.thrust_min_fraction", self.thrust_min_fraction, 0.0, 1.0,
                    hi_open=True)
        check_range(f"{p}.thrust_max_fraction", self.thrust_max_fraction, 0.0, 1.0,
                    lo_open=True)
        if not self.thrust_max_fraction > self.thrust_min_fraction:
            raise ValueError(f"{p}.thrust_max_fraction must be > {p}.thrust_min_fraction, got "
                             f"{self.thrust_max_fraction!r}")
        check_range(f"{p}.thrust_xy_margin_fraction", self.thrust_xy_margin_fraction, 0.0, 0.5)
        check_range(f"{p}.yaw_weight", self.yaw_weight, 0.0, 1.0, lo_open=True)
        for name in ("attitude_p", "max_rates_rad_s", "rate_p"):
            _check_triple(f"{p}.{name}", getattr(self, name), positive=True)
        for name in ("rate_i", "rate_d", "rate_ff", "rate_int_limit"):
            _check_triple(f"{p}.{name}", getattr(self, name), positive=False)


# --------------------------------------------------------------------------------------------
# Commands
# --------------------------------------------------------------------------------------------


def _vec3(value: object) -> np.ndarray:
    arr = np.array(value, dtype=float).reshape(-1)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class TrajectorySetpoint:
    """A position / velocity / acceleration / yaw setpoint (PX4's ``trajectory_setpoint``).

    ``position_enu_m`` (3,) ENU [m], ``vel_enu_m_s`` (3,) [m/s], ``acc_enu_m_s2`` (3,) [m/s²]:
    NaN entries are not controlled. Where a position is set, a velocity or acceleration on
    the same axis is feed-forward; where only a velocity is set, the axis is velocity
    controlled; where only an acceleration, acceleration controlled. Every axis needs at least
    one, and x and y must be controlled alike. ``yaw_rad`` [rad] (0 along +x, CCW): the
    heading, with ``yaw_rate_rad_s`` [rad/s] as feed-forward; NaN yaw with a yaw rate: the
    heading is the integral of the rate; both NaN: the heading is held (the last heading
    setpoint, or the heading the vehicle had when the kind of command changed). Raises
    ``ValueError`` naming the field on bad input.
    """

    position_enu_m: np.ndarray = field(default_factory=lambda: _vec3(_NAN3))
    vel_enu_m_s: np.ndarray = field(default_factory=lambda: _vec3(_NAN3))
    acc_enu_m_s2: np.ndarray = field(default_factory=lambda: _vec3(_NAN3))
    yaw_rad: float = math.nan
    yaw_rate_rad_s: float = math.nan

    def __post_init__(self) -> None:
        for name in ("position_enu_m", "vel_enu_m_s", "acc_enu_m_s2"):
            arr = _vec3(getattr(self, name))
            if arr.shape != (3,) or np.any(np.isinf(arr)):
                raise ValueError(f"setpoint {name} must be 3 numbers (NaN = unset), got {arr}")
            object.__setattr__(self, name, arr)
        for name in ("position_enu_m", "vel_enu_m_s", "acc_enu_m_s2"):
            finite = np.isfinite(getattr(self, name))
            if finite[0] != finite[1]:
                raise ValueError(f"setpoint {name}: x and y must be both set or both NaN")
        set_any = (np.isfinite(self.position_enu_m) | np.isfinite(self.vel_enu_m_s)
                   | np.isfinite(self.acc_enu_m_s2))
        if not np.all(set_any):
            axis = "xyz"[int(np.flatnonzero(~set_any)[0])]
            raise ValueError(f"setpoint axis {axis} has no position, velocity or acceleration")
        for name in ("yaw_rad", "yaw_rate_rad_s"):
            if math.isinf(getattr(self, name)):
                raise ValueError(f"setpoint {name} must be finite or NaN")

    @staticmethod
    def hold(position_enu_m: object, yaw_rad: float = math.nan) -> TrajectorySetpoint:
        """Hold a position ENU [m] and a heading [rad] (NaN: the current one)."""
        return TrajectorySetpoint(position_enu_m=_vec3(position_enu_m), yaw_rad=yaw_rad)

    @staticmethod
    def velocity(vel_enu_m_s: object, yaw_rad: float = math.nan,
                 yaw_rate_rad_s: float = math.nan) -> TrajectorySetpoint:
        """Fly a velocity ENU [m/s] with a heading [rad] or a yaw rate [rad/s]."""
        return TrajectorySetpoint(vel_enu_m_s=_vec3(vel_enu_m_s), yaw_rad=yaw_rad,
                                  yaw_rate_rad_s=yaw_rate_rad_s)

    @staticmethod
    def from_setpoint(sp: Setpoint) -> TrajectorySetpoint:
        """Position, velocity and acceleration feed-forward, yaw and yaw rate of a planner
        :class:`~tacflight.messages.Setpoint` (its attitude, thrust and rotor thrusts are
        re-derived by the tracker, not used)."""
        return TrajectorySetpoint(_vec3(sp.position_enu_m), _vec3(sp.vel_enu_m_s),
                                  _vec3(sp.acc_enu_m_s2), float(sp.yaw_rad),
                                  float(sp.yaw_rate_rad_s))


@dataclass(frozen=True)
class AttitudeSetpoint:
    """An attitude and collective thrust setpoint (MAVLink SET_ATTITUDE_TARGET).

    ``thrust_n``: collective thrust along body z [N] (the autopilot converts MAVLink's
    normalized thrust). ``quat_wxyz`` (4,): the attitude, body to world; ``None``: rate mode,
    fly ``body_rates_rad_s`` (3,) body frame [rad/s] instead. ``yaw_rate_rad_s``: feed-forward
    about the world vertical [rad/s] in attitude mode (NaN: none).
    """

    thrust_n: float
    quat_wxyz: np.ndarray | None = None
    body_rates_rad_s: np.ndarray | None = None
    yaw_rate_rad_s: float = math.nan

    def __post_init__(self) -> None:
        if not (math.isfinite(self.thrust_n) and self.thrust_n >= 0.0):
            raise ValueError(f"attitude setpoint thrust_n must be finite and >= 0, got "
                             f"{self.thrust_n!r}")
        if self.quat_wxyz is not None:
            q = np.array(self.quat_wxyz, dtype=float).reshape(-1)
            n = float(np.linalg.norm(q)) if q.shape == (4,) else 0.0
            if not (math.isfinite(n) and n > 0.5):
                raise ValueError(f"attitude setpoint quat_wxyz must be a unit quaternion, got "
                                 f"{self.quat_wxyz!r}")
            object.__setattr__(self, "quat_wxyz", q / n)
        elif self.body_rates_rad_s is None:
            raise ValueError("attitude setpoint needs quat_wxyz or body_rates_rad_s")
        if self.body_rates_rad_s is not None:
            w = np.array(self.body_rates_rad_s, dtype=float).reshape(-1)
            if w.shape != (3,) or not np.all(np.isfinite(w)):
                raise ValueError(f"attitude setpoint body_rates_rad_s must be 3 finite numbers, "
                                 f"got {self.body_rates_rad_s!r}")
            object.__setattr__(self, "body_rates_rad_s", w)
        if math.isinf(self.yaw_rate_rad_s):
            raise ValueError("attitude setpoint yaw_rate_rad_s must be finite or NaN")


@dataclass(frozen=True)
class Idle:
    """Armed and idle: every rotor at T_min."""


TrackerCommand = TrajectorySetpoint | AttitudeSetpoint | Idle
"""What :meth:`SetpointTracker.update` accepts."""


@dataclass(frozen=True)
class TrackerStatus:
    """What the last :meth:`SetpointTracker.update` computed, for logs and tests.

    ``vel_sp_enu_m_s`` (3,) [m/s] and ``acc_sp_enu_m_s2`` (3,) [m/s²]: the velocity and
    acceleration setpoints after limits, world ENU (NaN where not controlled, and outside the
    position modes). ``thrust_sp_n``: collective thrust [N]. ``quat_sp_wxyz`` (4,): attitude
    setpoint (NaN in rate mode and idle). ``rates_sp_rad_s`` (3,): body rate setpoint
    [rad/s]. ``torque_norm`` (3,): normalized torque. ``rotor_thrusts_n`` (4,) [N]: the
    output. ``saturated``: whether the mixer could not deliver the demanded thrust and moments.
    """

    vel_sp_enu_m_s: np.ndarray
    acc_sp_enu_m_s2: np.ndarray
    thrust_sp_n: float
    quat_sp_wxyz: np.ndarray
    rates_sp_rad_s: np.ndarray
    torque_norm: np.ndarray
    rotor_thrusts_n: np.ndarray
    saturated: bool


# --------------------------------------------------------------------------------------------
# Small quaternion and vector helpers ([w, x, y, z], Hamilton product)
# --------------------------------------------------------------------------------------------


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b of 3-vectors (``np.cross`` is slow on single vectors)."""
    a0, a1, a2 = a
    b0, b1, b2 = b
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _norm(v: np.ndarray) -> float:
    return math.sqrt(float(v @ v))


def _nan_to_zero(v: np.ndarray) -> np.ndarray:
    return np.where(np.isnan(v), 0.0, v)


def _qconj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def _qcanonical(q: np.ndarray) -> np.ndarray:
    return -q if q[0] < 0.0 else q


def _quat_between(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Shortest-arc unit quaternion rotating unit vector ``src`` onto ``dst`` (PX4's
    ``Quatf(src, dst)``)."""
    cr = _cross(src, dst)
    dot = float(src @ dst)
    if float(cr @ cr) < 1e-10 and dot < 0.0:
        a = np.abs(src)
        axis = np.zeros(3)
        axis[int(np.argmin(a))] = 1.0
        q = np.array([0.0, *_cross(src, axis)])
    else:
        q = np.array([dot + 1.0, *cr])
    return q / _norm(q)


def _quat_from_matrix(r: np.ndarray) -> np.ndarray:
    """Unit quaternion [w, x, y, z] of a rotation matrix (Shepperd's method)."""
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    out = np.array(q)
    return _qcanonical(out / _norm(out))


def thrust_to_attitude(body_z: np.ndarray, yaw_rad: float) -> np.ndarray:
    """The attitude [w, x, y, z] (body to world) whose body z axis is ``body_z`` (3,) (any
    length > 0, world ENU) with heading ``yaw_rad`` [rad], the 3-2-1 convention of (8) and of
    :func:`tacflight.trajectory.flatness.recover` (PX4's ``bodyzToAttitude``)."""
    z = np.asarray(body_z, dtype=float)
    n = _norm(z)
    z = _E3.copy() if n < 1e-9 else z / n
    y_c = np.array([-math.sin(yaw_rad), math.cos(yaw_rad), 0.0])
    x = _cross(y_c, z)
    if z[2] < 0.0:
        x = -x
    nx = _norm(x)
    if nx < 1e-9:
        x = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 1e-6 else np.array([1.0, 0.0, 0.0])
        x = x - (x @ z) * z
        nx = _norm(x)
    x /= nx
    y = _cross(z, x)
    return _quat_from_matrix(np.column_stack([x, y, z]))


def _limit_tilt(body_z: np.ndarray, max_angle_rad: float) -> np.ndarray:
    """Rotate unit ``body_z`` towards e₃ so its angle to the vertical is at most the limit."""
    dot = float(np.clip(body_z[2], -1.0, 1.0))
    angle = min(math.acos(dot), max_angle_rad)
    rej = body_z - dot * _E3
    nr = _norm(rej)
    rej = np.array([1.0, 0.0, 0.0]) if nr < 1e-9 else rej / nr
    return math.cos(angle) * _E3 + math.sin(angle) * rej


def _constrain_xy(v0: np.ndarray, v1: np.ndarray, max_norm: float) -> np.ndarray:
    """v0 + v1 (2,) limited to ``max_norm`` keeping v0 (the priority part) first (PX4's
    ``ControlMath::constrainXY``)."""
    s = v0 + v1
    if _norm(s) <= max_norm:
        return s
    n0 = _norm(v0)
    if n0 >= max_norm:
        return v0 / n0 * max_norm
    if _norm(v1 - v0) < 1e-3:
        return v0 / n0 * max_norm
    if n0 < 1e-3:
        return v1 / _norm(v1) * max_norm
    u1 = v1 / _norm(v1)
    m = float(u1 @ v0)
    c = float(v0 @ v0) - max_norm * max_norm
    return v0 + u1 * (-m + math.sqrt(m * m - c))


def _add_if_not_nan(setpoint: np.ndarray, addition: np.ndarray) -> np.ndarray:
    """PX4's ``addIfNotNan``: sum where both are set, the addition where the setpoint is NaN."""
    return np.where(np.isnan(setpoint), addition, setpoint + _nan_to_zero(addition))


# --------------------------------------------------------------------------------------------
# The tracker
# --------------------------------------------------------------------------------------------


class SetpointTracker:
    """The PX4-like cascade from a :data:`TrackerCommand` to rotor thrusts (module docstring).

    ``vehicle``: mass, geometry and thrust limits (the mixer is
    :func:`tacflight.trajectory.flatness.mixer_matrix`); ``gains``: :class:`TrackerGains`
    (defaults if ``None``). Call :meth:`update` at a fixed rate (the sim's, or e.g. 250 Hz).
    """

    def __init__(self, vehicle: VehicleParams, gains: TrackerGains | None = None) -> None:
        self.vehicle = vehicle
        self.gains = gains if gains is not None else TrackerGains()
        g = self.gains
        self._mass = vehicle.mass_kg
        self._mixer = mixer_matrix(vehicle)
        self._alloc = np.linalg.inv(self._mixer)
        self._t_min = vehicle.thrust_min_n
        self._t_max = vehicle.thrust_max_n
        full = 4.0 * vehicle.thrust_max_n
        self._thr_min_n = max(g.thrust_min_fraction * full, 4.0 * vehicle.thrust_min_n)
        self._thr_max_n = g.thrust_max_fraction * full
        self._thr_xy_margin_n = g.thrust_xy_margin_fraction * full
        # PX4's normalize_rpy: the moment [N m] of a unit normalized torque about each axis.
        cols = self._mixer[:, 1:] / vehicle.thrust_max_n  # rotor range fraction per N m
        roll_scale = math.sqrt(float(cols[:, 0] @ cols[:, 0]) / 2.0)
        pitch_scale = math.sqrt(float(cols[:, 1] @ cols[:, 1]) / 2.0)
        rp = max(roll_scale, pitch_scale)
        yaw = float(np.max(np.abs(cols[:, 2])))
        self.moment_per_torque_n_m = np.array([1.0 / rp, 1.0 / rp, 1.0 / yaw])
        """Moments [N m] about body x, y, z of a unit normalized torque (3,)."""
        kp = np.array(g.attitude_p, dtype=float)
        self._att_p = np.array([kp[0], kp[1], kp[2] / g.yaw_weight])
        self._pos_p = np.array([g.pos_xy_p, g.pos_xy_p, g.pos_z_p])
        self._vel_p = np.array([g.vel_xy_p, g.vel_xy_p, g.vel_z_p])
        self._vel_i = np.array([g.vel_xy_i, g.vel_xy_i, g.vel_z_i])
        self._vel_d = np.array([g.vel_xy_d, g.vel_xy_d, g.vel_z_d])
        self._rate_max = np.array(g.max_rates_rad_s, dtype=float)
        self._rate_p = np.array(g.rate_p, dtype=float)
        self._rate_i = np.array(g.rate_i, dtype=float)
        self._rate_d = np.array(g.rate_d, dtype=float)
        self._rate_ff = np.array(g.rate_ff, dtype=float)
        self._rate_int_lim = np.array(g.rate_int_limit, dtype=float)
        self.status: TrackerStatus | None = None
        """What the last update computed (``None`` before the first)."""
        self.reset()

    def reset(self) -> None:
        """Forget integrators, filters, the held heading and the clock."""
        self._last_t: float | None = None
        self._vel_int = np.zeros(3)
        self._rate_int = np.zeros(3)
        self._prev_vel: np.ndarray | None = None
        self._vel_dot = np.zeros(3)
        self._prev_rates: np.ndarray | None = None
        self._rate_dot = np.zeros(3)
        self._sat_pos = np.zeros(3, dtype=bool)
        self._sat_neg = np.zeros(3, dtype=bool)
        self._kind: type | None = None
        self._yaw_hold_rad = 0.0

    # ----------------------------------------------------------------------------------------

    def update(self, t_s: float, state: VehicleState, command: TrackerCommand, *,
               landed: bool = False) -> np.ndarray:
        """One control tick at time ``t_s`` [s] from ``state`` towards ``command``.

        Returns the rotor thrust commands T₁..T₄ (4,) [N] (PX4 quad-X numbering), each in
        [T_min, T_max]. ``landed``: the vehicle is known to be on the ground (the integrators
        are held at 0, as PX4 does). The time step is the difference to the previous call's
        ``t_s``; the first call (or one after a gap over 0.1 s) integrates nothing.
        """
        dt = 0.0 if self._last_t is None else float(t_s) - self._last_t
        if not 0.0 <= dt <= _MAX_DT_S:
            dt = 0.0
            self._prev_vel = None
            self._prev_rates = None
        self._last_t = float(t_s)
        vel = np.array(state.vel_enu_m_s, dtype=float)
        rates = np.array(state.body_rates_rad_s, dtype=float)
        self._vel_dot = self._filtered_derivative(vel, self._prev_vel, self._vel_dot, dt,
                                                  self.gains.vel_deriv_cutoff_hz)
        self._rate_dot = self._filtered_derivative(rates, self._prev_rates, self._rate_dot, dt,
                                                   self.gains.rate_deriv_cutoff_hz)
        self._prev_vel, self._prev_rates = vel, rates

        kind = type(command)
        q = np.asarray(state.quat_wxyz, dtype=float)
        if kind is not self._kind:
            self._yaw_hold_rad = _yaw_of(q)
            if kind is not TrajectorySetpoint:
                self._vel_int[:] = 0.0
            self._kind = kind
        if landed or isinstance(command, Idle):
            self._vel_int[:] = 0.0
            self._rate_int[:] = 0.0
        nan3 = np.full(3, math.nan)

        if isinstance(command, Idle):
            out = np.full(4, self._t_min)
            self.status = TrackerStatus(nan3, nan3, float(np.sum(out)), np.full(4, math.nan),
                                        np.zeros(3), np.zeros(3), out, False)
            return out

        vel_sp = acc_sp = nan3
        yaw_rate_ff = math.nan
        if isinstance(command, TrajectorySetpoint):
            vel_sp, acc_sp, thr_vec = self._position_control(state, command, dt, landed)
            yaw_sp, yaw_rate_ff = self._yaw_setpoint(command, dt)
            thrust = _norm(thr_vec)
            q_sp = thrust_to_attitude(thr_vec, yaw_sp)
            rates_sp = self._attitude_control(q, q_sp, yaw_rate_ff)
        else:
            thrust = min(command.thrust_n, 4.0 * self._t_max)
            if command.quat_wxyz is not None:
                q_sp = command.quat_wxyz
                yaw_rate_ff = command.yaw_rate_rad_s
                self._yaw_hold_rad = _yaw_of(q_sp)
                rates_sp = self._attitude_control(q, q_sp, yaw_rate_ff)
            else:
                q_sp = np.full(4, math.nan)
                rates_cmd = command.body_rates_rad_s  # set: checked in __post_init__
                rates_sp = np.clip(np.zeros(3) if rates_cmd is None else rates_cmd,
                                   -self._rate_max, self._rate_max)

        torque = self._rate_control(rates, rates_sp, dt, landed)
        out, saturated = self._mix(thrust, torque * self.moment_per_torque_n_m)
        self.status = TrackerStatus(vel_sp, acc_sp, thrust, q_sp, rates_sp, torque, out,
                                    saturated)
        return out

    # ----------------------------------------------------------------------------------------

    @staticmethod
    def _filtered_derivative(x: np.ndarray, prev: np.ndarray | None, filt: np.ndarray,
                             dt: float, cutoff_hz: float) -> np.ndarray:
        if prev is None or dt <= 0.0:
            return np.zeros(3) if prev is None else filt
        alpha = dt / (dt + 1.0 / (2.0 * math.pi * cutoff_hz))
        return filt + alpha * ((x - prev) / dt - filt)

    def _yaw_setpoint(self, cmd: TrajectorySetpoint, dt: float) -> tuple[float, float]:
        """Heading setpoint [rad] and yaw-rate feed-forward [rad/s] (NaN: none)."""
        if math.isfinite(cmd.yaw_rad):
            self._yaw_hold_rad = cmd.yaw_rad
            return cmd.yaw_rad, cmd.yaw_rate_rad_s
        if math.isfinite(cmd.yaw_rate_rad_s):
            self._yaw_hold_rad += cmd.yaw_rate_rad_s * dt
            return self._yaw_hold_rad, cmd.yaw_rate_rad_s
        return self._yaw_hold_rad, math.nan

    def _position_control(self, state: VehicleState, cmd: TrajectorySetpoint, dt: float,
                          landed: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """PX4 ``PositionControl``: returns the velocity setpoint (3,) [m/s] (NaN where not
        controlled), the acceleration setpoint (3,) [m/s²] and the thrust vector (3,) [N],
        world ENU."""
        g = self.gains
        pos = np.asarray(state.position_enu_m, dtype=float)
        vel = np.asarray(state.vel_enu_m_s, dtype=float)
        # Position P, velocity feed-forward; the position part has priority in the xy limit.
        vel_from_pos = (cmd.position_enu_m - pos) * self._pos_p
        vel_sp = _add_if_not_nan(cmd.vel_enu_m_s, vel_from_pos)
        if np.isfinite(vel_sp[0]):
            pos_part = _nan_to_zero(vel_from_pos[:2])
            vel_sp[:2] = _constrain_xy(pos_part, vel_sp[:2] - pos_part, g.max_vel_xy_m_s)
        if np.isfinite(vel_sp[2]):
            vel_sp[2] = min(max(vel_sp[2], -g.max_vel_down_m_s), g.max_vel_up_m_s)
        # Velocity PID (D on the measured acceleration), acceleration feed-forward.
        self._vel_int[2] = min(max(self._vel_int[2], -GRAVITY_M_S2), GRAVITY_M_S2)
        vel_err = vel_sp - vel
        acc_pid = vel_err * self._vel_p + self._vel_int - self._vel_d * self._vel_dot
        acc_des = _nan_to_zero(_add_if_not_nan(cmd.acc_enu_m_s2, acc_pid))
        acc_sp = acc_des.copy()
        n_xy = math.hypot(acc_sp[0], acc_sp[1])
        if n_xy > g.max_acc_xy_m_s2:
            acc_sp[:2] *= g.max_acc_xy_m_s2 / n_xy
        acc_sp[2] = min(max(acc_sp[2], -g.max_acc_down_m_s2), g.max_acc_up_m_s2)
        # Acceleration to thrust vector (PX4 _accelerationControl).
        z_specific = GRAVITY_M_S2 if g.decouple_acc else GRAVITY_M_S2 + acc_sp[2]
        body_z = np.array([acc_sp[0], acc_sp[1], z_specific])
        body_z = _limit_tilt(body_z / _norm(body_z), g.max_tilt_rad)
        thrust_z = self._mass * (acc_sp[2] + GRAVITY_M_S2)
        collective = max(thrust_z / body_z[2], self._thr_min_n)
        thr = body_z * collective
        # Vertical anti-windup.
        if ((thr[2] <= self._thr_min_n and vel_err[2] <= 0.0)
                or (thr[2] >= self._thr_max_n and vel_err[2] >= 0.0)):
            vel_err[2] = 0.0
        # Prioritize vertical thrust, keeping a horizontal margin.
        thr_xy_norm = math.hypot(thr[0], thr[1])
        allocated_xy = min(thr_xy_norm, self._thr_xy_margin_n)
        thr[2] = min(thr[2], math.sqrt(self._thr_max_n ** 2 - allocated_xy ** 2))
        thr_max_xy = math.sqrt(max(self._thr_max_n ** 2 - thr[2] ** 2, 0.0))
        if thr_xy_norm > thr_max_xy:
            thr[:2] *= thr_max_xy / thr_xy_norm
        # Tracking anti-windup on xy: feed back what the saturations took away.
        acc_xy_produced = thr[:2] / self._mass
        acc_xy_des = acc_des[:2]
        acc_limited = (acc_xy_produced if float(acc_xy_des @ acc_xy_des)
                       > float(acc_xy_produced @ acc_xy_produced) else acc_xy_des)
        vel_err[:2] -= (2.0 / g.vel_xy_p) * (acc_xy_des - acc_limited)
        if not landed and dt > 0.0:
            self._vel_int += _nan_to_zero(vel_err) * self._vel_i * dt
        return vel_sp, acc_sp, thr

    def _attitude_control(self, q: np.ndarray, q_sp: np.ndarray,
                          yaw_rate_ff: float) -> np.ndarray:
        """PX4 ``AttitudeControl``: the body rate setpoint (3,) [rad/s] from the attitude error,
        tilt first, yaw weighted by ``yaw_weight``."""
        e_z = quat_to_matrix(q)[:, 2]
        e_z_d = quat_to_matrix(q_sp)[:, 2]
        qd_red = _quat_between(e_z, e_z_d)
        if abs(qd_red[1]) > 1.0 - 1e-5 or abs(qd_red[2]) > 1.0 - 1e-5:
            qd_red = q_sp
        else:
            qd_red = quat_multiply(qd_red, q)
        q_mix = _qcanonical(quat_multiply(_qconj(qd_red), q_sp))
        w = self.gains.yaw_weight
        qw = min(max(q_mix[0], -1.0), 1.0)
        qz = min(max(q_mix[3], -1.0), 1.0)
        qd = quat_multiply(qd_red, np.array([math.cos(w * math.acos(qw)), 0.0, 0.0,
                                     math.sin(w * math.asin(qz))]))
        qe = _qcanonical(quat_multiply(_qconj(q), qd))
        rates_sp = 2.0 * qe[1:] * self._att_p
        if math.isfinite(yaw_rate_ff):
            rates_sp += quat_to_matrix(q)[2, :] * yaw_rate_ff  # world z in body axes
        return np.clip(rates_sp, -self._rate_max, self._rate_max)

    def _rate_control(self, rates: np.ndarray, rates_sp: np.ndarray, dt: float,
                      landed: bool) -> np.ndarray:
        """PX4 ``RateControl``: normalized torque (3,) from the body-rate error."""
        err = rates_sp - rates
        torque = (self._rate_p * err + self._rate_int - self._rate_d * self._rate_dot
                  + self._rate_ff * rates_sp)
        if not landed and dt > 0.0:
            e = np.where(self._sat_pos, np.minimum(err, 0.0), err)
            e = np.where(self._sat_neg, np.maximum(e, 0.0), e)
            i_factor = np.maximum(0.0, 1.0 - (e / _RATE_I_RELAX_RAD_S) ** 2)
            self._rate_int = np.clip(self._rate_int + i_factor * self._rate_i * e * dt,
                                     -self._rate_int_lim, self._rate_int_lim)
        return torque

    def _mix(self, thrust_n: float, moments_n_m: np.ndarray) -> tuple[np.ndarray, bool]:
        """:func:`mix_with_priorities`; also sets the rate integrators' saturation flags.
        Returns the rotor thrusts (4,) [N] and whether the demand could not be met."""
        out = mix_with_priorities(self._mixer, thrust_n, moments_n_m, self._t_min, self._t_max)
        achieved = self._alloc @ out
        demanded = np.array([thrust_n, *moments_n_m])
        tol = 1e-6 * (1.0 + np.abs(demanded))
        self._sat_pos = achieved[1:] < demanded[1:] - tol[1:]
        self._sat_neg = achieved[1:] > demanded[1:] + tol[1:]
        saturated = bool(np.any(np.abs(achieved - demanded) > tol))
        return out, saturated


def mix_with_priorities(mixer: np.ndarray, thrust_n: float, moments_n_m: np.ndarray,
                        thrust_min_n: float, thrust_max_n: float) -> np.ndarray:
    """The mixer (7) with PX4's sequential desaturation (airmode off).

    ``mixer``: M_T,u (4, 4) (:func:`tacflight.trajectory.flatness.mixer_matrix`);
    ``thrust_n``: collective thrust u₁ [N]; ``moments_n_m``: (3,) [u₂, u₃, u₄] body frame
    [N m]; the rotor limits [N]. Returns rotor thrusts (4,) [N] within the limits. Order of
    sacrifice, as PX4's ``ControlAllocationSequentialDesaturation::mixAirmodeDisabled``: roll
    and pitch are mixed with the thrust, and the thrust is reduced (never increased) to get
    the rotors under T_max; what is still out of range is taken off roll, then pitch; yaw is
    added last and reduced first (allowed 15 % of the range above T_max before the thrust is
    reduced again); the result is clipped.
    """
    m = mixer
    lo, hi = thrust_min_n, thrust_max_n
    t = m[:, 0] * thrust_n + m[:, 1] * moments_n_m[0] + m[:, 2] * moments_n_m[1]
    t = _desaturate(t, m[:, 0], lo, hi, reduce_only=True)
    t = _desaturate(t, m[:, 1], lo, hi)
    t = _desaturate(t, m[:, 2], lo, hi)
    t = t + m[:, 3] * moments_n_m[2]
    t = _desaturate(t, m[:, 3], lo, hi + (hi - lo) * _MIN_YAW_MARGIN)
    t = _desaturate(t, m[:, 0], lo, hi, reduce_only=True)
    return np.clip(t, lo, hi)


def _desaturation_gain(t: np.ndarray, direction: np.ndarray, lo: float, hi: float) -> float:
    """PX4 ``computeDesaturationGain``: the step along ``direction`` that best removes the
    saturation of ``t`` (sum of the most negative and most positive fixes)."""
    k_min = 0.0
    k_max = 0.0
    for ti, di in zip(t.tolist(), direction.tolist(), strict=True):
        if abs(di) < 1e-12:
            continue
        if ti < lo:
            k = (lo - ti) / di
            k_min, k_max = min(k_min, k), max(k_max, k)
        if ti > hi:
            k = (hi - ti) / di
            k_min, k_max = min(k_min, k), max(k_max, k)
    return k_min + k_max


def _desaturate(t: np.ndarray, direction: np.ndarray, lo: float, hi: float,
                reduce_only: bool = False) -> np.ndarray:
    """PX4 ``desaturateActuators``: move ``t`` along ``direction`` to unsaturate, then half
    again for a symmetric result. ``reduce_only``: skip if the first step would go along
    ``direction`` (used with the thrust direction: airmode off never adds thrust)."""
    if lo <= float(t.min()) and float(t.max()) <= hi:
        return t
    k = _desaturation_gain(t, direction, lo, hi)
    if reduce_only and k > 0.0:
        return t
    t = t + k * direction
    return t + 0.5 * _desaturation_gain(t, direction, lo, hi) * direction


def _yaw_of(q: np.ndarray) -> float:
    """ψ [rad] of a quaternion [w, x, y, z] (3-2-1)."""
    w, x, y, z = (float(v) for v in q)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
