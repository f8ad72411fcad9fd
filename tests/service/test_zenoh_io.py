"""The daemon's zenoh edge: parameters and config, the map-update codec, telemetry payloads,
the depth-frame slot, and commands behind zenoh's access control, user/password and mTLS.

Every session listens on a free port of 127.0.0.1 with multicast and gossip scouting off.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import re
import shutil
import subprocess
import threading
import time
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl.demo import free_port
from tacflight import wire
from tacflight.mapping.grid import VoxelGrid
from tacflight.messages import DepthFrame, VehicleState, quat_from_euler
from tacflight.params import CameraParams, from_table
from tacflight.service import zenoh_io as zi
from tacflight.service.zenoh_io import ZenohParams

VID = "uav1"


def wait_until(pred: Callable[[], bool], timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


@pytest.fixture
def sessions() -> Iterator[list[Any]]:
    """Sessions to close at the end of the test."""
    opened: list[Any] = []
    yield opened
    for s in reversed(opened):
        s.close()


@pytest.fixture
def users_file(tmp_path: Path) -> Path:
    path = tmp_path / "users.txt"
    path.write_text("ground:s3cret-ground\nviewer:viewer-pw\n")
    path.chmod(0o600)
    return path


def vehicle_params(port: int, **kw: Any) -> ZenohParams:
    kw.setdefault("connect", ())
    return ZenohParams(listen=(f"tcp/127.0.0.1:{port}",), **kw)


def ground_params(port: int, **kw: Any) -> ZenohParams:
    kw.setdefault("connect_timeout_s", 2.0)
    return ZenohParams(listen=(), connect=(f"tcp/127.0.0.1:{port}",), connect_required=True,
                       access_control=False, **kw)


def a_state(t: float = 1.5, yaw: float = 0.3) -> VehicleState:
    return VehicleState(t, np.array([1.0, 2.0, 1.2]), np.array([0.5, 0.0, -0.1]),
                        quat_from_euler(0.0, 0.0, yaw), np.zeros(3))


# ------------------------------------------------------------------------------------------
# Parameters and config
# ------------------------------------------------------------------------------------------


def test_defaults_are_loopback_only_without_scouting():
    p = ZenohParams()
    assert p.mode == "peer"
    assert p.listen == ("tcp/127.0.0.1:7448",) and p.connect == ("tcp/127.0.0.1:7447",)
    assert p.depth_key == "tacflight/sitl/camera/depth"
    e = zi.zenoh_config_entries(p)
    assert e["scouting/multicast/enabled"] is False and e["scouting/gossip/enabled"] is False
    assert all("127.0.0.1" in ep for ep in e["listen/endpoints"] + e["connect/endpoints"])
    assert e["access_control"]["default_permission"] == "deny"
    # Nobody may command by default: no commanders policy at all.
    assert [pol["id"] for pol in e["access_control"]["policies"]] == ["open"]
    assert "transport/auth/usrpwd/user" not in e
    zi.zenoh_config(p)  # zenoh accepts it


@pytest.mark.parametrize(("kw", "field"), [
    ({"mode": "router"}, "zenoh.mode"),
    ({"listen": ("127.0.0.1:7448",)}, "zenoh.listen[0]"),
    ({"connect": ("tcp/127.0.0.1:1", "bogus")}, "zenoh.connect[1]"),
    ({"mode": "client", "listen": ("tcp/127.0.0.1:7448",)}, "zenoh.listen"),
    ({"connect_timeout_s": 0.0}, "zenoh.connect_timeout_s"),
    ({"multicast_scouting": "yes"}, "zenoh.multicast_scouting"),
    ({"username": "ground"}, "zenoh.username"),
    ({"username": "ground", "password": "a", "password_file": "f"}, "zenoh.username"),
    ({"password": "x"}, "zenoh.password"),
    ({"username": "bad name", "password": "x"}, "zenoh.username must"),
    ({"tls_certificate": "c.pem"}, "zenoh.tls_certificate"),
    ({"listen": ("tls/127.0.0.1:7448",)}, "zenoh.listen"),
    ({"connect": ("tls/127.0.0.1:7447",)}, "zenoh.connect"),
    ({"tls_enable_mtls": True}, "zenoh.tls_enable_mtls"),
    ({"command_users": ("ok", "")}, "zenoh.command_users[1]"),
    ({"command_cert_names": ("a b",)}, "zenoh.command_cert_names[0]"),
    ({"depth_key": "tacflight//depth"}, "zenoh.depth_key"),
    ({"depth_key": "tacflight/uav1/cmd"}, "zenoh.depth_key"),
    ({"depth_key": "tacflight/**"}, "zenoh.depth_key"),
])
def test_bad_fields_are_named(kw, field):
    with pytest.raises(ValueError, match="^" + re.escape(field)):
        ZenohParams(**kw)


def test_loads_from_a_toml_table_and_hides_the_password(tmp_path):
    p = from_table(ZenohParams, {"listen": ["tcp/127.0.0.1:9000"], "username": "ground",
                                 "password": "hunter2", "command_users": ["ground"]}, "zenoh")
    assert p.listen == ("tcp/127.0.0.1:9000",) and p.command_users == ("ground",)
    assert "hunter2" not in repr(p) and "hunter2" not in zi.describe(p)
    with pytest.raises(ValueError, match=r"^zenoh\.nope"):
        from_table(ZenohParams, {"nope": 1}, "zenoh")


def test_files_are_checked_and_the_password_file_is_read(tmp_path, users_file):
    with pytest.raises(ValueError, match=r"^zenoh\.users_file"):
        zi.zenoh_config_entries(ZenohParams(users_file=str(tmp_path / "missing")))
    with pytest.raises(ValueError, match=r"^zenoh\.password_file"):
        zi.zenoh_config_entries(ZenohParams(username="u",
                                            password_file=str(tmp_path / "missing")))
    bad = tmp_path / "bad-users.txt"
    bad.write_text("# the ground station\nground:s3cret-ground\n")
    with pytest.raises(ValueError, match=r"^zenoh\.users_file .* line 1 ") as err:
        zi.zenoh_config_entries(ZenohParams(users_file=str(bad)))
    assert "s3cret" not in str(err.value)
    pw = tmp_path / "pw"
    pw.write_text("s3cret-ground\n")
    e = zi.zenoh_config_entries(ZenohParams(username="ground", password_file=str(pw),
                                            users_file=str(users_file)))
    assert e["transport/auth/usrpwd/password"] == "s3cret-ground"
    assert e["transport/auth/usrpwd/dictionary_file"] == str(users_file.resolve())


def test_open_rules_never_reach_the_command_keys():
    """The everyone-policy's key expressions are disjoint from tacflight/*/cmd/**; the command
    rules exist only for the listed users and certificate names."""
    p = ZenohParams(command_users=("ground", "gcs2"), command_cert_names=("gcs.example",),
                    depth_key="cam/depth")
    acl = zi.access_control_config(p)
    rules = {r["id"]: r for r in acl["rules"]}
    cmd = zenoh.KeyExpr("tacflight/*/cmd/**")
    policies = {pol["id"]: pol for pol in acl["policies"]}
    for rid in policies["open"]["rules"]:
        for ke in rules[rid]["key_exprs"]:
            assert not zenoh.KeyExpr(ke).intersects(cmd), (rid, ke)
    assert "cam/depth" in rules["depth-in"]["key_exprs"]
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects["anyone"] == {"id": "anyone"}
    assert subjects["commanders-users"]["usernames"] == ["ground", "gcs2"]
    assert subjects["commanders-certs"]["cert_common_names"] == ["gcs.example"]
    assert set(policies["command"]["subjects"]) == {"commanders-users", "commanders-certs"}
    assert all(r["permission"] == "allow" for r in acl["rules"])
    assert zi.access_control_config(ZenohParams(access_control=False)) is None


def test_keys():
    assert zi.vehicle_key("uav1", "state") == "tacflight/uav1/state"
    assert zi.vehicle_key("*", "map") == "tacflight/*/map"
    assert zi.split_vehicle_key("tacflight/uav1/camera/depth") == ("uav1", "camera/depth")
    assert zi.split_vehicle_key("other/uav1/state") is None
    assert zi.split_vehicle_key("tacflight/uav1") is None
    with pytest.raises(ValueError, match="vehicle_id"):
        zi.vehicle_key("a/b", "state")


# ------------------------------------------------------------------------------------------
# Map updates
# ------------------------------------------------------------------------------------------

GRID = VoxelGrid((-1.0, -2.0, -0.4), 0.2, (30, 20, 9))


def test_map_update_round_trip():
    rng = np.random.default_rng(3)
    idx = rng.choice(GRID.n_voxels, size=700, replace=False)
    states = rng.integers(0, 3, size=700).astype(np.uint8)
    data = zi.encode_map_update(GRID, idx, states, sequence=41, stamp_s=12.5)
    msg = zi.decode_map_update(data)
    order = np.argsort(idx)
    np.testing.assert_array_equal(msg.indices, idx[order])
    np.testing.assert_array_equal(msg.states, states[order])
    assert msg.shape == GRID.shape and msg.origin_m == GRID.origin_m
    assert msg.voxel_size_m == 0.2 and msg.sequence == 41 and msg.stamp_s == 12.5
    assert not msg.keyframe
    assert len(data) < 5 * 700  # compressed


def test_map_update_repeated_index_keeps_the_last_state_and_empty_update():
    msg = zi.decode_map_update(zi.encode_map_update(GRID, [5, 3, 5], [1, 2, 2]))
    assert msg.indices.tolist() == [3, 5] and msg.states.tolist() == [2, 2]
    empty = zi.decode_map_update(zi.encode_map_update(GRID, np.zeros(0, int), np.zeros(0)))
    assert empty.indices.size == 0 and np.isnan(empty.stamp_s)


def test_map_keyframe_lists_every_explored_voxel():
    state = np.zeros(GRID.shape, np.uint8)
    state[3, 4, 5] = 2
    state[0, 0, 0] = 1
    msg = zi.decode_map_update(zi.encode_map_keyframe(GRID, state))
    assert msg.keyframe
    assert msg.indices.tolist() == sorted([0, np.ravel_multi_index((3, 4, 5), GRID.shape)])
    assert msg.states.tolist() == [1, 2]


def test_map_update_bad_arguments():
    with pytest.raises(ValueError, match="indices must lie"):
        zi.encode_map_update(GRID, [GRID.n_voxels], [1])
    with pytest.raises(ValueError, match="states"):
        zi.encode_map_update(GRID, [1], [3])
    with pytest.raises(ValueError, match="2 indices but 1"):
        zi.encode_map_update(GRID, [1, 2], [1])


def _corruptions(data: bytes) -> dict[str, bytes]:
    body_byte = bytearray(data)
    body_byte[-1] ^= 0x40
    header_byte = bytearray(data)
    header_byte[26] ^= 0x01  # nx
    version = bytearray(data)
    version[4] = 2
    return {"truncated": data[:-3], "header only": data[:40], "padded": data + b"\0",
            "body bit": bytes(body_byte), "header bit": bytes(header_byte),
            "magic": b"XXXX" + data[4:], "version": bytes(version), "empty": b""}


def test_corrupted_map_updates_are_rejected():
    data = zi.encode_map_update(GRID, np.arange(0, 500, 7), np.full(72, 2, np.uint8))
    for name, bad in _corruptions(data).items():
        with pytest.raises(ValueError):
            zi.decode_map_update(bad)
        assert name  # each one raised


def test_a_valid_crc_over_a_lying_body_is_rejected():
    """Bodies re-signed with a correct CRC that still do not add up: indices out of the grid,
    not increasing, unknown states, too short."""
    def forge(deltas: list[int], states: list[int], count: int | None = None) -> bytes:
        body = zlib.compress(np.asarray(deltas, "<u4").tobytes() + bytes(states))
        n = len(states) if count is None else count
        head = bytearray(zi.encode_map_update(GRID, [], [])[:zi.MAP_HEADER_SIZE])
        head[68:72] = n.to_bytes(4, "little")
        head[72:76] = len(body).to_bytes(4, "little")
        crc = zlib.crc32(body, zlib.crc32(bytes(head[:76])))
        head[76:80] = crc.to_bytes(4, "little")
        return bytes(head) + body

    zi.decode_map_update(forge([1, 2], [1, 2]))  # the forger itself is right
    for bad in (forge([GRID.n_voxels], [1]), forge([4, 0], [1, 1]), forge([1], [7]),
                forge([1, 2], [1, 2], count=3)):
        with pytest.raises(ValueError):
            zi.decode_map_update(bad)


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=300), st.integers(0, 400), st.integers(0, 255))
def test_map_decoder_only_ever_raises_value_error(junk, pos, value):
    data = bytearray(zi.encode_map_update(GRID, [1, 9, 77], [1, 2, 1]))
    if pos < len(data):
        data[pos] = value
    for candidate in (bytes(data), junk, bytes(data[:pos]) + junk):
        with contextlib.suppress(ValueError):  # anything else fails the test
            zi.decode_map_update(candidate)


# ------------------------------------------------------------------------------------------
# Telemetry payloads (no network: a recording session)
# ------------------------------------------------------------------------------------------


class RecordingSession:
    """Just enough of a zenoh session for TelemetryPublisher: publishers that record."""

    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes]] = []
        self.fail = False

    def declare_publisher(self, key: str, **_kw: Any) -> Any:
        session = self

        class Pub:
            def put(self, payload: bytes) -> None:
                if session.fail:
                    raise zenoh.ZError("session closed")
                session.puts.append((key, bytes(payload)))

            def undeclare(self) -> None:
                pass

        return Pub()


def test_telemetry_payloads_decode_with_their_schema():
    rec = RecordingSession()
    tel = zi.TelemetryPublisher(rec, VID)
    assert tel.publish_state(a_state(yaw=0.3))
    tel.publish_phase("explore")
    tel.publish_phase("hold", "stale depth")
    tel.publish_coverage({"explored_voxels": 50, "map_voxels": 200, "occupied_voxels": 7,
                          "explored_volume_m3": np.float64(0.4)})
    tel.publish_goal(np.array([3.0, 4.0, 1.2]))
    tel.publish_goal(None)
    tel.publish_path([[0, 0, 1], [1, 1, 1]])
    tel.publish_trajectory(np.zeros((4, 3)), dt_s=0.1)
    tel.publish_health({"daemon": {"frames": np.int64(3), "nan": float("nan")}, "ok": True})
    tel.publish_map([1, 2], [1, 2], GRID)
    got: dict[str, list[Any]] = {}
    for key, payload in rec.puts:
        vid, topic = zi.split_vehicle_key(key)
        assert vid == VID
        got.setdefault(topic, []).append(
            zi.decode_map_update(payload) if topic == "map"
            else zi.decode_telemetry(topic, payload))
    state = got["state"][0]
    assert state["v"] == 1 and state["vehicle"] == VID and state["time_s"] == 1.5
    assert state["position_enu_m"] == [1.0, 2.0, 1.2]
    assert state["yaw_rad"] == pytest.approx(0.3, abs=1e-5)
    assert got["phase"][1]["detail"] == "stale depth" and got["phase"][0]["detail"] is None
    cov = got["coverage"][0]
    assert cov["fraction"] == 0.25 and cov["occupied_voxels"] == 7
    assert got["goal"][0]["goal_enu_m"] == [3.0, 4.0, 1.2] and got["goal"][1]["goal_enu_m"] is None
    assert got["path"][0]["waypoints_enu_m"] == [[0, 0, 1], [1, 1, 1]]
    assert got["trajectory"][0]["dt_s"] == 0.1 and len(got["trajectory"][0]["positions_enu_m"]) == 4
    assert got["health"][0]["counters"] == {"daemon": {"frames": 3, "nan": None}, "ok": True}
    assert got["map"][0].indices.tolist() == [1, 2]
    assert tel.as_dict()["state"] == 1 and tel.as_dict()["errors"] == 0


def test_a_failing_put_is_counted_not_raised():
    rec = RecordingSession()
    tel = zi.TelemetryPublisher(rec, VID)
    rec.fail = True
    assert tel.publish_state(a_state()) is False
    assert tel.publish_health({"x": 1}) is False
    assert tel.as_dict()["errors"] == 2
    tel.close()
    assert tel.publish_phase("explore") is False


@pytest.mark.parametrize("payload", [
    b"\xff\xfe", b"[]", b"{}", b'{"v": 2, "position_enu_m": [0,0,0]}',
    b'{"v": 1, "time_s": null, "position_enu_m": [0, 0], "vel_enu_m_s": [0,0,0], "yaw_rad": 0}',
    b'{"v": 1, "time_s": "now", "position_enu_m": [0,0,0], "vel_enu_m_s": [0,0,0], "yaw_rad": 0}',
])
def test_bad_telemetry_payloads_are_rejected(payload):
    with pytest.raises(ValueError):
        zi.decode_telemetry("state", payload)


# ------------------------------------------------------------------------------------------
# Commands: payloads
# ------------------------------------------------------------------------------------------


def test_command_payloads():
    cmd = zi.parse_command(zi.command_payload("land", command_id=7, sent_unix_s=12.0))
    assert (cmd.name, cmd.command_id, cmd.sent_unix_s) == ("land", 7, 12.0)
    with pytest.raises(ValueError, match="command must be one of"):
        zi.command_payload("selfdestruct")
    for bad in (b"", b"null", b'{"v": 1}', b'{"v": 2, "command": "land"}',
                b'{"v": 1, "command": "fly"}', b'{"v": 1, "command": "land", "id": [1]}',
                b'{"v": 1, "command": "land", "sent_unix_s": "x"}', b"x" * 5000):
        with pytest.raises(ValueError):
            zi.parse_command(bad)


# ------------------------------------------------------------------------------------------
# Depth frames over zenoh
# ------------------------------------------------------------------------------------------

CAM = CameraParams(width_px=32, height_px=24, hfov_deg=90.0)


def depth_bytes(seq: int, value: float = 2.0) -> bytes:
    depth = np.full((CAM.height_px, CAM.width_px), value, np.float32)
    depth[0, 0] = np.nan
    msg = wire.DepthFrameMessage.from_depth_frame(DepthFrame(depth, CAM, 0.0),
                                                  stamp_us=1000 * seq, sequence=seq)
    return wire.encode_depth_frame(msg)


@pytest.fixture
def depth_pair(sessions):
    """(camera session, daemon session, the daemon's DepthSubscriber): the daemon connects to
    the camera's listener, as to the SITL."""
    port = free_port()
    camera = zi.open_session(vehicle_params(port, access_control=False))
    sessions.append(camera)
    daemon = zi.open_session(ZenohParams(listen=(), connect=(f"tcp/127.0.0.1:{port}",),
                                         connect_required=True, connect_timeout_s=2.0))
    sessions.append(daemon)
    sub = zi.DepthSubscriber(daemon, zi.DEFAULT_DEPTH_KEY)
    pub = camera.declare_publisher(zi.DEFAULT_DEPTH_KEY,
                                   congestion_control=zenoh.CongestionControl.BLOCK)
    assert wait_until(lambda: pub.matching_status.matching)
    yield pub, sub
    sub.close()


def test_a_good_frame_is_taken_and_bad_ones_are_counted(depth_pair):
    pub, sub = depth_pair
    assert sub.take() is None
    pub.put(depth_bytes(5, 2.5))
    assert wait_until(lambda: sub.as_dict()["received"] == 1)
    msg = sub.take()
    assert msg is not None and msg.sequence == 5 and msg.stamp_us == 5000
    assert msg.depth_m.shape == (24, 32) and np.isnan(msg.depth_m[0, 0])
    assert float(msg.depth_m[5, 5]) == 2.5
    good = depth_bytes(6)
    for bad in (b"garbage", good[:100], good[:-1], b"", good[:-4] + b"\0\0\0\0"):
        pub.put(bad)
    assert wait_until(lambda: sub.as_dict()["received"] == 6)
    assert sub.take() is None
    assert sub.as_dict() == {"received": 6, "bad": 5, "dropped": 0, "taken": 1}
    assert sub.stats.as_dict() == sub.as_dict() and sub.last_error


def test_a_burst_keeps_the_latest_frame_and_counts_drops(depth_pair):
    pub, sub = depth_pair
    for seq in range(20):
        pub.put(depth_bytes(seq))
    assert wait_until(lambda: sub.as_dict()["received"] == 20)
    msg = sub.take()
    assert msg is not None and msg.sequence == 19
    c = sub.as_dict()
    assert c == {"received": 20, "bad": 0, "dropped": 19, "taken": 1}
    assert c["received"] == c["bad"] + c["dropped"] + c["taken"] + int(sub.pending)


def test_wait_wakes_on_a_frame_without_polling(depth_pair):
    pub, sub = depth_pair

    async def main() -> tuple[Any, Any, float]:
        loop = asyncio.get_running_loop()
        none = await sub.wait(0.05)
        t0 = loop.time()
        loop.call_later(0.1, lambda: threading.Thread(
            target=pub.put, args=(depth_bytes(9),)).start())
        got = await sub.wait(5.0)
        return none, got, loop.time() - t0

    none, got, _elapsed = asyncio.run(main())
    assert none is None
    assert got is not None and got.sequence == 9


# ------------------------------------------------------------------------------------------
# Commands behind access control
# ------------------------------------------------------------------------------------------


class Vehicle:
    """A daemon-like session: telemetry out, commands in (delivered on its own loop thread)."""

    def __init__(self, params: ZenohParams) -> None:
        self.session = zi.open_session(params)
        self.commands: list[tuple[zi.Command, int]] = []
        self.got_command = threading.Event()
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.telemetry = zi.TelemetryPublisher(self.session, VID)
        self.commands_sub = zi.CommandSubscriber(self.session, VID, self._on_command,
                                                 loop=self.loop, details=True)
        self.alive = zi.declare_alive_token(self.session, VID)

    def _on_command(self, command: zi.Command) -> None:
        self.commands.append((command, threading.get_ident()))
        self.got_command.set()

    def close(self) -> None:
        self.commands_sub.close()
        self.telemetry.close()
        self.session.close()
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)
        self.loop.close()


