"""The simulated quadrotor (8): hover, free fall, moments, motor lag, RK4 order, floor and
collisions, each against a hand computation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from sitl.quadrotor import Quadrotor, QuadrotorSimParams
from sitl.world import World
from tacflight.messages import Pose
from tacflight.params import VehicleParams
from tacflight.trajectory.flatness import GRAVITY_M_S2, mixer_matrix

G = GRAVITY_M_S2
VEHICLE = VehicleParams()
SIM = QuadrotorSimParams()
HOVER = VEHICLE.hover_thrust_n
D = VEHICLE.arm_length_m / math.sqrt(2.0)  # rotor offset along body x and y [m]
C = VEHICLE.yaw_moment_per_thrust_m


def airborne(z_m: float = 5.0, thrusts: float | list[float] = HOVER, **kw) -> Quadrotor:
    """An armed quadrotor in free space at (0, 0, z), level, rotors already at ``thrusts``."""
    t = [thrusts] * 4 if np.isscalar(thrusts) else list(thrusts)
    kw.setdefault("armed", True)
    return Quadrotor(VEHICLE, SIM, None, Pose.from_yaw([0.0, 0.0, z_m], 0.0),
                     rotor_thrusts_n=t, **kw)


def run(quad: Quadrotor, commands: list[float], duration_s: float) -> None:
    for _ in range(round(duration_s / quad.sim.dt_s)):
        quad.step(commands)


def small_world() -> World:
    """6 x 4 x 3 m room with a full-height wall at x in [3, 3.2]; start (1, 2, 1)."""
    return World.from_table({
        "name": "wall",
        "bounds_min": [0.0, 0.0, 0.0],
        "bounds_max": [6.0, 4.0, 3.0],
        "start": [1.0, 2.0, 1.0],
        "boxes": [{"min": [3.0, 0.0, 0.0], "max": [3.2, 4.0, 3.0]}],
    })


# --------------------------------------------------------------------------------------------
# Parameters and construction
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("field", "value"), [
    ("rate_hz", 100.0), ("motor_time_constant_s", 0.0), ("motor_time_constant_s", 0.001),
    ("linear_drag_coeff_n_s_m", -0.1), ("collision_radius_m", 0.0),
    ("landing_gear_height_m", -1.0), ("max_touchdown_speed_m_s", 0.0),
    ("max_touchdown_tilt_rad", 4.0),
])
def test_sim_params_reject_bad_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=f"sim.{field}"):
        QuadrotorSimParams(**{field: value})


def test_step_rejects_bad_steps_and_commands():
    quad = airborne()
    with pytest.raises(ValueError, match="dt_s"):
        quad.step([HOVER] * 4, dt_s=0.0)
    with pytest.raises(ValueError, match="dt_s"):
        quad.step([HOVER] * 4, dt_s=1.0)
    with pytest.raises(ValueError, match="rotor_commands_n"):
        quad.step([HOVER] * 3)
    with pytest.raises(ValueError, match="rotor_commands_n"):
        quad.step([HOVER, HOVER, math.nan, HOVER])


def test_mixer_is_the_planner_mixer():
    """The plant's allocation inverts the planner's mixer (7): u = M_u,T M_T,u u."""
    quad = airborne(thrusts=list(mixer_matrix(VEHICLE) @ np.array([15.0, 0.1, -0.2, 0.03])))
    np.testing.assert_allclose(quad.inputs, [15.0, 0.1, -0.2, 0.03], atol=1e-12)


# --------------------------------------------------------------------------------------------
# Translational dynamics
# --------------------------------------------------------------------------------------------


def test_hover_thrust_keeps_the_vehicle_still():
    """Four rotors at m g / 4: u₁ = m g, so (8b) gives v̇ = 0 and the vehicle stays put."""
    quad = airborne(z_m=2.0)
    run(quad, [HOVER] * 4, 3.0)
    state = quad.state
    np.testing.assert_allclose(state.acc_enu_m_s2, 0.0, atol=1e-12)
    np.testing.assert_allclose(state.position_enu_m, [0.0, 0.0, 2.0], atol=1e-10)
    np.testing.assert_allclose(state.vel_enu_m_s, 0.0, atol=1e-10)
    np.testing.assert_allclose(state.body_rates_rad_s, 0.0, atol=1e-12)
    assert state.time_s == pytest.approx(3.0)


def test_free_fall_disarmed():
    """Disarmed, every rotor command is 0: z(t) = z₀ - g t²/2 whatever is commanded."""
    quad = airborne(z_m=10.0, thrusts=0.0, armed=False)
    run(quad, [HOVER] * 4, 1.0)
    assert quad.position_enu_m[2] == pytest.approx(10.0 - 0.5 * G, abs=1e-9)
    assert quad.state.vel_enu_m_s[2] == pytest.approx(-G, abs=1e-9)
    np.testing.assert_array_equal(quad.rotor_commands_n, 0.0)


def test_free_fall_with_rotors_at_idle():
    """Armed with commands below T_min: the rotors idle at T_min, a = 4 T_min / m - g, so
    z(t) = z₀ + (4 T_min / m - g) t² / 2."""
    t_min = VEHICLE.thrust_min_n
    quad = airborne(z_m=10.0, thrusts=t_min)
    run(quad, [0.0] * 4, 1.0)
    a = 4.0 * t_min / VEHICLE.mass_kg - G
    assert quad.position_enu_m[2] == pytest.approx(10.0 + 0.5 * a, abs=1e-9)
    np.testing.assert_allclose(quad.rotor_commands_n, t_min)


def test_free_fall_with_rotors_spinning_up_to_idle():
    """Rotors from 0 to T_min through the lag: T(t) = T_min (1 - e^(-t/τ)), so
    z(t) = z₀ - g t²/2 + (4 T_min / m) (t²/2 - τ t + τ² (1 - e^(-t/τ)))."""
    t_min, tau, t = VEHICLE.thrust_min_n, SIM.motor_time_constant_s, 1.0
    quad = airborne(z_m=10.0, thrusts=0.0)
    run(quad, [t_min] * 4, t)
    lift = 4.0 * t_min / VEHICLE.mass_kg * (0.5 * t * t - tau * t
                                            + tau * tau * (1.0 - math.exp(-t / tau)))
    assert quad.position_enu_m[2] == pytest.approx(10.0 - 0.5 * G * t * t + lift, abs=1e-8)


def test_tilted_hover_thrust_accelerates_sideways():
    """Rolled by φ with u₁ = m g / cos φ: the vertical force balances gravity and the vehicle
    accelerates along -y (positive roll lifts the left side) at g tan φ."""
    phi = 0.2
    thrust = HOVER / math.cos(phi)
    quad = Quadrotor(VEHICLE, SIM, None, Pose.from_yaw([0.0, 0.0, 5.0], 0.0, roll_rad=phi),
                     armed=True, rotor_thrusts_n=[thrust] * 4)
    np.testing.assert_allclose(quad.state.acc_enu_m_s2, [0.0, -G * math.tan(phi), 0.0],
                               atol=1e-12)


def test_linear_drag_gives_terminal_velocity():
    """With drag c_d and u₁ = m g the vehicle coasts to rest: v(t) = v₀ e^(-c_d t / m)."""
    sim = QuadrotorSimParams(linear_drag_coeff_n_s_m=0.3)
    quad = Quadrotor(VEHICLE, sim, None, Pose.from_yaw([0.0, 0.0, 5.0], 0.0),
                     vel_enu_m_s=[2.0, 0.0, 0.0], armed=True, rotor_thrusts_n=[HOVER] * 4)
    run(quad, [HOVER] * 4, 2.0)
    expected = 2.0 * math.exp(-0.3 * 2.0 / VEHICLE.mass_kg)
    assert quad.state.vel_enu_m_s[0] == pytest.approx(expected, rel=1e-9)


# --------------------------------------------------------------------------------------------
# Rotational dynamics and the mixer
# --------------------------------------------------------------------------------------------


def test_differential_thrust_gives_pure_roll_acceleration():
    """T = T_h + δ [-1, 1, 1, -1] (left rotors 2, 3 up, right rotors 1, 4 down): u₁ = 4 T_h,
    u₂ = Σ y_p T_p = 4 d δ, u₃ = u₄ = 0, so ω̇_x = 4 d δ / I_xx; about a fixed axis
    ω_x = α t and φ = α t² / 2."""
    delta = 0.5
    thrusts = [HOVER - delta, HOVER + delta, HOVER + delta, HOVER - delta]
    alpha = 4.0 * D * delta / VEHICLE.inertia_xx_kg_m2
    quad = airborne(thrusts=thrusts)
    np.testing.assert_allclose(quad.inputs, [4.0 * HOVER, 4.0 * D * delta, 0.0, 0.0],
                               atol=1e-12)
    t = 0.1
    run(quad, thrusts, t)
    rates = quad.state.body_rates_rad_s
    assert rates[0] == pytest.approx(alpha * t, rel=1e-9)
    np.testing.assert_allclose(rates[1:], 0.0, atol=1e-12)
    roll, pitch, yaw = quad.euler_rad
    assert roll == pytest.approx(0.5 * alpha * t * t, rel=1e-9)
    assert abs(pitch) < 1e-12 and abs(yaw) < 1e-12


def test_differential_thrust_gives_pure_pitch_and_yaw_acceleration():
    """Pitch: T = T_h + δ [-1, 1, -1, 1] (rear up): u₃ = -Σ x_p T_p = 4 d δ, ω̇_y = 4 d δ / I_yy
    (nose down). Yaw: T = T_h + δ [1, 1, -1, -1] (CCW rotors up): u₄ = -4 c δ, ω̇_z =
    -4 c δ / I_zz."""
    delta = 0.5
    pitch_quad = airborne(thrusts=[HOVER - delta, HOVER + delta, HOVER - delta, HOVER + delta])
    yaw_quad = airborne(thrusts=[HOVER + delta, HOVER + delta, HOVER - delta, HOVER - delta])
    t = 0.1
    run(pitch_quad, list(pitch_quad.rotor_thrusts_n), t)
    run(yaw_quad, list(yaw_quad.rotor_thrusts_n), t)
    np.testing.assert_allclose(pitch_quad.state.body_rates_rad_s,
                               [0.0, 4.0 * D * delta / VEHICLE.inertia_yy_kg_m2 * t, 0.0],
                               rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(yaw_quad.state.body_rates_rad_s,
                               [0.0, 0.0, -4.0 * C * delta / VEHICLE.inertia_zz_kg_m2 * t],
                               rtol=1e-9, atol=1e-12)
    assert pitch_quad.pitch_rad > 0.0  # nose down: positive pitch about body y (left)
    assert pitch_quad.state.vel_enu_m_s[0] > 0.0  # ... accelerates forward


@given(st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3))
def test_torque_free_rotation_conserves_energy_and_momentum(rates):
    """Zero moments: (8d) keeps the rotational energy ½ ωᵀIω and |Iω| (body frame) constant,
    and the attitude quaternion unit."""
    inertia = np.array([VEHICLE.inertia_xx_kg_m2, VEHICLE.inertia_yy_kg_m2,
                        VEHICLE.inertia_zz_kg_m2])
    quad = airborne(body_rates_rad_s=rates)
    w0 = np.asarray(rates)
    run(quad, [HOVER] * 4, 0.5)
    w = quad.state.body_rates_rad_s
    assert 0.5 * w @ (inertia * w) == pytest.approx(0.5 * w0 @ (inertia * w0), rel=1e-8,
                                                     abs=1e-12)
    assert np.linalg.norm(inertia * w) == pytest.approx(np.linalg.norm(inertia * w0),
                                                        rel=1e-8, abs=1e-12)
    assert np.linalg.norm(quad.quat_wxyz) == pytest.approx(1.0, abs=1e-12)


# --------------------------------------------------------------------------------------------
# Motors and integration
# --------------------------------------------------------------------------------------------


def test_motor_lag_reaches_63_percent_in_one_time_constant():
    tau = SIM.motor_time_constant_s
    t0, t1 = 2.0, 6.0
    quad = airborne(thrusts=t0)
    run(quad, [t1] * 4, tau)
    np.testing.assert_allclose(quad.rotor_thrusts_n, t1 - (t1 - t0) * math.exp(-1.0), rtol=1e-6)
    assert (quad.rotor_thrusts_n[0] - t0) / (t1 - t0) == pytest.approx(0.632, abs=1e-3)
    run(quad, [t1] * 4, 2.0 * tau)
    np.testing.assert_allclose(quad.rotor_thrusts_n, t1 - (t1 - t0) * math.exp(-3.0), rtol=1e-6)


def test_commands_are_clipped_to_the_thrust_limits():
    quad = airborne(thrusts=HOVER)
    quad.step([100.0, -5.0, HOVER, 0.0])
    np.testing.assert_allclose(quad.rotor_commands_n, [VEHICLE.thrust_max_n,
                                                       VEHICLE.thrust_min_n, HOVER,
                                                       VEHICLE.thrust_min_n])
    quad.disarm()
    quad.step([HOVER] * 4)
    np.testing.assert_array_equal(quad.rotor_commands_n, 0.0)
    assert not quad.armed


def _manoeuvre(dt_s: float) -> np.ndarray:
    """1 s from a tumbling start with uneven, lagging rotor thrusts (it spins up to ~30 rad/s);
    the final state (17,)."""
    quad = Quadrotor(VEHICLE, SIM, None, Pose.from_yaw([0.0, 0.0, 5.0], 0.3, 0.1, -0.2),
                     vel_enu_m_s=[1.0, -0.5, 0.2], body_rates_rad_s=[1.0, -0.7, 0.5],
                     armed=True, rotor_thrusts_n=[3.0, 4.0, 5.0, 2.0])
    commands = [4.5, 3.0, 3.5, 5.5]
    for _ in range(round(1.0 / dt_s)):
        quad.step(commands, dt_s)
    s = quad.state
    return np.concatenate([s.position_enu_m, s.vel_enu_m_s, s.quat_wxyz, s.body_rates_rad_s,
                           quad.rotor_thrusts_n])


def test_rk4_converges_at_fourth_order():
    """Halving the step divides the error by about 2⁴ = 16, and at the default 400 Hz the
    error is far below anything the controllers or the tests care about."""
    reference = _manoeuvre(1.0 / 3200.0)
    errors = [float(np.max(np.abs(_manoeuvre(dt) - reference)))
              for dt in (1.0 / 100.0, 1.0 / 200.0, 1.0 / 400.0)]
    assert errors[0] / errors[1] > 10.0
    assert errors[1] / errors[2] > 10.0
    assert errors[2] < 1e-6


def _textbook_rk4_step(x: list[float], cmd: list[float], dt: float, vehicle: VehicleParams,
                       drag: float, tau: float) -> list[float]:
    """One RK4 step of (8) with the motor lag, on lists, as written in any textbook: the
    reference the simulator's written-out step must equal bit for bit."""
    from tacflight.trajectory.flatness import allocation_matrix

    alloc = allocation_matrix(vehicle)[1:].tolist()
    m = vehicle.mass_kg
    ixx, iyy, izz = (vehicle.inertia_xx_kg_m2, vehicle.inertia_yy_kg_m2,
                     vehicle.inertia_zz_kg_m2)

    def f(s: list[float]) -> list[float]:
        _, _, _, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz, t1, t2, t3, t4 = s
        a = (t1 + t2 + t3 + t4) * (1.0 / m)
        d = drag * (1.0 / m)
        moments = [r[0] * t1 + r[1] * t2 + r[2] * t3 + r[3] * t4 for r in alloc]
        return [
            vx, vy, vz,
            a * 2.0 * (qx * qz + qw * qy) - d * vx,
            a * 2.0 * (qy * qz - qw * qx) - d * vy,
            a * (1.0 - 2.0 * (qx * qx + qy * qy)) - d * vz - G,
            -0.5 * (qx * wx + qy * wy + qz * wz),
            0.5 * (qw * wx + qy * wz - qz * wy),
            0.5 * (qw * wy + qz * wx - qx * wz),
            0.5 * (qw * wz + qx * wy - qy * wx),
            (moments[0] - (izz - iyy) * wy * wz) / ixx,
            (moments[1] - (ixx - izz) * wz * wx) / iyy,
            (moments[2] - (iyy - ixx) * wx * wy) / izz,
            *[(c - t) * (1.0 / tau) for c, t in zip(cmd, s[13:17], strict=True)],
        ]

    k1 = f(x)
    k2 = f([a + 0.5 * dt * b for a, b in zip(x, k1, strict=True)])
    k3 = f([a + 0.5 * dt * b for a, b in zip(x, k2, strict=True)])
    k4 = f([a + dt * b for a, b in zip(x, k3, strict=True)])
    out = [a + dt / 6.0 * (b1 + 2.0 * (b2 + b3) + b4)
           for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True)]
    n = math.sqrt(sum(v * v for v in out[6:10]))
    out[6:10] = [v / n for v in out[6:10]]
    return out


