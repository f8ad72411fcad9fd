"""The SITL at the MAVLink message level, driven by an independent pymavlink client over
loopback UDP: frames, URLs and streams (unit), then heartbeat, requests, parameters, streams
and their rates, commands and acks, offboard setpoints of every type_mask, the offboard-loss
failsafe, NaN setpoints, attitude setpoints, time sync, per-peer addressing, and the
``python -m sitl`` process with its zenoh depth frames.

The helpers here (:class:`SitlThread`, :class:`MavClient`) are shared by the signing and
fuzz tests.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sitl.__main__ import build_parser, config_from_args
from sitl.autopilot import FlightMode, LandedState, MavState
from sitl.mavlink_io import (
    DEFAULT_LINKS,
    GeoFrame,
    LinkConfig,
    StreamSchedule,
    _decode_int_param,
    enu_to_ned,
    ned_to_enu,
    quat_enu_flu_to_ned_frd,
    quat_ned_frd_to_enu_flu,
    rates_flu_to_frd,
    yaw_enu_to_ned,
    yaw_ned_to_enu,
)
from sitl.server import SitlConfig, SitlServer
from tacflight.lifeline import child_env
from tacflight.messages import quat_from_euler, quat_to_euler

REPO = Path(__file__).resolve().parents[2]
SPEEDUP = 3.0
"""Speed-up of the in-process SITL in these tests (timeouts below are wall seconds)."""

NAN7 = [math.nan] * 7
MASK_POSITION_YAW = 0x9F8
MASK_VELOCITY_YAW = 0x9C7
MASK_POS_VEL = 0x9C0
MASK_POS_VEL_ACC = 0x800
MASK_ACCELERATION = 0xC3F
MASK_BODY_VEL_YAW_RATE = 0x5C7


# --------------------------------------------------------------------------------------------
# Harness
# --------------------------------------------------------------------------------------------


class SitlThread:
    """A :class:`~sitl.server.SitlServer` on its own event loop in a background thread, so a
    test can be a plain blocking MAVLink client. Use as a context manager; :meth:`call` runs a
    function on the loop thread (consistent reads of the sim)."""

    def __init__(self, config: SitlConfig) -> None:
        self.config = config
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="sitl", daemon=True)
        self.server: SitlServer | None = None

    def __enter__(self) -> SitlThread:
        self.thread.start()

        async def start() -> SitlServer:
            server = SitlServer(self.config)
            await server.start()
            return server

        self.server = asyncio.run_coroutine_threadsafe(start(), self.loop).result(10)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.server is not None:
            asyncio.run_coroutine_threadsafe(self.server.stop(), self.loop).result(10)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)
        self.loop.close()

    def call(self, fn: Callable[[SitlServer], Any]) -> Any:
        """``fn(server)`` evaluated on the SITL's loop thread."""
        future: concurrent.futures.Future[Any] = concurrent.futures.Future()

        def run() -> None:
            try:
                future.set_result(fn(self.server))
            except BaseException as exc:  # handed back to the caller
                future.set_exception(exc)

        self.loop.call_soon_threadsafe(run)
        return future.result(10)

    def address(self, index: int = 0) -> tuple[str, int]:
        """The bound address of link ``index``."""
        addr = self.call(lambda s: s.link_addresses()[index])
        return addr[0], addr[1]