@pytest.fixture
def vehicle_factory() -> Iterator[Callable[[ZenohParams], Vehicle]]:
    made: list[Vehicle] = []

    def make(params: ZenohParams) -> Vehicle:
        v = Vehicle(params)
        made.append(v)
        return v

    yield make
    for v in made:
        v.close()


def _telemetry_reaches(ground: Any, vehicle: Vehicle) -> bool:
    got = threading.Event()
    sub = ground.declare_subscriber(zi.vehicle_key("*", "state"), lambda _s: got.set())
    try:
        deadline = time.monotonic() + 5.0
        while not got.is_set() and time.monotonic() < deadline:
            vehicle.telemetry.publish_state(a_state())
            got.wait(0.05)
        return got.is_set()
    finally:
        sub.undeclare()


def test_only_an_authorised_user_can_command(vehicle_factory, users_file, sessions):
    port = free_port()
    vehicle = vehicle_factory(vehicle_params(port, users_file=str(users_file),
                                             command_users=("ground",)))
    ground = zi.open_session(ground_params(port, username="ground", password="s3cret-ground"))
    sessions.append(ground)
    viewer = zi.open_session(ground_params(port, username="viewer", password="viewer-pw"))
    sessions.append(viewer)

    # The viewer: telemetry works, its command goes nowhere (not even a matching subscriber).
    assert _telemetry_reaches(viewer, vehicle)
    assert zi.send_command(viewer, VID, "land", match_timeout_s=0.5) is False
    viewer.put(zi.vehicle_key(VID, "cmd"), zi.command_payload("land"))  # bypassing the helper
    # The ground station: its command arrives, on the vehicle's event loop thread.
    assert zi.send_command(ground, VID, "pause", command_id="c1") is True
    assert vehicle.got_command.wait(5.0)
    time.sleep(0.3)  # the viewer's puts had every chance to arrive by now
    names = [(c.name, c.command_id) for c, _tid in vehicle.commands]
    assert names == [("pause", "c1")]
    assert vehicle.commands[0][1] == vehicle.thread.ident
    assert _telemetry_reaches(ground, vehicle)
    # An invalid payload from the authorised user is counted and ignored.
    ground.put(zi.vehicle_key(VID, "cmd"), b'{"v": 1, "command": "selfdestruct"}')
    assert wait_until(lambda: vehicle.commands_sub.as_dict()["invalid"] == 1)
    assert vehicle.commands_sub.as_dict() == {"received": 2, "invalid": 1, "delivered": 1,
                                              "callback_errors": 0}


