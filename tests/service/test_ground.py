"""The ground station: the view-model fed sample by sample, the map it accumulates, the text
and PNG it renders, a round trip from two vehicles over zenoh, and the command line.

Every session listens on a free port of 127.0.0.1 with multicast and gossip scouting off.
"""

from __future__ import annotations

import argparse
import io
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sitl.demo import free_port
from tacflight.mapping.grid import VoxelGrid
from tacflight.messages import VehicleState, quat_from_euler
from tacflight.service import ground as gs
from tacflight.service import zenoh_io as zi
from tacflight.service.zenoh_io import ZenohParams

GRID = VoxelGrid((0.0, 0.0, 0.0), 0.5, (12, 8, 4))


def wait_until(pred: Callable[[], bool], timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


def a_state(x: float, y: float = 2.0, t: float = 1.0, yaw: float = 0.0) -> VehicleState:
    return VehicleState(t, np.array([x, y, 1.2]), np.array([0.3, 0.4, 0.0]),
                        quat_from_euler(0.0, 0.0, yaw), np.zeros(3))


class Recorder:
    """Enough of a zenoh session for TelemetryPublisher: every put is recorded."""

    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes]] = []

    def declare_publisher(self, key: str, **_kw: Any) -> Any:
        puts = self.puts

        class Pub:
            def put(self, payload: bytes) -> None:
                puts.append((key, bytes(payload)))

            def undeclare(self) -> None:
                pass

        return Pub()


def room_state() -> np.ndarray:
    """A 12 x 8 x 4 room: floor layer occupied, a wall at x index 6 (y < 5), the rest free;
    the last two columns of x unexplored."""
    s = np.full(GRID.shape, 1, np.uint8)
    s[:, :, 0] = 2
    s[6, :5, :] = 2
    s[10:, :, :] = 0
    return s


def publish_everything(tel: zi.TelemetryPublisher, x: float, *, keyframe: bool = True) -> None:
    tel.publish_state(a_state(x))
    tel.publish_phase("explore")
    tel.publish_coverage({"explored_voxels": 300, "map_voxels": GRID.n_voxels})
    tel.publish_goal([x + 1.0, 3.0, 1.2])
    tel.publish_path([[x, 2.0, 1.2], [x + 1.0, 3.0, 1.2]])
    tel.publish_trajectory([[x, 2.0, 1.2], [x + 0.1, 2.1, 1.2]], dt_s=0.1)
    tel.publish_health({"daemon": {"frames_taken": 12, "setpoints": 40}, "phase": "explore"})
    if keyframe:
        tel.publish_map_keyframe(room_state(), GRID)


# ------------------------------------------------------------------------------------------
# The view-model, no network
# ------------------------------------------------------------------------------------------


def feed(view: gs.GroundView, rec: Recorder, now: float = 0.0) -> list[str | None]:
    out = [view.on_sample(k, p, now_s=now) for k, p in rec.puts]
    rec.puts.clear()
    return out


def test_view_keeps_every_topic_per_vehicle():
    view = gs.GroundView()
    rec = Recorder()
    a, b = zi.TelemetryPublisher(rec, "uav1"), zi.TelemetryPublisher(rec, "uav2")
    publish_everything(a, 1.0)
    publish_everything(b, 5.0)
    assert set(feed(view, rec, now=10.0)) == {"uav1", "uav2"}
    assert view.vehicle_ids() == ["uav1", "uav2"] and view.bad == 0
    v1, v2 = view.get("uav1"), view.get("uav2")
    assert v1.position_enu_m == [1.0, 2.0, 1.2] and v2.position_enu_m == [5.0, 2.0, 1.2]
    assert v1.phase == "explore" and v1.coverage["fraction"] == pytest.approx(300 / 384)
    assert v1.goal_enu_m == [2.0, 3.0, 1.2] and len(v1.path) == 2 and len(v1.trajectory) == 2
    assert v1.health["daemon"]["frames_taken"] == 12 and v1.time_s == 1.0
    assert v1.speed_m_s == pytest.approx(0.5) and v1.last_seen_s == 10.0
    np.testing.assert_array_equal(v2.map.grid_state, room_state())
    assert v1.samples == 8


def test_bad_and_foreign_samples_are_counted_never_raised():
    view = gs.GroundView("uav1")
    assert view.on_sample("tacflight/uav1/state", b"junk") is None
    assert view.on_sample("tacflight/uav1/map", b"TFMU\x01\x00 short") is None
    assert view.on_sample("tacflight/uav1/state", b'{"v": 2}') is None
    assert view.bad == 3 and view.get("uav1").bad == 3 and view.last_error
    rec = Recorder()
    zi.TelemetryPublisher(rec, "uav2").publish_state(a_state(1.0))
    assert feed(view, rec) == [None]  # filtered out: another vehicle
    assert view.on_sample("tacflight/uav1/camera/depth", b"x") is None
    assert view.on_sample("elsewhere/uav1/state", b"{}") is None
    assert view.on_liveliness("tacflight/uav2/alive", True) is None
    assert view.ignored == 4 and view.vehicle_ids() == ["uav1"]


