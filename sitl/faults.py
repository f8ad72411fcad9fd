"""Fault injection for tests: a MAVLink UDP relay and a zenoh depth-frame relay, both lossy on
purpose, seeded and counted.

**MAVLink** (:class:`MavlinkFaultRelay`). The SITL sends from a bound port S to a remote port
R (``--mavlink udp://127.0.0.1:R?bind=127.0.0.1:S``); the daemon listens on
``udpin://127.0.0.1:D``. The relay binds R, forwards what arrives there to D from a socket of
its own (the daemon's peer is the relay), and forwards what the daemon sends back to the
address the SITL's datagrams last came from (S), or to a fixed ``source``::

    SITL S ──► R [relay] ephemeral ──► D daemon        (forward: telemetry)
    SITL S ◄── R [relay] ephemeral ◄── D daemon        (reverse: commands, setpoints)

In each direction, independently (:class:`LinkFaults`), every datagram may be dropped,
corrupted (1-3 bytes XOR-ed with non-zero values: MAVLink's CRC catches it), duplicated,
delayed by ``delay_s`` plus a uniform jitter in ``[0, jitter_s]`` (jitter alone reorders
datagrams), and held back until the next datagram of that direction has gone out (reorder, at
most ``reorder_hold_s`` longer). :meth:`MavlinkFaultRelay.cut` cuts the link both ways for a
while: nothing is delivered, including datagrams already in flight. Every action is counted
(:meth:`MavlinkFaultRelay.counters`). The decisions for each direction come from their own
RNG seeded from ``seed`` and the direction, a fixed number of draws per datagram, so the same
datagrams in the same order meet the same faults.

**Depth frames** (:class:`DepthFaultRelay`). Subscribes to a zenoh key (e.g.
``tacflight/sitl/camera/depth``) and republishes on another (``tacflight/faulty/camera/depth``)
with drops, delays, truncated payloads, garbage payloads, corrupted bytes (:class:`FrameFaults`)
and pauses (:meth:`DepthFaultRelay.pause`: frames stop), counted likewise. Its zenoh session is
a peer on explicit loopback endpoints with multicast scouting off. Zenoh peers do not route
for each other: a daemon connected only to the SITL's endpoint does not get what the relay
publishes (checked with zenoh 1.10). So the relay connects to the SITL (``connect``) and
listens on an endpoint of its own (``listen``), and the daemon connects to that endpoint and
subscribes to the faulty key only::

    SITL (listen tcp/127.0.0.1:Z) ──► relay (connect Z, listen tcp/127.0.0.1:F) ──► daemon
        tacflight/sitl/camera/depth        tacflight/faulty/camera/depth     (connect F)

Both are asyncio objects: ``await start()``, ``await stop()``, or ``async with``.
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import json
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from tacflight.params import check_nonnegative, check_range

log = logging.getLogger(__name__)

Address = tuple[str, int]
"""A UDP address ``(host, port)``."""

DIRECTIONS = ("forward", "reverse")
"""The relay's directions: ``forward`` from the listen side (the SITL) to the target (the
daemon), ``reverse`` back."""


def _check_rate(name: str, value: float) -> None:
    check_range(name, float(value), 0.0, 1.0)


def _check_seed(name: str, value: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        raise ValueError(f"{name} must be an integer >= 0, got {value!r}")


def _check_loopback_host(name: str, host: str) -> None:
    if host == "localhost":
        return
    try:
        ok = ipaddress.ip_address(host).is_loopback
    except ValueError:
        ok = False
    if not ok:
        raise ValueError(f"{name} must be a loopback address (127.0.0.0/8, ::1, localhost), "
                         f"got {host!r}: fault injection stays on this machine")


def _check_address(name: str, value: Any) -> Address:
    if not (isinstance(value, tuple | list) and len(value) == 2 and isinstance(value[0], str)):
        raise ValueError(f"{name} must be a (host, port) pair, got {value!r}")
    port = value[1]
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ValueError(f"{name} port must be an integer in [0, 65535], got {port!r}")
    _check_loopback_host(name, value[0])
    return (value[0], int(port))


# --------------------------------------------------------------------------------------------
# MAVLink over UDP
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LinkFaults:
    """Faults on one direction of a relayed UDP link; rates are probabilities per datagram.

    ``drop``: the datagram is lost. ``corrupt``: 1-3 of its bytes are XOR-ed with random
    non-zero values. ``duplicate``: it is delivered twice (each copy with its own jitter).
    ``reorder``: it is held back until the next datagram of the direction has been delivered
    (at most ``reorder_hold_s`` [s] longer). ``delay_s`` [s]: added to every datagram;
    ``jitter_s`` [s]: plus a uniform random delay in ``[0, jitter_s]``. All default to none.
    """

    drop: float = 0.0
    corrupt: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    reorder_hold_s: float = 0.1

    def __post_init__(self) -> None:
        for name in ("drop", "corrupt", "duplicate", "reorder"):
            _check_rate(name, getattr(self, name))
        for name in ("delay_s", "jitter_s"):
            check_nonnegative(name, float(getattr(self, name)))
        check_range("reorder_hold_s", float(self.reorder_hold_s), 0.0, 60.0, lo_open=True)

    @property
    def active(self) -> bool:
        """Whether any fault is set."""
        return any((self.drop, self.corrupt, self.duplicate, self.reorder, self.delay_s,
                    self.jitter_s))


@dataclass(frozen=True)
class RelayFaults:
    """The faults of a :class:`MavlinkFaultRelay`: ``forward`` (listen side -> target, e.g.
    SITL telemetry to the daemon), ``reverse`` (target -> listen side, e.g. the daemon's
    setpoints and commands to the SITL), and the RNG ``seed`` (integer >= 0)."""

    forward: LinkFaults = field(default_factory=LinkFaults)
    reverse: LinkFaults = field(default_factory=LinkFaults)
    seed: int = 0

    def __post_init__(self) -> None:
        for name in DIRECTIONS:
            if not isinstance(getattr(self, name), LinkFaults):
                raise ValueError(f"{name} must be a LinkFaults, got "
                                 f"{type(getattr(self, name)).__name__}")
        _check_seed("seed", self.seed)

    @staticmethod
    def both(seed: int = 0, **faults: float) -> RelayFaults:
        """The same :class:`LinkFaults` (keyword arguments) in both directions."""
        try:
            link = LinkFaults(**faults)
        except ValueError as exc:
            raise ValueError(f"faults: {exc}") from None
        return RelayFaults(forward=link, reverse=link, seed=seed)


@dataclass
class LinkCounters:
    """What a relay did in one direction, in datagrams.

    ``received``: arrived at the relay. ``delivered``: sent on (duplicates included).
    ``dropped``: lost by the ``drop`` fault. ``cut``: lost to a link cut (on arrival or while
    in flight). ``corrupted``, ``duplicated``, ``reordered``: met that fault. ``delayed``:
    delivered later than on arrival (``delay_s`` or jitter > 0). ``unroutable``: reverse
    datagrams before the listen side's address was known. ``foreign``: datagrams on the
    target-side socket from another address than the target, ignored. ``send_errors``: the
    socket refused to send.
    """

    received: int = 0
    delivered: int = 0
    dropped: int = 0
    cut: int = 0
    corrupted: int = 0
    duplicated: int = 0
    reordered: int = 0
    delayed: int = 0
    unroutable: int = 0
    foreign: int = 0
    send_errors: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counters by name."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


class _Datagrams(asyncio.DatagramProtocol):
    """A datagram endpoint that hands every datagram to a callback."""

    def __init__(self, on_datagram: Callable[[bytes, Address], None], label: str) -> None:
        self.on_datagram = on_datagram
        self.label = label

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.on_datagram(data, (addr[0], addr[1]))

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable while a peer is down: a relay keeps going.
        log.debug("relay %s socket: %s", self.label, exc)


@dataclass
class _Pending:
    """A datagram on its way: its arrival order, due time [loop s] and bytes."""

    seq: int
    due: float
    data: bytes
    held: bool = False
    handle: asyncio.TimerHandle | None = None


class _Direction:
    """The state of one direction: faults, RNGs, counters, what is in flight."""

    def __init__(self, name: str, seed: int) -> None:
        index = DIRECTIONS.index(name)
        self.name = name
        self.decide = np.random.default_rng([seed, index, 0])
        self.detail = np.random.default_rng([seed, index, 1])
        self.counters = LinkCounters()
        self.seq = 0
        self.in_flight: dict[int, _Pending] = {}


class MavlinkFaultRelay:
    """A lossy UDP relay between the SITL and the daemon on loopback (module docstring).

    ``listen``: the address to bind, where the SITL sends (port 0: an ephemeral port, see
    :attr:`listen_address`). ``target``: where the daemon listens. ``faults``: what to do to
    the datagrams (default: nothing). ``source``: where reverse datagrams go; default the
    address the last forward datagram came from. Every address must be on loopback
    (``ValueError`` naming it otherwise).
    """

    def __init__(self, listen: Address, target: Address, faults: RelayFaults | None = None,
                 *, source: Address | None = None) -> None:
        self._listen = _check_address("listen", listen)
        self._target = _check_address("target", target)
        if self._target[1] == 0:
            raise ValueError("target port must be given (not 0)")
        self._source = _check_address("source", source) if source is not None else None
        self._faults = RelayFaults()
        self._dirs: dict[str, _Direction] = {}
        self.set_faults(faults if faults is not None else RelayFaults())
        self._listen_transport: asyncio.DatagramTransport | None = None
        self._target_transport: asyncio.DatagramTransport | None = None
        self._peer: Address | None = self._source
        self._cut_until = -math.inf
        self._loop: asyncio.AbstractEventLoop | None = None

    # -- configuration ---------------------------------------------------------------------

    @property
    def faults(self) -> RelayFaults:
        """The faults in force."""
        return self._faults

    def set_faults(self, faults: RelayFaults) -> None:
        """Change the faults from now on (datagrams in flight keep their schedule). A new seed
        restarts the RNGs; the counters are kept."""
        if not isinstance(faults, RelayFaults):
            raise ValueError(f"faults must be a RelayFaults, got {type(faults).__name__}")
        reseed = not self._dirs or faults.seed != self._faults.seed
        self._faults = faults
        if reseed:
            old = self._dirs
            self._dirs = {name: _Direction(name, faults.seed) for name in DIRECTIONS}
            for name, d in old.items():  # keep counters and what is in flight
                self._dirs[name].counters = d.counters
                self._dirs[name].seq = d.seq
                self._dirs[name].in_flight = d.in_flight

    @property
    def listen_address(self) -> Address:
        """The address the relay listens on (where the SITL should send). After start()."""
        if self._listen_transport is None:
            return self._listen
        host, port = self._listen_transport.get_extra_info("sockname")[:2]
        return (host, port)

    @property
    def relay_address(self) -> Address:
        """The address the daemon sees the relay's datagrams come from. After start()."""
        if self._target_transport is None:
            raise RuntimeError("the relay is not started")
        host, port = self._target_transport.get_extra_info("sockname")[:2]
        return (host, port)

    @property
    def peer_address(self) -> Address | None:
        """Where reverse datagrams go: ``source``, or the address the last forward datagram
        came from (the SITL's bound port); None before any."""
        return self._peer

    # -- life cycle ------------------------------------------------------------------------

    async def start(self) -> None:
        """Bind both sockets. ``OSError`` if the listen port is taken."""
        if self._listen_transport is not None:
            return
        loop = asyncio.get_running_loop()
        self._loop = loop
        listen_tr, _ = await loop.create_datagram_endpoint(
            lambda: _Datagrams(self._from_listen, "listen"), local_addr=self._listen)
        try:
            target_tr, _ = await loop.create_datagram_endpoint(
                lambda: _Datagrams(self._from_target, "target"),
                local_addr=(self._listen[0], 0))
        except OSError:
            listen_tr.close()
            raise
        self._listen_transport = listen_tr  # type: ignore[assignment]
        self._target_transport = target_tr  # type: ignore[assignment]
        log.info("MAVLink fault relay: %s -> %s (faults %s)", self.listen_address,
                 self._target, self._faults)

    async def stop(self) -> None:
        """Close both sockets; datagrams in flight are discarded."""
        for d in self._dirs.values():
            for pending in d.in_flight.values():
                if pending.handle is not None:
                    pending.handle.cancel()
            d.in_flight.clear()
        for transport in (self._listen_transport, self._target_transport):
            if transport is not None:
                transport.close()
        self._listen_transport = self._target_transport = None
        await asyncio.sleep(0)

    async def __aenter__(self) -> MavlinkFaultRelay:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    # -- link cuts -------------------------------------------------------------------------

    def _now(self) -> float:
        loop = self._loop or asyncio.get_running_loop()
        return loop.time()

    def cut(self, seconds: float) -> None:
        """Cut the link both ways for ``seconds`` [s] from now (extends a cut in progress):
        nothing is delivered, datagrams in flight included."""
        check_nonnegative("seconds", float(seconds))
        self._cut_until = max(self._cut_until, self._now() + float(seconds))

    def restore(self) -> None:
        """End a cut now."""
        self._cut_until = -math.inf

    @property
    def is_cut(self) -> bool:
        """Whether the link is cut at this moment."""
        return self._now() < self._cut_until

    # -- counters --------------------------------------------------------------------------

    def counters(self) -> dict[str, dict[str, int]]:
        """A snapshot of the :class:`LinkCounters` of each direction, by direction name."""
        return {name: d.counters.as_dict() for name, d in self._dirs.items()}

    def reset_counters(self) -> None:
        """Set every counter to zero."""
        for d in self._dirs.values():
            d.counters = LinkCounters()

    @property
    def in_flight(self) -> int:
        """Datagrams received and not yet delivered or lost (delayed or held back)."""
        return sum(len(d.in_flight) for d in self._dirs.values())

    # -- the relay -------------------------------------------------------------------------

    def _from_listen(self, data: bytes, addr: Address) -> None:
        if self._source is None:
            self._peer = addr
        self._accept("forward", data)

    def _from_target(self, data: bytes, addr: Address) -> None:
        d = self._dirs["reverse"]
        if addr != self._target:
            d.counters.foreign += 1
            return
        self._accept("reverse", data)

    def _accept(self, name: str, data: bytes) -> None:
        d = self._dirs[name]
        f: LinkFaults = getattr(self._faults, name)
        c = d.counters
        c.received += 1
        # A fixed number of draws per datagram keeps the decisions aligned with the arrivals.
        u_drop, u_corrupt, u_dup, u_reorder, jit0, jit1 = d.decide.random(6)
        now = self._now()
        if now < self._cut_until:
            c.cut += 1
            return
        if u_drop < f.drop:
            c.dropped += 1
            return
        if u_corrupt < f.corrupt and data:
            data = _flip_bytes(d.detail, data)
            c.corrupted += 1
        copies = 2 if u_dup < f.duplicate else 1
        if copies == 2:
            c.duplicated += 1
        for i, jit in enumerate((jit0, jit1)[:copies]):
            delay = f.delay_s + f.jitter_s * float(jit)
            held = i == 0 and u_reorder < f.reorder
            if held:
                c.reordered += 1
            d.seq += 1
            pending = _Pending(d.seq, now + delay, data, held)
            if delay > 0:
                c.delayed += 1
            d.in_flight[pending.seq] = pending
            wait = delay + (f.reorder_hold_s if held else 0.0)
            if wait > 0 or held:
                loop = self._loop or asyncio.get_running_loop()
                pending.handle = loop.call_later(wait, self._deliver, name, pending.seq)
            else:
                self._deliver(name, pending.seq)

    def _deliver(self, name: str, seq: int) -> None:
        d = self._dirs[name]
        pending = d.in_flight.pop(seq, None)
        if pending is None:
            return
        self._send(name, pending.data)
        # Held datagrams that arrived earlier and are due go out right after this one.
        now = self._now()
        for other in [p for p in d.in_flight.values() if p.held and p.seq < seq
                      and p.due <= now + 1e-9]:
            if other.handle is not None:
                other.handle.cancel()
            d.in_flight.pop(other.seq, None)
            self._send(name, other.data)

    def _send(self, name: str, data: bytes) -> None:
        c = self._dirs[name].counters
        if self._now() < self._cut_until:
            c.cut += 1
            return
        dest: Address | None
        if name == "forward":
            transport, dest = self._target_transport, self._target
        else:
            transport, dest = self._listen_transport, self._peer
            if dest is None:
                c.unroutable += 1
                return
        if transport is None:
            return
        try:
            transport.sendto(data, dest)
        except OSError as exc:
            c.send_errors += 1
            log.debug("relay %s: send to %s failed: %s", name, dest, exc)
            return
        c.delivered += 1