@pytest.mark.parametrize("drag", [0.0, 0.3])
def test_the_written_out_rk4_step_is_the_textbook_step(drag):
    """The simulator's RK4 (scalar, unrolled for speed) gives exactly, bit for bit, the
    textbook step of (8) from arbitrary states, commands and step sizes."""
    rng = np.random.default_rng(7)
    sim = QuadrotorSimParams(linear_drag_coeff_n_s_m=drag)
    for _ in range(50):
        quat = rng.normal(size=4)
        pose = Pose(rng.uniform(-5, 5, 3), quat / np.linalg.norm(quat))
        quad = Quadrotor(VEHICLE, sim, None, pose,
                         vel_enu_m_s=rng.normal(size=3), body_rates_rad_s=rng.normal(size=3),
                         rotor_thrusts_n=rng.uniform(0.0, VEHICLE.thrust_max_n, 4), armed=True)
        x0 = list(quad._x)
        dt = float(rng.uniform(0.1, 1.0)) * 2.0 * sim.motor_time_constant_s
        quad.step(rng.uniform(0.0, VEHICLE.thrust_max_n, 4), dt)
        expected = _textbook_rk4_step(x0, quad._cmd, dt, VEHICLE, drag,
                                      sim.motor_time_constant_s)
        assert quad._x == expected


