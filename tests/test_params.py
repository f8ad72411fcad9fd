"""Parameters: defaults, TOML loading, and errors that name the field."""

from pathlib import Path

import pytest

from tacflight.params import CONFIG_DIR, CameraParams, Config, MapParams, load_config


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
