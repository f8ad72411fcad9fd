"""The fault-injection relays (sitl.faults): each fault kind happens at about its rate (seeded
RNGs and enough samples, so the bounds cannot flake), cuts and pauses block traffic and then
let it through again, corrupted MAVLink and depth frames are rejected by their decoders, and
the MAVLink relay carries a real SITL link both ways."""

from __future__ import annotations

import asyncio
import hashlib
import itertools
import math
import socket
import threading
import time
from collections import Counter
from collections.abc import Awaitable, Callable, Iterator
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sitl.faults import (
    DepthFaultRelay,
    FrameFaults,
    LinkFaults,
    MavlinkFaultRelay,
    RelayFaults,
    zenoh_peer_config,
)
from tacflight import wire

LOOPBACK = "127.0.0.1"


def sigma_bounds(n: int, rate: float, k: float = 6.0) -> tuple[float, float]:
    """``n * rate`` ± ``k`` binomial standard deviations (and at least ± 3)."""
    sd = math.sqrt(n * rate * (1 - rate))
    return n * rate - max(3.0, k * sd), n * rate + max(3.0, k * sd)


def in_bounds(count: int, n: int, rate: float) -> bool:
    lo, hi = sigma_bounds(n, rate)
    return lo <= count <= hi


# --------------------------------------------------------------------------------------------
# UDP harness: a "SITL" end and a "daemon" end around the relay, all on one event loop
# --------------------------------------------------------------------------------------------


class Endpoint(asyncio.DatagramProtocol):
    """A loopback UDP socket recording (monotonic time, bytes, source) of what it receives."""

    def __init__(self) -> None:
        self.received: list[tuple[float, bytes, tuple[str, int]]] = []
        self.transport: asyncio.DatagramTransport | None = None
        self.echo = False

    def connection_made(self, transport: Any) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.received.append((time.monotonic(), data, (addr[0], addr[1])))
        if self.echo and self.transport is not None:
            self.transport.sendto(data, addr)

    @property
    def address(self) -> tuple[str, int]:
        assert self.transport is not None
        host, port = self.transport.get_extra_info("sockname")[:2]
        return host, port

    def send(self, data: bytes, addr: tuple[str, int]) -> None:
        assert self.transport is not None
        self.transport.sendto(data, addr)


async def endpoint() -> Endpoint:
    loop = asyncio.get_running_loop()
    _, proto = await loop.create_datagram_endpoint(Endpoint, local_addr=(LOOPBACK, 0))
    sock = proto.transport.get_extra_info("socket")
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    return proto


def payload(i: int) -> bytes:
    """Datagram ``i``: its index and a digest of it (no corruption turns one into another)."""
    head = i.to_bytes(4, "little")
    return head + hashlib.sha256(head).digest()


ORIGINALS = {payload(i): i for i in range(5000)}


async def until(cond: Callable[[], bool], timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise TimeoutError("condition not met")
        await asyncio.sleep(0.01)


async def quiet(relay: MavlinkFaultRelay, *sinks: Endpoint, settle: float = 0.3) -> None:
    """Wait until nothing is in flight in the relay and the sinks have stopped growing."""
    await until(lambda: relay.in_flight == 0)
    last = -1
    while sum(len(s.received) for s in sinks) != last:
        last = sum(len(s.received) for s in sinks)
        await asyncio.sleep(settle)


async def read_up_to(relay: MavlinkFaultRelay, count: int) -> None:
    """Wait until the relay has read ``count`` datagrams from the SITL side."""
    await until(lambda: relay.counters()["forward"]["received"] >= count)


async def pump(src: Endpoint, dest: tuple[str, int], indices: range, batch: int = 20,
               relay: MavlinkFaultRelay | None = None, window: int = 64) -> dict[int, float]:
    """Send ``payload(i)`` for each index, paced so that no socket buffer overflows; returns
    the send times. With ``relay``, after each batch wait until the relay has read all but
    ``window`` of the datagrams sent (flow control: on a busy machine a fixed pace let
    loopback UDP drop a fifth of the stream in a full socket buffer before the relay read
    it, and the rates, counted against all that was sent, fell outside their bounds)."""
    sent = {}
    for k, i in enumerate(indices):
        sent[i] = time.monotonic()
        src.send(payload(i), dest)
        if k % batch == batch - 1:
            await asyncio.sleep(0.002)
            if relay is not None:
                await read_up_to(relay, k + 1 - window)
    return sent


def run(coro_fn: Callable[[], Awaitable[None]]) -> None:
    asyncio.run(coro_fn())  # type: ignore[arg-type]


async def relay_between(faults: RelayFaults) -> tuple[MavlinkFaultRelay, Endpoint, Endpoint]:
    sitl, daemon = await endpoint(), await endpoint()
    relay = MavlinkFaultRelay((LOOPBACK, 0), daemon.address, faults)
    await relay.start()
    return relay, sitl, daemon


# --------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"drop": 1.5}, "drop"), ({"corrupt": -0.1}, "corrupt"), ({"duplicate": math.nan},
                                                              "duplicate"),
    ({"reorder": 2}, "reorder"), ({"delay_s": -1.0}, "delay_s"),
    ({"jitter_s": math.inf}, "jitter_s"), ({"reorder_hold_s": 0.0}, "reorder_hold_s"),
])
def test_link_faults_are_validated_with_the_field_named(kwargs: dict[str, float], field: str
                                                        ) -> None:
    with pytest.raises(ValueError, match=field):
        LinkFaults(**kwargs)


