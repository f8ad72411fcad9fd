"""The simulated quadrotor: rigid-body dynamics (8), the mixer (7), motors, ground contact and
collisions, integrated with a fixed-step fourth-order Runge-Kutta scheme.

Model (paper III-B, eqs. (7)-(8); world ENU z up, body x forward / y left / z up)::

    ṙ = v                                                   (8a)
    m v̇ = R(q) [0, 0, u₁]ᵀ - m g e₃ - c_d v                  (8b, plus optional linear drag)
    q̇ = ½ q ⊗ [0, ω]                                        (8c, as a quaternion)
    I ω̇ = [u₂, u₃, u₄]ᵀ - ω × I ω                           (8d)
    Ṫ_p = (T_cmd,p - T_p) / τ_m,   p = 1..4                 (first-order motor lag)
    u = M_u,T T                                             (the allocation, inverse of (7))

The attitude is integrated as a unit quaternion (renormalized after every step) rather than as
the 321 Tait-Bryan angles of (8c), which are singular at θ = ±π/2; the angles are exposed
(:attr:`Quadrotor.roll_rad` ...). The mixer is :func:`tacflight.trajectory.flatness.mixer_matrix`
(PX4 quad-X numbering: 1 front-right CCW, 2 rear-left CCW, 3 front-left CW, 4 rear-right CW),
the same matrix the trajectory planner uses, so a planned ``Setpoint.rotor_thrusts_n`` flies the
planned moments. As in (8), the inertial counter-torque and gyroscopic effects are neglected;
aerodynamic drag is an optional isotropic linear force ``-c_d v`` (0 by default, as in (8)).

Rotor commands are thrusts [N]. Armed, each command is clipped to [T_min, T_max] (an armed
propeller idles at T_min); disarmed, every command is 0. The actual thrust follows the clipped
command through the motor lag, integrated with the rest of the state.

Ground contact (simple, documented): the floor is the world's ``bounds_min_m[2]``. The vehicle
rests on its landing gear with its centre of mass ``landing_gear_height_m`` above the floor.
While *landed* it is held level at rest (heading kept, v = ω = 0; the floor and friction carry
it) until the total rotor thrust exceeds m g, when it lifts off. An airborne step that ends
below the rest height is a touchdown: the vehicle is put back on the floor, landed. A
touchdown faster than ``max_touchdown_speed_m_s`` or more tilted than
``max_touchdown_tilt_rad`` is a crash and counts as a collision with the floor; a gentle
touchdown (a landing) and resting on the floor do not. Without a world there is no floor.

Collisions (ground truth): the vehicle is a sphere of radius ``collision_radius_m`` about its
centre of mass. It collides while the exact distance from its centre to the nearest solid other
than the floor (:meth:`sitl.world.World.obstacle_distance`, on a copy of the world whose floor
is moved far down) is below that radius. Each entry into contact is one collision
(:attr:`Quadrotor.collisions`, :attr:`Quadrotor.collision_log`); :attr:`Quadrotor.colliding`
says whether it is in contact now and :attr:`Quadrotor.crashed` whether it ever was. There is
no collision response: the mission runner ends a mission at its first collision. The distance
is only recomputed once the vehicle has moved farther than its clearance at the last check
(the distance is 1-Lipschitz), so the check is exact and cheap in open space.

The hot loop (:meth:`Quadrotor.step`) is scalar Python over a 17-element state
``[r (3), v (3), q (4), ω (3), T (4)]``, the RK4 stages written out on local floats (about
8 µs a step, four evaluations of (8)): on vectors this small that beats numpy, whose per-call
overhead dominates, and loops or comprehensions over the 17 entries, which cost twice as much.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from sitl.world import World
from tacflight.messages import Pose, VehicleState, quat_from_euler, quat_to_euler
from tacflight.params import VehicleParams, check_nonnegative, check_positive, check_range
from tacflight.trajectory.flatness import GRAVITY_M_S2, allocation_matrix

_FLOOR_DROP_M = 1.0e3
"""How far the floor of the world copy used for collision checks is moved down [m]."""

_LIPSCHITZ_MARGIN_M = 1e-9
"""Slack on the skip-the-distance-check test [m], against rounding."""


@dataclass(frozen=True)
class QuadrotorSimParams:
    """Simulation parameters of :class:`Quadrotor` (the vehicle itself is
    :class:`tacflight.params.VehicleParams`)."""

    rate_hz: float = 400.0
    """Integration rate of the fixed-step RK4 [Hz]; the default step is 1 / rate_hz. >= 250.
    Default 400."""
    motor_time_constant_s: float = 0.03
    """τ_m of the first-order motor lag [s]: a thrust step reaches 63 % in τ_m. > 0 and at
    least one default step (RK4 stays accurate for steps up to about 2 τ_m). Default 0.03."""
    linear_drag_coeff_n_s_m: float = 0.0
    """c_d of the optional isotropic linear drag force -c_d v (world frame) [N s/m]. >= 0.
    Default 0 (no drag, as in (8))."""
    collision_radius_m: float = 0.25
    """Radius of the vehicle's collision sphere about its centre of mass [m], propellers
    included. > 0. Default 0.25 (the planner's default vehicle radius)."""
    landing_gear_height_m: float = 0.1
    """Height of the centre of mass above the floor when resting on the landing gear [m]. > 0.
    Default 0.1."""
    max_touchdown_speed_m_s: float = 1.5
    """Touchdowns faster than this (speed of the centre of mass) are crashes [m/s]. > 0.
    Default 1.5."""
    max_touchdown_tilt_rad: float = 0.5
    """Touchdowns with the body z axis tilted more than this from the vertical are crashes
    [rad]. In (0, π]. Default 0.5 (29°)."""

    def __post_init__(self) -> None:
        check_range("sim.rate_hz", self.rate_hz, 250.0, 1.0e5)
        check_positive("sim.motor_time_constant_s", self.motor_time_constant_s)
        if self.motor_time_constant_s < self.dt_s:
            raise ValueError(f"sim.motor_time_constant_s must be >= one step (1 / sim.rate_hz = "
                             f"{self.dt_s:.4g} s), got {self.motor_time_constant_s!r}")
        check_nonnegative("sim.linear_drag_coeff_n_s_m", self.linear_drag_coeff_n_s_m)
        check_positive("sim.collision_radius_m", self.collision_radius_m)
        check_positive("sim.landing_gear_height_m", self.landing_gear_height_m)
        check_positive("sim.max_touchdown_speed_m_s", self.max_touchdown_speed_m_s)
        check_range("sim.max_touchdown_tilt_rad", self.max_touchdown_tilt_rad, 0.0, math.pi,
                    lo_open=True)

    @property
    def dt_s(self) -> float:
        """The default integration step 1 / rate_hz [s]."""
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class CollisionEvent:
    """One collision. ``time_s`` [s] sim time; ``position_enu_m`` (3,) the centre of mass, ENU
    [m]; ``kind``: ``"obstacle"`` (a wall, the ceiling or a box came within the collision
    radius) or ``"floor"`` (a crash landing); ``distance_m``: the distance from the centre to
    the solid [m] (for a crash landing, the rest height); ``speed_m_s``: speed at impact [m/s].
    """

    time_s: float
    position_enu_m: np.ndarray
    kind: str
    distance_m: float
    speed_m_s: float


class Quadrotor:
    """A quadrotor flying (8) in a :class:`~sitl.world.World` (or in free space).

    ``vehicle``: mass, inertia, arm, rotor constants and thrust limits. ``sim``: rate, motor
    lag, drag, collision radius, landing gear (defaults if ``None``). ``world``: the world it
    flies in, for the floor and the collisions; ``None``: free space, no floor, no collisions.
    ``initial_pose``: position ENU [m] and attitude; ``None``: resting on the world's floor
    under its start point with its start heading (the origin, level, without a world). A pose
    at or below the rest height above the floor starts landed (snapped onto the floor, level).
    ``vel_enu_m_s`` (3,) [m/s] and ``body_rates_rad_s`` (3,) body frame [rad/s]: initial
    velocities (ignored if landed). ``armed``: whether the motors accept commands.
    ``rotor_thrusts_n`` (4,) [N]: initial actual rotor thrusts (default 0). ``time_s``: the
    initial sim time [s].
    """

    def __init__(
        self,
        vehicle: VehicleParams,
        sim: QuadrotorSimParams | None = None,
        world: World | None = None,
        initial_pose: Pose | None = None,
        *,
        vel_enu_m_s: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0),
        body_rates_rad_s: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0),
        armed: bool = False,
        rotor_thrusts_n: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0, 0.0),
        time_s: float = 0.0,
    ) -> None:
        self.vehicle = vehicle
        self.sim = sim if sim is not None else QuadrotorSimParams()
        self.world = world
        self._floor_z = None if world is None else float(world.bounds_min_m[2])
        self._collision_world = None
        if world is not None:
            lo = world.bounds_min_m
            self._collision_world = dataclasses.replace(
                world, bounds_min_m=(lo[0], lo[1], lo[2] - _FLOOR_DROP_M))

        m = vehicle.mass_kg
        self._inv_m = 1.0 / m
        self._weight_n = m * GRAVITY_M_S2
        self._ixx = vehicle.inertia_xx_kg_m2
        self._iyy = vehicle.inertia_yy_kg_m2
        self._izz = vehicle.inertia_zz_kg_m2
        alloc = allocation_matrix(vehicle)
        self._alloc_rows = tuple(tuple(float(v) for v in row) for row in alloc[1:])
        self._inv_tau = 1.0 / self.sim.motor_time_constant_s
        self._drag = self.sim.linear_drag_coeff_n_s_m
        self._deriv = self._make_deriv()
        self._rest_z_m = self._rest_z()

        if initial_pose is None:
            if world is None:
                initial_pose = Pose.from_yaw([0.0, 0.0, 0.0], 0.0)
            else:
                start = np.asarray(world.start_m, dtype=float).copy()
                start[2] = self._rest_z()
                initial_pose = Pose.from_yaw(start, world.start_yaw_rad)
        initial_pose.validate()
        q = np.asarray(initial_pose.quat_wxyz, dtype=float)
        q = q / np.linalg.norm(q)
        vel = _vector("vel_enu_m_s", vel_enu_m_s, 3)
        rates = _vector("body_rates_rad_s", body_rates_rad_s, 3)
        thrusts = _vector("rotor_thrusts_n", rotor_thrusts_n, 4)
        if np.any(thrusts < 0.0):
            raise ValueError(f"rotor_thrusts_n must be >= 0, got {thrusts}")
        self._x: list[float] = [
            *np.asarray(initial_pose.position_enu_m, dtype=float).tolist(),
            *vel.tolist(), *q.tolist(), *rates.tolist(), *thrusts.tolist()]
        self._time_s = float(time_s)
        self._armed = bool(armed)
        self._cmd: list[float] = [0.0, 0.0, 0.0, 0.0]
        self._landed = False
        if self._x[2] <= self._rest_z():
            self._set_landed()

        self._colliding = False
        self.collision_log: list[CollisionEvent] = []
        """Every collision so far, in order."""
        self._clear_from: tuple[float, float, float] | None = None
        self._clear_radius_m = 0.0
        self._check_collision()

    # ----------------------------------------------------------------------------------------
    # Commands and integration
    # ----------------------------------------------------------------------------------------

    def arm(self) -> None:
        """Arm the motors: from now on rotor commands are clipped to [T_min, T_max]."""
        self._armed = True

    def disarm(self) -> None:
        """Disarm the motors: from now on every rotor command is 0 (they spin down with the lag)."""
        self._armed = False

    @property
    def armed(self) -> bool:
        """Whether the motors accept commands."""
        return self._armed

    def step(self, rotor_commands_n: Sequence[float] | np.ndarray,
             dt_s: float | None = None) -> None:
        """Advance by one RK4 step of ``dt_s`` [s] (default ``sim.dt_s``) holding the rotor
        thrust commands ``rotor_commands_n`` (4,) [N] (PX4 quad-X numbering) constant.

        Commands are clipped to [T_min, T_max] while armed and replaced by 0 while disarmed.
        Raises ``ValueError`` for a step that is not positive or longer than 2 τ_m (where RK4
        on the motor lag stops being accurate), or a command that is not 4 finite numbers.
        """
        dt = self.sim.dt_s if dt_s is None else float(dt_s)
        if not (math.isfinite(dt) and 0.0 < dt <= 2.0 * self.sim.motor_time_constant_s):
            raise ValueError(f"dt_s must lie in (0, 2 sim.motor_time_constant_s = "
                             f"{2.0 * self.sim.motor_time_constant_s:.4g}], got {dt_s!r}")
        self._set_command(rotor_commands_n)
        self._step(dt)

    def _step(self, dt: float) -> None:
        """One step of ``dt`` [s] under the command in force."""
        if self._landed and sum(self._x[13:17]) > self._weight_n:
            self._landed = False
        if self._landed:
            self._step_motors_only(dt)
        else:
            self._rk4(dt)
            self._touchdown()
        self._time_s += dt
        self._check_collision()

    def advance_to(self, t_s: float, rotor_commands_n: Sequence[float] | np.ndarray) -> int:
        """Step at the default rate, holding ``rotor_commands_n`` (4,) [N], until the sim time is
        within half a step of ``t_s`` [s]; returns the number of steps taken (0 if ``t_s`` is
        not ahead). Calling it at any controller rate keeps the sim clock within half a step of
        the controller's, without drift."""
        dt = self.sim.dt_s
        n = 0
        if self._time_s + 0.5 * dt <= t_s:
            self._set_command(rotor_commands_n)
            while self._time_s + 0.5 * dt <= t_s:
                self._step(dt)
                n += 1
        return n

    def _set_command(self, rotor_commands_n: Sequence[float] | np.ndarray) -> None:
        cmd = np.asarray(rotor_commands_n, dtype=float).reshape(-1).tolist()
        if len(cmd) != 4:
            raise ValueError(f"rotor_commands_n must be 4 finite thrusts [N], got "
                             f"{rotor_commands_n!r}")
        c1, c2, c3, c4 = cmd
        isfinite = math.isfinite
        if not (isfinite(c1) and isfinite(c2) and isfinite(c3) and isfinite(c4)):
            raise ValueError(f"rotor_commands_n must be 4 finite thrusts [N], got "
                             f"{rotor_commands_n!r}")
        if self._armed:
            lo, hi = self.vehicle.thrust_min_n, self.vehicle.thrust_max_n
            self._cmd = [min(max(c1, lo), hi), min(max(c2, lo), hi), min(max(c3, lo), hi),
                         min(max(c4, lo), hi)]
        else:
            self._cmd = [0.0, 0.0, 0.0, 0.0]

    def _make_deriv(self) -> Callable[..., tuple[float, ...]]:
        """``deriv(vx, vy, vz, qw, qx, qy, qz, wx, wy, wz, t1, t2, t3, t4)``: (v̇ (3), q̇ (4),
        ω̇ (3)) of (8) at that velocity, attitude, body rate and actual rotor thrusts, as a
        closure over the vehicle's constants only (local look-ups: this is the innermost loop;
        no reference to ``self``, so a copy of the vehicle stays independent). ṙ is v, and the
        motor lag Ṫ_p = (T_cmd,p - T_p) / τ_m is evaluated by the caller, which holds the
        command."""
        (a20, a21, a22, a23), (a30, a31, a32, a33), (a40, a41, a42, a43) = self._alloc_rows
        inv_m = self._inv_m
        d = self._drag * self._inv_m
        ixx, iyy, izz = self._ixx, self._iyy, self._izz
        kyz, kzx, kxy = izz - iyy, ixx - izz, iyy - ixx
        g = GRAVITY_M_S2

        def deriv(vx: float, vy: float, vz: float, qw: float, qx: float, qy: float, qz: float,
                  wx: float, wy: float, wz: float, t1: float, t2: float, t3: float,
                  t4: float) -> tuple[float, ...]:
            f = (t1 + t2 + t3 + t4) * inv_m
            return (
                f * 2.0 * (qx * qz + qw * qy) - d * vx,
                f * 2.0 * (qy * qz - qw * qx) - d * vy,
                f * (1.0 - 2.0 * (qx * qx + qy * qy)) - d * vz - g,
                -0.5 * (qx * wx + qy * wy + qz * wz),
                0.5 * (qw * wx + qy * wz - qz * wy),
                0.5 * (qw * wy + qz * wx - qx * wz),
                0.5 * (qw * wz + qx * wy - qy * wx),
                (a20 * t1 + a21 * t2 + a22 * t3 + a23 * t4 - kyz * wy * wz) / ixx,
                (a30 * t1 + a31 * t2 + a32 * t3 + a33 * t4 - kzx * wz * wx) / iyy,
                (a40 * t1 + a41 * t2 + a42 * t3 + a43 * t4 - kxy * wx * wy) / izz,
            )

        return deriv

    def _rk4(self, dt: float) -> None:
        """One classical RK4 step of the 17-element state, written out on scalars.

        Stage s = 1..4 evaluates the derivative k_s at x + c_s dt k_{s-1} (c = 0, ½, ½, 1): its
        v̇, q̇, ω̇ are ``a*``, ``b*``, ``e*``, ``f*`` (from ``deriv``) and its Ṫ ``m*``, ``n*``,
        ``o*``, ``p*``; the new state is x + dt/6 (k1 + 2 (k2 + k3) + k4), then q renormalized.
        The position never enters a derivative, so the stages only carry its rate, the stage
        velocity. (Unrolled: comprehensions over the 17 entries cost twice as much.)
        """
        px, py, pz, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz, t1, t2, t3, t4 = self._x
        c1, c2, c3, c4 = self._cmd
        k = self._inv_tau
        deriv = self._deriv
        h2 = 0.5 * dt
        # Stage 1 at x.
        a3, a4, a5, a6, a7, a8, a9, a10, a11, a12 = deriv(
            vx, vy, vz, qw, qx, qy, qz, wx, wy, wz, t1, t2, t3, t4)
        m1, m2, m3, m4 = (c1 - t1) * k, (c2 - t2) * k, (c3 - t3) * k, (c4 - t4) * k
        # Stage 2 at x + dt/2 k1.
        v2x, v2y, v2z = vx + h2 * a3, vy + h2 * a4, vz + h2 * a5
        s1, s2, s3, s4 = t1 + h2 * m1, t2 + h2 * m2, t3 + h2 * m3, t4 + h2 * m4
        b3, b4, b5, b6, b7, b8, b9, b10, b11, b12 = deriv(
            v2x, v2y, v2z, qw + h2 * a6, qx + h2 * a7, qy + h2 * a8, qz + h2 * a9,
            wx + h2 * a10, wy + h2 * a11, wz + h2 * a12, s1, s2, s3, s4)
        n1, n2, n3, n4 = (c1 - s1) * k, (c2 - s2) * k, (c3 - s3) * k, (c4 - s4) * k
        # Stage 3 at x + dt/2 k2.
        v3x, v3y, v3z = vx + h2 * b3, vy + h2 * b4, vz + h2 * b5
        s1, s2, s3, s4 = t1 + h2 * n1, t2 + h2 * n2, t3 + h2 * n3, t4 + h2 * n4
        e3, e4, e5, e6, e7, e8, e9, e10, e11, e12 = deriv(
            v3x, v3y, v3z, qw + h2 * b6, qx + h2 * b7, qy + h2 * b8, qz + h2 * b9,
            wx + h2 * b10, wy + h2 * b11, wz + h2 * b12, s1, s2, s3, s4)
        o1, o2, o3, o4 = (c1 - s1) * k, (c2 - s2) * k, (c3 - s3) * k, (c4 - s4) * k
        # Stage 4 at x + dt k3.
        v4x, v4y, v4z = vx + dt * e3, vy + dt * e4, vz + dt * e5
        s1, s2, s3, s4 = t1 + dt * o1, t2 + dt * o2, t3 + dt * o3, t4 + dt * o4
        f3, f4, f5, f6, f7, f8, f9, f10, f11, f12 = deriv(
            v4x, v4y, v4z, qw + dt * e6, qx + dt * e7, qy + dt * e8, qz + dt * e9,
            wx + dt * e10, wy + dt * e11, wz + dt * e12, s1, s2, s3, s4)
        p1, p2, p3, p4 = (c1 - s1) * k, (c2 - s2) * k, (c3 - s3) * k, (c4 - s4) * k
        h6 = dt / 6.0
        qw = qw + h6 * (a6 + 2.0 * (b6 + e6) + f6)
        qx = qx + h6 * (a7 + 2.0 * (b7 + e7) + f7)
        qy = qy + h6 * (a8 + 2.0 * (b8 + e8) + f8)
        qz = qz + h6 * (a9 + 2.0 * (b9 + e9) + f9)
        n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        self._x = [
            px + h6 * (vx + 2.0 * (v2x + v3x) + v4x),
            py + h6 * (vy + 2.0 * (v2y + v3y) + v4y),
            pz + h6 * (vz + 2.0 * (v2z + v3z) + v4z),
            vx + h6 * (a3 + 2.0 * (b3 + e3) + f3),
            vy + h6 * (a4 + 2.0 * (b4 + e4) + f4),
            vz + h6 * (a5 + 2.0 * (b5 + e5) + f5),
            qw / n, qx / n, qy / n, qz / n,
            wx + h6 * (a10 + 2.0 * (b10 + e10) + f10),
            wy + h6 * (a11 + 2.0 * (b11 + e11) + f11),
            wz + h6 * (a12 + 2.0 * (b12 + e12) + f12),
            t1 + h6 * (m1 + 2.0 * (n1 + o1) + p1),
            t2 + h6 * (m2 + 2.0 * (n2 + o2) + p2),
            t3 + h6 * (m3 + 2.0 * (n3 + o3) + p3),
            t4 + h6 * (m4 + 2.0 * (n4 + o4) + p4),
        ]

    def _step_motors_only(self, dt: float) -> None:
        decay = math.exp(-dt * self._inv_tau)
        for i in range(4):
            c = self._cmd[i]
            self._x[13 + i] = c + (self._x[13 + i] - c) * decay

    # ----------------------------------------------------------------------------------------
    # Ground contact and collisions
    # ----------------------------------------------------------------------------------------

    def _rest_z(self) -> float:
        """Height of the centre of mass resting on the floor [m] (-inf without a floor)."""
        if self._floor_z is None:
            return -math.inf
        return self._floor_z + self.sim.landing_gear_height_m

    def _set_landed(self) -> None:
        """Put the vehicle at rest on the floor: level, heading kept, v = ω = 0."""
        x = self._x
        _, _, yaw = quat_to_euler(np.array(x[6:10]))
        x[2] = self._rest_z()
        x[3:6] = [0.0, 0.0, 0.0]
        x[6:10] = quat_from_euler(0.0, 0.0, yaw).tolist()
        x[10:13] = [0.0, 0.0, 0.0]
        self._landed = True

    def _touchdown(self) -> None:
        if self._x[2] > self._rest_z_m:
            return
        x = self._x
        speed = math.sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5])
        cos_tilt = 1.0 - 2.0 * (x[7] * x[7] + x[8] * x[8])
        tilt = math.acos(min(max(cos_tilt, -1.0), 1.0))
        crash = (speed > self.sim.max_touchdown_speed_m_s
                 or tilt > self.sim.max_touchdown_tilt_rad)
        self._set_landed()
        if crash:
            self.collision_log.append(CollisionEvent(
                self._time_s, np.array(x[0:3]), "floor", self.sim.landing_gear_height_m, speed))

    def _check_collision(self) -> None:
        if self._collision_world is None:
            return
        x, y, z = self._x[0], self._x[1], self._x[2]
        if self._clear_from is not None:
            a, b, c = self._clear_from
            moved = math.sqrt((x - a) ** 2 + (y - b) ** 2 + (z - c) ** 2)
            if moved < self._clear_radius_m - _LIPSCHITZ_MARGIN_M:
                self._colliding = False
                return
        dist = float(self._collision_world.obstacle_distance(np.array([x, y, z])))
        clearance = dist - self.sim.collision_radius_m
        if clearance > 0.0:
            self._colliding = False
            self._clear_from = (x, y, z)
            self._clear_radius_m = clearance
            return
        self._clear_from = None
        if not self._colliding:
            v = self._x[3:6]
            self.collision_log.append(CollisionEvent(
                self._time_s, np.array([x, y, z]), "obstacle", dist,
                math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)))
        self._colliding = True

    # ----------------------------------------------------------------------------------------
    # Read-out
    # ----------------------------------------------------------------------------------------

    @property
    def time_s(self) -> float:
        """Sim time [s]."""
        return self._time_s

    @property
    def landed(self) -> bool:
        """Whether the vehicle is resting on the floor."""
        return self._landed

    @property
    def colliding(self) -> bool:
        """Whether the collision sphere is in contact with a solid (other than the floor) now."""
        return self._colliding

    @property
    def collisions(self) -> int:
        """How many collisions so far (entries into contact, and crash landings)."""
        return len(self.collision_log)

    @property
    def crashed(self) -> bool:
        """Whether any collision has happened: a mission is failed once this is true."""
        return bool(self.collision_log)

    @property
    def position_enu_m(self) -> np.ndarray:
        """r (3,), ENU [m], centre of mass."""
        return np.array(self._x[0:3])

    @property
    def quat_wxyz(self) -> np.ndarray:
        """q (4,), unit quaternion ``[w, x, y, z]`` body to world."""
        return np.array(self._x[6:10])

    @property
    def rotor_thrusts_n(self) -> np.ndarray:
        """The actual rotor thrusts T₁..T₄ (4,) [N] (after the motor lag)."""
        return np.array(self._x[13:17])

    @property
    def rotor_commands_n(self) -> np.ndarray:
        """The rotor thrust commands in force (4,) [N], after clipping / disarming."""
        return np.array(self._cmd)

    @property
    def inputs(self) -> np.ndarray:
        """u = [u₁, u₂, u₃, u₄] (4,) [N, N m, N m, N m] of the actual rotor thrusts."""
        return allocation_matrix(self.vehicle) @ self.rotor_thrusts_n

    @property
    def euler_rad(self) -> tuple[float, float, float]:
        """(roll φ, pitch θ, yaw ψ) [rad], the 321 Tait-Bryan angles of (8)."""
        return quat_to_euler(self.quat_wxyz)

    @property
    def roll_rad(self) -> float:
        """φ [rad]."""
        return self.euler_rad[0]

    @property
    def pitch_rad(self) -> float:
        """θ [rad]."""
        return self.euler_rad[1]

    @property
    def yaw_rad(self) -> float:
        """ψ [rad], in (-π, π]."""
        return self.euler_rad[2]

    @property
    def acc_enu_m_s2(self) -> np.ndarray:
        """r̈ (3,) world frame [m/s²] now (0 while landed)."""
        if self._landed:
            return np.zeros(3)
        return np.array(self._deriv(*self._x[3:17])[0:3])

    @property
    def state(self) -> VehicleState:
        """Ground truth :class:`~tacflight.messages.VehicleState` (copies)."""
        x = self._x
        return VehicleState(
            time_s=self._time_s,
            position_enu_m=np.array(x[0:3]),
            vel_enu_m_s=np.array(x[3:6]),
            quat_wxyz=np.array(x[6:10]),
            body_rates_rad_s=np.array(x[10:13]),
            acc_enu_m_s2=self.acc_enu_m_s2,
        )


def _vector(name: str, value: Sequence[float] | np.ndarray, n: int) -> np.ndarray:
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be {n} finite numbers, got {value!r}")
    return arr
