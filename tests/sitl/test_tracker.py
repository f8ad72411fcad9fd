"""The PX4-like setpoint tracker, closed loop on the simulated quadrotor (default vehicle and
gains): position steps, a circle with feed-forward, velocity, attitude and yaw setpoints,
limits, the mixer's priorities, and take-off / landing on a world's floor."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest

from sitl.quadrotor import Quadrotor, QuadrotorSimParams
from sitl.tracker import (
    AttitudeSetpoint,
    Idle,
    SetpointTracker,
    TrackerCommand,
    TrackerGains,
    TrajectorySetpoint,
    mix_with_priorities,
    thrust_to_attitude,
)
from sitl.world import World
from tacflight.messages import Pose, Setpoint, quat_from_euler, quat_to_euler, quat_to_matrix
from tacflight.params import VehicleParams
from tacflight.trajectory.flatness import GRAVITY_M_S2, allocation_matrix, mixer_matrix

VEHICLE = VehicleParams()
SIM = QuadrotorSimParams()
HOVER = VEHICLE.hover_thrust_n


@dataclass
class Flight:
    """Samples after every control tick: t (N,), position (N, 3), velocity (N, 3), euler (N, 3)
    (roll, pitch, yaw), body rates (N, 3), the tracker's velocity setpoint (N, 3)."""

    t: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    euler: np.ndarray
    rates: np.ndarray
    vel_sp: np.ndarray
    quad: Quadrotor

    def at(self, t_s: float) -> int:
        return int(np.searchsorted(self.t, t_s - 1e-9))

    def after(self, t_s: float) -> np.ndarray:
        return self.t >= t_s - 1e-9


def fly(command: TrackerCommand | Callable[[float], TrackerCommand], duration_s: float,
        position=(0.0, 0.0, 2.0), yaw_rad: float = 0.0, gains: TrackerGains | None = None,
        control_hz: float | None = None, quad: Quadrotor | None = None, **quad_kw) -> Flight:
    """Fly the tracker on a quadrotor that starts hovering at ``position`` (or on ``quad``),
    the tracker at the sim rate (or ``control_hz``, with the sim advanced in between)."""
    if quad is None:
        quad = Quadrotor(VEHICLE, SIM, None, Pose.from_yaw(list(position), yaw_rad),
                         armed=True, rotor_thrusts_n=[HOVER] * 4, **quad_kw)
    tracker = SetpointTracker(VEHICLE, gains)
    dt = 1.0 / (control_hz or SIM.rate_hz)
    t0 = quad.time_s
    rows = []
    for k in range(round(duration_s / dt)):
        state = quad.state
        cmd = command(state.time_s - t0) if callable(command) else command
        rotors = tracker.update(state.time_s, state, cmd)
        if control_hz is None:
            quad.step(rotors)
        else:
            quad.advance_to(t0 + (k + 1) * dt, rotors)
        s = quad.state
        assert tracker.status is not None
        rows.append([quad.time_s - t0, *s.position_enu_m, *s.vel_enu_m_s, *quad.euler_rad,
                     *s.body_rates_rad_s, *tracker.status.vel_sp_enu_m_s])
    a = np.array(rows)
    return Flight(a[:, 0], a[:, 1:4], a[:, 4:7], a[:, 7:10], a[:, 10:13], a[:, 13:16], quad)


# --------------------------------------------------------------------------------------------
# Gains, commands, helpers
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("field", "value"), [
    ("pos_xy_p", 0.0), ("vel_xy_i", -1.0), ("max_tilt_rad", 2.0), ("thrust_max_fraction", 1.5),
    ("thrust_xy_margin_fraction", 0.9), ("yaw_weight", 0.0), ("rate_p", (0.15, 0.0, 0.2)),
    ("rate_int_limit", (0.3, 0.3)),
])
def test_gains_reject_bad_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=f"tracker.{field}"):
        TrackerGains(**{field: value})


