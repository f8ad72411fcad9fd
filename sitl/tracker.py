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

No clock, no I/O. The per-tick cascade is scalar Python on floats, written out per axis: on
3- and 4-vectors numpy's per-call overhead costs more than the arithmetic, and so do loops and
comprehensions over three axes (about 25 µs a tick, against 200 µs on numpy arrays).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tacflight.messages import Setpoint, VehicleState
from tacflight.params import VehicleParams, check_nonnegative, check_positive, check_range
from tacflight.trajectory.flatness import GRAVITY_M_S2, mixer_matrix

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
        components = []
        for name in ("position_enu_m", "vel_enu_m_s", "acc_enu_m_s2"):
            arr = _vec3(getattr(self, name))
            values = arr.tolist()
            if arr.shape != (3,) or any(math.isinf(v) for v in values):
                raise ValueError(f"setpoint {name} must be 3 numbers (NaN = unset), got {arr}")
            object.__setattr__(self, name, arr)
            if math.isnan(values[0]) != math.isnan(values[1]):
                raise ValueError(f"setpoint {name}: x and y must be both set or both NaN")
            components.append(tuple(values))
        for axis in range(3):
            if all(math.isnan(c[axis]) for c in components):
                raise ValueError(f"setpoint axis {'xyz'[axis]} has no position, velocity or "
                                 f"acceleration")
        for name in ("yaw_rad", "yaw_rate_rad_s"):
            if math.isinf(getattr(self, name)):
                raise ValueError(f"setpoint {name} must be finite or NaN")
        object.__setattr__(self, "_components", tuple(components))

    @property
    def components(self) -> tuple[tuple[float, float, float], ...]:
        """(position, velocity, acceleration) as tuples of floats (NaN = unset)."""
        return self._components  # type: ignore[attr-defined, no-any-return]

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
# Small quaternion and vector helpers on floats ([w, x, y, z], Hamilton product)
# --------------------------------------------------------------------------------------------
#
# The tracker runs once per control tick on 3-vectors and 4-vectors: on arrays that small every
# numpy call costs more than the arithmetic, so the cascade is written on Python floats
# (tuples), about ten times faster than the same code on numpy arrays.

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


def _floats(v: object) -> list[float]:
    """A flat list of floats of a vector (numpy array or sequence)."""
    if type(v) is np.ndarray:
        return v.reshape(-1).tolist()  # type: ignore[no-any-return]
    return [float(x) for x in v]  # type: ignore[attr-defined]


def _qmul(a: Quat, b: Quat) -> Quat:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def _qconj(q: Quat) -> Quat:
    return (q[0], -q[1], -q[2], -q[3])


def _qcanonical(q: Quat) -> Quat:
    return (-q[0], -q[1], -q[2], -q[3]) if q[0] < 0.0 else q


def _body_z(q: Quat) -> Vec3:
    """Third column of the rotation matrix of q: body z in world axes."""
    w, x, y, z = q
    return (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))


def _world_z(q: Quat) -> Vec3:
    """Third row of the rotation matrix of q: world z in body axes."""
    w, x, y, z = q
    return (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))


def _quat_between(src: Vec3, dst: Vec3) -> Quat:
    """Shortest-arc unit quaternion rotating unit vector ``src`` onto ``dst`` (PX4's
    ``Quatf(src, dst)``)."""
    s0, s1, s2 = src
    d0, d1, d2 = dst
    c0, c1, c2 = s1 * d2 - s2 * d1, s2 * d0 - s0 * d2, s0 * d1 - s1 * d0
    dot = s0 * d0 + s1 * d1 + s2 * d2
    if c0 * c0 + c1 * c1 + c2 * c2 < 1e-10 and dot < 0.0:
        a = (abs(s0), abs(s1), abs(s2))
        i = a.index(min(a))
        e = (1.0 if i == 0 else 0.0, 1.0 if i == 1 else 0.0, 1.0 if i == 2 else 0.0)
        q = (0.0, s1 * e[2] - s2 * e[1], s2 * e[0] - s0 * e[2], s0 * e[1] - s1 * e[0])
    else:
        q = (dot + 1.0, c0, c1, c2)
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def _quat_from_axes(x: Vec3, y: Vec3, z: Vec3) -> Quat:
    """Unit quaternion [w, x, y, z] (w >= 0) of the rotation matrix with columns x, y, z
    (Shepperd's method)."""
    r00, r10, r20 = x
    r01, r11, r21 = y
    r02, r12, r22 = z
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return _qcanonical((q[0] / n, q[1] / n, q[2] / n, q[3] / n))


