"""The mapping benchmark runs end to end through the CLI (a small, quick configuration)."""

import json
from pathlib import Path

import pytest

from tacflight.cli import main


def test_mapping_bench_writes_its_figures(tmp_path: Path, capsys) -> None:
    out = tmp_path / "mapping.json"
    argv = ["bench", "mapping", "--world", "test_room", "--width", "80", "--height", "60",
            "--frames", "4", "--repeat", "1", "--json", str(out)]
    assert main(argv) == 0
    figures = json.loads(out.read_text())
    printed = capsys.readouterr().out
    for key in ("tacflight_points_per_s", "octomap_points_per_s", "speedup", "occupied_iou",
                "free_iou"):
        assert key in figures
        assert f"{key}:" in printed
    assert figures["points"] == 4 * 80 * 60
    assert figures["speedup"] > 0
    # Agreement is not a timing: both maps see the same frames and must largely agree.
    assert figures["occupied_iou"] > 0.9
    assert figures["free_iou"] > 0.9
    # The capped distance field beside the full one: the same within the cap, every frame.
    assert figures["distance_cap_mismatches"] == 0
    assert 1.0 < figures["distance_cap_m"] < 3.0
    assert figures["distance_cap_speedup"] > 0


def test_bad_world_is_a_clear_error(capsys) -> None:
    assert main(["bench", "mapping", "--world", "no_such_world"]) == 2
    assert "no_such_world" in capsys.readouterr().err


def test_no_command_prints_help(capsys) -> None:
    assert main([]) == 2
    assert "bench" in capsys.readouterr().out


def test_unknown_bench_is_rejected() -> None:
    with pytest.raises(SystemExit):
        main(["bench", "nope"])
