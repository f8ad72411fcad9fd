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
import tomllib
import types
import typing
from collections.abc import Mapping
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
    """Image width [px]. Default 160."""
    height_px: int = 120
    """Image height [px]. Default 120."""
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
            value = getattr(self, name)
            if not (isinstance(value, int) and 1 <= value <= 8192):
                _fail(f"camera.{name}", f"must be an integer in [1, 8192], got {value!r}")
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
    partition with the most unexplored voxels. 0 is greedy, 1 proximal. In [0, 1]. Default 0.5."""
    min_half_edge_m: float = 0.4
    """μ3: a partition is split only while half its smallest edge is >= μ3 [m]. > 0.
    Default 0.4 (two voxels of 0.2 m)."""
    split_min_explored_voxels: int = 50
    """μ4: a partition is split if it holds >= μ4 explored voxels (or see μ5). Integer >= 0.
    Default 50."""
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
    partition counts as stalled. Integer >= 1. Default 1."""
    max_stalled_attempts: int = 2
    """After this many stalled attempts on the same partition its unexplored voxels are retired
    (counted as explored from then on), so hidden volumes such as the inside of a solid
    obstacle cannot keep the mission going forever. Integer >= 1. Default 2."""

    def __post_init__(self) -> None:
        check_range("exploration.coverage_ratio", self.coverage_ratio, 0.0, 1.0,
                    lo_open=True, hi_open=True)
        check_range("exploration.proximity_weight", self.proximity_weight, 0.0, 1.0)
        check_positive("exploration.min_half_edge_m", self.min_half_edge_m)
        _check_int("exploration.split_min_explored_voxels", self.split_min_explored_voxels, 0)
        check_range("exploration.split_min_occupied_ratio", self.split_min_occupied_ratio,
                    0.0, 1.0, lo_open=True, hi_open=True)
        check_nonnegative("exploration.heading_weight", self.heading_weight)
        _check_int("exploration.min_progress_voxels", self.min_progress_voxels, 1)
        _check_int("exploration.max_stalled_attempts", self.max_stalled_attempts, 1)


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
    (the search keeps its state and resumes on the next call). Integer >= 1. Default 2e6."""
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
        _check_int("planning.max_expansions", self.max_expansions, 1)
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


def _check_int(name: str, value: int, lo: int) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``value`` is an integer >= ``lo``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < lo:
        _fail(name, f"must be an integer >= {lo}, got {value!r}")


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
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from exc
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


def load_config(name_or_path: str | Path | None = None) -> Config:
    """Load a :class:`Config` from a TOML file or bundled preset name; ``None`` gives defaults.

    Raises ``ValueError`` naming the field for an unknown key, a wrong type or a bad value.
    """
    if name_or_path is None:
        return Config()
    path = resolve_config_path(name_or_path)
    try:
        return from_table(Config, read_table(path), "")
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
