"""A child started with ``child_env`` ends when its parent is killed (tacflight/lifeline.py)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from tacflight import lifeline
from tacflight.lifeline import PARENT_PID_ENV, child_env, exit_with_parent

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO)}


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie nobody has reaped yet counts as ended)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return True
    return state not in ("Z", "X")


def _spawn_family(child_setup: str, tie: bool) -> tuple[subprocess.Popen[str], int]:
    """A parent process that starts a sleeping child (``child_setup`` runs in the child
    first; ``tie``: with :func:`child_env`) and prints the child's pid."""
    child = textwrap.dedent(f"""
        import time
        import tacflight.lifeline as lifeline
        {child_setup}
        lifeline.exit_with_parent()
        print("ready", flush=True)
        time.sleep(120)
    """)
    parent = textwrap.dedent(f"""
        import subprocess, sys, time
        from tacflight.lifeline import child_env
        env = child_env() if {tie!r} else None
        proc = subprocess.Popen([sys.executable, "-c", {child!r}], env=env,
                                stdout=subprocess.PIPE, text=True)
        assert proc.stdout.readline().strip() == "ready"
        print(proc.pid, flush=True)
        time.sleep(120)
    """)
    proc = subprocess.Popen([sys.executable, "-c", parent], env=ENV, stdout=subprocess.PIPE,
                            text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline().strip()
    assert line.isdigit(), f"the parent printed {line!r}"
    return proc, int(line)


def _kill_parent_and_watch(parent: subprocess.Popen[str], child: int, wait_s: float) -> bool:
    """SIGKILL ``parent``; whether ``child`` is still alive ``wait_s`` later (it is killed
    then in any case)."""
    try:
        parent.kill()
        parent.wait(10)
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline and _alive(child):
            time.sleep(0.05)
        return _alive(child)
    finally:
        if _alive(child):
            os.kill(child, signal.SIGKILL)


@pytest.mark.parametrize("setup", [
    "",  # Linux: the kernel's parent-death signal
    "lifeline._death_signal = lambda: False",  # elsewhere: the polling thread
], ids=["pdeathsig", "poll"])
def test_child_ends_when_its_parent_is_killed(setup):
    parent, child = _spawn_family(setup, tie=True)
    assert not _kill_parent_and_watch(parent, child, 5.0)


def test_untied_child_outlives_its_parent():
    # What the lifeline is for (and that the test above can fail): without child_env the
    # child keeps running after the parent is killed.
    parent, child = _spawn_family("", tie=False)
    assert _kill_parent_and_watch(parent, child, 1.5)


def _gone_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait(30)
    return proc.pid


@pytest.mark.parametrize("command", [
    ["-m", "sitl", "--zenoh", "off", "--mavlink", "udpin://127.0.0.1:0"],
    ["-m", "tacflight.cli", "sim", "--world", "test_room", "--max-sim-time", "1"],
], ids=["sitl", "tacflight"])
def test_entry_points_do_not_start_without_their_parent(command):
    pid = _gone_pid()
    result = subprocess.run([sys.executable, *command], env={**ENV, PARENT_PID_ENV: str(pid)},
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 1
    assert f"parent process {pid} has exited" in result.stderr


def test_exit_with_parent_checks_its_variable(monkeypatch):
    monkeypatch.setattr(lifeline, "_death_signal", lambda: True)  # no prctl on pytest itself
    monkeypatch.delenv(PARENT_PID_ENV, raising=False)
    exit_with_parent()  # not set: nothing to do
    monkeypatch.setenv(PARENT_PID_ENV, str(os.getppid()))
    exit_with_parent()  # our parent lives: go on, and do not hand the pid on
    assert PARENT_PID_ENV not in os.environ
    for bad in ("abc", "1", "-5"):
        monkeypatch.setenv(PARENT_PID_ENV, bad)
        with pytest.raises(SystemExit, match=PARENT_PID_ENV):
            exit_with_parent()


def test_child_env_names_this_process():
    env = child_env({"A": "1"})
    assert env == {"A": "1", PARENT_PID_ENV: str(os.getpid())}
    assert child_env()[PARENT_PID_ENV] == str(os.getpid())
