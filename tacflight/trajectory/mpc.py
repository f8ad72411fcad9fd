"""The tactical MPC of paper III-C..F, eqs. (13) and (17)-(26), as one sparse QP in OSQP.

Horizon: N = n_t ν_s steps of ΔT, split into ν_s strides of n_t steps (stride m = 0 … ν_s - 1
spans steps m n_t … (m + 1) n_t). Decision vector z = [χ_0, λ_0, χ_1, λ_1, …, χ_{N-1},
λ_{N-1}, χ_N] (18 N + 14 entries). With the progress s [m] along the path, due at time τ of
the path's clock (:class:`~tacflight.trajectory.reference.PathClock`), the waypoints are the
points due every n_t ΔT, r̂_{k+m} = p(s(τ + m n_t ΔT)) (``waypoint_spacing_m`` apart on straight
runs, closer at corners): stride m starts at r̂_{k+m} and ends at r̂_{k+m+1}, and the boundary
conditions hold at r̂_{k+ν_s}. (26) uses r̂_{k+ν_s-1} and r̂_{k+ν_s+1}, due n_t ΔT before and
after.

Coordinates. χ is written relative to r̂_{k+ν_s} and the yaw target ψ_f (see
:mod:`tacflight.trajectory.model`): the unforced model then settles at the goal, and the
terminal position condition reads r_N = 0.

Constraints (rows of A, l <= A z <= u; per step j = 1 … N the rows are grouped):

* initial state: χ_0 = χ(t) (14 rows);
* dynamics (13): χ_j - A χ_{j-1} - B λ_{j-1} = 0 (14 rows a step);
* boxes on χ_j (14 rows a step): position free except r_N = p(σ + ν_s) and, III-E,
  r̈_N = â(d2(p(σ + ν_s), O)) d̂ of (24)-(26); at the path's last waypoint also ṙ_N = 0
  (addition: come to rest). Yaw (18): |ψ_j - ψ_f| <= ψ_max (widened to the current offset plus
  0.2 rad while the vehicle turns toward ψ_f, and past where a turn away from ψ_f can stop
  at the yaw-acceleration bound, so the problem stays feasible). Additions: speed,
  acceleration, jerk and yaw-rate bounds per component (the descent rate bounded apart, as
  PX4's MPC_Z_VEL_MAX_DN), the horizontal speed within an octagon of faces at the speed bound
  (the box's faces and 2 rows a step on the diagonals, |ṙ_x ± ṙ_y| / √2 <= v_max: so
  |ṙ_h| <= v_max / cos(π/8), where the box alone let it reach √2 v_max on a diagonal), and a
  bound on the yaw acceleration ψ̈_j = A_ψ,0 ψ_j + A_ψ,1 ψ̇_j + B_ψ λ_j (one row a step: a
  quadrotor's yaw authority is small, and ψ̈ is what the propellers' differential thrust has
  to produce); over the first stride
  each bound is widened to the current value if that lies outside it (an initial state just
  outside a bound must not make the problem infeasible);
* collision (17): the n_coll half-spaces of a corridor (:mod:`tacflight.trajectory.corridor`)
  (over the first stride, a face the initial position lies at most
  ``corridor_start_tolerance_m`` outside of is moved out to it, as for the bounds above, and
  a face that the quickest stop from the initial state would cross by at most as much is
  moved out to that stop's path, :func:`_brake_axis`)
  on r_j (with ``tracking_lag_s`` τ > 0 on r_j + τ (ṙ_{j-k} - ṙ_j), where the autopilot will
  have the vehicle, see that parameter): step j gets
  the corridor of the path segment the vehicle is due on at t + j ΔT (arc length
  s(τ + j ΔT); with ``corridor_lag`` > 0, off by default, a QP with no usable solution is
  solved once more with the corridors at s(τ + j ΔT / (1 + ``corridor_lag``)), for a vehicle
  that cannot keep up with the clock, and a :class:`PathFollower` then runs its clock that
  much slower until the next plan; a :class:`PathFollower` whose clock has run more than
  ``clock_reanchor_lead_m`` ahead of the plan's start retries a failed solve once with the
  clock set back to there).
  Corridors are built on the planner's segments, which are clear
  of obstacles, never on chords between stride ends (those cut corners), and are cached until
  the path or the map changes; since their normals are fixed, a step's corridor lives in the
  bounds only;
* envelope (addition, ``envelope_constraints``): 8 half-spaces c_i·r̈_h <= cos(π/8) tan β
  (g + r̈_z), c_i at 45° steps and β = min(φ_max, θ_max) (a regular octagon inside the tilt
  cone, so |φ|, |θ| <= β), and bounds on r̈_z that keep the total thrust within
  4 (T_min + f ΔT_p) … 4 (T_max - f ΔT_p) cos β (f = ``thrust_margin_fraction``).

Cost (19)-(23), with stride m weighted ν_dis^m:

* Lagrangian (20) at steps j = 0 … N - 1 of stride m:
  g_j⁻¹ [r̃; λ]ᵀ [[R̃_r, R̃_r,λ], [R̃_r,λᵀ, R_λ]] [r̃; λ] + q_ψ (ψ - ψ_f)² + q̃_rᵀ r̃ + q̃_λᵀ λ,
  with r̃ of (22) = α_m (r - r_O,m) + μ13 (r - r̂_{k+m+1}),
  α_m = (1 - μ13) f_sat(μ14 (r̂_{k+m} - r_O,m)), r_O,m the obstacle point nearest to the stride's
  first waypoint r̂_{k+m} (the paper prints r_O = d2(r̂_k, O), a distance; it is the nearest
  *point*, as the text around (22) says), moved ``coast_standoff_m`` toward r̂_{k+m} (addition:
  the pull is toward the place to coast the obstacle from, not into it; with the paper's r_O
  the optimum presses against a collision face with a large multiplier, which OSQP resolves
  slowly). On a path to rest on (``WaypointPath.rest_on_end``: the path home) α_m = 0 for a
  stride that starts at the path's end (addition: the vehicle comes to rest on the end, not
  between it and cover). r̃ is affine in r, r̃ = c_m (r - r*_m) with
  c_m = α_m + μ13 and r*_m = (α_m r_O,m + μ13 r̂_{k+m+1}) / c_m, so the term is a quadratic in
  (r_j, λ_j) with weights w c², w c, w (w = ν_dis^m g_j⁻¹) and target r*_m. The paper writes
  (21)-(22) for one stride with target r̂_{k+ν_s}; as its text asks the cost to approximate the
  intermediate waypoints, stride m targets its own end r̂_{k+m+1} (the same thing for ν_s = 1
  and for the last stride).
* Mayer (21) at the end of every stride, (r - r̂_{k+m+1})ᵀ R_r,f (·) + q_ψ (ψ - ψ_f)² (for
  the last stride r is fixed and only the yaw part acts).
* Barrier weight (23): g_j is evaluated along the previous solution, shifted to the current
  time (its roll, pitch and propeller thrusts recovered as in
  :mod:`tacflight.trajectory.flatness`), normalized to 1 in hover, and g_j⁻¹ is capped at
  ``barrier_weight_max`` (also where the previous solution breaches a limit, g <= 0). The
  first solve, and one without a usable previous solution, uses g = 1.

Numerics. The sparse P (upper triangle) and A are built once. A is constant (dynamics, boxes,
fixed-normal corridors, envelope). Every solve recomputes q, l, u and the time-varying weights
(w c², w c, w per step); the weights go to OSQP with ``update(Px=...)`` (and a refactorization)
only when one has moved by more than ``weight_update_tolerance`` since it last did, otherwise
the held weights are used with exact targets and only ``update(q, l, u)`` is called (P is
built as a matrix only on a push, or when :attr:`TacticalMpc.last_qp` asks for it). The
warm start is the previous solution carried over in the terminal-anchored frame (linearly
extrapolated from the last two): its inputs λ re-simulated from the new initial state, and its
duals (see :meth:`TacticalMpc._warm_start` for why this beats the time-shifted solution
here). OSQP's ADMM step size ρ is carried too: each solve starts from a smoothed multiple of
the ρ OSQP estimated at the end of the previous ones (``_RHO_GAIN``), changed, with one
refactorization, only when it has moved by a factor of 3; a fresh setup starts from OSQP's
default and needs about 50 iterations before OSQP adapts it. The barrier, which is about the
vehicle at a given time, is evaluated along the previous solution shifted by the elapsed steps.
Re-simulations use the lifted form of (13) (one matrix product, built once). A
solution is re-simulated through (13) from χ(t) (so the returned trajectory satisfies the
dynamics exactly) and checked against every constraint row; OSQP failing, an infeasible QP, or
a re-simulated solution breaking a row by more than ``_ROW_TOL`` (1 cm in SI units; 5 cm
for the boundary conditions at step N) raise :class:`MpcInfeasible`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp

from tacflight.messages import Setpoint, quat_from_euler
from tacflight.params import OSQP_RHO_INTERVAL, TrajectoryParams, VehicleParams
from tacflight.trajectory.corridor import (
    Corridor,
    CorridorError,
    build_corridor,
    corridor_normals,
    corridor_query_box,
)
from tacflight.trajectory.flatness import (
    GRAVITY_M_S2,
    FlatInputs,
    LimitReport,
    barrier,
    check_limits,
    recover,
)
from tacflight.trajectory.model import (
    ACC,
    JERK,
    N_INPUTS,
    N_STATES,
    POS,
    VEL,
    YAW,
    YAW_RATE,
    LinearModel,
)
from tacflight.trajectory.obstacles import ObstacleQuery
from tacflight.trajectory.reference import PathClock, WaypointPath, f_sat, final_acceleration

_NZ = N_STATES + N_INPUTS
"""Entries of z per step (χ_j, λ_j)."""
_INF = 1e30
"""Infinite bound (OSQP clamps to its own infinity)."""
_ROW_TOL = 0.01
"""How far [SI units: m, m/s, m/s², m/s³, rad, rad/s] a re-simulated solution may break a
constraint row before it is rejected."""
_TERMINAL_TOL = 0.05
"""The same for the boundary conditions at step N (position, velocity, acceleration): the
re-simulation accumulates OSQP's small dynamics residuals over the horizon, and the boundary
conditions are posed afresh one period later, so a few centimetres there are harmless."""
_YAW_WIDEN_RAD = 0.2
"""Margin added to the current yaw offset when the yaw bound (18) has to be widened [rad]."""
_YAW_TARGET_MIN_M = 0.25
"""Below this horizontal distance to the horizon's end point the yaw target is kept [m]."""
_N_ENV = 8
"""Rows of the tilt envelope a step."""
_CLOCK_DESCENT_FRACTION = 0.8
"""The path's clock goes down steep segments at this fraction of the descent bound, leaving
the MPC room to catch up with it."""
_N_SPEED = 2
"""Rows of the horizontal speed bound a step: the two diagonal pairs of faces of an octagon at
``max_speed_m_s`` whose faces along the axes are the velocity box itself (duplicating those
rows, 8 rows a step, took OSQP 45 % more iterations on the office tour)."""
_RHO_GAIN = 1.5
"""Warm solves start with ρ = this times a running (geometric, weight ``_RHO_SMOOTHING``) mean
of OSQP's ρ estimates at the ends of the previous solves. Measured on the office bench (2,840
replayed steps, the same warm starts, α = 1.4; mean ADMM iterations): OSQP's own adaptation
alone (every 50 iterations, which warm solves rarely reach, and it settles low, near 0.002,
because a warm solve stops on its dual residual with the primal one far inside its tolerance)
30.8, warehouse 33.6; ρ = 2 x the last estimate 20.7, but after a hard solve it could sit at
0.1 for ten steps of 200 iterations (its own estimate keeps it there); this smoothed 1.5 x
estimate 17.9, warehouse 18.1; the best fixed ρ for these problems, 0.01, 17.0, which a
constant would not carry over to other weights."""
_RHO_SMOOTHING = 0.1
"""Weight of the newest estimate in the running mean of log ρ estimates."""
_RHO_TOLERANCE = 3.0
"""ρ is changed only when the target is more than this factor away (each change refactors)."""
_RHO_MIN, _RHO_MAX = 1e-6, 1e6
"""Clamp of the carried ρ (OSQP's own limits)."""
_EPS_PRIM_INF = 1e-4
"""OSQP's tolerance for its certificate of primal infeasibility, its default, stated. A looser
one gives up infeasible QPs sooner but also certifies thin feasible ones as infeasible. QPs
of missions replayed in sequence (the same warm starts and ρ): at 1e-3 the office's first
90 s (tactical, 808 solves) spent 11,635 ADMM iterations in its 28 failures instead of
43,315 (90,845 in all, against 128,525), but 3 QPs whose last iterate at the iteration limit
had checked out failed instead; 2e-4 and 3e-4 still lost one on the warehouse (reckless,
1,108 solves). And at 1e-3 the hover 6 cm outside a corridor face, which the first stride's
widened face makes feasible (``corridor_start_tolerance_m``), is found infeasible: the very
recovery that face is widened for."""


