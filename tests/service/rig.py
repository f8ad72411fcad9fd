"""A test rig: the bundled SITL as a subprocess on loopback and the daemon, in this process
(to inject faults by hand) or as a subprocess (to kill it), optionally through the MAVLink
fault relay of :mod:`sitl.faults`.

Everything binds 127.0.0.1 on free ports; zenoh peers with multicast scouting off.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from sitl.demo import daemon_config_text, free_port
from sitl.world import load_world
from tacflight.lifeline import child_env
from tacflight.params import load_config, resolve_config_path
from tacflight.service.config import DaemonConfig, load_daemon_config

# A test killed outright (a CI timeout) takes its SITL and daemon with it (tacflight/lifeline.py):
# child_env at the spawn, in the process that spawns.
ENV = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")


class Rig:
    """SITL subprocess + daemon config (+ relay). ``workdir``: logs, config, checkpoints."""

    def __init__(self, workdir: Path, *, world: str = "test_room", speedup: float = 2.0,
                 preset: str = "tactical-greedy", relay: bool = False,
                 sitl_args: tuple[str, ...] = ()) -> None:
        self.workdir = Path(workdir)
        self.world_name = world
        self.world = load_world(world)
        self.speedup = speedup
        self.preset_path = resolve_config_path(preset).resolve()
        self.core = load_config(self.preset_path)
        self.relay_wanted = relay
        self.sitl_args = sitl_args
        self.daemon_port = free_port(socket.SOCK_DGRAM)
        self.sitl_send_port = free_port(socket.SOCK_DGRAM) if relay else self.daemon_port
        self.sitl_bind_port = free_port(socket.SOCK_DGRAM)
        self.zenoh_port = free_port()
        self.daemon_zenoh_port = free_port()
        self.checkpoint_dir = self.workdir / "state"
        self.config_path = self.workdir / "daemon.toml"
        self.sitl: subprocess.Popen[bytes] | None = None
        self.relay: Any = None
        self.daemon_proc: subprocess.Popen[bytes] | None = None
        self._logs: list[Any] = []

    # ----------------------------------------------------------------------------------------

    def write_config(self) -> Path:
        self.config_path.write_text(daemon_config_text(
            preset_path=self.preset_path, world=self.world, config=self.core,
            speedup=self.speedup, mavlink_port=self.daemon_port, zenoh_port=self.zenoh_port,
            daemon_zenoh_port=self.daemon_zenoh_port, checkpoint_dir=self.checkpoint_dir))
        return self.config_path

    def daemon_config(self, **service: Any) -> DaemonConfig:
        cfg = load_daemon_config(self.write_config())
        if service:
            cfg = dataclasses.replace(cfg, service=dataclasses.replace(cfg.service, **service))
        return cfg

    def start_sitl(self) -> None:
        self.workdir.mkdir(parents=True, exist_ok=True)
        log = (self.workdir / "sitl.log").open("ab")
        self._logs.append(log)
        cmd = [sys.executable, "-m", "sitl", "--world", self.world_name, "--speedup",
               repr(self.speedup), "--mavlink",
               f"udp://127.0.0.1:{self.sitl_send_port}?bind=127.0.0.1:{self.sitl_bind_port}",
               "--zenoh", f"tcp/127.0.0.1:{self.zenoh_port}", "--config",
               str(self.preset_path), "--record", str(self.workdir / "sitl-record.json"),
               *self.sitl_args]
        self.sitl = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=child_env(ENV))
        _wait_port(self.zenoh_port, self.sitl, 30.0)

    async def start_relay(self, faults: Any = None) -> Any:
        from sitl.faults import MavlinkFaultRelay

        self.relay = MavlinkFaultRelay(listen=("127.0.0.1", self.sitl_send_port),
                                       target=("127.0.0.1", self.daemon_port), faults=faults)
        await self.relay.start()
        return self.relay

    def start_daemon_process(self, extra_args: tuple[str, ...] = ()) -> subprocess.Popen[bytes]:
        self.write_config()
        log = (self.workdir / "daemon.log").open("ab")
        self._logs.append(log)
        self.daemon_proc = subprocess.Popen(
            [sys.executable, "-m", "tacflight.cli", "run", "--config", str(self.config_path),
             *extra_args], stdout=log, stderr=subprocess.STDOUT, env=child_env(ENV))
        return self.daemon_proc

    def daemon_log(self) -> str:
        path = self.workdir / "daemon.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def stop_processes(self) -> None:
        for proc in (self.daemon_proc, self.sitl):
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(5)
        for log in self._logs:
            log.close()

    async def stop_relay(self) -> None:
        if self.relay is not None:
            await self.relay.stop()

    def world_position(self, local_enu_m: np.ndarray) -> np.ndarray:
        """A daemon-frame position in the world frame (the local origin is the boot pose)."""
        from sitl.demo import boot_position

        return np.asarray(local_enu_m) + boot_position(self.world, self.core)


def _wait_port(port: int, proc: subprocess.Popen[bytes], timeout_s: float) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        with socket.socket() as probe:
            probe.settimeout(0.2)
            if probe.connect_ex(("127.0.0.1", port)) == 0:
                return
        if proc.poll() is not None:
            raise RuntimeError(f"process exited with {proc.returncode} before port {port} "
                               f"opened")
        time.sleep(0.1)
    raise RuntimeError(f"port {port} did not open in {timeout_s} s")


async def wait_for(predicate: Any, timeout_s: float, what: str, poll_s: float = 0.05) -> None:
    """Wait (wall clock) until ``predicate()`` is true; ``AssertionError`` naming ``what``."""
    t0 = time.monotonic()
    while not predicate():
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        await asyncio.sleep(poll_s)


def wait_for_log(rig: Rig, text: str, timeout_s: float) -> None:
    """Wait until the daemon subprocess's log contains ``text``."""
    t0 = time.monotonic()
    while text not in rig.daemon_log():
        if rig.daemon_proc is not None and rig.daemon_proc.poll() is not None:
            raise AssertionError(f"daemon exited ({rig.daemon_proc.returncode}) before "
                                 f"logging {text!r}:\n{rig.daemon_log()[-3000:]}")
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"timed out waiting for {text!r} in the daemon log:\n"
                                 f"{rig.daemon_log()[-3000:]}")
        time.sleep(0.2)


@contextlib.asynccontextmanager
async def running_daemon(config: DaemonConfig):  # type: ignore[no-untyped-def]
    """Run a :class:`FlightDaemon` in this loop for the ``async with`` body."""
    from tacflight.service.daemon import FlightDaemon

    daemon = FlightDaemon(config)
    task = asyncio.create_task(daemon.run(install_signals=False))
    try:
        yield daemon
    finally:
        daemon.request_stop()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(task, 20.0)