def _thrust_to_attitude(bx: float, by: float, bz: float, yaw_rad: float) -> Quat:
    n = math.sqrt(bx * bx + by * by + bz * bz)
    z0, z1, z2 = (0.0, 0.0, 1.0) if n < 1e-9 else (bx / n, by / n, bz / n)
    a0, a1, a2 = -math.sin(yaw_rad), math.cos(yaw_rad), 0.0  # y_c
    x0, x1, x2 = a1 * z2 - a2 * z1, a2 * z0 - a0 * z2, a0 * z1 - a1 * z0
    if z2 < 0.0:
        x0, x1, x2 = -x0, -x1, -x2
    nx = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    if nx < 1e-9:
        x0, x1, x2 = (0.0, 0.0, 1.0) if abs(z2) < 1e-6 else (1.0, 0.0, 0.0)
        d = x0 * z0 + x1 * z1 + x2 * z2
        x0, x1, x2 = x0 - d * z0, x1 - d * z1, x2 - d * z2
        nx = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    x0, x1, x2 = x0 / nx, x1 / nx, x2 / nx
    y = (z1 * x2 - z2 * x1, z2 * x0 - z0 * x2, z0 * x1 - z1 * x0)
    return _quat_from_axes((x0, x1, x2), y, (z0, z1, z2))


def thrust_to_attitude(body_z: np.ndarray, yaw_rad: float) -> np.ndarray:
    """The attitude [w, x, y, z] (body to world) whose body z axis is ``body_z`` (3,) (any
    length > 0, world ENU) with heading ``yaw_rad`` [rad], the 3-2-1 convention of (8) and of
    :func:`tacflight.trajectory.flatness.recover` (PX4's ``bodyzToAttitude``)."""
    bx, by, bz = _floats(body_z)
    return np.array(_thrust_to_attitude(bx, by, bz, float(yaw_rad)))


def _limit_tilt(b0: float, b1: float, b2: float, max_angle_rad: float) -> Vec3:
    """Rotate unit ``body_z`` towards e₃ so its angle to the vertical is at most the limit."""
    dot = min(max(b2, -1.0), 1.0)
    angle = min(math.acos(dot), max_angle_rad)
    r0, r1, r2 = b0, b1, b2 - dot
    nr = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
    if nr < 1e-9:
        r0, r1, r2 = 1.0, 0.0, 0.0
    else:
        r0, r1, r2 = r0 / nr, r1 / nr, r2 / nr
    c, s = math.cos(angle), math.sin(angle)
    return (c * 0.0 + s * r0, c * 0.0 + s * r1, c * 1.0 + s * r2)


def _constrain_xy(a0: float, a1: float, b0: float, b1: float,
                  max_norm: float) -> tuple[float, float]:
    """v0 + v1 (2,) limited to ``max_norm`` keeping v0 = (a0, a1) (the priority part) first
    (PX4's ``ControlMath::constrainXY``); v1 = (b0, b1)."""
    s0, s1 = a0 + b0, a1 + b1
    if math.sqrt(s0 * s0 + s1 * s1) <= max_norm:
        return s0, s1
    n0 = math.sqrt(a0 * a0 + a1 * a1)
    if n0 >= max_norm:
        return a0 / n0 * max_norm, a1 / n0 * max_norm
    d0, d1 = b0 - a0, b1 - a1
    if math.sqrt(d0 * d0 + d1 * d1) < 1e-3:
        return a0 / n0 * max_norm, a1 / n0 * max_norm
    n1 = math.sqrt(b0 * b0 + b1 * b1)
    if n0 < 1e-3:
        return b0 / n1 * max_norm, b1 / n1 * max_norm
    u0, u1 = b0 / n1, b1 / n1
    m = u0 * a0 + u1 * a1
    c = (a0 * a0 + a1 * a1) - max_norm * max_norm
    k = -m + math.sqrt(m * m - c)
    return a0 + u0 * k, a1 + u1 * k


