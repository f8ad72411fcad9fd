"""Reliability and security of the daemon with the SITL, measured (issue: faults, bad input
and load): a whole mission through 20 % packet loss and 100 ms jitter, depth frames that stop
for 5 s on the real zenoh path, a SITL restart, MAVLink signing end to end, commands from an
unauthorised ground station, and key material kept out of the logs.

Each scenario prints its figure (``-s`` shows them; the README quotes them).
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import signal
import subprocess
import time

import numpy as np
import pytest

from sitl.faults import DepthFaultRelay, FrameFaults, RelayFaults
from sitl.metrics import coverage_counts
from tacflight.lifeline import child_env
from tacflight.service import zenoh_io
from tacflight.service.checkpoint import checkpoint_path, load_checkpoint
from tacflight.service.daemon import MissionPhase
from tests.service.rig import Rig, running_daemon, wait_for, wait_for_log

pytestmark = pytest.mark.slow

KEY_HEX = "5a" * 16 + "c3" * 16


def _coverage(rig: Rig) -> float:
    ck = load_checkpoint(checkpoint_path(rig.checkpoint_dir, "demo"))
    grid = rig.world.grid(rig.core.map.voxel_size_m)
    explored, observable = coverage_counts(rig.world, ck.state > 0, grid)
    return explored / observable


def _record(rig: Rig) -> dict:
    return json.loads((rig.workdir / "sitl-record.json").read_text())


def test_mission_covers_through_20_percent_loss_and_100_ms_jitter(tmp_path):
    rig = Rig(tmp_path, speedup=1.0, relay=True)
    rig.start_sitl()
    cfg = rig.daemon_config(exit_when_done=True)

    async def scenario() -> dict:
        relay = await rig.start_relay(RelayFaults.both(seed=7, drop=0.2, jitter_s=0.1))
        try:
            async with running_daemon(cfg) as d:
                await wait_for(lambda: d.phase is MissionPhase.LANDED, 300, "landing")
                return {"relay": relay.counters(), "daemon": d.counters.as_dict(),
                        "link": d.link.stats.as_dict()}
        finally:
            await rig.stop_relay()

    figures = asyncio.run(scenario())
    rig.stop_processes()
    record = _record(rig)
    coverage = _coverage(rig)
    fwd, rev = figures["relay"]["forward"], figures["relay"]["reverse"]
    print(f"\n20% loss + 100 ms jitter: coverage {coverage:.3f}, collisions "
          f"{record['collisions']}, datagrams dropped {fwd['dropped']} + {rev['dropped']} of "
          f"{fwd['received']} + {rev['received']}, failsafes {figures['daemon']['failsafes']}")
    assert fwd["dropped"] > 0.15 * fwd["received"] and rev["dropped"] > 0.15 * rev["received"]
    # The daemon's map on the test room measures 0.953-0.971 without faults (test_daemon's
    # demo test compares it with the lockstep loop's 0.972): the faults cost no coverage.
    assert coverage >= 0.94
    assert record["collisions"] == 0
    assert record["landed"] and not record["armed"]


def test_depth_frames_stopping_for_5_s_hold_then_resume(tmp_path):
    rig = Rig(tmp_path, speedup=1.0)
    rig.start_sitl()
    relay_port = zenoh_io_free_port()
    cfg = rig.daemon_config(failsafe_land_after_s=30.0, depth_timeout_s=1.0)
    cfg = dataclasses.replace(cfg, zenoh=dataclasses.replace(
        cfg.zenoh, connect=(f"tcp/127.0.0.1:{relay_port}",),
        depth_key="tacflight/faulty/camera/depth"))

    async def scenario() -> tuple[float, float, dict]:
        relay = DepthFaultRelay(FrameFaults(seed=1), connect=[f"tcp/127.0.0.1:{rig.zenoh_port}"],
                                listen=[f"tcp/127.0.0.1:{relay_port}"])
        await relay.start()
        try:
            async with running_daemon(cfg) as d:
                await wait_for(lambda: d.phase is MissionPhase.EXPLORE, 90, "exploring")
                await asyncio.sleep(2.0)
                relay.pause(5.0)
                t0 = time.monotonic()
                await wait_for(lambda: d.phase is MissionPhase.HOLD, 5, "hold on stale depth")
                held = time.monotonic() - t0
                assert "stale depth" in d.failsafe_reason
                hold_at = d.hold_position()
                await wait_for(lambda: d.phase is MissionPhase.EXPLORE, 15, "resume")
                resumed = time.monotonic() - t0
                s = d.link.state()
                drift = float(np.linalg.norm(np.asarray(s.position_enu_m) - hold_at))
                return held, resumed, {"drift_m": drift, **relay.counters()}
        finally:
            await relay.stop()

    held, resumed, figs = asyncio.run(scenario())
    rig.stop_processes()
    print(f"\ndepth stopped 5 s: hold after {held:.2f} s, resumed after {resumed:.2f} s, "
          f"drift {figs['drift_m']:.2f} m")
    assert held < 2.5
    assert 5.0 <= resumed < 10.0
    assert _record(rig)["collisions"] == 0


def zenoh_io_free_port() -> int:
    from sitl.demo import free_port

    return free_port()


def test_sitl_restart_the_daemon_reconnects(tmp_path):
    rig = Rig(tmp_path, speedup=1.0)
    rig.start_sitl()
    cfg = rig.daemon_config(auto_start=False)

    async def scenario() -> dict:
        async with running_daemon(cfg) as d:
            await wait_for(lambda: d.phase is MissionPhase.READY, 60, "ready")
            requests = d.link.stats.stream_requests
            rig.sitl.send_signal(signal.SIGKILL)
            rig.sitl.wait(10)
            await wait_for(lambda: not d.link.connected, 10, "link lost")
            rig.start_sitl()  # same ports: a rebooted vehicle
            await wait_for(lambda: d.link.connected and d.link.state() is not None, 30,
                           "reconnected")
            await wait_for(lambda: d.link.stats.stream_requests > requests, 10,
                           "streams requested again")
            # It flies after the reconnection: a start command takes off.
            d._on_command("start")
            await wait_for(lambda: d.phase in (MissionPhase.TAKEOFF, MissionPhase.EXPLORE),
                           60, "take-off after the restart")
            return d.link.stats.as_dict()

    stats = asyncio.run(scenario())
    rig.stop_processes()
    print(f"\nSITL restart: reconnected, heartbeat losses {stats['heartbeat_losses']}, "
          f"reboots seen {stats['reboots']}, stream requests {stats['stream_requests']}")
    assert stats["heartbeat_losses"] + stats["reboots"] >= 1


def test_signing_end_to_end_and_a_wrong_key_obeys_nothing(tmp_path):
    good = Rig(tmp_path / "good", speedup=1.0, sitl_args=("--signing-key", KEY_HEX))
    good.start_sitl()
    cfg = good.daemon_config()
    cfg = dataclasses.replace(cfg, mavlink=dataclasses.replace(cfg.mavlink,
                                                               signing_key_hex=KEY_HEX))

    async def fly() -> None:
        async with running_daemon(cfg) as d:
            await wait_for(lambda: d.phase is MissionPhase.EXPLORE, 90, "explore, signed")
            assert d.link.stats.rejected_signature == 0

    asyncio.run(fly())
    good.stop_processes()

    bad = Rig(tmp_path / "bad", speedup=1.0, sitl_args=("--signing-key", KEY_HEX))
    bad.start_sitl()
    cfg = bad.daemon_config()
    cfg = dataclasses.replace(cfg, mavlink=dataclasses.replace(cfg.mavlink,
                                                               signing_key_hex="a7" * 32))

    async def refused() -> dict:
        async with running_daemon(cfg) as d:
            await asyncio.sleep(8.0)
            assert d.phase in (MissionPhase.CONNECTING, MissionPhase.WAITING), d.phase
            return d.link.stats.as_dict()

    stats = asyncio.run(refused())
    bad.stop_processes()
    record = _record(bad)
    print(f"\nwrong signing key: {stats['rejected_signature']} packets refused by the daemon, "
          f"vehicle armed: {record['armed']}")
    assert stats["rejected_signature"] > 0
    assert not record["armed"] and record["collisions"] == 0
    assert max(p[2] for p in record["positions_enu_m"]) < 0.3  # it never took off


def test_commands_only_from_the_authorised_ground_station(tmp_path):
    users = tmp_path / "users.txt"
    users.write_text("ground:secret\nintruder:letmein\n")
    users.chmod(0o600)
    rig = Rig(tmp_path, speedup=1.0)
    rig.start_sitl()
    cfg = rig.daemon_config()
    cfg = dataclasses.replace(cfg, zenoh=dataclasses.replace(
        cfg.zenoh, users_file=str(users), command_users=("ground",)))

    def ground(user: str, password: str):
        return zenoh_io.open_session(zenoh_io.ZenohParams(
            listen=(), connect=(f"tcp/127.0.0.1:{rig.daemon_zenoh_port}",),
            connect_required=True, access_control=False, username=user, password=password))

    async def send(session, command: str) -> bool:
        # send_command blocks while it waits for a matching subscriber: not on the loop.
        return await asyncio.get_running_loop().run_in_executor(
            None, lambda: zenoh_io.send_command(session, "demo", command, match_timeout_s=5.0))

    async def scenario() -> None:
        async with running_daemon(cfg) as d:
            await wait_for(lambda: d.phase is MissionPhase.EXPLORE, 90, "exploring")
            intruder = ground("intruder", "letmein")
            assert not await send(intruder, "land")  # the vehicle's command key is hidden
            intruder.put("tacflight/demo/cmd", zenoh_io.command_payload("land"))  # forced
            await asyncio.sleep(1.5)
            assert d.phase is MissionPhase.EXPLORE, "an unauthorised land was obeyed"
            assert d.counters.commands == 0
            intruder.close()
            station = ground("ground", "secret")
            assert await send(station, "pause")
            await wait_for(lambda: d.phase is MissionPhase.PAUSED, 5, "paused by the station")
            assert await send(station, "resume")
            await wait_for(lambda: d.phase is MissionPhase.EXPLORE, 10, "resumed")
            station.close()

    asyncio.run(scenario())
    rig.stop_processes()
    assert _record(rig)["collisions"] == 0


def test_key_material_never_reaches_the_log(tmp_path):
    users = tmp_path / "users.txt"
    users.write_text("ground:hunter2-zenoh\n")
    users.chmod(0o600)
    key_file = tmp_path / "mavlink.key"
    key_file.write_text(KEY_HEX + "\n")
    rig = Rig(tmp_path, speedup=1.0, sitl_args=("--signing-key", KEY_HEX))
    rig.start_sitl()
    rig.write_config()
    text = rig.config_path.read_text()
    text = text.replace('[mavlink]\n', f'[mavlink]\nsigning_key_file = "{key_file}"\n')
    text = text.replace('[zenoh]\n', f'[zenoh]\nusers_file = "{users}"\n'
                        'command_users = ["ground"]\n')
    rig.config_path.write_text(text)
    log = (tmp_path / "daemon.log").open("wb")
    proc = subprocess.Popen(
        [*_python(), "-m", "tacflight.cli", "--log-level", "DEBUG", "run", "--config",
         str(rig.config_path)], stdout=log, stderr=subprocess.STDOUT, env=child_env())
    rig.daemon_proc = proc
    try:
        wait_for_log(rig, "mission: takeoff -> explore", 120)
        proc.send_signal(signal.SIGTERM)
        proc.wait(20)
    finally:
        log.close()
        rig.stop_processes()
    out = rig.daemon_log()
    assert "mission: takeoff -> explore" in out  # signed, so it flew
    for secret in (KEY_HEX, KEY_HEX.upper(), bytes.fromhex(KEY_HEX).hex(" "), "hunter2"):
        assert secret not in out


def _python() -> list[str]:
    import sys

    return [sys.executable]
