"""``tacflight bench mpc`` runs end to end through the CLI (a short flight in a small world)."""

import json
from pathlib import Path

from tacflight.cli import main


def test_mpc_bench_writes_its_figures(tmp_path: Path, capsys) -> None:
    out = tmp_path / "mpc.json"
    argv = ["bench", "mpc", "--world", "test_room", "--max-time", "6", "--cold-every", "3",
            "--fresh-every", "20", "--json", str(out)]
    assert main(argv) == 0
    figures = json.loads(out.read_text())
    printed = capsys.readouterr().out
    for key in ("horizon_steps", "period_s", "solve_p50_s", "solve_p99_s", "p99_over_period",
                "cold_p50_s", "warm_speedup", "constraint_violations"):
        assert key in figures
        assert f"{key}:" in printed
    assert figures["horizon_steps"] == 30
    assert figures["solves"] == 60
    assert figures["flight_time_s"] > 5.9
    # Not timings: the flight itself must be clean.
    assert figures["constraint_violations"] == 0
    assert figures["infeasible"] == 0
    assert figures["min_clearance_m"] > 0.25
    assert figures["warm_speedup"] > 0 and figures["cold_iterations_p50"] > 0
    assert figures["warm_speedup_same_rho"] > 0 and figures["cold_same_rho_p50_s"] > 0
    assert figures["cold_same_rho_iterations_p50"] > 0