def _add_if_not_nan(setpoint: float, addition: float) -> float:
    """PX4's ``addIfNotNan``: the sum where both are set, the addition where the setpoint is
    NaN."""
    if setpoint != setpoint:
        return addition
    return setpoint if addition != addition else setpoint + addition


def _nz(v: float) -> float:
    """NaN to 0."""
    return 0.0 if v != v else v


def _clip(v: float, lim: float) -> float:
    return min(max(v, -lim), lim)


# --------------------------------------------------------------------------------------------
# The tracker
# --------------------------------------------------------------------------------------------

_NAN4 = (math.nan, math.nan, math.nan, math.nan)
_ZERO3 = (0.0, 0.0, 0.0)


class SetpointTracker:
    """The PX4-like cascade from a :data:`TrackerCommand` to rotor thrusts (module docstring).

    ``vehicle``: mass, geometry and thrust limits (the mixer is
    :func:`tacflight.trajectory.flatness.mixer_matrix`); ``gains``: :class:`TrackerGains`
    (defaults if ``None``). Call :meth:`update` at a fixed rate (the sim's, or e.g. 250 Hz).
    All four loops run at the rate of :meth:`update`; PX4 runs its rate loop at the gyro rate
    (250 Hz - 1 kHz and more), attitude and position at the estimator's rate (100-250 Hz).
    """

    def __init__(self, vehicle: VehicleParams, gains: TrackerGains | None = None) -> None:
        self.vehicle = vehicle
        self.gains = gains if gains is not None else TrackerGains()
        g = self.gains
        self._mass = vehicle.mass_kg
        self._mixer = mixer_matrix(vehicle)
        self._alloc = np.linalg.inv(self._mixer)
        self._mixer_cols = tuple(tuple(float(v) for v in self._mixer[:, j]) for j in range(4))
        self._alloc_rows = tuple(tuple(float(v) for v in row) for row in self._alloc)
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
        self._moment_per_torque = tuple(self.moment_per_torque_n_m.tolist())
        kp = [float(v) for v in g.attitude_p]
        self._att_p = (kp[0], kp[1], kp[2] / g.yaw_weight)
        self._pos_p = (g.pos_xy_p, g.pos_xy_p, g.pos_z_p)
        self._vel_p = (g.vel_xy_p, g.vel_xy_p, g.vel_z_p)
        self._vel_i = (g.vel_xy_i, g.vel_xy_i, g.vel_z_i)
        self._vel_d = (g.vel_xy_d, g.vel_xy_d, g.vel_z_d)
        self._rate_max = tuple(float(v) for v in g.max_rates_rad_s)
        self._rate_p = tuple(float(v) for v in g.rate_p)
        self._rate_i = tuple(float(v) for v in g.rate_i)
        self._rate_d = tuple(float(v) for v in g.rate_d)
        self._rate_ff = tuple(float(v) for v in g.rate_ff)
        self._rate_int_lim = tuple(float(v) for v in g.rate_int_limit)
        self._vel_lp_tau = 1.0 / (2.0 * math.pi * g.vel_deriv_cutoff_hz)
        self._rate_lp_tau = 1.0 / (2.0 * math.pi * g.rate_deriv_cutoff_hz)
        self._status_raw: tuple | None = None  # type: ignore[type-arg]
        self._status: TrackerStatus | None = None
        self.reset()

    def reset(self) -> None:
        """Forget integrators, filters, the held heading and the clock."""
        self._last_t: float | None = None
        self._vel_int = [0.0, 0.0, 0.0]
        self._rate_int = [0.0, 0.0, 0.0]
        self._prev_vel: list[float] | None = None
        self._vel_dot: list[float] = [0.0, 0.0, 0.0]
        self._prev_rates: list[float] | None = None
        self._rate_dot: list[float] = [0.0, 0.0, 0.0]
        self._sat_pos: tuple[bool, ...] = (False, False, False)
        self._sat_neg: tuple[bool, ...] = (False, False, False)
        self._kind: type | None = None
        self._yaw_hold_rad = 0.0

    @property
    def status(self) -> TrackerStatus | None:
        """What the last :meth:`update` computed (``None`` before the first)."""
        if self._status is None and self._status_raw is not None:
            vel_sp, acc_sp, thrust, q_sp, rates_sp, torque, out, saturated = self._status_raw
            self._status = TrackerStatus(np.array(vel_sp, dtype=float),
                                         np.array(acc_sp, dtype=float), float(thrust),
                                         np.array(q_sp, dtype=float),
                                         np.array(rates_sp, dtype=float),
                                         np.array(torque, dtype=float),
                                         np.array(out, dtype=float), bool(saturated))
        return self._status

    # ----------------------------------------------------------------------------------------

    def update(self, t_s: float, state: VehicleState, command: TrackerCommand, *,
               landed: bool = False) -> np.ndarray:
        """One control tick at time ``t_s`` [s] from ``state`` towards ``command``.

        Returns the rotor thrust commands T₁..T₄ (4,) [N] (PX4 quad-X numbering), each in
        [T_min, T_max]. ``landed``: the vehicle is known to be on the ground (the integrators
        are held at 0, as PX4 does). The time step is the difference to the previous call's
        ``t_s``; the first call (or one after a gap over 0.1 s) integrates nothing.
        """
        t_s = float(t_s)
        dt = 0.0 if self._last_t is None else t_s - self._last_t
        if not 0.0 <= dt <= _MAX_DT_S:
            dt = 0.0
            self._prev_vel = None
            self._prev_rates = None
        self._last_t = t_s
        vel = _floats(state.vel_enu_m_s)
        rates = _floats(state.body_rates_rad_s)
        self._vel_dot = _filtered_derivative(vel, self._prev_vel, self._vel_dot, dt,
                                             self._vel_lp_tau)
        self._rate_dot = _filtered_derivative(rates, self._prev_rates, self._rate_dot, dt,
                                              self._rate_lp_tau)
        self._prev_vel, self._prev_rates = vel, rates

        kind = type(command)
        qw, qx, qy, qz = _floats(state.quat_wxyz)
        q = (qw, qx, qy, qz)
        if kind is not self._kind:
            self._yaw_hold_rad = _yaw_of_f(q)
            if kind is not TrajectorySetpoint:
                self._vel_int = [0.0, 0.0, 0.0]
            self._kind = kind
        if landed or isinstance(command, Idle):
            self._vel_int = [0.0, 0.0, 0.0]
            self._rate_int = [0.0, 0.0, 0.0]
        self._status = None

        if isinstance(command, Idle):
            t_min = self._t_min
            self._status_raw = (_NAN3, _NAN3, 4.0 * t_min, _NAN4, _ZERO3, _ZERO3,
                                (t_min,) * 4, False)
            return np.full(4, t_min)

        vel_sp: tuple[float, ...] = _NAN3
        acc_sp: tuple[float, ...] = _NAN3
        if isinstance(command, TrajectorySetpoint):
            vel_sp, acc_sp, thr = self._position_control(state, command, vel, dt, landed)
            yaw_sp, yaw_rate_ff = self._yaw_setpoint(command, dt)
            thrust = math.sqrt(thr[0] * thr[0] + thr[1] * thr[1] + thr[2] * thr[2])
            q_sp = _thrust_to_attitude(thr[0], thr[1], thr[2], yaw_sp)
            rates_sp = self._attitude_control(q, q_sp, yaw_rate_ff)
        else:
            thrust = min(command.thrust_n, 4.0 * self._t_max)
            if command.quat_wxyz is not None:
                w, x, y, z = _floats(command.quat_wxyz)
                q_sp = (w, x, y, z)
                self._yaw_hold_rad = _yaw_of_f(q_sp)
                rates_sp = self._attitude_control(q, q_sp, command.yaw_rate_rad_s)
            else:
                q_sp = _NAN4
                cmd = (_ZERO3 if command.body_rates_rad_s is None
                       else _floats(command.body_rates_rad_s))
                m = self._rate_max
                rates_sp = (_clip(cmd[0], m[0]), _clip(cmd[1], m[1]), _clip(cmd[2], m[2]))

        torque = self._rate_control(rates, rates_sp, dt, landed)
        k = self._moment_per_torque
        out, saturated = self._mix(thrust, torque[0] * k[0], torque[1] * k[1],
                                   torque[2] * k[2])
        self._status_raw = (vel_sp, acc_sp, thrust, q_sp, rates_sp, torque, out, saturated)
        return np.array(out)

    # ----------------------------------------------------------------------------------------

    def _yaw_setpoint(self, cmd: TrajectorySetpoint, dt: float) -> tuple[float, float]:
        """Heading setpoint [rad] and yaw-rate feed-forward [rad/s] (NaN: none)."""
        if math.isfinite(cmd.yaw_rad):
            self._yaw_hold_rad = cmd.yaw_rad
            return cmd.yaw_rad, cmd.yaw_rate_rad_s
        if math.isfinite(cmd.yaw_rate_rad_s):
            self._yaw_hold_rad += cmd.yaw_rate_rad_s * dt
            return self._yaw_hold_rad, cmd.yaw_rate_rad_s
        return self._yaw_hold_rad, math.nan

    def _position_control(self, state: VehicleState, cmd: TrajectorySetpoint,
                          vel: list[float], dt: float,
                          landed: bool) -> tuple[Vec3, Vec3, Vec3]:
        """PX4 ``PositionControl``: returns the velocity setpoint (3,) [m/s] (NaN where not
        controlled), the acceleration setpoint (3,) [m/s²] and the thrust vector (3,) [N],
        world ENU. (Written out per axis: this runs every tick, and comprehensions over three
        axes cost more than the arithmetic.)"""
        g = self.gains
        px, py, pz = _floats(state.position_enu_m)
        vx, vy, vz = vel
        (cp0, cp1, cp2), (cv0, cv1, cv2), (ca0, ca1, ca2) = cmd.components
        kp0, kp1, kp2 = self._pos_p
        # Position P, velocity feed-forward; the position part has priority in the xy limit.
        f0, f1, f2 = (cp0 - px) * kp0, (cp1 - py) * kp1, (cp2 - pz) * kp2
        s0, s1, s2 = _add_if_not_nan(cv0, f0), _add_if_not_nan(cv1, f1), _add_if_not_nan(cv2, f2)
        if math.isfinite(s0):
            p0, p1 = _nz(f0), _nz(f1)
            s0, s1 = _constrain_xy(p0, p1, s0 - p0, s1 - p1, g.max_vel_xy_m_s)
        if math.isfinite(s2):
            s2 = min(max(s2, -g.max_vel_down_m_s), g.max_vel_up_m_s)
        # Velocity PID (D on the measured acceleration), acceleration feed-forward.
        vint = self._vel_int
        vint[2] = min(max(vint[2], -GRAVITY_M_S2), GRAVITY_M_S2)
        i0, i1, i2 = vint
        vd0, vd1, vd2 = self._vel_dot
        vp0, vp1, vp2 = self._vel_p
        kd0, kd1, kd2 = self._vel_d
        e0, e1, e2 = s0 - vx, s1 - vy, s2 - vz
        d0 = _nz(_add_if_not_nan(ca0, e0 * vp0 + i0 - kd0 * vd0))
        d1 = _nz(_add_if_not_nan(ca1, e1 * vp1 + i1 - kd1 * vd1))
        a2 = _nz(_add_if_not_nan(ca2, e2 * vp2 + i2 - kd2 * vd2))
        a0, a1 = d0, d1
        n_xy = math.hypot(a0, a1)
        if n_xy > g.max_acc_xy_m_s2:
            s = g.max_acc_xy_m_s2 / n_xy
            a0, a1 = a0 * s, a1 * s
        a2 = min(max(a2, -g.max_acc_down_m_s2), g.max_acc_up_m_s2)
        # Acceleration to thrust vector (PX4 _accelerationControl).
        z_specific = GRAVITY_M_S2 if g.decouple_acc else GRAVITY_M_S2 + a2
        n = math.sqrt(a0 * a0 + a1 * a1 + z_specific * z_specific)
        b0, b1, b2 = _limit_tilt(a0 / n, a1 / n, z_specific / n, g.max_tilt_rad)
        mass = self._mass
        thr_min, thr_max = self._thr_min_n, self._thr_max_n
        thrust_z = mass * (a2 + GRAVITY_M_S2)
        collective = max(thrust_z / b2, thr_min)
        t0, t1, t2 = b0 * collective, b1 * collective, b2 * collective
        # Vertical anti-windup.
        if (t2 <= thr_min and e2 <= 0.0) or (t2 >= thr_max and e2 >= 0.0):
            e2 = 0.0
        # Prioritize vertical thrust, keeping a horizontal margin.
        thr_xy_norm = math.hypot(t0, t1)
        allocated_xy = min(thr_xy_norm, self._thr_xy_margin_n)
        t2 = min(t2, math.sqrt(thr_max ** 2 - allocated_xy ** 2))
        thr_max_xy = math.sqrt(max(thr_max ** 2 - t2 ** 2, 0.0))
        if thr_xy_norm > thr_max_xy:
            s = thr_max_xy / thr_xy_norm
            t0, t1 = t0 * s, t1 * s
        # Tracking anti-windup on xy: feed back what the saturations took away.
        pr0, pr1 = t0 / mass, t1 / mass
        if d0 * d0 + d1 * d1 > pr0 * pr0 + pr1 * pr1:
            l0, l1 = pr0, pr1
        else:
            l0, l1 = d0, d1
        k = 2.0 / g.vel_xy_p
        e0 -= k * (d0 - l0)
        e1 -= k * (d1 - l1)
        if not landed and dt > 0.0:
            vi0, vi1, vi2 = self._vel_i
            vint[0] = i0 + _nz(e0) * vi0 * dt
            vint[1] = i1 + _nz(e1) * vi1 * dt
            vint[2] = i2 + _nz(e2) * vi2 * dt
        return (s0, s1, s2), (a0, a1, a2), (t0, t1, t2)

    def _attitude_control(self, q: Quat, q_sp: Quat, yaw_rate_ff: float) -> Vec3:
        """PX4 ``AttitudeControl``: the body rate setpoint (3,) [rad/s] from the attitude error,
        tilt first, yaw weighted by ``yaw_weight``."""
        qd_red = _quat_between(_body_z(q), _body_z(q_sp))
        if abs(qd_red[1]) > 1.0 - 1e-5 or abs(qd_red[2]) > 1.0 - 1e-5:
            qd_red = q_sp
        else:
            qd_red = _qmul(qd_red, q)
        q_mix = _qcanonical(_qmul(_qconj(qd_red), q_sp))
        w = self.gains.yaw_weight
        mw = min(max(q_mix[0], -1.0), 1.0)
        mz = min(max(q_mix[3], -1.0), 1.0)
        qd = _qmul(qd_red, (math.cos(w * math.acos(mw)), 0.0, 0.0, math.sin(w * math.asin(mz))))
        qe = _qcanonical(_qmul(_qconj(q), qd))
        p = self._att_p
        r0, r1, r2 = 2.0 * qe[1] * p[0], 2.0 * qe[2] * p[1], 2.0 * qe[3] * p[2]
        if math.isfinite(yaw_rate_ff):
            z0, z1, z2 = _world_z(q)  # world z in body axes
            r0, r1, r2 = r0 + z0 * yaw_rate_ff, r1 + z1 * yaw_rate_ff, r2 + z2 * yaw_rate_ff
        m = self._rate_max
        return _clip(r0, m[0]), _clip(r1, m[1]), _clip(r2, m[2])

    def _rate_control(self, rates: list[float], rates_sp: Vec3, dt: float,
                      landed: bool) -> Vec3:
        """PX4 ``RateControl``: normalized torque (3,) from the body-rate error."""
        kp0, kp1, kp2 = self._rate_p
        kd0, kd1, kd2 = self._rate_d
        kf0, kf1, kf2 = self._rate_ff
        rint = self._rate_int
        i0, i1, i2 = rint
        rd0, rd1, rd2 = self._rate_dot
        sp0, sp1, sp2 = rates_sp
        e0, e1, e2 = sp0 - rates[0], sp1 - rates[1], sp2 - rates[2]
        torque = (kp0 * e0 + i0 - kd0 * rd0 + kf0 * sp0,
                  kp1 * e1 + i1 - kd1 * rd1 + kf1 * sp1,
                  kp2 * e2 + i2 - kd2 * rd2 + kf2 * sp2)
        if not landed and dt > 0.0:
            ki, lim = self._rate_i, self._rate_int_lim
            sat_pos, sat_neg = self._sat_pos, self._sat_neg
            for i, e in enumerate((e0, e1, e2)):
                if sat_pos[i]:
                    e = min(e, 0.0)
                if sat_neg[i]:
                    e = max(e, 0.0)
                i_factor = max(0.0, 1.0 - (e / _RATE_I_RELAX_RAD_S) ** 2)
                rint[i] = _clip(rint[i] + i_factor * ki[i] * e * dt, lim[i])
        return torque

    def _mix(self, thrust_n: float, m0: float, m1: float,
             m2: float) -> tuple[tuple[float, ...], bool]:
        """:func:`mix_with_priorities`; also sets the rate integrators' saturation flags.
        Returns the rotor thrusts (4,) [N] and whether the demand could not be met."""
        out = _mix_f(self._mixer_cols, thrust_n, m0, m1, m2, self._t_min, self._t_max)
        o0, o1, o2, o3 = out
        r0, r1, r2, r3 = self._alloc_rows
        # What the rotors deliver (thrust, moments) against what was demanded, per row.
        h0 = r0[0] * o0 + r0[1] * o1 + r0[2] * o2 + r0[3] * o3
        h1 = r1[0] * o0 + r1[1] * o1 + r1[2] * o2 + r1[3] * o3
        h2 = r2[0] * o0 + r2[1] * o1 + r2[2] * o2 + r2[3] * o3
        h3 = r3[0] * o0 + r3[1] * o1 + r3[2] * o2 + r3[3] * o3
        tol0 = 1e-6 * (1.0 + abs(thrust_n))
        tol1, tol2, tol3 = 1e-6 * (1.0 + abs(m0)), 1e-6 * (1.0 + abs(m1)), 1e-6 * (1.0 + abs(m2))
        self._sat_pos = (h1 < m0 - tol1, h2 < m1 - tol2, h3 < m2 - tol3)
        self._sat_neg = (h1 > m0 + tol1, h2 > m1 + tol2, h3 > m2 + tol3)
        saturated = (abs(h0 - thrust_n) > tol0 or abs(h1 - m0) > tol1 or abs(h2 - m1) > tol2
                     or abs(h3 - m2) > tol3)
        return out, saturated


