"""The SITL as MAVSDK (4.x, the C++ library's Python bindings) sees it, over loopback UDP with
the SITL in its own process (``python -m sitl``): discovery, telemetry (position, armed state,
flight mode, landed state, health), the take-off altitude parameter, arming, take-off, Offboard
with position and with velocity setpoints, the failsafe Hold when the setpoints stop, landing
and the auto-disarm. A pymavlink listener on the SITL's second (ground station) link watches
the heartbeat's system_status, which MAVSDK does not expose."""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import pytest

# mavsdk is in the test extra: a missing one is an error, not a skip.
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import (
    OffboardAsync,
    PositionNedYaw,
    VelocityNedYaw,
)
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync

from sitl.autopilot import FlightMode as SitlMode
from sitl.autopilot import MavState
from tacflight.lifeline import child_env
from tests.sitl.test_mavlink_sitl import MavClient

REPO = Path(__file__).resolve().parents[2]
SPEEDUP = 3.0
"""The SITL runs 3x real time (MAVSDK's own timeouts are wall clock and tolerate it)."""

T = TypeVar("T")


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def sitl_process(api_port: int, gcs: MavClient) -> Iterator[subprocess.Popen[bytes]]:
    """``python -m sitl`` sending to MAVSDK on ``api_port`` (onboard streams) and to the
    pymavlink listener ``gcs`` (normal streams); stopped with SIGTERM."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl", "--mavlink", f"udp://127.0.0.1:{api_port}",
         "--mavlink", gcs.url + "?streams=normal", "--zenoh", "off", "--speedup", str(SPEEDUP),
         "--log-level", "WARNING"],
        cwd=REPO, env=child_env({**os.environ, "PYTHONPATH": str(REPO)}))
    try:
        yield proc
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            assert proc.wait(15) == 0
        except subprocess.TimeoutExpired:
            proc.kill()
            raise


async def until(stream: AsyncIterator[T], pred: Callable[[T], bool], timeout: float) -> T:
    """The first item of a MAVSDK subscription satisfying ``pred`` (wall ``timeout`` [s])."""

    async def first() -> T:
        async with contextlib.aclosing(stream) as items:  # type: ignore[type-var]
            async for item in items:
                if pred(item):
                    return item
        raise AssertionError("subscription ended")

    return await asyncio.wait_for(first(), timeout)


class Drone:
    """A MAVSDK connection to the SITL and its plugins."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.mavsdk = Mavsdk(Configuration.create_with_component_type(
            ComponentType.GROUND_STATION))
        self.handle: Any = None
        self.system: Any = None

    async def connect(self) -> None:
        self.handle = await self.mavsdk.add_any_connection(f"udpin://127.0.0.1:{self.port}")
        if self.system is None:
            self.system = await self.mavsdk.first_autopilot(timeout_s=10)
            assert self.system is not None, "no autopilot discovered"
            self.telemetry = TelemetryAsync(self.system)
            self.action = ActionAsync(self.system)
            self.offboard = OffboardAsync(self.system)

    async def disconnect(self) -> None:
        await self.mavsdk.remove_connection(self.handle)

    def close(self) -> None:
        self.mavsdk.destroy()


@contextlib.asynccontextmanager
async def drone(port: int) -> AsyncIterator[Drone]:
    d = Drone(port)
    try:
        await d.connect()
        yield d
    finally:
        d.close()


def test_discovery_telemetry_parameters_and_arming():
    port = _free_udp_port()
    with MavClient() as gcs, sitl_process(port, gcs):
        async def scenario() -> None:
            started = time.monotonic()
            async with drone(port) as d:
                discovered = time.monotonic() - started
                assert discovered < 10
                tel = d.telemetry
                position = await until(tel.subscribe_position(), lambda p: True, 10)
                assert position.latitude_deg == pytest.approx(47.397742, abs=1e-6)
                assert position.longitude_deg == pytest.approx(8.545594, abs=1e-6)
                assert position.absolute_altitude_m == pytest.approx(488.0, abs=0.05)
                assert position.relative_altitude_m == pytest.approx(0.0, abs=0.05)
                assert await until(tel.subscribe_armed(), lambda a: True, 10) is False
                mode = await until(tel.subscribe_flight_mode(), lambda m: True, 10)
                assert mode == FlightMode.POSCTL
                assert await until(tel.subscribe_landed_state(), lambda s: True, 10) \
                    == LandedState.ON_GROUND
                assert await until(tel.subscribe_in_air(), lambda s: True, 10) is False
                health = await until(tel.subscribe_health(), lambda h: h.is_armable, 10)
                assert health.is_global_position_ok and health.is_local_position_ok
                assert health.is_home_position_ok
                home = await until(tel.subscribe_home(), lambda h: True, 10)
                assert home.latitude_deg == pytest.approx(47.397742, abs=1e-6)
                battery = await until(tel.subscribe_battery(), lambda b: True, 10)
                assert battery.remaining_percent > 90
                assert await d.action.get_takeoff_altitude() == pytest.approx(2.5)
                await d.action.set_takeoff_altitude(1.5)
                assert await d.action.get_takeoff_altitude() == pytest.approx(1.5)
                await d.action.arm()
                await until(tel.subscribe_armed(), lambda a: a, 5)
                await d.action.disarm()
                await until(tel.subscribe_armed(), lambda a: not a, 5)

        asyncio.run(scenario())