def test_map_accumulates_updates_and_a_keyframe_replaces_it():
    view = gs.GroundView()
    rec = Recorder()
    tel = zi.TelemetryPublisher(rec, "uav1")
    tel.publish_map([0, 1, 2], [1, 1, 2], GRID)
    tel.publish_map([2, 3], [1, 2], GRID)
    feed(view, rec)
    m = view.get("uav1").map
    assert m.state[:5].tolist() == [1, 1, 1, 2, 0] and m.updates == 2 and m.gaps == 0
    tel.publish_map([9], [1], GRID)  # sequence 2: lost on the way
    rec.puts.clear()
    tel.publish_map([10], [2], GRID)
    feed(view, rec)
    assert m.gaps == 1 and m.state[10] == 2 and m.state[9] == 0
    state = np.zeros(GRID.shape, np.uint8)
    state.reshape(-1)[[7, 8]] = [2, 1]
    tel.publish_map_keyframe(state, GRID)
    feed(view, rec)
    assert np.flatnonzero(m.state).tolist() == [7, 8] and m.keyframes == 1
    # Another grid (a new mission with other bounds): the map starts over.
    other = VoxelGrid((1.0, 0.0, 0.0), 0.5, (4, 4, 4))
    tel.publish_map([5], [2], other)
    feed(view, rec)
    m2 = view.get("uav1").map
    assert m2 is not m and m2.shape == (4, 4, 4) and np.flatnonzero(m2.state).tolist() == [5]


def test_the_trail_skips_small_moves_and_decimates_when_full():
    view = gs.GroundView(trail_step_m=0.1, max_trail=10)
    rec = Recorder()
    tel = zi.TelemetryPublisher(rec, "uav1")
    for x in (0.0, 0.01, 0.02, 0.5):
        tel.publish_state(a_state(x))
    feed(view, rec)
    assert [p[0] for p in view.get("uav1").trail] == [0.0, 0.5]
    for i in range(30):
        tel.publish_state(a_state(1.0 + i))
    feed(view, rec)
    trail = view.get("uav1").trail
    assert len(trail) <= 10 and trail[-1][0] == 30.0 and trail[0][0] < 10.0


def test_floor_projection_ignores_the_floor_and_keeps_walls():
    explored, occupied = gs.floor_projection(room_state())
    assert explored.shape == (12, 8)
    assert explored[:10].all() and not explored[10:].any()
    assert occupied[6, :5].all() and occupied.sum() == 5  # only the wall, not the floor


def test_liveliness_and_text():
    view = gs.GroundView(clock=lambda: 100.0)
    rec = Recorder()
    tel = zi.TelemetryPublisher(rec, "uav1")
    publish_everything(tel, 2.0)
    tel.publish_phase("hold", "stale depth")
    feed(view, rec, now=99.0)
    assert view.on_liveliness("tacflight/uav1/alive", True) == "uav1"
    text = gs.render_text(view)
    assert "uav1" in text and "[live]" in text and "hold" in text and "stale depth" in text
    assert "78.1 %" in text and "(2.00, 2.00, 1.20)" in text and "frames_taken=12" in text
    line = gs.format_line(view.get("uav1"), 100.0)
    assert line.startswith("uav1 [live] phase=hold") and "coverage=78.1 %" in line
    assert "[stale 11s]" in gs.format_line(view.get("uav1"), 110.0)
    view.on_liveliness("tacflight/uav1/alive", False)
    assert "[GONE]" in gs.render_text(view)


def _png_size(path: Path) -> tuple[int, int]:
    from matplotlib import image

    img = image.imread(str(path))
    return img.shape[0], img.shape[1]


def test_snapshot_png(tmp_path):
    view = gs.GroundView()
    rec = Recorder()
    for vid, x in (("uav1", 1.0), ("uav2", 3.0)):
        tel = zi.TelemetryPublisher(rec, vid)
        for dx in np.linspace(0.0, 2.0, 5):
            tel.publish_state(a_state(x + dx, yaw=0.5))
        publish_everything(tel, x + 2.0)
    feed(view, rec)
    one = gs.write_snapshot(view, tmp_path / "one.png", vehicle_id="uav1", dpi=50)
    both = gs.write_snapshot(view, tmp_path / "both.png", dpi=50)
    assert one.stat().st_size > 1000 and both.stat().st_size > 1000
    assert _png_size(one) == (250, 300)  # 6 x 5 in at 50 dpi
    assert _png_size(both) == (250, 600)  # two panels side by side
    empty = gs.write_snapshot(gs.GroundView(), tmp_path / "empty.png", dpi=50)
    assert _png_size(empty) == (250, 300)
    with pytest.raises(ValueError, match="uav9"):
        gs.write_snapshot(view, tmp_path / "x.png", vehicle_id="uav9")