def test_advance_to_keeps_the_clock_without_drift():
    quad = airborne()
    steps = sum(quad.advance_to(k / 250.0, [HOVER] * 4) for k in range(1, 251))
    assert steps == 400
    assert quad.time_s == pytest.approx(1.0, abs=1e-9)
    assert quad.advance_to(0.5, [HOVER] * 4) == 0


# --------------------------------------------------------------------------------------------
# Floor and collisions
# --------------------------------------------------------------------------------------------


def test_starts_resting_on_the_floor_and_stays_there_at_idle():
    world = small_world()
    quad = Quadrotor(VEHICLE, SIM, world, armed=True)
    rest = SIM.landing_gear_height_m
    assert quad.landed
    np.testing.assert_allclose(quad.position_enu_m, [1.0, 2.0, rest])
    run(quad, [VEHICLE.thrust_min_n] * 4, 1.0)
    assert quad.landed and quad.collisions == 0 and not quad.colliding
    assert quad.position_enu_m[2] == pytest.approx(rest)
    np.testing.assert_array_equal(quad.state.acc_enu_m_s2, 0.0)


def test_lifts_off_climbs_and_lands_gently_without_a_collision():
    world = small_world()
    quad = Quadrotor(VEHICLE, SIM, world, armed=True)
    run(quad, [HOVER + 0.5] * 4, 0.5)  # a = 2 N / m upwards once the rotors pass m g / 4
    assert not quad.landed
    assert quad.position_enu_m[2] > SIM.landing_gear_height_m + 0.05
    assert quad.state.vel_enu_m_s[2] > 0.3
    run(quad, [HOVER - 0.2] * 4, 4.0)  # back down: apex ~0.5 m, about 0.7 m/s at touchdown
    assert quad.landed
    assert quad.collisions == 0
    assert quad.position_enu_m[2] == pytest.approx(SIM.landing_gear_height_m)


