"""Flat-output recovery (14)-(15), (7) against a forward simulation of the quadrotor (8)."""

import dataclasses
import math

import numpy as np
import pytest

from tacflight.messages import quat_from_euler, quat_to_matrix
from tacflight.params import VehicleParams
from tacflight.trajectory.flatness import (
    GRAVITY_M_S2,
    allocation_matrix,
    barrier,
    check_limits,
    inertia_matrix,
    mixer_matrix,
    recover,
)

VEHICLE = VehicleParams()


def _euler_rates(phi: float, theta: float, omega: np.ndarray) -> np.ndarray:
    """(8c): [φ̇, θ̇, ψ̇] = Γ⁻¹(φ, θ) ω for 3-2-1 angles, ω in the body frame."""
    sp, cp, tt, ct = math.sin(phi), math.cos(phi), math.tan(theta), math.cos(theta)
    gamma_inv = np.array([[1.0, sp * tt, cp * tt], [0.0, cp, -sp], [0.0, sp / ct, cp / ct]])
    return gamma_inv @ omega


def _rhs(x: np.ndarray, u: np.ndarray, vehicle: VehicleParams) -> np.ndarray:
    """(8a)-(8d): x = [r, v, φ, θ, ψ, ω], u = [u1, u2, u3, u4]."""
    phi, theta, psi = x[6:9]
    omega = x[9:12]
    rot = quat_to_matrix(quat_from_euler(phi, theta, psi))
    acc = rot @ np.array([0.0, 0.0, u[0]]) / vehicle.mass_kg - np.array([0, 0, GRAVITY_M_S2])
    inertia = inertia_matrix(vehicle)
    omega_d = np.linalg.solve(inertia, u[1:] - np.cross(omega, inertia @ omega))
    return np.concatenate([x[3:6], acc, _euler_rates(phi, theta, omega), omega_d])


def _flat_trajectory(t: np.ndarray):
    """A smooth flat-output trajectory with its derivatives up to snap, and yaw to ψ̈."""
    w = 1.3
    amp = np.array([1.2, 0.8, 0.3])
    phase = np.array([0.0, 0.7, 1.1])
    freq = np.array([1.0, 1.5, 2.0]) * w
    arg = freq[None, :] * t[:, None] + phase
    derivs = [amp * np.sin(arg), amp * freq * np.cos(arg), -amp * freq**2 * np.sin(arg),
              -amp * freq**3 * np.cos(arg), amp * freq**4 * np.sin(arg)]
    yaw = 0.4 + 0.6 * np.sin(0.9 * t)
    yaw_d = 0.54 * np.cos(0.9 * t)
    yaw_dd = -0.486 * np.sin(0.9 * t)
    return derivs, yaw, yaw_d, yaw_dd


def _recover_at(t: np.ndarray):
    (r, v, a, j, s), yaw, yaw_d, yaw_dd = _flat_trajectory(t)
    return r, v, recover(a, j, s, yaw, yaw_d, yaw_dd, VEHICLE)


def test_recovered_inputs_fly_the_trajectory_through_8() -> None:
    """RK4 of (8) driven by the recovered u(t) tracks r(t), ψ(t) and the recovered attitude."""
    dt, n = 0.002, 1500  # 3 s
    t_grid = np.arange(n + 1) * dt
    r, v, flat = _recover_at(t_grid)
    x = np.concatenate([r[0], v[0], [flat.roll_rad[0], flat.pitch_rad[0], flat.yaw_rad[0]],
                        flat.body_rates_rad_s[0]])

    def inputs(t: float) -> np.ndarray:
        return _recover_at(np.array([t]))[2].inputs[0]

    for k in range(n):
        t = t_grid[k]
        u0, um, u1 = inputs(t), inputs(t + dt / 2), inputs(t + dt)
        k1 = _rhs(x, u0, VEHICLE)
        k2 = _rhs(x + dt / 2 * k1, um, VEHICLE)
        k3 = _rhs(x + dt / 2 * k2, um, VEHICLE)
        k4 = _rhs(x + dt * k3, u1, VEHICLE)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    np.testing.assert_allclose(x[0:3], r[-1], atol=1e-6)
    np.testing.assert_allclose(x[3:6], v[-1], atol=1e-6)
    np.testing.assert_allclose(x[6:9], [flat.roll_rad[-1], flat.pitch_rad[-1],
                                        flat.yaw_rad[-1]], atol=1e-6)
    np.testing.assert_allclose(x[9:12], flat.body_rates_rad_s[-1], atol=1e-5)
    # The trajectory is not trivial: it tilts and turns.
    assert np.max(np.abs(flat.roll_rad)) > 0.05 and np.max(np.abs(flat.pitch_rad)) > 0.05


def test_recovery_derivatives_match_finite_differences() -> None:
    t = np.linspace(0.0, 2.0, 2001)
    h = t[1] - t[0]
    _, _, flat = _recover_at(t)
    np.testing.assert_allclose(np.gradient(flat.thrust_n, h)[5:-5], flat.thrust_rate_n_s[5:-5],
                               atol=1e-3)
    np.testing.assert_allclose(np.gradient(flat.thrust_rate_n_s, h)[5:-5],
                               flat.thrust_accel_n_s2[5:-5], atol=1e-2)
    np.testing.assert_allclose(np.gradient(flat.body_rates_rad_s, h, axis=0)[5:-5],
                               flat.body_accel_rad_s2[5:-5], atol=1e-3)
    # Ṙ = R [ω]×
    rot_d = np.gradient(flat.rotation, h, axis=0)
    for k in range(10, len(t) - 10, 200):
        skew = np.cross(np.eye(3), flat.body_rates_rad_s[k])  # row i: e_i × ω; this is [ω]×
        np.testing.assert_allclose(rot_d[k], flat.rotation[k] @ skew, atol=1e-5)


