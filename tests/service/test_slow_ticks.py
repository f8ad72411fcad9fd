"""A slow guidance tick is counted and logged with what it spent its time on (the stages that
grew, the time outside them, the guidance counters it moved), at most one line per interval."""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np

import tacflight.service.daemon as daemon_mod
from tacflight.guidance import GuidanceCounters, Phase
from tacflight.messages import Setpoint, VehicleState, quat_from_euler
from tacflight.service.daemon import FlightDaemon
from tacflight.timing import StageTimes
from tests.service.test_holds import _moving_setpoint
from tests.service.test_resume_rules import _daemon


class _SlowGuidance:
    """Just enough of Guidance: a step that spends ``sleep_s`` in its ``mpc`` stage and counts
    a recovery solve."""

    phase = Phase.EXPLORE

    def __init__(self, sleep_s: float) -> None:
        self.sleep_s = sleep_s
        self.times = StageTimes()
        self.counters = GuidanceCounters()

    def on_depth(self, frame, pose) -> None:
        self.counters.frames += 1

    def step(self, t: float, state: VehicleState) -> Setpoint:
        with self.times.stage("mpc"):
            time.sleep(self.sleep_s)
        self.counters.mpc_solves += 1
        self.counters.mpc_recovery_solves += 1
        return _moving_setpoint(t, np.zeros(3), np.zeros(3))

    def planned_setpoints(self) -> list[Setpoint]:
        return []


def _with_slow_tick(d: FlightDaemon, slow_tick_s: float, time_scale: float = 1.0) -> None:
    d.sp = dataclasses.replace(d.sp, slow_tick_s=slow_tick_s, time_scale=time_scale)


def _state() -> VehicleState:
    return VehicleState(1.0, np.zeros(3), np.zeros(3), quat_from_euler(0, 0, 0), np.zeros(3))


def test_a_slow_tick_is_counted_and_logged_with_its_stages_and_counters(tmp_path, caplog):
    d = _daemon(tmp_path)
    _with_slow_tick(d, 0.05)
    g = _SlowGuidance(0.08)
    with caplog.at_level(logging.WARNING, logger="tacflight.daemon"):
        d._guidance_tick(g, 1.0, _state(), None, True)
    assert d.counters.slow_ticks == 1
    lines = [r.getMessage() for r in caplog.records if "slow guidance tick" in r.getMessage()]
    assert len(lines) == 1, lines
    line = lines[0]
    assert "service.slow_tick_s 0.05 s" in line
    assert ": mpc " in line and "outside stages" in line
    assert "mpc_solves +1, mpc_recovery_solves +1" in line
    assert d.counters.max_guidance_tick_s >= 0.08


def test_a_fast_tick_is_not_logged_and_zero_turns_the_log_off(tmp_path, caplog):
    d = _daemon(tmp_path)
    _with_slow_tick(d, 0.5)
    with caplog.at_level(logging.WARNING, logger="tacflight.daemon"):
        d._guidance_tick(_SlowGuidance(0.01), 1.0, _state(), None, True)
        _with_slow_tick(d, 0.0)
        d._guidance_tick(_SlowGuidance(0.06), 1.0, _state(), None, True)
    assert d.counters.slow_ticks == 0
    assert not [r for r in caplog.records if "slow guidance tick" in r.getMessage()]


def test_the_threshold_is_on_the_vehicle_clock(tmp_path):
    # 0.03 s of wall time at time_scale 10 is 0.3 s of the sped-up vehicle's clock; at 1 it
    # is 0.03 s, a fifth of the threshold (room for a loaded machine's late wake-up).
    d = _daemon(tmp_path)
    _with_slow_tick(d, 0.15, time_scale=10.0)
    d._guidance_tick(_SlowGuidance(0.03), 1.0, _state(), None, True)
    assert d.counters.slow_ticks == 1
    _with_slow_tick(d, 0.15, time_scale=1.0)
    d._guidance_tick(_SlowGuidance(0.03), 1.0, _state(), None, True)
    assert d.counters.slow_ticks == 1


def test_slow_ticks_within_the_interval_are_counted_in_the_next_line(tmp_path, caplog,
                                                                     monkeypatch):
    d = _daemon(tmp_path)
    _with_slow_tick(d, 0.01)
    g = _SlowGuidance(0.02)
    monkeypatch.setattr(daemon_mod, "SLOW_TICK_LOG_INTERVAL_S", 3600.0)
    with caplog.at_level(logging.WARNING, logger="tacflight.daemon"):
        for _ in range(3):
            d._guidance_tick(g, 1.0, _state(), None, True)
        monkeypatch.setattr(daemon_mod, "SLOW_TICK_LOG_INTERVAL_S", 0.0)
        d._guidance_tick(g, 1.0, _state(), None, True)
    lines = [r.getMessage() for r in caplog.records if "slow guidance tick" in r.getMessage()]
    assert d.counters.slow_ticks == 4
    assert len(lines) == 2, lines
    assert "more since" not in lines[0]
    assert "(2 more since the last of these lines)" in lines[1]
