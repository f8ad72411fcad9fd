"""Byte transports under the onboard link: UDP (in/out), TCP client and serial port, on asyncio.

Every transport hands received bytes to a sink (``on_bytes(data, source)``), says when it
comes up and goes down (``on_up()``, ``on_down()``), and sends with :meth:`Transport.send`
without blocking (a full buffer drops the packet and returns ``False``). TCP and serial
reconnect by themselves with exponential back-off (``backoff_min_s`` doubling up to
``backoff_max_s``, reset after a connection that lasted ``backoff_reset_s``); ``reconnects``
counts the connections made after the first. The serial port is opened with the OS (``os.open``,
``termios`` raw 8N1, ``loop.add_reader``); no pyserial.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import socket
import termios
from typing import Any, Protocol

from tacflight.service.mavlink.urls import LinkUrl

log = logging.getLogger(__name__)

MAX_WRITE_BUFFER = 64 * 1024
"""Bytes a stream transport may hold unsent before it drops packets [B]."""

CONNECT_TIMEOUT_S = 3.0
"""How long one TCP connection attempt may take [s]."""


class TransportSink(Protocol):
    """Who a transport reports to."""

    def on_bytes(self, data: bytes, source: Any) -> None:
        """Bytes received (one datagram for UDP); ``source`` is the sender's address (UDP)
        or ``None``."""

    def on_up(self) -> None:
        """The transport can send and receive (again)."""

    def on_down(self) -> None:
        """The transport lost its connection (TCP, serial)."""


class Transport:
    """Base class: ``url`` (a :class:`~tacflight.service.mavlink.urls.LinkUrl`), ``sink``."""

    datagram = False

    def __init__(self, url: LinkUrl, sink: TransportSink) -> None:
        self.url = url
        self.sink = sink
        self.reconnects = 0
        self.dropped = 0
        self._up = False

    @property
    def up(self) -> bool:
        """Whether the transport is connected (UDP: bound)."""
        return self._up

    @property
    def local_address(self) -> tuple[str, int] | None:
        """The local (host, port) of a socket transport, once up."""
        return None

    @property
    def can_send(self) -> bool:
        """Whether :meth:`send` has somewhere to send to now."""
        return self._up

    async def start(self) -> None:
        """Open (UDP: bind, ``OSError`` if the port is taken) or start connecting (TCP,
        serial: in the background, reconnecting until :meth:`stop`)."""
        raise NotImplementedError

    async def stop(self) -> None:
        """Close and stop reconnecting."""
        raise NotImplementedError

    def send(self, data: bytes) -> bool:
        """Send one packet; ``False`` if it could not be sent now (no peer, down, full)."""
        raise NotImplementedError

    def set_peer(self, source: Any) -> None:
        """Answer ``source`` from now on (``udpin``; ignored elsewhere)."""


# --------------------------------------------------------------------------------------------
# UDP
# --------------------------------------------------------------------------------------------


class _DatagramProtocol(asyncio.DatagramProtocol):
    def __init__(self, owner: UdpTransport) -> None:
        self.owner = owner

    def datagram_received(self, data: bytes, addr: tuple[Any, ...]) -> None:
        self.owner.sink.on_bytes(data, (addr[0], addr[1]))

    def error_received(self, exc: Exception) -> None:
        log.debug("UDP %s: %s", self.owner.url, exc)


class UdpTransport(Transport):
    """``udpin``: bind ``host:port`` and send to the peer set with :meth:`set_peer` (the
    link sets it to the vehicle's address). ``udpout``: bind a free port and send to
    ``host:port``."""

    datagram = True

    def __init__(self, url: LinkUrl, sink: TransportSink) -> None:
        super().__init__(url, sink)
        self._transport: asyncio.DatagramTransport | None = None
        self._peer: tuple[str, int] | None = None
        if url.scheme == "udpout":
            self._peer = (url.host, url.port)

    @property
    def local_address(self) -> tuple[str, int] | None:
        if self._transport is None:
            return None
        name = self._transport.get_extra_info("sockname")
        return (name[0], name[1]) if name else None

    @property
    def peer(self) -> tuple[str, int] | None:
        """Where packets go."""
        return self._peer

    @property
    def can_send(self) -> bool:
        return self._transport is not None and self._peer is not None

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        family = socket.AF_INET6 if ":" in self.url.host else socket.AF_INET
        if self.url.scheme == "udpin":
            local = (self.url.host, self.url.port)
        else:
            loopback = self.url.host.startswith("127.") or self.url.host == "::1"
            local = (("::1" if family == socket.AF_INET6 else "127.0.0.1") if loopback
                     else ("::" if family == socket.AF_INET6 else "0.0.0.0"), 0)
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _DatagramProtocol(self), local_addr=local, family=family)
        self._transport = transport
        self._up = True
        self.sink.on_up()

    async def stop(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        self._up = False

    def set_peer(self, source: Any) -> None:
        if self.url.scheme == "udpin" and source is not None:
            self._peer = source

    def send(self, data: bytes) -> bool:
        if self._transport is None or self._peer is None:
            return False
        try:
            self._transport.sendto(data, self._peer)
        except OSError:
            self.dropped += 1
            return False
        return True


# --------------------------------------------------------------------------------------------
# Byte streams: TCP and serial
# --------------------------------------------------------------------------------------------


class _StreamTransport(Transport):
    """Connect, run until the connection is lost, back off, reconnect (module docstring)."""

    def __init__(self, url: LinkUrl, sink: TransportSink, *, backoff_min_s: float = 0.2,
                 backoff_max_s: float = 5.0, backoff_reset_s: float = 5.0) -> None:
        super().__init__(url, sink)
        self._backoff_min = backoff_min_s
        self._backoff_max = backoff_max_s
        self._backoff_reset = backoff_reset_s
        self._task: asyncio.Task[None] | None = None
        self._lost: asyncio.Event | None = None
        self._closing = False

    async def start(self) -> None:
        self._closing = False
        self._task = asyncio.get_running_loop().create_task(self._run(), name=f"link {self.url}")

    async def stop(self) -> None:
        self._closing = True
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._disconnect()
        self._up = False

    async def _connect(self) -> None:
        raise NotImplementedError

    def _disconnect(self) -> None:
        raise NotImplementedError

    def _connection_lost(self) -> None:
        if self._lost is not None:
            self._lost.set()

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        delay = self._backoff_min
        connections = 0
        failures = 0
        while not self._closing:
            self._lost = asyncio.Event()
            try:
                await self._connect()
            except (OSError, TimeoutError) as exc:
                failures += 1
                level = logging.WARNING if failures == 1 else logging.DEBUG
                log.log(level, "MAVLink %s: cannot connect (%s); retrying every %.1f-%.1f s",
                        self.url, exc, self._backoff_min, self._backoff_max)
                self._disconnect()
                await asyncio.sleep(delay)
                delay = min(2.0 * delay, self._backoff_max)
                continue
            if connections > 0:
                self.reconnects += 1
            connections += 1
            failures = 0
            since = loop.time()
            self._up = True
            log.info("MAVLink %s: connected", self.url)
            self.sink.on_up()
            await self._lost.wait()
            self._up = False
            self._disconnect()
            if self._closing:
                break
            log.warning("MAVLink %s: connection lost; reconnecting", self.url)
            self.sink.on_down()
            if loop.time() - since >= self._backoff_reset:
                delay = self._backoff_min
            await asyncio.sleep(delay)
            delay = min(2.0 * delay, self._backoff_max)


class _TcpProtocol(asyncio.Protocol):
    def __init__(self, owner: TcpTransport) -> None:
        self.owner = owner

    def data_received(self, data: bytes) -> None:
        self.owner.sink.on_bytes(data, None)

    def connection_lost(self, exc: Exception | None) -> None:
        self.owner._connection_lost()


class TcpTransport(_StreamTransport):
    """A TCP client to ``host:port`` (ArduPilot SITL: 5760) that reconnects when dropped."""

    def __init__(self, url: LinkUrl, sink: TransportSink, **backoff: float) -> None:
        super().__init__(url, sink, **backoff)
        self._transport: asyncio.Transport | None = None

    @property
    def local_address(self) -> tuple[str, int] | None:
        if self._transport is None:
            return None
        name = self._transport.get_extra_info("sockname")
        return (name[0], name[1]) if name else None

    async def _connect(self) -> None:
        loop = asyncio.get_running_loop()
        transport, _ = await asyncio.wait_for(
            loop.create_connection(lambda: _TcpProtocol(self), self.url.host, self.url.port),
            CONNECT_TIMEOUT_S)
        self._transport = transport

    def _disconnect(self) -> None:
        transport, self._transport = self._transport, None
        if transport is not None:
            transport.abort()

    def send(self, data: bytes) -> bool:
        t = self._transport
        if t is None or t.is_closing():
            return False
        if t.get_write_buffer_size() + len(data) > MAX_WRITE_BUFFER:
            self.dropped += 1
            return False
        t.write(data)
        return True


_BAUD_RATES: dict[int, int] = {
    int(name[1:]): getattr(termios, name) for name in dir(termios)
    if name.startswith("B") and name[1:].isdigit()}


def configure_raw(fd: int, baud: int) -> None:
    """Put the terminal ``fd`` in raw 8N1 mode at ``baud`` (no echo, no line editing, no
    flow control, no modem control; reads return as soon as a byte is there).
    ``ValueError`` for a baud rate the OS does not have; ``termios.error`` if ``fd`` is not
    a terminal."""
    speed = _BAUD_RATES.get(baud)
    if speed is None:
        raise ValueError(f"baud rate {baud} is not supported by this OS")
    iflag, oflag, cflag, lflag, _ispeed, _ospeed, cc = termios.tcgetattr(fd)
    iflag &= ~(termios.IGNBRK | termios.BRKINT | termios.PARMRK | termios.ISTRIP
               | termios.INLCR | termios.IGNCR | termios.ICRNL | termios.IXON | termios.IXOFF
               | termios.IXANY | termios.INPCK)
    oflag &= ~termios.OPOST
    lflag &= ~(termios.ECHO | termios.ECHONL | termios.ICANON | termios.ISIG | termios.IEXTEN)
    cflag &= ~(termios.CSIZE | termios.PARENB | termios.CSTOPB | getattr(termios, "CRTSCTS", 0))
    cflag |= termios.CS8 | termios.CREAD | termios.CLOCAL
    cc = list(cc)
    cc[termios.VMIN] = 1  # with O_NONBLOCK a read without data raises instead of returning b""
    cc[termios.VTIME] = 0
    termios.tcsetattr(fd, termios.TCSANOW, [iflag, oflag, cflag, lflag, speed, speed, cc])
    termios.tcflush(fd, termios.TCIOFLUSH)


class SerialTransport(_StreamTransport):
    """A serial port (``path`` at ``baud``), raw 8N1, reopened when it goes away (a USB
    adapter unplugged and plugged back)."""

    def __init__(self, url: LinkUrl, sink: TransportSink, **backoff: float) -> None:
        super().__init__(url, sink, **backoff)
        self._fd: int | None = None
        self._wbuf = bytearray()
        self._loop: asyncio.AbstractEventLoop | None = None

    async def _connect(self) -> None:
        self._loop = asyncio.get_running_loop()
        fd = os.open(self.url.path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            configure_raw(fd, self.url.baud)
        except (termios.error, ValueError) as exc:
            os.close(fd)
            raise OSError(f"{self.url.path}: cannot configure the port: {exc}") from None
        self._fd = fd
        self._wbuf.clear()
        self._loop.add_reader(fd, self._readable)

    def _disconnect(self) -> None:
        fd, self._fd = self._fd, None
        if fd is None:
            return
        if self._loop is not None:
            self._loop.remove_reader(fd)
            self._loop.remove_writer(fd)
        with contextlib.suppress(OSError):
            os.close(fd)
        self._wbuf.clear()

    def _fail(self) -> None:
        fd = self._fd
        if fd is not None and self._loop is not None:
            self._loop.remove_reader(fd)
            self._loop.remove_writer(fd)
        self._connection_lost()

    def _readable(self) -> None:
        fd = self._fd
        if fd is None:
            return
        try:
            data = os.read(fd, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._fail()
            return
        if not data:  # hang-up
            self._fail()
            return
        self.sink.on_bytes(data, None)

    def _writable(self) -> None:
        fd = self._fd
        if fd is None:
            return
        try:
            n = os.write(fd, self._wbuf)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._fail()
            return
        del self._wbuf[:n]
        if not self._wbuf and self._loop is not None:
            self._loop.remove_writer(fd)

    def send(self, data: bytes) -> bool:
        fd = self._fd
        if fd is None or not self._up:
            return False
        if self._wbuf:
            if len(self._wbuf) + len(data) > MAX_WRITE_BUFFER:
                self.dropped += 1
                return False
            self._wbuf.extend(data)
            return True
        try:
            n = os.write(fd, data)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError:
            self._fail()
            return False
        if n < len(data):
            self._wbuf.extend(data[n:])
            if self._loop is not None:
                self._loop.add_writer(fd, self._writable)
        return True


def make_transport(url: LinkUrl, sink: TransportSink, *, backoff_min_s: float = 0.2,
                   backoff_max_s: float = 5.0) -> Transport:
    """The transport for ``url``."""
    if url.scheme in ("udpin", "udpout"):
        return UdpTransport(url, sink)
    backoff: dict[str, float] = {"backoff_min_s": backoff_min_s, "backoff_max_s": backoff_max_s}
    if url.scheme == "tcp":
        return TcpTransport(url, sink, **backoff)
    if url.scheme == "serial":
        return SerialTransport(url, sink, **backoff)
    raise ValueError(f"unknown link scheme {url.scheme!r}")


__all__ = ["SerialTransport", "TcpTransport", "Transport", "TransportSink",
           "UdpTransport", "configure_raw", "make_transport"]
