"""The per-stage wall-time figures (tacflight.timing)."""

from __future__ import annotations

import time

import pytest

from tacflight.timing import StageTimes, describe_spent, format_summary


def test_summary_against_hand_computed_figures() -> None:
    times = StageTimes()
    for seconds in (0.001, 0.003, 0.002, 0.010):
        times.add("mpc", seconds)
    times.add("map", 0.5)
    s = times.summary()
    assert list(s) == ["mpc", "map"]  # in the order first seen
    mpc = s["mpc"]
    assert mpc["calls"] == 4
    assert mpc["total_s"] == pytest.approx(0.016)
    assert mpc["mean_ms"] == pytest.approx(4.0)
    assert mpc["p50_ms"] == pytest.approx(2.5)  # between the two middle calls
    assert mpc["p99_ms"] == pytest.approx(3.0 + 0.97 * 7.0)  # numpy's linear interpolation
    assert mpc["max_ms"] == pytest.approx(10.0)
    assert s["map"]["calls"] == 1 and s["map"]["p99_ms"] == pytest.approx(500.0)
    assert times.total_s("mpc") == pytest.approx(0.016)
    assert times.total_s("never") == 0.0


def test_a_stage_is_timed_also_when_it_raises() -> None:
    times = StageTimes()
    with pytest.raises(RuntimeError), times.stage("replan"):
        time.sleep(0.02)
        raise RuntimeError("planner failed")
    s = times.summary()["replan"]
    assert s["calls"] == 1
    assert s["total_s"] >= 0.02


def test_format_summary_shows_each_stage_and_its_share() -> None:
    times = StageTimes()
    times.add("osqp", 0.25)
    text = format_summary(times.summary(), wall_s=1.0)
    line = next(row for row in text.splitlines() if row.startswith("osqp"))
    assert "25.0%" in line and "250.00" in line
    assert format_summary(times.summary()).splitlines()[1].split()[3] == "-"


def test_a_window_takes_the_percentiles_of_the_last_calls_and_totals_of_all() -> None:
    times = StageTimes()
    for ms in range(1, 101):  # 1 ... 100 ms
        times.add("mpc", ms / 1e3)
    recent = times.summary(last=10)["mpc"]
    assert recent["window_calls"] == 10
    assert recent["p50_ms"] == pytest.approx(95.5)  # of 91 ... 100
    assert recent["max_ms"] == pytest.approx(100.0)
    assert recent["calls"] == 100 and recent["mean_ms"] == pytest.approx(50.5)  # of all
    everything = times.summary()["mpc"]
    assert everything["window_calls"] == 100 and everything["p50_ms"] == pytest.approx(50.5)


def test_keep_bounds_what_is_held_not_the_counts() -> None:
    times = StageTimes(keep=5)
    for ms in range(1, 101):
        times.add("map", ms / 1e3)
    s = times.summary()["map"]
    assert 5 <= s["window_calls"] < 10  # trimmed to the latest 5 once it holds 10
    assert s["max_ms"] == pytest.approx(100.0)
    assert s["calls"] == 100 and s["total_s"] == pytest.approx(5.05)
    assert times.total_s("map") == pytest.approx(5.05)
    assert times.summary(last=5)["map"]["p50_ms"] == pytest.approx(98.0)
    with pytest.raises(ValueError, match="keep"):
        StageTimes(keep=0)


def test_totals_are_each_stages_wall_time_so_far() -> None:
    times = StageTimes(keep=1)
    assert times.totals() == {}
    times.add("mpc", 0.25)
    times.add("osqp", 0.2)
    times.add("mpc", 0.5)
    times.add("mpc", 0.125)  # beyond keep: still in the total
    assert times.totals() == {"mpc": 0.875, "osqp": 0.2}


def test_describe_spent_names_the_stages_that_grew_and_the_counters_that_moved() -> None:
    before = {"map": 0.5, "replan": 2.0, "mpc": 4.0, "osqp": 3.0}
    after = {"map": 0.5, "replan": 2.021, "mpc": 4.8, "osqp": 3.79, "path": 0.004}
    text = describe_spent(0.84, before, after, ("map", "replan", "mpc"),
                          {"mpc_solves": 10, "mpc_recovery_solves": 0, "frames": 3},
                          {"mpc_solves": 11, "mpc_recovery_solves": 1, "frames": 3})
    # Largest first, unchanged stages left out; what the top stages leave is "outside".
    assert text == ("mpc 800 ms, osqp 790 ms, replan 21 ms, path 4 ms, outside stages 19 ms; "
                    "mpc_solves +1, mpc_recovery_solves +1")


def test_describe_spent_of_time_outside_every_stage() -> None:
    same = {"mpc": 1.0}
    assert describe_spent(3.0, same, dict(same), ("mpc",)) == "outside stages 3000 ms"

