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