def _filtered_derivative(x: list[float], prev: list[float] | None, filt: list[float],
                         dt: float, tau: float) -> list[float]:
    """First-order low-pass (time constant ``tau`` [s]) of the finite difference of ``x``."""
    if prev is None:
        return [0.0, 0.0, 0.0]
    if dt <= 0.0:
        return filt
    alpha = dt / (dt + tau)
    f0, f1, f2 = filt
    return [f0 + alpha * ((x[0] - prev[0]) / dt - f0), f1 + alpha * ((x[1] - prev[1]) / dt - f1),
            f2 + alpha * ((x[2] - prev[2]) / dt - f2)]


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
    m = np.asarray(mixer, dtype=float)
    cols = tuple(tuple(float(v) for v in m[:, j]) for j in range(4))
    m0, m1, m2 = _floats(moments_n_m)
    return np.array(_mix_f(cols, float(thrust_n), m0, m1, m2, float(thrust_min_n),
                           float(thrust_max_n)))


def _mix_f(cols: tuple[tuple[float, ...], ...], thrust_n: float, m0: float, m1: float,
           m2: float, lo: float, hi: float) -> tuple[float, ...]:
    """:func:`mix_with_priorities` on floats; ``cols``: the mixer's four columns."""
    c0, c1, c2, c3 = cols
    t = [c0[0] * thrust_n + c1[0] * m0 + c2[0] * m1, c0[1] * thrust_n + c1[1] * m0 + c2[1] * m1,
         c0[2] * thrust_n + c1[2] * m0 + c2[2] * m1, c0[3] * thrust_n + c1[3] * m0 + c2[3] * m1]
    # Each desaturation is a no-op when every rotor is in range (the rule in flight): test
    # that here, without the call.
    if not (lo <= min(t) and max(t) <= hi):
        t = _desaturate(t, c0, lo, hi, reduce_only=True)
        t = _desaturate(t, c1, lo, hi)
        t = _desaturate(t, c2, lo, hi)
    t = [t[0] + c3[0] * m2, t[1] + c3[1] * m2, t[2] + c3[2] * m2, t[3] + c3[3] * m2]
    hi_yaw = hi + (hi - lo) * _MIN_YAW_MARGIN
    if not (lo <= min(t) and max(t) <= hi_yaw):
        t = _desaturate(t, c3, lo, hi_yaw)
    if not (lo <= min(t) and max(t) <= hi):
        t = _desaturate(t, c0, lo, hi, reduce_only=True)
    t0, t1, t2, t3 = t
    return (min(max(t0, lo), hi), min(max(t1, lo), hi), min(max(t2, lo), hi),
            min(max(t3, lo), hi))