def test_relay_parameters_are_validated() -> None:
    with pytest.raises(ValueError, match="seed"):
        RelayFaults(seed=-1)
    with pytest.raises(ValueError, match="forward"):
        RelayFaults(forward={"drop": 0.1})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="faults: drop"):
        RelayFaults.both(drop=3.0)
    with pytest.raises(ValueError, match="listen must be a loopback"):
        MavlinkFaultRelay(("192.0.2.1", 14540), (LOOPBACK, 14541))
    with pytest.raises(ValueError, match="target port"):
        MavlinkFaultRelay((LOOPBACK, 0), (LOOPBACK, 0))
    with pytest.raises(ValueError, match="target port"):
        MavlinkFaultRelay((LOOPBACK, 0), (LOOPBACK, 70000))
    with pytest.raises(ValueError, match="truncate"):
        FrameFaults(truncate=0.6, garbage=0.6)
    with pytest.raises(ValueError, match="garbage"):
        FrameFaults(garbage=-0.5)
    with pytest.raises(ValueError, match="connect"):
        DepthFaultRelay(connect=["tcp/192.0.2.7:7447"])
    with pytest.raises(ValueError, match="differ"):
        DepthFaultRelay(source_key="a/b", dest_key="a/b", connect=["tcp/127.0.0.1:7447"])
    with pytest.raises(ValueError, match="listen"):
        zenoh_peer_config(listen=["tcp/0.0.0.0:7447"])
    assert not LinkFaults().active and LinkFaults(jitter_s=0.1).active


# --------------------------------------------------------------------------------------------
# MAVLink relay: rates
# --------------------------------------------------------------------------------------------

N = 2000


def test_clean_relay_delivers_everything_in_order_both_ways() -> None:
    async def scenario() -> None:
        relay, sitl, daemon = await relay_between(RelayFaults())
        daemon.echo = True
        try:
            await pump(sitl, relay.listen_address, range(300), relay=relay)
            await quiet(relay, sitl, daemon)
            assert [ORIGINALS[d] for _, d, _ in daemon.received] == list(range(300))
            assert [ORIGINALS[d] for _, d, _ in sitl.received] == list(range(300))
            # The daemon sees the relay as its peer; the SITL gets replies from its remote port.
            assert {a for _, _, a in daemon.received} == {relay.relay_address}
            assert {a for _, _, a in sitl.received} == {relay.listen_address}
            c = relay.counters()
            for name in ("forward", "reverse"):
                assert c[name]["received"] == c[name]["delivered"] == 300
                assert sum(c[name].values()) == 600
        finally:
            await relay.stop()
    run(scenario)


@pytest.mark.parametrize("rate", [0.05, 0.2, 0.5])
def test_drop_rate(rate: float) -> None:
    async def scenario() -> None:
        relay, sitl, daemon = await relay_between(RelayFaults.both(seed=11, drop=rate))
        try:
            await pump(sitl, relay.listen_address, range(N), relay=relay)
            await quiet(relay, daemon)
            c = relay.counters()["forward"]
            assert c["received"] == N
            assert in_bounds(c["dropped"], N, rate), c
            assert len(daemon.received) == c["delivered"] == N - c["dropped"]
            got = [ORIGINALS[d] for _, d, _ in daemon.received]
            assert got == sorted(got)  # dropping does not reorder
        finally:
            await relay.stop()
    run(scenario)


