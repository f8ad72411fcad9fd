"""The output-feedback-linearized quadrotor (paper III-B, eqs. 6 and 9-13, 16).

State χ = [r, ṙ, r̈, r⁽³⁾, ψ, ψ̇] ∈ R¹⁴ (ENU [m], [m/s], [m/s²], [m/s³], [rad], [rad/s]) and
virtual input λ ∈ R⁴. The continuous model (9) is χ̇ = Ã χ + B̃ λ with Ã = blockdiag(Ã_r, Ã_ψ)
of (10)-(11) and B̃ = [B̃_r; B̃_ψ] of (12), so that

    r⁽⁴⁾ = A_r,0 r + A_r,1 ṙ + A_r,2 r̈ + A_r,3 r⁽³⁾ + B_r λ,    ψ̈ = A_ψ,0 ψ + A_ψ,1 ψ̇ + B_ψ λ.

Its zero-order-hold discretization (13), A = e^{ÃΔT}, B = ∫₀^ΔT e^{Ãσ} dσ B̃, is computed with
one matrix exponential of the augmented matrix [[Ã, B̃], [0, 0]] ΔT (Van Loan): its top-left
block is A and its top-right block is B.

The thrust extension (6) has the discrete counterpart (16) δ⁺ = A_δ δ + B_δ η₁ with
δ = [u₁, u̇₁]. The paper prints A_δ = [[1, 1], [0, 1]]; the ZOH of the double integrator (6) is
A_δ = [[1, ΔT], [0, 1]] (the printed matrix is a typo, right only for ΔT = 1), and
B_δ = [ΔT²/2, ΔT] as printed.

Origin of the model. With Hurwitz Ã the unforced system (λ = 0) settles at r = 0, ψ = 0; the
MPC therefore writes χ relative to a reference point (the horizon's end waypoint and its
heading, see :mod:`tacflight.trajectory.mpc`), so that λ = 0 means "settle at the goal" and the
input weight R_λ does not grow with the distance from the world origin. Snap and yaw
acceleration, and hence everything recovered from them, do not depend on that choice.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import expm

from tacflight.params import TrajectoryParams

N_STATES = 14
"""Dimension of χ."""
N_INPUTS = 4
"""Dimension of λ."""

POS = slice(0, 3)
"""Position r in χ [m]."""
VEL = slice(3, 6)
"""Velocity ṙ in χ [m/s]."""
ACC = slice(6, 9)
"""Acceleration r̈ in χ [m/s²]."""
JERK = slice(9, 12)
"""Jerk r⁽³⁾ in χ [m/s³]."""
YAW = 12
"""Yaw ψ in χ [rad]."""
YAW_RATE = 13
"""Yaw rate ψ̇ in χ [rad/s]."""


ZOH_CACHE_SIZE = 256
"""Entries :meth:`LinearModel.zoh_at` keeps before it starts over."""


@dataclass(frozen=True)
class LinearModel:
    """The continuous linear model (9): ``a_cont`` Ã (14, 14), ``b_cont`` B̃ (14, 4).

    Build it with :meth:`from_params`; the parameters have already been checked (Hurwitz,
    controllable, [B_r; B_ψ] invertible) when they were loaded.
    """

    a_cont: np.ndarray
    b_cont: np.ndarray
    _zoh_cache: dict[float, tuple[np.ndarray, np.ndarray]] = field(
        default_factory=dict, init=False, repr=False, compare=False)

    @staticmethod
    def from_params(params: TrajectoryParams) -> LinearModel:
        """Ã and B̃ of (10)-(12) from the blocks in ``params``."""
        a = np.zeros((N_STATES, N_STATES))
        a[0:9, 3:12] = np.eye(9)
        for i in range(4):
            a[9:12, 3 * i : 3 * i + 3] = np.asarray(getattr(params, f"a_r{i}")).reshape(3, 3)
        a[YAW, YAW_RATE] = 1.0
        a[YAW_RATE, YAW] = params.a_psi0
        a[YAW_RATE, YAW_RATE] = params.a_psi1
        b = np.zeros((N_STATES, N_INPUTS))
        b[9:12, :] = np.asarray(params.b_r).reshape(3, 4)
        b[YAW_RATE, :] = np.asarray(params.b_psi)
        a.setflags(write=False)
        b.setflags(write=False)
        return LinearModel(a, b)

    @property
    def feedback(self) -> np.ndarray:
        """The rows of Ã that give [r⁽⁴⁾; ψ̈] from χ, shape (4, 14)."""
        return np.vstack([self.a_cont[9:12, :], self.a_cont[YAW_RATE : YAW_RATE + 1, :]])

    @property
    def input_matrix(self) -> np.ndarray:
        """[B_r; B_ψ], shape (4, 4): [r⁽⁴⁾; ψ̈] = feedback χ + input_matrix λ."""
        return np.vstack([self.b_cont[9:12, :], self.b_cont[YAW_RATE : YAW_RATE + 1, :]])

    def highest_derivatives(self, chi: np.ndarray, lam: np.ndarray) -> tuple[np.ndarray,
                                                                                np.ndarray]:
        """Snap r⁽⁴⁾ (N, 3) [m/s⁴] and yaw acceleration ψ̈ (N,) [rad/s²] from χ (N, 14) and
        λ (N, 4), both in the coordinates the model was solved in."""
        chi = np.atleast_2d(np.asarray(chi, dtype=float))
        lam = np.atleast_2d(np.asarray(lam, dtype=float))
        out = chi @ self.feedback.T + lam @ self.input_matrix.T
        return out[:, 0:3], out[:, 3]

    def input_for(self, chi: np.ndarray, snap: np.ndarray, yaw_accel: np.ndarray) -> np.ndarray:
        """The λ (N, 4) that gives snap (N, 3) and yaw acceleration (N,) at χ (N, 14): the
        inverse of :meth:`highest_derivatives`."""
        chi = np.atleast_2d(np.asarray(chi, dtype=float))
        target = np.hstack([np.atleast_2d(snap), np.asarray(yaw_accel, dtype=float).reshape(-1,
                                                                                             1)])
        rhs = target - chi @ self.feedback.T
        return np.linalg.solve(self.input_matrix, rhs.T).T

    def zoh_at(self, tau_s: float) -> tuple[np.ndarray, np.ndarray]:
        """:func:`zoh` of this model over ``tau_s`` [s], cached (read-only arrays): sampling a
        trajectory at a fixed rate asks for the same few sub-step times again and again, and
        each is a matrix exponential. The key is ``tau_s`` rounded to 1e-12 s; the cache is
        cleared when it holds :data:`ZOH_CACHE_SIZE` entries."""
        key = round(float(tau_s), 12)
        hit = self._zoh_cache.get(key)
        if hit is None:
            if len(self._zoh_cache) >= ZOH_CACHE_SIZE:
                self._zoh_cache.clear()
            a, b = zoh(self.a_cont, self.b_cont, key)
            a.setflags(write=False)
            b.setflags(write=False)
            hit = self._zoh_cache[key] = (a, b)
        return hit

    def discretize(self, dt_s: float) -> DiscreteModel:
        """The zero-order-hold model (13) at step ``dt_s`` [s]."""
        a, b = zoh(self.a_cont, self.b_cont, dt_s)
        return DiscreteModel(a, b, float(dt_s))

    def propagate(self, chi0: np.ndarray, lam: np.ndarray, tau_s: np.ndarray) -> np.ndarray:
        """Exact states (K, 14) at times ``tau_s`` (K,) [s] within one step from ``chi0`` (14,)
        under the constant input ``lam`` (4,)."""
        out = np.empty((len(tau_s), N_STATES))
        for k, tau in enumerate(np.asarray(tau_s, dtype=float)):
            a, b = self.zoh_at(float(tau))
            out[k] = a @ chi0 + b @ lam
        return out


@dataclass(frozen=True)
class DiscreteModel:
    """The discrete model (13): χ_{j+1} = ``a`` χ_j + ``b`` λ_j, ``a`` (14, 14), ``b`` (14, 4),
    at step ``dt_s`` [s]."""

    a: np.ndarray
    b: np.ndarray
    dt_s: float

    def simulate(self, chi0: np.ndarray, lam: np.ndarray) -> np.ndarray:
        """States (N + 1, 14) from ``chi0`` (14,) under inputs ``lam`` (N, 4)."""
        lam = np.atleast_2d(lam)
        out = np.empty((len(lam) + 1, self.a.shape[0]))
        out[0] = chi0
        for j, u in enumerate(lam):
            out[j + 1] = self.a @ out[j] + self.b @ u
        return out

    def lifted(self, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
        """The N-step response as two matrices: the states (N + 1, 14), flattened row by row,
        are ``phi @ chi0 + gamma @ lam.ravel()``, ``phi`` ((N + 1) 14, 14) = [A^j] and
        ``gamma`` ((N + 1) 14, 4 N) = [A^(j-1-i) B] for i < j (the same as :meth:`simulate` up to
        rounding, as one product instead of N)."""
        n_x, n_u = self.b.shape
        if n_steps < 1:
            raise ValueError(f"n_steps must be >= 1, got {n_steps!r}")
        powers = np.empty((n_steps + 1, n_x, n_x))
        powers[0] = np.eye(n_x)
        for j in range(n_steps):
            powers[j + 1] = self.a @ powers[j]
        gamma = np.zeros((n_steps + 1, n_x, n_steps, n_u))
        for j in range(1, n_steps + 1):
            for i in range(j):
                gamma[j, :, i, :] = powers[j - 1 - i] @ self.b
        return (powers.reshape((n_steps + 1) * n_x, n_x),
                gamma.reshape((n_steps + 1) * n_x, n_steps * n_u))


def zoh(a_cont: np.ndarray, b_cont: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretization of ẋ = a x + b u over ``dt_s`` [s].

    Returns (A, B) = (e^{a ΔT}, ∫₀^ΔT e^{aσ} dσ b), from one matrix exponential of the
    augmented matrix [[a, b], [0, 0]] ΔT (its top-left and top-right blocks).
    """
    n, m = b_cont.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = a_cont
    aug[:n, n:] = b_cont
    e = expm(aug * dt_s)
    return e[:n, :n].copy(), e[:n, n:].copy()


def thrust_extension(dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The discrete thrust extension (16): δ⁺ = A_δ δ + B_δ η₁, δ = [u₁, u̇₁] [N, N/s].

    Returns A_δ = [[1, ΔT], [0, 1]] (2, 2) and B_δ = [ΔT²/2, ΔT] (2,). The paper prints
    [[1, 1], [0, 1]] for A_δ, a typo: the exact ZOH of the double integrator (6) is used.
    """
    return np.array([[1.0, dt_s], [0.0, 1.0]]), np.array([0.5 * dt_s * dt_s, dt_s])


def is_hurwitz(a: np.ndarray) -> bool:
    """Whether every eigenvalue of the square matrix ``a`` has a negative real part."""
    return bool(np.max(np.linalg.eigvals(a).real) < 0.0)


def is_controllable(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether the pair (a, b) is controllable (Kalman rank test)."""
    n = a.shape[0]
    ctrb = np.hstack([np.linalg.matrix_power(a, k) @ b for k in range(n)])
    return bool(np.linalg.matrix_rank(ctrb) == n)
