"""The daemon's MAVLink edge (:mod:`tacflight.service.mavlink`): URLs; the parser, clock and
pose-buffer units; the link against the bundled PX4-like SITL (discovery, state against the
SITL's truth, TIMESYNC against its clock at 1x and sped up, ready-to-arm, an offboard flight
to 1.5 m and landing, signing with the right and a wrong key); against an ArduCopter-like peer
written here over TCP (streams requested, and again after a reconnect; EKF before
ready-to-arm; GUIDED, arm, NAV_TAKEOFF param7; setpoints checked numerically in NED; the
peer's refusals); garbage, non-finite and stale input; and a serial port on a pty pair."""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import math
import os
import random
import socket
import time
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from sitl.mavlink_io import LinkConfig
from sitl.server import SitlConfig
from tacflight.messages import Setpoint, VehicleState, quat_from_euler, quat_to_euler
from tacflight.service.frames import quat_enu_flu_to_ned_frd, rates_flu_to_frd
from tacflight.service.mavlink import (
    LinkParams,
    LinkUrl,
    StateBuffer,
    TimeSync,
    VehicleLink,
    parse_link_url,
)
from tacflight.service.mavlink.codec import PacketParser
from tests.sitl.test_mavlink_sitl import SitlThread

KEY = hashlib.sha256(b"tacflight link key").digest()
WRONG_KEY = hashlib.sha256(b"some other key").digest()


def run(coro: Awaitable[Any], timeout: float = 60.0) -> Any:
    """Run ``coro`` on a fresh event loop, failing after ``timeout`` wall seconds."""
    async def bounded() -> Any:
        return await asyncio.wait_for(coro, timeout)

    return asyncio.run(bounded())


def setpoint(position, vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0), yaw=0.0,
             yaw_rate=math.nan) -> Setpoint:
    return Setpoint(time_s=0.0, position_enu_m=np.asarray(position, dtype=float),
                    vel_enu_m_s=np.asarray(vel, dtype=float),
                    acc_enu_m_s2=np.asarray(acc, dtype=float), yaw_rad=yaw,
                    yaw_rate_rad_s=yaw_rate, thrust_n=0.0, quat_wxyz=np.array([1.0, 0, 0, 0]),
                    roll_rad=0.0, pitch_rad=0.0, body_rates_rad_s=np.zeros(3),
                    rotor_thrusts_n=np.zeros(4))


def encoder(system: int = 1, component: int = 1, key: bytes | None = None) -> mav.MAVLink:
    enc = mav.MAVLink(None, system, component)
    if key is not None:
        enc.signing.secret_key = key
        enc.signing.sign_outgoing = True
        enc.signing.timestamp = int((time.time() - 1420070400) * 100_000)
    return enc


def pack(enc: mav.MAVLink, msg: Any) -> bytes:
    buf = bytes(msg.pack(enc))
    enc.seq = (enc.seq + 1) % 256
    if enc.signing.sign_outgoing:
        enc.signing.timestamp += 1
    return buf


def px4_heartbeat(armed: bool = False) -> Any:
    return mav.MAVLink_heartbeat_message(2, 12, 81 | (128 if armed else 0), 3 << 16,
                                         4 if armed else 3, 3)


def decode_all(data: bytes) -> list[Any]:
    parser = PacketParser(datagram=False)
    return [m for m in parser.feed(data) if m.get_type() != "BAD_DATA"]


# --------------------------------------------------------------------------------------------
# URLs and parameters
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("url", "expected"), [
    ("udpin://127.0.0.1:14540", LinkUrl("udpin", "127.0.0.1", 14540)),
    ("udp://127.0.0.1:14540", LinkUrl("udpin", "127.0.0.1", 14540)),
    ("udp://:14540", LinkUrl("udpin", "0.0.0.0", 14540)),
    ("udpin://localhost:0", LinkUrl("udpin", "127.0.0.1", 0)),
    ("udpout://10.0.0.2:14550", LinkUrl("udpout", "10.0.0.2", 14550)),
    ("udpin://[::1]:14540", LinkUrl("udpin", "::1", 14540)),
    ("tcp://127.0.0.1:5760", LinkUrl("tcp", "127.0.0.1", 5760)),
    ("tcp:127.0.0.1:5762", LinkUrl("tcp", "127.0.0.1", 5762)),
    ("tcpout://sitl.local:5760", LinkUrl("tcp", "sitl.local", 5760)),
    ("serial:///dev/ttyACM0:921600", LinkUrl("serial", path="/dev/ttyACM0", baud=921600)),
    ("serial:/dev/ttyUSB0:57600", LinkUrl("serial", path="/dev/ttyUSB0", baud=57600)),
    ("serial:///dev/serial/by-id/usb-ArduPilot", LinkUrl("serial",
                                                         path="/dev/serial/by-id/usb-ArduPilot",
                                                         baud=57600)),
])
def test_good_link_urls(url, expected):
    parsed = parse_link_url(url)
    assert parsed == expected
    assert parse_link_url(str(parsed)) == parsed  # the canonical form reads back


@pytest.mark.parametrize(("url", "words"), [
    ("", "empty"),
    ("127.0.0.1:14540", "scheme"),
    ("bogus://127.0.0.1:1", "unknown scheme"),
    ("tcpin://0.0.0.0:5760", "not supported"),
    ("udpin://127.0.0.1", "HOST:PORT"),
    ("udpin://127.0.0.1:port", "not a number"),
    ("udpin://127.0.0.1:70000", "65535"),
    ("udpout://127.0.0.1:0", "[1, 65535]"),
    ("udpout://:14550", "no host"),
    ("tcp://127.0.0.1:5760/x", "path"),
    ("udpin://127.0.0.1:14540?streams=x", "options"),
    ("udpin://::1:14540", "brackets"),
    ("serial:ttyUSB0:57600", "absolute path"),
    ("serial:///dev/ttyUSB0:fast", "not a number"),
    ("serial:///dev/ttyUSB0:10", "baud rate must lie"),
])
def test_bad_link_urls_say_what_is_wrong(url, words):
    with pytest.raises(ValueError, match="MAVLink URL") as info:
        parse_link_url(url)
    assert words in str(info.value)


