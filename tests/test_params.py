"""Parameters: defaults, TOML loading, and errors that name the field."""

import typing
from pathlib import Path

import pytest

from tacflight.params import (
    CONFIG_DIR,
    CameraParams,
    Config,
    MapParams,
    TrajectoryParams,
    load_config,
    parse_override,
)


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_defaults_are_valid() -> None:
    config = Config()
    assert config.map.voxel_size_m == 0.2
    assert config.camera.width_px == 160
    assert load_config(None) == config


def test_loads_values_and_converts_ints_to_floats(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        "c.toml",
        "[map]\nvoxel_size_m = 1\nbounds_min_m = [0, 0, 0]\nbounds_max_m = [4, 3, 2.5]\n"
        "[camera]\nwidth_px = 320\nheight_px = 240\n",
    )
    config = load_config(path)
    assert config.map.voxel_size_m == 1.0
    assert isinstance(config.map.voxel_size_m, float)
    assert config.map.bounds_max_m == (4.0, 3.0, 2.5)
    assert (config.camera.width_px, config.camera.height_px) == (320, 240)


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("[map]\nvoxel_sz = 0.2\n", "map.voxel_sz"),
        ("[mapp]\nvoxel_size_m = 0.2\n", "mapp"),
        ("[map]\nvoxel_size_m = 'big'\n", "map.voxel_size_m"),
        ("[map]\nvoxel_size_m = -0.2\n", "map.voxel_size_m"),
        ("[map]\nvoxel_size_m = true\n", "map.voxel_size_m"),
        ("[map]\nbounds_min_m = [0, 0]\n", "map.bounds_min_m"),
        ("[map]\nbounds_min_m = [0, 0, 0]\nbounds_max_m = [5, 5, 0.1]\n", "map.bounds_max_m"),
        ("[camera]\nwidth_px = 160.5\n", "camera.width_px"),
        ("[camera]\nhfov_deg = 180\n", "camera.hfov_deg"),
        ("[camera]\nmin_range_m = 9\n", "camera.min_range_m"),
        ("[map]\nlog_odds_miss = 0.4\n", "map.log_odds_miss"),
        ("[map]\ndepth_noise_std_m = -0.01\n", "map.depth_noise_std_m"),
        ("[map]\ndepth_noise_margin_sigmas = -1\n", "map.depth_noise_margin_sigmas"),
        ("[map]\nmax_hit_noise_voxels = 0\n", "map.max_hit_noise_voxels"),
        ("[map]\nfar_hit_noise_voxels = 0.2\n", "map.far_hit_noise_voxels"),
        ("[map]\nfar_hit_noise_voxels = -1\n", "map.far_hit_noise_voxels"),
        ("[map]\nfar_hit_returns = 0\n", "map.far_hit_returns"),
        ("[map]\nfar_hit_returns = 1.5\n", "map.far_hit_returns"),
        ("[guidance]\nview_fov_fraction = 1.5\n", "guidance.view_fov_fraction"),
        ("[guidance]\nview_goals = 1\n", "guidance.view_goals"),
        ("[exploration]\nmax_tie_fraction = 0\n", "exploration.max_tie_fraction"),
        ("[exploration]\nmax_tie_voxels = -1\n", "exploration.max_tie_voxels"),
        ("[exploration]\nmax_tie_voxels = 2.5\n", "exploration.max_tie_voxels"),
        ("[exploration]\nmin_unexplored_voxels = -1\n", "exploration.min_unexplored_voxels"),
        ("[guidance]\nmpc_failure_window = 2\n", "guidance.mpc_failure_window"),
        ("[guidance]\nmpc_failures_to_hold = 6\n", "guidance.mpc_failure_window"),
        ("[guidance]\nmpc_failures_to_hold = 0\n", "guidance.mpc_failures_to_hold"),
    ],
)
def test_bad_field_fails_with_its_name(tmp_path: Path, text: str, field: str) -> None:
    path = write(tmp_path, "bad.toml", text)
    with pytest.raises(ValueError, match=rf"\b{field.replace('.', '[.]')}\b"):
        load_config(path)


def test_constructor_validates_too() -> None:
    with pytest.raises(ValueError, match="camera.max_range_m"):
        CameraParams(max_range_m=0.0)
    with pytest.raises(ValueError, match="map.hit_offset_m"):
        MapParams(hit_offset_m=0.1)


def test_extends_merges_key_by_key(tmp_path: Path) -> None:
    write(tmp_path, "base.toml", "[map]\nvoxel_size_m = 0.1\n[camera]\nwidth_px = 64\n")
    write(tmp_path, "mid.toml", "[camera]\nheight_px = 48\n")
    top = write(
        tmp_path, "top.toml", 'extends = ["base.toml", "mid.toml"]\n[camera]\nwidth_px = 80\n'
    )
    config = load_config(top)
    assert config.map.voxel_size_m == 0.1
    assert (config.camera.width_px, config.camera.height_px) == (80, 48)