def test_corrupt_rate_and_every_corrupted_datagram_differs() -> None:
    async def scenario() -> None:
        relay, sitl, daemon = await relay_between(RelayFaults.both(seed=5, corrupt=0.3))
        try:
            await pump(sitl, relay.listen_address, range(N), relay=relay)
            await quiet(relay, daemon)
            c = relay.counters()["forward"]
            bad = [d for _, d, _ in daemon.received if d not in ORIGINALS]
            assert in_bounds(c["corrupted"], N, 0.3), c
            assert len(bad) == c["corrupted"]
            assert len(daemon.received) == N
            assert all(len(d) == len(payload(0)) for d in bad)  # flipped, not cut
        finally:
            await relay.stop()
    run(scenario)


def test_duplicate_rate() -> None:
    async def scenario() -> None:
        relay, sitl, daemon = await relay_between(RelayFaults.both(seed=3, duplicate=0.25))
        try:
            await pump(sitl, relay.listen_address, range(N), relay=relay)
            await quiet(relay, daemon)
            c = relay.counters()["forward"]
            seen = Counter(ORIGINALS[d] for _, d, _ in daemon.received)
            twice = sum(1 for v in seen.values() if v == 2)
            assert set(seen) == set(range(N)) and max(seen.values()) == 2
            assert twice == c["duplicated"] and in_bounds(twice, N, 0.25), c
            assert c["delivered"] == N + twice
        finally:
            await relay.stop()
    run(scenario)


def test_reorder_rate() -> None:
    async def scenario() -> None:
        relay, sitl, daemon = await relay_between(RelayFaults.both(seed=8, reorder=0.2))
        try:
            await pump(sitl, relay.listen_address, range(N), relay=relay)
            await quiet(relay, daemon)
            c = relay.counters()["forward"]
            got = [ORIGINALS[d] for _, d, _ in daemon.received]
            assert sorted(got) == list(range(N))
            high = -1
            late = 0
            for i in got:
                if i < high:
                    late += 1
                high = max(high, i)
            assert in_bounds(c["reordered"], N, 0.2), c
            # Each held datagram arrives after a later one, but a hold can end by timeout
            # at a pause in the stream (between batches).
            assert 0.8 * c["reordered"] <= late <= c["reordered"]
        finally:
            await relay.stop()
    run(scenario)


def test_delay_and_jitter() -> None:
    delay, jitter = 0.05, 0.05

    async def scenario() -> None:
        relay, sitl, daemon = await relay_between(
            RelayFaults.both(seed=2, delay_s=delay, jitter_s=jitter))
        try:
            sent = await pump(sitl, relay.listen_address, range(400), batch=4)
            await quiet(relay, daemon)
            c = relay.counters()["forward"]
            assert c["delayed"] == c["delivered"] == 400
            lat = np.array([t - sent[ORIGINALS[d]] for t, d, _ in daemon.received])
            assert lat.min() >= delay - 2e-3  # never early
            got = [ORIGINALS[d] for _, d, _ in daemon.received]
            inversions = sum(1 for a, b in itertools.pairwise(got) if b < a)
            assert inversions > 20  # 50 ms of jitter on datagrams ~0.5 ms apart reorders
        finally:
            await relay.stop()
    run(scenario)


def test_directions_have_their_own_rates_and_the_reverse_goes_to_the_sitl() -> None:
    faults = RelayFaults(forward=LinkFaults(drop=0.1), reverse=LinkFaults(drop=0.4), seed=21)

    async def scenario() -> None:
        relay, sitl, daemon = await relay_between(faults)
        daemon.echo = True
        try:
            # Both directions share the one event loop here, so the stream is paced slower.
            await pump(sitl, relay.listen_address, range(N), batch=5)
            await quiet(relay, sitl, daemon)
            c = relay.counters()
            fwd, rev = c["forward"], c["reverse"]
            # The rates are of what the relay read: on a busy machine loopback UDP can lose
            # datagrams in a full socket buffer before it does (a CI run read 1,440 of 2,000
            # at the faster pace), which is not the relay's doing.
            assert fwd["received"] >= N // 2, c
            assert in_bounds(fwd["dropped"], fwd["received"], 0.1), c
            # Every delivered datagram comes back through the reverse direction, at its rate.
            assert fwd["delivered"] // 2 <= rev["received"] <= fwd["delivered"], c
            assert in_bounds(rev["dropped"], rev["received"], 0.4), c
            assert len(sitl.received) == rev["delivered"] == rev["received"] - rev["dropped"]
        finally:
            await relay.stop()
    run(scenario)