def _flip_bytes(rng: np.random.Generator, data: bytes) -> bytes:
    """``data`` with 1-3 bytes (at random positions) XOR-ed with random non-zero values."""
    buf = bytearray(data)
    n = 1 + int(rng.integers(min(3, len(buf))))
    positions = rng.choice(len(buf), size=n, replace=False)
    for pos, value in zip(positions, rng.integers(1, 256, size=n), strict=True):
        buf[int(pos)] ^= int(value)
    return bytes(buf)


# --------------------------------------------------------------------------------------------
# Depth frames over zenoh
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FrameFaults:
    """Faults on relayed depth frames; rates are probabilities per frame.

    ``drop``: the frame is lost. Of the frames not dropped, at most one payload fault each:
    ``truncate`` (cut to a random length shorter than the frame, possibly empty), ``garbage``
    (replaced by random bytes of a random length up to the frame's) or ``corrupt`` (1-3 bytes
    XOR-ed with non-zero values); ``truncate + garbage + corrupt`` must not exceed 1.
    ``delay_s`` [s] plus a uniform jitter in ``[0, jitter_s]`` [s] delays every frame.
    ``seed``: the RNG seed (integer >= 0).
    """

    drop: float = 0.0
    truncate: float = 0.0
    garbage: float = 0.0
    corrupt: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("drop", "truncate", "garbage", "corrupt"):
            _check_rate(name, getattr(self, name))
        total = self.truncate + self.garbage + self.corrupt
        if total > 1.0 + 1e-12:
            raise ValueError(f"truncate + garbage + corrupt must not exceed 1, got {total!r}")
        for name in ("delay_s", "jitter_s"):
            check_nonnegative(name, float(getattr(self, name)))
        _check_seed("seed", self.seed)


