"""The path the MPC interpolates, its waypoints and boundary conditions (paper III-A, III-E,
eqs. 24-26).

The paper lets the vehicle fly from waypoint r̂_k to r̂_{k+1} in n_t ΔT. Here the waypoints are
points of the planner's polyline ``waypoint_spacing_m`` apart in arc length (the planner's
vertices, from a voxel graph, are unevenly spaced, and n_t ΔT per vertex would make the speed
uneven), and the *progress* s [m] is the arc length at which the vehicle is due now; it
advances at the nominal speed waypoint_spacing_m / (n_t ΔT). With the progress s, the MPC's
waypoints are r̂_{k+m} = p(s + m · spacing), p the arc-length parametrization of the polyline
(clamped to its ends). The corridors of (17) are built on the polyline's own segments, so they
never cut a corner.

The final acceleration (24)-(26): â(d2(r̂_{k+ν_s}, O)) d̂_k, with â of (25) (three bands by
distance to O: sheltered, ramp, open) and d̂ of (26) blending the directions of the lines
r̂_{n-1} → r̂_n and r̂_n → r̂_{n+1} at the boundary waypoint n = k + ν_s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tacflight.params import TrajectoryParams


@dataclass(frozen=True)
class WaypointPath:
    """A polyline ``points_enu_m`` (n, 3) ENU [m], n >= 1 (a planner's waypoints).

    Consecutive duplicate points are dropped. ``cum_m`` (n,): arc length at each vertex [m].
    ``rest_on_end``: the vehicle is to come to rest on the last point itself (the path home,
    where it lands): the MPC draws no stride that starts at the end toward cover (22).
    """

    points_enu_m: np.ndarray
    rest_on_end: bool = False
    cum_m: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        pts = np.asarray(self.points_enu_m, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 1:
            raise ValueError(f"waypoints must have shape (n >= 1, 3), got {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise ValueError("waypoints must be finite")
        keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9])
        pts = pts[keep].copy()
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        pts.setflags(write=False)
        cum.setflags(write=False)
        object.__setattr__(self, "points_enu_m", pts)
        object.__setattr__(self, "cum_m", cum)

    @property
    def length_m(self) -> float:
        """Total arc length [m]."""
        return float(self.cum_m[-1])

    @property
    def n_segments(self) -> int:
        """Number of segments (0 for a single point)."""
        return len(self.points_enu_m) - 1

    def segment_index(self, s_m: float | np.ndarray) -> np.ndarray:
        """Index of the segment holding arc length s (clamped to the path); at a vertex, the
        segment that starts there. For a single point, 0."""
        s = np.asarray(s_m, dtype=float)
        if self.n_segments == 0:
            return np.zeros(s.shape, dtype=int)
        idx = np.searchsorted(self.cum_m, s, side="right") - 1
        return np.clip(idx, 0, self.n_segments - 1)

    def segment(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """End points (a (3,), b (3,)) of segment ``index`` (a single point: both the point)."""
        if self.n_segments == 0:
            return self.points_enu_m[0], self.points_enu_m[0]
        return self.points_enu_m[index], self.points_enu_m[index + 1]

    def at(self, s_m: float | np.ndarray) -> np.ndarray:
        """p(s) [m]: (3,) for a scalar arc length s [m], (K, 3) for (K,); clamped to the ends."""
        s = np.clip(np.asarray(s_m, dtype=float), 0.0, self.length_m)
        if self.n_segments == 0:
            return np.broadcast_to(self.points_enu_m[0], (*s.shape, 3)).copy()
        i = self.segment_index(s)
        span = self.cum_m[i + 1] - self.cum_m[i]
        frac = (s - self.cum_m[i]) / span
        pts = self.points_enu_m
        return pts[i] + frac[..., None] * (pts[i + 1] - pts[i])

    def project(self, point_m: np.ndarray, s_lo_m: float = 0.0,
                s_hi_m: float = math.inf) -> float:
        """The arc length [m] in [``s_lo_m``, ``s_hi_m``] (clamped to the path) of the path
        point nearest to ``point_m`` (3,) (a path that comes back near itself is looked at
        only along that stretch)."""
        q = np.asarray(point_m, dtype=float)
        lo = min(max(float(s_lo_m), 0.0), self.length_m)
        hi = min(max(float(s_hi_m), lo), self.length_m)
        if self.n_segments == 0 or hi <= lo:
            return lo
        i0, i1 = int(self.segment_index(lo)), int(self.segment_index(hi))
        a = self.points_enu_m[i0:i1 + 1]
        b = self.points_enu_m[i0 + 1:i1 + 2]
        d = b - a
        s0 = self.cum_m[i0:i1 + 1]
        frac = np.clip(np.einsum("ij,ij->i", q - a, d) / np.einsum("ij,ij->i", d, d), 0.0, 1.0)
        s = np.clip(s0 + frac * (self.cum_m[i0 + 1:i1 + 2] - s0), lo, hi)
        dist = np.linalg.norm(self.at(s) - q, axis=1)
        return float(s[int(np.argmin(dist))])


def _unit(v: np.ndarray) -> np.ndarray:
    norm = float(np.linalg.norm(v))
    return v / norm if norm > 1e-9 else np.zeros(3)


def final_accel_magnitude(distance_m: float, params: TrajectoryParams) -> float:
    """â(α) of (25) [m/s²] at distance α = d2(r̂_{k+ν_s}, O) [m].

    0 for α <= μ15 (sheltered: keep speed), μ17 (α - μ15)/(μ16 - μ15) on [μ15, μ16], μ17
    beyond (in the open: accelerate).
    """
    lo, hi = params.shelter_distance_m, params.open_distance_m
    top = params.open_final_accel_m_s2
    if not distance_m > lo:
        return 0.0
    if distance_m >= hi:
        return top
    return top * (distance_m - lo) / (hi - lo)


def final_accel_direction(previous_m: np.ndarray, here_m: np.ndarray,
                          following_m: np.ndarray | None, params: TrajectoryParams) -> np.ndarray:
    """d̂ of (26) (3,) at the boundary waypoint r̂_n = ``here_m``.

    μ18 d̄(r̂_n) + (1 - μ18) d̄(r̂_{n+1}), d̄(r̂_n) the unit direction from r̂_{n-1} =
    ``previous_m`` to r̂_n and d̄(r̂_{n+1}) the one from r̂_n to r̂_{n+1} = ``following_m``.
    Where there is no r̂_{n+1} (None, or the same point), d̄(r̂_n) alone.
    """
    arriving = _unit(np.asarray(here_m) - np.asarray(previous_m))
    if following_m is None:
        return arriving
    leaving = _unit(np.asarray(following_m) - np.asarray(here_m))
    if not np.any(leaving):
        return arriving
    mu = params.final_accel_direction_blend
    return mu * arriving + (1.0 - mu) * leaving


def final_acceleration(previous_m: np.ndarray, here_m: np.ndarray,
                       following_m: np.ndarray | None, distance_m: float,
                       params: TrajectoryParams) -> np.ndarray:
    """r̈_end = â(d2(r̂_{k+ν_s}, O)) d̂_k of (24) [m/s²] (3,) at the boundary waypoint
    ``here_m``, ``distance_m`` = d2(r̂_{k+ν_s}, O), with the neighbouring waypoints of (26)."""
    return final_accel_magnitude(distance_m, params) * final_accel_direction(
        previous_m, here_m, following_m, params)


def f_sat(w: np.ndarray) -> float:
    """f_sat(w) = sat(‖w‖)/‖w‖ of (22) with sat(x) = min(x, 1): 1 inside the unit ball,
    1/‖w‖ outside (and 1 at w = 0)."""
    norm = float(np.linalg.norm(w))
    return 1.0 if norm <= 1.0 else 1.0 / norm


@dataclass(frozen=True)
class PathClock:
    """When the vehicle is due where along a path: a speed profile and its time parametrization.

    The nominal speed ``speed_m_s`` v on straight runs, v_i = v max(f, (1 + cos θ_i)/2) at a
    vertex turning by θ_i (half speed at a right angle, ``min_fraction`` f at a U-turn) and
    f v at both ends, joined by ramps of ``accel_m_s2`` a: v(s) = min(v, min_i
    √(v_i² + 2 a |s - s_i|)). The paper assumes the waypoints are such that the vehicle can fly
    between consecutive ones in n_t ΔT; with waypoints due every n_t ΔT under this profile that
    also holds where the path turns sharply (addition). ``time_at``/``s_at`` convert between arc
    length [m] and time since the start of the path [s], by the trapezoid rule on a 5 cm grid.
    ``descent_m_s``: on a descending segment of unit direction d the speed is at most
    ``descent_m_s`` / |d_z| (addition: the MPC bounds the descent rate, and a clock due faster
    than that down a steep segment would leave the horizon's end out of reach).
    """

    path: WaypointPath
    speed_m_s: float
    accel_m_s2: float
    min_fraction: float
    descent_m_s: float = math.inf
    _s: np.ndarray = field(init=False, repr=False)
    _t: np.ndarray = field(init=False, repr=False)
    _speed: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not (self.speed_m_s > 0 and self.accel_m_s2 > 0 and 0 < self.min_fraction <= 1
                and self.descent_m_s > 0):
            raise ValueError("PathClock needs speed > 0, accel > 0, 0 < min_fraction <= 1 and "
                             "descent > 0")
        path = self.path
        length = path.length_m
        n = max(2, int(np.ceil(length / 0.05)) + 1)
        s = np.linspace(0.0, length, n)
        v_nom = self.speed_m_s
        pts = path.points_enu_m
        caps_s = [0.0, length]
        caps_v = [self.min_fraction * v_nom] * 2
        if path.n_segments >= 2:
            d = np.diff(pts, axis=0)
            d /= np.linalg.norm(d, axis=1)[:, None]
            cos_turn = np.clip(np.einsum("ij,ij->i", d[:-1], d[1:]), -1.0, 1.0)
            frac = np.maximum(self.min_fraction, 0.5 * (1.0 + cos_turn))
            caps_s += list(path.cum_m[1:-1])
            caps_v += list(frac * v_nom)
        v = np.full(n, v_nom)
        if math.isfinite(self.descent_m_s) and path.n_segments >= 1:
            d = np.diff(pts, axis=0)
            norm = np.linalg.norm(d, axis=1)
            sink = np.where(norm > 0, -d[:, 2] / np.maximum(norm, 1e-12), 0.0)
            seg_cap = np.where(sink > 0, self.descent_m_s / np.maximum(sink, 1e-12), np.inf)
            seg = np.clip(np.searchsorted(path.cum_m, s, side="right") - 1, 0,
                          path.n_segments - 1)
            # a grid point bounds the interpolation on both sides: it takes the caps of the
            # segments its neighbours lie on too
            near = np.minimum(seg_cap[seg], np.minimum(seg_cap[np.r_[seg[:1], seg[:-1]]],
                                                        seg_cap[np.r_[seg[1:], seg[-1:]]]))
            v = np.minimum(v, near)
        # v(s) = min over caps of sqrt(v_i^2 + 2 a |s - s_i|): a forward and a backward sweep.
        cap = np.full(n, np.inf)
        idx = np.clip(np.searchsorted(s, caps_s), 0, n - 1)
        np.minimum.at(cap, idx, np.asarray(caps_v))
        two_a_ds = 2.0 * self.accel_m_s2 * np.diff(s)
        fwd = np.minimum(v, cap)
        for i in range(1, n):
            fwd[i] = min(fwd[i], math.sqrt(fwd[i - 1] ** 2 + two_a_ds[i - 1]))
        for i in range(n - 2, -1, -1):
            fwd[i] = min(fwd[i], math.sqrt(fwd[i + 1] ** 2 + two_a_ds[i]))
        inv = 1.0 / fwd
        t = np.concatenate([[0.0], np.cumsum(0.5 * (inv[1:] + inv[:-1]) * np.diff(s))])
        object.__setattr__(self, "_s", s)
        object.__setattr__(self, "_t", t)
        object.__setattr__(self, "_speed", fwd)

    @property
    def duration_s(self) -> float:
        """Time to fly the whole path [s]."""
        return float(self._t[-1])

    def time_at(self, s_m: float | np.ndarray) -> np.ndarray:
        """Time [s] at which arc length ``s_m`` [m] is due (clamped to the path)."""
        return np.interp(np.asarray(s_m, dtype=float), self._s, self._t)

    def s_at(self, t_s: float | np.ndarray) -> np.ndarray:
        """Arc length [m] due at time ``t_s`` [s] since the start (clamped to the path)."""
        return np.interp(np.asarray(t_s, dtype=float), self._t, self._s)

    def speed_at(self, s_m: float | np.ndarray) -> np.ndarray:
        """The profile's speed [m/s] at arc length ``s_m`` [m]."""
        return np.interp(np.asarray(s_m, dtype=float), self._s, self._speed)