def test_same_seed_same_faults_and_new_seed_other_faults() -> None:
    faults = RelayFaults.both(seed=4, drop=0.2, corrupt=0.2, duplicate=0.2, reorder=0.2)

    async def once(f: RelayFaults) -> list[bytes]:
        relay, sitl, daemon = await relay_between(f)
        try:
            await pump(sitl, relay.listen_address, range(500), relay=relay)
            await quiet(relay, daemon)
            return [d for _, d, _ in daemon.received]
        finally:
            await relay.stop()

    async def scenario() -> None:
        a, b = await once(faults), await once(faults)
        other = await once(RelayFaults.both(seed=5, drop=0.2, corrupt=0.2, duplicate=0.2,
                                            reorder=0.2))
        assert a == b
        assert other != a
    run(scenario)


def test_reverse_traffic_before_any_forward_traffic_is_unroutable() -> None:
    async def scenario() -> None:
        relay, _sitl, daemon = await relay_between(RelayFaults())
        try:
            for i in range(5):
                daemon.send(payload(i), relay.relay_address)
            stranger = await endpoint()
            stranger.send(payload(9), relay.relay_address)
            await until(lambda: relay.counters()["reverse"]["unroutable"] == 5
                        and relay.counters()["reverse"]["foreign"] == 1)
        finally:
            await relay.stop()
    run(scenario)


# --------------------------------------------------------------------------------------------
# MAVLink relay: cuts
# --------------------------------------------------------------------------------------------


def test_cut_blocks_both_ways_then_restore_lets_traffic_through() -> None:
    async def scenario() -> None:
        relay, sitl, daemon = await relay_between(RelayFaults())
        daemon.echo = True
        try:
            await pump(sitl, relay.listen_address, range(10))
            await quiet(relay, sitl, daemon)
            relay.cut(30.0)
            assert relay.is_cut
            await pump(sitl, relay.listen_address, range(10, 60))
            for i in range(5):
                daemon.send(payload(100 + i), relay.relay_address)
            await until(lambda: relay.counters()["forward"]["cut"] == 50
                        and relay.counters()["reverse"]["cut"] == 5)
            assert len(daemon.received) == 10 and len(sitl.received) == 10
            relay.restore()
            assert not relay.is_cut
            await pump(sitl, relay.listen_address, range(60, 80))
            await quiet(relay, sitl, daemon)
            assert [ORIGINALS[d] for _, d, _ in daemon.received] == [*range(10), *range(60, 80)]
            assert [ORIGINALS[d] for _, d, _ in sitl.received] == [*range(10), *range(60, 80)]
        finally:
            await relay.stop()
    run(scenario)


def test_cut_ends_by_itself() -> None:
    async def scenario() -> None:
        relay, sitl, daemon = await relay_between(RelayFaults())
        try:
            relay.cut(0.3)
            await until(lambda: not relay.is_cut)
            await pump(sitl, relay.listen_address, range(20))
            await quiet(relay, daemon)
            assert len(daemon.received) == 20
        finally:
            await relay.stop()
    run(scenario)


def test_cut_drops_datagrams_in_flight() -> None:
    async def scenario() -> None:
        relay, sitl, daemon = await relay_between(RelayFaults.both(delay_s=0.3))
        try:
            await pump(sitl, relay.listen_address, range(20))
            await until(lambda: relay.counters()["forward"]["received"] == 20)
            relay.cut(30.0)
            await quiet(relay, daemon)
            c = relay.counters()["forward"]
            assert daemon.received == [] and c["cut"] == 20 and c["delivered"] == 0
        finally:
            await relay.stop()
    run(scenario)


