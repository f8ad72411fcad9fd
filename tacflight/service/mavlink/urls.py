"""Link URLs, MAVSDK style: where the flight controller is and how to reach it.

=======================================  =====================================================
``udpin://HOST:PORT``                    bind HOST:PORT and answer whoever sends to it (the
                                         default ``udpin://127.0.0.1:14540``: PX4 SITL's API
                                         link sends there). PORT 0 binds any free port.
``udp://HOST:PORT``                      the same as ``udpin://`` (as MAVSDK treats it); an
                                         empty HOST means every interface (``0.0.0.0``)
``udpout://HOST:PORT``                   send to HOST:PORT from a free local port
``tcp://HOST:PORT``, ``tcp:HOST:PORT``   connect to HOST:PORT and reconnect when dropped
(also ``tcpout://``)                     (ArduPilot SITL listens on 5760)
``serial:///dev/ttyX:BAUD``,             a serial port, raw 8N1 at BAUD (default 57600)
``serial:/dev/ttyX:BAUD``
=======================================  =====================================================
"""

from __future__ import annotations

from dataclasses import dataclass

DEFAULT_URL = "udpin://127.0.0.1:14540"
"""Where the daemon listens by default (as MAVSDK; PX4 SITL sends its API link there)."""

DEFAULT_BAUD = 57600
"""Baud rate of a serial URL without one (ArduPilot's telemetry default)."""

SCHEMES = ("udpin", "udpout", "tcp", "serial")
"""The canonical link kinds."""

_ALIASES = {"udpin": "udpin", "udp": "udpin", "udpout": "udpout", "tcp": "tcp",
            "tcpout": "tcp", "serial": "serial"}


@dataclass(frozen=True)
class LinkUrl:
    """A parsed link URL.

    ``scheme``: one of :data:`SCHEMES`. ``host``, ``port``: the address to bind (``udpin``)
    or reach (``udpout``, ``tcp``); empty / 0 for ``serial``. ``path``, ``baud``: the serial
    device and its baud rate (empty / 0 otherwise).
    """

    scheme: str
    host: str = ""
    port: int = 0
    path: str = ""
    baud: int = 0

    def __str__(self) -> str:
        if self.scheme == "serial":
            return f"serial://{self.path}:{self.baud}"
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.scheme}://{host}:{self.port}"

    @property
    def is_datagram(self) -> bool:
        """Whether packets come in datagrams (UDP) rather than a byte stream."""
        return self.scheme in ("udpin", "udpout")


def _host_port(text: str, url: str, *, allow_empty_host: bool, allow_port_zero: bool
               ) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep:
        raise ValueError(f"MAVLink URL {url!r} needs HOST:PORT")
    if host.startswith("["):
        if not host.endswith("]"):
            raise ValueError(f"MAVLink URL {url!r}: unbalanced [ in the host")
        host = host[1:-1]
    elif ":" in host:
        raise ValueError(f"MAVLink URL {url!r}: an IPv6 host must be written in brackets")
    if not host:
        if not allow_empty_host:
            raise ValueError(f"MAVLink URL {url!r} has no host")
        host = "0.0.0.0"
    if any(c in host for c in "/?#@ "):
        raise ValueError(f"MAVLink URL {url!r}: {host!r} is not a host name or address")
    if not port.isdigit():
        raise ValueError(f"MAVLink URL {url!r}: port {port!r} is not a number")
    number = int(port)
    low = 0 if allow_port_zero else 1
    if not low <= number <= 65535:
        raise ValueError(f"MAVLink URL {url!r}: port must lie in [{low}, 65535], got {number}")
    return ("127.0.0.1" if host == "localhost" else host), number


def parse_link_url(url: str) -> LinkUrl:
    """The :class:`LinkUrl` of a URL (module docstring); ``ValueError`` naming what is
    wrong (unknown scheme, missing host or port, bad port, bad baud rate, a query)."""
    if not isinstance(url, str) or not url.strip():
        raise ValueError("MAVLink URL must not be empty")
    text = url.strip()
    scheme, sep, rest = text.partition(":")
    if not sep:
        raise ValueError(f"MAVLink URL {url!r} has no scheme (udpin://, udpout://, tcp://, "
                         f"serial://)")
    kind = _ALIASES.get(scheme.lower())
    if kind is None:
        hint = " (a TCP server is not supported: ArduPilot and PX4 listen, we connect)" \
            if scheme.lower() == "tcpin" else ""
        raise ValueError(f"MAVLink URL {url!r}: unknown scheme {scheme!r}; use udpin://, "
                         f"udp://, udpout://, tcp://, tcp: or serial://{hint}")
    if "?" in rest or "#" in rest:
        raise ValueError(f"MAVLink URL {url!r}: options (?...) are not supported")
    if kind == "serial":
        path = rest[2:] if rest.startswith("//") else rest
        if not path.startswith("/"):
            raise ValueError(f"MAVLink URL {url!r}: the serial device must be an absolute path "
                             f"(serial:///dev/ttyACM0:57600)")
        device, colon, baud_text = path.rpartition(":")
        if colon and baud_text.isdigit():
            baud = int(baud_text)
        elif colon and "/" not in baud_text:
            raise ValueError(f"MAVLink URL {url!r}: baud rate {baud_text!r} is not a number")
        else:
            device, baud = path, DEFAULT_BAUD
        if not device or device.endswith("/"):
            raise ValueError(f"MAVLink URL {url!r}: no serial device")
        if not 50 <= baud <= 20_000_000:
            raise ValueError(f"MAVLink URL {url!r}: baud rate must lie in [50, 20000000], got "
                             f"{baud}")
        return LinkUrl("serial", path=device, baud=baud)
    if kind == "tcp" and not rest.startswith("//"):
        netloc = rest  # tcp:HOST:PORT (ArduPilot / MAVProxy style)
    elif not rest.startswith("//"):
        raise ValueError(f"MAVLink URL {url!r}: expected {scheme}://HOST:PORT")
    else:
        netloc = rest[2:]
    if "/" in netloc:
        raise ValueError(f"MAVLink URL {url!r}: a path is not allowed after HOST:PORT")
    host, port = _host_port(netloc, url, allow_empty_host=kind == "udpin",
                            allow_port_zero=kind == "udpin")
    return LinkUrl(kind, host=host, port=port)