class MavClient:
    """A blocking pymavlink client on a loopback UDP socket, receiving on a thread.

    ``system_id``/``component_id``: who it claims to be (MAVSDK's 245/190 would do as well).
    ``key``: sign outgoing packets with this 32-byte key (``link_id``, timestamps from the wall
    clock). Every parsed message is kept with its raw bytes; :meth:`mark` / :meth:`wait` look
    for messages received after a mark.
    """

    def __init__(self, system_id: int = 255, component_id: int = 190, *,
                 key: bytes | None = None, link_id: int = 0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        with contextlib.suppress(OSError):
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.encoder = mavlink2.MAVLink(None, system_id, component_id)
        if key is not None:
            self.encoder.signing.secret_key = key
            self.encoder.signing.sign_outgoing = True
            self.encoder.signing.link_id = link_id
            self.encoder.signing.timestamp = _signing_now()
        self.decoder = mavlink2.MAVLink(None)
        self.decoder.robust_parsing = True
        self.remote: tuple[str, int] | None = None
        self.messages: list[tuple[Any, bytes]] = []
        self._cond = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._receive, daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        """The SITL ``--mavlink`` URL that sends to this client."""
        return f"udp://127.0.0.1:{self.port}"

    def close(self) -> None:
        self._closed = True
        self._thread.join(2)
        self.sock.close()

    def __enter__(self) -> MavClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _receive(self) -> None:
        while not self._closed:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (TimeoutError, OSError):
                continue
            try:
                msgs = self.decoder.parse_buffer(bytearray(data)) or []
            except Exception:  # the client tolerates garbage too
                msgs = []
            self.decoder.buf = bytearray()
            self.decoder.buf_index = 0
            with self._cond:
                if self.remote is None:
                    self.remote = addr
                for m in msgs:
                    if m.get_type() != "BAD_DATA":
                        self.messages.append((m, bytes(m.get_msgbuf())))
                self._cond.notify_all()

    # sending ----------------------------------------------------------------------------------

    def pack(self, msg: Any) -> bytes:
        enc = self.encoder
        if enc.signing.sign_outgoing:
            enc.signing.timestamp = max(enc.signing.timestamp + 1, _signing_now())
        buf = msg.pack(enc)
        enc.seq = (enc.seq + 1) % 256
        return buf

    def send(self, msg: Any) -> bytes:
        buf = self.pack(msg)
        self.send_bytes(buf)
        return buf

    def send_bytes(self, data: bytes) -> None:
        self.wait_connected()
        assert self.remote is not None
        self.sock.sendto(data, self.remote)

    def wait_connected(self, timeout: float = 10.0) -> None:
        end = time.monotonic() + timeout
        with self._cond:
            while self.remote is None:
                if not self._cond.wait(max(0.0, end - time.monotonic())):
                    raise TimeoutError("no packet from the SITL")

    # receiving --------------------------------------------------------------------------------

    def mark(self) -> int:
        with self._cond:
            return len(self.messages)

    def wait(self, msg_type: str, cond: Callable[[Any], bool] | None = None, *,
             timeout: float = 5.0, since: int | None = None) -> Any:
        """The first ``msg_type`` received after ``since`` (default: now) satisfying
        ``cond``; ``TimeoutError`` after ``timeout`` wall seconds."""
        index = self.mark() if since is None else since
        end = time.monotonic() + timeout
        with self._cond:
            while True:
                while index < len(self.messages):
                    msg = self.messages[index][0]
                    index += 1
                    if msg.get_type() == msg_type and (cond is None or cond(msg)):
                        return msg
                remaining = end - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(f"no {msg_type} within {timeout} s")
                self._cond.wait(remaining)

    def received(self, msg_type: str, since: int = 0) -> list[Any]:
        with self._cond:
            return [m for m, _ in self.messages[since:] if m.get_type() == msg_type]

    def latest(self, msg_type: str, timeout: float = 5.0) -> Any:
        return self.wait(msg_type, timeout=timeout)

    def command(self, command: int, *params: float, target: tuple[int, int] = (1, 1),
                timeout: float = 5.0) -> Any:
        """Send COMMAND_LONG and return its COMMAND_ACK."""
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        since = self.mark()
        self.send(mavlink2.MAVLink_command_long_message(target[0], target[1], command, 0, *p))
        return self.wait("COMMAND_ACK", lambda m: m.command == command, timeout=timeout,
                         since=since)

    def heartbeat(self, cond: Callable[[Any], bool] | None = None, timeout: float = 5.0
                  ) -> Any:
        return self.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1 and (
            cond is None or cond(m)), timeout=timeout)


def _signing_now() -> int:
    return int((time.time() - 1420070400) * 100_000)


@contextlib.contextmanager
def streaming(client: MavClient, make: Callable[[], Any], hz: float = 30.0) -> Iterator[None]:
    """Send ``make()`` at ``hz`` (wall) from a thread while the block runs."""
    stop = threading.Event()

    def run() -> None:
        while not stop.is_set():
            client.send(make())
            stop.wait(1.0 / hz)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(2)


def local_target(mask: int, *, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0),
                 yaw: float = 0.0, yaw_rate: float = 0.0, frame: int = 1,
                 target: tuple[int, int] = (1, 1)) -> Any:
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        0, target[0], target[1], frame, mask, *pos, *vel, *acc, yaw, yaw_rate)


def sitl_config(*clients: MavClient, **kw: Any) -> SitlConfig:
    kw.setdefault("speedup", SPEEDUP)
    kw.setdefault("zenoh_listen", ())
    links = tuple(LinkConfig.parse(c.url) for c in clients)
    return SitlConfig(links=links, **kw)


@pytest.fixture
def client() -> Iterator[MavClient]:
    with MavClient() as c:
        yield c


@pytest.fixture
def sitl(client: MavClient) -> Iterator[SitlThread]:
    with SitlThread(sitl_config(client)) as s:
        client.wait_connected()
        yield s