@pytest.mark.parametrize(("field", "value"), [
    ("time_scale", 0.0), ("system_id", 0), ("component_id", 256), ("command_retries", 0),
    ("pose_buffer_s", 1.0), ("max_state_age_s", math.nan), ("origin_enu_m", (0.0, 1.0)),
    ("reconnect_max_s", 0.1),
])
def test_link_params_name_the_bad_field(field, value):
    with pytest.raises(ValueError, match=f"mavlink.{field}"):
        LinkParams(**{field: value})
    with pytest.raises(ValueError, match="mavlink.time_scale"):
        VehicleLink("udpin://127.0.0.1:0", time_scale=-1.0)


# --------------------------------------------------------------------------------------------
# Units: parser, clock, pose buffer
# --------------------------------------------------------------------------------------------


def test_stream_parser_resyncs_after_garbage_and_a_corrupted_packet():
    enc = encoder()
    good = [pack(enc, mav.MAVLink_timesync_message(0, k + 1)) for k in range(5)]
    corrupted = bytearray(good[1])
    corrupted[12] ^= 0xFF  # breaks the CRC
    rng = random.Random(1)
    garbage = bytes(rng.randrange(256) for _ in range(300)) + b"\xfd\x30"
    stream = good[0] + garbage + bytes(corrupted) + good[2] + good[3] + good[4]
    parser = PacketParser(datagram=False)
    out = []
    for i in range(0, len(stream), 7):  # in small pieces, as a serial port delivers
        out += parser.feed(stream[i:i + 7])
    ts1 = [m.ts1 for m in out if m.get_type() == "TIMESYNC"]
    assert ts1 == [1, 3, 4, 5]
    assert sum(m.get_type() == "BAD_DATA" for m in out) >= 2


def test_datagram_parser_drops_a_truncated_packet():
    enc = encoder()
    whole = pack(enc, mav.MAVLink_timesync_message(0, 7))
    parser = PacketParser(datagram=True)
    assert parser.feed(whole[:-4]) == [] and parser.truncated == 1
    assert [m.ts1 for m in parser.feed(whole)] == [7]


def test_timesync_uses_the_shortest_round_trip_and_the_time_scale():
    ts = TimeSync(time_scale=2.0)
    # vehicle clock = 2 x local + 100 s; replies take 5 ms out, 1-50 ms back
    for k, back in enumerate([0.05, 0.001, 0.02, 0.03]):
        sent = 10.0 + k
        ts1 = ts.request(sent)
        vehicle = 2.0 * (sent + 0.005) + 100.0
        assert ts.on_reply(ts1, int(vehicle * 1e9), sent + 0.005 + back)
    assert ts.rtt_s(14.0) == pytest.approx(0.006)
    # the midpoint error of the best sample: (0.005 - 0.001) / 2 local -> x2 vehicle
    assert ts.vehicle_time(14.0) == pytest.approx(2.0 * 14.0 + 100.0, abs=0.0045)
    assert not ts.on_reply(12345, 1, 14.0)  # not ours
    # the vehicle's clock jumps 0.5 s: the old samples go, the estimate follows at once
    ts1 = ts.request(20.0)
    assert ts.on_reply(ts1, int((2.0 * 20.005 + 100.5) * 1e9), 20.02)
    assert ts.jumps == 1 and ts.vehicle_time(21.0) == pytest.approx(142.5, abs=0.03)
    assert ts.source(21.0) == "timesync" and ts.source(100.0) is None  # samples too old


def test_timesync_falls_back_to_the_tightest_message_stamp():
    ts = TimeSync(time_scale=1.0)
    assert ts.vehicle_time(0.0) is None
    for k, delay in enumerate([0.030, 0.004, 0.020]):
        ts.on_vehicle_stamp(50.0 + 0.1 * k, 1.0 + 0.1 * k + delay)
    assert ts.source(1.3) == "stamps"
    assert ts.vehicle_time(1.3) == pytest.approx(50.3 - 0.004, abs=1e-9)


def _state(t: float, x: float, yaw: float, yaw_rate: float = 0.0) -> VehicleState:
    return VehicleState(t, np.array([x, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]),
                        quat_from_euler(0.0, 0.0, yaw), np.array([0.0, 0.0, yaw_rate]))


def test_pose_buffer_interpolates_slerps_extrapolates_a_little_and_forgets():
    buf = StateBuffer(span_s=2.0, max_extrapolation_s=0.1)
    for k in range(31):  # 3 s at 10 Hz, moving +x at 1 m/s, yawing 0.5 rad/s
        assert buf.append(_state(0.1 * k, 0.1 * k, 0.05 * k, 0.5))
    assert not buf.append(_state(1.0, 0.0, 0.0))  # older than the newest
    assert buf.span == pytest.approx((1.0, 3.0))
    pose = buf.pose_at(2.05)
    np.testing.assert_allclose(pose.position_enu_m, [2.05, 0.0, 1.0], atol=1e-9)
    assert quat_to_euler(pose.quat_wxyz)[2] == pytest.approx(1.025, abs=1e-6)
    ahead = buf.pose_at(3.08)  # extrapolated along the velocity and the yaw rate
    np.testing.assert_allclose(ahead.position_enu_m, [3.08, 0.0, 1.0], atol=1e-9)
    assert quat_to_euler(ahead.quat_wxyz)[2] == pytest.approx(1.5 + 0.04, abs=1e-6)
    assert buf.pose_at(3.2) is None  # beyond the extrapolation allowance
    assert buf.pose_at(0.5) is None  # forgotten (older than the span)