# ------------------------------------------------------------------------------------------
# Over zenoh
# ------------------------------------------------------------------------------------------


@pytest.fixture
def sessions() -> Iterator[list[Any]]:
    opened: list[Any] = []
    yield opened
    for s in reversed(opened):
        s.close()


class LiveVehicle:
    """A daemon-like session publishing its telemetry at ~20 Hz on a thread, with a liveliness
    token and a command subscriber."""

    def __init__(self, vid: str, port: int, x: float, **kw: Any) -> None:
        self.vid = vid
        self.session = zi.open_session(ZenohParams(listen=(f"tcp/127.0.0.1:{port}",),
                                                   connect=(), **kw))
        self.tel = zi.TelemetryPublisher(self.session, vid)
        self.token = zi.declare_alive_token(self.session, vid)
        self.commands: list[str] = []
        self.cmd = zi.CommandSubscriber(self.session, vid, self.commands.append)
        self.x = x
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        n = 0
        while not self.stop.wait(0.05):
            publish_everything(self.tel, self.x + 0.01 * n, keyframe=n % 5 == 0)
            n += 1

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.cmd.close()
        self.tel.close()
        self.session.close()


@pytest.fixture
def live() -> Iterator[Callable[..., LiveVehicle]]:
    made: list[LiveVehicle] = []

    def make(vid: str, port: int, x: float, **kw: Any) -> LiveVehicle:
        v = LiveVehicle(vid, port, x, **kw)
        made.append(v)
        return v

    yield make
    for v in made:
        if not v.stop.is_set():
            v.close()


def test_round_trip_from_two_vehicles(live, sessions):
    p1, p2 = free_port(), free_port()
    live("uav1", p1, 1.0)
    v2 = live("uav2", p2, 6.0)
    ground = zi.open_session(ZenohParams(
        listen=(), connect=(f"tcp/127.0.0.1:{p1}", f"tcp/127.0.0.1:{p2}"),
        connect_required=True, connect_timeout_s=2.0, access_control=False))
    sessions.append(ground)
    view = gs.GroundView()
    subs = gs.subscribe_view(ground, view)

    def complete(vid: str) -> bool:
        v = view.get(vid)
        return (v is not None and v.alive is True and v.map is not None and v.health is not None
                and v.coverage is not None and v.path is not None and len(v.trail) > 2)

    assert wait_until(lambda: complete("uav1") and complete("uav2"), 8.0), gs.render_text(view)
    with view.lock:
        a, b = view.vehicles["uav1"], view.vehicles["uav2"]
        assert a.position_enu_m[0] < 4.0 < b.position_enu_m[0]
        np.testing.assert_array_equal(b.map.grid_state, room_state())
        assert a.phase == "explore" and view.bad == 0
    v2.close()  # the liveliness token goes with the session
    assert wait_until(lambda: view.get("uav2").alive is False, 5.0)
    assert view.get("uav1").alive is True
    for s in subs:
        s.undeclare()


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="tacflight")
    gs.register(parser.add_subparsers(dest="command_name"))
    args = parser.parse_args(["ground", *argv])
    assert args.func is gs._main
    return args


def test_cli_once_prints_the_view_and_writes_a_snapshot(live, tmp_path):
    port = free_port()
    live("uav7", port, 2.0)
    out = io.StringIO()
    snap = tmp_path / "snap.png"
    status = gs.run_ground(_args("--connect", f"tcp/127.0.0.1:{port}", "--vehicle", "uav7",
                                 "--once", "--duration", "8", "--snapshot", str(snap)),
                           out=out)
    assert status == 0
    text = out.getvalue()
    assert "uav7" in text and "phase explore" in text and "coverage" in text
    assert snap.stat().st_size > 1000 and _png_size(snap) == (500, 600)


def test_cli_saves_the_received_map_for_octovis(live, tmp_path):
    # --save-map writes the map as it arrived (room_state) as an OctoMap tree.
    from tests.mapping.test_octomap_bt import _read_states

    port = free_port()
    live("uav7", port, 2.0)
    status = gs.run_ground(_args("--connect", f"tcp/127.0.0.1:{port}", "--once", "--duration",
                                 "8", "--save-map", str(tmp_path / "uav7")), out=io.StringIO())
    assert status == 0
    saved = _read_states(tmp_path / "uav7.bt", GRID.origin, GRID.shape, GRID.voxel_size_m)
    np.testing.assert_array_equal(saved, room_state())


