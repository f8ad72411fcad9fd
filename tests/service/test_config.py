"""The daemon config: the shipped file loads, every bad field fails at start-up by name, and
key material never shows."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tacflight.params import CONFIG_DIR
from tacflight.service.config import load_daemon_config

SHIPPED = CONFIG_DIR / "service" / "tacflight.toml"


def _write(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "tacflight.toml"
    path.write_text(f'extends = "{SHIPPED}"\n' + body)
    return path


def test_shipped_config_loads():
    cfg = load_daemon_config(SHIPPED)
    assert cfg.service.vehicle_id == "uav1"
    assert cfg.mavlink.url == "udpin://127.0.0.1:14540"
    assert cfg.service.setpoint_rate_hz >= 20
    assert cfg.core.trajectory.collision_radius_m > 0
    assert cfg.source.endswith("tacflight.toml")


def test_defaults_without_a_file():
    cfg = load_daemon_config(None)
    assert cfg.service.auto_start is True
    assert cfg.mavlink.signing_key() is None


@pytest.mark.parametrize(("body", "field"), [
    ("[service]\nsetpoint_rate_hz = 5.0\n", "service.setpoint_rate_hz"),
    ("[service]\nvehicle_id = \"a/b\"\n", "service.vehicle_id"),
    ("[service]\nmap_max_m = [1.0, 1.0]\n", "service.map_max_m"),
    ("[service]\nmap_min_m = [0.0, 0.0, 0.5]\n", "service.map_min_m"),
    ("[service]\ncheckpoint_interval_s = -1.0\n", "service.checkpoint_interval_s"),
    ("[service]\nslow_tick_s = -0.1\n", "service.slow_tick_s"),
    ("[service]\nno_such_key = 1\n", "service.no_such_key"),
    ("[service]\nauto_start = \"yes\"\n", "service.auto_start"),
    ("[mavlink]\nurl = \"carrier-pigeon://x\"\n", "mavlink.url"),
    ("[mavlink]\nsystem_id = 300\n", "mavlink.system_id"),
    ("[mavlink]\nsigning_key_hex = \"abc\"\n", "mavlink.signing_key_hex"),
    ("[planning]\nclearance_m = -1.0\n", "planning.clearance_m"),
])
def test_bad_field_is_named(tmp_path, body, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        load_daemon_config(_write(tmp_path, body))


def test_signing_key_file_is_read_and_never_shown(tmp_path):
    key = "ab" * 32
    keyfile = tmp_path / "mavlink.key"
    keyfile.write_text(key + "\n")
    cfg = load_daemon_config(_write(tmp_path, f'[mavlink]\nsigning_key_file = "{keyfile}"\n'))
    assert cfg.mavlink.signing_key() == bytes.fromhex(key)
    inline = load_daemon_config(_write(tmp_path, f'[mavlink]\nsigning_key_hex = "{key}"\n'))
    assert key not in repr(inline)
    keyfile.write_text("cd" * 31)
    with pytest.raises(ValueError, match="signing_key_file") as exc:
        cfg.mavlink.signing_key()
    assert "cd" * 31 not in str(exc.value)


def test_run_fails_at_start_up_with_the_field_name(tmp_path):
    path = _write(tmp_path, "[service]\nguidance_rate_hz = 0.0\n")
    proc = subprocess.run([sys.executable, "-m", "tacflight.cli", "run", "--config", str(path)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "service.guidance_rate_hz" in proc.stderr
    ok = subprocess.run([sys.executable, "-m", "tacflight.cli", "run", "--check", "--config",
                         str(SHIPPED)], capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0, ok.stderr


# Integer fields: every one has an upper bound (issue #8). The [map], [planning], ... tables
# of the preset are tests/test_params.py's.

SERVICE_INT_BOUNDS = {
    "service.planner_failures_to_hold": (1, 1000),
    "mavlink.system_id": (1, 255),
    "mavlink.component_id": (1, 255),
}
"""Every integer field of [service], [mavlink] and [zenoh] and its range."""


def test_every_service_integer_field_has_a_bound_under_test():
    import typing

    from tacflight.service.config import MavlinkParams, ServiceParams
    from tacflight.service.zenoh_io import ZenohParams

    found = {f"{table}.{name}" for table, cls in (("service", ServiceParams),
                                                  ("mavlink", MavlinkParams),
                                                  ("zenoh", ZenohParams))
             for name, hint in typing.get_type_hints(cls).items() if hint is int}
    assert found == set(SERVICE_INT_BOUNDS)


@pytest.mark.parametrize(("field", "value"), [
    (field, value) for field, (lo, hi) in SERVICE_INT_BOUNDS.items()
    for value in (hi + 1, 2**31, 2**40, 2**63 - 1, lo - 1)])
def test_an_integer_out_of_range_is_named(tmp_path, field, value):
    table, name = field.split(".")
    with pytest.raises(ValueError, match=rf"{field.replace('.', '[.]')} must be an integer in"):
        load_daemon_config(_write(tmp_path, f"[{table}]\n{name} = {value}\n"))


@pytest.mark.parametrize("field", sorted(SERVICE_INT_BOUNDS))
def test_an_integer_field_takes_its_bounds_and_rejects_bools_and_floats(tmp_path, field):
    from tacflight.service.config import MavlinkParams, ServiceParams

    table, name = field.split(".")
    lo, hi = SERVICE_INT_BOUNDS[field]
    for value in (lo, hi):
        cfg = load_daemon_config(_write(tmp_path, f"[{table}]\n{name} = {value}\n"))
        assert getattr(getattr(cfg, table), name) == value
    cls = {"service": ServiceParams, "mavlink": MavlinkParams}[table]
    for bad in (True, 2.0, "2"):
        with pytest.raises(ValueError, match=field.replace(".", r"\.")):
            cls(**{name: bad})
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        load_daemon_config(_write(tmp_path, f"[{table}]\n{name} = true\n"))


def test_shipped_config_and_defaults_are_within_the_bounds():
    for cfg in (load_daemon_config(SHIPPED), load_daemon_config(None)):
        for field, (lo, hi) in SERVICE_INT_BOUNDS.items():
            table, name = field.split(".")
            assert lo <= getattr(getattr(cfg, table), name) <= hi
        assert cfg.core.trajectory.osqp_max_iter <= 1_000_000