def test_corrupted_mavlink_is_rejected_by_the_parser() -> None:
    async def scenario() -> None:
        relay, sitl, daemon = await relay_between(RelayFaults.both(seed=1, corrupt=1.0))
        enc = mavlink2.MAVLink(None, 1, 1)
        try:
            for i in range(300):
                msg = mavlink2.MAVLink_heartbeat_message(2, 12, 129, 0x60000, 4, 3)
                enc.seq = i % 256
                sitl.send(msg.pack(enc), relay.listen_address)
                if i % 20 == 19:
                    await asyncio.sleep(0.002)
            await quiet(relay, daemon)
            good = 0
            for _, data, _ in daemon.received:
                dec = mavlink2.MAVLink(None)
                dec.robust_parsing = True
                msgs = dec.parse_buffer(bytearray(data)) or []
                # A corrupted message id decodes as UNKNOWN_<id>: pymavlink cannot check the
                # CRC of a message it does not know (no CRC_EXTRA), so it is not "good".
                good += sum(1 for m in msgs if m.get_type() != "BAD_DATA"
                            and not m.get_type().startswith("UNKNOWN"))
            assert len(daemon.received) == 300 == relay.counters()["forward"]["corrupted"]
            assert good == 0
        finally:
            await relay.stop()
    run(scenario)


# --------------------------------------------------------------------------------------------
# MAVLink relay in front of the real SITL
# --------------------------------------------------------------------------------------------


