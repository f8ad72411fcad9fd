"""systemd's notify protocol (sd_notify(3)) without libsystemd: READY, STATUS, WATCHDOG,
STOPPING.

Under a ``Type=notify`` unit systemd passes the path of a datagram socket in
``$NOTIFY_SOCKET`` (a leading ``@`` is Linux's abstract namespace) and, with ``WatchdogSec=``,
the watchdog period in ``$WATCHDOG_USEC`` (and the PID it is meant for in ``$WATCHDOG_PID``).
A service sends newline-separated ``KEY=VALUE`` assignments as one datagram. Outside systemd
(no ``$NOTIFY_SOCKET``) every call is a no-op, so the daemon runs the same from a shell.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

log = logging.getLogger(__name__)


class SystemdNotifier:
    """Sends sd_notify messages; a no-op outside systemd.

    ``environ``: where to read ``NOTIFY_SOCKET``, ``WATCHDOG_USEC`` and ``WATCHDOG_PID``
    (default ``os.environ``).
    """

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        path = env.get("NOTIFY_SOCKET", "")
        self._address: str | bytes | None = None
        if path:
            self._address = ("\0" + path[1:]) if path.startswith("@") else path
        self.watchdog_period_s: float | None = None
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        if usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid())):
            self.watchdog_period_s = int(usec) * 1e-6
        self._sock: socket.socket | None = None
        self.sent = 0
        self.errors = 0

    @property
    def enabled(self) -> bool:
        """Whether systemd listens (``$NOTIFY_SOCKET`` is set)."""
        return self._address is not None

    def notify(self, **fields: str | int) -> bool:
        """Send ``KEY=VALUE`` assignments (``notify(READY=1, STATUS="exploring")``).

        Returns whether a datagram went out. Never raises: a failing notify is logged and
        counted (systemd will notice the missing watchdog ping on its own).
        """
        if self._address is None or not fields:
            return False
        text = "\n".join(f"{key}={value}" for key, value in fields.items())
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto(text.encode(), self._address)
        except OSError as exc:
            self.errors += 1
            log.warning("sd_notify failed: %s", exc)
            return False
        self.sent += 1
        return True

    def ready(self, status: str = "") -> bool:
        """READY=1 (start-up finished), with an optional STATUS."""
        return self.notify(READY=1, STATUS=status) if status else self.notify(READY=1)

    def status(self, text: str) -> bool:
        """STATUS=text: the one-line state ``systemctl status`` shows."""
        return self.notify(STATUS=text)

    def watchdog(self) -> bool:
        """WATCHDOG=1: the keep-alive ping."""
        return self.notify(WATCHDOG=1)

    def stopping(self) -> bool:
        """STOPPING=1: shutdown has begun."""
        return self.notify(STOPPING=1)

    def close(self) -> None:
        """Close the socket."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None