@dataclass
class FrameCounters:
    """What a :class:`DepthFaultRelay` did, in frames: ``received``, ``delivered``,
    ``dropped``, ``paused`` (lost to a pause, on arrival or while delayed), ``truncated``,
    ``garbage``, ``corrupted``, ``delayed``, ``send_errors``."""

    received: int = 0
    delivered: int = 0
    dropped: int = 0
    paused: int = 0
    truncated: int = 0
    garbage: int = 0
    corrupted: int = 0
    delayed: int = 0
    send_errors: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counters by name."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


def _check_endpoint(name: str, endpoint: str) -> None:
    if not isinstance(endpoint, str) or "/" not in endpoint:
        raise ValueError(f"{name} must be a zenoh endpoint PROTO/HOST:PORT, got {endpoint!r}")
    locator = endpoint.split("/", 1)[1].split("#", 1)[0]
    host = locator.rsplit(":", 1)[0].strip("[]")
    _check_loopback_host(name, host)


def zenoh_peer_config(listen: Sequence[str] = (), connect: Sequence[str] = ()) -> Any:
    """A ``zenoh.Config``: peer mode, the given loopback endpoints, multicast scouting off.
    Raises ``ValueError`` naming an endpoint that is not on loopback."""
    import zenoh

    for i, ep in enumerate(listen):
        _check_endpoint(f"listen[{i}]", ep)
    for i, ep in enumerate(connect):
        _check_endpoint(f"connect[{i}]", ep)
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps("peer"))
    cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    return cfg