def take_off(client: MavClient, altitude_m: float | None = None) -> None:
    """Arm and take off (to MIS_TAKEOFF_ALT, first set to ``altitude_m`` if given, as MAVSDK
    does) and wait for Hold."""
    if altitude_m is not None:
        since = client.mark()
        client.send(mavlink2.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", altitude_m, 9))
        client.wait("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT", since=since)
    assert client.command(400, 1).result == 0
    assert client.command(22, *NAN7).result == 0
    client.heartbeat(lambda m: m.custom_mode == FlightMode.HOLD.custom_mode, timeout=15)


def wait_local(client: MavClient, cond: Callable[[Any], bool], timeout: float = 10.0) -> Any:
    return client.wait("LOCAL_POSITION_NED", cond, timeout=timeout)


# --------------------------------------------------------------------------------------------
# Frames, URLs, streams (no sockets)
# --------------------------------------------------------------------------------------------


def test_enu_ned_conversions():
    np.testing.assert_allclose(enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    np.testing.assert_allclose(ned_to_enu(enu_to_ned([1.0, 2.0, 3.0])), [1.0, 2.0, 3.0])
    assert yaw_enu_to_ned(0.0) == pytest.approx(math.pi / 2)  # facing east
    assert yaw_enu_to_ned(math.pi / 2) == pytest.approx(0.0)  # facing north
    assert yaw_ned_to_enu(math.pi) == pytest.approx(-math.pi / 2)  # facing south
    assert math.isnan(yaw_ned_to_enu(math.nan))
    np.testing.assert_allclose(rates_flu_to_frd([0.1, 0.2, 0.3]), [0.1, -0.2, -0.3])


@pytest.mark.parametrize(("roll", "pitch", "yaw"), [(0.0, 0.0, 0.0), (0.1, 0.2, 0.3),
                                                    (-0.4, 0.3, 2.5), (0.2, -0.5, -1.0)])
def test_attitude_quaternion_conversion(roll, pitch, yaw):
    """FLU/ENU (φ, θ, ψ) is FRD/NED (φ, -θ, π/2 - ψ): same roll, pitch and yaw sense flip."""
    q_ned = quat_enu_flu_to_ned_frd(quat_from_euler(roll, pitch, yaw))
    r, p, y = quat_to_euler(q_ned)
    assert r == pytest.approx(roll, abs=1e-12)
    assert p == pytest.approx(-pitch, abs=1e-12)
    assert math.cos(y - (math.pi / 2 - yaw)) == pytest.approx(1.0, abs=1e-12)
    q_back = quat_ned_frd_to_enu_flu(q_ned)
    q = quat_from_euler(roll, pitch, yaw)
    assert abs(float(np.dot(q_back, q))) == pytest.approx(1.0, abs=1e-12)


def test_geo_frame():
    geo = GeoFrame((1.0, 2.0, 0.1), 47.0, 8.0, 500.0)
    np.testing.assert_allclose(geo.local_ned([1.0, 2.0, 0.1]), [0.0, 0.0, 0.0])
    lat, lon, alt = geo.geodetic([1.0, 12.0, 3.1])  # 10 m north, 3 m up
    assert lat > 47.0 and lon == pytest.approx(8.0) and alt == pytest.approx(503.0)
    np.testing.assert_allclose(geo.world_from_geodetic(lat, lon, alt), [1.0, 12.0, 3.1],
                               atol=1e-6)
    assert np.all(np.isnan(geo.world_from_geodetic(math.nan, 8.0, math.nan)[:3]))
    with pytest.raises(ValueError, match="home.lat_deg"):
        GeoFrame(lat_deg=95.0)


def test_link_urls():
    link = LinkConfig.parse("udp://127.0.0.1:15540")
    assert link.remote == ("127.0.0.1", 15540) and link.bind == ("127.0.0.1", 0)
    assert link.streams == "onboard"
    link = LinkConfig.parse("udp://127.0.0.1:14550?bind=127.0.0.1:18570&streams=normal")
    assert link.bind == ("127.0.0.1", 18570) and link.streams == "normal"
    link = LinkConfig.parse("udpin://0.0.0.0:14560?streams=none")
    assert link.remote is None and link.bind == ("0.0.0.0", 14560)
    for bad, why in [("tcp://1.2.3.4:5", "udp://"), ("udp://host", "HOST:PORT"),
                     ("udp://h:99999", "port"), ("udp://h:1?streams=fast", "streams"),
                     ("udp://h:1?foo=1", "unknown"), ("udpin://h:1?bind=h:2", "bind")]:
        with pytest.raises(ValueError, match=why):
            LinkConfig.parse(bad)


def test_default_links_are_px4_sitl_ports_on_loopback():
    config = config_from_args(build_parser().parse_args([]))
    assert config.links == DEFAULT_LINKS
    assert [(lk.bind, lk.remote, lk.streams) for lk in config.links] == [
        (("127.0.0.1", 14580), ("127.0.0.1", 14540), "onboard"),
        (("127.0.0.1", 18570), ("127.0.0.1", 14550), "normal")]
    assert config.zenoh_listen == ("tcp/127.0.0.1:7447",)


def test_command_line_errors_are_reported():
    parser = build_parser()
    for args, why in [(["--mavlink", "serial:///dev/tty"], "udp://"),
                      (["--signing-key", "abcd"], "32 bytes"),
                      (["--param", "COM_OF_LOSS_T"], "NAME=VALUE"),
                      (["--param", "NOPE=1"], "autopilot.params"),
                      (["--speedup", "0"], "sitl.speedup"),
                      (["--home", "1,2"], "LAT,LON,ALT")]:
        with pytest.raises(ValueError, match=why):
            config_from_args(parser.parse_args(args))


def test_stream_schedule():
    sched = StreamSchedule({30: 100.0, 0: 1.0})
    due = [sched.due(0.01 * k) for k in range(101)]
    assert sum(30 in d for d in due) == 101 and sum(0 in d for d in due) == 2
    sched.set_interval(30, 100_000, 1.0)  # 10 Hz
    assert sum(30 in sched.due(1.0 + 0.01 * k) for k in range(100)) == 10
    sched.set_interval(30, -1, 2.0)
    assert sched.interval_s(30) is None and 30 not in sched.due(2.5)
    sched.set_interval(30, 0, 3.0)
    assert sched.interval_s(30) == pytest.approx(0.01)


def test_int_param_decoding_accepts_bytewise_and_cast():
    import struct

    bytewise = struct.unpack("<f", struct.pack("<i", 4))[0]
    assert _decode_int_param(bytewise, mavlink2.MAV_PARAM_TYPE_INT32) == 4
    assert _decode_int_param(4.0, mavlink2.MAV_PARAM_TYPE_INT32) == 4.0
    assert _decode_int_param(0.0, mavlink2.MAV_PARAM_TYPE_INT32) == 0.0


# --------------------------------------------------------------------------------------------
# Identity, requests, parameters, streams
# --------------------------------------------------------------------------------------------


def test_heartbeat_is_a_px4_quadrotor(client, sitl):
    hb = client.heartbeat()
    assert hb.type == mavlink2.MAV_TYPE_QUADROTOR
    assert hb.autopilot == mavlink2.MAV_AUTOPILOT_PX4
    assert hb.base_mode == 81 and hb.custom_mode == FlightMode.POSCTL.custom_mode
    assert hb.system_status == MavState.STANDBY
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    raw = next(r for m, r in client.messages if m is hb)
    assert raw[0] == 0xFD  # MAVLink 2
    ext = client.wait("EXTENDED_SYS_STATE")
    assert ext.landed_state == LandedState.ON_GROUND
    pos = client.wait("GLOBAL_POSITION_INT")
    assert pos.lat == pytest.approx(47.397742e7, abs=2) and pos.relative_alt == 0
    local = client.wait("LOCAL_POSITION_NED")
    assert abs(local.x) < 1e-6 and abs(local.z) < 1e-6  # origin: the boot pose


def test_requests_are_answered_and_acks_addressed_to_the_sender(sitl):
    with MavClient(42, 99) as other:
        addr = sitl.address()
        other.remote = addr
        since = other.mark()
        other.send(mavlink2.MAVLink_command_long_message(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0))
        version = other.wait("AUTOPILOT_VERSION", since=since)
        ack = other.wait("COMMAND_ACK", since=since)
        assert (ack.command, ack.result, ack.target_system, ack.target_component) == (
            512, 0, 42, 99)
        assert version.capabilities & mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        assert version.capabilities & mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
        assert version.flight_sw_version >> 24 == 1
        assert other.command(512, 242).result == 0
        assert other.wait("HOME_POSITION", since=since).latitude == pytest.approx(
            47.397742e7, abs=2)
        assert other.command(512, 4242).result == mavlink2.MAV_RESULT_DENIED
        assert other.command(520, 1).result == 0  # REQUEST_AUTOPILOT_CAPABILITIES
        assert other.command(31337).result == mavlink2.MAV_RESULT_UNSUPPORTED
        # a command for another system or component gets no answer at all
        with pytest.raises(TimeoutError):
            other.command(512, 148, target=(7, 1), timeout=0.5)
        with pytest.raises(TimeoutError):
            other.command(512, 148, target=(1, 100), timeout=0.5)
        assert other.command(512, 148, target=(0, 0)).result == 0  # broadcast is for us


def test_parameter_protocol(client, sitl):
    since = client.mark()
    client.send(mavlink2.MAVLink_param_request_list_message(1, 1))
    first = client.wait("PARAM_VALUE", since=since)
    count = first.param_count
    deadline = time.monotonic() + 5
    while len({m.param_id for m in client.received("PARAM_VALUE", since)}) < count:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    names = {m.param_id for m in client.received("PARAM_VALUE", since)}
    assert {"MIS_TAKEOFF_ALT", "COM_OF_LOSS_T", "COM_OBL_RC_ACT", "COM_DISARM_LAND",
            "COM_DISARM_PRFLT"} <= names
    indices = sorted({m.param_index for m in client.received("PARAM_VALUE", since)})
    assert indices == list(range(count))

    def read(name: str) -> Any:
        since = client.mark()
        client.send(mavlink2.MAVLink_param_request_read_message(1, 1, name.encode(), -1))
        return client.wait("PARAM_VALUE", lambda m: m.param_id == name, since=since)

    value = read("MIS_TAKEOFF_ALT")
    assert value.param_value == pytest.approx(2.5) and value.param_type == 9

    def set_param(name: str, value: float, ptype: int) -> Any:
        since = client.mark()
        client.send(mavlink2.MAVLink_param_set_message(1, 1, name.encode(), value, ptype))
        return client.wait("PARAM_VALUE", lambda m: m.param_id == name, since=since)

    assert set_param("MIS_TAKEOFF_ALT", 1.5, 9).param_value == pytest.approx(1.5)
    assert sitl.call(lambda s: s.autopilot.params.get("MIS_TAKEOFF_ALT")) == pytest.approx(1.5)
    import struct

    as_float = struct.unpack("<f", struct.pack("<i", 4))[0]  # INT32, PX4's bytewise encoding
    echo = set_param("COM_OBL_RC_ACT", as_float, 6)
    assert echo.param_type == 6
    assert struct.unpack("<i", struct.pack("<f", echo.param_value))[0] == 4
    since = client.mark()
    echo = set_param("COM_OF_LOSS_T", -5.0, 9)  # out of range: refused, old value echoed
    assert echo.param_value == pytest.approx(1.0)
    text = client.wait("STATUSTEXT", lambda m: "COM_OF_LOSS_T" in m.text, since=since)
    assert "must lie in" in text.text
    by_index = client.mark()
    client.send(mavlink2.MAVLink_param_request_read_message(1, 1, b"", 0))
    assert client.wait("PARAM_VALUE", since=by_index).param_index == 0
    with pytest.raises(TimeoutError):  # PX4 does not answer for unknown parameters
        client.send(mavlink2.MAVLink_param_set_message(1, 1, b"NO_SUCH_PARAM", 1.0, 9))
        client.wait("PARAM_VALUE", lambda m: m.param_id == "NO_SUCH_PARAM", timeout=0.5)


def _stamp_ms(m: Any) -> float | None:
    if hasattr(m, "time_boot_ms"):
        return float(m.time_boot_ms)
    if hasattr(m, "time_usec"):
        return m.time_usec / 1000.0
    return None


def _sim_rate(client: MavClient, msg_type: str, since: int) -> float:
    """Messages per sim second since a mark, timed by their own stamps or, for messages
    without one, by the LOCAL_POSITION_NED stamps of the same window."""
    msgs = client.received(msg_type, since)
    assert len(msgs) > 2, msg_type
    stamps = [_stamp_ms(m) for m in msgs]
    if stamps[0] is not None:
        return (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1000.0)
    clock = [m.time_boot_ms for m in client.received("LOCAL_POSITION_NED", since)]
    return len(msgs) / ((clock[-1] - clock[0]) / 1000.0)


def test_default_stream_rates_are_px4s(client, sitl):
    """The onboard set at PX4's rates, in sim time (the SITL runs 3x here)."""
    client.wait("ATTITUDE")
    since = client.mark()
    time.sleep(2.0)
    for msg_type, hz in [("ATTITUDE", 100), ("ATTITUDE_QUATERNION", 50),
                         ("GLOBAL_POSITION_INT", 50), ("HIGHRES_IMU", 50),
                         ("LOCAL_POSITION_NED", 30), ("ODOMETRY", 30), ("ALTITUDE", 10),
                         ("VFR_HUD", 10), ("SYS_STATUS", 5)]:
        assert _sim_rate(client, msg_type, since) == pytest.approx(hz, rel=0.1), msg_type
    counts = {t: len(client.received(t, since)) for t in
              ("HEARTBEAT", "EXTENDED_SYS_STATE", "BATTERY_STATUS", "HOME_POSITION",
               "TIMESYNC", "SYSTEM_TIME")}
    sim_s = 2.0 * SPEEDUP
    for msg_type, hz in [("HEARTBEAT", 1), ("EXTENDED_SYS_STATE", 5), ("TIMESYNC", 10),
                         ("SYSTEM_TIME", 1)]:
        assert counts[msg_type] == pytest.approx(hz * sim_s, rel=0.35, abs=1.5), msg_type
    assert counts["BATTERY_STATUS"] >= 2 and counts["HOME_POSITION"] >= 2


def test_normal_stream_set_for_a_ground_station():
    with MavClient() as gcs, SitlThread(SitlConfig(
            links=(LinkConfig.parse(gcs.url + "?streams=normal"),), speedup=SPEEDUP,
            zenoh_listen=())):
        gcs.wait("ATTITUDE")
        since = gcs.mark()
        time.sleep(2.0)
        assert _sim_rate(gcs, "ATTITUDE", since) == pytest.approx(15, rel=0.15)
        assert _sim_rate(gcs, "GLOBAL_POSITION_INT", since) == pytest.approx(5, rel=0.2)
        assert not gcs.received("HIGHRES_IMU", since) and not gcs.received("ODOMETRY", since)
        assert gcs.received("GPS_RAW_INT", since)


def test_set_and_get_message_interval(client, sitl):
    assert client.command(511, 30, 100_000).result == 0  # ATTITUDE at 10 Hz
    time.sleep(0.2)
    since = client.mark()
    time.sleep(1.5)
    assert _sim_rate(client, "ATTITUDE", since) == pytest.approx(10, rel=0.15)
    since = client.mark()
    assert client.command(510, 30).result == 0
    assert client.wait("MESSAGE_INTERVAL", since=since).interval_us == 100_000
    assert client.command(511, 30, -1).result == 0
    time.sleep(0.3)
    since = client.mark()
    time.sleep(0.5)
    assert not client.received("ATTITUDE", since)
    assert client.command(511, 30, 0).result == 0  # back to the default
    time.sleep(0.2)
    since = client.mark()
    time.sleep(1.0)
    assert _sim_rate(client, "ATTITUDE", since) == pytest.approx(100, rel=0.15)
    assert client.command(511, 49, 1_000_000).result == 0  # GPS_GLOBAL_ORIGIN, not default
    assert client.wait("GPS_GLOBAL_ORIGIN", timeout=3).latitude == pytest.approx(
        47.397742e7, abs=2)
    assert client.command(511, 4242, 1000).result == mavlink2.MAV_RESULT_FAILED


def test_mission_list_is_empty_and_time_sync_and_ping_answer(client, sitl):
    since = client.mark()
    for mission_type in (0, 1, 2):
        client.send(mavlink2.MAVLink_mission_request_list_message(1, 1, mission_type))
        count = client.wait("MISSION_COUNT", lambda m, t=mission_type: m.mission_type == t,
                            since=since)
        assert count.count == 0 and count.target_system == 255
    since = client.mark()
    client.send(mavlink2.MAVLink_timesync_message(0, 123456789))
    reply = client.wait("TIMESYNC", lambda m: m.ts1 == 123456789, since=since)
    assert reply.tc1 > 0
    client.send(mavlink2.MAVLink_ping_message(987654, 7, 0, 0))
    pong = client.wait("PING", lambda m: m.seq == 7, since=since)
    assert (pong.time_usec, pong.target_system, pong.target_component) == (987654, 255, 190)


def test_a_ground_station_handshake_is_answered(client, sitl):
    """What QGroundControl asks a PX4 autopilot for when it connects: capabilities, protocol
    version, component metadata and modes (PX4 answers what it has), home, the parameter
    list and the three plan lists."""
    client.send(mavlink2.MAVLink_heartbeat_message(6, 8, 192, 0, 4, 3))
    assert client.command(520, 1).result == 0  # REQUEST_AUTOPILOT_CAPABILITIES
    client.wait("AUTOPILOT_VERSION", since=0)
    assert client.command(519, 1).result == mavlink2.MAV_RESULT_UNSUPPORTED  # no definition
    for msg_id in (395, 397, 435):  # COMPONENT_INFORMATION, COMPONENT_METADATA, AVAILABLE_MODES
        assert client.command(512, msg_id).result == mavlink2.MAV_RESULT_DENIED
    assert client.command(410).result == 0  # GET_HOME_POSITION
    since = client.mark()
    client.send(mavlink2.MAVLink_param_request_list_message(1, 0))
    client.wait("PARAM_VALUE", lambda m: m.param_index == m.param_count - 1, since=since)
    for mission_type in (0, 1, 2):
        client.send(mavlink2.MAVLink_mission_request_list_message(1, 0, mission_type))
        client.wait("MISSION_COUNT", lambda m, t=mission_type: m.mission_type == t, since=since)
    client.send(mavlink2.MAVLink_mission_count_message(1, 1, 3, 0))  # an upload: refused
    ack = client.wait("MISSION_ACK", since=since)
    assert ack.type == mavlink2.MAV_MISSION_UNSUPPORTED
    client.send(mavlink2.MAVLink_system_time_message(int(time.time() * 1e6), 0))
    client.send(mavlink2.MAVLink_manual_control_message(1, 0, 0, 500, 0, 0))
    assert client.command(512, 148).result == 0
    assert sitl.call(lambda s: s.links[0].stats.handler_errors) == 0


def test_every_sender_is_a_peer_answered_at_its_own_address(client, sitl):
    """Per-peer addressing: a second client on the same link gets its acks and the streams."""
    with MavClient(200, 1) as second:
        second.remote = sitl.address()
        second.send(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
        assert second.command(512, 148).target_system == 200
        second.wait("ATTITUDE", timeout=5)
        since = client.mark()
        second.command(400, 1)
        with pytest.raises(TimeoutError):  # the first client does not see the second's ack
            client.wait("COMMAND_ACK", since=since, timeout=0.5)
        client.heartbeat(lambda m: m.base_mode & 128)


# --------------------------------------------------------------------------------------------
# Flying at the message level
# --------------------------------------------------------------------------------------------


def test_arm_take_off_hold_land_and_auto_disarm(client, sitl):
    since = client.mark()
    assert client.command(400, 1).result == 0
    client.heartbeat(lambda m: m.base_mode & 128 and m.system_status == MavState.ACTIVE)
    assert client.command(22, *NAN7).result == 0
    client.heartbeat(lambda m: m.custom_mode == FlightMode.TAKEOFF.custom_mode)
    client.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == LandedState.TAKEOFF)
    client.heartbeat(lambda m: m.custom_mode == FlightMode.HOLD.custom_mode, timeout=15)
    time.sleep(1.0)
    pos = client.wait("GLOBAL_POSITION_INT")
    assert pos.relative_alt == pytest.approx(2500, abs=80)
    assert wait_local(client, lambda m: True).z == pytest.approx(-2.5, abs=0.08)
    assert client.wait("EXTENDED_SYS_STATE").landed_state == LandedState.IN_AIR
    assert client.command(400, 0).result == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
    assert client.command(21, *NAN7).result == 0
    client.heartbeat(lambda m: m.custom_mode == FlightMode.LAND.custom_mode)
    client.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == LandedState.ON_GROUND,
                timeout=15)
    client.heartbeat(lambda m: not m.base_mode & 128, timeout=5)
    texts = [m.text for m in client.received("STATUSTEXT", since)]
    assert "Takeoff complete" in texts and any("auto disarm on land" in t for t in texts)
    assert sitl.call(lambda s: s.quad.collisions) == 0


def test_offboard_position_setpoints_fly_north_in_ned_and_plus_y_in_enu(client, sitl):
    take_off(client, 1.5)
    assert client.command(176, 129, 6, 0).result == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
    start = sitl.call(lambda s: s.quad.position_enu_m)
    target = local_target(MASK_POSITION_YAW, pos=(2.0, 0.0, -1.5), yaw=0.0)  # 2 m north
    with streaming(client, lambda: target):
        time.sleep(0.2)
        assert client.command(176, 129, 6, 0).result == 0
        client.heartbeat(lambda m: m.custom_mode == FlightMode.OFFBOARD.custom_mode and
                         m.base_mode == 145)
        local = wait_local(client, lambda m: abs(m.x - 2.0) < 0.05 and abs(m.vx) < 0.05,
                           timeout=15)
        assert abs(local.y) < 0.05 and local.z == pytest.approx(-1.5, abs=0.05)
        att = client.wait("ATTITUDE", lambda m: abs(m.yaw) < 0.02, timeout=10)
        assert abs(att.roll) < 0.05
        end = sitl.call(lambda s: s.quad.state)
        np.testing.assert_allclose(end.position_enu_m[:2] - start[:2], [0.0, 2.0], atol=0.06)
        assert quat_to_euler(end.quat_wxyz)[2] == pytest.approx(math.pi / 2, abs=0.03)
        odo = client.wait("ODOMETRY")
        assert odo.x == pytest.approx(2.0, abs=0.06) and odo.frame_id == 1
        target_msg = client.wait("POSITION_TARGET_LOCAL_NED")
        assert target_msg.x == pytest.approx(2.0) and target_msg.z == pytest.approx(-1.5)


@pytest.mark.parametrize(("mask", "kwargs", "check"), [
    (MASK_VELOCITY_YAW, {"vel": (0.0, 1.0, 0.0), "yaw": math.pi / 2},
     lambda m: abs(m.vy - 1.0) < 0.1 and abs(m.vx) < 0.1),
    (MASK_POS_VEL, {"pos": (-1.0, 1.0, -2.0), "vel": (0.0, 0.0, 0.0)},
     lambda m: abs(m.x + 1.0) < 0.08 and abs(m.y - 1.0) < 0.08 and abs(m.z + 2.0) < 0.08),
    (MASK_POS_VEL_ACC, {"pos": (1.0, -1.0, -1.2)},
     lambda m: abs(m.x - 1.0) < 0.08 and abs(m.y + 1.0) < 0.08 and abs(m.z + 1.2) < 0.08),
    (MASK_ACCELERATION, {"acc": (0.5, 0.0, 0.0)}, lambda m: m.vx > 0.4),
    (MASK_BODY_VEL_YAW_RATE, {"vel": (0.0, 0.0, 0.0), "yaw_rate": 0.6, "frame": 8},
     None),
], ids=["velocity", "position+velocity", "position+velocity+acceleration", "acceleration",
        "body-velocity+yaw-rate"])
def test_offboard_type_masks(client, sitl, mask, kwargs, check):
    take_off(client, 1.5)
    target = local_target(mask, **kwargs)
    with streaming(client, lambda: target):
        time.sleep(0.2)
        assert client.command(176, 129, 6, 0).result == 0
        if check is not None:
            wait_local(client, check, timeout=15)
        else:  # yaw rate 0.6 rad/s clockwise seen from above (NED)
            att = client.wait("ATTITUDE", lambda m: abs(m.yawspeed - 0.6) < 0.05, timeout=10)
            assert abs(att.rollspeed) < 0.05
        assert client.heartbeat().custom_mode == FlightMode.OFFBOARD.custom_mode


def test_offboard_loss_fails_safe_to_hold_with_critical_status(client, sitl):
    take_off(client, 1.5)
    target = local_target(MASK_POSITION_YAW, pos=(0.0, 1.0, -1.5), yaw=0.0)
    with streaming(client, lambda: target):
        time.sleep(0.2)
        assert client.command(176, 129, 6, 0).result == 0
        wait_local(client, lambda m: abs(m.y - 1.0) < 0.1, timeout=10)
    since = client.mark()
    hb = client.heartbeat(lambda m: m.custom_mode == FlightMode.HOLD.custom_mode, timeout=5)
    assert hb.system_status == MavState.CRITICAL and hb.base_mode & 128
    assert any("Failsafe" in m.text for m in client.received("STATUSTEXT", since))
    before = wait_local(client, lambda m: True)
    time.sleep(1.0)
    after = wait_local(client, lambda m: True)
    assert math.dist((before.x, before.y, before.z), (after.x, after.y, after.z)) < 0.2
    assert client.command(176, 129, 4, 3).result == 0  # the user takes over: failsafe ends
    client.heartbeat(lambda m: m.system_status == MavState.ACTIVE)


def test_nan_setpoints_are_rejected_and_the_vehicle_holds(client, sitl):
    take_off(client, 1.5)
    good = local_target(MASK_VELOCITY_YAW, vel=(0.0, 0.5, 0.0), yaw=0.0)
    with streaming(client, lambda: good):
        time.sleep(0.2)
        assert client.command(176, 129, 6, 0).result == 0
        wait_local(client, lambda m: m.vy > 0.4, timeout=10)
    bad = local_target(MASK_VELOCITY_YAW, vel=(math.nan, 0.5, 0.0), yaw=0.0)
    since = client.mark()
    with streaming(client, lambda: bad):
        text = client.wait("STATUSTEXT", lambda m: "rejected" in m.text, since=since)
        assert "not finite" in text.text
        wait_local(client, lambda m: abs(m.vy) < 0.1, timeout=10)
        held = wait_local(client, lambda m: True)
        time.sleep(0.5)
        assert math.dist((held.x, held.y), (wait_local(client, lambda m: True).x,
                                            wait_local(client, lambda m: True).y)) < 0.2
    rejected = sitl.call(lambda s: s.autopilot.rejected_setpoints)
    assert rejected > 3
    client.heartbeat(lambda m: m.system_status == MavState.CRITICAL, timeout=5)  # then lost


def test_attitude_and_body_rate_setpoints(client, sitl):
    take_off(client, 1.5)
    hover = sitl.call(lambda s: s.config.vehicle.hover_thrust_n * 4 /
                      s.autopilot.config.max_thrust_n)
    yaw_ned = client.wait("ATTITUDE").yaw
    q = [math.cos(yaw_ned / 2), 0.0, 0.0, math.sin(yaw_ned / 2)]
    level = mavlink2.MAVLink_set_attitude_target_message(0, 1, 1, 7, q, 0, 0, 0, hover)
    z0 = wait_local(client, lambda m: True).z
    with streaming(client, lambda: level):
        time.sleep(0.2)
        assert client.command(176, 129, 6, 0).result == 0
        time.sleep(1.0)
        assert wait_local(client, lambda m: True).z == pytest.approx(z0, abs=0.3)
        assert abs(client.wait("ATTITUDE").roll) < 0.05
        assert client.wait("ATTITUDE_TARGET").thrust == pytest.approx(hover, rel=1e-3)
    rates = mavlink2.MAVLink_set_attitude_target_message(0, 1, 1, 128, [1, 0, 0, 0], 0.0, 0.0,
                                                         0.5, hover)
    with streaming(client, lambda: rates):
        client.wait("ATTITUDE", lambda m: abs(m.yawspeed - 0.5) < 0.08, timeout=10)


def test_out_of_range_and_odd_setpoints_are_rejected(client, sitl):
    take_off(client, 1.5)
    hold = local_target(MASK_POSITION_YAW, pos=(0.0, 0.0, -1.5))
    with streaming(client, lambda: hold):
        time.sleep(0.2)
        assert client.command(176, 129, 6, 0).result == 0
        for bad, why in [(local_target(MASK_POSITION_YAW, pos=(1e9, 0.0, -1.5)), "range"),
                         (local_target(MASK_POSITION_YAW, frame=9), "frame"),
                         (local_target(0x0FFF), "no position"),
                         (local_target(MASK_VELOCITY_YAW, vel=(math.inf, 0, 0)), "finite"),
                         (local_target(0x9FC), "axis")]:
            # The rejection STATUSTEXT is rate limited (1 s of sim time): send the bad setpoint
            # until one is reported, rather than guess how long a loaded machine takes for the
            # sim to run through that second (a fixed 0.4 s wall sleep timed out in CI).
            since = client.mark()
            deadline = time.monotonic() + 10.0
            while True:
                client.send(bad)
                try:
                    client.wait("STATUSTEXT", lambda m, w=why: w in m.text, since=since,
                                timeout=0.25)
                    break
                except TimeoutError:
                    if time.monotonic() > deadline:
                        raise
        local = wait_local(client, lambda m: True)
        assert math.hypot(local.x, local.y) < 0.3


# --------------------------------------------------------------------------------------------
# The process and the camera
# --------------------------------------------------------------------------------------------


def test_depth_frames_carry_the_vehicle_clock_and_the_camera_mount():
    """Rendered from the body pose composed with the camera-to-body transform, stamped with
    the sim clock (time_boot_ms), encoded in the wire format."""
    from tacflight import wire

    server = SitlServer(SitlConfig(zenoh_listen=(), camera_translation_m=(0.1, 0.0, 0.05)))
    for _ in range(37):
        server.step()
    t_us = round(server.sim_time_s * 1e6)
    msg = wire.decode_depth_frame(server.render_frame())
    assert msg.stamp_us == t_us and msg.time_boot_ms == t_us // 1000
    np.testing.assert_allclose(msg.camera_to_body_translation_m, [0.1, 0.0, 0.05])
    state = server.quad.state
    pose = server.camera_pose()
    np.testing.assert_allclose(pose.position_enu_m,
                               state.position_enu_m + state.rotation() @ [0.1, 0.0, 0.05])
    np.testing.assert_allclose(pose.quat_wxyz, state.quat_wxyz, atol=1e-12)
    expected = server.camera.render(pose)
    np.testing.assert_array_equal(msg.depth_m, expected)
    assert msg.sequence == 0 and wire.decode_depth_frame(server.render_frame()).sequence == 1


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_process_speaks_mavlink_publishes_depth_frames_and_stops_on_sigterm():
    import zenoh

    from tacflight import wire

    port = _free_tcp_port()
    with MavClient() as client:
        proc = subprocess.Popen(
            [sys.executable, "-m", "sitl", "--mavlink", client.url, "--zenoh",
             f"tcp/127.0.0.1:{port}", "--vehicle-id", "testcopter", "--speedup", "2",
             "--log-level", "WARNING"], cwd=REPO,
            env=child_env({**os.environ, "PYTHONPATH": str(REPO)}))
        frames: list[bytes] = []
        session = None
        try:
            hb = client.heartbeat(timeout=20)
            assert hb.autopilot == mavlink2.MAV_AUTOPILOT_PX4
            cfg = zenoh.Config()
            cfg.insert_json5("mode", '"peer"')
            cfg.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
            cfg.insert_json5("listen/endpoints", "[]")
            cfg.insert_json5("scouting/multicast/enabled", "false")
            session = zenoh.open(cfg)
            sub = session.declare_subscriber(
                "tacflight/testcopter/camera/depth",
                lambda sample: frames.append(bytes(sample.payload.to_bytes())))
            deadline = time.monotonic() + 15
            while len(frames) < 5 and time.monotonic() < deadline:
                time.sleep(0.05)
            boot_ms = client.wait("ATTITUDE").time_boot_ms
            sub.undeclare()
            assert len(frames) >= 5
            msgs = [wire.decode_depth_frame(f) for f in frames]
            seqs = [m.sequence for m in msgs]
            assert seqs == sorted(seqs)
            last = msgs[-1]
            assert abs(last.time_boot_ms - boot_ms) < 2000  # the vehicle's clock
            stamps = [m.stamp_us for m in msgs]
            gaps = np.diff(stamps) / 1e6
                # 15 Hz in sim time, each frame at the controller step (5 ms) it falls in
            assert np.all(np.abs(gaps[gaps < 0.1] - 1 / 15) <= 0.0051)
            assert np.mean(gaps[gaps < 0.1]) == pytest.approx(1 / 15, abs=0.004)
            k = last.intrinsics
            assert (k.width_px, k.height_px) == (160, 120) and k.fx_px == pytest.approx(80.0)
            np.testing.assert_allclose(last.camera_to_body_translation_m, [0.1, 0.0, 0.0])
            np.testing.assert_allclose(last.camera_to_body_quat_wxyz, [1, 0, 0, 0])
            assert last.depth_m.shape == (120, 160) and np.isfinite(last.depth_m).any()
            frame = last.to_depth_frame()
            assert frame.camera.hfov_deg == pytest.approx(90.0)
        finally:
            if session is not None:
                session.close()
            proc.send_signal(signal.SIGTERM)
            code = proc.wait(15)
        assert code == 0


def test_process_rejects_bad_arguments():
    result = subprocess.run([sys.executable, "-m", "sitl", "--mavlink", "bogus://x"], cwd=REPO,
                            capture_output=True, text=True, timeout=60,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    assert result.returncode == 2 and "udp://" in result.stderr