_BRAKE_MARGIN_M = 0.03
"""A first-stride collision face moved out to where the start's quickest stop carries the
vehicle (``corridor_start_tolerance_m``) goes this much [m] farther, within the tolerance. At
the stop itself the feasible set is thin and OSQP does not converge: of five cold starts
0.05-0.2 m short of a face at 0.3-0.7 m/s, none converged in 2,000 iterations at 1 or 2 cm,
four at 5 cm (550-2,000). Office, tactical, the first 120 s (1,108 solves), one run each
(missions are chaotic): 48 failed with no face moved for the stop, 15 at 1 cm, 3 at 2 cm,
1 at 3 cm, 4 at 5 cm."""


class MpcInfeasible(RuntimeError):
    """The MPC found no trajectory: the QP is infeasible, OSQP failed, or the corridor could
    not be built. ``reason``: a sentence saying which; ``status``: OSQP's status name, if any.
    The caller decides the fallback (hold)."""

    def __init__(self, reason: str, status: str = "") -> None:
        super().__init__(reason)
        self.reason = reason
        self.status = status


@dataclass(frozen=True)
class SolveInfo:
    """How OSQP did. ``status``: OSQP's status name. ``iterations``: ADMM iterations (over all
    the calls of a paused solve, ``osqp_check_iter``).
    ``setup_time_s``, ``update_time_s``, ``solve_time_s``: OSQP's own timings [s] (setup only on
    the first solve, update on the others, including the refactorizations for new weights or a
    new ρ; of a paused solve's last call only: :attr:`TacticalMpc.last_osqp_s` has them all).
    ``warm_started``: whether the previous solution seeded it. ``max_row_violation``: the
    largest constraint breach of the re-simulated solution (SI units). ``weights_updated``:
    whether new weights went to OSQP (which then refactored its KKT matrix). ``rho``: the
    ADMM step size ρ the solve started with (NaN if OSQP's own adaptation had moved it to a
    value it does not report)."""

    status: str
    iterations: int
    setup_time_s: float
    update_time_s: float
    solve_time_s: float
    warm_started: bool
    max_row_violation: float
    weights_updated: bool
    rho: float = math.nan


@dataclass(frozen=True)
class MpcSolution:
    """One MPC solution: the reference trajectory over the horizon from ``t0_s``.

    ``states`` (N + 1, 14): χ_j = [r, ṙ, r̈, r⁽³⁾, ψ, ψ̇] at t0 + j ΔT, world ENU (re-simulated
    through (13), so exactly consistent with the inputs). ``inputs`` (N, 4): λ_j, held over
    step j, in the solve's coordinates (relative to ``offset``). ``snap_m_s4`` (N + 1, 3) and
    ``yaw_accel_rad_s2`` (N + 1,): r⁽⁴⁾ and ψ̈ at the step starts (the last with λ_{N-1}).
    ``flat``: the recovered attitude and inputs at the N + 1 step times; ``limits`` their check
    (T_min <= T_p <= T_max, |φ| <= φ_max, |θ| <= θ_max). ``corridors``: the polytopes of (17)
    in use and ``step_corridor`` (N,) the one of each step j = 1 … N (an index into
    ``corridors``). ``progress_m``: the arc length s used; ``terminal_point_m`` (3,) r̂_{k+ν_s};
    ``terminal_accel_m_s2`` (3,) the final acceleration (24); ``yaw_target_rad`` ψ_f;
    ``barrier_weights`` (N,) the g⁻¹ used; ``offset`` (14,) the solve's origin.
    ``corridors_lagged``: whether the steps' corridors are those of a slower clock (the retry
    of ``TrajectoryParams.corridor_lag``).
    """

    t0_s: float
    dt_s: float
    states: np.ndarray
    inputs: np.ndarray
    snap_m_s4: np.ndarray
    yaw_accel_rad_s2: np.ndarray
    flat: FlatInputs
    limits: LimitReport
    corridors: tuple[Corridor, ...]
    step_corridor: np.ndarray
    progress_m: float
    terminal_point_m: np.ndarray
    terminal_accel_m_s2: np.ndarray
    yaw_target_rad: float
    barrier_weights: np.ndarray
    offset: np.ndarray
    info: SolveInfo
    model: LinearModel = field(repr=False)
    vehicle: VehicleParams = field(repr=False)
    corridors_lagged: bool = False

    @property
    def horizon_steps(self) -> int:
        """N."""
        return len(self.inputs)

    @property
    def times_s(self) -> np.ndarray:
        """Step times t0 + j ΔT, (N + 1,) [s]."""
        return self.t0_s + self.dt_s * np.arange(self.horizon_steps + 1)

    @property
    def end_s(self) -> float:
        """End of the horizon [s]."""
        return self.t0_s + self.dt_s * self.horizon_steps

    def _locate(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rel = np.clip((np.asarray(t_s, dtype=float) - self.t0_s) / self.dt_s, 0.0,
                      float(self.horizon_steps))
        j = np.minimum(np.floor(rel + 1e-9).astype(int), self.horizon_steps - 1)
        tau = np.clip((rel - j) * self.dt_s, 0.0, self.dt_s)
        return j, tau

    def states_at(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact χ (K, 14) world, snap (K, 3) and ψ̈ (K,) at times ``t_s`` (K,) [s] (clamped
        to the horizon), from the step's state under its held input."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        j, tau = self._locate(t)
        chi = np.empty((len(t), N_STATES))
        local = self.states - self.offset
        for k in range(len(t)):
            a, b = self.model.zoh_at(float(tau[k]))
            chi[k] = a @ local[j[k]] + b @ self.inputs[j[k]]
        snap, yaw_acc = self.model.highest_derivatives(chi, self.inputs[j])
        return chi + self.offset, snap, yaw_acc

    def state_at(self, t_s: float) -> np.ndarray:
        """χ (14,) at ``t_s`` [s], world ENU (e.g. to start the next solve from)."""
        return self.states_at(np.array([t_s]))[0][0]

    def setpoints(self, rate_hz: float, t_from_s: float | None = None,
                  duration_s: float | None = None) -> list[Setpoint]:
        """The trajectory sampled at ``rate_hz`` [Hz] from ``t_from_s`` (default ``t0_s``) for
        ``duration_s`` (default: to the end of the horizon), as :class:`Setpoint` messages."""
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be a finite number > 0, got {rate_hz!r}")
        start = self.t0_s if t_from_s is None else float(t_from_s)
        span = (self.end_s - start) if duration_s is None else float(duration_s)
        n = max(1, math.floor(span * rate_hz + 1e-9) + (1 if duration_s is None else 0))
        times = start + np.arange(n) / rate_hz
        chi, snap, yaw_acc = self.states_at(times)
        flat = recover(chi[:, ACC], chi[:, JERK], snap, chi[:, YAW], chi[:, YAW_RATE], yaw_acc,
                       self.vehicle)
        out = []
        for k, t in enumerate(times):
            out.append(Setpoint(
                time_s=float(t),
                position_enu_m=chi[k, POS].copy(),
                vel_enu_m_s=chi[k, VEL].copy(),
                acc_enu_m_s2=chi[k, ACC].copy(),
                yaw_rad=float(chi[k, YAW]),
                yaw_rate_rad_s=float(chi[k, YAW_RATE]),
                thrust_n=float(flat.thrust_n[k]),
                quat_wxyz=quat_from_euler(float(flat.roll_rad[k]), float(flat.pitch_rad[k]),
                                          float(chi[k, YAW])),
                roll_rad=float(flat.roll_rad[k]),
                pitch_rad=float(flat.pitch_rad[k]),
                body_rates_rad_s=flat.body_rates_rad_s[k].copy(),
                rotor_thrusts_n=flat.rotor_thrusts_n[k].copy(),
            ))
        return out


def chi_from_kinematics(position_enu_m: np.ndarray, vel_enu_m_s: np.ndarray | None = None,
                        yaw_rad: float = 0.0, yaw_rate_rad_s: float = 0.0,
                        acc_enu_m_s2: np.ndarray | None = None,
                        jerk_enu_m_s3: np.ndarray | None = None) -> np.ndarray:
    """χ (14,) from a position (3,) [m] and optional velocity, yaw, yaw rate, acceleration and
    jerk (zero if not given)."""
    chi = np.zeros(N_STATES)
    chi[POS] = np.asarray(position_enu_m, dtype=float)
    if vel_enu_m_s is not None:
        chi[VEL] = np.asarray(vel_enu_m_s, dtype=float)
    if acc_enu_m_s2 is not None:
        chi[ACC] = np.asarray(acc_enu_m_s2, dtype=float)
    if jerk_enu_m_s3 is not None:
        chi[JERK] = np.asarray(jerk_enu_m_s3, dtype=float)
    chi[YAW] = yaw_rad
    chi[YAW_RATE] = yaw_rate_rad_s
    return chi


class _Pattern:
    """A fixed sparsity pattern: COO entries (rows, cols) -> CSC, duplicates summed."""

    def __init__(self, rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int]) -> None:
        rows = np.asarray(rows, dtype=np.int64)
        cols = np.asarray(cols, dtype=np.int64)
        key = cols * shape[0] + rows
        uniq, self.inverse = np.unique(key, return_inverse=True)
        self.nnz = len(uniq)
        self.indices = (uniq % shape[0]).astype(np.int64)
        col_of = uniq // shape[0]
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(col_of, minlength=shape[1]))])
        self.shape = shape

    def data(self, values: np.ndarray) -> np.ndarray:
        """CSC data of the COO values (same order as the entries)."""
        return np.bincount(self.inverse, weights=values, minlength=self.nnz)

    def matrix(self, values: np.ndarray) -> sp.csc_matrix:
        """The CSC matrix of the COO values (explicit zeros kept)."""
        return sp.csc_matrix((self.data(values), self.indices.copy(), self.indptr.copy()),
                             shape=self.shape)


