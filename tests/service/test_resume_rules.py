"""When a restarted daemon may take a flying vehicle back: only from a recent checkpoint of a
mission it was flying (a pilot's flight, or an old checkpoint, is not its to take over)."""

from __future__ import annotations

import asyncio
import dataclasses
import time
from types import SimpleNamespace

import numpy as np

from tacflight.messages import VehicleState, quat_from_euler
from tacflight.service.checkpoint import MissionCheckpoint, checkpoint_path, save_checkpoint
from tacflight.service.config import load_daemon_config
from tacflight.service.daemon import RESUME_MAX_AGE_S, FlightDaemon


class _FakeLink:
    """Just enough of VehicleLink: an armed vehicle hovering at 1 m."""

    autopilot = "px4"
    connected = True

    def __init__(self) -> None:
        self.heartbeat = SimpleNamespace(armed=True, mode="HOLD", external_control=False)
        self.modes: list[str] = []

    def state(self, *a):
        return VehicleState(10.0, np.array([0.5, 0.5, 1.0]), np.zeros(3),
                            quat_from_euler(0.0, 0.0, 0.0), np.zeros(3))

    def vehicle_time_s(self, *a):
        return 10.0

    async def set_mode(self, name: str) -> bool:
        self.modes.append(name)
        return True


def _daemon(tmp_path) -> FlightDaemon:
    cfg = load_daemon_config(None)
    cfg = dataclasses.replace(cfg, service=dataclasses.replace(
        cfg.service, checkpoint_dir=str(tmp_path), map_min_m=(-2.0, -2.0, -0.4),
        map_max_m=(2.0, 2.0, 2.0)))
    return FlightDaemon(cfg, link=_FakeLink(), zenoh_session=object())


def _write(d: FlightDaemon, *, mission: str, age_s: float) -> None:
    from tacflight.guidance import Guidance

    g = Guidance(d.config.core, (d.sp.map_min_m, d.sp.map_max_m), (0.0, 0.0, 1.2))
    p = g.map.params
    state = np.zeros(g.map.shape, np.uint8)
    state[3:6, 3:6, 3:6] = 1
    save_checkpoint(checkpoint_path(d.sp.checkpoint_dir, d.sp.vehicle_id), state,
                    p.bounds_min_m, p.bounds_max_m, g.map.voxel_size_m,
                    MissionCheckpoint(phase="explore", mission=mission,
                                      home_enu_m=(0.0, 0.0, 1.2), sequence=4,
                                      written_unix_s=time.time() - age_s))


def test_a_recent_checkpoint_of_our_flight_is_resumed(tmp_path):
    d = _daemon(tmp_path)
    _write(d, mission="explore", age_s=3.0)
    assert asyncio.run(d._try_resume())
    assert d.guidance is not None and int(np.count_nonzero(d.guidance.map.state)) == 27
    assert d.link.modes == ["offboard"]


def test_an_old_checkpoint_does_not_take_over_a_flying_vehicle(tmp_path):
    d = _daemon(tmp_path)
    _write(d, mission="explore", age_s=RESUME_MAX_AGE_S + 30.0)
    assert not asyncio.run(d._try_resume())
    assert d.guidance is None and d.link.modes == []


def test_a_finished_mission_is_not_resumed(tmp_path):
    d = _daemon(tmp_path)
    _write(d, mission="land", age_s=3.0)
    assert not asyncio.run(d._try_resume())
    assert d.link.modes == []