# --------------------------------------------------------------------------------------------
# The PX4-like SITL
# --------------------------------------------------------------------------------------------


async def start_sitl(config: SitlConfig) -> SitlThread:
    sitl = SitlThread(config)
    await asyncio.to_thread(sitl.__enter__)
    return sitl


async def stop_sitl(sitl: SitlThread) -> None:
    await asyncio.to_thread(sitl.__exit__, None, None, None)


async def clock_error_s(link: VehicleLink, sitl: SitlThread, samples: int = 7) -> float:
    """Median of (link's estimate - the SITL's sim clock) [vehicle s], measured after two
    fresh TIMESYNC replies during which the SITL kept pace (a SITL that falls far behind the
    wall clock on a loaded machine re-bases its pace: its clock is then not the linear one the
    estimate assumes until the next reply)."""
    for _ in range(5):
        slips = await asyncio.to_thread(sitl.call, lambda s: s.stats.slips)
        count = link.stats.timesync_samples
        assert await link.wait_until(
            lambda c=count: link.stats.timesync_samples >= c + 2, 5)  # type: ignore[misc]
        error = await _clock_error_now(link, sitl, samples)
        if await asyncio.to_thread(sitl.call, lambda s: s.stats.slips) == slips:
            return error
    raise AssertionError("the SITL kept slipping")


async def _clock_error_now(link: VehicleLink, sitl: SitlThread, samples: int) -> float:
    errors = []
    for _ in range(samples):
        t0 = time.monotonic()
        sim = await asyncio.to_thread(sitl.call, lambda s: s.sim_time_s)
        t1 = time.monotonic()
        estimate = link.vehicle_time_s(0.5 * (t0 + t1))
        assert estimate is not None
        errors.append(estimate - sim)
        await asyncio.sleep(0.05)
    return float(np.median(errors))


def sitl_config(port: int, speedup: float, **kw: Any) -> SitlConfig:
    return SitlConfig(links=(LinkConfig.parse(f"udp://127.0.0.1:{port}"),), speedup=speedup,
                      zenoh_listen=(), **kw)


def test_px4_sitl_discovery_state_clock_and_readiness():
    async def scenario() -> None:
        async with VehicleLink("udpin://127.0.0.1:0") as link:
            events = link.subscribe()
            sitl = await start_sitl(sitl_config(link.local_address[1], 1.0))
            try:
                assert await link.wait_connected(10)
                assert link.autopilot == "px4"
                assert await link.wait_until(lambda: link.ready_to_arm, 10), \
                    link.not_ready_reason
                assert await link.wait_until(
                    lambda: not link.heartbeat.landed_state_inferred, 3)  # EXTENDED_SYS_STATE
                status = link.heartbeat
                assert status.mode == "POSCTL" and not status.armed
                assert status.landed_state == 1 and not status.landed_state_inferred
                await link.wait_until(lambda: link.timesync.source(time.monotonic())
                                      == "timesync" and link.stats.timesync_samples >= 3, 5)
                error = await clock_error_s(link, sitl)
                assert abs(error) < 0.01, f"vehicle clock off by {error * 1e3:.1f} ms"
                state = link.state()
                truth = await asyncio.to_thread(
                    sitl.call, lambda s: (s.quad.state, s.geo.origin_enu_m, s.sim_time_s))
                np.testing.assert_allclose(state.position_enu_m,
                                           truth[0].position_enu_m - np.array(truth[1]),
                                           atol=1e-3)
                np.testing.assert_allclose(state.quat_wxyz, truth[0].quat_wxyz, atol=1e-4)
                assert 0.0 <= truth[2] - state.time_s < 0.1
                pose = link.pose_at(state.time_s - 0.5)
                assert pose is not None
                np.testing.assert_allclose(pose.position_enu_m, state.position_enu_m, atol=1e-3)
                assert link.pose_at(state.time_s - 5.0) is None
                await link.wait_until(lambda: len(link.stream_results) == 6, 5)
                assert all(r == 0 for r in link.stream_results.values()), link.stream_results
                kinds = set()
                while not events.empty():
                    kinds.add(events.get_nowait().kind)
                assert {"connected", "mode", "disarmed", "streams"} <= kinds
                assert link.stats.bad_data == 0 and link.stats.rejected_state == 0
                assert link.stats.ignored_other_system == 0
            finally:
                await stop_sitl(sitl)

    run(scenario())


async def _setpoint_stream(link: VehicleLink, make: Callable[[], Setpoint],
                           hz: float = 20.0) -> None:
    while True:
        link.send_setpoint(make())
        await asyncio.sleep(1.0 / hz)