def test_extends_loop_is_an_error(tmp_path: Path) -> None:
    write(tmp_path, "a.toml", 'extends = "b.toml"\n')
    b = write(tmp_path, "b.toml", 'extends = "a.toml"\n')
    with pytest.raises(ValueError, match="loops"):
        load_config(b)


def test_missing_file_and_bad_toml(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="not found"):
        load_config(tmp_path / "nope.toml")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_config(write(tmp_path, "x.toml", "[map\n"))


def test_every_bundled_config_loads() -> None:
    files = [p for p in CONFIG_DIR.rglob("*.toml") if not {"worlds", "service"} & set(p.parts)]
    for path in files:
        load_config(path)
    # The daemon's configs are tacflight configs plus [service], [mavlink], [zenoh].
    from tacflight.service.config import load_daemon_config

    for path in CONFIG_DIR.glob("service/*.toml"):
        load_daemon_config(path)


def test_camera_intrinsics() -> None:
    camera = CameraParams(width_px=640, height_px=480, hfov_deg=90.0)
    assert camera.fx_px == pytest.approx(320.0)
    assert camera.cx_px == pytest.approx(319.5)
    assert camera.vfov_deg == pytest.approx(2 * 36.8698976, rel=1e-6)


# --------------------------------------------------------------------------------------------
# Integer fields: every one has an upper bound (issue #8)
# --------------------------------------------------------------------------------------------

SECTIONS = typing.get_type_hints(Config)

INT_BOUNDS = {
    "camera.width_px": 4096,
    "camera.height_px": 4096,
    "map.far_hit_returns": 65535,
    "exploration.split_min_explored_voxels": 2**31 - 1,
    "exploration.max_tie_voxels": 2**31 - 1,
    "exploration.min_unexplored_voxels": 2**31 - 1,
    "exploration.min_progress_voxels": 2**31 - 1,
    "exploration.max_stalled_attempts": 1000,
    "planning.max_expansions": 2**31 - 1,
    "trajectory.steps_per_stride": 1000,
    "trajectory.path_stride": 100,
    "trajectory.replan_steps": None,  # <= the horizon n_t ν_s (30 by default)
    "trajectory.corridor_directions": None,  # one of 6, 14, 18, 26
    "trajectory.osqp_max_iter": 1_000_000,
    "trajectory.osqp_recovery_max_iter": 1_000_000,
    "trajectory.osqp_check_iter": 1_000_000,  # and a multiple of 50
    "guidance.max_goal_retries": 1000,
    "guidance.mpc_failures_to_hold": None,  # <= mpc_failure_window (5 by default), <= 100
    "guidance.mpc_failure_window": 100,  # and >= mpc_failures_to_hold
}
"""Every integer field of :class:`Config` and its largest accepted value (None: a bound that
depends on other fields, or a set of values)."""


def _int_fields(cls: type) -> set[str]:
    return {name for name, hint in typing.get_type_hints(cls).items() if hint is int}


def _build(dotted: str, value: object) -> object:
    section, name = dotted.split(".")
    return SECTIONS[section](**{name: value})


def test_every_integer_field_has_a_bound_under_test() -> None:
    found = {f"{section}.{name}" for section, cls in SECTIONS.items()
             for name in _int_fields(cls)}
    assert found == set(INT_BOUNDS)


TOO_LARGE = [(dotted, value) for dotted, bound in sorted(INT_BOUNDS.items())
             for value in sorted({*([bound + 1] if bound is not None else []),
                                  2**31, 2**40, 2**63 - 1})]


@pytest.mark.parametrize(("dotted", "too_large"), TOO_LARGE)
def test_a_too_large_integer_fails_naming_the_field(tmp_path: Path, dotted: str,
                                                    too_large: int) -> None:
    section, name = dotted.split(".")
    pattern = rf"\b{dotted.replace('.', '[.]')}\b"
    path = write(tmp_path, "big.toml", f"[{section}]\n{name} = {too_large}\n")
    with pytest.raises(ValueError, match=pattern):
        load_config(path)
    with pytest.raises(ValueError, match=pattern):
        _build(dotted, too_large)


@pytest.mark.parametrize("dotted", sorted(k for k, v in INT_BOUNDS.items() if v is not None))
def test_the_bound_itself_is_accepted(dotted: str) -> None:
    params = _build(dotted, INT_BOUNDS[dotted])
    assert getattr(params, dotted.split(".")[1]) == INT_BOUNDS[dotted]


@pytest.mark.parametrize("dotted", sorted(INT_BOUNDS))
@pytest.mark.parametrize("value", [True, False, 2.0, "8"])
def test_an_integer_field_rejects_bools_floats_and_strings(tmp_path: Path, dotted: str,
                                                          value: object) -> None:
    pattern = rf"\b{dotted.replace('.', '[.]')}\b"
    with pytest.raises(ValueError, match=pattern):
        _build(dotted, value)
    section, name = dotted.split(".")
    text = {True: "true", False: "false", 2.0: "2.0", "8": '"8"'}[value]
    with pytest.raises(ValueError, match=pattern):
        load_config(write(tmp_path, "t.toml", f"[{section}]\n{name} = {text}\n"))