def test_without_authentication_no_one_can_command(vehicle_factory, sessions):
    """command_users set but no password dictionary: links carry no user name, so an anonymous
    peer gets telemetry and cannot command."""
    port = free_port()
    vehicle = vehicle_factory(vehicle_params(port, command_users=("ground",)))
    anon = zi.open_session(ground_params(port))
    sessions.append(anon)
    assert _telemetry_reaches(anon, vehicle)
    assert zi.send_command(anon, VID, "start", match_timeout_s=0.3) is False
    anon.put(zi.vehicle_key(VID, "cmd"), zi.command_payload("start"))
    time.sleep(0.3)
    assert vehicle.commands == [] and vehicle.commands_sub.as_dict()["received"] == 0


def test_wrong_or_missing_password_fails_to_open(vehicle_factory, users_file):
    port = free_port()
    vehicle_factory(vehicle_params(port, users_file=str(users_file), command_users=("ground",)))
    with pytest.raises(ConnectionError, match="could not be opened"):
        zi.open_session(ZenohParams(listen=(), connect=(f"tcp/127.0.0.1:{port}",),
                                    connect_required=True, connect_timeout_s=0.5,
                                    username="ground", password="wrong"))
    with pytest.raises(ConnectionError):
        zi.open_session(ground_params(port, connect_timeout_s=0.5))
    s = zi.open_session(ground_params(port, username="ground", password="s3cret-ground"))
    s.close()


