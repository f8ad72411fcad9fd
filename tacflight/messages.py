"""Typed messages passed between tacflight's components.

Frames and units (DESIGN.md): the world frame is ENU, metres, z up, yaw 0 along +x; the body
frame is x forward (the camera's optical axis, the paper's roll axis), y left, z up; quaternions
are ``[w, x, y, z]`` and rotate body vectors into the world frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tacflight.params import CameraParams

QUAT_NORM_TOL = 1e-3
"""How far from 1 the norm of a pose quaternion may be before it is rejected."""


def quat_to_matrix(quat_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3), body to world, of a unit quaternion ``[w, x, y, z]``."""
    w, x, y, z = (float(v) for v in quat_wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a ⊗ b`` of quaternions ``[w, x, y, z]`` (shape (4,)): the rotation
    ``b`` followed by ``a``."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw])


def quat_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Unit quaternion ``[w, x, y, z]`` of the 3-2-1 (yaw, pitch, roll) Tait-Bryan angles [rad]."""
    cr, sr = np.cos(roll_rad / 2), np.sin(roll_rad / 2)
    cp, sp = np.cos(pitch_rad / 2), np.sin(pitch_rad / 2)
    cy, sy = np.cos(yaw_rad / 2), np.sin(yaw_rad / 2)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


@dataclass(frozen=True)
class Pose:
    """A rigid pose in the world frame.

    ``position_enu_m``: shape (3,), ENU [m]. ``quat_wxyz``: shape (4,), unit quaternion
    ``[w, x, y, z]`` rotating body (or camera) axes into the world frame. Construction does not
    validate (messages may come from outside); :meth:`validate` does.
    """

    position_enu_m: np.ndarray
    quat_wxyz: np.ndarray

    @staticmethod
    def from_yaw(position_enu_m: np.ndarray | list[float], yaw_rad: float,
                 pitch_rad: float = 0.0, roll_rad: float = 0.0) -> Pose:
        """A pose from a position [m] and 3-2-1 Euler angles [rad] (yaw 0 along +x, CCW)."""
        return Pose(
            np.asarray(position_enu_m, dtype=float).copy(),
            quat_from_euler(roll_rad, pitch_rad, yaw_rad),
        )

    def validate(self) -> None:
        """Raise ``ValueError`` naming what is wrong: shape, a non-finite value, a non-unit
        quaternion."""
        p = np.asarray(self.position_enu_m)
        q = np.asarray(self.quat_wxyz)
        if p.shape != (3,):
            raise ValueError(f"pose position_enu_m must have shape (3,), got {p.shape}")
        if q.shape != (4,):
            raise ValueError(f"pose quat_wxyz must have shape (4,), got {q.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError(f"pose position_enu_m is not finite: {p}")
        if not np.all(np.isfinite(q)):
            raise ValueError(f"pose quat_wxyz is not finite: {q}")
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > QUAT_NORM_TOL:
            raise ValueError(f"pose quat_wxyz is not a unit quaternion (norm {norm:.6f}): {q}")

    def rotation(self) -> np.ndarray:
        """Rotation matrix (3, 3) body to world."""
        return quat_to_matrix(np.asarray(self.quat_wxyz))


@dataclass(frozen=True)
class DepthFrame:
    """One depth image from the forward-facing camera.

    ``depth_m``: shape (camera.height_px, camera.width_px), float32 or float64, metres along the
    optical axis (body x); NaN or +inf where nothing was hit within range. Row 0 is the top of
    the image, column 0 its left. ``camera``: the intrinsics and range the frame was taken
    with. ``stamp_s``: capture time [s] on the clock of whoever made the frame.
    """

    depth_m: np.ndarray
    camera: CameraParams
    stamp_s: float = 0.0


@dataclass(frozen=True)
class Setpoint:
    """One sample of the reference trajectory, for the flight controller (paper III, (7)-(15)).

    Produced by the MPC (:mod:`tacflight.trajectory`) at the control rate. World frame ENU, z
    up; body frame x forward, y left, z up.

    ``time_s``: the time the sample is for [s], on the caller's clock (the one passed to the
    planner). ``position_enu_m``, ``vel_enu_m_s``, ``acc_enu_m_s2``: shape (3,), r, ṙ, r̈ [m,
    m/s, m/s²]. ``yaw_rad``: ψ [rad], 0 along +x, counter-clockwise positive (not wrapped: it is
    continuous along a trajectory). ``yaw_rate_rad_s``: ψ̇ [rad/s]. ``thrust_n``: the total
    thrust u₁ [N]. ``quat_wxyz``: shape (4,), the attitude (body to world) that produces the
    acceleration with that yaw. ``roll_rad``, ``pitch_rad``: its 3-2-1 roll φ and pitch θ [rad].
    ``body_rates_rad_s``: shape (3,), ω in the body frame [rad/s]. ``rotor_thrusts_n``: shape
    (4,), T₁..T₄ of (7) [N], PX4's quad-X numbering (front-right, rear-left, front-left,
    rear-right).
    """

    time_s: float
    position_enu_m: np.ndarray
    vel_enu_m_s: np.ndarray
    acc_enu_m_s2: np.ndarray
    yaw_rad: float
    yaw_rate_rad_s: float
    thrust_n: float
    quat_wxyz: np.ndarray
    roll_rad: float
    pitch_rad: float
    body_rates_rad_s: np.ndarray
    rotor_thrusts_n: np.ndarray


def quat_to_euler(quat_wxyz: np.ndarray) -> tuple[float, float, float]:
    """3-2-1 Tait-Bryan angles (roll φ, pitch θ, yaw ψ) [rad] of a unit quaternion ``[w, x, y, z]``
    (body to world); the inverse of :func:`quat_from_euler`. φ, ψ in (-π, π], θ in [-π/2, π/2]."""
    w, x, y, z = (float(v) for v in quat_wxyz)
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - x * z), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return float(roll), float(pitch), float(yaw)


@dataclass(frozen=True)
class VehicleState:
    """The vehicle's kinematic state at one instant: ground truth in the SITL, the flight
    controller's estimate on the aircraft.

    ``time_s``: when [s], on the producer's clock. ``position_enu_m``: shape (3,), r, ENU [m]
    (the centre of mass). ``vel_enu_m_s``: shape (3,), ṙ in the world frame [m/s].
    ``quat_wxyz``: shape (4,), unit quaternion ``[w, x, y, z]``, body to world.
    ``body_rates_rad_s``: shape (3,), the angular velocity ω in the body frame (x forward,
    y left, z up) [rad/s]. ``acc_enu_m_s2``: shape (3,), r̈ in the world frame [m/s²] (the
    kinematic acceleration, not the specific force: 0 in hover), or ``None`` if unknown.
    """

    time_s: float
    position_enu_m: np.ndarray
    vel_enu_m_s: np.ndarray
    quat_wxyz: np.ndarray
    body_rates_rad_s: np.ndarray
    acc_enu_m_s2: np.ndarray | None = None

    def rotation(self) -> np.ndarray:
        """Rotation matrix (3, 3) body to world."""
        return quat_to_matrix(np.asarray(self.quat_wxyz))

    def euler_rad(self) -> tuple[float, float, float]:
        """(roll φ, pitch θ, yaw ψ) [rad], 3-2-1 Tait-Bryan (:func:`quat_to_euler`)."""
        return quat_to_euler(np.asarray(self.quat_wxyz))

    def pose(self) -> Pose:
        """The :class:`Pose` (position and attitude) of this state."""
        return Pose(np.asarray(self.position_enu_m), np.asarray(self.quat_wxyz))