def test_the_horizon_is_bounded_and_replan_steps_by_it() -> None:
    assert TrajectoryParams(steps_per_stride=100, path_stride=100).horizon_steps == 10_000
    with pytest.raises(ValueError, match=r"trajectory[.]path_stride .*10000"):
        TrajectoryParams(steps_per_stride=1000, path_stride=11)
    with pytest.raises(ValueError, match=r"trajectory[.]replan_steps"):
        TrajectoryParams(replan_steps=31)
    assert TrajectoryParams(replan_steps=30).replan_steps == 30


def test_camera_bound_matches_the_wire_format() -> None:
    from tacflight import wire

    assert wire.MAX_SIDE_PX == 4096
    CameraParams(width_px=wire.MAX_SIDE_PX, height_px=wire.MAX_SIDE_PX)
    with pytest.raises(ValueError, match="camera.width_px"):
        CameraParams(width_px=wire.MAX_SIDE_PX + 1)


PRESET_FILES = sorted(p for p in CONFIG_DIR.rglob("*.toml")
                      if not {"worlds", "service"} & set(p.relative_to(CONFIG_DIR).parts))


def test_the_presets_are_found() -> None:
    names = {p.relative_to(CONFIG_DIR).as_posix() for p in PRESET_FILES}
    assert {"tactical-greedy.toml", "reckless-systematic.toml"} <= names


@pytest.mark.parametrize("path", PRESET_FILES, ids=lambda p: p.relative_to(CONFIG_DIR).as_posix())
def test_each_bundled_preset_loads_within_the_bounds(path: Path) -> None:
    config = load_config(path)
    assert config.camera.width_px <= 4096 and config.trajectory.osqp_max_iter <= 1_000_000


def test_defaults_are_within_the_bounds() -> None:
    config = Config()
    for dotted, bound in INT_BOUNDS.items():
        section, name = dotted.split(".")
        value = getattr(getattr(config, section), name)
        assert isinstance(value, int) and not isinstance(value, bool)
        assert bound is None or value <= bound, dotted


@pytest.mark.parametrize("text, table", [
    ("trajectory.max_speed_m_s=1.2", {"trajectory": {"max_speed_m_s": 1.2}}),
    (" exploration . min_unexplored_voxels = 20 ", {"exploration": {"min_unexplored_voxels": 20}}),
    ("guidance.view_goals=false", {"guidance": {"view_goals": False}}),
    ("map.bounds_min_m=[0, -1, 0.5]", {"map": {"bounds_min_m": [0, -1, 0.5]}}),
    ('a.b="x y"', {"a": {"b": "x y"}}),
    ("a.b=some-word_2", {"a": {"b": "some-word_2"}}),  # a bare word is a string
    ("a.b.c=1", {"a": {"b": {"c": 1}}}),
])
def test_an_override_is_the_table_it_names(text: str, table: dict) -> None:
    assert parse_override(text) == table


@pytest.mark.parametrize("text, message", [
    ("trajectory.max_speed_m_s", "TABLE.FIELD=VALUE"),
    ("max_speed_m_s=1", "TABLE.FIELD=VALUE"),
    ("trajectory..x=1", "TABLE.FIELD=VALUE"),
    ("trajectory.max_speed_m_s=", "TABLE.FIELD=VALUE"),
    ("trajectory.max_speed_m_s=1.2.3", "trajectory.max_speed_m_s: '1.2.3' is not a value"),
])
def test_a_malformed_override_names_what_is_wrong(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message.replace(".", r"\.").replace("(", r"\(")):
        parse_override(text)


def test_overrides_apply_over_the_preset_in_order() -> None:
    base = load_config("tactical-greedy")
    cfg = load_config("tactical-greedy", ["trajectory.max_speed_m_s=1.1",
                                          "exploration.min_unexplored_voxels=20",
                                          "trajectory.max_speed_m_s=1.3"])
    assert cfg.trajectory.max_speed_m_s == 1.3 and cfg.exploration.min_unexplored_voxels == 20
    # Everything else is the preset's, the rest of the overridden tables included.
    assert cfg.trajectory.dt_s == base.trajectory.dt_s
    assert cfg.planning == base.planning and cfg.exploration.coverage_ratio == 0.97
    assert load_config(None, ["map.voxel_size_m=0.25"]).map.voxel_size_m == 0.25
    assert load_config("tactical-greedy", []) == base


@pytest.mark.parametrize("override, field", [
    ("trajectory.bogus=1", "trajectory.bogus"),
    ("trajectory.max_speed_m_s=fast", "trajectory.max_speed_m_s"),
    ("exploration.min_unexplored_voxels=2.5", "exploration.min_unexplored_voxels"),
    ("trajectory.max_speed_m_s=-1", "trajectory.max_speed_m_s"),
])
def test_a_bad_override_fails_naming_the_field_and_the_override(override: str, field: str
                                                                 ) -> None:
    with pytest.raises(ValueError, match=field.replace(".", r"\.")) as err:
        load_config("tactical-greedy", [override])
    assert f"with {override}" in str(err.value)
