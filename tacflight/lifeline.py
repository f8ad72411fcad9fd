"""A child process that ends with the process that started it.

A program that starts the SITL or the daemon as child processes (``tacflight demo``, the test
suite) stops them when it ends normally; killed outright (SIGKILL, a CI timeout, a terminal
closed), it cannot, and its children fly on for nobody, holding their ports and a CPU each.
So a spawner passes :func:`child_env` to its children, and each entry point (``tacflight``,
``python -m sitl``) calls :func:`exit_with_parent` first: from then on the child gets SIGTERM
the moment its parent dies, and shuts down as it does for ``kill`` or systemd (the daemon
writes its last checkpoint, the SITL its record).

On Linux this is ``prctl(PR_SET_PDEATHSIG, SIGTERM)``: the kernel sends the signal when the
*thread* that started the child ends, so spawn from a thread that lives as long as the
children (the main thread). Elsewhere a daemon thread polls the parent's pid twice a second.
Nothing happens without :data:`PARENT_PID_ENV` (systemd, a user at a shell).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys
import threading
import time
from collections.abc import Mapping

PARENT_PID_ENV = "TACFLIGHT_PARENT_PID"
"""The environment variable a child reads: the pid of the process it must not outlive."""

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
_POLL_S = 0.5


def child_env(env: Mapping[str, str] | None = None) -> dict[str, str]:
    """``env`` (default this process's environment) with :data:`PARENT_PID_ENV` set to this
    process: the environment to start a child with that must end with this process."""
    out = dict(os.environ if env is None else env)
    out[PARENT_PID_ENV] = str(os.getpid())
    return out


def exit_with_parent() -> None:
    """If :data:`PARENT_PID_ENV` names a parent pid: end with it (module docstring).

    The variable is removed from the environment, so this process's own children are not tied
    to a pid that is not theirs. Raises ``SystemExit`` (status 1, a message naming the pid)
    when the parent has already gone, and for a value that is not a pid.
    """
    value = os.environ.pop(PARENT_PID_ENV, None)
    if value is None or not value.strip():
        return
    try:
        parent = int(value)
    except ValueError:
        raise SystemExit(f"{PARENT_PID_ENV} must be a process id, got {value!r}") from None
    if parent <= 1:
        raise SystemExit(f"{PARENT_PID_ENV} must be a process id > 1, got {parent}")
    if not _death_signal():
        threading.Thread(target=_watch, args=(parent,), name="lifeline", daemon=True).start()
    # After arming: a parent that died before then is caught here, not missed.
    if os.getppid() != parent:
        raise SystemExit(f"parent process {parent} has exited; not starting")


def _death_signal() -> bool:
    """Ask the kernel for SIGTERM when the parent dies (Linux); False where it cannot."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return int(libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False


def _watch(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(_POLL_S)
    os.kill(os.getpid(), signal.SIGTERM)
