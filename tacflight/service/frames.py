"""Frame conversions at the MAVLink edge: ENU / FLU inside, NED / FRD on the wire.

Pure (numpy only). MAVLink's local frame is NED (x north, y east, z down), its body frame FRD
(x forward, y right, z down); tacflight's world frame is ENU z up and its body frame FLU
(DESIGN.md). For a vector, NED ``(n, e, d) = (y, x, -z)`` of ENU ``(x, y, z)``; a heading is
``yaw_NED = π/2 - yaw_ENU``; body rates FRD are ``(p, -q, -r)`` of FLU; attitude quaternions
(body to world, ``[w, x, y, z]``) map as ``q_NED_FRD = q_T ⊗ q_ENU_FLU ⊗ q_F`` with ``q_T`` the
180° rotation about (1, 1, 0)/√2 (ENU <-> NED) and ``q_F`` the 180° rotation about x
(FLU <-> FRD). Every map here is its own inverse.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from tacflight.messages import quat_multiply

_S = math.sqrt(0.5)
_Q_ENU_NED = np.array([0.0, _S, _S, 0.0])
"""Rotation between ENU and NED coordinates (its own inverse): 180° about (1, 1, 0)/√2."""
_Q_FLU_FRD = np.array([0.0, 1.0, 0.0, 0.0])
"""Rotation between FLU and FRD body axes (its own inverse): 180° about x."""


def enu_to_ned(v: np.ndarray | Iterable[float]) -> np.ndarray:
    """NED coordinates (3,) of an ENU vector (3,): (n, e, d) = (y, x, -z)."""
    x, y, z = (float(c) for c in v)
    return np.array([y, x, -z])


def ned_to_enu(v: np.ndarray | Iterable[float]) -> np.ndarray:
    """ENU coordinates (3,) of a NED vector (3,): (x, y, z) = (e, n, -d)."""
    n, e, d = (float(c) for c in v)
    return np.array([e, n, -d])


def wrap_pi(angle_rad: float) -> float:
    """``angle_rad`` wrapped into (-π, π]."""
    a = math.fmod(angle_rad + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """NED heading (0 north, clockwise) of an ENU yaw (0 east, counter-clockwise), in
    (-π, π] [rad]."""
    return wrap_pi(math.pi / 2.0 - yaw_enu_rad)


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    """ENU yaw of a NED heading, in (-π, π] [rad] (NaN stays NaN)."""
    if not math.isfinite(yaw_ned_rad):
        return yaw_ned_rad
    return wrap_pi(math.pi / 2.0 - yaw_ned_rad)


def quat_enu_flu_to_ned_frd(q_wxyz: np.ndarray) -> np.ndarray:
    """Attitude quaternion (4,) body FRD -> NED of one body FLU -> ENU (w >= 0)."""
    q = quat_multiply(quat_multiply(_Q_ENU_NED, np.asarray(q_wxyz, dtype=float)), _Q_FLU_FRD)
    return -q if q[0] < 0.0 else q


def quat_ned_frd_to_enu_flu(q_wxyz: np.ndarray) -> np.ndarray:
    """Attitude quaternion (4,) body FLU -> ENU of one body FRD -> NED (w >= 0)."""
    return quat_enu_flu_to_ned_frd(q_wxyz)  # both rotations are their own inverses


def rates_flu_to_frd(w: np.ndarray | Iterable[float]) -> np.ndarray:
    """Body rates (3,) FRD of body rates FLU [rad/s] (and back: the map is an involution).
    Also maps any body-frame vector between FLU and FRD (velocity, acceleration)."""
    p, q, r = (float(c) for c in w)
    return np.array([p, -q, -r])


rates_frd_to_flu = rates_flu_to_frd
"""Body rates (3,) FLU of body rates FRD [rad/s] (the same involution)."""


def quat_slerp(q0_wxyz: np.ndarray, q1_wxyz: np.ndarray, fraction: float) -> np.ndarray:
    """Spherical linear interpolation (4,) between unit quaternions ``[w, x, y, z]`` at
    ``fraction`` in [0, 1] (0 gives ``q0``), along the shorter arc; the result is unit."""
    q0 = np.asarray(q0_wxyz, dtype=float)
    q1 = np.asarray(q1_wxyz, dtype=float)
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 0.9995:  # nearly parallel: linear interpolation is exact enough
        q = q0 + fraction * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = math.acos(min(dot, 1.0))
    s = math.sin(theta)
    q = (math.sin((1.0 - fraction) * theta) * q0 + math.sin(fraction * theta) * q1) / s
    return q / np.linalg.norm(q)


def quat_integrate(q_wxyz: np.ndarray, body_rates_rad_s: np.ndarray | Iterable[float],
                   dt_s: float) -> np.ndarray:
    """Attitude (4,) after rotating ``q_wxyz`` (body to world) at constant body rates (3,)
    [rad/s] for ``dt_s`` [s] (may be negative); the result is unit."""
    w = np.asarray(list(body_rates_rad_s), dtype=float)
    angle = float(np.linalg.norm(w)) * dt_s
    q = np.asarray(q_wxyz, dtype=float)
    if abs(angle) < 1e-12:
        return q / np.linalg.norm(q)
    axis = w / float(np.linalg.norm(w))
    dq = np.concatenate([[math.cos(angle / 2.0)], math.sin(angle / 2.0) * axis])
    out = quat_multiply(q, dq)
    return out / np.linalg.norm(out)