@pytest.mark.slow
def test_px4_sitl_offboard_flight_to_1_5_m_and_landing_sped_up():
    speedup = 3.0

    async def scenario() -> None:
        async with VehicleLink("udpin://127.0.0.1:0", time_scale=speedup) as link:
            events = link.subscribe()
            sitl = await start_sitl(sitl_config(link.local_address[1], speedup))
            try:
                assert await link.wait_connected(10)
                assert await link.wait_until(lambda: link.ready_to_arm, 10), \
                    link.not_ready_reason
                await link.wait_until(lambda: link.stats.timesync_samples >= 3, 5)
                error = await clock_error_s(link, sitl)
                # the SITL's own clock jitters by its step bursts x 3 on a loaded machine
                assert abs(error) < 0.05, f"vehicle clock off by {error * 1e3:.1f} ms at 3x"
                start = link.state()
                p0 = np.array(start.position_enu_m)
                yaw0 = start.euler_rad()[2]
                climb = {"t0": None}

                def make() -> Setpoint:
                    now = link.vehicle_time_s()
                    if climb["t0"] is None or now is None:
                        return setpoint(p0, yaw=yaw0)
                    dz = min(1.5, max(0.0, 0.75 * (now - climb["t0"])))
                    vz = 0.75 if dz < 1.5 else 0.0
                    return setpoint(p0 + np.array([0.0, 0.0, dz]), vel=(0.0, 0.0, vz), yaw=yaw0)

                stream = asyncio.get_running_loop().create_task(_setpoint_stream(link, make))
                try:
                    await asyncio.sleep(0.3)
                    assert await link.set_mode("offboard")
                    assert link.heartbeat.external_control
                    assert await link.arm()
                    climb["t0"] = link.vehicle_time_s()
                    climbing = []

                    def follow() -> bool:
                        s = link.state()
                        if s is None:
                            return False
                        climbing.append((float(s.position_enu_m[2] - p0[2]),
                                         float(s.vel_enu_m_s[2])))
                        return abs(s.position_enu_m[2] - p0[2] - 1.5) < 0.05 and \
                            abs(s.vel_enu_m_s[2]) < 0.05
                    assert await link.wait_until(follow, 15), (link.heartbeat, link.state())
                    heights, climb_rates = np.array(climbing).T
                    # it climbed at about the velocity fed forward (0.75 m/s; the SITL's tracker
                    # catches up after the spool-up) and settled at 1.5 m
                    mid = climb_rates[(heights > 0.4) & (heights < 1.1)]
                    assert mid.size > 3 and 0.5 < float(np.median(mid)) < 1.1, mid
                    assert heights.max() < 1.5 + 0.3
                    s = link.state()
                    np.testing.assert_allclose(s.position_enu_m[:2], p0[:2], atol=0.05)
                    assert link.heartbeat.landed_state == 2
                    assert await link.land()
                finally:
                    stream.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await stream
                assert await link.wait_until(lambda: link.heartbeat.landed_state == 1, 20)
                assert await link.disarm()
                truth = await asyncio.to_thread(sitl.call, lambda s: (s.quad.collisions,
                                                                      s.autopilot.armed))
                assert truth == (0, False)
                texts = []
                while not events.empty():
                    e = events.get_nowait()
                    if e.kind == "statustext":
                        texts.append(e.text)
                assert "Armed by external command" in texts
                assert link.stats.setpoints > 20 and link.stats.dropped_setpoints == 0
            finally:
                await stop_sitl(sitl)

    run(scenario(), timeout=90)