class DepthFaultRelay:
    """Republishes depth frames from ``source_key`` on ``dest_key`` with faults (module
    docstring).

    ``faults``: :class:`FrameFaults`. ``connect``, ``listen``: zenoh endpoints of the relay's
    own session (loopback only); or pass an open ``session`` to use (not closed by
    :meth:`stop`). ``source_key`` and ``dest_key`` must differ (``ValueError``).
    """

    def __init__(self, faults: FrameFaults | None = None, *,
                 source_key: str = "tacflight/sitl/camera/depth",
                 dest_key: str = "tacflight/faulty/camera/depth",
                 connect: Sequence[str] = (), listen: Sequence[str] = (),
                 session: Any = None) -> None:
        for name, key in (("source_key", source_key), ("dest_key", dest_key)):
            if not isinstance(key, str) or not key or key.startswith("/") or key.endswith("/"):
                raise ValueError(f"{name} must be a zenoh key expression, got {key!r}")
        if source_key == dest_key:
            raise ValueError(f"source_key and dest_key must differ (both {source_key!r})")
        if session is None and not (connect or listen):
            raise ValueError("give connect or listen endpoints, or a session")
        for i, ep in enumerate(listen):
            _check_endpoint(f"listen[{i}]", ep)
        for i, ep in enumerate(connect):
            _check_endpoint(f"connect[{i}]", ep)
        self.source_key = source_key
        self.dest_key = dest_key
        self._connect = tuple(connect)
        self._listen = tuple(listen)
        self._session = session
        self._own_session = session is None
        faults = faults if faults is not None else FrameFaults()
        if not isinstance(faults, FrameFaults):
            raise ValueError(f"faults must be a FrameFaults, got {type(faults).__name__}")
        self._faults = faults
        self._rng, self._detail = self._rngs(faults.seed)
        self._counters = FrameCounters()
        self._paused_until = -math.inf
        self._loop: asyncio.AbstractEventLoop | None = None
        self._subscriber: Any = None
        self._publisher: Any = None
        self._handles: set[asyncio.TimerHandle] = set()

    @property
    def faults(self) -> FrameFaults:
        """The faults in force."""
        return self._faults

    def set_faults(self, faults: FrameFaults) -> None:
        """Change the faults from now on; a new seed restarts the RNGs."""
        if not isinstance(faults, FrameFaults):
            raise ValueError(f"faults must be a FrameFaults, got {type(faults).__name__}")
        if faults.seed != self._faults.seed:
            self._rng, self._detail = self._rngs(faults.seed)
        self._faults = faults

    @staticmethod
    def _rngs(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
        """The decision RNG (three draws per frame) and the payload RNG."""
        return np.random.default_rng([seed, 0]), np.random.default_rng([seed, 1])

    async def start(self) -> None:
        """Open the session (unless given), subscribe and declare the publisher."""
        import zenoh

        if self._publisher is not None:
            return
        loop = asyncio.get_running_loop()
        self._loop = loop
        if self._session is None:
            cfg = zenoh_peer_config(self._listen, self._connect)
            self._session = await loop.run_in_executor(None, zenoh.open, cfg)
        self._publisher = self._session.declare_publisher(
            self.dest_key, congestion_control=zenoh.CongestionControl.DROP)

        def on_sample(sample: Any) -> None:  # a zenoh thread: hand over to the loop
            data = bytes(sample.payload.to_bytes())
            with contextlib.suppress(RuntimeError):  # the loop is closing
                loop.call_soon_threadsafe(self._on_frame, data)

        self._subscriber = self._session.declare_subscriber(self.source_key, on_sample)
        log.info("depth fault relay: %s -> %s (faults %s)", self.source_key, self.dest_key,
                 self._faults)

    async def stop(self) -> None:
        """Undeclare, close the session if it is the relay's own; delayed frames are
        discarded."""
        for handle in self._handles:
            handle.cancel()
        self._handles.clear()
        for entity in (self._subscriber, self._publisher):
            if entity is not None:
                with contextlib.suppress(Exception):
                    entity.undeclare()
        self._subscriber = self._publisher = None
        session = self._session
        if session is not None and self._own_session:
            self._session = None
            loop = asyncio.get_running_loop()
            with contextlib.suppress(Exception):
                await loop.run_in_executor(None, session.close)

    async def __aenter__(self) -> DepthFaultRelay:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    def _now(self) -> float:
        loop = self._loop or asyncio.get_running_loop()
        return loop.time()

    def pause(self, seconds: float) -> None:
        """Stop frames for ``seconds`` [s] from now (extends a pause in progress)."""
        check_nonnegative("seconds", float(seconds))
        self._paused_until = max(self._paused_until, self._now() + float(seconds))

    def resume(self) -> None:
        """End a pause now."""
        self._paused_until = -math.inf

    @property
    def is_paused(self) -> bool:
        """Whether frames are stopped at this moment."""
        return self._now() < self._paused_until

    def counters(self) -> dict[str, int]:
        """A snapshot of the :class:`FrameCounters`."""
        return self._counters.as_dict()

    def reset_counters(self) -> None:
        """Set every counter to zero."""
        self._counters = FrameCounters()

    @property
    def in_flight(self) -> int:
        """Frames received and waiting out their delay."""
        return len(self._handles)

    def _on_frame(self, data: bytes) -> None:
        f = self._faults
        c = self._counters
        c.received += 1
        u_drop, u_kind, jit = self._rng.random(3)
        if self._now() < self._paused_until:
            c.paused += 1
            return
        if u_drop < f.drop:
            c.dropped += 1
            return
        if u_kind < f.truncate:
            data = data[: int(self._detail.integers(0, max(1, len(data))))]
            c.truncated += 1
        elif u_kind < f.truncate + f.garbage:
            n = int(self._detail.integers(0, len(data) + 1))
            data = self._detail.bytes(n)
            c.garbage += 1
        elif u_kind < f.truncate + f.garbage + f.corrupt and data:
            data = _flip_bytes(self._detail, data)
            c.corrupted += 1
        delay = f.delay_s + f.jitter_s * float(jit)
        if delay > 0 and self._loop is not None:
            c.delayed += 1
            handle: asyncio.TimerHandle | None = None

            def later() -> None:
                self._handles.discard(handle)  # type: ignore[arg-type]
                self._put(data)

            handle = self._loop.call_later(delay, later)
            self._handles.add(handle)
        else:
            self._put(data)

    def _put(self, data: bytes) -> None:
        c = self._counters
        if self._now() < self._paused_until:
            c.paused += 1
            return
        if self._publisher is None:
            return
        try:
            self._publisher.put(data)
        except Exception as exc:  # a zenoh error must not kill the loop callback
            c.send_errors += 1
            log.debug("depth relay: put failed: %s", exc)
            return
        c.delivered += 1