def test_saving_the_map_names_what_is_missing(tmp_path):
    from tests.mapping.test_octomap_bt import _read_states

    view = gs.GroundView()
    with pytest.raises(ValueError, match="no map received yet"):
        gs.write_map_bt(view, tmp_path / "m.bt")
    with pytest.raises(ValueError, match="no telemetry from vehicle 'uav9'"):
        gs.write_map_bt(view, tmp_path / "m.bt", vehicle_id="uav9")
    for vid in ("uav1", "uav2"):
        view.vehicles[vid] = gs.VehicleView(vid)
    with pytest.raises(ValueError, match="no map from vehicle 'uav1' yet"):
        gs.write_map_bt(view, tmp_path / "m.bt", vehicle_id="uav1")
    for vid in ("uav1", "uav2"):
        view.vehicles[vid].map = gs.MapAccumulator(
            GRID.shape, GRID.origin_m, GRID.voxel_size_m, room_state().reshape(-1).copy())
    with pytest.raises(ValueError, match=r"2 vehicles \(uav1, uav2\): choose one with --vehicle"):
        gs.write_map_bt(view, tmp_path / "m.bt")
    view.vehicles["uav2"].map.state[:] = 1  # uav2's map differs: all free
    written = gs.write_map_bt(view, tmp_path / "m", vehicle_id="uav2")
    assert written == tmp_path / "m.bt"
    saved = _read_states(written, GRID.origin, GRID.shape, GRID.voxel_size_m)
    assert np.all(saved == 1)


def test_cli_log_lines_when_not_a_terminal(live):
    port = free_port()
    live("uav3", port, 2.0)
    out = io.StringIO()
    status = gs.run_ground(_args("--connect", f"tcp/127.0.0.1:{port}", "--duration", "1.5",
                                 "--refresh-hz", "4"), out=out)
    assert status == 0
    lines = [ln for ln in out.getvalue().splitlines() if ln.startswith("uav3 ")]
    assert len(lines) >= 2 and all("phase=explore" in ln for ln in lines)
    assert "\x1b[" not in out.getvalue()


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_cli_redraws_a_terminal(live):
    port = free_port()
    live("uav4", port, 2.0)
    out = Terminal()
    assert gs.run_ground(_args("--connect", f"tcp/127.0.0.1:{port}", "--duration", "1.2",
                               "--refresh-hz", "4"), out=out) == 0
    frames = out.getvalue().split("\x1b[H\x1b[2J")[1:]
    assert len(frames) >= 3 and "uav4" in frames[-1] and "phase explore" in frames[-1]


def test_cli_commands_only_as_an_authorised_user(live, tmp_path):
    users = tmp_path / "users.txt"
    users.write_text("ground:pw-ground\nviewer:pw-viewer\n")
    users.chmod(0o600)
    for name in ("ground", "viewer"):
        (tmp_path / name).write_text(f"pw-{name}\n")
    (tmp_path / "bad").write_text("nope\n")
    port = free_port()
    v = live("uav1", port, 0.0, users_file=str(users), command_users=("ground",))
    ep = f"tcp/127.0.0.1:{port}"

    def run(user: str, pw: str) -> tuple[int, str]:
        out = io.StringIO()
        status = gs.run_ground(_args("--connect", ep, "--vehicle", "uav1", "--user", user,
                                     "--password-file", str(tmp_path / pw),
                                     "--connect-timeout", "1", "--command", "pause"), out=out)
        return status, out.getvalue()

    status, text = run("viewer", "viewer")
    assert status == 1 and "NOT delivered" in text
    assert run("ground", "bad")[0] == 1  # wrong password: the session does not open
    status, text = run("ground", "ground")
    assert status == 0 and "sent to uav1" in text
    assert wait_until(lambda: v.commands == ["pause"], 3.0)
    time.sleep(0.2)
    assert v.commands == ["pause"]


def test_cli_flag_errors():
    with pytest.raises(ValueError, match="--command needs --vehicle"):
        gs.run_ground(_args("--command", "land"))
    with pytest.raises(ValueError, match="--password-file needs --user"):
        gs.run_ground(_args("--password-file", "x", "--duration", "1"))
    with pytest.raises(ValueError, match=r"zenoh\.connect\[0\]"):
        gs.run_ground(_args("--connect", "nonsense", "--duration", "1"))
    with pytest.raises(SystemExit):
        _args("--command", "selfdestruct")