def test_thrust_extension_propagates_the_recovered_thrust() -> None:
    """(16): δ_{j+1} = A_δ δ_j + B_δ η₁ with the recovered η₁ tracks u₁ over a step."""
    from tacflight.trajectory.model import thrust_extension

    dt = 0.01
    t = np.arange(0.0, 1.0, dt)
    _, _, flat = _recover_at(t)
    a_d, b_d = thrust_extension(dt)
    delta = np.stack([flat.thrust_n, flat.thrust_rate_n_s], axis=1)
    pred = delta[:-1] @ a_d.T + flat.thrust_accel_n_s2[:-1, None] * b_d
    np.testing.assert_allclose(pred[:, 0], flat.thrust_n[1:], atol=2e-4)
    # With the misprinted [[1, 1], [0, 1]] it would be off by u̇₁ (1 - ΔT):
    wrong = delta[:-1] @ np.array([[1.0, 1.0], [0.0, 1.0]]).T
    assert np.max(np.abs(wrong[:, 0] - flat.thrust_n[1:])) > 0.1


def test_hover_is_level_with_equal_thrusts() -> None:
    z = np.zeros((1, 3))
    flat = recover(z, z, z, np.array([0.7]), np.zeros(1), np.zeros(1), VEHICLE)
    np.testing.assert_allclose(flat.rotor_thrusts_n[0], VEHICLE.hover_thrust_n)
    assert abs(flat.roll_rad[0]) < 1e-12 and abs(flat.pitch_rad[0]) < 1e-12
    assert abs(flat.yaw_rad[0] - 0.7) < 1e-12
    np.testing.assert_allclose(barrier(flat, VEHICLE), [1.0])


def test_mixer_signs_and_inverse() -> None:
    mix = mixer_matrix(VEHICLE)
    np.testing.assert_allclose(allocation_matrix(VEHICLE) @ mix, np.eye(4), atol=1e-12)
    base = np.array([4 * VEHICLE.hover_thrust_n, 0, 0, 0])
    roll = mix @ (base + np.array([0, 0.1, 0, 0]))  # +x moment: left side (rotors 2, 3: y > 0) up
    assert roll[1] > roll[0] and roll[2] > roll[3]
    pitch = mix @ (base + np.array([0, 0, 0.1, 0]))  # +y moment, nose down: rear rotors (2, 4) up
    assert pitch[1] > pitch[2] and pitch[3] > pitch[0]
    yaw = mix @ (base + np.array([0, 0, 0, 0.05]))  # +z moment: the CW rotors (3, 4) spin up
    assert yaw[2] > yaw[0] and yaw[3] > yaw[1]


def test_forward_acceleration_pitches_nose_down() -> None:
    acc = np.array([[2.0, 0.0, 0.0]])
    flat = recover(acc, np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(1), np.zeros(1),
                   np.zeros(1), VEHICLE)
    assert flat.pitch_rad[0] == pytest.approx(math.atan2(2.0, GRAVITY_M_S2))
    left = recover(np.array([[0.0, 2.0, 0.0]]), np.zeros((1, 3)), np.zeros((1, 3)),
                   np.zeros(1), np.zeros(1), np.zeros(1), VEHICLE)
    assert left.roll_rad[0] < 0  # accelerate toward +y (left): roll left, φ < 0


def test_limits_and_barrier_detect_breaches() -> None:
    t = np.linspace(0, 2, 50)
    _, _, flat = _recover_at(t)
    ok = check_limits(flat, VEHICLE)
    assert ok.ok and ok.n_samples == 50
    g = barrier(flat, VEHICLE)
    assert np.all(g > 0) and np.all(np.isfinite(1 / g))
    tight = dataclasses.replace(VEHICLE, max_roll_rad=0.5 * ok.max_abs_roll_rad)
    bad = check_limits(flat, tight)
    assert not bad.ok and bad.first_violation >= 0
    assert np.any(barrier(flat, tight) == 0.0)
    weak = dataclasses.replace(VEHICLE, thrust_max_n=ok.max_rotor_thrust_n - 0.01)
    assert not check_limits(flat, weak).ok


def test_free_fall_cannot_be_recovered() -> None:
    with pytest.raises(ValueError, match="thrust"):
        recover(np.array([[0.0, 0.0, -GRAVITY_M_S2]]), np.zeros((1, 3)), np.zeros((1, 3)),
                np.zeros(1), np.zeros(1), np.zeros(1), VEHICLE)


def test_vehicle_params_are_validated() -> None:
    with pytest.raises(ValueError, match="vehicle.thrust_max_n"):
        VehicleParams(thrust_max_n=3.0)  # cannot hover
    with pytest.raises(ValueError, match="vehicle.max_roll_rad"):
        VehicleParams(max_roll_rad=2.0)
    with pytest.raises(ValueError, match="vehicle.mass_kg"):
        VehicleParams(mass_kg=-1.0)