@pytest.mark.slow
def test_take_off_offboard_position_and_velocity_failsafe_hold_land_and_disarm():
    port = _free_udp_port()
    with MavClient() as gcs, sitl_process(port, gcs):
        async def scenario() -> None:
            async with drone(port) as d:
                tel, action, offboard = d.telemetry, d.action, d.offboard
                await until(tel.subscribe_health(), lambda h: h.is_armable, 10)
                await action.set_takeoff_altitude(2.0)
                await action.arm()
                await until(tel.subscribe_armed(), lambda a: a, 5)
                await action.takeoff()
                await until(tel.subscribe_in_air(), lambda a: a, 10)
                await until(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 15)
                up = await until(tel.subscribe_position(), lambda p: True, 5)
                assert up.relative_altitude_m == pytest.approx(2.0, abs=0.1)

                # Offboard with a position setpoint (NED, from the boot pose): 3 m north,
                # 2 m east, 2 m up, facing east
                await offboard.set_position_ned(PositionNedYaw(3.0, 2.0, -2.0, 90.0))
                await offboard.start()
                await until(tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 5)
                assert await offboard.is_active()

                def at(n: float, e: float, d_: float, tol: float = 0.15):
                    return lambda pv: (math.dist((pv.position.north_m, pv.position.east_m,
                                                  pv.position.down_m), (n, e, d_)) < tol
                                       and math.hypot(pv.velocity.north_m_s,
                                                      pv.velocity.east_m_s) < 0.15)

                await until(tel.subscribe_position_velocity_ned(), at(3.0, 2.0, -2.0), 15)
                heading = await until(tel.subscribe_heading(), lambda h: True, 5)
                assert heading.heading_deg == pytest.approx(90.0, abs=3.0)

                # ... then with a velocity setpoint: 1 m/s west
                await offboard.set_velocity_ned(VelocityNedYaw(0.0, -1.0, 0.0, 90.0))
                moving = await until(tel.subscribe_velocity_ned(),
                                     lambda v: abs(v.east_m_s + 1.0) < 0.1, 10)
                assert abs(moving.north_m_s) < 0.15 and abs(moving.down_m_s) < 0.15
                await until(tel.subscribe_position_velocity_ned(),
                            lambda pv: pv.position.east_m < 0.0, 10)

                # Stop the setpoints (the link goes silent): the failsafe holds, CRITICAL
                since = gcs.mark()
                await d.disconnect()
                held = gcs.wait("HEARTBEAT", lambda m: m.custom_mode ==
                                SitlMode.HOLD.custom_mode, since=since, timeout=5)
                assert held.system_status == MavState.CRITICAL and held.base_mode & 128
                texts = [m.text for m in gcs.received("STATUSTEXT", since)]
                assert any("Failsafe" in t for t in texts)
                await d.connect()
                await until(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 5)
                assert await until(tel.subscribe_in_air(), lambda a: True, 5)

                # Land and auto-disarm
                await action.land()
                await until(tel.subscribe_flight_mode(), lambda m: m == FlightMode.LAND, 5)
                await until(tel.subscribe_landed_state(),
                            lambda s: s == LandedState.ON_GROUND, 20)
                await until(tel.subscribe_armed(), lambda a: not a, 10)
                down = await until(tel.subscribe_position(), lambda p: True, 5)
                assert down.relative_altitude_m == pytest.approx(0.0, abs=0.05)
                ok = gcs.wait("HEARTBEAT", timeout=5)
                assert ok.system_status == MavState.STANDBY  # the failsafe ended on disarm

        asyncio.run(scenario())