def test_signing_end_to_end_right_key_flies_wrong_key_is_ignored():
    async def scenario() -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind(("127.0.0.1", 0))
            listen_port = probe.getsockname()[1]
        wrong_in = VehicleLink(f"udpin://127.0.0.1:{listen_port}", signing_key=WRONG_KEY)
        await wrong_in.open()
        config = SitlConfig(links=(LinkConfig.parse("udpin://127.0.0.1:0"),
                                   LinkConfig.parse(f"udp://127.0.0.1:{listen_port}")),
                            speedup=2.0, zenoh_listen=(), signing_key=KEY)
        sitl = await start_sitl(config)
        try:
            sitl_port = sitl.address(0)[1]
            # the right key: signed both ways, obeyed
            async with VehicleLink(f"udpout://127.0.0.1:{sitl_port}", signing_key=KEY,
                                   time_scale=2.0) as good:
                assert await good.wait_connected(10)
                assert await good.wait_until(lambda: good.ready_to_arm, 10), \
                    good.not_ready_reason
                assert await good.arm()
                assert await good.disarm()
                assert good.stats.rejected_signature == 0
            # a wrong key: the SITL's signed packets are refused, ours are refused by it
            async with VehicleLink(f"udpout://127.0.0.1:{sitl_port}",
                                   signing_key=WRONG_KEY) as bad:
                await asyncio.sleep(1.5)
                for _ in range(3):
                    assert bad.send_message(mav.MAVLink_command_long_message(
                        1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
                    await asyncio.sleep(0.1)
                assert not bad.connected and bad.autopilot is None
            assert not wrong_in.connected and wrong_in.stats.rejected_signature > 20
            assert wrong_in.stats.received == 0
            armed, rejected, accepted = await asyncio.to_thread(sitl.call, lambda s: (
                s.autopilot.armed, s.verifier.stats.rejected_bad_signature,
                s.verifier.stats.accepted_signed))
            assert not armed and rejected >= 4 and accepted > 0
        finally:
            await stop_sitl(sitl)
            await wrong_in.close()

    run(scenario())


# --------------------------------------------------------------------------------------------
# An ArduCopter-like peer over TCP
# --------------------------------------------------------------------------------------------

GUIDED, LOITER, LAND, STABILIZE = 4, 5, 9, 0
EKF_GOOD = 0x3FF & ~0x80  # attitude .. predicted positions, no constant-position mode
EKF_BOOTING = 0x1 | 0x80  # attitude only, constant position mode


class FakeArduCopter:
    """A TCP server (one client at a time) that answers as ArduCopter does in GUIDED, from
    the facts in issue 7: a new link gets only HEARTBEAT and TIMESYNC until streams are
    requested with SET_MESSAGE_INTERVAL; custom_mode is the mode number; the EKF is ready
    (and LOCAL_POSITION_NED appears) ``ekf_ready_s`` after boot; arming needs the EKF;
    NAV_TAKEOFF needs GUIDED and armed; setpoints outside GUIDED are dropped silently; only
    the local frames and the valid type_mask combinations are taken; it disarms itself 10 s
    after arming without a take-off. A crude kinematic model flies it."""

    def __init__(self, ekf_ready_s: float = 1.5) -> None:
        self.ekf_ready_s = ekf_ready_s
        self.enc = mav.MAVLink(None, 1, 1)
        self.mode = STABILIZE
        self.armed = False
        self.armed_at = 0.0
        self.flown = False
        self.pos = np.zeros(3)  # NED
        self.vel = np.zeros(3)
        self.yaw = 0.3  # NED heading
        self.goal: np.ndarray | None = None
        self.connections = 0
        self.requests: list[tuple[int, int, float]] = []  # (connection, msg id, interval us)
        self.streams: dict[int, float] = {}
        self.sent_ids: list[tuple[int, int]] = []  # (connection, msg id) of every message
        self.accepted: list[Any] = []
        self.dropped = 0
        self.rejected = 0
        self.commands: list[Any] = []
        self.heartbeats_from_link = 0
        self._writer: asyncio.StreamWriter | None = None
        self._server: asyncio.base_events.Server | None = None
        self._tasks: list[asyncio.Task[Any]] = []

    # life cycle ----------------------------------------------------------------------------

    async def start(self) -> int:
        self.boot = asyncio.get_running_loop().time()
        self._server = await asyncio.start_server(self._client, "127.0.0.1", 0)
        self._tasks.append(asyncio.get_running_loop().create_task(self._physics()))
        return self._server.sockets[0].getsockname()[1]

    async def stop(self) -> None:
        for t in self._tasks:
            t.cancel()
        self.drop_client()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()

    def drop_client(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def now(self) -> float:
        return asyncio.get_running_loop().time() - self.boot

    @property
    def ekf_ready(self) -> bool:
        return self.now() >= self.ekf_ready_s

    # wire ------------------------------------------------------------------------------------

    def send(self, msg: Any) -> None:
        if self._writer is not None:
            self._writer.write(pack(self.enc, msg))
            self.sent_ids.append((self.connections, msg.get_msgId()))

    def ack(self, msg: Any, result: int) -> None:
        self.send(mav.MAVLink_command_ack_message(msg.command, result, 0, 0,
                                                  msg.get_srcSystem(), msg.get_srcComponent()))

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.drop_client()
        self._writer = writer
        self.connections += 1
        self.streams = {}  # a new link gets nothing but HEARTBEAT and TIMESYNC
        conn = self.connections
        sender = asyncio.get_running_loop().create_task(self._sender(conn))
        parser = PacketParser(datagram=False)
        try:
            while True:
                data = await reader.read(4096)
                if not data:
                    break
                for msg in parser.feed(data):
                    if msg.get_type() != "BAD_DATA":
                        self._handle(msg)
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            sender.cancel()
            writer.close()

    async def _sender(self, conn: int) -> None:
        due: dict[int, float] = {0: 0.0, 111: 0.0}
        while self.connections == conn and self._writer is not None:
            t = self.now()
            for msg_id, interval in [(0, 1.0), (111, 1.0)] + [
                    (k, v * 1e-6) for k, v in self.streams.items()]:
                if t >= due.get(msg_id, 0.0):
                    due[msg_id] = t + interval
                    msg = self._build(msg_id, t)
                    if msg is not None:
                        self.send(msg)
            await asyncio.sleep(0.01)

    def _build(self, msg_id: int, t: float) -> Any | None:
        ms = int(t * 1000)
        if msg_id == 0:
            base = 1 | (128 if self.armed else 0) | (8 if self.mode == GUIDED else 0)
            return mav.MAVLink_heartbeat_message(2, 3, base, self.mode,
                                                 4 if self.armed else 3, 3)
        if msg_id == 111:
            return mav.MAVLink_timesync_message(0, int(t * 1e9))
        if msg_id == 32:
            if not self.ekf_ready:
                return None  # no EKF origin yet: no local position
            return mav.MAVLink_local_position_ned_message(ms, *self.pos, *self.vel)
        if msg_id == 31:
            return mav.MAVLink_attitude_quaternion_message(
                ms, math.cos(self.yaw / 2), 0.0, 0.0, math.sin(self.yaw / 2), 0.0, 0.0, 0.0,
                [0.0] * 4)
        if msg_id == 193:
            flags = EKF_GOOD if self.ekf_ready else EKF_BOOTING
            return mav.MAVLink_ekf_status_report_message(flags, 0.1, 0.1, 0.1, 0.1, 0.0)
        if msg_id == 1:
            prearm = 0x10000000 if self.ekf_ready else 0
            return mav.MAVLink_sys_status_message(0x10000000, 0x10000000, prearm, 0, 12000, 0,
                                                  90, 0, 0, 0, 0, 0, 0)
        return None  # not modelled (EXTENDED_SYS_STATE, HOME_POSITION, ...)

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            self.heartbeats_from_link += 1
        elif kind == "TIMESYNC" and msg.tc1 == 0:
            self.send(mav.MAVLink_timesync_message(int(self.now() * 1e9), msg.ts1))
        elif kind == "COMMAND_LONG" and msg.target_system in (0, 1):
            self.commands.append(msg)
            self._command(msg)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED" and msg.target_system == 1:
            self._setpoint(msg)

    def _command(self, msg: Any) -> None:
        c = msg.command
        if c == 511:
            self.requests.append((self.connections, int(msg.param1), msg.param2))
            if msg.param2 > 0:
                self.streams[int(msg.param1)] = msg.param2
            self.ack(msg, 0)
        elif c == 176:
            ok = int(msg.param1) & 1 and int(msg.param2) in (0, 2, 4, 5, 6, 9, 16, 17)
            if ok:
                self.mode = int(msg.param2)
                self.goal = None
            self.ack(msg, 0 if ok else 4)
        elif c == 400:
            if msg.param1 == 1:
                ok = self.ekf_ready and self.mode in (GUIDED, LOITER, STABILIZE)
                if ok and not self.armed:
                    self.armed, self.armed_at, self.flown = True, self.now(), False
                self.ack(msg, 0 if ok else 4)
            else:
                ok = self.pos[2] > -0.05 or msg.param2 == 21196
                if ok:
                    self.armed = False
                self.ack(msg, 0 if ok else 4)
        elif c == 22:
            if not self.armed or self.mode != GUIDED:
                self.ack(msg, 4)  # ArduCopter: FAILED
                return
            self.goal = np.array([self.pos[0], self.pos[1], -msg.param7])
            self.flown = True
            self.ack(msg, 0)
        else:
            self.ack(msg, 3)

    def _setpoint(self, msg: Any) -> None:
        if self.mode != GUIDED:
            self.dropped += 1  # silently
            return
        mask = msg.type_mask
        pos_ok, vel_ok, acc_ok = not mask & 0x7, not mask & 0x38, not mask & 0x1C0
        valid = (msg.coordinate_frame in (1, 7, 8, 9) and (pos_ok or vel_ok or acc_ok)
                 and not (pos_ok and acc_ok and not vel_ok)
                 and not (acc_ok and mask & 0x200))
        if not valid:
            self.rejected += 1
            return
        self.accepted.append(msg)
        if pos_ok and self.armed:
            self.goal = np.array([msg.x, msg.y, msg.z])
            self.flown = True
        if not mask & 0x400:
            self.yaw = msg.yaw

    async def _physics(self) -> None:
        dt = 0.01
        while True:
            await asyncio.sleep(dt)
            if self.armed and not self.flown and self.now() - self.armed_at > 10.0:
                self.armed = False  # ArduCopter disarms an idle copter
            if not self.armed:
                self.vel[:] = 0.0
                continue
            if self.mode == LAND:
                self.goal = np.array([self.pos[0], self.pos[1], 0.0])
            if self.goal is None:
                self.vel[:] = 0.0
                continue
            step = self.goal - self.pos
            dist = float(np.linalg.norm(step))
            speed = min(2.0, 4.0 * dist)
            self.vel = step / dist * speed if dist > 1e-6 else np.zeros(3)
            self.pos = self.pos + self.vel * dt
            if self.mode == LAND and self.pos[2] > -0.01:
                self.pos[2] = 0.0
                self.armed = False  # landed: disarm


@pytest.mark.slow
def test_ardupilot_peer_over_tcp_streams_ekf_guided_takeoff_setpoints_and_reconnect():
    async def scenario() -> None:
        fake = FakeArduCopter(ekf_ready_s=1.5)
        port = await fake.start()
        link = VehicleLink(f"tcp:127.0.0.1:{port}",
                           params=LinkParams(reconnect_min_s=0.1, reconnect_max_s=0.5))
        await link.open()
        try:
            assert await link.wait_connected(5)
            assert link.autopilot == "ardupilot"
            assert link.heartbeat.mode == "STABILIZE"
            # before the requests only HEARTBEAT and TIMESYNC came
            first_request = next(i for i, m in enumerate(fake.commands) if m.command == 511)
            assert first_request is not None
            assert await link.wait_until(lambda: link.stats.stream_requests >= 1 and
                                         len(link.stream_results) == 6, 5)
            requested = {msg_id for conn, msg_id, _ in fake.requests if conn == 1}
            assert {32, 31, 193, 245, 1, 242} <= requested
            assert dict((m, i) for c, m, i in fake.requests)[32] == pytest.approx(1e6 / 30)
            # the EKF is not ready yet: no local position, not ready to arm
            assert not link.ready_to_arm
            assert "EKF" in link.not_ready_reason or "LOCAL_POSITION" in link.not_ready_reason
            assert await link.takeoff(2.0) is False  # disarmed: ArduCopter says FAILED
            assert await link.wait_until(lambda: link.ready_to_arm, 5), link.not_ready_reason
            assert fake.now() >= fake.ekf_ready_s
            # setpoints outside GUIDED are dropped by the vehicle
            link.send_setpoint(setpoint([0.0, 0.0, 1.0]))
            await asyncio.sleep(0.1)
            assert fake.dropped == 1 and not fake.accepted
            assert await link.set_mode("guided")
            assert link.heartbeat.mode == "GUIDED" and link.heartbeat.external_control
            assert await link.arm()
            assert await link.takeoff(2.0)
            takeoff = next(m for m in fake.commands if m.command == 22 and fake.armed)
            assert takeoff.param7 == pytest.approx(2.0)
            assert await link.wait_until(
                lambda: link.state() is not None and link.state().position_enu_m[2] > 1.95, 5)
            assert link.heartbeat.landed_state == 2 and link.heartbeat.landed_state_inferred
            # a full setpoint, checked in NED
            sp = setpoint([1.0, 2.0, 2.5], vel=(0.1, 0.2, 0.3), acc=(0.01, 0.02, 0.03),
                          yaw=0.3, yaw_rate=0.1)
            assert link.send_setpoint(sp)
            assert link.send_hold([1.0, 2.0, 2.5], 0.3)
            await asyncio.sleep(0.1)
            assert fake.rejected == 0 and len(fake.accepted) == 2
            full, hold = fake.accepted
            assert full.type_mask == 0 and full.coordinate_frame == 1
            np.testing.assert_allclose([full.x, full.y, full.z], [2.0, 1.0, -2.5], atol=1e-6)
            np.testing.assert_allclose([full.vx, full.vy, full.vz], [0.2, 0.1, -0.3], atol=1e-6)
            np.testing.assert_allclose([full.afx, full.afy, full.afz], [0.02, 0.01, -0.03],
                                       atol=1e-6)
            assert full.yaw == pytest.approx(math.pi / 2 - 0.3, abs=1e-6)
            assert full.yaw_rate == pytest.approx(-0.1, abs=1e-6)
            assert (full.target_system, full.target_component) == (1, 1)
            assert full.time_boot_ms == pytest.approx(fake.now() * 1000, abs=150)
            assert hold.type_mask == 0x9F8
            assert await link.wait_until(lambda: np.allclose(
                link.state().position_enu_m, [1.0, 2.0, 2.5], atol=0.02), 5)
            assert link.state().euler_rad()[2] == pytest.approx(0.3, abs=1e-3)
            # the link drops; the link reconnects and asks for the streams again
            link_requests = len(fake.requests)
            fake.drop_client()
            assert await link.wait_until(lambda: fake.connections == 2, 5)
            assert await link.wait_until(
                lambda: {m for c, m, _ in fake.requests if c == 2} >= {32, 31, 193}, 5)
            assert len(fake.requests) > link_requests and link.stats.reconnects == 1
            since = link.stats.states
            assert await link.wait_until(lambda: link.stats.states > since + 5, 3)
            # hold, then land (ArduPilot: the LAND mode); the copter disarms on the ground
            assert await link.set_mode("hold") and link.heartbeat.mode == "LOITER"
            link.send_setpoint(sp)
            await asyncio.sleep(0.1)
            assert fake.dropped == 2
            assert await link.land() and link.heartbeat.mode == "LAND"
            assert await link.wait_until(lambda: not link.heartbeat.armed, 10)
            assert await link.disarm()
            assert fake.heartbeats_from_link >= 3
            assert link.stats.bad_data == 0 and link.stats.command_timeouts == 0
        finally:
            await link.close()
            await fake.stop()

    run(scenario())


def test_ardupilot_mode_names_and_unknown_modes():
    from tacflight.service.mavlink import ArduPilotDialect, Px4Dialect

    ap, px4 = ArduPilotDialect(), Px4Dialect()
    assert ap.mode_name(1, 4) == "GUIDED" and ap.mode_name(1, 17) == "BRAKE"
    assert ap.resolve_mode("offboard").param2 == 4 and ap.resolve_mode("hold").name == "LOITER"
    assert ap.resolve_mode("brake").param2 == 17
    assert px4.mode_name(1, 0x03040000) == "HOLD" and px4.mode_name(1, 6 << 16) == "OFFBOARD"
    assert px4.set_mode_params(px4.resolve_mode("guided"), armed=True)[:3] == [129.0, 6, 0]
    assert px4.resolve_mode("land") .param3 == 6
    with pytest.raises(ValueError, match="no mode 'FLIP'"):
        px4.resolve_mode("FLIP")
    assert math.isnan(px4.takeoff_params(1.5, None)[6])
    assert px4.takeoff_params(1.5, 488.0)[6] == pytest.approx(489.5)
    assert ap.takeoff_params(1.5, 488.0)[6] == 1.5


# --------------------------------------------------------------------------------------------
# Bad input, stale state
# --------------------------------------------------------------------------------------------


class RawPeer:
    """A bare UDP socket standing in for a vehicle."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.addr = ("127.0.0.1", port)
        self.enc = encoder()

    def send(self, msg: Any) -> bytes:
        data = pack(self.enc, msg)
        self.sock.sendto(data, self.addr)
        return data

    def send_bytes(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)

    def received(self) -> list[Any]:
        out = []
        with contextlib.suppress(BlockingIOError):
            while True:
                out += decode_all(self.sock.recv(65535))
        return out

    def close(self) -> None:
        self.sock.close()


def _lpn(t_ms: int, pos=(0.0, 0.0, -1.0), vel=(0.0, 0.0, 0.0)) -> Any:
    return mav.MAVLink_local_position_ned_message(t_ms, *pos, *vel)


def _aq(t_ms: int, q=(1.0, 0.0, 0.0, 0.0)) -> Any:
    return mav.MAVLink_attitude_quaternion_message(t_ms, *q, 0.0, 0.0, 0.0, [0.0] * 4)


def test_garbage_is_ignored_and_counted_and_the_link_keeps_working():
    async def scenario() -> None:
        async with VehicleLink("udpin://127.0.0.1:0") as link:
            peer = RawPeer(link.local_address[1])
            try:
                peer.send(px4_heartbeat())
                assert await link.wait_connected(2)
                rng = random.Random(7)
                for _ in range(50):
                    peer.send_bytes(bytes(rng.randrange(256) for _ in range(rng.randrange(1,
                                                                                          300))))
                good = pack(peer.enc, _lpn(1000))
                peer.send_bytes(good[:-3])  # truncated
                broken = bytearray(good)
                broken[15] ^= 0x55
                peer.send_bytes(bytes(broken))  # bad CRC
                unknown = bytearray(pack(peer.enc, _lpn(1000)))
                unknown[7:10] = (60000).to_bytes(3, "little")  # an id nobody knows
                peer.send_bytes(bytes(unknown))
                peer.send(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))  # a GCS
                await asyncio.sleep(0.2)
                peer.send(_aq(1010))
                peer.send(_lpn(1020, pos=(1.0, 2.0, -3.0)))
                assert await link.wait_until(lambda: link.state() is not None, 2)
                np.testing.assert_allclose(link.state().position_enu_m, [2.0, 1.0, 3.0])
                st = link.stats
                assert st.bad_data >= 40 and st.malformed >= 1 and st.unknown >= 1
                assert st.other_heartbeats == 1 and st.handler_errors == 0
                assert link.connected and link.autopilot == "px4"
                # our heartbeat reached the vehicle's address, as an onboard controller
                mine = [m for m in peer.received() if m.get_type() == "HEARTBEAT"]
                assert mine and mine[0].type == 18 and mine[0].autopilot == 8
                assert (mine[0].get_srcSystem(), mine[0].get_srcComponent()) == (1, 191)
            finally:
                peer.close()

    run(scenario())


def test_non_finite_state_is_rejected_and_stale_state_is_none():
    async def scenario() -> None:
        async with VehicleLink("udpin://127.0.0.1:0", max_state_age_s=0.3) as link:
            peer = RawPeer(link.local_address[1])
            try:
                peer.send(px4_heartbeat())
                assert await link.wait_connected(2)
                peer.send(_aq(1000))
                peer.send(_lpn(1000, pos=(math.nan, 0.0, 0.0)))
                peer.send(_lpn(1001, vel=(0.0, math.inf, 0.0)))
                peer.send(_aq(1002, q=(0.5, 0.0, 0.0, 0.0)))  # not a unit quaternion
                peer.send(mav.MAVLink_odometry_message(
                    1003_000, 1, 12, 0.0, 0.0, 0.0, [math.nan, 0, 0, 0], 0, 0, 0, 0, 0, 0,
                    [math.nan] * 21, [math.nan] * 21, 0, 0, 0))
                await asyncio.sleep(0.2)
                assert link.stats.rejected_state == 4
                assert link.state() is None
                peer.send(_lpn(1010, pos=(0.0, 0.0, -1.0)))
                assert await link.wait_until(lambda: link.state() is not None, 2)
                now = time.monotonic()
                assert link.state(now) is not None
                assert link.state(now + 0.5) is None  # older than max_state_age_s
                await asyncio.sleep(0.4)
                assert link.state() is None
                # ODOMETRY (body-frame velocity) takes over and is converted
                yaw_enu = 0.4
                q = quat_enu_flu_to_ned_frd(quat_from_euler(0.0, 0.0, yaw_enu))
                v_body_frd = rates_flu_to_frd([1.0, 0.0, 0.0])  # forward at 1 m/s
                peer.send(mav.MAVLink_odometry_message(
                    1100_000, 1, 12, 3.0, 4.0, -5.0, list(q), *v_body_frd, 0.0, 0.0, -0.2,
                    [math.nan] * 21, [math.nan] * 21, 0, 0, 0))
                assert await link.wait_until(lambda: link.state() is not None and
                                             link.state().time_s == pytest.approx(1.1), 2)
                s = link.state()
                np.testing.assert_allclose(s.position_enu_m, [4.0, 3.0, 5.0])
                np.testing.assert_allclose(s.vel_enu_m_s, [math.cos(yaw_enu),
                                                           math.sin(yaw_enu), 0.0], atol=1e-6)
                np.testing.assert_allclose(s.body_rates_rad_s, [0.0, 0.0, 0.2], atol=1e-6)
                assert s.euler_rad()[2] == pytest.approx(yaw_enu, abs=1e-6)
                # setpoints with a NaN are not sent
                assert not link.send_setpoint(setpoint([0.0, math.nan, 1.0]))
                assert link.stats.dropped_setpoints == 1
            finally:
                peer.close()

    run(scenario())


def test_heartbeat_loss_and_return_requests_streams_again():
    async def scenario() -> None:
        async with VehicleLink("udpin://127.0.0.1:0", time_scale=4.0) as link:
            peer = RawPeer(link.local_address[1])
            try:
                peer.send(px4_heartbeat())
                assert await link.wait_connected(2)
                await asyncio.sleep(0.3)
                first = [m for m in peer.received() if m.get_type() == "COMMAND_LONG"]
                assert first and first[0].command == 511  # streams asked for
                # (no answers: each request is tried twice, then the next)
                assert await link.wait_until(lambda: not link.connected, 2)  # 3 s / 4
                assert await link.wait_until(lambda: link.stats.heartbeat_losses == 1, 1)
                peer.received()
                peer.send(px4_heartbeat())
                assert await link.wait_connected(1)
                await asyncio.sleep(0.2)
                again = [m for m in peer.received() if m.get_type() == "COMMAND_LONG"]
                assert again and again[0].command == 511 and again[0].param1 == 32
                assert link.stats.stream_requests == 2
            finally:
                peer.close()

    run(scenario())


# --------------------------------------------------------------------------------------------
# Serial on a pty pair
# --------------------------------------------------------------------------------------------


def test_serial_link_on_a_pty_pair():
    master, slave = os.openpty()
    path = os.ttyname(slave)

    async def scenario() -> None:
        async with VehicleLink(f"serial://{path}:115200") as link:
            enc = encoder()
            loop = asyncio.get_running_loop()
            got = bytearray()
            loop.add_reader(master, lambda: got.extend(os.read(master, 4096)))
            try:
                assert await link.wait_until(lambda: link.link_up, 3)
                blob = pack(enc, px4_heartbeat()) + pack(enc, _aq(2000)) + \
                    pack(enc, _lpn(2000, pos=(1.0, -1.0, -2.0), vel=(0.5, 0.0, 0.0)))
                for i in range(0, len(blob), 5):  # a byte stream, in pieces
                    os.write(master, blob[i:i + 5])
                    await asyncio.sleep(0.001)
                assert await link.wait_until(lambda: link.state() is not None, 3)
                s = link.state()
                np.testing.assert_allclose(s.position_enu_m, [-1.0, 1.0, 2.0])
                np.testing.assert_allclose(s.vel_enu_m_s, [0.0, 0.5, 0.0])
                assert link.autopilot == "px4"
                assert await link.wait_until(lambda: any(
                    m.get_type() == "HEARTBEAT" and m.type == 18 for m in decode_all(bytes(got))),
                    3)
                assert link.send_hold([0.0, 0.0, 1.0], 0.0)
                await asyncio.sleep(0.1)
                sps = [m for m in decode_all(bytes(got))
                       if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
                assert sps and sps[-1].z == pytest.approx(-1.0)
            finally:
                loop.remove_reader(master)

    try:
        run(scenario(), timeout=20)
    finally:
        os.close(master)
        os.close(slave)
