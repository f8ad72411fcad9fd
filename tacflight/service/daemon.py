"""The onboard flight service: one asyncio daemon around the guidance loop.

``tacflight run`` builds a :class:`FlightDaemon` from a :class:`~tacflight.service.config.
DaemonConfig` and runs it until SIGTERM. Tasks (one task group, DESIGN.md principles 7-8):

* **link** (:class:`~tacflight.service.mavlink.VehicleLink`): MAVLink 2 to the flight
  controller; PX4 or ArduPilot is detected from the HEARTBEAT; vehicle state, TIMESYNC.
* **setpoints**: every ``1 / service.setpoint_rate_hz`` it sends SET_POSITION_TARGET_LOCAL_NED
  — the hold point while holding, else the guidance's planned setpoint for the current
  vehicle time. It never waits for the planner: the guidance publishes its whole plan (the
  MPC solution sampled over the next period) and this task picks from it by time; past the
  plan's end it holds the plan's last position.
* **guidance**: every ``1 / service.guidance_rate_hz`` it takes the latest depth frame
  (latest-value slot: frames it cannot keep up with are dropped and counted), pairs it with
  the pose interpolated at its capture time, and runs :meth:`Guidance.on_depth` and
  :meth:`Guidance.step` on a worker thread (:class:`~tacflight.service.worker.SerialWorker`),
  never on the event loop.
* **mission**: the state machine a user follows in the log (:class:`MissionPhase`): connect,
  wait for a healthy vehicle (ready to arm, fresh pose, depth frames flowing), arm, take off,
  explore, return, land. Failsafes: a stale pose, stale depth, a lost link or a failing
  planner hold the vehicle where it is (position setpoint) and resume when the input comes
  back; a hold that lasts ``service.failsafe_land_after_s`` becomes a landing. A mode change
  the daemon did not ask for while the link was healthy is a pilot taking over: the mission
  pauses until a ``resume`` command.
* **telemetry** over zenoh under ``tacflight/<vehicle-id>/...`` and **commands** (start, pause,
  resume, return, land) from the ground station.
* **checkpoints**: every ``service.checkpoint_interval_s`` the map and mission state are
  written atomically (:mod:`tacflight.service.checkpoint`); after a restart with the vehicle
  in the air the mission resumes from the checkpoint. When a mission ends (landed by the
  daemon, or by a pilot who took over), the map also goes to
  ``<checkpoint_dir>/<vehicle-id>.bt``, an OctoMap tree for ``octovis``.
* **systemd**: READY once the link and zenoh are up, WATCHDOG while the setpoint task is alive,
  STATUS with the mission phase, STOPPING on shutdown.

Shutdown (SIGTERM/SIGINT, handled in one place): a last checkpoint, the vehicle is asked to
hold (AUTO.LOITER / BRAKE) if it is flying under our control, then the tasks get
``service.shutdown_deadline_s`` to finish before they are cancelled.

Clocks: the mission runs on the vehicle's clock (seconds since its boot, from TIMESYNC), so
guidance times, depth-frame stamps and vehicle states share one time base; waits are scaled by
``service.time_scale`` for a sped-up SITL.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import logging
import math
import signal
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tacflight.guidance import TOP_STAGES, Braking, Guidance, Phase
from tacflight.mapping import OCCUPIED
from tacflight.mapping.octomap_bt import encode_bt
from tacflight.messages import Pose, Setpoint, VehicleState, quat_multiply, quat_to_matrix
from tacflight.service.checkpoint import (
    MissionCheckpoint,
    checkpoint_path,
    load_checkpoint,
    map_file_path,
    save_checkpoint,
    write_atomic,
)
from tacflight.service.config import DaemonConfig
from tacflight.service.systemd import SystemdNotifier
from tacflight.service.worker import SerialWorker
from tacflight.timing import describe_spent

log = logging.getLogger("tacflight.daemon")


class MissionPhase(enum.Enum):
    """What the daemon is doing (the ``phase`` telemetry and the log)."""

    CONNECTING = "connecting"
    WAITING = "waiting"
    READY = "ready"
    ARMING = "arming"
    TAKEOFF = "takeoff"
    EXPLORE = "explore"
    RETURN = "return"
    LAND = "land"
    LANDED = "landed"
    HOLD = "hold"
    PAUSED = "paused"
    FAILSAFE_LAND = "failsafe_land"


_FLYING = frozenset({MissionPhase.TAKEOFF, MissionPhase.EXPLORE, MissionPhase.RETURN,
                     MissionPhase.HOLD, MissionPhase.PAUSED})
"""Phases in which the daemon is flying the vehicle (offboard / guided)."""

RESUME_MAX_AGE_S = 120.0
"""A restarted daemon resumes a mission only from a checkpoint at most this old [s, wall]."""

FLIGHT_REPORT_PERIOD_S = 10.0
"""Period [s, wall] of the one-line flight report in the log."""

TIMING_WINDOW_CALLS = 200
"""The ``timing`` of the ``health`` telemetry and the flight report give the percentiles of
each guidance stage's last this many calls (:mod:`tacflight.timing`; about 20 s of MPC
solves), and the guidance holds no more than twice as many (its memory stays bounded over a
long flight); counts and totals are of the whole flight."""

SLOW_TICK_LOG_INTERVAL_S = 1.0
"""At most one slow-tick warning (``service.slow_tick_s``) per this many wall seconds."""

KEYFRAME_PERIOD_S = 5.0
"""Period [s, wall] of the whole-map keyframes in the ``map`` telemetry."""

_MAPPING = _FLYING | {MissionPhase.ARMING, MissionPhase.LAND, MissionPhase.FAILSAFE_LAND}
"""Phases in which depth frames go into the map."""

COMMANDS = frozenset({"start", "pause", "resume", "return", "land"})
"""Mission commands the ground station may send."""


@dataclass
class DaemonCounters:
    """Health counters (the ``health`` telemetry)."""

    setpoints_sent: int = 0
    setpoint_late: int = 0
    max_setpoint_gap_s: float = 0.0
    frames_taken: int = 0
    frames_integrated: int = 0
    frames_unpaired: int = 0
    frames_bad: int = 0
    guidance_steps: int = 0
    guidance_errors: int = 0
    max_guidance_tick_s: float = 0.0
    slow_ticks: int = 0
    failsafes: int = 0
    resumes: int = 0
    mode_reentries: int = 0
    checkpoints: int = 0
    checkpoint_errors: int = 0
    map_file_errors: int = 0
    commands: int = 0
    commands_rejected: int = 0

    def as_dict(self) -> dict[str, Any]:
        """The counters as a plain dict."""
        return asdict(self)


@dataclass
class _Plan:
    """What the guidance last produced: setpoints by time, and when."""

    setpoints: list[Setpoint]
    computed_at_s: float
    phase: Phase


class FlightDaemon:
    """The daemon (module docstring). ``config``: everything it needs. ``link`` /
    ``zenoh_session``: injected instead of opened from the config (tests)."""

    def __init__(self, config: DaemonConfig, *, link: Any = None, zenoh_session: Any = None,
                 notifier: SystemdNotifier | None = None) -> None:
        self.config = config
        self.sp = config.service
        self.phase = MissionPhase.CONNECTING
        self.counters = DaemonCounters()
        self.guidance: Guidance | None = None
        self.home_enu_m: np.ndarray | None = None
        self.failsafe_reason = ""
        self.notifier = notifier if notifier is not None else SystemdNotifier()
        self._link = link
        self._session = zenoh_session
        self._own_session = zenoh_session is None
        self._worker = SerialWorker("guidance")
        self._plan: _Plan | None = None
        self._hold: Braking | None = None
        self._release_after: float | None = None
        self._plan_epoch = -math.inf
        self._stop = asyncio.Event()
        self._commands: asyncio.Queue[str] = asyncio.Queue()
        self._pending_frame: Any = None
        self._depth_rx = 0
        self._depth_rx_wall = -math.inf
        self._last_setpoint_wall = 0.0
        self._infeasible_seen = 0
        self._infeasible_run = 0
        self._slow_logged_wall = -math.inf
        self._slow_unlogged = 0
        self._link_lost_at: float | None = None
        self._last_link_loss_wall = -math.inf
        self._requested_mode_wall = -math.inf
        self._published_state: np.ndarray | None = None
        self._keyframe_due = True
        self._ckpt_seq = 0
        self._telemetry: Any = None
        self._depth: Any = None
        self._cmd_sub: Any = None
        self._liveliness: Any = None
        self._t_local0 = time.monotonic()
        self.done = asyncio.Event()
        """Set when a mission has landed (``service.exit_when_done`` then stops the daemon)."""

    # ----------------------------------------------------------------------------------------
    # Clock
    # ----------------------------------------------------------------------------------------

    def now_s(self) -> float:
        """The current time on the vehicle's clock [s] (TIMESYNC estimate; before the first
        sync, the local monotonic clock scaled by ``service.time_scale``)."""
        t = self.link.vehicle_time_s() if self._link is not None else None
        if t is None:
            return (time.monotonic() - self._t_local0) * self.sp.time_scale
        return float(t)

    async def sleep(self, vehicle_s: float) -> None:
        """Sleep ``vehicle_s`` seconds of vehicle time."""
        await asyncio.sleep(max(0.0, vehicle_s) / self.sp.time_scale)

    @property
    def link(self) -> Any:
        """The :class:`~tacflight.service.mavlink.VehicleLink`."""
        return self._link

    # ----------------------------------------------------------------------------------------
    # Life cycle
    # ----------------------------------------------------------------------------------------

    def request_stop(self) -> None:
        """Begin a graceful shutdown (what SIGTERM does)."""
        self._stop.set()

    async def run(self, *, install_signals: bool = True) -> int:
        """Run until stopped (SIGTERM / SIGINT / :meth:`request_stop`, or a landed mission
        with ``service.exit_when_done``). Returns the exit status."""
        loop = asyncio.get_running_loop()
        if install_signals:
            for sig in (signal.SIGTERM, signal.SIGINT):
                with contextlib.suppress(NotImplementedError, RuntimeError):
                    loop.add_signal_handler(sig, self._on_signal, sig)
        await self._open()
        self.notifier.ready(f"{self.phase.value}; waiting for the vehicle at "
                            f"{self.config.mavlink.url}")
        log.info("tacflight daemon up: vehicle %s, MAVLink %s, config %s", self.sp.vehicle_id,
                 self.config.mavlink.url, self.config.source or "(defaults)")
        tasks = [
            asyncio.create_task(self._mission_task(), name="mission"),
            asyncio.create_task(self._setpoint_task(), name="setpoints"),
            asyncio.create_task(self._guidance_task(), name="guidance"),
            asyncio.create_task(self._telemetry_task(), name="telemetry"),
            asyncio.create_task(self._checkpoint_task(), name="checkpoints"),
            asyncio.create_task(self._watchdog_task(), name="watchdog"),
        ]
        status = 0
        stop_wait = asyncio.create_task(self._stop.wait())
        try:
            waiting: set[asyncio.Task[Any]] = {stop_wait, *tasks}
            while not self._stop.is_set():
                done, waiting = await asyncio.wait(waiting, return_when=asyncio.FIRST_COMPLETED)
                failed = [t for t in done if t is not stop_wait and not t.cancelled()
                          and t.exception() is not None]
                for task in failed:
                    log.error("task %s failed", task.get_name(), exc_info=task.exception())
                if failed:
                    status = 1
                    break
                # A task that ends normally (the watchdog outside systemd) is simply done.
        finally:
            await self._shutdown(tasks, stop_wait)
        return status

    def _on_signal(self, sig: int) -> None:
        log.info("%s: shutting down", signal.Signals(sig).name)
        self._stop.set()

    async def _open(self) -> None:
        if self._link is None:
            from tacflight.service.mavlink import VehicleLink

            mp = self.config.mavlink
            self._link = VehicleLink(mp.url, system_id=mp.system_id,
                                     component_id=mp.component_id,
                                     signing_key=mp.signing_key(),
                                     time_scale=self.sp.time_scale)
        await self._link.open()
        from tacflight.service import zenoh_io

        if self._session is None:
            self._session = zenoh_io.open_session(self.config.zenoh)
        vid = self.sp.vehicle_id
        self._telemetry = zenoh_io.TelemetryPublisher(self._session, vid)
        self._depth = zenoh_io.DepthSubscriber(self._session, self.config.zenoh.depth_key)
        self._cmd_sub = zenoh_io.CommandSubscriber(self._session, vid, self._on_command)
        try:
            self._liveliness = zenoh_io.declare_alive_token(self._session, vid)
        except Exception:  # presence is a convenience; telemetry works without it
            log.warning("cannot declare the liveliness token", exc_info=True)

    async def _shutdown(self, tasks: list[asyncio.Task[Any]], stop_wait: asyncio.Task[Any]
                        ) -> None:
        self.notifier.stopping()
        deadline = self.sp.shutdown_deadline_s
        stop_wait.cancel()
        flying = self.phase in _FLYING
        # The last checkpoint and a hold on the flight controller, within the deadline.
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self._write_checkpoint(), timeout=deadline / 2)
        if flying and self._link is not None and self._link.connected:
            log.info("asking the vehicle to hold before exiting")
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._link.set_mode("hold"), timeout=deadline / 2)
        for task in tasks:
            task.cancel()
        _, pending = await asyncio.wait(tasks, timeout=deadline)
        if pending:
            log.warning("%d tasks did not stop within %.1f s", len(pending), deadline)
        self._worker.stop(0.5)
        if self._telemetry is not None:  # the ground station sees how it ended
            with contextlib.suppress(Exception):
                self._telemetry.publish_phase(self.phase.value, "daemon stopped")
        for closer in (self._cmd_sub, self._depth, self._telemetry, self._liveliness):
            with contextlib.suppress(Exception):
                if closer is not None:
                    (getattr(closer, "close", None) or closer.undeclare)()
        if self._own_session and self._session is not None:
            with contextlib.suppress(Exception):
                self._session.close()
        with contextlib.suppress(Exception):
            await self._link.close()
        self.notifier.close()
        log.info("tacflight daemon stopped (phase %s)", self.phase.value)

    # ----------------------------------------------------------------------------------------
    # Mission state machine
    # ----------------------------------------------------------------------------------------

    def _set_phase(self, phase: MissionPhase, why: str = "") -> None:
        if phase is self.phase:
            return
        log.info("mission: %s -> %s%s", self.phase.value, phase.value, f" ({why})" if why else "")
        self.phase = phase
        self.notifier.status(f"{phase.value}{': ' + why if why else ''}")

    def _on_command(self, command: str) -> None:
        if command not in COMMANDS:
            self.counters.commands_rejected += 1
            log.warning("ignored unknown command %r", command)
            return
        self.counters.commands += 1
        log.info("command from the ground station: %s", command)
        self._commands.put_nowait(command)

    def _drain_commands(self) -> list[str]:
        out = []
        while not self._commands.empty():
            out.append(self._commands.get_nowait())
        return out

    async def _mission_task(self) -> None:
        link = self._link
        while not (link.connected and link.autopilot):
            await asyncio.sleep(0.05)
        # A mission is asked for by auto_start (the first one: not after a resumed one) or
        # by a start command, and stays asked for until one has flown: an arming that fails
        # (refused, or its COMMAND_ACK lost on a lossy link) is tried again after 5 s
        # without another start command, unless a pause or land command withdraws it.
        wanted = self.sp.auto_start
        if self.sp.resume and await self._try_resume():
            wanted = False
            await self._fly_until_landed()
            await self._write_map_file()
            self.done.set()
            if self.sp.exit_when_done:
                self._stop.set()
                return
        while True:
            await self._wait_healthy()
            if not wanted:
                self._set_phase(MissionPhase.READY, "waiting for a start command")
                while "start" not in self._drain_commands():
                    await asyncio.sleep(0.1)
                wanted = True
            if not await self._arm_and_take_off():
                if await self._withdrawn_within(5.0):
                    log.info("arming not tried again: the ground station withdrew the start")
                    wanted = False
                continue
            wanted = False  # after a mission, the next one waits for "start"
            await self._fly_until_landed()
            await self._write_map_file()
            self.done.set()
            if self.sp.exit_when_done:
                self._stop.set()
                return

    async def _withdrawn_within(self, vehicle_s: float) -> bool:
        """Wait ``vehicle_s`` seconds of vehicle time; ``True`` at once if a pause or land
        command comes meanwhile (other commands are dropped, as while waiting to fly)."""
        t_end = time.monotonic() + max(0.0, vehicle_s) / self.sp.time_scale
        while time.monotonic() < t_end:
            if {"pause", "land"} & set(self._drain_commands()):
                return True
            await asyncio.sleep(0.05)
        return False

    def _healthy_now(self) -> list[str]:
        """What keeps the vehicle from flying a mission now (empty: nothing)."""
        link = self._link
        missing = []
        if not link.connected:
            missing.append("link")
        elif not link.ready_to_arm:
            missing.append("vehicle not ready to arm")
        if link.state() is None:
            missing.append("pose")
        if self._depth_age_s() > self.sp.depth_timeout_s:
            missing.append("depth frames")
        return missing

    async def _wait_healthy(self) -> None:
        self._set_phase(MissionPhase.WAITING, "for a healthy vehicle and depth frames")
        last_log = time.monotonic()
        while True:
            missing = self._healthy_now()
            if not missing:
                return
            if time.monotonic() - last_log > 5.0:
                last_log = time.monotonic()
                log.info("waiting for: %s", ", ".join(missing))
            self._drain_commands()
            await asyncio.sleep(0.1)

    def _new_guidance(self, home: np.ndarray) -> Guidance:
        sp = self.sp
        return Guidance(self.config.core, (sp.map_min_m, sp.map_max_m), home,
                        timing_keep=TIMING_WINDOW_CALLS)

    async def _arm_and_take_off(self) -> bool:
        link = self._link
        state = link.state()
        if state is None:
            return False
        self.home_enu_m = np.asarray(state.position_enu_m, float) + np.array(
            [0.0, 0.0, self.sp.takeoff_altitude_m])
        self.guidance = await self._worker.submit(self._new_guidance, self.home_enu_m)
        self._plan = None
        self._hold_here()
        self._set_phase(MissionPhase.ARMING, f"{link.autopilot}, home {self.home_enu_m.round(2)}")
        await self.sleep(0.5)  # PX4 wants a setpoint stream before OFFBOARD
        if link.autopilot == "ardupilot":
            ok = (await link.set_mode("guided") and await link.arm()
                  and await link.takeoff(self.sp.takeoff_altitude_m))
            if ok:
                t0 = self.now_s()
                while self.now_s() - t0 < self.sp.takeoff_timeout_s:
                    s = link.state()
                    if s is not None and s.position_enu_m[2] > self.home_enu_m[2] - 0.3:
                        break
                    await asyncio.sleep(0.05)
                else:
                    log.error("take-off did not reach %.1f m in %.0f s: landing",
                              self.sp.takeoff_altitude_m, self.sp.takeoff_timeout_s)
                    await link.land()
                    return False
        else:
            ok = await link.set_mode("offboard") and await link.arm()
        if not ok:
            log.error("arming failed (%s): retrying after 5 s", link.autopilot)
            with contextlib.suppress(Exception):
                await link.disarm()
            self._set_phase(MissionPhase.WAITING, "arming failed")
            return False
        self._requested_mode_wall = time.monotonic()
        self._release_hold_on_plan()
        self._set_phase(MissionPhase.TAKEOFF, "armed")
        return True

    def _our_mode(self) -> str:
        return "guided" if self._link.autopilot == "ardupilot" else "offboard"

    def _mode_name(self) -> str:
        hb = self._link.heartbeat
        return str(hb.mode).lower() if hb is not None else ""

    def _in_our_mode(self) -> bool:
        """Whether the vehicle flies our setpoints (PX4 OFFBOARD / ArduPilot GUIDED)."""
        hb = self._link.heartbeat
        return bool(hb is not None and hb.external_control)

    def _armed(self) -> bool:
        hb = self._link.heartbeat
        return bool(hb is not None and hb.armed)

    async def _try_resume(self) -> bool:
        """After a restart with the vehicle armed in the air: resume from the checkpoint."""
        path = checkpoint_path(self.sp.checkpoint_dir, self.sp.vehicle_id)
        if not path.exists():
            return False
        t0 = time.monotonic()
        while self._link.state() is None and time.monotonic() - t0 < 5.0:
            await asyncio.sleep(0.05)
        state = self._link.state()
        if state is None or not self._armed():
            log.info("checkpoint %s found, but the vehicle is not flying: a new mission", path)
            return False
        try:
            ckpt = load_checkpoint(path)
        except (ValueError, OSError) as exc:
            log.error("cannot resume: %s", exc)
            return False
        guidance = await self._worker.submit(self._new_guidance,
                                             np.asarray(ckpt.mission.home_enu_m, float))
        lo, hi = guidance.map.params.bounds_min_m, guidance.map.params.bounds_max_m
        assert lo is not None and hi is not None  # a VoxelMap is built with both
        if (ckpt.state.shape != guidance.map.shape
                or not np.allclose(ckpt.bounds_min_m, lo) or not np.allclose(ckpt.bounds_max_m, hi)
                or abs(ckpt.voxel_size_m - guidance.map.voxel_size_m) > 1e-9):
            log.error("cannot resume: checkpoint %s is of another map volume", path)
            return False
        try:
            phase = Phase(ckpt.mission.phase)
        except ValueError:
            phase = Phase.EXPLORE
        age = time.time() - ckpt.mission.written_unix_s
        if phase is Phase.DONE or ckpt.mission.mission not in {p.value for p in _FLYING}:
            log.info("checkpoint %s is of a finished mission: not resuming", path)
            return False
        if not 0.0 <= age <= RESUME_MAX_AGE_S:
            # The vehicle flies, but not (recently) under us: a pilot's flight is not ours
            # to take over.
            log.warning("checkpoint %s is %.0f s old (> %.0f s): not taking over a vehicle "
                        "that flies without us", path, age, RESUME_MAX_AGE_S)
            return False
        await self._worker.submit(guidance.restore, ckpt.state, phase, ckpt.mission.events)
        self.guidance = guidance
        self.home_enu_m = np.asarray(ckpt.mission.home_enu_m, float)
        self._ckpt_seq = ckpt.mission.sequence
        n_explored = int(np.count_nonzero(ckpt.state))
        log.info("resuming from checkpoint %d (%d voxels explored, phase %s)",
                 ckpt.mission.sequence, n_explored, phase.value)
        self.counters.resumes += 1
        self._hold_here()
        if not await self._link.set_mode(self._our_mode()):
            log.error("cannot take the vehicle back into %s: holding", self._our_mode())
        self._requested_mode_wall = time.monotonic()
        self._release_hold_on_plan()
        self._set_phase(MissionPhase.EXPLORE if phase is not Phase.RETURN else MissionPhase.RETURN,
                        "resumed from checkpoint")
        return True

    def _depth_age_s(self) -> float:
        """Time since the last good depth frame arrived [s, vehicle clock], whether or not
        the guidance has taken it yet (a busy planner is not a dead camera)."""
        depth = self._depth
        if depth is not None:
            rx = depth.stats.received - depth.stats.bad
            if rx != self._depth_rx:
                self._depth_rx = rx
                self._depth_rx_wall = time.monotonic()
        return (time.monotonic() - self._depth_rx_wall) * self.sp.time_scale

    def _release_hold_on_plan(self) -> None:
        """Keep holding until the guidance has produced a plan from now on, then fly it (so
        the setpoint stream never has a gap while the planner starts)."""
        self._release_after = self.now_s()
        self._plan_epoch = self._release_after

    def _plan_age_s(self) -> float:
        """How long the guidance has gone without producing a plan [s, vehicle clock]."""
        plan = self._plan
        last = max(plan.computed_at_s if plan is not None else -math.inf, self._plan_epoch)
        return self.now_s() - last

    def _hold_here(self, state: VehicleState | None = None) -> None:
        """Brake from the current (or last known) state and hold where that stops the vehicle
        (:class:`~tacflight.guidance.Braking` at ``trajectory.max_accel_m_s2``)."""
        state = state if state is not None else self._link.state()
        decel = self.config.core.trajectory.max_accel_m_s2
        if state is not None:
            self._hold = Braking(state.time_s, np.asarray(state.position_enu_m, float).copy(),
                                 np.asarray(state.vel_enu_m_s, float).copy(), decel,
                                 state.euler_rad()[2])
        elif self._hold is None and self._plan is not None and self._plan.setpoints:
            last = self._plan.setpoints[-1]
            self._hold = Braking(last.time_s, np.asarray(last.position_enu_m, float).copy(),
                                 np.zeros(3), decel, float(last.yaw_rad))

    def hold_position(self) -> np.ndarray | None:
        """Where the current hold stops the vehicle (3,) [m, ENU], ``None`` when not holding."""
        return None if self._hold is None else self._hold.stop_position_enu_m.copy()

    def _braking_output(self, brake: Braking, t: float) -> tuple[str, Any]:
        if brake.braking_at(t):
            return "setpoint", brake.at(t, self.config.core)
        return "hold", (brake.stop_position_enu_m, brake.yaw_rad)

    def _failsafe_reasons(self) -> list[str]:
        link = self._link
        reasons = []
        if not link.connected:
            reasons.append("link lost")
        if link.state() is None:
            reasons.append("stale pose")
        if self._depth_age_s() > self.sp.depth_timeout_s:
            reasons.append("stale depth")
        if self._plan_age_s() > self.sp.planner_timeout_s:
            reasons.append("planner not answering")
        elif self._infeasible_run >= self.sp.planner_failures_to_hold:
            reasons.append("planner failing")
        return reasons

    async def _fly_until_landed(self) -> None:
        """Explore, return, land; with the failsafes and commands (module docstring)."""
        link = self._link
        hold_t0: float | None = None
        paused = False
        next_report = time.monotonic()
        while True:
            await asyncio.sleep(0.05)
            g = self.guidance
            if g is None:
                return
            if time.monotonic() >= next_report:
                next_report = time.monotonic() + FLIGHT_REPORT_PERIOD_S
                self._log_flight(g)
            for command in self._drain_commands():
                if command == "pause" and not paused:
                    paused = True
                    self._release_after = None
                    self._hold_here()
                    self._set_phase(MissionPhase.PAUSED, "pause command")
                elif command in ("resume", "start") and paused:
                    paused = False
                    await self._reenter(g, "resume command")
                elif command == "return":
                    g.return_home()
                    if paused:
                        paused = False
                        await self._reenter(g, "return command")
                elif command == "land":
                    await self._land(MissionPhase.LAND, "land command")
                    return
            mode = self._mode_name()
            if not link.connected:
                if self._link_lost_at is None:
                    self._link_lost_at = time.monotonic()
                    log.warning("link to the vehicle lost")
            elif self._link_lost_at is not None:
                log.info("link back after %.1f s", time.monotonic() - self._link_lost_at)
                self._link_lost_at = None
                self._last_link_loss_wall = time.monotonic()
            if link.connected and mode and not self._in_our_mode():
                if "land" in mode and not self._armed():
                    self._set_phase(MissionPhase.LANDED, f"the vehicle landed in {mode}")
                    return
                if not self._armed():
                    self._set_phase(MissionPhase.LANDED, "the vehicle disarmed")
                    return
                if "land" in mode or "rtl" in mode:
                    log.warning("the flight controller switched to %s: following it", mode)
                    await self._wait_landed(MissionPhase.FAILSAFE_LAND, f"vehicle in {mode}")
                    return
                recently_lost = (time.monotonic() - self._last_link_loss_wall
                                 < 10.0 / self.sp.time_scale + 10.0)
                ours = time.monotonic() - self._requested_mode_wall < 3.0
                if not paused and not ours and not recently_lost and hold_t0 is None:
                    paused = True
                    self._release_after = None
                    self._hold_here()
                    self._set_phase(MissionPhase.PAUSED,
                                    f"pilot took over in {mode}; send resume to continue")
                elif not paused and time.monotonic() - self._requested_mode_wall > 2.0:
                    self.counters.mode_reentries += 1
                    self._requested_mode_wall = time.monotonic()
                    log.info("taking the vehicle back from %s into %s", mode, self._our_mode())
                    await link.set_mode(self._our_mode())
            if paused:
                continue
            reasons = self._failsafe_reasons()
            if reasons:
                if hold_t0 is None:
                    hold_t0 = self.now_s()
                    self.counters.failsafes += 1
                    self.failsafe_reason = ", ".join(reasons)
                    self._release_after = None
                    self._hold_here()
                    log.warning("failsafe: %s: holding", self.failsafe_reason)
                    self._set_phase(MissionPhase.HOLD, self.failsafe_reason)
                elif ", ".join(reasons) != self.failsafe_reason:
                    self.failsafe_reason = ", ".join(reasons)
                    log.warning("failsafe: now %s", self.failsafe_reason)
                    self.notifier.status(f"hold: {self.failsafe_reason}")
                if self.now_s() - hold_t0 > self.sp.failsafe_land_after_s and link.connected:
                    log.error("failsafe hold for %.0f s (%s): landing",
                              self.now_s() - hold_t0, ", ".join(reasons))
                    await self._land(MissionPhase.FAILSAFE_LAND, ", ".join(reasons))
                    return
                continue
            if hold_t0 is not None:
                log.info("inputs back after %.1f s (%s): resuming", self.now_s() - hold_t0,
                         self.failsafe_reason)
                hold_t0 = None
                self.failsafe_reason = ""
                await self._reenter(g, "inputs back")
                continue
            plan = self._plan
            gphase = plan.phase if plan is not None else g.phase
            if gphase in (Phase.LAND, Phase.DONE):
                await self._land(MissionPhase.LAND, "home reached")
                return
            want = {Phase.TAKEOFF: MissionPhase.TAKEOFF, Phase.EXPLORE: MissionPhase.EXPLORE,
                    Phase.RETURN: MissionPhase.RETURN, Phase.HOLD: self.phase}.get(gphase)
            if want is not None and want not in (MissionPhase.HOLD, MissionPhase.PAUSED):
                self._set_phase(want)
            elif want is MissionPhase.HOLD:
                self._set_phase(MissionPhase.EXPLORE)

    def _log_flight(self, g: Guidance) -> None:
        """One INFO line of where the flight stands (position, what is sent, the plan)."""
        state = self._link.state()
        what = self.current_setpoint(self.now_s())
        if what is None:
            sent = "-"
        else:
            target = what[1][0] if what[0] == "hold" else what[1].position_enu_m
            sent = f"{what[0]} {np.round(target, 2)}"
        end = None if g.path is None else np.round(g.path.points_enu_m[-1], 2)
        timing = g.times.summary(last=TIMING_WINDOW_CALLS)
        p99 = ", ".join(f"{name} {timing[name]['p99_ms']:.0f}" for name in ("mpc", "map", "replan")
                        if name in timing) or "-"
        log.info("flight t=%.1f s: %s, guidance %s, pos %s, sending %s, goal %s, path end %s, "
                 "plan age %.1f s, p99 [ms] %s", self.now_s(), self.phase.value, g.phase.value,
                 None if state is None else np.round(state.position_enu_m, 2), sent,
                 None if g.goal_enu_m is None else np.round(g.goal_enu_m, 2), end,
                 self._plan_age_s(), p99)

    async def _reenter(self, g: Guidance, why: str) -> None:
        """Back to guidance control after a hold or pause: replan from where we are, holding
        until the new plan is there."""
        self._hold_here()
        await self._worker.submit(g.resume_from_hold)
        if self._mode_name() and not self._in_our_mode():
            self._requested_mode_wall = time.monotonic()
            await self._link.set_mode(self._our_mode())
        self._requested_mode_wall = time.monotonic()
        self._release_hold_on_plan()
        self.counters.resumes += 1
        self._set_phase(MissionPhase.EXPLORE if g.phase is not Phase.RETURN
                        else MissionPhase.RETURN, why)

    async def _land(self, phase: MissionPhase, why: str) -> None:
        self._hold_here()
        self._set_phase(phase, why)
        for _ in range(3):
            if await self._link.land():
                break
        await self._wait_landed(phase, why)

    async def _wait_landed(self, phase: MissionPhase, why: str) -> None:
        self._set_phase(phase, why)
        self._hold = None
        self._plan = None
        t0 = time.monotonic()
        while self._armed() or not self._link.connected:
            if time.monotonic() - t0 > 120.0 / self.sp.time_scale + 30.0:
                log.error("the vehicle has not disarmed after landing; giving up waiting")
                break
            await asyncio.sleep(0.1)
        await self._write_checkpoint()
        self._set_phase(MissionPhase.LANDED, "disarmed")

    # ----------------------------------------------------------------------------------------
    # Setpoints (never wait for the planner)
    # ----------------------------------------------------------------------------------------

    def current_setpoint(self, t: float) -> tuple[str, Any] | None:
        """What to send at vehicle time ``t``: ``("hold", (position, yaw))``, ``("setpoint",
        Setpoint)`` or ``None`` (nothing: not flying)."""
        if self._hold is not None:
            return self._braking_output(self._hold, t)
        if self.phase not in (MissionPhase.TAKEOFF, MissionPhase.EXPLORE, MissionPhase.RETURN):
            return None
        plan = self._plan
        if plan is None or not plan.setpoints:
            return None
        sps = plan.setpoints
        if t > sps[-1].time_s + 1.0 / self.sp.guidance_rate_hz:
            last = sps[-1]  # the plan ran out: brake from where it ended
            return self._braking_output(Braking(
                last.time_s, np.asarray(last.position_enu_m, float),
                np.asarray(last.vel_enu_m_s, float),
                self.config.core.trajectory.max_accel_m_s2, float(last.yaw_rad)), t)
        k = 0
        for i, sp in enumerate(sps):
            if sp.time_s <= t + 1e-9:
                k = i
            else:
                break
        return "setpoint", sps[k]

    async def _setpoint_task(self) -> None:
        period_wall = 1.0 / (self.sp.setpoint_rate_hz * self.sp.time_scale)
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        last = None
        while True:
            next_t += period_wall
            delay = next_t - loop.time()
            if delay < -period_wall:  # fell behind (a stalled loop): do not burst
                self.counters.setpoint_late += 1
                next_t = loop.time()
                delay = 0.0
            await asyncio.sleep(max(0.0, delay))
            now = loop.time()
            if last is not None:
                self.counters.max_setpoint_gap_s = max(self.counters.max_setpoint_gap_s,
                                                       (now - last) * self.sp.time_scale)
            last = now
            self._last_setpoint_wall = time.monotonic()
            link = self._link
            if link is None or not link.connected:
                continue
            what = self.current_setpoint(self.now_s())
            if what is None:
                continue
            kind, value = what
            try:
                if kind == "hold":
                    link.send_hold(value[0], value[1])
                else:
                    link.send_setpoint(value)
                self.counters.setpoints_sent += 1
            except Exception:  # a bad setpoint must not stop the stream
                log.exception("cannot send a setpoint")

    # ----------------------------------------------------------------------------------------
    # Guidance (on the worker thread)
    # ----------------------------------------------------------------------------------------

    def _camera_pose(self, msg: Any) -> Pose | None:
        body = self._link.pose_at(msg.stamp_s)
        if body is None:
            return None
        r = quat_to_matrix(body.quat_wxyz)
        pos = np.asarray(body.position_enu_m, float) + r @ np.asarray(
            msg.camera_to_body_translation_m, float)
        quat = quat_multiply(np.asarray(body.quat_wxyz, float),
                             np.asarray(msg.camera_to_body_quat_wxyz, float))
        return Pose(position_enu_m=pos, quat_wxyz=quat / np.linalg.norm(quat))

    def _next_frame(self, msg: Any = None) -> tuple[Any, Pose] | None:
        """The depth frame ``msg`` (or one that waited) with its camera pose, or ``None``. A
        frame newer than the newest vehicle state waits a tick for it; one too old to pair
        is dropped and counted."""
        if msg is not None:
            self.counters.frames_taken += 1
            if self._pending_frame is not None:
                self.counters.frames_unpaired += 1
            self._pending_frame = msg
        msg = self._pending_frame
        if msg is None:
            return None
        pose = self._camera_pose(msg)
        if pose is None:
            state = self._link.state()
            if state is not None and msg.stamp_s > state.time_s and \
                    msg.stamp_s - state.time_s < 0.5:
                return None  # wait for the state at its capture time
            self._pending_frame = None
            self.counters.frames_unpaired += 1
            return None
        self._pending_frame = None
        try:
            frame = msg.to_depth_frame(self.config.core.camera.rate_hz)
        except ValueError as exc:
            self.counters.frames_bad += 1
            log.warning("depth frame %d dropped: %s", msg.sequence, exc)
            return None
        return frame, pose

    def _guidance_tick(self, g: Guidance, t: float, state: VehicleState | None,
                       frame: tuple[Any, Pose] | None, step: bool) -> _Plan | None:
        watch = self.sp.slow_tick_s > 0.0
        before = (g.times.totals(), g.counters.as_dict()) if watch else None
        wall0 = time.perf_counter()
        try:
            return self._guidance_tick_inner(g, t, state, frame, step)
        finally:
            spent = time.perf_counter() - wall0
            self.counters.max_guidance_tick_s = max(self.counters.max_guidance_tick_s, spent)
            if before is not None and spent * self.sp.time_scale > self.sp.slow_tick_s:
                self._report_slow_tick(g, spent, *before)

    def _report_slow_tick(self, g: Guidance, spent: float, times_before: dict[str, float],
                          counters_before: dict[str, int]) -> None:
        """Count a tick slower than ``service.slow_tick_s`` and log what it spent its time on
        (at most one line per ``SLOW_TICK_LOG_INTERVAL_S``; the others are counted in it)."""
        self.counters.slow_ticks += 1
        now = time.monotonic()
        if now - self._slow_logged_wall < SLOW_TICK_LOG_INTERVAL_S:
            self._slow_unlogged += 1
            return
        since = (f" ({self._slow_unlogged} more since the last of these lines)"
                 if self._slow_unlogged else "")
        self._slow_logged_wall, self._slow_unlogged = now, 0
        log.warning("slow guidance tick: %.2f s of wall time (service.slow_tick_s %g s, "
                    "time_scale %g): %s%s", spent, self.sp.slow_tick_s, self.sp.time_scale,
                    describe_spent(spent, times_before, g.times.totals(), TOP_STAGES,
                                   counters_before, g.counters.as_dict()), since)

    def _guidance_tick_inner(self, g: Guidance, t: float, state: VehicleState | None,
                             frame: tuple[Any, Pose] | None, step: bool) -> _Plan | None:
        if frame is not None:
            before = g.counters.frames
            g.on_depth(*frame)
            if g.counters.frames > before:
                self.counters.frames_integrated += 1
            else:
                self.counters.frames_bad += 1
        if not step or state is None:
            return None
        sp = g.step(t, state)
        planned = g.planned_setpoints()
        planned = [s for s in planned if s.time_s >= sp.time_s - 1e-9] or [sp]
        infeasible = g.counters.mpc_infeasible
        if infeasible > self._infeasible_seen:
            self._infeasible_run += infeasible - self._infeasible_seen
        elif g.counters.mpc_solves:
            self._infeasible_run = 0
        self._infeasible_seen = infeasible
        return _Plan(planned, t, g.phase)

    async def _guidance_task(self) -> None:
        """Integrate every depth frame as it arrives (when the worker is free: latest wins)
        and step the guidance at ``service.guidance_rate_hz``."""
        loop = asyncio.get_running_loop()
        period_wall = 1.0 / (self.sp.guidance_rate_hz * self.sp.time_scale)
        next_step = loop.time()
        while True:
            timeout = max(0.0, next_step - loop.time())
            msg = await self._depth.wait(timeout) if self._depth is not None else None
            if self._depth is None:
                await asyncio.sleep(timeout)
            now = loop.time()
            step_due = now >= next_step - 1e-4
            if step_due:
                next_step = max(next_step + period_wall, now)  # late: no burst of steps
            g = self.guidance
            # Frames are mapped from arming to touchdown (the descent sees the floor).
            if g is None or self.phase not in _MAPPING:
                if msg is not None:  # before the mission frames only prove the camera works
                    self.counters.frames_taken += 1
                continue
            frame = self._next_frame(msg)
            state = self._link.state()
            # The guidance also steps while a failsafe holds (its output unused): that is how
            # the daemon learns the planner is back. Not while paused (the pilot flies).
            step = step_due and self.phase in (MissionPhase.TAKEOFF, MissionPhase.EXPLORE,
                                               MissionPhase.RETURN, MissionPhase.HOLD)
            if frame is None and not step:
                continue
            try:
                plan = await self._worker.submit(self._guidance_tick, g, self.now_s(), state,
                                                 frame, step)
            except Exception:
                self.counters.guidance_errors += 1
                log.exception("guidance step failed")
                continue
            if plan is not None and self.guidance is g:
                self.counters.guidance_steps += 1
                self._plan = plan
                release = self._release_after
                if release is not None and plan.computed_at_s >= release:
                    self._release_after = None
                    self._hold = None

    # ----------------------------------------------------------------------------------------
    # Telemetry
    # ----------------------------------------------------------------------------------------

    def _telemetry_snapshot(self, g: Guidance | None) -> dict[str, Any]:
        """Read the guidance's state on the worker thread (consistent, no races)."""
        out: dict[str, Any] = {}
        if g is None:
            return out
        vmap = g.map
        state = vmap.state
        explored = int(np.count_nonzero(state))
        out["coverage"] = {
            "explored_voxels": explored,
            "occupied_voxels": int(np.count_nonzero(state == OCCUPIED)),
            "map_voxels": int(state.size),
            "fraction": explored / max(1, state.size),
            "explored_volume_m3": explored * vmap.voxel_size_m ** 3,
        }
        out["goal"] = (None if g.goal_enu_m is None
                       else [float(v) for v in g.goal_enu_m])
        out["path"] = (None if g.path is None
                       else np.asarray(g.path.points_enu_m, float).round(3).tolist())
        sps = g.planned_setpoints()
        out["trajectory"] = [[round(float(v), 3) for v in s.position_enu_m] for s in sps[::5]]
        flat = state.reshape(-1)
        if self._published_state is None or self._published_state.shape != flat.shape:
            self._published_state = np.zeros_like(flat)
            self._keyframe_due = True
        if self._keyframe_due:
            # Every few seconds the whole map, so that a ground station joining late (or one
            # that lost an update) converges.
            self._keyframe_due = False
            self._published_state[:] = flat
            out["keyframe"] = (state.copy(), vmap.grid)
        else:
            changed = np.flatnonzero(flat != self._published_state)
            if changed.size:
                self._published_state[changed] = flat[changed]
                out["map"] = (changed.astype(np.int64), flat[changed].copy(), vmap.grid)
        out["guidance_phase"] = g.phase.value
        out["guidance_counters"] = g.counters.as_dict()
        return out

    async def _telemetry_task(self) -> None:
        period = 1.0 / self.sp.telemetry_rate_hz
        n = 0
        while True:
            await asyncio.sleep(0.5 * period / self.sp.time_scale)
            n += 1
            tel = self._telemetry
            if tel is None:
                continue
            state = self._link.state() if self._link is not None else None
            try:
                if state is not None:
                    tel.publish_state(state)
                if n % 2:
                    continue
                tel.publish_phase(self.phase.value, self.failsafe_reason or None,
                                  time_s=self.now_s())
                snap = await self._worker.submit(self._telemetry_snapshot, self.guidance)
                if "coverage" in snap:
                    tel.publish_coverage(snap["coverage"])
                    tel.publish_goal(snap["goal"])
                    tel.publish_path(snap["path"])
                    tel.publish_trajectory(snap["trajectory"])
                if "map" in snap:
                    flat, values, grid = snap["map"]
                    tel.publish_map(flat, values, grid, time_s=self.now_s())
                if "keyframe" in snap:
                    tel.publish_map_keyframe(*snap["keyframe"], time_s=self.now_s())
                if n % round(2 * KEYFRAME_PERIOD_S * self.sp.telemetry_rate_hz) == 0:
                    self._keyframe_due = True
                tel.publish_health(self.health())
            except Exception:  # telemetry must never take the daemon down
                log.exception("telemetry publish failed")

    def health(self) -> dict[str, Any]:
        """Every health counter: the daemon's, the link's, the depth input's, the guidance's."""
        out: dict[str, Any] = {"daemon": self.counters.as_dict(), "phase": self.phase.value,
                               "failsafe": self.failsafe_reason}
        for name, obj in (("link", self._link), ("depth", self._depth)):
            stats = getattr(obj, "stats", None) if obj is not None else None
            if stats is not None and hasattr(stats, "as_dict"):
                out[name] = stats.as_dict()
        if self.guidance is not None:
            out["guidance"] = self.guidance.counters.as_dict()
            out["timing"] = self.guidance.times.summary(last=TIMING_WINDOW_CALLS)
        return out

    # ----------------------------------------------------------------------------------------
    # Checkpoints and the watchdog
    # ----------------------------------------------------------------------------------------

    def _checkpoint_snapshot(self, g: Guidance) -> tuple[np.ndarray, Any, Any, float,
                                                         MissionCheckpoint]:
        p = g.map.params
        self._ckpt_seq += 1
        mission = MissionCheckpoint(
            phase=g.phase.value if g.phase is not Phase.HOLD else "explore",
            mission=self.phase.value,
            home_enu_m=tuple(float(v) for v in g.home_enu_m),  # type: ignore[arg-type]
            events=dict(g.events), sequence=self._ckpt_seq, written_unix_s=time.time(),
            counters={k: int(v) for k, v in g.counters.as_dict().items()})
        return (np.array(g.map.state, copy=True), p.bounds_min_m, p.bounds_max_m,
                g.map.voxel_size_m, mission)

    async def _write_checkpoint(self) -> Path | None:
        g = self.guidance
        if g is None:
            return None
        try:
            snap = await self._worker.submit(self._checkpoint_snapshot, g)
            path = checkpoint_path(self.sp.checkpoint_dir, self.sp.vehicle_id)
            await asyncio.to_thread(save_checkpoint, path, *snap)
        except Exception:
            self.counters.checkpoint_errors += 1
            log.exception("checkpoint failed")
            return None
        self.counters.checkpoints += 1
        return path

    async def _write_map_file(self) -> Path | None:
        """Save the map as an OctoMap tree (:func:`~tacflight.service.checkpoint.map_file_path`),
        atomically; a failure is logged and counted (``map_file_errors``), never raised."""
        g = self.guidance
        if g is None:
            return None
        try:
            state, origin, voxel = await self._worker.submit(
                lambda: (np.array(g.map.state, copy=True), g.map.grid.origin.copy(),
                         g.map.voxel_size_m))
            path = map_file_path(self.sp.checkpoint_dir, self.sp.vehicle_id)
            await asyncio.to_thread(lambda: write_atomic(path, encode_bt(state, origin, voxel)))
        except Exception:
            self.counters.map_file_errors += 1
            log.exception("saving the map failed")
            return None
        log.info("map saved for octovis: %s", path)
        return path

    async def _checkpoint_task(self) -> None:
        while True:
            await asyncio.sleep(self.sp.checkpoint_interval_s)
            if self.guidance is not None and self.phase in _FLYING:
                await self._write_checkpoint()

    async def _watchdog_task(self) -> None:
        period = self.notifier.watchdog_period_s
        if period is None:
            return
        while True:
            await asyncio.sleep(period / 2.0)
            if time.monotonic() - self._last_setpoint_wall < max(1.0, period / 2.0):
                self.notifier.watchdog()
            else:
                log.error("setpoint task stalled: not pinging the systemd watchdog")