class LoopThread:
    """An event loop on a background thread (the relay's), for blocking test clients."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)

    def __enter__(self) -> LoopThread:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)
        self.loop.close()

    def run(self, coro: Any, timeout: float = 10.0) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def call(self, fn: Callable[[], Any]) -> Any:
        async def wrap() -> Any:
            return fn()
        return self.run(wrap())


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_relay_carries_a_sitl_link_and_a_cut_stops_it() -> None:
    from sitl.mavlink_io import LinkConfig
    from sitl.server import SitlConfig
    from tests.sitl.test_mavlink_sitl import MavClient, SitlThread

    port = _free_udp_port()
    with MavClient() as daemon, LoopThread() as lt:
        relay = MavlinkFaultRelay((LOOPBACK, port), (LOOPBACK, daemon.port),
                                  RelayFaults.both(seed=0, delay_s=0.01, jitter_s=0.02))
        lt.run(relay.start())
        config = SitlConfig(links=(LinkConfig.parse(f"udp://{LOOPBACK}:{port}"),),
                            speedup=3.0, zenoh_listen=())
        try:
            with SitlThread(config) as sitl:
                daemon.wait_connected()
                assert daemon.remote == lt.call(lambda: relay.relay_address)
                assert daemon.heartbeat(timeout=10).autopilot == mavlink2.MAV_AUTOPILOT_PX4
                ack = daemon.command(512, 148)  # REQUEST_MESSAGE AUTOPILOT_VERSION
                assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
                assert lt.call(lambda: relay.peer_address) == sitl.address(0)
                lt.call(lambda: relay.cut(60.0))
                time.sleep(0.2)
                with pytest.raises(TimeoutError):
                    daemon.heartbeat(timeout=2.5)
                lt.call(relay.restore)
                assert daemon.heartbeat(timeout=5) is not None
                assert daemon.command(512, 148).result == mavlink2.MAV_RESULT_ACCEPTED
                c = lt.call(relay.counters)
                assert c["forward"]["cut"] > 0 and c["reverse"]["delivered"] >= 2
        finally:
            lt.run(relay.stop())


# --------------------------------------------------------------------------------------------
# Depth-frame relay over zenoh
# --------------------------------------------------------------------------------------------

SRC_KEY = "tacflight/testsitl/camera/depth"
DST_KEY = "tacflight/faulty/camera/depth"
W, H = 32, 24


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


def depth_message(seq: int) -> bytes:
    rng = np.random.default_rng(seq)
    depth = rng.uniform(0.2, 7.0, size=(H, W)).astype(np.float32)
    depth[rng.random((H, W)) < 0.05] = np.nan
    intr = wire.CameraIntrinsics(W, H, 16.0, 16.0, (W - 1) / 2, (H - 1) / 2, 0.1, 8.0)
    msg = wire.DepthFrameMessage(depth, stamp_us=1_000_000 + seq * 66_667, sequence=seq,
                                 intrinsics=intr,
                                 camera_to_body_translation_m=np.array([0.1, 0.0, 0.0]),
                                 camera_to_body_quat_wxyz=np.array([1.0, 0.0, 0.0, 0.0]))
    return wire.encode_depth_frame(msg)


class ZenohBench:
    """A zenoh peer standing for both the SITL (publishing on SRC_KEY) and the daemon
    (subscribed to DST_KEY), listening on a free loopback port the relay connects to."""

    def __init__(self) -> None:
        import zenoh

        self.port = _free_tcp_port()
        self.endpoint = f"tcp/{LOOPBACK}:{self.port}"
        self.session = zenoh.open(zenoh_peer_config(listen=[self.endpoint]))
        self.pub = self.session.declare_publisher(
            SRC_KEY, congestion_control=zenoh.CongestionControl.BLOCK)
        self.got: list[tuple[float, bytes]] = []
        self._lock = threading.Lock()
        self.sub = self.session.declare_subscriber(DST_KEY, self._on)

    def _on(self, sample: Any) -> None:
        with self._lock:
            self.got.append((time.monotonic(), bytes(sample.payload.to_bytes())))

    def frames(self) -> list[tuple[float, bytes]]:
        with self._lock:
            return list(self.got)

    def clear(self) -> None:
        with self._lock:
            self.got.clear()

    def close(self) -> None:
        self.sub.undeclare()
        self.pub.undeclare()
        self.session.close()


@pytest.fixture
def zbench() -> Iterator[ZenohBench]:
    bench = ZenohBench()
    try:
        yield bench
    finally:
        bench.close()


async def zrelay(bench: ZenohBench, faults: FrameFaults) -> DepthFaultRelay:
    """A started relay, warmed up: frames from the bench reach the bench through it."""
    relay = DepthFaultRelay(faults, source_key=SRC_KEY, dest_key=DST_KEY,
                            connect=[bench.endpoint])
    await relay.start()
    clean = relay.faults
    relay.set_faults(FrameFaults(seed=clean.seed))
    end = time.monotonic() + 15
    while not bench.frames():
        if time.monotonic() > end:
            raise TimeoutError("no frame through the relay")
        bench.pub.put(b"warm-up")
        await asyncio.sleep(0.05)
    await asyncio.sleep(0.2)
    bench.clear()
    relay.reset_counters()
    relay.set_faults(clean)
    return relay


async def publish(bench: ZenohBench, messages: list[bytes], relay: DepthFaultRelay,
                  gap_s: float = 0.002) -> dict[int, float]:
    sent = {}
    start = relay.counters()["received"]
    for i, m in enumerate(messages):
        sent[i] = time.monotonic()
        bench.pub.put(m)
        await asyncio.sleep(gap_s)
    await until(lambda: relay.counters()["received"] - start == len(messages))
    await until(lambda: relay.in_flight == 0)
    await asyncio.sleep(0.3)
    return sent


def test_depth_relay_forwards_drops_and_mangles_at_their_rates(zbench: ZenohBench) -> None:
    n = 400
    faults = FrameFaults(drop=0.2, truncate=0.1, garbage=0.1, corrupt=0.1, seed=7)
    originals = [depth_message(i) for i in range(n)]
    by_bytes = {m: i for i, m in enumerate(originals)}
    by_header = {m[: wire.HEADER_SIZE]: i for i, m in enumerate(originals)}
    by_payload = {m[wire.HEADER_SIZE:]: i for i, m in enumerate(originals)}

    async def scenario() -> None:
        relay = await zrelay(zbench, faults)
        try:
            await publish(zbench, originals, relay)
            c = relay.counters()
        finally:
            await relay.stop()
        got = [d for _, d in zbench.frames()]
        assert c["received"] == n and c["delivered"] == len(got) == n - c["dropped"], c
        assert in_bounds(c["dropped"], n, 0.2), c
        not_dropped = n - c["dropped"]
        for kind, rate in (("truncated", 0.1), ("garbage", 0.1), ("corrupted", 0.1)):
            assert in_bounds(c[kind], not_dropped, rate), (kind, c)
        intact, rejected, undetected = 0, 0, []
        for data in got:
            if data in by_bytes:
                intact += 1
                decoded = wire.decode_depth_frame(data)
                assert decoded.sequence == by_bytes[data]
                continue
            try:
                wire.decode_depth_frame(data)
            except ValueError:
                rejected += 1
                continue
            undetected.append(data)
        assert intact == not_dropped - c["truncated"] - c["garbage"] - c["corrupted"]
        assert rejected + len(undetected) == c["truncated"] + c["garbage"] + c["corrupted"]
        # Truncation and garbage are always rejected; a corrupted frame only gets through if
        # every flipped byte is in a header field the decoder cannot check (payload CRC).
        assert len(undetected) <= c["corrupted"]
        for data in undetected:
            i = by_payload.get(data[wire.HEADER_SIZE:])
            assert i is not None, "payload corruption went undetected"
            assert data[: wire.HEADER_SIZE] != originals[i][: wire.HEADER_SIZE]
        assert not any(d[: wire.HEADER_SIZE] in by_header and d not in by_bytes
                       and _decodes(d) for d in got)

    run(scenario)


def _decodes(data: bytes) -> bool:
    try:
        wire.decode_depth_frame(data)
    except ValueError:
        return False
    return True


def test_depth_relay_pause_stops_frames_then_they_resume(zbench: ZenohBench) -> None:
    async def scenario() -> None:
        relay = await zrelay(zbench, FrameFaults())
        try:
            relay.pause(30.0)
            assert relay.is_paused
            await publish(zbench, [depth_message(i) for i in range(20)], relay)
            assert zbench.frames() == [] and relay.counters()["paused"] == 20
            relay.resume()
            await publish(zbench, [depth_message(i) for i in range(20, 30)], relay)
            got = [wire.decode_depth_frame(d).sequence for _, d in zbench.frames()]
            assert got == list(range(20, 30))
            relay.pause(0.3)
            await until(lambda: not relay.is_paused)
            await publish(zbench, [depth_message(30)], relay)
            assert len(zbench.frames()) == 11
        finally:
            await relay.stop()
    run(scenario)


def test_depth_relay_delays_frames(zbench: ZenohBench) -> None:
    async def scenario() -> None:
        relay = await zrelay(zbench, FrameFaults(delay_s=0.1, jitter_s=0.05, seed=1))
        try:
            sent = await publish(zbench, [depth_message(i) for i in range(30)], relay,
                                 gap_s=0.01)
            frames = zbench.frames()
            assert len(frames) == 30 and relay.counters()["delayed"] == 30
            for t, data in frames:
                assert t - sent[wire.decode_depth_frame(data).sequence] >= 0.1 - 2e-3
        finally:
            await relay.stop()
    run(scenario)


def test_depth_relay_between_a_sitl_peer_and_a_daemon_peer() -> None:
    """The wiring of the module docstring: SITL listens, the relay connects to it and listens
    itself, the daemon connects to the relay only."""
    import zenoh

    sitl_ep, relay_ep = f"tcp/{LOOPBACK}:{_free_tcp_port()}", f"tcp/{LOOPBACK}:{_free_tcp_port()}"
    sitl = zenoh.open(zenoh_peer_config(listen=[sitl_ep]))
    daemon = zenoh.open(zenoh_peer_config(connect=[relay_ep]))
    got: list[bytes] = []
    lock = threading.Lock()

    def on(sample: Any) -> None:
        with lock:
            got.append(bytes(sample.payload.to_bytes()))

    sub = daemon.declare_subscriber(DST_KEY, on)
    pub = sitl.declare_publisher(SRC_KEY)

    async def scenario() -> None:
        relay = DepthFaultRelay(FrameFaults(drop=0.5, seed=3), source_key=SRC_KEY,
                                dest_key=DST_KEY, connect=[sitl_ep], listen=[relay_ep])
        await relay.start()
        try:
            # The daemon's session retries its connection until the relay listens (zenoh
            # peers retry about once a second): publish until ten frames got through.
            end = time.monotonic() + 20
            seq = 0
            while True:
                with lock:
                    if len(got) >= 10:
                        break
                if time.monotonic() > end:
                    raise TimeoutError(relay.counters())
                pub.put(depth_message(seq))
                seq += 1
                await asyncio.sleep(0.01)
            await asyncio.sleep(0.3)
            c = relay.counters()
            with lock:
                n_got = len(got)
            # Frames may have gone out before the daemon's subscription reached the relay.
            assert 10 <= n_got <= c["delivered"] and c["dropped"] > 0
            with lock:
                seqs = [wire.decode_depth_frame(d).sequence for d in got]
            assert seqs == sorted(seqs)
        finally:
            await relay.stop()

    try:
        run(scenario)
    finally:
        sub.undeclare()
        pub.undeclare()
        daemon.close()
        sitl.close()
