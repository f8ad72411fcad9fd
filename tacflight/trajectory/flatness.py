"""Flat-output recovery: from the linear model's trajectory to the quadrotor's inputs
(paper III-B, eqs. 7, 8, 14-15, and the barrier 23).

The paper computes the real inputs ζ = [η₁, u₂, u₃, u₄] of (8) from the linear model's state
and virtual input through (14)-(15), ζ = G(·)(-f(·) + A_r χ + B_r λ …), and leaves f and G out
"for brevity". For the quadrotor (8) with the thrust extension (6) and the outputs [r, ψ] these
are the differential-flatness relations, written out here in closed form. Given, at each
sample, r̈, r⁽³⁾, r⁽⁴⁾ (the last from (9): r⁽⁴⁾ = A_r χ_r + B_r λ), ψ, ψ̇, ψ̈:

* thrust vector a = r̈ + g e₃ (world ENU, z up; (8b) reads m r̈ = R [0, 0, u₁]ᵀ - m g e₃), total
  thrust u₁ = m ‖a‖, body z axis z_b = a / ‖a‖;
* attitude R = [x_b, y_b, z_b] with the 3-2-1 (yaw ψ, pitch θ, roll φ) convention of (8):
  x_b ∝ y_c × z_b with y_c = [-sin ψ, cos ψ, 0], y_b = z_b × x_b; then
  φ = atan2(R₃₂, R₃₃), θ = -asin(R₃₁);
* u̇₁ = m z_b·ȧ, and η₁ = ü₁ = m (ż_b·ȧ + z_b·ä) (the input of (6));
* body rates from ż_b = (ȧ - (z_b·ȧ) z_b)/‖a‖ = ω_y x_b - ω_x y_b, and ω_z from ψ̇ through the
  3-2-1 kinematics Γ of (8c);
* body angular accelerations from z̈_b = (ä - n̈ z_b - 2 ṅ ż_b)/‖a‖ (n = ‖a‖):
  ω̇_x = ω_y ω_z - y_b·z̈_b, ω̇_y = x_b·z̈_b - ω_x ω_z, and ω̇_z from ψ̈ through Γ;
* moments [u₂, u₃, u₄] = I ω̇ + ω × I ω ((8d) solved for the input);
* propeller thrusts T = M_T,u u (7), with the X-quad mixer of :func:`mixer_matrix`.

Everything is vectorized over samples (N,). :func:`check_limits` checks T_min <= T_p <= T_max,
|φ| <= φ_max, |θ| <= θ_max; :func:`barrier` evaluates g_barrier of (23), normalized.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from tacflight.params import VehicleParams

GRAVITY_M_S2 = 9.80665
"""Standard gravity g [m/s²]."""


@dataclass(frozen=True)
class FlatInputs:
    """The quadrotor's attitude and inputs along a trajectory, N samples.

    ``thrust_n`` u₁ (N,) [N]; ``thrust_rate_n_s`` u̇₁ (N,) [N/s]; ``thrust_accel_n_s2`` η₁ = ü₁
    (N,) [N/s²], the input of (6). ``rotation`` (N, 3, 3) body to world; ``roll_rad``,
    ``pitch_rad``, ``yaw_rad`` (N,) its 3-2-1 angles. ``body_rates_rad_s`` ω (N, 3) and
    ``body_accel_rad_s2`` ω̇ (N, 3), body frame. ``moments_n_m`` [u₂, u₃, u₄] (N, 3) [N m],
    body frame. ``rotor_thrusts_n`` T₁..T₄ (N, 4) [N], numbered as in :func:`mixer_matrix`.
    """

    thrust_n: np.ndarray
    thrust_rate_n_s: np.ndarray
    thrust_accel_n_s2: np.ndarray
    rotation: np.ndarray
    roll_rad: np.ndarray
    pitch_rad: np.ndarray
    yaw_rad: np.ndarray
    body_rates_rad_s: np.ndarray
    body_accel_rad_s2: np.ndarray
    moments_n_m: np.ndarray
    rotor_thrusts_n: np.ndarray

    @property
    def inputs(self) -> np.ndarray:
        """u = [u₁, u₂, u₃, u₄] of (7)-(8), shape (N, 4) [N, N m, N m, N m]."""
        return np.hstack([self.thrust_n[:, None], self.moments_n_m])


@dataclass(frozen=True)
class LimitReport:
    """The vehicle limits of (23) along a trajectory.

    ``max_abs_roll_rad``, ``max_abs_pitch_rad`` [rad]; ``min_rotor_thrust_n``,
    ``max_rotor_thrust_n`` [N] over all propellers and samples; ``n_samples``; ``n_violations``:
    samples that breach any of T_min <= T_p <= T_max, |φ| <= φ_max, |θ| <= θ_max (beyond the
    tolerance the check was run with); ``first_violation`` the index of the first (-1: none).
    """

    max_abs_roll_rad: float
    max_abs_pitch_rad: float
    min_rotor_thrust_n: float
    max_rotor_thrust_n: float
    n_samples: int
    n_violations: int
    first_violation: int

    @property
    def ok(self) -> bool:
        """Whether no sample breaches a limit."""
        return self.n_violations == 0


def mixer_matrix(vehicle: VehicleParams) -> np.ndarray:
    """M_T,u of (7), shape (4, 4): T = M_T,u u, u = [u₁, u₂, u₃, u₄] [N, N m, N m, N m].

    Quad X, body x forward, y left, z up, rotors at distance ``arm_length_m`` l on the
    diagonals, numbered as PX4: 1 front-right (x, y) = (d, -d), CCW; 2 rear-left (-d, d), CCW;
    3 front-left (d, d), CW; 4 rear-right (-d, -d), CW; d = l/√2. Its inverse, the allocation
    u = M_u,T T, has rows u₁ = Σ T_p, u₂ = Σ y_p T_p (roll), u₃ = -Σ x_p T_p (pitch) and
    u₄ = -Σ s_p c T_p (yaw), s_p = +1 for CCW (a rotor spinning counter-clockwise seen from
    above pushes the body clockwise) and c = k_m/k_f.
    """
    d = vehicle.arm_length_m / math.sqrt(2.0)
    c = vehicle.yaw_moment_per_thrust_m
    x = np.array([d, -d, d, -d])
    y = np.array([-d, d, d, -d])
    spin = np.array([1.0, 1.0, -1.0, -1.0])
    allocation = np.vstack([np.ones(4), y, -x, -spin * c])
    return np.linalg.inv(allocation)


def allocation_matrix(vehicle: VehicleParams) -> np.ndarray:
    """M_u,T = M_T,u⁻¹ (4, 4): u = M_u,T T."""
    return np.linalg.inv(mixer_matrix(vehicle))


def inertia_matrix(vehicle: VehicleParams) -> np.ndarray:
    """The body-frame inertia I (3, 3) [kg m²], diagonal (principal axes = body axes)."""
    return np.diag([vehicle.inertia_xx_kg_m2, vehicle.inertia_yy_kg_m2,
                    vehicle.inertia_zz_kg_m2])


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a × b of (N, 3) arrays: the products and differences of ``np.cross``, bit for
    bit, without its axis handling (which costs more than the arithmetic at these sizes)."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=1)


@functools.lru_cache(maxsize=16)
def _mixer_t(vehicle: VehicleParams) -> np.ndarray:
    """M_T,uᵀ (a read-only view), computed once a vehicle."""
    out = mixer_matrix(vehicle)
    out.setflags(write=False)
    return out.T


@functools.lru_cache(maxsize=16)
def _inertia_t(vehicle: VehicleParams) -> np.ndarray:
    """Iᵀ (a read-only view), computed once a vehicle."""
    out = inertia_matrix(vehicle)
    out.setflags(write=False)
    return out.T


def recover(
    acc_m_s2: np.ndarray,
    jerk_m_s3: np.ndarray,
    snap_m_s4: np.ndarray,
    yaw_rad: np.ndarray,
    yaw_rate_rad_s: np.ndarray,
    yaw_accel_rad_s2: np.ndarray,
    vehicle: VehicleParams,
) -> FlatInputs:
    """The attitude and inputs of (8) that fly the given flat outputs (closed form of 14-15).

    ``acc_m_s2``, ``jerk_m_s3``, ``snap_m_s4``: (N, 3) r̈, r⁽³⁾, r⁽⁴⁾, world ENU. ``yaw_rad``,
    ``yaw_rate_rad_s``, ``yaw_accel_rad_s2``: (N,) ψ, ψ̇, ψ̈. Requires a thrust vector
    r̈ + g e₃ with positive z component (the vehicle is not upside down or in free fall) and
    |φ| < π/2; raises ``ValueError`` otherwise.
    """
    acc = np.atleast_2d(np.asarray(acc_m_s2, dtype=float))
    jerk = np.atleast_2d(np.asarray(jerk_m_s3, dtype=float))
    snap = np.atleast_2d(np.asarray(snap_m_s4, dtype=float))
    psi = np.atleast_1d(np.asarray(yaw_rad, dtype=float))
    psi_d = np.atleast_1d(np.asarray(yaw_rate_rad_s, dtype=float))
    psi_dd = np.atleast_1d(np.asarray(yaw_accel_rad_s2, dtype=float))
    m = vehicle.mass_kg

    a = acc + np.array([0.0, 0.0, GRAVITY_M_S2])
    if np.any(a[:, 2] <= 0.0):
        raise ValueError("flat-output recovery needs r̈_z + g > 0 (thrust pointing up)")
    n = np.linalg.norm(a, axis=1)
    z_b = a / n[:, None]
    y_c = np.stack([-np.sin(psi), np.cos(psi), np.zeros_like(psi)], axis=1)
    x_b = _cross(y_c, z_b)
    x_b /= np.linalg.norm(x_b, axis=1)[:, None]
    y_b = _cross(z_b, x_b)
    rot = np.stack([x_b, y_b, z_b], axis=2)  # columns x_b, y_b, z_b

    phi = np.arctan2(rot[:, 2, 1], rot[:, 2, 2])
    theta = -np.arcsin(np.clip(rot[:, 2, 0], -1.0, 1.0))
    sphi, cphi = np.sin(phi), np.cos(phi)
    sth, cth = np.sin(theta), np.cos(theta)

    n_d = _dot(z_b, jerk)
    z_d = (jerk - n_d[:, None] * z_b) / n[:, None]
    wx = -_dot(y_b, z_d)
    wy = _dot(x_b, z_d)
    theta_d = (wy - psi_d * sphi * cth) / cphi
    wz = -theta_d * sphi + psi_d * cphi * cth
    phi_d = wx + psi_d * sth

    n_dd = _dot(z_d, jerk) + _dot(z_b, snap)
    z_dd = (snap - n_dd[:, None] * z_b - 2.0 * n_d[:, None] * z_d) / n[:, None]
    wx_d = wy * wz - _dot(y_b, z_dd)
    wy_d = _dot(x_b, z_dd) - wx * wz
    theta_dd = (wy_d + theta_d * phi_d * sphi - psi_dd * sphi * cth
                - psi_d * phi_d * cphi * cth + psi_d * theta_d * sphi * sth) / cphi
    wz_d = (-theta_dd * sphi - theta_d * phi_d * cphi + psi_dd * cphi * cth
            - psi_d * phi_d * sphi * cth - psi_d * theta_d * cphi * sth)

    omega = np.stack([wx, wy, wz], axis=1)
    omega_d = np.stack([wx_d, wy_d, wz_d], axis=1)
    inertia_t = _inertia_t(vehicle)
    moments = omega_d @ inertia_t + _cross(omega, omega @ inertia_t)
    u1 = m * n
    inputs = np.hstack([u1[:, None], moments])
    rotors = inputs @ _mixer_t(vehicle)
    return FlatInputs(
        thrust_n=u1,
        thrust_rate_n_s=m * n_d,
        thrust_accel_n_s2=m * n_dd,
        rotation=rot,
        roll_rad=phi,
        pitch_rad=theta,
        yaw_rad=np.arctan2(rot[:, 1, 0], rot[:, 0, 0]),
        body_rates_rad_s=omega,
        body_accel_rad_s2=omega_d,
        moments_n_m=moments,
        rotor_thrusts_n=rotors,
    )


def check_limits(flat: FlatInputs, vehicle: VehicleParams, tol: float = 1e-6) -> LimitReport:
    """Check T_min <= T_p <= T_max, |φ| <= φ_max and |θ| <= θ_max at every sample of ``flat``.

    ``tol``: slack allowed on each limit (in its unit, N or rad).
    """
    rotors = flat.rotor_thrusts_n
    bad = (
        (np.abs(flat.roll_rad) > vehicle.max_roll_rad + tol)
        | (np.abs(flat.pitch_rad) > vehicle.max_pitch_rad + tol)
        | np.any(rotors < vehicle.thrust_min_n - tol, axis=1)
        | np.any(rotors > vehicle.thrust_max_n + tol, axis=1)
    )
    idx = np.flatnonzero(bad)
    n = len(flat.thrust_n)
    return LimitReport(
        max_abs_roll_rad=float(np.max(np.abs(flat.roll_rad))) if n else 0.0,
        max_abs_pitch_rad=float(np.max(np.abs(flat.pitch_rad))) if n else 0.0,
        min_rotor_thrust_n=float(np.min(rotors)) if n else math.nan,
        max_rotor_thrust_n=float(np.max(rotors)) if n else math.nan,
        n_samples=n,
        n_violations=len(idx),
        first_violation=int(idx[0]) if len(idx) else -1,
    )


def barrier(flat: FlatInputs, vehicle: VehicleParams) -> np.ndarray:
    """g_barrier of (23) at every sample, normalized, shape (N,).

    (23) is [φ_max² - φ²][θ_max² - θ²] Π_p [T_p - T_min] Π_p [T_max - T_p]. Each factor is
    divided by its value in hover (φ = θ = 0, T_p = m g / 4), so g = 1 in hover and stays O(1)
    in normal flight whatever the units (the raw product of ten factors spans many orders of
    magnitude). The zeros are the paper's: g -> 0 at every limit. Where a sample breaches a
    limit the product is set to 0 (the caller caps g⁻¹).
    """
    hover = vehicle.hover_thrust_n
    f_roll = 1.0 - (flat.roll_rad / vehicle.max_roll_rad) ** 2
    f_pitch = 1.0 - (flat.pitch_rad / vehicle.max_pitch_rad) ** 2
    t = flat.rotor_thrusts_n
    f_low = (t - vehicle.thrust_min_n) / (hover - vehicle.thrust_min_n)
    f_high = (vehicle.thrust_max_n - t) / (vehicle.thrust_max_n - hover)
    factors = np.hstack([f_roll[:, None], f_pitch[:, None], f_low, f_high])
    g = np.prod(factors, axis=1)
    return np.where(np.all(factors > 0.0, axis=1), g, 0.0)