def _desaturation_gain(t: list[float], direction: tuple[float, ...], lo: float,
                       hi: float) -> float:
    """PX4 ``computeDesaturationGain``: the step along ``direction`` that best removes the
    saturation of ``t`` (sum of the most negative and most positive fixes)."""
    k_min = 0.0
    k_max = 0.0
    for ti, di in zip(t, direction, strict=True):
        if abs(di) < 1e-12:
            continue
        if ti < lo:
            k = (lo - ti) / di
            k_min, k_max = min(k_min, k), max(k_max, k)
        if ti > hi:
            k = (hi - ti) / di
            k_min, k_max = min(k_min, k), max(k_max, k)
    return k_min + k_max


def _desaturate(t: list[float], direction: tuple[float, ...], lo: float, hi: float,
                reduce_only: bool = False) -> list[float]:
    """PX4 ``desaturateActuators``: move ``t`` along ``direction`` to unsaturate, then half
    again for a symmetric result. ``reduce_only``: skip if the first step would go along
    ``direction`` (used with the thrust direction: airmode off never adds thrust)."""
    if lo <= min(t) and max(t) <= hi:
        return t
    k = _desaturation_gain(t, direction, lo, hi)
    if reduce_only and k > 0.0:
        return t
    t = [ti + k * di for ti, di in zip(t, direction, strict=True)]
    k = 0.5 * _desaturation_gain(t, direction, lo, hi)
    return [ti + k * di for ti, di in zip(t, direction, strict=True)]


def _yaw_of_f(q: Quat) -> float:
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _yaw_of(q: np.ndarray) -> float:
    """ψ [rad] of a quaternion [w, x, y, z] (3-2-1)."""
    w, x, y, z = _floats(q)
    return _yaw_of_f((w, x, y, z))