def test_setpoints_reject_uncontrolled_axes_and_bad_attitudes():
    with pytest.raises(ValueError, match="axis z"):
        TrajectorySetpoint(position_enu_m=[1.0, 2.0, math.nan])
    with pytest.raises(ValueError, match="x and y"):
        TrajectorySetpoint(vel_enu_m_s=[1.0, math.nan, 0.0])
    with pytest.raises(ValueError, match="quat_wxyz"):
        AttitudeSetpoint(thrust_n=10.0, quat_wxyz=[0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="thrust_n"):
        AttitudeSetpoint(thrust_n=-1.0, quat_wxyz=[1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="body_rates"):
        AttitudeSetpoint(thrust_n=10.0)


def test_thrust_to_attitude_matches_the_euler_convention():
    """A thrust vector tilted by roll φ and pitch θ at heading ψ gives back (φ, θ, ψ)."""
    for roll, pitch, yaw in [(0.3, -0.2, 1.0), (-0.5, 0.4, -2.5), (0.0, 0.0, 3.0)]:
        q = quat_from_euler(roll, pitch, yaw)
        body_z = quat_to_matrix(q)[:, 2] * 7.0
        np.testing.assert_allclose(quat_to_euler(thrust_to_attitude(body_z, yaw)),
                                   (roll, pitch, yaw), atol=1e-12)


def test_unit_torques_follow_px4_normalization():
    """A unit roll/pitch torque is 2 l T_max, a unit yaw torque 4 (k_m/k_f) T_max [N m]."""
    tracker = SetpointTracker(VEHICLE)
    arm, t_max = VEHICLE.arm_length_m, VEHICLE.thrust_max_n
    c = VEHICLE.yaw_moment_per_thrust_m
    np.testing.assert_allclose(tracker.moment_per_torque_n_m,
                               [2 * arm * t_max, 2 * arm * t_max, 4 * c * t_max], rtol=1e-12)


def test_mixer_priorities():
    """Unsaturated: exact. Near T_max: the thrust gives way, roll and pitch are kept. Big yaw:
    yaw gives way, roll, pitch and thrust are kept. Near T_min: roll gives way (airmode off
    never adds thrust). Always within [T_min, T_max]."""
    mixer, alloc = mixer_matrix(VEHICLE), allocation_matrix(VEHICLE)
    lo, hi = VEHICLE.thrust_min_n, VEHICLE.thrust_max_n

    def mix(u1, moments):
        t = mix_with_priorities(mixer, u1, np.array(moments), lo, hi)
        assert np.all(t >= lo - 1e-12) and np.all(t <= hi + 1e-12)
        return alloc @ t

    np.testing.assert_allclose(mix(15.0, [0.3, -0.2, 0.05]), [15.0, 0.3, -0.2, 0.05],
                               atol=1e-12)
    u = mix(33.0, [1.5, 0.0, 0.0])
    assert u[1] == pytest.approx(1.5) and u[0] < 33.0
    u = mix(15.0, [0.5, 0.5, 1.0])
    np.testing.assert_allclose(u[:3], [15.0, 0.5, 0.5], atol=1e-9)
    assert 0.0 < u[3] < 1.0
    u = mix(2.0, [1.0, 0.0, 0.0])
    assert u[0] == pytest.approx(2.0) and 0.0 < u[1] < 1.0


def test_idle_gives_idle_thrust():
    tracker = SetpointTracker(VEHICLE)
    quad = Quadrotor(VEHICLE, SIM, None, Pose.from_yaw([0.0, 0.0, 2.0], 0.0), armed=True)
    np.testing.assert_array_equal(tracker.update(0.0, quad.state, Idle()),
                                  VEHICLE.thrust_min_n)


# --------------------------------------------------------------------------------------------
# Position control
# --------------------------------------------------------------------------------------------


def test_hover_hold_stays_put():
    f = fly(TrajectorySetpoint.hold([0.0, 0.0, 2.0], 0.0), 2.0)
    assert np.max(np.linalg.norm(f.pos - [0.0, 0.0, 2.0], axis=1)) < 1e-6


@pytest.mark.parametrize("axis", [0, 2])
def test_one_metre_step_settles(axis):
    """A 1 m step in x (or z): within 0.1 m after 4 s (x) / 3 s (z), overshoot < 25 %, the
    other axes undisturbed (< 0.02 m)."""
    target = np.array([0.0, 0.0, 2.0])
    target[axis] += 1.0
    f = fly(TrajectorySetpoint.hold(target, 0.0), 8.0)
    err = f.pos[:, axis] - target[axis]
    settle_s = 4.0 if axis == 0 else 3.0
    assert np.max(np.abs(err[f.after(settle_s)])) < 0.1
    assert np.max(err) < 0.25  # overshoot, of a 1 m step
    assert abs(err[-1]) < 0.02
    others = [a for a in range(3) if a != axis]
    assert np.max(np.abs(f.pos[:, others] - target[others])) < 0.02


def test_circle_with_feed_forward():
    """Radius 2 m at 1 m/s (ω = 0.5 rad/s, 0.5 m/s² centripetal) with velocity and
    acceleration feed-forward, from hover at the circle's start: the error is < 0.15 m once the
    start-up transient is over (after 8 s)."""
    radius, omega = 2.0, 0.5

    def reference(t: float) -> TrajectorySetpoint:
        c, s = math.cos(omega * t), math.sin(omega * t)
        return TrajectorySetpoint(
            [radius * c, radius * s, 2.0], [-radius * omega * s, radius * omega * c, 0.0],
            [-radius * omega**2 * c, -radius * omega**2 * s, 0.0], 0.0)

    f = fly(reference, 16.0, position=(radius, 0.0, 2.0))
    t = f.t
    ref = np.stack([radius * np.cos(omega * t), radius * np.sin(omega * t),
                    np.full_like(t, 2.0)], axis=1)
    err = np.linalg.norm(f.pos - ref, axis=1)
    assert np.max(err[f.after(8.0)]) < 0.15
    assert np.max(np.abs(f.pos[:, 2] - 2.0)) < 0.05


def test_planner_setpoint_is_followed():
    """A :class:`Setpoint` (here a 0.5 m/s constant-velocity line) through from_setpoint."""
    def reference(t: float) -> TrajectorySetpoint:
        sp = Setpoint(time_s=t, position_enu_m=np.array([0.5 * t, 0.0, 2.0]),
                      vel_enu_m_s=np.array([0.5, 0.0, 0.0]), acc_enu_m_s2=np.zeros(3),
                      yaw_rad=0.0, yaw_rate_rad_s=0.0, thrust_n=2 * HOVER,
                      quat_wxyz=np.array([1.0, 0.0, 0.0, 0.0]), roll_rad=0.0, pitch_rad=0.0,
                      body_rates_rad_s=np.zeros(3), rotor_thrusts_n=np.full(4, HOVER))
        return TrajectorySetpoint.from_setpoint(sp)

    f = fly(reference, 6.0, vel_enu_m_s=(0.5, 0.0, 0.0))
    err = np.linalg.norm(f.pos - np.stack([0.5 * f.t, 0 * f.t, 0 * f.t + 2.0], axis=1), axis=1)
    assert np.max(err) < 0.02


def test_long_step_respects_speed_and_tilt_limits():
    """20 m away with max_vel_xy 2 m/s and max tilt 10°: the velocity setpoint is limited to
    2 m/s, the speed overshoots it by < 15 % (PX4's velocity PI, wound up while accelerating,
    unwinds slowly) and comes back within 0.1 m/s by 8 s; the tilt reaches and respects the
    limit (± 0.02 rad)."""
    gains = TrackerGains(max_vel_xy_m_s=2.0, max_tilt_rad=math.radians(10.0))
    f = fly(TrajectorySetpoint.hold([20.0, 0.0, 2.0], 0.0), 8.0, gains=gains)
    assert np.max(np.linalg.norm(f.vel_sp[:, :2], axis=1)) <= 2.0 + 1e-9
    speed = np.linalg.norm(f.vel[:, :2], axis=1)
    assert np.max(speed) < 2.3
    assert speed[-1] == pytest.approx(2.0, abs=0.1)
    tilt = np.arccos(np.cos(f.euler[:, 0]) * np.cos(f.euler[:, 1]))
    assert np.max(tilt) < math.radians(10.0) + 0.02
    assert np.max(tilt) > math.radians(10.0) - 0.02  # the limit was reached
    assert np.max(np.abs(f.pos[:, 2] - 2.0)) < 0.05


# --------------------------------------------------------------------------------------------
# Velocity, attitude and yaw
# --------------------------------------------------------------------------------------------


def test_velocity_setpoint_is_reached():
    """Velocity only (with a heading): within 0.1 m/s of the setpoint from 7 s on (measured:
    0.097 m/s at 6 s, 0.057 at 8 s). PX4's PI gains leave a slow tail: the integrator, wound
    up during the 1.9 m/s step, unwinds with a ~4 s time constant."""
    target = np.array([1.5, -1.0, 0.5])
    f = fly(TrajectorySetpoint.velocity(target, yaw_rad=0.0), 8.0)
    err = np.linalg.norm(f.vel - target, axis=1)
    assert np.max(err[f.after(7.0)]) < 0.1
    assert err[-1] < 0.06
    assert np.max(np.abs(f.euler[:, 2])) < 0.01


def test_velocity_with_yaw_rate():
    """Velocity with a yaw rate and no heading: the vehicle turns at that rate (±0.01 rad/s
    after 3 s) while holding the velocity."""
    f = fly(TrajectorySetpoint.velocity([0.0, 0.0, 0.0], yaw_rate_rad_s=0.5), 5.0)
    yaw = np.unwrap(f.euler[:, 2])
    late = f.after(3.0)
    rate = np.gradient(yaw, f.t)
    assert np.max(np.abs(rate[late] - 0.5)) < 0.01
    assert np.max(np.linalg.norm(f.vel, axis=1)) < 0.05


@pytest.mark.parametrize("roll", [0.3, -0.4])
def test_attitude_and_thrust_reach_the_commanded_roll(roll):
    """SET_ATTITUDE_TARGET-like: roll φ with u₁ = m g / cos φ. Within 0.02 rad after 0.5 s and
    0.005 rad after 1.5 s, no pitch or yaw, overshoot < 10 %; the vehicle accelerates sideways
    (to -y for positive roll) and barely climbs."""
    q = quat_from_euler(roll, 0.0, 0.0)
    cmd = AttitudeSetpoint(thrust_n=VEHICLE.mass_kg * GRAVITY_M_S2 / math.cos(roll),
                           quat_wxyz=q)
    f = fly(cmd, 2.0)
    err = f.euler[:, 0] - roll
    assert np.max(np.abs(err[f.after(0.5)])) < 0.02
    assert np.max(np.abs(err[f.after(1.5)])) < 0.005
    assert np.max(np.abs(f.euler[:, 1:])) < 1e-6
    assert np.max(np.sign(roll) * err) < 0.1 * abs(roll)
    assert -np.sign(roll) * f.vel[-1, 1] > 0.8 * GRAVITY_M_S2 * math.tan(abs(roll))
    assert abs(f.vel[-1, 2]) < 0.2


def test_body_rate_mode():
    """Attitude left out: the body rates are flown. A 0.5 rad/s roll rate is within 10 % after
    0.1 s (overshoot < 10 %, the rate integrator's tail) and within 0.01 rad/s after 1 s."""
    cmd = AttitudeSetpoint(thrust_n=VEHICLE.mass_kg * GRAVITY_M_S2,
                           body_rates_rad_s=[0.5, 0.0, 0.0])
    f = fly(cmd, 1.2)
    assert np.max(np.abs(f.rates[f.after(0.1), 0] - 0.5)) < 0.05
    assert np.max(np.abs(f.rates[f.after(1.0), 0] - 0.5)) < 0.01
    assert np.max(np.abs(f.rates[:, 1:])) < 1e-9


def test_yaw_step():
    """A 90° heading step while holding position: within 0.05 rad after 3 s, overshoot
    < 0.25 rad, the position held within 0.01 m."""
    target = math.pi / 2
    f = fly(TrajectorySetpoint.hold([0.0, 0.0, 2.0], target), 5.0)
    err = f.euler[:, 2] - target
    assert np.max(np.abs(err[f.after(3.0)])) < 0.05
    assert np.max(err) < 0.25
    assert np.max(np.abs(f.rates[:, 2])) <= math.radians(200.0) + 0.05
    assert np.max(np.linalg.norm(f.pos - [0.0, 0.0, 2.0], axis=1)) < 0.01


def test_runs_at_a_controller_rate_below_the_sim_rate():
    """At 250 Hz (the sim at 400 Hz in between) the 1 m x step still settles within 0.1 m
    after 4 s."""
    f = fly(TrajectorySetpoint.hold([1.0, 0.0, 2.0], 0.0), 6.0, control_hz=250.0)
    assert np.max(np.abs(f.pos[f.after(4.0), 0] - 1.0)) < 0.1


# --------------------------------------------------------------------------------------------
# On a world's floor
# --------------------------------------------------------------------------------------------


def test_take_off_hover_and_land_without_collision():
    world = World.from_table({"name": "room", "bounds_min": [0.0, 0.0, 0.0],
                              "bounds_max": [6.0, 4.0, 3.0], "start": [2.0, 2.0, 1.0]})
    quad = Quadrotor(VEHICLE, SIM, world, armed=True)
    assert quad.landed
    up = fly(TrajectorySetpoint.hold([2.0, 2.0, 1.0], 0.0), 6.0, quad=quad)
    assert not quad.landed
    assert np.max(np.abs(up.pos[up.after(5.0)] - [2.0, 2.0, 1.0])) < 0.05
    down = fly(TrajectorySetpoint(position_enu_m=[2.0, 2.0, math.nan],
                                  vel_enu_m_s=[0.0, 0.0, -0.5], yaw_rad=0.0), 4.0, quad=quad)
    assert quad.landed
    assert quad.collisions == 0
    assert np.min(down.vel[:, 2]) > -0.6
