"""sd_notify: datagrams a real AF_UNIX socket receives; a no-op outside systemd."""

from __future__ import annotations

import os
import socket

from tacflight.service.systemd import SystemdNotifier


def _listener(path):
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(2.0)
    return sock


def test_ready_status_watchdog_reach_the_socket(tmp_path):
    path = tmp_path / "notify.sock"
    sock = _listener(path)
    try:
        n = SystemdNotifier({"NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "4000000",
                             "WATCHDOG_PID": str(os.getpid())})
        assert n.enabled and n.watchdog_period_s == 4.0
        assert n.ready("waiting")
        assert sock.recv(4096) == b"READY=1\nSTATUS=waiting"
        assert n.watchdog()
        assert sock.recv(4096) == b"WATCHDOG=1"
        assert n.status("explore")
        assert sock.recv(4096) == b"STATUS=explore"
        assert n.stopping()
        assert sock.recv(4096) == b"STOPPING=1"
        assert n.sent == 4
        n.close()
    finally:
        sock.close()


def test_abstract_socket_name():
    name = f"tacflight-test-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(2.0)
    try:
        n = SystemdNotifier({"NOTIFY_SOCKET": "@" + name})
        assert n.ready()
        assert sock.recv(4096) == b"READY=1"
    finally:
        sock.close()


def test_without_systemd_nothing_is_sent():
    n = SystemdNotifier({})
    assert not n.enabled
    assert n.watchdog_period_s is None
    assert not n.ready() and not n.watchdog()
    assert n.sent == 0


def test_watchdog_for_another_pid_is_ignored(tmp_path):
    n = SystemdNotifier({"NOTIFY_SOCKET": str(tmp_path / "x"), "WATCHDOG_USEC": "1000000",
                         "WATCHDOG_PID": "1"})
    assert n.watchdog_period_s is None


def test_a_vanished_socket_is_counted_not_raised(tmp_path):
    n = SystemdNotifier({"NOTIFY_SOCKET": str(tmp_path / "gone.sock")})
    assert not n.ready()
    assert n.errors == 1