def test_a_dictionary_listener_still_reaches_an_unauthenticated_camera(sessions, users_file):
    """The daemon checks passwords on its listener and connects to the SITL, which has none."""
    port = free_port()
    camera = zi.open_session(vehicle_params(port, access_control=False))
    sessions.append(camera)
    daemon = zi.open_session(ZenohParams(listen=(f"tcp/127.0.0.1:{free_port()}",),
                                         connect=(f"tcp/127.0.0.1:{port}",),
                                         connect_required=True, connect_timeout_s=2.0,
                                         users_file=str(users_file)))
    sessions.append(daemon)
    sub = zi.DepthSubscriber(daemon, zi.DEFAULT_DEPTH_KEY)
    pub = camera.declare_publisher(zi.DEFAULT_DEPTH_KEY)
    assert wait_until(lambda: pub.matching_status.matching)
    pub.put(depth_bytes(1))
    assert wait_until(lambda: sub.as_dict()["taken"] + int(sub.pending) == 1)
    sub.close()


# ------------------------------------------------------------------------------------------
# Mutual TLS: the certificate's common name decides
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    d = tmp_path_factory.mktemp("pki")
    run = lambda *a: subprocess.run(["openssl", *a], cwd=d, check=True,  # noqa: E731
                                    capture_output=True, timeout=30)
    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out",
        "ca.pem", "-days", "2", "-subj", "/CN=tacflight-test-ca")
    for name in ("vehicle", "ground", "viewer"):
        run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out",
            f"{name}.csr", "-subj", f"/CN={name}")
        (d / f"{name}.ext").write_text("subjectAltName=IP:127.0.0.1\nbasicConstraints=CA:FALSE\n")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
            "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext")
        os.chmod(d / f"{name}.key", 0o600)
    return d