def _upper_pairs(mat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (a <= b) of the nonzero upper triangle of a symmetric matrix."""
    a, b = np.triu_indices(mat.shape[0])
    nz = mat[a, b] != 0.0
    return a[nz], b[nz]


_STATUS_REASONS = {
    "OSQP_PRIMAL_INFEASIBLE": "the QP is infeasible: the corridor, the limits and the boundary "
                              "conditions cannot all hold",
    "OSQP_PRIMAL_INFEASIBLE_INACCURATE": "the QP is (probably) infeasible: the corridor, the "
                                         "limits and the boundary conditions cannot all hold",
    "OSQP_DUAL_INFEASIBLE": "the QP is unbounded (check the weights)",
    "OSQP_DUAL_INFEASIBLE_INACCURATE": "the QP is (probably) unbounded (check the weights)",
    "OSQP_MAX_ITER_REACHED": "OSQP reached its iteration limit",
    "OSQP_TIME_LIMIT_REACHED": "OSQP reached its time limit",
    "OSQP_NON_CVX": "the QP is not convex (check the weights)",
}
_PAUSED = (int(osqp.SolverStatus.OSQP_MAX_ITER_REACHED),
           int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE))
"""OSQP's statuses at the end of a chunk of ``osqp_check_iter`` iterations short of the limit
(inaccurate: the iterate met ten times the tolerances when the chunk ran out), from which the
solve goes on if the iterate fails the check. An inaccurate certificate of infeasibility at a
pause ends the solve as a failure, where one uninterrupted solve would have gone on: OSQP
keeps no iterate after a certificate (it restarts from zeros). Replayed hard solves (1,000
iterations or more) met one at 400 iterations in 190 (office, reckless) and 4 in 66 (hall,
tactical)."""


class TacticalMpc:
    """The MPC of paper III as one OSQP problem, set up on the first :meth:`plan` and updated
    in place afterwards. Not thread-safe; one instance per vehicle."""

    def __init__(self, params: TrajectoryParams, vehicle: VehicleParams) -> None:
        self.params = params
        self.vehicle = vehicle
        self.model = LinearModel.from_params(params)
        self.discrete = self.model.discretize(params.dt_s)
        self.n_steps = params.horizon_steps
        self._lift_phi, self._lift_gamma = self.discrete.lifted(self.n_steps)
        self.normals = corridor_normals(params.corridor_directions)
        self.nominal_speed_m_s = params.waypoint_spacing_m / (params.steps_per_stride
                                                              * params.dt_s)
        self.lag_window_steps = max(1, round(params.tracking_lag_window_s / params.dt_s))
        """k of the lag-aware collision rows (``tracking_lag_window_s`` in steps)."""
        self._solver: osqp.OSQP | None = None
        self._prev: MpcSolution | None = None
        self._prev_y: np.ndarray | None = None
        self._older: tuple[float, np.ndarray, np.ndarray] | None = None  # (t0, λ, y) before
        self._held: np.ndarray | None = None
        self._corridor_cache: dict[int, list[tuple[float, Corridor]]] = {}
        self._clock: PathClock | None = None
        self._cache_key: tuple[int, int, object] | None = None
        self._cache_refs: tuple[object, object] | None = None  # keeps the keyed ids alive
        self._last_qp: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # q, l, u
        self._p_data: np.ndarray | None = None  # CSC data of P with the held weights
        self._p_matrix: sp.csc_matrix | None = None  # P built from it, on demand
        self._rho: float | None = None  # ρ OSQP is at (None: unknown, OSQP adapted it)
        self._rho_next: float | None = None  # ρ the next solve should start with
        self._log_rho: float | None = None  # running mean of log(_RHO_GAIN x ρ estimate)
        self.n_weight_updates = 0
        """Solves that handed new weights to OSQP (and refactored)."""
        self.n_solves = 0
        """Solves attempted."""
        self.n_corridor_retries = 0
        """Solves retried with the corridors of a slower clock (``corridor_lag``)."""
        self.n_paused_iterates = 0
        """QP solves whose iterate was taken at a pause (``osqp_check_iter``), before OSQP
        had converged or reached its limit."""
        self._solver_max_iter = 0  # the iteration limit OSQP's settings hold
        self.last_osqp_s: float | None = None
        """OSQP's own run time [s] (setup or update, and solve, as OSQP reports it) of the
        last :meth:`plan`'s solves; None if it posed no QP."""
        self._build_structure()

    # ----------------------------------------------------------------------------------------
    # Structure (built once)
    # ----------------------------------------------------------------------------------------

    def _build_structure(self) -> None:
        p = self.params
        n_steps = self.n_steps
        self.n_vars = _NZ * n_steps + N_STATES
        self.n_corr_rows = len(self.normals)
        self.n_env_rows = _N_ENV if p.envelope_constraints else 0
        self.rows_per_step = (2 * N_STATES + self.n_corr_rows + self.n_env_rows + _N_SPEED
                              + 1)
        self.n_rows = N_STATES + n_steps * self.rows_per_step

        self._r_r = np.asarray(p.weight_r, dtype=float).reshape(3, 3)
        self._r_rl = np.asarray(p.weight_r_lambda, dtype=float).reshape(3, 4)
        self._r_l = np.asarray(p.weight_lambda, dtype=float).reshape(4, 4)
        self._r_f = np.asarray(p.weight_final_r, dtype=float).reshape(3, 3)
        self._q_r = np.asarray(p.linear_r, dtype=float)
        self._q_l = np.asarray(p.linear_lambda, dtype=float)

        # --- P (upper triangle) ------------------------------------------------------------
        self._rr_a, self._rr_b = _upper_pairs(self._r_r + self._r_f)
        self._ll_a, self._ll_b = _upper_pairs(self._r_l)
        self._rl_a, self._rl_b = np.nonzero(self._r_rl)
        steps = np.arange(n_steps)
        base_x = _NZ * steps
        base_u = base_x + N_STATES
        rows = [
            (base_x[:, None] + self._rr_a[None, :]).ravel(),
            (base_x[:, None] + self._rl_a[None, :]).ravel(),
            (base_u[:, None] + self._ll_a[None, :]).ravel(),
            _NZ * np.arange(n_steps + 1) + YAW,
        ]
        cols = [
            (base_x[:, None] + self._rr_b[None, :]).ravel(),
            (base_u[:, None] + self._rl_b[None, :]).ravel(),
            (base_u[:, None] + self._ll_b[None, :]).ravel(),
            _NZ * np.arange(n_steps + 1) + YAW,
        ]
        self._p_pattern = _Pattern(np.concatenate(rows), np.concatenate(cols),
                                   (self.n_vars, self.n_vars))

        # Mayer (21) at the end of strides 0..ν_s-2 (steps n_t, 2 n_t, ...), discounted as the
        # stride that ends there; the last stride's Mayer term is at step N (yaw only).
        n_t = p.steps_per_stride
        self._stride_of_step = np.minimum(steps // n_t, p.path_stride - 1)
        self._disc = p.discount ** self._stride_of_step
        mayer = (steps % n_t == 0) & (steps > 0)
        self._mayer_stride = np.where(mayer, steps // n_t - 1, -1)
        self._mayer_disc = np.where(mayer, p.discount ** np.maximum(self._mayer_stride, 0), 0.0)

        # --- A (constant) ------------------------------------------------------------------
        a_d, b_d = self.discrete.a, self.discrete.b
        tol = 1e-14 * max(1.0, float(np.max(np.abs(a_d))), float(np.max(np.abs(b_d))))
        a_nz = np.argwhere(np.abs(a_d) > tol)
        b_nz = np.argwhere(np.abs(b_d) > tol)
        ent_r: list[np.ndarray] = []
        ent_c: list[np.ndarray] = []
        ent_v: list[np.ndarray] = []

        def add(r: np.ndarray, c: np.ndarray, v: np.ndarray) -> None:
            ent_r.append(np.asarray(r, dtype=np.int64).ravel())
            ent_c.append(np.asarray(c, dtype=np.int64).ravel())
            ent_v.append(np.asarray(v, dtype=float).ravel())

        eye = np.arange(N_STATES)
        add(eye, eye, np.ones(N_STATES))
        row0 = N_STATES + self.rows_per_step * steps  # first row of step j = 1..N
        xj = _NZ * (steps + 1)  # χ_j, j = 1..N
        xprev = _NZ * steps  # χ_{j-1}
        uprev = xprev + N_STATES  # λ_{j-1}
        add(row0[:, None] + eye, xj[:, None] + eye, np.ones((n_steps, N_STATES)))
        add(row0[:, None] + a_nz[:, 0], xprev[:, None] + a_nz[:, 1],
            np.tile(-a_d[a_nz[:, 0], a_nz[:, 1]], (n_steps, 1)))
        add(row0[:, None] + b_nz[:, 0], uprev[:, None] + b_nz[:, 1],
            np.tile(-b_d[b_nz[:, 0], b_nz[:, 1]], (n_steps, 1)))
        add(row0[:, None] + N_STATES + eye, xj[:, None] + eye, np.ones((n_steps, N_STATES)))
        kk, cc = np.meshgrid(np.arange(self.n_corr_rows), np.arange(3), indexing="ij")
        corr_rows = row0[:, None, None] + 2 * N_STATES + kk[None]
        corr_cols = xj[:, None, None] + cc[None]
        nonzero = np.broadcast_to(self.normals != 0.0, corr_rows.shape)
        add(corr_rows[nonzero], corr_cols[nonzero],
            np.broadcast_to(self.normals, corr_rows.shape)[nonzero])
        if p.tracking_lag_s > 0.0:
            # n·(r_j + τ (ṙ_{j-k} - ṙ_j)): -τ n on χ_j's velocity, +τ n on χ_{j-k}'s
            # (χ_0's, the initial state, while j < k)
            lag_n = p.tracking_lag_s * np.broadcast_to(self.normals, corr_rows.shape)
            back = _NZ * np.maximum(steps + 1 - self.lag_window_steps, 0)
            add(corr_rows[nonzero], (corr_cols + VEL.start)[nonzero], -lag_n[nonzero])
            add(corr_rows[nonzero],
                (back[:, None, None] + VEL.start + cc[None])[nonzero], lag_n[nonzero])
        if self.n_env_rows:
            beta = min(self.vehicle.max_roll_rad, self.vehicle.max_pitch_rad)
            k = math.cos(math.pi / 8) * math.tan(beta)
            ang = np.arange(_N_ENV) * (math.pi / 4)
            coef = np.stack([np.cos(ang), np.sin(ang), np.full(_N_ENV, -k)], axis=1)
            coef[np.abs(coef) < 1e-15] = 0.0
            self._env_coef = coef
            self._env_rhs = k * GRAVITY_M_S2
            kk, cc = np.meshgrid(np.arange(_N_ENV), np.arange(3), indexing="ij")
            env_rows = row0[:, None, None] + 2 * N_STATES + self.n_corr_rows + kk[None]
            env_cols = xj[:, None, None] + ACC.start + cc[None]
            nonzero = np.broadcast_to(coef != 0.0, env_rows.shape)
            add(env_rows[nonzero], env_cols[nonzero],
                np.broadcast_to(coef, env_rows.shape)[nonzero])
        # horizontal speed: -v_max <= c_i·ṙ_h <= v_max along the two diagonals; with the
        # per-component box (the faces along the axes) an octagon about the circle
        coef = np.array([[1.0, 1.0], [1.0, -1.0]]) / math.sqrt(2.0)
        self._speed_coef = coef
        kk, cc = np.meshgrid(np.arange(_N_SPEED), np.arange(2), indexing="ij")
        first_spd = 2 * N_STATES + self.n_corr_rows + self.n_env_rows
        spd_rows = row0[:, None, None] + first_spd + kk[None]
        spd_cols = xj[:, None, None] + VEL.start + cc[None]
        nonzero = np.broadcast_to(coef != 0.0, spd_rows.shape)
        add(spd_rows[nonzero], spd_cols[nonzero], np.broadcast_to(coef, spd_rows.shape)[nonzero])
        # yaw acceleration of step j - 1: ψ̈ = A_ψ,0 ψ + A_ψ,1 ψ̇ + B_ψ λ (the last row)
        yaw_row = row0 + self.rows_per_step - 1
        coef = self.model.feedback[3]
        for col in (YAW, YAW_RATE):
            add(yaw_row, xprev + col, np.full(n_steps, coef[col]))
        b_psi = self.model.input_matrix[3]
        for col_u in np.flatnonzero(b_psi):
            add(yaw_row, uprev + col_u, np.full(n_steps, b_psi[col_u]))
        a_pattern = _Pattern(np.concatenate(ent_r), np.concatenate(ent_c),
                             (self.n_rows, self.n_vars))
        self._a_matrix = a_pattern.matrix(np.concatenate(ent_v))

        # post-solve tolerance of each row
        self._row_tol = np.full(self.n_rows, _ROW_TOL)
        last_box = N_STATES + (n_steps - 1) * self.rows_per_step + N_STATES
        self._row_tol[last_box + POS.start : last_box + ACC.stop] = _TERMINAL_TOL
        # acceleration-z bounds from the thrust envelope
        a_lo, a_hi = -p.max_accel_m_s2, p.max_accel_m_s2
        if p.envelope_constraints:
            veh = self.vehicle
            beta = min(veh.max_roll_rad, veh.max_pitch_rad)
            span = veh.thrust_max_n - veh.thrust_min_n
            t_lo = 4.0 * (veh.thrust_min_n + p.thrust_margin_fraction * span)
            t_hi = 4.0 * (veh.thrust_max_n - p.thrust_margin_fraction * span) * math.cos(beta)
            a_lo = max(a_lo, t_lo / veh.mass_kg - GRAVITY_M_S2)
            a_hi = min(a_hi, t_hi / veh.mass_kg - GRAVITY_M_S2)
        self._acc_z_bounds = (a_lo, a_hi)

    # ----------------------------------------------------------------------------------------
    # Solving
    # ----------------------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget the previous solution (no warm start, g = 1 on the next solve)."""
        self._prev = None
        self._prev_y = None
        self._older = None

    def warm_state(self) -> tuple[Any, ...]:
        """What the next solve starts from (the previous solutions and duals), for
        :meth:`restore_warm` after a failed solve (which :meth:`reset` the solver)."""
        return self._prev, self._prev_y, self._older

    def restore_warm(self, state: tuple[Any, ...]) -> None:
        """Start the next solve from ``state`` (:meth:`warm_state`)."""
        self._prev, self._prev_y, self._older = state

    @property
    def last_qp(self) -> tuple[sp.csc_matrix, np.ndarray, sp.csc_matrix, np.ndarray,
                               np.ndarray] | None:
        """(P, q, A, l, u) of the last solve, exactly as OSQP saw it (for benchmarks; P is
        built on first access, not every solve)."""
        if self._last_qp is None:
            return None
        q, lo, hi = self._last_qp
        return self._p_csc(), q, self._a_matrix, lo, hi

    def _p_csc(self) -> sp.csc_matrix:
        """P (upper triangle) with the held weights, built once per weight push."""
        assert self._p_data is not None
        if self._p_matrix is None:
            pat = self._p_pattern
            self._p_matrix = sp.csc_matrix((self._p_data, pat.indices.copy(),
                                            pat.indptr.copy()), shape=pat.shape)
        return self._p_matrix

    def _rho_needs_update(self) -> bool:
        target = self._rho_next
        if target is None:
            return False
        current = self._rho
        return current is None or max(target / current, current / target) > _RHO_TOLERANCE

    def _carry_rho(self) -> None:
        """Start the solve with the carried ρ (see ``_RHO_GAIN``) if it is more than
        ``_RHO_TOLERANCE`` away from the current one or OSQP has moved the current one itself
        (each change refactors the KKT matrix; OSQP counts it in its update time)."""
        if self._solver is not None and self._rho_needs_update():
            assert self._rho_next is not None
            self._solver.update_settings(rho=self._rho_next)
            self._rho = self._rho_next

    def osqp_settings(self) -> dict[str, object]:
        """The OSQP settings the MPC uses, for its own solver and for any fresh setup of the
        same QP (benchmarks): termination checked every 5 iterations (a check costs about as
        much as an iteration here, and a warm start stops early), no polishing, relaxation
        α = 1.4 instead of OSQP's 1.6 (``tacflight bench mpc``, office tour, 2,841 solves:
        warm solves a median 10 iterations, mean 17.3, against 15 and 20.5 at 1.6; warehouse
        mean 15.6 against 17.8; a fresh setup takes 55 either way). ρ is OSQP's default at
        setup; :meth:`plan` then carries it from solve to solve, and adapts it every
        ``OSQP_RHO_INTERVAL`` iterations (stated: ``osqp_check_iter`` pauses at multiples of
        it)."""
        return {
            "eps_abs": self.params.osqp_eps_abs,
            "eps_rel": self.params.osqp_eps_rel,
            "eps_prim_inf": _EPS_PRIM_INF,
            "max_iter": self.params.osqp_max_iter,
            "check_termination": 5,
            "alpha": 1.4,
            "adaptive_rho_interval": OSQP_RHO_INTERVAL,
            "polishing": False,
            "verbose": False,
            "warm_starting": True,
        }

    def clock_for(self, path: WaypointPath) -> PathClock:
        """The path's speed profile and time parametrization (kept for the last path)."""
        if self._clock is None or self._clock.path is not path:
            p = self.params
            self._clock = PathClock(path, self.nominal_speed_m_s, p.path_accel_m_s2,
                                    p.corner_speed_fraction_min,
                                    _CLOCK_DESCENT_FRACTION * p.max_descent_speed_m_s)
        return self._clock

    def corridor_for_segment(self, path: WaypointPath, index: int,
                             obstacles: ObstacleQuery) -> list[tuple[float, Corridor]]:
        """The corridors (17) of path segment ``index``: a list of (arc length where the piece
        starts [m], its corridor), normally one piece; a segment that an obstacle point's
        position defeats the fixed normals for (see :mod:`tacflight.trajectory.corridor`) is
        split in halves, up to 16 pieces. Cached while the path object, the obstacle object and
        its ``version``, if any, stay the same. Raises ``CorridorError`` if even 16 pieces fail.
        """
        key = (id(path), id(obstacles), getattr(obstacles, "version", None))
        if key != self._cache_key:
            self._corridor_cache = {}
            self._cache_key = key
            self._cache_refs = (path, obstacles)
        cached = self._corridor_cache.get(index)
        if cached is not None:
            return cached
        p = self.params
        a, b = path.segment(index)
        s_a = float(path.cum_m[index]) if path.n_segments else 0.0
        length = float(np.linalg.norm(b - a))
        error: CorridorError | None = None
        for n_pieces in (1, 2, 4, 8, 16):
            try:
                pieces = []
                for k in range(n_pieces):
                    pa = a + (b - a) * (k / n_pieces)
                    pb = a + (b - a) * ((k + 1) / n_pieces)
                    lo, hi = corridor_query_box(pa, pb, p.corridor_half_width_m,
                                                p.collision_radius_m)
                    pts = np.asarray(obstacles.obstacle_points_in_box(lo, hi), dtype=float)
                    pieces.append((s_a + length * k / n_pieces,
                                   build_corridor(pa, pb, pts, self.normals,
                                                  p.collision_radius_m,
                                                  p.corridor_half_width_m)))
                self._corridor_cache[index] = pieces
                return pieces
            except CorridorError as exc:
                error = exc
        assert error is not None
        raise error

    def plan(self, t_s: float, chi0: np.ndarray, path: WaypointPath, progress_m: float,
             obstacles: ObstacleQuery, limit_m: float | None = None,
             max_iter: int | None = None, corridor_lag: float | None = None) -> MpcSolution:
        """Solve the MPC from state ``chi0`` at time ``t_s`` [s] along ``path``.

        ``chi0``: (14,) χ world ENU (r, ṙ, r̈, r⁽³⁾, ψ, ψ̇). ``progress_m``: s >= 0, the arc
        length along ``path`` the vehicle is due at now [m] (see
        :mod:`tacflight.trajectory.reference`; :class:`PathFollower` keeps this clock).
        ``obstacles``: the map (a :class:`tacflight.mapping.VoxelMap` or any
        :class:`ObstacleQuery`). ``limit_m``: the path counts as ending at this arc length
        (addition: the guidance stops short of unseen space), so a horizon that reaches it
        ends there at rest, as at the path's end. ``max_iter``: OSQP's iteration limit for
        this solve only (default ``osqp_max_iter``). ``corridor_lag``: that of the retry with
        the corridors of a slower clock, for this solve only (default ``corridor_lag``; 0: no
        retry). Raises :class:`MpcInfeasible` when no trajectory is found, ``ValueError`` for
        malformed input.
        """
        self.last_osqp_s = None
        lag = self.params.corridor_lag if corridor_lag is None else float(corridor_lag)
        if not (math.isfinite(lag) and lag >= 0.0):
            raise ValueError(f"corridor_lag must be a finite number >= 0, got {corridor_lag!r}")
        p = self.params
        n_steps, nu_s = self.n_steps, p.path_stride
        chi0 = np.asarray(chi0, dtype=float)
        if chi0.shape != (N_STATES,) or not np.all(np.isfinite(chi0)):
            raise ValueError(f"chi0 must be 14 finite numbers, got shape {chi0.shape}")
        if not (math.isfinite(progress_m) and progress_m >= 0):
            raise ValueError(f"progress_m must be a finite number >= 0, got {progress_m!r}")
        self.n_solves += 1
        end_m = path.length_m
        if limit_m is not None:
            if not math.isfinite(limit_m):
                raise ValueError(f"limit_m must be a finite number, got {limit_m!r}")
            end_m = min(max(float(limit_m), 0.0), end_m)
        s0 = min(float(progress_m), end_m)
        clock = self.clock_for(path)
        tau0 = float(clock.time_at(s0))
        stride_s = p.steps_per_stride * p.dt_s

        # --- the waypoints, yaw target, origin ----------------------------------------------
        s_way = np.minimum(clock.s_at(tau0 + stride_s * np.arange(-1, nu_s + 2, dtype=float)),
                           end_m)
        waypoints = path.at(s_way[1:-1])  # r̂_k … r̂_{k+ν_s}: (ν_s + 1, 3)
        s_end = float(s_way[-2])
        terminal = waypoints[nu_s]
        at_end = s_end >= end_m - 1e-9
        yaw0 = float(chi0[YAW])
        to_end = terminal[:2] - chi0[0:2]
        if float(np.hypot(*to_end)) > _YAW_TARGET_MIN_M:
            target = math.atan2(to_end[1], to_end[0])
        elif self._prev is not None:
            target = self._prev.yaw_target_rad
        else:
            target = yaw0
        yaw_f = yaw0 + (target - yaw0 + math.pi) % (2.0 * math.pi) - math.pi
        offset = np.zeros(N_STATES)
        offset[POS] = terminal
        offset[YAW] = yaw_f
        x0 = chi0 - offset

        # --- map queries: r_O (22), d2 for (24), corridors (17) ---------------------------
        r_obs = np.asarray(obstacles.nearest_obstacle_point(waypoints[:nu_s]), dtype=float)
        alpha = np.zeros(nu_s)
        for m in range(nu_s):
            # On a path to rest on (home), a stride that starts at the end is not drawn to
            # cover (addition: with the pull the receding horizon settles between the end and
            # the pull's target, 0.2-0.5 m from the end, and the vehicle landed that far from
            # home; on exploration paths the pull stays: at rest there, without it, tactical's
            # mean distance from O rose 0.02-0.10 m on 11 of 11 soak missions).
            if np.all(np.isfinite(r_obs[m])) and not (
                    path.rest_on_end and s_way[m + 1] >= end_m - 1e-9):
                alpha[m] = (1.0 - p.coast_blend) * f_sat(
                    p.coast_saturation_1_m * (waypoints[m] - r_obs[m]))
        r_obs = np.where(np.isfinite(r_obs), r_obs, 0.0)
        standoff = p.coast_standoff_m
        if standoff > 0:
            away = waypoints[:nu_s] - r_obs
            dist = np.linalg.norm(away, axis=1)
            ok = dist > 1e-9
            r_obs[ok] += (np.minimum(standoff, dist[ok]) / dist[ok])[:, None] * away[ok]
        c_m = alpha + p.coast_blend
        target_m = (alpha[:, None] * r_obs + p.coast_blend * waypoints[1:]) / c_m[:, None]
        dist_end = float(np.asarray(obstacles.obstacle_distance(terminal[None, :]))[0])
        following = None if s_way[-1] <= s_end + 1e-9 else path.at(s_way[-1])
        acc_end = np.zeros(3) if at_end else self._clip_terminal_accel(
            final_acceleration(path.at(s_way[-3]), terminal, following, dist_end, p))

        step_times = p.dt_s * np.arange(1, n_steps + 1)
        s_steps = np.minimum(clock.s_at(tau0 + step_times), end_m)
        corridors, step_corridor = self._step_corridors(path, s_steps, obstacles)

        # --- barrier weights along the previous solution -----------------------------------
        shift = self._shift_steps(t_s)
        w_inv = np.ones(n_steps)
        if shift is not None and self._prev is not None:
            g = barrier(self._prev.flat, self.vehicle)
            g_j = g[np.minimum(np.arange(n_steps) + shift, n_steps)]
            w_inv = np.where(g_j > 0.0, 1.0 / np.maximum(g_j, 1e-300), p.barrier_weight_max)
            w_inv = np.minimum(w_inv, p.barrier_weight_max)

        # --- weights: hand them to OSQP only when they moved -------------------------------
        c = c_m[self._stride_of_step]
        w = self._disc * w_inv
        weights = np.stack([w * c * c, w * c, w])  # (3, N): r-r, r-λ, λ-λ
        push = self._held is None or p.weight_update_tolerance == 0.0 or bool(np.any(
            np.abs(weights - self._held) > p.weight_update_tolerance * np.abs(self._held)))
        if push or self._solver is None:
            self._held = weights
            self._p_data = self._p_pattern.data(self._p_values(weights))
            self._p_matrix = None
        held = self._held
        assert held is not None and self._p_data is not None
        q = self._q_vector(held, target_m - terminal, waypoints - terminal, c)
        lo_b, hi_b = self._bounds(x0, corridors, step_corridor, terminal, acc_end, at_end)

        warm = False
        x_ws = y_ws = None
        if self._prev is not None and self._prev_y is not None:
            x_ws, y_ws = self._warm_start(x0, float(t_s))
            warm = True

        push = push or self._solver is None
        if push:
            self.n_weight_updates += 1
        res, rho_used, checked, n_iter = self._solve_qp(q, lo_b, hi_b, push, x_ws, y_ws, x0,
                                                        max_iter)
        corridors_lagged = False
        if isinstance(checked, MpcInfeasible) and lag > 0.0:
            # The steps' corridors follow the path's clock; a vehicle that cannot keep up
            # with it (from a hover, 0.14 m beside a door's corridor due 0.5 s ahead) finds
            # the next corridor out of its reach. Retry with the corridors of a slower clock:
            # every one of them is clear of obstacles, so any assignment is as safe.
            s_lag = np.minimum(clock.s_at(tau0 + step_times / (1.0 + lag)), end_m)
            lagged, lag_step = self._step_corridors(path, s_lag, obstacles)
            lo_l, hi_l = self._bounds(x0, lagged, lag_step, terminal, acc_end, at_end)
            if not (np.array_equal(lo_l, lo_b) and np.array_equal(hi_l, hi_b)):
                self.n_corridor_retries += 1
                retry, rho_retry, checked_retry, iter_retry = self._solve_qp(
                    q, lo_l, hi_l, False, x_ws, y_ws, x0, max_iter)
                if not isinstance(checked_retry, MpcInfeasible):
                    res, rho_used, checked, n_iter = retry, rho_retry, checked_retry, iter_retry
                    corridors, step_corridor, lo_b, hi_b = lagged, lag_step, lo_l, hi_l
                    corridors_lagged = True
        self._last_qp = (q, lo_b, hi_b)
        if isinstance(checked, MpcInfeasible):
            self.reset()
            raise checked
        lam, local, worst = checked
        info = res.info
        setup_time = float(getattr(info, "setup_time", 0.0))
        update_time = float(getattr(info, "update_time", 0.0))
        status_name = osqp.SolverStatus(int(info.status_val)).name

        lam_ext = np.vstack([lam, lam[-1:]])
        snap, yaw_acc = self.model.highest_derivatives(local, lam_ext)
        states = local + offset
        try:
            flat = recover(states[:, ACC], states[:, JERK], snap, states[:, YAW],
                           states[:, YAW_RATE], yaw_acc, self.vehicle)
        except ValueError as exc:
            self.reset()
            raise MpcInfeasible(f"the trajectory cannot be flown: {exc}") from None
        limits = check_limits(flat, self.vehicle)
        solution = MpcSolution(
            t0_s=float(t_s), dt_s=p.dt_s, states=states, inputs=lam, snap_m_s4=snap,
            yaw_accel_rad_s2=yaw_acc, flat=flat, limits=limits, corridors=tuple(corridors),
            step_corridor=step_corridor, progress_m=s0, terminal_point_m=terminal.copy(),
            terminal_accel_m_s2=acc_end, yaw_target_rad=float(yaw_f), barrier_weights=w_inv,
            offset=offset,
            info=SolveInfo(status_name, n_iter, setup_time, update_time,
                           float(info.solve_time), warm, worst, bool(push), rho_used),
            model=self.model, vehicle=self.vehicle, corridors_lagged=corridors_lagged,
        )
        if self._prev is not None and self._prev_y is not None:
            self._older = (self._prev.t0_s, self._prev.inputs, self._prev_y)
        self._prev = solution
        self._prev_y = np.asarray(res.y, dtype=float).copy()
        estimate = float(getattr(info, "rho_estimate", math.nan))
        if math.isfinite(estimate) and estimate > 0.0:
            log_est = math.log(_RHO_GAIN * estimate)
            self._log_rho = log_est if self._log_rho is None else (
                (1.0 - _RHO_SMOOTHING) * self._log_rho + _RHO_SMOOTHING * log_est)
            self._rho_next = min(max(math.exp(self._log_rho), _RHO_MIN), _RHO_MAX)
        return solution

    # ----------------------------------------------------------------------------------------
    # Pieces of a solve
    # ----------------------------------------------------------------------------------------

    def _simulate(self, x0: np.ndarray, lam: np.ndarray) -> np.ndarray:
        """States (N + 1, 14) of (13) from ``x0`` (14,) under ``lam`` (N, 4), in the solve's
        coordinates (:meth:`~tacflight.trajectory.model.DiscreteModel.lifted`, built once)."""
        return (self._lift_phi @ x0 + self._lift_gamma @ np.ravel(lam)).reshape(
            self.n_steps + 1, N_STATES)

    def _shift_steps(self, t_s: float) -> int | None:
        """Whole steps since the previous solve, or None if it cannot seed this one."""
        if self._prev is None:
            return None
        rel = (float(t_s) - self._prev.t0_s) / self.params.dt_s
        s = round(rel)
        if abs(rel - s) > 1e-6 or s < 0 or s >= self.n_steps:
            return None
        return int(s)

    def _clip_terminal_accel(self, acc: np.ndarray) -> np.ndarray:
        """Scale the final acceleration (24) into the boxes and the envelope (μ17 <= the box
        is checked at load; the thrust envelope may be tighter)."""
        p = self.params
        a = np.asarray(acc, dtype=float).copy()
        a_lo, a_hi = self._acc_z_bounds
        scale = 1.0
        for axis in range(2):
            if abs(a[axis]) > p.max_accel_m_s2:
                scale = min(scale, p.max_accel_m_s2 / abs(a[axis]))
        if a[2] > a_hi > 0:
            scale = min(scale, a_hi / a[2])
        if a[2] < a_lo < 0:
            scale = min(scale, a_lo / a[2])
        a *= scale
        if self.n_env_rows:
            for _ in range(60):
                if np.all(self._env_coef @ a <= self._env_rhs):
                    break
                a *= 0.9
        return a

    def _p_values(self, held: np.ndarray) -> np.ndarray:
        """P values (the pattern's COO order) of (19)-(21) with the weights ``held`` (3, N)."""
        p = self.params
        w_rr, w_rl, w_ll = held
        rr = (2.0 * w_rr[:, None, None] * self._r_r[None]
              + 2.0 * self._mayer_disc[:, None, None] * self._r_f[None])
        rl = 2.0 * w_rl[:, None, None] * self._r_rl[None]
        ll = 2.0 * w_ll[:, None, None] * self._r_l[None]
        psi = np.empty(self.n_steps + 1)
        psi[: self.n_steps] = 2.0 * p.weight_yaw * (self._disc + self._mayer_disc)
        psi[self.n_steps] = 2.0 * p.weight_yaw * p.discount ** (p.path_stride - 1)
        return np.concatenate([
            rr[:, self._rr_a, self._rr_b].ravel(),
            rl[:, self._rl_a, self._rl_b].ravel(),
            ll[:, self._ll_a, self._ll_b].ravel(),
            psi,
        ])

    def _q_vector(self, held: np.ndarray, target_loc: np.ndarray, waypoints_loc: np.ndarray,
                  c: np.ndarray) -> np.ndarray:
        """q of (19)-(21): the Lagrangian's weights ``held`` (3, N) about the stride targets
        r*_m (``target_loc`` (ν_s, 3), local), the Mayer terms about the stride ends
        (``waypoints_loc`` (ν_s + 1, 3), local), the linear terms q̃_r (on r̃ = c (r - r*)) and
        q̃_λ."""
        w_rr, w_rl, _ = held
        m = self._stride_of_step
        tgt = target_loc[m]  # (N, 3)
        q = np.zeros(self.n_vars)
        qz = q[: _NZ * self.n_steps].reshape(self.n_steps, _NZ)
        q_r = -2.0 * w_rr[:, None] * (tgt @ self._r_r.T)
        q_r += (self._disc * c)[:, None] * self._q_r[None, :]
        mayer_tgt = waypoints_loc[np.clip(self._mayer_stride + 1, 1, self.params.path_stride)]
        q_r -= 2.0 * self._mayer_disc[:, None] * (mayer_tgt @ self._r_f.T)
        qz[:, POS] = q_r
        qz[:, N_STATES:] = (-2.0 * w_rl[:, None] * (tgt @ self._r_rl)
                            + self._disc[:, None] * self._q_l[None, :])
        return q

    def _step_corridors(self, path: WaypointPath, s_steps: np.ndarray,
                        obstacles: ObstacleQuery) -> tuple[list[Corridor], np.ndarray]:
        """The corridors in use and the one of each step (N,), for steps due at arc lengths
        ``s_steps`` (N,) [m]: each gets its segment's corridor piece holding that arc length."""
        seg_of_step = path.segment_index(s_steps)
        corridors: list[Corridor] = []
        step_corridor = np.empty(len(s_steps), dtype=int)
        try:
            for i in np.unique(seg_of_step):
                pieces = self.corridor_for_segment(path, int(i), obstacles)
                starts = np.array([start for start, _ in pieces])
                mine = seg_of_step == i
                piece = np.clip(np.searchsorted(starts, s_steps[mine], side="right") - 1, 0,
                                len(pieces) - 1)
                used = np.unique(piece)
                step_corridor[mine] = len(corridors) + np.searchsorted(used, piece)
                corridors.extend(pieces[k][1] for k in used)
        except CorridorError as exc:
            self.reset()
            raise MpcInfeasible(f"no collision corridor: {exc}") from None
        return corridors, step_corridor

    def _solve_qp(self, q: np.ndarray, lo_b: np.ndarray, hi_b: np.ndarray, push: bool,
                  x_ws: np.ndarray | None, y_ws: np.ndarray | None, x0: np.ndarray,
                  max_iter: int | None = None
                  ) -> tuple[Any, float, tuple[np.ndarray, np.ndarray, float] | MpcInfeasible,
                             int]:
        """One OSQP solve with this q, l, u (and the held weights if ``push``), warm-started
        from (``x_ws``, ``y_ws``) or from zeros, with OSQP's iteration limit ``max_iter`` for
        this solve (None: ``osqp_max_iter``), its result checked (:meth:`_check`, from the
        initial state ``x0``): OSQP's last result, the ρ it started with (NaN if unknown),
        the check's outcome, and the ADMM iterations in all.

        With ``osqp_check_iter`` > 0, OSQP runs that many iterations at a time: a pause that
        has not converged is checked, and flown if it passes; otherwise OSQP goes on from its
        iterate (it keeps x, z, y between calls and warm starting is on, so the pauses, at
        multiples of its ρ adaptation interval, give the iterates of one uninterrupted solve)
        until it stops on its own or reaches the limit."""
        limit = self.params.osqp_max_iter if max_iter is None else int(max_iter)
        every = self.params.osqp_check_iter
        chunk = limit if every <= 0 else min(every, limit)
        if self._solver is None:
            self._solver = osqp.OSQP()
            self._solver.setup(self._p_csc(), q, self._a_matrix, lo_b, hi_b,
                               **self.osqp_settings())
            self._rho = float(self._solver.settings.rho)
            self._solver_max_iter = self.params.osqp_max_iter
        else:
            self._carry_rho()
            if push:
                self._solver.update(q=q, l=lo_b, u=hi_b, Px=self._p_data)
            else:
                self._solver.update(q=q, l=lo_b, u=hi_b)
        if x_ws is not None and y_ws is not None:
            self._solver.warm_start(x=x_ws, y=y_ws)
        else:
            self._solver.warm_start(x=np.zeros(self.n_vars), y=np.zeros(self.n_rows))
        rho_used = math.nan if self._rho is None else self._rho
        n_iter = 0
        while True:
            if chunk != self._solver_max_iter:
                self._solver.update_settings(max_iter=chunk)
                self._solver_max_iter = chunk
            res = self._solver.solve(raise_error=False)
            n_iter += int(res.info.iter)
            self.last_osqp_s = ((self.last_osqp_s or 0.0)
                                + float(getattr(res.info, "run_time", 0.0)))
            if int(getattr(res.info, "rho_updates", 0)) > 0:
                self._rho = None  # OSQP moved ρ itself, to a value it does not report
            checked = self._check(res, x0, lo_b, hi_b)
            paused = n_iter < limit and int(res.info.status_val) in _PAUSED
            if not isinstance(checked, MpcInfeasible):
                self.n_paused_iterates += int(paused)
                return res, rho_used, checked, n_iter
            if not paused:
                return res, rho_used, checked, n_iter
            chunk = min(every, limit - n_iter)

    def _check(self, res: Any, x0: np.ndarray, lo_b: np.ndarray, hi_b: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, float] | MpcInfeasible:
        """OSQP's result re-simulated through (13) and checked against every row: (λ (N, 4),
        the states (N + 1, 14) relative to the offset, the largest row violation), or the
        :class:`MpcInfeasible` saying why it cannot be used."""
        n_steps = self.n_steps
        status_val = int(res.info.status_val)
        status_name = osqp.SolverStatus(status_val).name
        z = np.asarray(res.x, dtype=float)
        # At the iteration limit the last iterate is often a good trajectory that OSQP's own
        # (tight) tolerances did not certify yet: it goes through the same check below, which
        # re-simulates it exactly, and is used only if every constraint holds.
        last_iterate = (status_val == int(osqp.SolverStatus.OSQP_MAX_ITER_REACHED)
                        and z.shape == (self.n_vars,) and bool(np.all(np.isfinite(z))))
        if status_val not in (int(osqp.SolverStatus.OSQP_SOLVED),
                              int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE)) and \
                not last_iterate:
            reason = _STATUS_REASONS.get(status_name, f"OSQP failed ({status_name})")
            return MpcInfeasible(reason, status_name)
        lam = z[: _NZ * n_steps].reshape(n_steps, _NZ)[:, N_STATES:]
        local = self._simulate(x0, lam)
        z_sim = np.concatenate([np.hstack([local[:-1], lam]).ravel(), local[-1]])
        az = self._a_matrix @ z_sim
        viol = np.maximum(np.maximum(lo_b - az, az - hi_b), 0.0)
        worst_row = int(np.argmax(viol / self._row_tol))
        worst = float(viol[worst_row])
        if not math.isfinite(worst) or worst > self._row_tol[worst_row]:
            prefix = (_STATUS_REASONS[status_name] + ", and its last iterate"
                      if last_iterate else "the solution")
            return MpcInfeasible(
                f"{prefix} breaks the constraint {self.describe_row(worst_row)} by "
                f"{worst:.3g} (OSQP status {status_name})", status_name)
        return lam, local, worst

    def _bounds(self, x0: np.ndarray, corridors: list[Corridor], step_corridor: np.ndarray,
                terminal: np.ndarray, acc_end: np.ndarray, at_end: bool
                ) -> tuple[np.ndarray, np.ndarray]:
        """l and u, in the solve's coordinates."""
        p = self.params
        n_steps, n_t = self.n_steps, p.steps_per_stride
        k_rows = self.rows_per_step
        lo = np.empty(self.n_rows)
        hi = np.empty(self.n_rows)
        lo[:N_STATES] = x0
        hi[:N_STATES] = x0
        blk_lo = lo[N_STATES:].reshape(n_steps, k_rows)
        blk_hi = hi[N_STATES:].reshape(n_steps, k_rows)
        blk_lo[:, :N_STATES] = 0.0
        blk_hi[:, :N_STATES] = 0.0
        box_lo = np.empty((n_steps, N_STATES))
        box_hi = np.empty((n_steps, N_STATES))
        box_lo[:, POS], box_hi[:, POS] = -_INF, _INF
        box_lo[:, VEL], box_hi[:, VEL] = -p.max_speed_m_s, p.max_speed_m_s
        box_lo[:, VEL.stop - 1] = -p.max_descent_speed_m_s
        box_lo[:, ACC], box_hi[:, ACC] = -p.max_accel_m_s2, p.max_accel_m_s2
        box_lo[:, ACC.stop - 1], box_hi[:, ACC.stop - 1] = self._acc_z_bounds
        box_lo[:, JERK], box_hi[:, JERK] = -p.max_jerk_m_s3, p.max_jerk_m_s3
        # Turning away from ψ_f at ψ̇_0, the yaw runs on ψ̇_0² / (2 ψ̈_max) before it can stop:
        # the bound is widened past that too (else a turn that the yaw target jumped across
        # makes the problem infeasible until the turn has slowed).
        psi0, rate0 = float(x0[YAW]), float(x0[YAW_RATE])
        psi_stop = psi0 + rate0 * abs(rate0) / (2.0 * p.max_yaw_accel_rad_s2)
        yaw_half = max(p.max_yaw_offset_rad,
                       max(abs(psi0), abs(psi_stop)) + _YAW_WIDEN_RAD)
        box_lo[:, YAW], box_hi[:, YAW] = -yaw_half, yaw_half
        box_lo[:, YAW_RATE], box_hi[:, YAW_RATE] = -p.max_yaw_rate_rad_s, p.max_yaw_rate_rad_s
        first = slice(0, n_t)  # steps 1..n_t: widen to the initial value
        for comp in [*range(VEL.start, JERK.stop), YAW_RATE]:
            box_lo[first, comp] = np.minimum(box_lo[first, comp], x0[comp])
            box_hi[first, comp] = np.maximum(box_hi[first, comp], x0[comp])
        box_lo[-1, POS], box_hi[-1, POS] = 0.0, 0.0
        box_lo[-1, ACC], box_hi[-1, ACC] = acc_end, acc_end
        if at_end:
            box_lo[-1, VEL], box_hi[-1, VEL] = 0.0, 0.0
        blk_lo[:, N_STATES : 2 * N_STATES] = box_lo
        blk_hi[:, N_STATES : 2 * N_STATES] = box_hi
        offsets = np.stack([c.offsets for c in corridors])[step_corridor]  # (N, n_coll)
        c0 = 2 * N_STATES
        blk_lo[:, c0 : c0 + self.n_corr_rows] = -_INF
        corr_hi = offsets - self.normals @ terminal
        tol = p.corridor_start_tolerance_m
        if tol > 0.0:
            # A start just outside a face: over the first stride that face is moved out to
            # it (no farther). With the lag term the row also grows by τ n·ṙ_0 while an
            # outward velocity is braked within the window: that much is the model's.
            n_v0 = self.normals @ x0[VEL]
            at_start = self.normals @ x0[POS] + p.tracking_lag_s * np.maximum(n_v0, 0.0)
            built = corr_hi[first].copy()
            out = (at_start > built) & (at_start <= built + tol)
            corr_hi[first] = np.where(out, at_start, built)
            # A start inside, but nearer a face than it can stop (moving or accelerating
            # toward it): the face is moved out to where the quickest stop takes the vehicle
            # (and _BRAKE_MARGIN_M on), never more than the tolerance past the face as built.
            # Of the office's first 1,108 tactical solves 48 failed without it; slack on the
            # first stride's faces alone made 47 of them feasible (8 were already), from 5 mm
            # to 0.53 m.
            brake = self._brake_rows(x0)
            first_hi = corr_hi[first]
            widen = (brake > first_hi) & (brake <= built + tol)
            corr_hi[first] = np.where(
                widen, np.minimum(brake + _BRAKE_MARGIN_M, built + tol), first_hi)
        blk_hi[:, c0 : c0 + self.n_corr_rows] = corr_hi
        if self.n_env_rows:
            e0 = c0 + self.n_corr_rows
            blk_lo[:, e0 : e0 + _N_ENV] = -_INF
            env_hi = np.full((n_steps, _N_ENV), self._env_rhs)
            env_hi[first] = np.maximum(env_hi[first], self._env_coef @ x0[ACC])
            blk_hi[:, e0 : e0 + _N_ENV] = env_hi
        v0 = c0 + self.n_corr_rows + self.n_env_rows
        spd_hi = np.full((n_steps, _N_SPEED), p.max_speed_m_s)
        spd0 = self._speed_coef @ x0[VEL.start:VEL.start + 2]
        spd_hi[first] = np.maximum(spd_hi[first], spd0)
        blk_lo[:, v0 : v0 + _N_SPEED] = np.minimum(-p.max_speed_m_s, np.where(
            np.arange(n_steps)[:, None] < n_t, spd0[None, :], -p.max_speed_m_s))
        blk_hi[:, v0 : v0 + _N_SPEED] = spd_hi
        blk_lo[:, -1] = -p.max_yaw_accel_rad_s2
        blk_hi[:, -1] = p.max_yaw_accel_rad_s2
        return lo, hi

    def _brake_rows(self, x0: np.ndarray) -> np.ndarray:
        """The first stride's collision-row values n·(r_j + τ (ṙ_{j-k} - ṙ_j)) (n_t, n_coll)
        along the quickest stop of every axis from the initial state ``x0`` (local): the jerk at
        its bound, the acceleration within its box (:func:`_brake_axis`), after half a step
        at the initial jerk. The QP's jerk is a state and its input holds over a step, so it
        starts (and ends) a brake about half a step late: against the best brake of the
        discrete model (13) itself (a linear program over its inputs, 300 random starts
        toward a face), this estimate of the worst row is 0.4 cm under to 5 cm over (median
        1.3 cm over); braking at once, it was up to 24 cm under."""
        p = self.params
        n_t, dt = p.steps_per_stride, p.dt_s
        h = 0.5 * dt
        times = [dt * j - h for j in range(1, n_t + 1)]
        a_lo = (-p.max_accel_m_s2, -p.max_accel_m_s2, self._acc_z_bounds[0])
        a_hi = (p.max_accel_m_s2, p.max_accel_m_s2, self._acc_z_bounds[1])
        pos = np.empty((n_t, 3))  # steps 1 … n_t
        vel = np.empty((n_t + 1, 3))  # steps 0 … n_t
        vel[0] = x0[VEL]
        for axis in range(3):
            v, a, jerk = (float(x0[VEL.start + axis]), float(x0[ACC.start + axis]),
                          float(x0[JERK.start + axis]))
            p_h, v_h, a_h = _const_jerk(0.0, v, a, jerk, h)
            lo, hi = min(a_lo[axis], a_h), max(a_hi[axis], a_h)
            moved, speeds = _brake_axis(v_h, a_h, p.max_jerk_m_s3, lo, hi, times)
            pos[:, axis] = p_h + np.asarray(moved)
            vel[1:, axis] = speeds
        pos += x0[POS]
        back = vel[np.maximum(np.arange(1, n_t + 1) - self.lag_window_steps, 0)]
        return (pos + p.tracking_lag_s * (back - vel[1:])) @ self.normals.T

    def _warm_start(self, x0: np.ndarray, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """The warm start: the previous inputs λ re-simulated through (13) from the new initial
        state ``x0`` (local), and the previous duals; when the last three solves are evenly
        spaced, both extrapolated linearly from the last two solutions.

        λ lives in the frame anchored at the horizon's end waypoint, which recedes with the
        horizon; in that frame consecutive plans are nearly the same, step for step, and change
        smoothly from one solve to the next. Shifting the previous solution by the elapsed
        steps, the textbook choice, describes a plan whose terminal did not recede; measured
        again on 135 office steps (fresh OSQP at ρ = 0.01, iterations to the tolerance): this
        warm start 13 (median), the un-extrapolated one 16, the time-shifted inputs (with the
        change of frame folded into λ, so the physical plan is the same) and these duals 16,
        time-shifted inputs and time-shifted duals (row blocks moved one step, the new last
        block 0) 40: the shifted duals are what loses. Extrapolating the duals as well as λ is
        about neutral in iterations (without it: office 2 % more, warehouse 9 % fewer) but on the
        reckless preset it left fewer solves infeasible (2 against 5 over the office tour).
        """
        prev = self._prev
        assert prev is not None and self._prev_y is not None
        lam, y = prev.inputs, self._prev_y
        older = self._older
        if older is not None:
            gap_now = t_s - prev.t0_s
            gap_before = prev.t0_s - older[0]
            if gap_now > 0 and abs(gap_now - gap_before) <= 1e-6 * max(1.0, abs(gap_now)):
                lam = 2.0 * lam - older[1]
                y = 2.0 * y - older[2]
        chi = self._simulate(x0, lam)
        x = np.concatenate([np.hstack([chi[:-1], lam]).ravel(), chi[-1]])
        return x, np.array(y, dtype=float)

    def describe_row(self, row: int) -> str:
        """A name for constraint row ``row`` of the QP (for error messages)."""
        if row < N_STATES:
            return f"initial state [{row}]"
        step, k = divmod(row - N_STATES, self.rows_per_step)
        step += 1
        names = ["x", "y", "z", "vx", "vy", "vz", "ax", "ay", "az", "jx", "jy", "jz", "yaw",
                 "yaw rate"]
        if k < N_STATES:
            return f"dynamics (13) at step {step} [{names[k]}]"
        if k < 2 * N_STATES:
            return f"bound on {names[k - N_STATES]} at step {step}"
        if k < 2 * N_STATES + self.n_corr_rows:
            return f"collision half-space (17) {k - 2 * N_STATES} at step {step}"
        if k == self.rows_per_step - 1:
            return f"bound on the yaw acceleration at step {step - 1}"
        k_env = k - 2 * N_STATES - self.n_corr_rows
        if k_env < self.n_env_rows:
            return f"tilt envelope row {k_env} at step {step}"
        return f"horizontal speed row {k_env - self.n_env_rows} at step {step}"


def _brake_axis(v0: float, a0: float, jerk: float, a_lo: float, a_hi: float,
                times: list[float]) -> tuple[list[float], list[float]]:
    """Displacement and velocity at ``times`` (>= 0) [s] of the quickest stop of one axis from
    velocity ``v0`` and acceleration ``a0``: the jerk at ±``jerk``, the acceleration within
    [``a_lo``, ``a_hi``] (which hold ``a0``); at rest once the velocity reaches 0.

    Moving forward (v0 > 0, or at rest and accelerating forward), the brake lowers the
    acceleration at -jerk to -A and raises it back at +jerk, so that it reaches 0 as the
    velocity does: along a ramp v(a) = v0 - (a² - a0²) / (2 jerk), and the last ramp takes off
    A² / (2 jerk), so A² = jerk v0 + a0² / 2. If A exceeds the deceleration bound D, the
    acceleration holds at -D in between. If a ramp of the acceleration to 0 alone would
    reverse the velocity, the brake is that ramp, cut where the velocity is 0.
    """
    sign = 1.0 if (v0 > 0.0 or (v0 == 0.0 and a0 > 0.0)) else -1.0
    v, a = sign * v0, sign * a0
    decel = -a_lo if sign > 0 else a_hi
    segments: list[tuple[float, float]] = []  # (duration [s], jerk)
    if v == 0.0 and a == 0.0:
        pass
    elif v + a * abs(a) / (2.0 * jerk) <= 0.0:
        segments.append(((-a - math.sqrt(max(a * a - 2.0 * jerk * v, 0.0))) / jerk, jerk))
    else:
        peak = min(math.sqrt(jerk * v + 0.5 * a * a), decel)
        segments.append(((a + peak) / jerk, -jerk))
        v1 = v - (peak * peak - a * a) / (2.0 * jerk)
        hold = (v1 - peak * peak / (2.0 * jerk)) / peak  # peak > 0: v > 0 or a > 0
        if hold > 0.0:
            segments.append((hold, 0.0))
        segments.append((peak / jerk, jerk))
    starts = []  # (start time, position, velocity, acceleration, duration, jerk)
    t_s, p_s, v_s, a_s = 0.0, 0.0, v, a
    for duration, j in segments:
        duration = max(duration, 0.0)
        starts.append((t_s, p_s, v_s, a_s, duration, j))
        p_s, v_s, a_s = _const_jerk(p_s, v_s, a_s, j, duration)
        t_s += duration
    pos, vel = [], []
    for t in times:
        for t0, p0, v_0, a_0, duration, j in starts:
            if t <= t0 + duration:
                p_t, v_t, _ = _const_jerk(p0, v_0, a_0, j, t - t0)
                pos.append(sign * p_t)
                vel.append(sign * v_t)
                break
        else:
            pos.append(sign * p_s)
            vel.append(0.0)
    return pos, vel


def _const_jerk(p0: float, v0: float, a0: float, jerk: float, dt: float
                ) -> tuple[float, float, float]:
    """Position, velocity and acceleration ``dt`` [s] on from (p0, v0, a0) at constant jerk."""
    return (((jerk * dt / 6.0 + a0 / 2.0) * dt + v0) * dt + p0,
            (jerk * dt / 2.0 + a0) * dt + v0, jerk * dt + a0)


_REANCHOR_LOOKBACK_M = 1.0
"""How far behind the clock [m] the re-anchoring retry (:meth:`PathFollower.plan`) looks for
the initial position's nearest path point: past the 0.84 m the clock ran ahead of failed
solves, short of most U-turns' other leg."""


class PathFollower:
    """Receding-horizon use of :class:`TacticalMpc` along one path: the progress clock.

    s(t) follows the path's :class:`~tacflight.trajectory.reference.PathClock` from s_0 at
    t_0: the nominal speed waypoint_spacing_m / (n_t ΔT) on straight runs, slower at corners;
    the vehicle is due at one MPC waypoint every n_t ΔT (paper III-A). Call :meth:`plan` every
    ``replan_period_s`` with the current state.
    """

    def __init__(self, mpc: TacticalMpc, path: WaypointPath, t0_s: float,
                 progress0_m: float = 0.0) -> None:
        self.mpc = mpc
        self.path = path
        self.t0_s = float(t0_s)
        self.progress0_m = float(progress0_m)
        self.held_s = 0.0
        """Time [s] the clock has been held at a limit (:meth:`plan`)."""
        self.limited = False
        """Whether the last :meth:`plan` had its progress held at its limit."""
        self._last_s = self.progress0_m
        self.n_reanchor_tries = 0
        """Failed solves retried with the clock set back (``clock_reanchor_lead_m``)..."""
        self.n_reanchored = 0
        """... and of them, those whose retry was used."""

    def progress_at(self, t_s: float) -> float:
        """s at time ``t_s`` [s], [m]."""
        clock = self.mpc.clock_for(self.path)
        tau = float(clock.time_at(self.progress0_m)) + float(t_s) - self.t0_s - self.held_s
        return float(clock.s_at(tau))

    def plan(self, t_s: float, chi0: np.ndarray, obstacles: ObstacleQuery,
             limit_m: float | None = None, max_iter: int | None = None,
             corridor_lag: float | None = None) -> MpcSolution:
        """:meth:`TacticalMpc.plan` at the progress due at ``t_s``. With ``limit_m`` [m] the
        path counts as ending there; progress due beyond it is held at it, or at the progress
        of the previous plan if the limit lies behind that (the clock stops, never runs back,
        and runs on once the limit moves on). ``max_iter``, ``corridor_lag``: as for
        :meth:`TacticalMpc.plan`.

        A solve with no usable solution, its clock more than ``clock_reanchor_lead_m`` ahead
        of the path point nearest the initial position, is retried once from there; the clock
        is set back to it if the retry is used."""
        s = self.progress_at(t_s)
        self.limited = False
        if limit_m is not None and s > limit_m:
            clock = self.mpc.clock_for(self.path)
            target = min(s, max(float(limit_m), self._last_s, 0.0))
            self.held_s += float(clock.time_at(s)) - float(clock.time_at(target))
            s = self.progress_at(t_s)
            limit_m = max(float(limit_m), s)
            self.limited = True
        self._last_s = s
        warm = self.mpc.warm_state()
        try:
            sol = self.mpc.plan(t_s, chi0, self.path, s, obstacles, limit_m=limit_m,
                                max_iter=max_iter, corridor_lag=corridor_lag)
        except MpcInfeasible:
            retried = self._reanchored(t_s, chi0, obstacles, limit_m, max_iter, s, warm,
                                       corridor_lag)
            if retried is None:
                raise
            sol = retried
        if sol.corridors_lagged:
            # The plan keeps to the corridors of a clock slower by 1 + corridor_lag: until
            # the next plan, the clock runs that much slower too, so the next one starts
            # where this one is due, not where the vehicle cannot yet be.
            lag = self.mpc.params.corridor_lag if corridor_lag is None else corridor_lag
            self.held_s += self.mpc.params.replan_period_s * lag / (1.0 + lag)
        return sol

    def _reanchored(self, t_s: float, chi0: np.ndarray, obstacles: ObstacleQuery,
                    limit_m: float | None, max_iter: int | None, s_m: float,
                    warm: tuple[Any, ...], corridor_lag: float | None = None
                    ) -> MpcSolution | None:
        """After a failed solve at progress ``s_m``: if the clock is more than
        ``clock_reanchor_lead_m`` ahead of the path point nearest the initial position, the
        solve once more from there (warm from ``warm``), the clock set back to it if that
        plan is used; None if not tried or failed too."""
        lead_min = self.mpc.params.clock_reanchor_lead_m
        if lead_min <= 0.0:
            return None
        here = self.path.project(np.asarray(chi0, dtype=float)[0:3],
                                 s_m - _REANCHOR_LOOKBACK_M, s_m)
        if s_m - here <= lead_min:
            return None
        self.n_reanchor_tries += 1
        self.mpc.restore_warm(warm)
        try:
            sol = self.mpc.plan(t_s, chi0, self.path, here, obstacles, limit_m=limit_m,
                                max_iter=max_iter, corridor_lag=corridor_lag)
        except MpcInfeasible:
            return None
        self.hold_at(t_s, here)
        self.n_reanchored += 1
        return sol

    @property
    def last_progress_m(self) -> float:
        """The progress [m] the last :meth:`plan` started from."""
        return self._last_s

    def hold_at(self, t_s: float, s_m: float) -> None:
        """Set the clock back so that the progress due at ``t_s`` is ``s_m`` [m], if it is
        further (a vehicle that braked to a hold fell behind its clock: from where it is, not
        from where it would have been, the path goes on at the planned speed, instead of the
        MPC sprinting to catch the clock up)."""
        s = self.progress_at(t_s)
        if s > s_m:
            clock = self.mpc.clock_for(self.path)
            self.held_s += float(clock.time_at(s)) - float(clock.time_at(max(s_m, 0.0)))
            self._last_s = min(self._last_s, self.progress_at(t_s))

    def finished(self, t_s: float) -> bool:
        """Whether the horizon's end has reached the path's end (the MPC now brings the vehicle
        to rest there)."""
        p = self.mpc.params
        clock = self.mpc.clock_for(self.path)
        tau = float(clock.time_at(self.progress_at(t_s))) + p.horizon_steps * p.dt_s
        return bool(clock.s_at(tau) >= self.path.length_m - 1e-9)
