"""Parameters of every tacflight component: frozen dataclasses loaded from TOML and validated.

Each component has one dataclass. Every field documents its unit and default; the paper's
μ1…μ18 have descriptive names and the docstring names the μ. Values are validated in
``__post_init__``, and a bad value raises :class:`ValueError` naming the field
(``map.voxel_size_m must be > 0, got -1``). TOML files are loaded with :func:`load_config`:
an unknown section or key, a value of the wrong type, or a value out of range fails at load time
with the dotted name of the field.

A config file has one table per component::

    [map]
    voxel_size_m = 0.2

    [camera]
    width_px = 160

Files may ``extends = "other.toml"`` or ``extends = ["a.toml", "b.toml"]`` (paths relative to
the file, or names of bundled files in ``config/``): those are loaded first, in order, and this
file overrides them key by key.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import tomllib
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

CONFIG_DIR = Path(__file__).resolve().parent.parent / "config"
"""The bundled presets, vehicles and worlds (the repository's ``config/``)."""

T = TypeVar("T")


def _fail(name: str, why: str) -> typing.NoReturn:
    raise ValueError(f"{name} {why}")


def check_positive(name: str, value: float) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``value`` is finite and > 0."""
    if not (math.isfinite(value) and value > 0):
        _fail(name, f"must be a finite number > 0, got {value!r}")


def check_nonnegative(name: str, value: float) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``value`` is finite and >= 0."""
    if not (math.isfinite(value) and value >= 0):
        _fail(name, f"must be a finite number >= 0, got {value!r}")


def check_range(
    name: str,
    value: float,
    lo: float,
    hi: float,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``value`` lies in the interval lo..hi.

    ``lo_open``/``hi_open`` exclude the end points: ``check_range("x", v, 0, 1, lo_open=True)``
    asks for v in (0, 1].
    """
    ok = math.isfinite(value) and (value > lo if lo_open else value >= lo)
    ok = ok and (value < hi if hi_open else value <= hi)
    if not ok:
        left = "(" if lo_open else "["
        right = ")" if hi_open else "]"
        _fail(name, f"must lie in {left}{lo}, {hi}{right}, got {value!r}")


def check_vector(name: str, value: tuple[float, ...], n: int) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``value`` has ``n`` finite entries."""
    if len(value) != n or not all(math.isfinite(v) for v in value):
        _fail(name, f"must be {n} finite numbers, got {value!r}")


MAX_INT32 = 2**31 - 1
"""Upper bound of integer parameters that reach C code (a C ``int``) or count voxels (a map
has fewer than 2^31)."""

MAX_IMAGE_SIDE_PX = 4096
"""Upper bound of ``camera.width_px`` and ``camera.height_px`` (as :mod:`tacflight.wire`)."""

MAX_ATTEMPTS = 1000
"""Upper bound of the retry and attempt counts (``exploration.max_stalled_attempts``,
``guidance.max_goal_retries``)."""

MAX_MPC_FAILURE_WINDOW = 100
"""Upper bound of ``guidance.mpc_failures_to_hold`` and ``guidance.mpc_failure_window``."""

MAX_STEPS_PER_STRIDE = 1000
"""Upper bound of ``trajectory.steps_per_stride``."""

MAX_PATH_STRIDE = 100
"""Upper bound of ``trajectory.path_stride``."""

MAX_HORIZON_STEPS = 10_000
"""Upper bound of the MPC horizon n_t ν_s (the QP grows linearly with it: some 20 variables
and 60 constraints a step)."""

MAX_OSQP_ITER = 1_000_000
"""Upper bound of ``trajectory.osqp_max_iter`` (OSQP takes a C int; a million iterations is
already minutes of one solve)."""

OSQP_RHO_INTERVAL = 50
"""OSQP's ρ adaptation interval [iterations], set by the MPC (``adaptive_rho_interval``):
``trajectory.osqp_check_iter`` must be a multiple of it."""


# --------------------------------------------------------------------------------------------
# Mapping and camera (paper II-A)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MapParams:
    """The voxel map over the volume V (paper II-A).

    A voxel's state is kept as a clamped log-odds of occupancy, the way OctoMap does: a
    voxel a ray ends in gets ``log_odds_hit``, a voxel a ray passes gets ``log_odds_miss``, each
    at most once per frame (a voxel both passed and hit in one frame counts as hit). A voxel is
    explored once it has been observed at least once, and occupied while its log-odds is > 0.
    With the defaults a voxel seen occupied once (+0.85) turns free after three frames see
    through it (3 × -0.41), and one seen free many times (clamped at -2.0) turns occupied after
    three hits; a single noisy return does not punch a hole into a wall, nor put a phantom
    obstacle into open space.
    """

    voxel_size_m: float = 0.2
    """Edge of a voxel [m]. Default 0.2 (the paper's)."""
    bounds_min_m: tuple[float, float, float] | None = None
    """Minimum corner of V, ENU [m]. No default: set it, or take it from a world."""
    bounds_max_m: tuple[float, float, float] | None = None
    """Maximum corner of V, ENU [m]; rounded up to a whole number of voxels."""
    log_odds_hit: float = 0.85
    """Log-odds added to a voxel a ray ends in (OctoMap's default, p = 0.7). > 0."""
    log_odds_miss: float = -0.41
    """Log-odds added to a voxel a ray passes through (OctoMap's default, p = 0.4). < 0."""
    log_odds_min: float = -2.0
    """Lower clamp of the log-odds (OctoMap's default, p = 0.12). < 0."""
    log_odds_max: float = 3.5
    """Upper clamp of the log-odds (OctoMap's default, p = 0.97). > 0."""
    hit_offset_m: float = 0.001
    """The end point of a ray is taken this far beyond the measured range [m], so that a surface
    lying exactly on a voxel face marks the voxel behind it (the obstacle's), not the free voxel in
    front. Default 0.001; must stay well below the voxel size."""
    depth_noise_std_m: float = 0.0
    """The depth noise the map assumes of its camera: the standard deviation at 1 m [m],
    growing with the square of the depth as a stereo camera's does (σ(d) = depth_noise_std_m ·
    d², the model ``camera.noise_std_m`` simulates). With it, a return clears free space only
    up to its range less ``depth_noise_margin_sigmas`` σ (so that a return that noise carried
    past a surface does not clear the surface's voxel), and marks a hit only while σ is at most
    ``max_hit_noise_voxels`` voxels (beyond, it cannot place the surface within a voxel or
    two). Set it for a real camera (a RealSense D435 is specified at 2 % of the depth at 2 m,
    0.01; typically about half that). Default 0: depths are exact (the paper's camera)."""
    depth_noise_margin_sigmas: float = 3.0
    """How many σ of depth noise short of its range a return stops clearing free space (with
    ``depth_noise_std_m``). >= 0. Default 3."""
    max_hit_noise_voxels: float = 0.25
    """A return whose depth noise σ exceeds this many voxels is no hit (with
    ``depth_noise_std_m``; it still clears free space). > 0. Default 0.25 (2 σ within half a
    voxel): with 0.2 m voxels, hits up to 3.2 m at 0.005 m at 1 m, 2.2 m at 0.01. (At 0.5 the
    office's tactical mission at 0.005 ended at 0.78 of the observable voxels, walls thickened
    by a voxel closing its doors; at 0.25 it covered 0.991 and landed at the start.)"""
    far_hit_noise_voxels: float = 0.0
    """Returns whose σ lies between ``max_hit_noise_voxels`` and this many voxels are *far
    returns* (with ``depth_noise_std_m``): no hit one by one, but a voxel in which
    ``far_hit_returns`` of them have fallen since it was last missed is a hit when no voxel
    next to it along their rays holds more (the module docstring of
    :mod:`tacflight.mapping.voxel_map`). 0 (default): none, far returns only clear free
    space. Else > ``max_hit_noise_voxels``. ``config/camera/d435-noise.toml`` sets 0.75
    (returns up to 3.9 m at 0.01 m at 1 m): the six paper-size missions at that noise took
    10 % less time than without, covered as much and landed at the start (README, "The
    voxel map")."""
    far_hit_returns: int = 4
    """Far returns a voxel must gather, with no miss between, to be a hit (with
    ``far_hit_noise_voxels``). >= 1. Default 4."""

    def __post_init__(self) -> None:
        check_positive("map.voxel_size_m", self.voxel_size_m)
        for name in ("bounds_min_m", "bounds_max_m"):
            value = getattr(self, name)
            if value is not None:
                check_vector(f"map.{name}", value, 3)
        if self.bounds_min_m is not None and self.bounds_max_m is not None:
            for axis in range(3):
                if self.bounds_max_m[axis] - self.bounds_min_m[axis] < self.voxel_size_m:
                    _fail(
                        "map.bounds_max_m",
                        f"must exceed map.bounds_min_m by at least one voxel on every axis, got "
                        f"{self.bounds_min_m} .. {self.bounds_max_m}",
                    )
        check_range("map.log_odds_hit", self.log_odds_hit, 0.0, 10.0, lo_open=True)
        check_range("map.log_odds_miss", self.log_odds_miss, -10.0, 0.0, hi_open=True)
        check_range("map.log_odds_min", self.log_odds_min, -20.0, 0.0, hi_open=True)
        check_range("map.log_odds_max", self.log_odds_max, 0.0, 20.0, lo_open=True)
        check_range("map.hit_offset_m", self.hit_offset_m, 0.0, 0.25 * self.voxel_size_m)
        check_nonnegative("map.depth_noise_std_m", self.depth_noise_std_m)
        check_nonnegative("map.depth_noise_margin_sigmas", self.depth_noise_margin_sigmas)
        check_positive("map.max_hit_noise_voxels", self.max_hit_noise_voxels)
        check_nonnegative("map.far_hit_noise_voxels", self.far_hit_noise_voxels)
        if 0.0 < self.far_hit_noise_voxels <= self.max_hit_noise_voxels:
            _fail("map.far_hit_noise_voxels",
                  f"must be 0 (none) or exceed map.max_hit_noise_voxels "
                  f"({self.max_hit_noise_voxels}), got {self.far_hit_noise_voxels}")
        _check_int("map.far_hit_returns", self.far_hit_returns, 1, 65535)

    def with_bounds(
        self, bounds_min_m: tuple[float, float, float], bounds_max_m: tuple[float, float, float]
    ) -> MapParams:
        """A copy of these parameters over another volume V."""
        return dataclasses.replace(
            self,
            bounds_min_m=tuple(float(v) for v in bounds_min_m),  # type: ignore[arg-type]
            bounds_max_m=tuple(float(v) for v in bounds_max_m),  # type: ignore[arg-type]
        )


@dataclass(frozen=True)
class CameraParams:
    """The forward-facing pinhole depth camera (optical axis along body x, the roll axis).

    Pixels are square and the principal point is the image centre, so the vertical field of
    view follows from the horizontal one and the aspect ratio. Depth is metres along the
    optical axis; a pixel with no return within ``max_range_m`` is NaN.

    The default 160×120 is chosen because at 90° and 8 m one pixel spans 7.9 cm, well under
    the 0.2 m voxel: every voxel in range is still crossed by several rays, so the map is the
    same as at 640×480 while rendering and integration cost 16 times less. 640×480 renders too.
    """

    width_px: int = 160
    """Image width [px]. Integer in [1, 4096] (4096² pixels is already 16 M rays a frame).
    Default 160."""
    height_px: int = 120
    """Image height [px]. Integer in [1, 4096]. Default 120."""
    hfov_deg: float = 90.0
    """Horizontal field of view [deg], in (0, 170). Default 90 (a RealSense D435 has 87)."""
    max_range_m: float = 8.0
    """Maximum range [m]: returns beyond it are dropped and the ray clears up to it. Default 8."""
    min_range_m: float = 0.1
    """Minimum range [m]: the camera sees nothing closer (the pixel is NaN). Default 0.1."""
    rate_hz: float = 15.0
    """Frame rate [Hz]. Default 15."""
    noise_std_m: float = 0.0
    """Standard deviation of additive Gaussian depth noise at 1 m [m]; it grows with the square
    of the depth, as a stereo camera's does (σ(d) = noise_std_m · d²). Default 0 (no noise)."""

    def __post_init__(self) -> None:
        for name in ("width_px", "height_px"):
            _check_int(f"camera.{name}", getattr(self, name), 1, MAX_IMAGE_SIDE_PX)
        check_range("camera.hfov_deg", self.hfov_deg, 0.0, 170.0, lo_open=True, hi_open=True)
        check_positive("camera.max_range_m", self.max_range_m)
        check_range("camera.min_range_m", self.min_range_m, 0.0, self.max_range_m, hi_open=True)
        check_positive("camera.rate_hz", self.rate_hz)
        check_nonnegative("camera.noise_std_m", self.noise_std_m)

    @property
    def fx_px(self) -> float:
        """Focal length [px] (square pixels: fy = fx)."""
        return 0.5 * self.width_px / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def cx_px(self) -> float:
        """Principal point, horizontal [px], the image centre."""
        return 0.5 * (self.width_px - 1)

    @property
    def cy_px(self) -> float:
        """Principal point, vertical [px], the image centre."""
        return 0.5 * (self.height_px - 1)

    @property
    def vfov_deg(self) -> float:
        """Vertical field of view [deg]."""
        return math.degrees(2.0 * math.atan(0.5 * self.height_px / self.fx_px))


# --------------------------------------------------------------------------------------------
# Exploration: Algorithms 1 and 2 (paper II-B) and path planning: LPA* with cost (2)-(5) (II-C)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ExplorationParams:
    """Goal selection (Algorithm 1, eq. 1) over the octree partition of Algorithm 2 (paper II-B).

    Counts are of voxels. "Explored" includes voxels the selector has retired (given up as
    unobservable, e.g. the interior of a solid obstacle; see ``max_stalled_attempts``).
    """

    coverage_ratio: float = 0.97
    """μ1: a partition whose explored ratio is below it is split (Algorithm 2), is a goal
    candidate (unexplored ratio >= 1 - μ1) and keeps the mission going (Algorithm 1).
    In (0, 1). Default 0.97 (the paper's)."""
    proximity_weight: float = 0.5
    """μ2: weight of the proximal partition's barycenter in eq. (1); 1 - μ2 goes to the
    partition with the most unexplored voxels. 1 is the paper's greedy selection (proximal),
    0 its systematic one (most unexplored). In [0, 1]. Default 0.5."""
    max_tie_fraction: float = 1.0
    """Addition: P_max, the partition with the most unexplored voxels, is the nearest of those
    with at least this fraction of the most (1: exact ties only, the paper's rule). In (0, 1].
    Default 1."""
    max_tie_voxels: int = 0
    """Addition: ... or with at most this many unexplored voxels fewer than the most (0: exact
    ties only, the paper's rule). Unlike a fraction, a count leaves the order alone while the
    partitions hold thousands, and ties the tail's leftovers of a few dozen voxels, which the
    exact rule visits across the map by a voxel's difference (the systematic preset sets 50;
    figures in config/goals/systematic.toml). Integer in [0, 2^31 - 1]. Default 0."""
    min_unexplored_voxels: int = 0
    """Addition: a partition is sufficiently unexplored (a goal candidate, and one that keeps
    the mission going, Algorithm 1 line 2) only if it also holds at least this many unexplored
    voxels (0: the ratio alone, the paper's rule). With μ1 = 0.97 a 500-voxel leaf is a goal
    with 15 voxels left. 50 took 11 % off the mission times of large rooms (docs/missions.md, "A
    floor on a goal's unexplored voxels"), but a floor is blind to the leaf's size: in a room of
    8 x 6 m most leaves hold 40-48 voxels and are never goals (see ``min_unexplored_fraction``;
    both presets set 50 with a fraction of 1/8). Integer in [0, 2^31 - 1]. Default 0."""
    min_unexplored_fraction: float = 1.0
    """Addition: the floor ``min_unexplored_voxels`` is at most this fraction of the
    partition's voxels, so that it scales down where the leaves are small (a room of 8 x 6 m
    has leaves of 40-48 voxels, the office 456-494). 1: the count alone (a partition smaller
    than the count can meet it only while wholly unexplored). In (0, 1]. Default 1."""
    min_half_edge_m: float = 0.4
    """μ3: a partition is split only while half its smallest edge is >= μ3 [m]. > 0.
    Default 0.4 (two voxels of 0.2 m)."""
    split_min_explored_voxels: int = 50
    """μ4: a partition is split if it holds >= μ4 explored voxels (or see μ5). Integer in
    [0, 2^31 - 1] (a map has fewer voxels). Default 50."""
    split_min_occupied_ratio: float = 0.05
    """μ5: ... or if its ratio of voxels in O is >= μ5. In (0, 1). Default 0.05."""
    heading_weight: float = 1.0
    """How much the direction of motion matters when picking the proximal partition
    (dimensionless, >= 0): a candidate at distance d whose barycenter makes an angle θ with the
    direction of motion is ranked by d · (1 + w (1 - cos θ)), so with w = 1 one straight ahead
    counts at its distance, one abeam at twice and one behind at three times. 0 ranks by
    distance alone. Default 1."""
    min_progress_voxels: int = 1
    """A goal attempt that ends with fewer than this many newly explored voxels in its
    partition counts as stalled. Integer in [1, 2^31 - 1]. Default 1."""
    max_stalled_attempts: int = 2
    """After this many stalled attempts on the same partition its unexplored voxels are retired
    (counted as explored from then on), so hidden volumes such as the inside of a solid
    obstacle cannot keep the mission going forever. Integer in [1, 1000]. Default 2."""

    def __post_init__(self) -> None:
        check_range("exploration.coverage_ratio", self.coverage_ratio, 0.0, 1.0,
                    lo_open=True, hi_open=True)
        check_range("exploration.proximity_weight", self.proximity_weight, 0.0, 1.0)
        check_range("exploration.max_tie_fraction", self.max_tie_fraction, 0.0, 1.0,
                    lo_open=True)
        _check_int("exploration.max_tie_voxels", self.max_tie_voxels, 0, MAX_INT32)
        _check_int("exploration.min_unexplored_voxels", self.min_unexplored_voxels, 0,
                   MAX_INT32)
        check_range("exploration.min_unexplored_fraction", self.min_unexplored_fraction, 0.0,
                    1.0, lo_open=True)
        check_positive("exploration.min_half_edge_m", self.min_half_edge_m)
        _check_int("exploration.split_min_explored_voxels", self.split_min_explored_voxels, 0,
                   MAX_INT32)
        check_range("exploration.split_min_occupied_ratio", self.split_min_occupied_ratio,
                    0.0, 1.0, lo_open=True, hi_open=True)
        check_nonnegative("exploration.heading_weight", self.heading_weight)
        _check_int("exploration.min_progress_voxels", self.min_progress_voxels, 1, MAX_INT32)
        _check_int("exploration.max_stalled_attempts", self.max_stalled_attempts, 1,
                   MAX_ATTEMPTS)


@dataclass(frozen=True)
class PlanningParams:
    """Path planning: LPA* over the voxel graph with the tactical cost (2)-(5) (paper II-C).

    A voxel is traversable when its d2 to O (centre to centre) is at least
    :attr:`clearance_m`; the others are blocked. Moving into voxel p costs
    κ(d2(r̂_p, O)) · |r̂_p - r̂_{p-1}| (eq. 3) with the weighing function κ of eq. (5).
    """

    vehicle_radius_m: float = 0.25
    """Radius of the vehicle [m], propellers included. > 0. Default 0.25."""
    clearance_margin_m: float = 0.0
    """Extra hard clearance beyond the vehicle's radius [m]. >= 0. Default 0."""
    shelter_min_m: float = 0.4
    """μ6: distance to O [m] where the shelter band of κ starts; closer than μ6, κ = 1 (no
    reward), a soft safety margin. > 0. Default 0.4."""
    shelter_max_m: float = 2.0
    """μ7: distance to O [m] where the shelter band ends; κ = 1 beyond. > μ6. Default 2.0."""
    shelter_cost_min: float = 0.3
    """μ8: the minimum of κ, reached at (μ6 + μ7) / 2, and the scale of the heuristic (4).
    Smaller is more tactical (obstacles more attractive); near 1 is reckless. In [0, 1).
    Default 0.3."""
    shelter_min_is_hard: bool = False
    """If true, μ6 also widens the hard clearance: voxels closer to O than μ6 are blocked.
    Default false."""
    max_expansions: int = 2_000_000
    """Expansion budget of one planning call; beyond it the call raises ``PlanTimeout``
    (the search keeps its state and resumes on the next call). Integer in [1, 2^31 - 1].
    Default 2e6."""
    max_waypoint_spacing_m: float = 1.0
    """Longest segment between consecutive output waypoints [m]: collinear runs are pruned to
    their end points, then segments longer than this are split evenly (on the same line, so
    clearance is kept). 0 disables the split. >= 0. Default 1.0."""

    def __post_init__(self) -> None:
        check_positive("planning.vehicle_radius_m", self.vehicle_radius_m)
        check_nonnegative("planning.clearance_margin_m", self.clearance_margin_m)
        check_positive("planning.shelter_min_m", self.shelter_min_m)
        check_positive("planning.shelter_max_m", self.shelter_max_m)
        if not self.shelter_max_m > self.shelter_min_m:
            _fail("planning.shelter_max_m",
                  f"must be > planning.shelter_min_m ({self.shelter_min_m!r}), "
                  f"got {self.shelter_max_m!r}")
        check_range("planning.shelter_cost_min", self.shelter_cost_min, 0.0, 1.0, hi_open=True)
        if not isinstance(self.shelter_min_is_hard, bool):
            _fail("planning.shelter_min_is_hard",
                  f"must be true or false, got {self.shelter_min_is_hard!r}")
        _check_int("planning.max_expansions", self.max_expansions, 1, MAX_INT32)
        check_nonnegative("planning.max_waypoint_spacing_m", self.max_waypoint_spacing_m)

    @property
    def clearance_m(self) -> float:
        """Hard clearance [m] from the vehicle's centre to the nearest point of O: the radius
        plus the margin, or μ6 if :attr:`shelter_min_is_hard` and it is larger. The planner
        blocks a voxel whose d2 (centre to centre) is below this plus half a voxel."""
        clearance = self.vehicle_radius_m + self.clearance_margin_m
        if self.shelter_min_is_hard:
            clearance = max(clearance, self.shelter_min_m)
        return clearance


def _check_int(name: str, value: int, lo: int, hi: int | None = None) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``value`` is an integer (not a bool) in
    [``lo``, ``hi``] (``hi`` ``None``: no upper bound)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < lo or (
            hi is not None and value > hi):
        if hi is None:
            _fail(name, f"must be an integer >= {lo}, got {value!r}")
        _fail(name, f"must be an integer in [{lo}, {hi}], got {value!r}")


# --------------------------------------------------------------------------------------------
# Trajectory planning: MPC on the output-feedback-linearized quadrotor (paper III, eqs. 6-26)
# and the vehicle it plans for. Owned by the trajectory issue (tacflight/trajectory/).
# --------------------------------------------------------------------------------------------


def _eye_tuple(n: int, scale: float) -> tuple[float, ...]:
    """``scale`` times the n×n identity, row-major, as a tuple (a matrix parameter's default)."""
    return tuple(scale if r == c else 0.0 for r in range(n) for c in range(n))


def _check_matrix(name: str, value: tuple[float, ...], rows: int, cols: int) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``value`` is rows·cols finite numbers
    (a row-major rows×cols matrix)."""
    if len(value) != rows * cols or not all(math.isfinite(v) for v in value):
        _fail(name, f"must be {rows * cols} finite numbers (a {rows}x{cols} matrix, row-major), "
                    f"got {value!r}")


@dataclass(frozen=True)
class TrajectoryParams:
    """The MPC trajectory planner of paper III (eqs. 6-26), solved as one QP with OSQP.

    Horizon: ``path_stride`` (ν_s) strides of ``steps_per_stride`` (n_t) steps of ``dt_s`` (ΔT),
    ``horizon_steps`` = n_t ν_s in all; the MPC is re-solved every ``replan_steps`` steps.

    Linear model (9)-(12): ``a_r0``..``a_r3`` are the 3×3 blocks A_r,0..A_r,3 of (10), ``b_r``
    the 3×4 block B_r of (12), ``a_psi0``, ``a_psi1`` the scalars of (11) and ``b_psi`` the
    1×4 B_ψ; matrices are row-major tuples. At load the blocks Ã_r, Ã_ψ must be Hurwitz, the
    pairs (Ã_r, B̃_r), (Ã_ψ, B̃_ψ) controllable, and the stacked 4×4 [B_r; B_ψ] invertible (so
    that every snap and yaw acceleration is reached by exactly one λ). Defaults: four poles at
    ``-1`` rad/s on every axis (A_r,i = -binom(4, i) I) and two for yaw, B_r = [I 0], B_ψ = e4.

    Cost (19)-(21): ``weight_r`` R̃_r (3×3 symmetric), ``weight_r_lambda`` R̃_r,λ (3×4),
    ``weight_lambda`` R_λ (4×4 symmetric positive definite), with R̃_r - 2 R̃_r,λ R_λ⁻¹ R̃_r,λᵀ
    positive definite (the paper prints R̃_r,λᵀ R_λ⁻¹ R̃_r,λ, whose dimensions do not agree;
    the 3×3 reading is used); ``weight_final_r`` R_r,f (3×3 symmetric, >= 0), ``weight_yaw``
    q_ψ > 0, ``linear_r`` q̃_r and ``linear_lambda`` q̃_λ. Weights are dimensionless
    multipliers of squared SI quantities (m², (m/s⁴)², rad²).

    Additions to the paper, each documented at its field: waypoints evenly spaced along the
    planner's path with a speed profile that slows at corners; speed, acceleration, jerk, yaw
    rate and yaw acceleration bounds; an optional linear tilt/thrust envelope; the collision
    radius and corridor size of the half-space construction (17); the standoff of r_O in
    (22); a cap on the barrier weight g_barrier⁻¹ (23) and the tolerance below which changed
    weights are not handed to OSQP. The defaults are the tactical preset
    (``config/trajectory/tactical.toml``).
    """

    dt_s: float = 0.1
    """ΔT: the MPC's time step [s], (13). > 0. Default 0.1."""
    steps_per_stride: int = 10
    """n_t: steps per path stride, the time n_t ΔT allotted to fly from one waypoint to the next
    (paper III-A). Integer in [1, 1000], and n_t ν_s <= 10000. Default 10 (1 s a waypoint)."""
    path_stride: int = 3
    """ν_s: number of waypoints the horizon spans; the boundary conditions of III-E hold at the
    ν_s-th waypoint ahead. Integer in [1, 100], and n_t ν_s <= 10000. Default 3."""
    replan_steps: int = 1
    """The MPC is re-solved every ``replan_steps`` steps (replanning period replan_steps·ΔT),
    each time from the state reached and with weights re-evaluated (paper III-F). Integer in
    [1, n_t ν_s]. Default 1 (every ΔT, as the paper)."""
    waypoint_spacing_m: float = 1.0
    """Arc length [m] between the MPC's waypoints r̂_k on straight runs of the planner's path:
    the vehicle is due at one waypoint every n_t ΔT, so the nominal speed is
    waypoint_spacing_m / (n_t ΔT) (1 m/s by default); at corners the waypoints close up
    (:class:`tacflight.trajectory.reference.PathClock`). Addition: the paper takes the
    planner's waypoints as they are; voxel-path waypoints are unevenly spaced, which would make
    the speed uneven. > 0. Default 1.0."""
    corner_speed_fraction_min: float = 0.25
    """Addition: the path's speed profile slows to (1 + cos θ)/2 of the nominal speed at a
    vertex turning by θ, but not below this fraction (reached at a U-turn, and at both ends of
    the path). 1 keeps the nominal speed everywhere. In (0, 1]. Default 0.25."""
    path_accel_m_s2: float = 0.75
    """Addition: the ramps of the path's speed profile between corners [m/s²]. > 0 and
    <= ``max_accel_m_s2``. Default 0.75."""

    a_r0: tuple[float, ...] = _eye_tuple(3, -1.0)
    """A_r,0 of (10), 3×3 row-major [1/s⁴]. Default -I (poles at -1 rad/s)."""
    a_r1: tuple[float, ...] = _eye_tuple(3, -4.0)
    """A_r,1 of (10), 3×3 row-major [1/s³]. Default -4 I."""
    a_r2: tuple[float, ...] = _eye_tuple(3, -6.0)
    """A_r,2 of (10), 3×3 row-major [1/s²]. Default -6 I."""
    a_r3: tuple[float, ...] = _eye_tuple(3, -4.0)
    """A_r,3 of (10), 3×3 row-major [1/s]. Default -4 I."""
    b_r: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0)
    """B_r of (12), 3×4 row-major. Default [I₃ 0]: λ₁..λ₃ drive the snap."""
    a_psi0: float = -1.0
    """A_ψ,0 of (11) [1/s²]. Default -1 (with A_ψ,1 = -2: a double pole at -1 rad/s)."""
    a_psi1: float = -2.0
    """A_ψ,1 of (11) [1/s]. Default -2."""
    b_psi: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    """B_ψ of (12), 1×4. Default e₄: λ₄ drives the yaw acceleration."""

    discount: float = 0.8
    """ν_dis of (19): stride l of the horizon is weighted ν_dis^l. In (0, 1). Default 0.8."""
    weight_r: tuple[float, ...] = _eye_tuple(3, 5.0)
    """R̃_r of (20), 3×3 symmetric row-major, weight of r̃ (22) [1/m²]. Default 5 I."""
    weight_r_lambda: tuple[float, ...] = (0.0,) * 12
    """R̃_r,λ of (20), 3×4 row-major, cross weight of r̃ and λ. Default 0."""
    weight_lambda: tuple[float, ...] = _eye_tuple(4, 0.02)
    """R_λ of (20), 4×4 symmetric positive definite row-major, weight of the virtual input λ.
    Default 0.02 I."""
    weight_final_r: tuple[float, ...] = _eye_tuple(3, 50.0)
    """R_r,f of the Mayer term (21), 3×3 symmetric >= 0 row-major, weight of the distance to a
    stride's end waypoint [1/m²]. It keeps the plan on the path's schedule at every stride end;
    much weaker values let it fall behind at corners and doors, where the collision
    constraints then bind hard and OSQP needs hundreds of iterations. Default 50 I."""
    weight_yaw: float = 1.0
    """q_ψ of (20)-(21), weight of (ψ - ψ_f)² [1/rad²]. > 0. Default 1."""
    linear_r: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """q̃_r of (20), linear weight of r̃. Default 0."""
    linear_lambda: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    """q̃_λ of (20), linear weight of λ. Default 0."""

    coast_blend: float = 0.3
    """μ13 of (22): 1 tracks the waypoints only (reckless); smaller values pull the trajectory
    toward the nearest obstacle point r_O (tactical). In (0, 1]. Default 0.3 (tactical)."""
    coast_standoff_m: float = 0.5
    """Addition to (22): r_O is moved this far [m] from the nearest obstacle point toward the
    stride's waypoint (never past it), so the vehicle is drawn to coast the obstacle at a
    standoff rather than into it (0: the paper's r_O). >= 0. Default 0.5."""
    coast_saturation_1_m: float = 0.5
    """μ14 of (22) [1/m]: the pull of r_O fades as 1/(μ14 d) once the waypoint is farther
    than d = 1/μ14 from it (f_sat). > 0. Default 0.5 (full pull within 2 m)."""
    shelter_distance_m: float = 0.6
    """μ15 of (25) [m]: a boundary waypoint closer than this to O is sheltered and the final
    acceleration is 0 (keep speed). > 0. Default 0.6."""
    open_distance_m: float = 1.5
    """μ16 of (25) [m]: beyond it the final acceleration is μ17; between μ15 and μ16 it grows
    linearly. > μ15. Default 1.5."""
    open_final_accel_m_s2: float = 1.0
    """μ17 of (25) [m/s²]: the final acceleration in the open. > 0 and <= ``max_accel_m_s2``.
    Default 1.0."""
    final_accel_direction_blend: float = 0.5
    """μ18 of (26): 1 points the final acceleration along the segment arriving at the boundary
    waypoint, 0 along the one leaving it. In [0, 1]. Default 0.5."""
    max_yaw_offset_rad: float = 1.5707963267948966
    """ψ_max of (18) [rad]: the yaw stays within ψ_max of ψ_f (the heading to the horizon's end
    waypoint); widened, when the current yaw is farther off (or turning away will take it
    farther before the yaw-acceleration bound can stop it), to that offset plus 0.2 rad so the
    problem stays feasible. In (0, π]. Default π/2."""

    barrier_weight_max: float = 100.0
    """Cap on g_barrier⁻¹ of (23) (addition: the barrier is normalized to 1 at hover, and where
    the previous solution breaches a limit it has no finite inverse). >= 1. Default 100."""
    max_speed_m_s: float = 1.5
    """Addition: bound on each velocity component and on the horizontal speed (an octagon of
    faces at this value, so |ṙ_h| <= 1.08 times it) [m/s] (the paper sets none). > 0.
    Default 1.5: at 2.0 the soak found the vehicle turning back at 2 m/s toward a wall 1 m
    away when a new path reversed it; the tracker brakes at about 2.3 m/s², so 2 m/s needs
    0.87 m to stop, 1.5 m/s 0.49 m (office reckless: a contact at 2.0, none at 1.5)."""
    max_descent_speed_m_s: float = 1.0
    """Addition: bound on the descent rate [m/s] (PX4's MPC_Z_VEL_MAX_DN); climbs keep
    ``max_speed_m_s``. > 0. Default 1.0: generated world 2 (tactical) dived at 1.25 m/s
    toward the floor, 1.9 m/s in all, and could not stop in the room the collision radius
    left."""
    max_accel_m_s2: float = 3.0
    """Addition: box bound on each acceleration component [m/s²]. > 0. Default 3.0."""
    max_jerk_m_s3: float = 15.0
    """Addition: box bound on each jerk component [m/s³], which bounds the body rates. > 0.
    Default 15."""
    max_yaw_rate_rad_s: float = 1.5
    """Addition: box bound on the yaw rate [rad/s]. > 0. Default 1.5."""
    max_yaw_accel_rad_s2: float = 2.0
    """Addition: bound on the yaw acceleration [rad/s²]. A quadrotor yaws by differential rotor
    drag, which is weak: with the default vehicle 2 rad/s² takes about 1 N of differential
    thrust a rotor. > 0. Default 2.0."""
    envelope_constraints: bool = True
    """Addition: impose the tilt and total-thrust limits also as linear constraints on the
    acceleration (a polyhedral cone inside |r̈_h| <= tan(min(φ_max, θ_max)) (g + r̈_z) and bounds
    on r̈_z), so they hold by construction; the barrier (23) then shapes the cost within them.
    Default true."""
    thrust_margin_fraction: float = 0.1
    """With the envelope on, the total thrust is kept this fraction of the per-propeller range
    (T_max - T_min) inside 4 T_min .. 4 T_max, leaving room for the differential thrust of the
    moments. In [0, 0.4]. Default 0.1."""

    corridor_directions: int = 26
    """n_coll of (17): the half-spaces of a path segment's corridor have fixed outward normals,
    the ``corridor_directions`` unit vectors of {-1, 0, 1}³: 6 (faces), 14 (faces and corners),
    18 (faces and edges) or 26 (all). Fixed normals keep the QP's constraint matrix constant
    (only its bounds change), see :mod:`tacflight.trajectory.corridor`. An integer, one of
    6, 14, 18, 26. Default 26."""
    collision_radius_m: float = 0.35
    """Distance [m] the trajectory keeps from every obstacle point (the centre of a voxel in
    O): the vehicle's radius plus half a voxel (0.25 + 0.1, the planner's clearance). > 0.
    Default 0.35."""
    tracking_lag_s: float = 0.15
    """τ [s], addition: the collision constraints (17) hold where the autopilot will have the
    vehicle, not only where the setpoint is: n·(r_j + τ (ṙ_{j-k} - ṙ_j)) <= b, k steps of
    ``tracking_lag_window_s``. An autopilot follows an acceleration change τ late (PX4's
    attitude loop: about 1 / MC_ROLL_P = 0.15 s), so after its setpoint's velocity changed by
    Δv the vehicle runs about τ Δv on along the old velocity until its velocity loop catches
    up: in a braking turn it is that far off toward the obstacle it turns from (measured in
    the SITL: 0.37 m/s behind and 0.15 m off after braking 2.5 m/s² for 0.3 s). Braking
    toward an obstacle, or turning away from it, then starts τ Δv earlier. A constant
    constraint matrix; the lag term is the same time-invariant row in consecutive solves.
    In [0, 1] (0: the paper's constraint). Default 0.15."""
    tracking_lag_window_s: float = 0.5
    """k ΔT [s]: the velocity change of the lag term (``tracking_lag_s``) is over this window
    (PX4's velocity loop, MPC_XY_VEL_P_ACC = 1.8 /s, has caught up with a change after about
    this long). At least one step. Default 0.5."""
    corridor_start_tolerance_m: float = 0.1
    """Addition: over the first stride, a collision face (17) that the initial position lies
    outside of by at most this much [m] is moved out to the initial position, no farther (as
    the other bounds are widened to the initial value there; with ``tracking_lag_s``, to where
    an instant brake would leave the vehicle, τ n·ṙ_0 on along an outward velocity). A vehicle
    a few centimetres outside its corridor (the tracker runs 0.1-0.15 m behind its setpoint in
    turns; a new path starts at a voxel centre) cannot be back inside one step later, and the
    hard QP was infeasible: the vehicle then braked blindly along its velocity. From the second
    stride the corridor holds as built. A slack on the first stride's faces instead (any
    breach up to a bound, at a high cost) made more solves feasible but let a receding horizon
    ride a breach from solve to solve: a reckless mission hit a box in a hairpin turn, softened by
    0.11-0.14 m for a second on end. Here a plan never goes farther out than the vehicle
    already is, or than the quickest stop from its state takes it: a face that stop would
    cross by at most this much (a start inside, moving or accelerating toward the face nearer
    than it can stop) is moved out to the stop's path and 3 cm on, never more than this much,
    step by step over the first stride (each axis braked at the jerk bound within its
    acceleration bounds; a stop, unlike a slack, cannot be ridden from solve to solve). In
    [0, 0.25] (0: the paper's hard constraint from the first step). Default 0.1."""
    corridor_lag: float = 0.0
    """Addition, off by default: when the QP has no usable solution, it is solved once more
    with each step's corridor taken at the arc length a clock slower by 1 + this would have
    reached (1: half as fast), so a step may stay in an earlier segment's corridor while the
    vehicle cannot yet reach the next one (from a hover, 0.14 m beside a door's corridor due
    0.5 s ahead); if that plan is used, the path's clock runs that much slower until the next
    one. Every corridor is clear of obstacles, so the retry is as safe as the first try.
    With 1, the office's tactical mission took 316 s against 308 s, and five soak missions in
    halls of 3.7-3.9 m took 2,920 s against 2,620 s, all covered (seed 0, one run each): it
    stays off until that cost is understood. >= 0. Default 0 (no retry)."""
    clock_reanchor_lead_m: float = 0.1
    """Addition: when the QP has no usable solution and the path's clock is more than this
    [m] ahead of where the plan starts (the arc length of the path point nearest the initial
    position, looked for up to 1 m behind the clock), the clock is set back to there and the
    QP solved once more, warm as the first; if that plan is used, the clock runs on from
    there. Each step's corridor is the segment's that the clock is due on: a vehicle slower
    than its clock (from a hover, braking for a face, turning its yaw) fell 0.07-0.08 m
    further behind every tick, the corridors due beyond the next corner went out of its
    reach, and the QP was infeasible (hall, reckless, first 150 s: 13 failed solves, the clock
    0.24-0.84 m ahead; the successful ones a median 0.09 m behind). Setting the clock back on
    every solve instead (a governor at 0.25 m) halved the failures but slowed whole missions
    by 14-38 %: a clock held back draws the plans slower, which holds it back further. >= 0;
    0 turns the retry off. Default 0.1."""
    corridor_half_width_m: float = 1.0
    """The corridor of a path segment lies within the segment's axis-aligned bounding box grown
    by this much [m]; obstacle points are gathered in it grown by ``collision_radius_m``
    (paper: "built from the map around the planned segment"). > ``collision_radius_m``.
    Default 1.0."""

    osqp_eps_abs: float = 1e-3
    """OSQP's absolute tolerance. > 0. Default 1e-3: every solution is re-simulated and its
    constraints checked exactly before it is used, so OSQP's own certificate need not be
    tight (``tacflight bench mpc --config tactical-greedy``, office tour, ~2,800 solves, with
    ``osqp_max_iter`` 2000: a median 10 warm iterations against 15 at 1e-4, 39 infeasible
    solves against 47, no constraint violation)."""
    osqp_eps_rel: float = 1e-3
    """OSQP's relative tolerance. > 0. Default 1e-3 (see ``osqp_eps_abs``)."""
    osqp_max_iter: int = 2000
    """OSQP's iteration limit; reaching it raises ``MpcInfeasible`` unless the last iterate
    passes the exact check. Integer in [1, 10^6] (OSQP takes a C int). Default 2000: a bound
    on the solve time for the real-time loop. An iteration costs 70-100 µs here, so the
    worst solve takes 0.15-0.2 s (1.5-2 MPC periods) instead of 0.3-0.4 s at 4000; the 1 %
    of bench solves that reach the limit were 0.1 s at the 99th percentile with 2000 and
    1e-3, 0.22 s with 4000 and 1e-4 (a soak running beside the latter). 1000 fails hard
    braking solves under a 0.3 s tracking lag that converge at 1,600-2,000 iterations. An
    iteration count, not OSQP's time limit, so lockstep missions stay reproducible."""
    osqp_check_iter: int = 0
    """Addition, off by default (both bundled presets set 400): a solve that OSQP has neither
    finished nor given up by this many ADMM iterations is paused there, and its iterate
    re-simulated and checked exactly, as the last iterate at ``osqp_max_iter`` is; if every
    constraint holds it is flown, otherwise OSQP runs on from where it stopped (the same
    iterates as one uninterrupted solve, checked again every this many iterations) up to the
    limit. The iterate passes the same check as every solution but is not optimal: the 190
    solves of the office's reckless mission that took 1,000 iterations or more, replayed from
    their warm starts, 89 passed at 400 iterations, their cost a median 0.2 % below the best
    checked iterate's (within the check's tolerance) and at most 2.9 % above it for nine in ten
    (8.1 % at 200 iterations); 69 had not passed by 2,000. With 400, Table I's nine missions
    side by side spent 132 s in OSQP against 170 s, the CPU time per simulated second 0.94 of
    before, failed solves 291 against 295, no collision; generated worlds 1-6, both presets,
    all covered and landed; but generated world 7 (reckless), which the code without pauses
    covers (lowest clearance 0.279 m), collided at 67 s: three paused iterates in a row (400,
    1,200, 800 iterations) on a hard stretch, then seven failed solves in ten ticks (never
    three in a row, so no brake) while the vehicle swung round at up to 1.34 m/s into an
    obstacle. With the brake on 3 failed solves of the last 5 (``guidance.mpc_failure_window``)
    that mission is covered, and the soak of the bundled worlds and generated worlds 1-20 (49
    missions, with the 0.55 m collision radius), side by side with 0: 49 of 49 covered, 0
    collisions either way, OSQP time per simulated second 0.84, CPU time 0.89, failed solves
    3,430 against 3,090, the lowest clearance 0.310 against 0.283 m. A multiple of OSQP's ρ
    adaptation interval, 50 (a pause elsewhere would shift its schedule). 0: no pause, the
    check at the limit only. Default 0."""
    osqp_recovery_max_iter: int = 20000
    """OSQP's iteration limit for the guidance's recovery solve: when a failed solve would give
    the path up (``guidance.mpc_failures_to_hold``) with the vehicle at rest (it holds, so a
    slow solve costs compute only), that last try gets this many iterations first. Generated
    world 5 (reckless, max_tie_fraction 0.25) hovered from 392 s to the 1,800 s timeout 0.59 m
    above the floor: every solve ended at 2,000 iterations with a first-stride corridor face
    broken by 3 cm, and every replan gave the same path; the QP was feasible and OSQP solved it
    in 13,715. Integer in [1, 10^6] (below ``osqp_max_iter``, that is used). Default 20000."""
    recovery_corridor_lag: float = 1.0
    """Addition: the ``corridor_lag`` of the guidance's recovery solve (above) alone, whatever
    ``corridor_lag`` is. Generated world 2 (tactical) hovered 7 cm below its flight ceiling,
    0.14 m beside the corridor of a path's second segment due 0.5 s ahead: every solve from
    the hover was infeasible (not slow), and every replan gave the same path. Taken only where
    the path would be given up otherwise, with the vehicle at rest, it costs no flight time
    elsewhere. >= 0; 0: the recovery solve keeps ``corridor_lag``. Default 1 (half as fast)."""
    weight_update_tolerance: float = 0.1
    """The time-varying weights of (20)-(23) (g_barrier⁻¹ and the blend of (22)) are evaluated
    every solve, but handed to OSQP (which then refactors its KKT matrix) only when one of them
    has moved by more than this fraction since it was last handed over; otherwise the previous
    values are kept and only the vectors change. Targets are always exact. 0 hands them over
    every solve (the paper's letter). >= 0. Default 0.1."""

    def __post_init__(self) -> None:
        p = "trajectory"
        check_positive(f"{p}.dt_s", self.dt_s)
        _check_int(f"{p}.steps_per_stride", self.steps_per_stride, 1, MAX_STEPS_PER_STRIDE)
        _check_int(f"{p}.path_stride", self.path_stride, 1, MAX_PATH_STRIDE)
        if self.horizon_steps > MAX_HORIZON_STEPS:
            _fail(f"{p}.path_stride", f"times {p}.steps_per_stride (the horizon n_t ν_s) must "
                                      f"be <= {MAX_HORIZON_STEPS}, got {self.path_stride} x "
                                      f"{self.steps_per_stride} = {self.horizon_steps}")
        _check_int(f"{p}.replan_steps", self.replan_steps, 1, MAX_HORIZON_STEPS)
        if self.replan_steps > self.horizon_steps:
            _fail(f"{p}.replan_steps", f"must be <= the horizon n_t ν_s = {self.horizon_steps}, "
                                       f"got {self.replan_steps}")
        check_positive(f"{p}.waypoint_spacing_m", self.waypoint_spacing_m)
        check_range(f"{p}.corner_speed_fraction_min", self.corner_speed_fraction_min, 0.0, 1.0,
                    lo_open=True)
        check_range(f"{p}.path_accel_m_s2", self.path_accel_m_s2, 0.0, self.max_accel_m_s2,
                    lo_open=True)
        for name in ("a_r0", "a_r1", "a_r2", "a_r3", "weight_r", "weight_final_r"):
            _check_matrix(f"{p}.{name}", getattr(self, name), 3, 3)
        _check_matrix(f"{p}.b_r", self.b_r, 3, 4)
        _check_matrix(f"{p}.weight_r_lambda", self.weight_r_lambda, 3, 4)
        _check_matrix(f"{p}.weight_lambda", self.weight_lambda, 4, 4)
        _check_matrix(f"{p}.b_psi", self.b_psi, 1, 4)
        _check_matrix(f"{p}.linear_r", self.linear_r, 1, 3)
        _check_matrix(f"{p}.linear_lambda", self.linear_lambda, 1, 4)
        for name in ("a_psi0", "a_psi1"):
            if not math.isfinite(getattr(self, name)):
                _fail(f"{p}.{name}", f"must be finite, got {getattr(self, name)!r}")
        _check_output_model(self)
        check_range(f"{p}.discount", self.discount, 0.0, 1.0, lo_open=True, hi_open=True)
        _check_weights(self)
        check_positive(f"{p}.weight_yaw", self.weight_yaw)
        check_range(f"{p}.coast_blend", self.coast_blend, 0.0, 1.0, lo_open=True)
        check_positive(f"{p}.coast_saturation_1_m", self.coast_saturation_1_m)
        check_nonnegative(f"{p}.coast_standoff_m", self.coast_standoff_m)
        check_positive(f"{p}.shelter_distance_m", self.shelter_distance_m)
        check_positive(f"{p}.open_distance_m", self.open_distance_m)
        if not self.open_distance_m > self.shelter_distance_m:
            _fail(f"{p}.open_distance_m", f"must be > {p}.shelter_distance_m "
                                          f"({self.shelter_distance_m!r}), got "
                                          f"{self.open_distance_m!r}")
        check_positive(f"{p}.max_accel_m_s2", self.max_accel_m_s2)
        check_range(f"{p}.open_final_accel_m_s2", self.open_final_accel_m_s2, 0.0,
                    self.max_accel_m_s2, lo_open=True)
        check_range(f"{p}.final_accel_direction_blend", self.final_accel_direction_blend,
                    0.0, 1.0)
        check_range(f"{p}.max_yaw_offset_rad", self.max_yaw_offset_rad, 0.0, math.pi,
                    lo_open=True)
        check_range(f"{p}.barrier_weight_max", self.barrier_weight_max, 1.0, 1e8)
        check_positive(f"{p}.max_speed_m_s", self.max_speed_m_s)
        check_positive(f"{p}.max_descent_speed_m_s", self.max_descent_speed_m_s)
        check_positive(f"{p}.max_jerk_m_s3", self.max_jerk_m_s3)
        check_positive(f"{p}.max_yaw_rate_rad_s", self.max_yaw_rate_rad_s)
        check_positive(f"{p}.max_yaw_accel_rad_s2", self.max_yaw_accel_rad_s2)
        if not isinstance(self.envelope_constraints, bool):
            _fail(f"{p}.envelope_constraints",
                  f"must be true or false, got {self.envelope_constraints!r}")
        check_range(f"{p}.thrust_margin_fraction", self.thrust_margin_fraction, 0.0, 0.4)
        if isinstance(self.corridor_directions, bool) or not isinstance(
                self.corridor_directions, int) or self.corridor_directions not in (6, 14, 18, 26):
            _fail(f"{p}.corridor_directions", f"must be 6, 14, 18 or 26, got "
                                              f"{self.corridor_directions!r}")
        check_positive(f"{p}.collision_radius_m", self.collision_radius_m)
        check_positive(f"{p}.corridor_half_width_m", self.corridor_half_width_m)
        check_range(f"{p}.corridor_start_tolerance_m", self.corridor_start_tolerance_m, 0.0,
                    0.25)
        check_nonnegative(f"{p}.corridor_lag", self.corridor_lag)
        check_nonnegative(f"{p}.recovery_corridor_lag", self.recovery_corridor_lag)
        check_nonnegative(f"{p}.clock_reanchor_lead_m", self.clock_reanchor_lead_m)
        check_range(f"{p}.tracking_lag_s", self.tracking_lag_s, 0.0, 1.0)
        check_range(f"{p}.tracking_lag_window_s", self.tracking_lag_window_s, self.dt_s,
                    10.0)
        if not self.corridor_half_width_m > self.collision_radius_m:
            _fail(f"{p}.corridor_half_width_m", f"must be > {p}.collision_radius_m "
                                                f"({self.collision_radius_m!r}), got "
                                                f"{self.corridor_half_width_m!r}")
        check_positive(f"{p}.osqp_eps_abs", self.osqp_eps_abs)
        check_positive(f"{p}.osqp_eps_rel", self.osqp_eps_rel)
        _check_int(f"{p}.osqp_max_iter", self.osqp_max_iter, 1, MAX_OSQP_ITER)
        _check_int(f"{p}.osqp_check_iter", self.osqp_check_iter, 0, MAX_OSQP_ITER)
        if self.osqp_check_iter % OSQP_RHO_INTERVAL:
            _fail(f"{p}.osqp_check_iter", f"must be a multiple of {OSQP_RHO_INTERVAL} (OSQP's ρ "
                                          f"adaptation interval), got {self.osqp_check_iter}")
        _check_int(f"{p}.osqp_recovery_max_iter", self.osqp_recovery_max_iter, 1,
                   MAX_OSQP_ITER)
        check_nonnegative(f"{p}.weight_update_tolerance", self.weight_update_tolerance)

    @property
    def horizon_steps(self) -> int:
        """n_t ν_s: the number of MPC steps in the horizon."""
        return self.steps_per_stride * self.path_stride

    @property
    def replan_period_s(self) -> float:
        """The MPC's replanning period [s]: ``replan_steps`` · ΔT."""
        return self.replan_steps * self.dt_s


def _check_output_model(p: TrajectoryParams) -> None:
    """Check the linear model (9)-(12) of ``p``: Ã_r and Ã_ψ Hurwitz, (Ã_r, B̃_r) and
    (Ã_ψ, B̃_ψ) controllable, [B_r; B_ψ] invertible. ``ValueError`` names the field."""
    import numpy as np  # local: the rest of this module needs only the standard library

    blocks = [np.asarray(getattr(p, f"a_r{i}"), dtype=float).reshape(3, 3) for i in range(4)]
    a_r = np.zeros((12, 12))
    a_r[0:9, 3:12] = np.eye(9)
    a_r[9:12, :] = np.hstack(blocks)
    b_r = np.zeros((12, 4))
    b_r[9:12, :] = np.asarray(p.b_r, dtype=float).reshape(3, 4)
    a_psi = np.array([[0.0, 1.0], [p.a_psi0, p.a_psi1]])
    b_psi = np.zeros((2, 4))
    b_psi[1, :] = np.asarray(p.b_psi, dtype=float)
    for name, a in (("a_r0..a_r3", a_r), ("a_psi0, a_psi1", a_psi)):
        worst = float(np.max(np.linalg.eigvals(a).real))
        if not worst < 0.0:
            _fail(f"trajectory.{name}", f"must make the block of (10)/(11) Hurwitz, but an "
                                        f"eigenvalue has real part {worst:.6g} >= 0")
    for name, a, b in (("b_r", a_r, b_r), ("b_psi", a_psi, b_psi)):
        n = a.shape[0]
        ctrb = np.hstack([np.linalg.matrix_power(a, k) @ b for k in range(n)])
        rank = int(np.linalg.matrix_rank(ctrb))
        if rank < n:
            _fail(f"trajectory.{name}", f"must make the pair of (10)-(12) controllable, but the "
                                        f"controllability matrix has rank {rank} < {n}")
    stacked = np.vstack([b_r[9:12, :], b_psi[1:2, :]])
    if np.linalg.cond(stacked) > 1e8:
        _fail("trajectory.b_r", "stacked with trajectory.b_psi must form an invertible 4x4 "
                                "matrix [B_r; B_psi]")


def _check_weights(p: TrajectoryParams) -> None:
    """Check the weights of (20)-(21) as the paper asks. ``ValueError`` names the field."""
    import numpy as np  # local: the rest of this module needs only the standard library

    r_r = np.asarray(p.weight_r, dtype=float).reshape(3, 3)
    r_rl = np.asarray(p.weight_r_lambda, dtype=float).reshape(3, 4)
    r_l = np.asarray(p.weight_lambda, dtype=float).reshape(4, 4)
    r_f = np.asarray(p.weight_final_r, dtype=float).reshape(3, 3)
    for name, mat in (("weight_r", r_r), ("weight_lambda", r_l), ("weight_final_r", r_f)):
        if not np.allclose(mat, mat.T, rtol=0.0, atol=1e-12):
            _fail(f"trajectory.{name}", "must be symmetric")
    if not float(np.min(np.linalg.eigvalsh(r_l))) > 0.0:
        _fail("trajectory.weight_lambda", "must be positive definite")
    if float(np.min(np.linalg.eigvalsh(r_f))) < -1e-12:
        _fail("trajectory.weight_final_r", "must be nonnegative definite")
    schur = r_r - 2.0 * r_rl @ np.linalg.solve(r_l, r_rl.T)
    if not float(np.min(np.linalg.eigvalsh(0.5 * (schur + schur.T)))) > 0.0:
        _fail("trajectory.weight_r", "must make weight_r - 2 weight_r_lambda weight_lambda^-1 "
                                     "weight_r_lambda^T positive definite (paper III-D)")


@dataclass(frozen=True)
class VehicleParams:
    """The quadrotor of (7)-(8): rigid body, X mixer, propeller limits (paper III-A/B, (23)).

    Defaults: a Holybro X500 V2 class quadrotor (500 mm wheelbase, 10" propellers) at 1.5 kg
    all-up. The rotor constants are those of PX4's Gazebo ``x500`` model (motor constant
    8.54858e-6 N/(rad/s)², moment constant 0.016 m, 1000 rad/s maximum, so 8.55 N a rotor);
    its inertia is PX4's x500 value (0.0217, 0.0217, 0.040 kg m² at 2.0 kg) scaled to 1.5 kg.

    Body frame x forward, y left, z up; rotors at ±45°, ±135° from x at ``arm_length_m``,
    numbered as PX4's quad X: 1 front-right (CCW seen from above), 2 rear-left (CCW),
    3 front-left (CW), 4 rear-right (CW).
    """

    mass_kg: float = 1.5
    """m [kg]. > 0. Default 1.5."""
    inertia_xx_kg_m2: float = 0.01625
    """Principal moment of inertia about body x [kg m²]. > 0. Default 0.01625."""
    inertia_yy_kg_m2: float = 0.01625
    """Principal moment of inertia about body y [kg m²]. > 0. Default 0.01625."""
    inertia_zz_kg_m2: float = 0.030
    """Principal moment of inertia about body z [kg m²]. > 0. Default 0.030."""
    arm_length_m: float = 0.25
    """Distance from the centre of mass to each rotor axis [m]. > 0. Default 0.25."""
    rotor_thrust_coeff_n_s2: float = 8.54858e-6
    """k_f: a rotor's thrust is k_f ω² [N/(rad/s)²]. > 0. Default 8.54858e-6 (PX4 x500)."""
    rotor_torque_coeff_n_m_s2: float = 1.367773e-7
    """k_m: a rotor's drag torque is k_m ω² [N m/(rad/s)²]; the yaw moment per newton of thrust
    is k_m / k_f [m]. > 0. Default 1.367773e-7 (0.016 m × k_f)."""
    thrust_min_n: float = 0.4
    """T_min of (23): the least thrust of a spinning propeller [N] (idle). > 0. Default 0.4."""
    thrust_max_n: float = 8.55
    """T_max of (23): a propeller's maximum thrust [N]. > T_min. Default 8.55 (k_f · 1000²)."""
    max_roll_rad: float = 0.6
    """φ_max of (23) [rad]. In (0, π/2). Default 0.6 (34°)."""
    max_pitch_rad: float = 0.6
    """θ_max of (23) [rad]. In (0, π/2). Default 0.6 (34°)."""

    def __post_init__(self) -> None:
        p = "vehicle"
        for name in ("mass_kg", "inertia_xx_kg_m2", "inertia_yy_kg_m2", "inertia_zz_kg_m2",
                     "arm_length_m", "rotor_thrust_coeff_n_s2", "rotor_torque_coeff_n_m_s2",
                     "thrust_min_n", "thrust_max_n"):
            check_positive(f"{p}.{name}", getattr(self, name))
        if not self.thrust_max_n > self.thrust_min_n:
            _fail(f"{p}.thrust_max_n", f"must be > {p}.thrust_min_n ({self.thrust_min_n!r}), "
                                       f"got {self.thrust_max_n!r}")
        hover = self.mass_kg * 9.80665 / 4.0
        if not self.thrust_min_n < hover < self.thrust_max_n:
            _fail(f"{p}.thrust_max_n", f"and {p}.thrust_min_n must bracket the hover thrust "
                                       f"m g / 4 = {hover:.4g} N, got {self.thrust_min_n!r} .. "
                                       f"{self.thrust_max_n!r}")
        for name in ("max_roll_rad", "max_pitch_rad"):
            check_range(f"{p}.{name}", getattr(self, name), 0.0, math.pi / 2,
                        lo_open=True, hi_open=True)

    @property
    def hover_thrust_n(self) -> float:
        """Each propeller's thrust in hover, m g / 4 [N] (g = 9.80665 m/s²)."""
        return self.mass_kg * 9.80665 / 4.0

    @property
    def yaw_moment_per_thrust_m(self) -> float:
        """k_m / k_f [m]: the yaw moment of one newton of rotor thrust."""
        return self.rotor_torque_coeff_n_m_s2 / self.rotor_thrust_coeff_n_s2


# --------------------------------------------------------------------------------------------
# Guidance: the loop that wires map, goals, LPA* and the MPC (tacflight/guidance.py)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GuidanceParams:
    """The guidance loop (:class:`tacflight.guidance.Guidance`): rates, take-off, landing and
    timeouts. Times are on the caller's clock [s]."""

    replan_rate_hz: float = 2.0
    """Rate [Hz] at which the map's changes go to the planner (one distance transform), the
    goal is checked (Algorithm 1) and the path is checked or replanned; sooner when the path
    is blocked or finished. > 0. Default 2 (an EDT of a paper-size map costs ~20 ms)."""
    setpoint_rate_hz: float = 50.0
    """Rate [Hz] at which each MPC solution is sampled into setpoints (MAVLink wants >= 20 Hz).
    > 0. Default 50."""
    takeoff_climb_speed_m_s: float = 0.8
    """Climb speed [m/s] from the floor to the home point's height. > 0. Default 0.8."""
    takeoff_tolerance_m: float = 0.15
    """Take-off (and the return) is complete within this distance [m] of the home point.
    > 0. Default 0.15."""
    initial_scan_rad: float = 6.283185307179586
    """Yaw turned on the spot after take-off, before the first goal [rad] (the forward camera
    sees around; 0 skips it). >= 0. Default 2π."""
    scan_yaw_rate_rad_s: float = 0.8
    """Yaw rate of that scan [rad/s]. > 0. Default 0.8."""
    land_speed_m_s: float = 0.4
    """Descent speed when landing [m/s]. > 0. Default 0.4."""
    land_detect_s: float = 1.0
    """Landed when the vertical speed has stayed below 0.1 m/s this long [s] while descending
    (PX4's land detector, simplified). > 0. Default 1."""
    home_tolerance_m: float = 0.3
    """The return ends (landing starts) within this distance [m] of the home point once the
    vehicle is at rest there (slower than 0.05 m/s for 0.5 s; the path home ends on the home
    point), or within twice this distance 5 s after the path home ended (a vehicle that
    settles just outside). > 0. Default 0.3."""
    goal_timeout_s: float = 60.0
    """A goal not reached (nor mapped) within this time [s] is given up (a new one is
    selected). > 0. Default 60."""
    max_goal_retries: int = 8
    """New goals tried in one replanning tick after ``GoalUnreachable`` before waiting for
    the next tick. Integer in [1, 1000]. Default 8."""
    state_reset_distance_m: float = 0.08
    """The MPC starts each solve from its own previous solution (a smooth reference) unless
    that is farther than this [m] from the measured position; then from the measured state
    (and the path's clock from where the vehicle is along the path). > 0. Default 0.08: with
    0.5 the MPC went on planning from where it wanted the vehicle to be while the tracker ran
    0.2-0.3 m wide of it in fast turns (generated worlds 10 and 14: contacts at 1.2 and
    1.8 m/s); with 0.15 the tracker's 0.1-0.15 m lag in turns (PX4's default gains) went
    unseen until the vehicle was already inside the collision radius (soak: worlds 7, 10, 11,
    14, 15, contacts after the MPC could no longer start there). 0.08: soak 40 of 40."""
    mpc_failures_to_hold: int = 3
    """A failed MPC solve is flown past on the last plan (its remaining part) until this many
    of the last ``mpc_failure_window`` solves have failed; then the vehicle brakes, holds and
    the path is replanned from where it is. Integer in [1, 100]. Default 3."""
    mpc_failure_window: int = 5
    """The solves (MPC ticks) over which ``mpc_failures_to_hold`` failures are counted;
    equal to it: failures in a row. Integer in [``mpc_failures_to_hold``, 100]. Default 5:
    with failures in a row (3 of 3) a run of failed solves that alternate with successes
    never braked (generated world 7, reckless, with ``trajectory.osqp_check_iter`` 400: seven
    failures in ten ticks, the vehicle 0.11 m off its setpoint into an obstacle)."""

    flight_floor_below_home_m: float = 0.7
    """The planner keeps to a band of heights: voxels whose centre lies more than this [m]
    below the home point are blocked (a forward camera cannot see what lies under the
    vehicle). > 0. Default 0.7."""
    flight_ceiling_above_home_m: float = 1.0
    """... and voxels more than this [m] above the home point (nor what lies above it).
    > 0. Default 1.0."""

    cover_in_band_only: bool = True
    """Cover, for the shelter terms (κ of (3)/(5) in the path cost and r_O of (22) in the
    MPC), is the part of O whose voxel centres lie in the flight band (walls, furniture,
    pillars at the heights flown), not the floor or the ceiling
    (:mod:`tacflight.mapping.cover`). Addition: the paper measures these terms to all of O; at
    1.2 m above a mapped floor every voxel of the band is then 1.2-1.4 m from O, inside the
    shelter band [μ6, μ7], κ is near its minimum everywhere and nothing pulls a path toward a
    wall. False: all of O, as the paper. Collision avoidance always uses all of O, and so do
    the MPC's distance bands (24)-(26): measured to cover, open floor counted as "open"
    (beyond μ16), the tactical preset accelerated there to its 1.5 m/s limit (1.76 m/s flown,
    with the tracker's lag) and hit a pillar it passed at that speed (soak, generated world
    4); with the floor counted the bands never call a flight-height point open indoors, and
    the vehicle keeps the path clock's speed the soaks have validated. Default true."""

    planning_margin_m: float = 0.15
    """Extra clearance [m] the guidance asks of the planner on top of
    ``planning.clearance_m``: the distance field LPA* sees is this much smaller (voxels in O
    stay at 0), so paths keep room for the MPC's and the tracker's deviations. >= 0.
    Default 0.15."""

    unseen_above_band_is_obstacle: bool = True
    """Unseen space above the flight band counts as an obstacle: the unexplored voxels whose
    centre lies more than ``flight_ceiling_above_home_m`` above the home point are O for the
    planner's hard clearance and for the MPC's collision constraints (not for the shelter
    cost). The vehicle never flies there, but a forward camera does not see straight up: a
    ceiling beam just above the band, not yet seen, would otherwise be grazed by a vehicle
    near the top of the band (measured: the daemon on test_room). With it the vehicle keeps
    the clearance from space above the band until it has seen that space (from afar).
    Default true."""

    stop_short_of_unseen: bool = True
    """Every MPC horizon that would reach unseen space along the path ends at rest at least
    ``trajectory.collision_radius_m`` short of it (the path's arc length to its first
    unexplored voxel), so the vehicle can always stop in space it has seen: a forward camera
    turned away from the direction of flight, or an occluded corner, can no longer bring an
    obstacle into view too late to stop (measured: the reckless preset on generated world 18
    at 1.6 m/s). Default true."""
    stop_short_of_unseen_beside: bool = True
    """With ``stop_short_of_unseen``, the horizon also ends short of where the path comes
    nearer than ``trajectory.collision_radius_m`` to an unexplored voxel of the flight band
    beside it (for a goal whose first path starts nearer, nearer than that start less half a
    voxel, and at least the planner's clearance): the planner and the MPC keep their distance
    from occupied voxels only, and a box face the camera, turned away, had not seen was free
    space to them (generated world 4, reckless: the path's last 0.3 m went back toward it, and
    the vehicle hit it at 0.45 m/s). It costs the tactical preset, which flies near cover,
    look-arounds and creeps beside cover it has not seen. False: only the path's own voxels
    count. Default true."""
    unseen_stall_s: float = 1.0
    """A vehicle held short of unseen space (``stop_short_of_unseen``) that has stood still
    this long [s] turns on the spot (the short way toward what it waits to see, at
    ``scan_yaw_rate_rad_s``, until the way ahead is seen or after ``initial_scan_rad``, at
    least a full turn) to look around, then goes on; held again at the same place
    (the camera cannot see what it waits for: straight above or below) it creeps on at
    ``creep_speed_m_s``. > 0. Default 1."""
    creep_speed_m_s: float = 0.3
    """Speed [m/s] at which the limit of ``stop_short_of_unseen`` moves into unseen space
    when looking around did not open the way (the last resort, so the mission goes on). > 0.
    Default 0.3."""

    view_goals: bool = True
    """Partitions the planner cannot reach (along the ceiling of a hall taller than the flight
    band) are aimed at from a viewpoint: a reachable voxel from which the camera's vertical
    field of view takes them in (:class:`tacflight.exploration.ViewCone`). False: they are
    left out of goal selection and coverage, as Algorithm 1 has it. Default true."""
    view_fov_fraction: float = 0.8
    """Fraction of the camera's half vertical field of view and of its range that a viewpoint
    uses (so the target is inside the image, not on its edge). In (0, 1]. Default 0.8."""

    def __post_init__(self) -> None:
        p = "guidance"
        for name in ("replan_rate_hz", "setpoint_rate_hz", "takeoff_climb_speed_m_s",
                     "takeoff_tolerance_m", "scan_yaw_rate_rad_s", "land_speed_m_s",
                     "land_detect_s", "home_tolerance_m", "goal_timeout_s",
                     "state_reset_distance_m", "flight_floor_below_home_m",
                     "flight_ceiling_above_home_m", "unseen_stall_s", "creep_speed_m_s"):
            check_positive(f"{p}.{name}", getattr(self, name))
        check_nonnegative(f"{p}.initial_scan_rad", self.initial_scan_rad)
        check_nonnegative(f"{p}.planning_margin_m", self.planning_margin_m)
        _check_int(f"{p}.max_goal_retries", self.max_goal_retries, 1, MAX_ATTEMPTS)
        _check_int(f"{p}.mpc_failures_to_hold", self.mpc_failures_to_hold, 1,
                   MAX_MPC_FAILURE_WINDOW)
        _check_int(f"{p}.mpc_failure_window", self.mpc_failure_window, 1,
                   MAX_MPC_FAILURE_WINDOW)
        if self.mpc_failure_window < self.mpc_failures_to_hold:
            _fail(f"{p}.mpc_failure_window",
                  f"must be >= {p}.mpc_failures_to_hold ({self.mpc_failures_to_hold}), "
                  f"got {self.mpc_failure_window}")
        check_range(f"{p}.view_fov_fraction", self.view_fov_fraction, 0.0, 1.0, lo_open=True)
        for flag in ("unseen_above_band_is_obstacle", "stop_short_of_unseen",
                     "stop_short_of_unseen_beside", "view_goals", "cover_in_band_only"):
            if not isinstance(getattr(self, flag), bool):
                _fail(f"{p}.{flag}", f"must be true or false, got {getattr(self, flag)!r}")


# --------------------------------------------------------------------------------------------
# The whole configuration and its loader
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Config:
    """Every component's parameters; one TOML table per field."""

    map: MapParams = field(default_factory=MapParams)
    camera: CameraParams = field(default_factory=CameraParams)
    exploration: ExplorationParams = field(default_factory=ExplorationParams)
    planning: PlanningParams = field(default_factory=PlanningParams)
    trajectory: TrajectoryParams = field(default_factory=TrajectoryParams)
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    guidance: GuidanceParams = field(default_factory=GuidanceParams)


def _convert(name: str, value: Any, hint: Any) -> Any:
    """Check ``value`` from TOML against the type ``hint`` and convert it; name it on failure."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(hint)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _convert(name, value, option)
            except ValueError as exc:
                errors.append(str(exc))
        raise ValueError(errors[0] if errors else f"{name} has an unsupported type")
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, list | tuple):
            _fail(name, f"must be an array, got {type(value).__name__} {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(f"{name}[{i}]", v, args[0]) for i, v in enumerate(value))
        if len(value) != len(args):
            _fail(name, f"must have {len(args)} entries, got {len(value)}")
        pairs = zip(value, args, strict=True)
        return tuple(_convert(f"{name}[{i}]", v, a) for i, (v, a) in enumerate(pairs))
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            _fail(name, f"must be a number, got {type(value).__name__} {value!r}")
        if isinstance(value, int) and abs(value) > sys.float_info.max:
            _fail(name, "must be a finite number, got an integer beyond float range")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            _fail(name, f"must be an integer, got {type(value).__name__} {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            _fail(name, f"must be true or false, got {type(value).__name__} {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            _fail(name, f"must be a string, got {type(value).__name__} {value!r}")
        return value
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, Mapping):
            _fail(name, f"must be a table, got {type(value).__name__}")
        return from_table(hint, value, name)  # type: ignore[arg-type]
    raise TypeError(f"{name}: unsupported parameter type {hint!r}")


def from_table(cls: type[T], table: Mapping[str, Any], prefix: str) -> T:
    """Build the dataclass ``cls`` from a TOML table, checking keys and types.

    ``prefix`` is the dotted name of the table (``"map"``) used in error messages. Keys not in
    the table take the dataclass defaults.
    """
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(table) - names)
    if unknown:
        where = f"{prefix}." if prefix else ""
        _fail(
            f"{where}{unknown[0]}",
            f"is not a known parameter (known: {', '.join(sorted(names))})",
        )
    kwargs = {
        key: _convert(f"{prefix}.{key}" if prefix else key, value, hints[key])
        for key, value in table.items()
    }
    return cls(**kwargs)


def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def resolve_config_path(name_or_path: str | Path) -> Path:
    """A config path: an existing file, or the name of a bundled preset in ``config/``."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    for candidate in (CONFIG_DIR / path, CONFIG_DIR / f"{path}.toml"):
        if candidate.is_file():
            return candidate
    raise ValueError(
        f"config file {str(name_or_path)!r} not found (nor as a preset in {CONFIG_DIR})"
    )


def read_table(path: Path, _seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """Read a TOML file, following ``extends`` chains, into one merged table."""
    path = path.resolve()
    if path in _seen:
        raise ValueError(f"{path}: 'extends' loops back to itself")
    try:
        with path.open("rb") as fh:
            table = tomllib.load(fh)
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, RecursionError) as exc:
        # RecursionError: tomllib on absurdly nested arrays; UnicodeDecodeError: not UTF-8.
        raise ValueError(f"{path}: not valid TOML: {type(exc).__name__}: {exc}"[:400]) from None
    parents = table.pop("extends", [])
    if isinstance(parents, str):
        parents = [parents]
    if not (isinstance(parents, list) and all(isinstance(p, str) for p in parents)):
        raise ValueError(f"{path}: extends must be a string or an array of strings")
    merged: dict[str, Any] = {}
    for parent in parents:
        parent_path = path.parent / parent
        if not parent_path.is_file():
            parent_path = resolve_config_path(parent)
        merged = _merge(merged, read_table(parent_path, (*_seen, path)))
    return _merge(merged, table)


def parse_override(text: str) -> dict[str, Any]:
    """One parameter override, ``TABLE.FIELD=VALUE`` (``exploration.min_unexplored_voxels=20``,
    ``trajectory.max_speed_m_s=1.2``, ``guidance.view_goals=false``), as the nested table it
    stands for, to merge over a config file's (as PX4's ``param set`` over its defaults).

    VALUE is read as a TOML value: a number, ``true`` / ``false``, an array (``[0.1, 0.2]``) or
    a quoted string; a bare word that is none of those is taken as a string. Raises
    ``ValueError`` naming what is wrong; whether the field exists and takes that value is
    checked when the config is built, with the field's name.
    """
    key, sep, value = text.partition("=")
    parts = [part.strip() for part in key.split(".")]
    value = value.strip()
    if not sep or not value or len(parts) < 2 or not all(parts):
        raise ValueError(f"an override must be TABLE.FIELD=VALUE, got {text!r}")
    try:
        parsed: Any = tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        if not value.replace("-", "").replace("_", "").isalnum():
            raise ValueError(f"{'.'.join(parts)}: {value!r} is not a value (a number, true or "
                             f"false, an array, or a quoted string)") from None
        parsed = value
    for part in reversed(parts):
        parsed = {part: parsed}
    return dict(parsed)


def load_config(name_or_path: str | Path | None = None,
                overrides: Sequence[str] = ()) -> Config:
    """Load a :class:`Config` from a TOML file or bundled preset name; ``None`` gives defaults.
    ``overrides``: ``TABLE.FIELD=VALUE`` strings (:func:`parse_override`) applied over it, in
    order.

    Raises ``ValueError`` naming the field for an unknown key, a wrong type or a bad value.
    """
    table: dict[str, Any] = {}
    where = "defaults"
    if name_or_path is not None:
        path = resolve_config_path(name_or_path)
        table, where = read_table(path), str(path)
    for override in overrides:
        table = _merge(table, parse_override(override))
    if overrides:
        where += " with " + " ".join(overrides)
    if not table:
        return Config()
    try:
        return from_table(Config, table, "")
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