def test_mtls_common_name_decides_who_commands(pki, vehicle_factory, sessions):
    port = free_port()
    vehicle = vehicle_factory(ZenohParams(
        listen=(f"tls/127.0.0.1:{port}",), connect=(), tls_root_ca=str(pki / "ca.pem"),
        tls_certificate=str(pki / "vehicle.pem"), tls_private_key=str(pki / "vehicle.key"),
        tls_enable_mtls=True, command_cert_names=("ground",)))

    def client(name: str) -> Any:
        s = zi.open_session(ZenohParams(
            listen=(), connect=(f"tls/127.0.0.1:{port}",), connect_required=True,
            connect_timeout_s=2.0, tls_root_ca=str(pki / "ca.pem"),
            tls_certificate=str(pki / f"{name}.pem"), tls_private_key=str(pki / f"{name}.key"),
            tls_enable_mtls=True, access_control=False))
        sessions.append(s)
        return s

    viewer = client("viewer")
    assert _telemetry_reaches(viewer, vehicle)
    assert zi.send_command(viewer, VID, "land", match_timeout_s=0.3) is False
    ground = client("ground")
    assert zi.send_command(ground, VID, "return") is True
    assert vehicle.got_command.wait(5.0)
    time.sleep(0.2)
    assert [c.name for c, _ in vehicle.commands] == ["return"]
    # Without a client certificate the mTLS listener refuses the link.
    with pytest.raises(ConnectionError):
        zi.open_session(ZenohParams(listen=(), connect=(f"tls/127.0.0.1:{port}",),
                                    connect_required=True, connect_timeout_s=0.5,
                                    tls_root_ca=str(pki / "ca.pem"), access_control=False))


def test_publishing_on_a_closed_session_counts_errors():
    """A real session: puts without a subscriber succeed; once the session is closed they
    return False and count errors, never raise."""
    s = zi.open_session(ZenohParams(listen=(), connect=()))
    tel = zi.TelemetryPublisher(s, VID)
    for _ in range(5):
        assert tel.publish_state(a_state())
    s.close()
    assert tel.publish_state(a_state()) is False
    assert tel.publish_map([1], [1], GRID) is False
    counters = tel.as_dict()
    assert counters["state"] == 5 and counters["map"] == 0 and counters["errors"] == 2
    json.dumps(counters)