def test_a_crash_landing_counts_as_a_collision():
    world = small_world()
    quad = Quadrotor(VEHICLE, SIM, world, Pose.from_yaw([1.0, 2.0, 2.5], 0.0), armed=False)
    run(quad, [0.0] * 4, 1.0)  # falls 2.4 m: about 6.9 m/s at impact
    assert quad.landed
    assert quad.collisions == 1 and quad.crashed
    event = quad.collision_log[0]
    assert event.kind == "floor"
    assert event.speed_m_s == pytest.approx(math.sqrt(2.0 * G * 2.4), rel=0.02)


def test_flying_into_a_wall_is_a_collision():
    """At 2 m/s along +x from x = 1 the sphere (r = 0.25) reaches the wall at x = 3 when
    x = 2.75, i.e. at t = 0.875 s; through the wall, it is clear again, then meets the outer
    wall at x = 5.75 (t = 2.375 s): two collisions, each counted once."""
    world = small_world()
    quad = Quadrotor(VEHICLE, SIM, world, Pose.from_yaw([1.0, 2.0, 1.0], 0.0),
                     vel_enu_m_s=[2.0, 0.0, 0.0], armed=True, rotor_thrusts_n=[HOVER] * 4)
    assert not quad.colliding
    contact = []
    for _ in range(round(2.5 / SIM.dt_s)):
        quad.step([HOVER] * 4)
        contact.append(quad.colliding)
    assert quad.collisions == 2
    first, second = quad.collision_log
    assert first.kind == second.kind == "obstacle"
    assert first.time_s == pytest.approx(0.875, abs=SIM.dt_s)
    assert second.time_s == pytest.approx(2.375, abs=SIM.dt_s)
    assert first.distance_m <= SIM.collision_radius_m
    assert first.speed_m_s == pytest.approx(2.0)
    # In contact from 0.875 s until the sphere leaves the wall at x = 3.45 (t = 1.225 s).
    t = (np.arange(len(contact)) + 1) * SIM.dt_s
    inside = (t > 0.875 + SIM.dt_s) & (t < 1.225 - SIM.dt_s)
    clear = (t > 1.225 + SIM.dt_s) & (t < 2.375 - SIM.dt_s)
    assert np.all(np.asarray(contact)[inside])
    assert not np.any(np.asarray(contact)[clear])


def test_no_world_no_floor_no_collisions():
    quad = airborne(z_m=0.5, thrusts=0.0, armed=False)
    run(quad, [0.0] * 4, 1.0)
    assert quad.position_enu_m[2] < 0.0
    assert not quad.landed and quad.collisions == 0
