"""The SITL's run loop: physics, controller, autopilot, MAVLink and the depth camera in real
time (or sped up), on one asyncio event loop.

One controller step (every 1 / ``controller_rate_hz`` of sim time)::

    autopilot.update(t, state, landed) -> command         (modes, failsafes, auto-disarm)
    tracker.update(t, state, command)  -> rotor thrusts   (PX4-like cascade, ENU)
    quadrotor.advance_to(t + dt)                          (RK4 at the sim rate)
    camera due? render from the camera pose, publish on zenoh
    bridge.publish(telemetry)                             (MAVLink streams due, STATUSTEXTs)

Pacing: the loop wakes every few milliseconds of wall time (``loop.time()``), computes the sim
time the wall clock asks for (elapsed wall time × ``speedup``) and runs controller steps until
it gets there, at most :data:`MAX_STEPS_PER_TICK` per wake-up so that MAVLink input is never
starved. A sim that cannot keep up slips (the wall reference is moved) instead of trying to
catch up in a burst; :class:`ServerStats` counts the slips and measures the real-time factor.
The sim clock is monotonic from 0 at boot: it is MAVLink's time_boot_ms and the depth frames'
capture time, and every rate (streams, camera, failsafe timers) is in sim time, so a speedup
scales them together. MAVLink input is handled as it arrives, between steps, at the current
sim time.

Depth frames go out on ``tacflight/<vehicle_id>/camera/depth`` in the format of
:mod:`tacflight.wire`, rendered at the camera's rate from the camera pose (the body pose
composed with the camera-to-body transform). Zenoh runs in peer mode, listening on loopback
by default, multicast scouting off.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sitl.autopilot import Autopilot, AutopilotConfig
from sitl.camera import DepthCamera
from sitl.mavlink_io import (
    DEFAULT_LINKS,
    GeoFrame,
    LinkConfig,
    MavlinkBridge,
    MavlinkLink,
    SignatureVerifier,
    Telemetry,
    VehicleIdentity,
)
from sitl.quadrotor import Quadrotor, QuadrotorSimParams
from sitl.tracker import Idle, SetpointTracker, TrackerCommand, TrackerGains, TrajectorySetpoint
from sitl.world import DEFAULT_WORLD, World, load_world
from tacflight import wire
from tacflight.messages import Pose, VehicleState, quat_multiply, quat_to_euler
from tacflight.params import CameraParams, VehicleParams, check_positive

log = logging.getLogger(__name__)

MAX_STEPS_PER_TICK = 40
"""At most this many controller steps between two looks at the network."""

MIN_TICK_S = 0.002
"""Shortest wall-clock sleep between ticks [s]."""

RECORD_RATE_HZ = 10.0
"""Rate [Hz, sim time] of the ground-truth track kept for :meth:`SitlServer.record`."""

DEFAULT_ZENOH_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where the SITL's zenoh peer listens by default (zenoh's port, loopback only)."""


@dataclass(frozen=True)
class SitlConfig:
    """Everything a SITL run needs; ``ValueError`` names a bad field.

    ``world``: a :class:`~sitl.world.World`, or a bundled world's name or a world file.
    ``speedup``: sim seconds per wall second (> 0; every rate scales with it). ``links``: the
    MAVLink endpoints (default PX4 SITL's two). ``zenoh_listen`` / ``zenoh_connect``: zenoh
    endpoints (``zenoh_listen`` empty and ``zenoh_connect`` empty: no zenoh, no camera).
    ``vehicle_id``: the ``<vehicle-id>`` of the zenoh keys. ``signing_key``: 32-byte MAVLink 2
    signing key, or ``None``. ``system_id``: MAVLink system id. ``vehicle``, ``sim``,
    ``camera``, ``gains``: the vehicle, integration, camera and controller parameters.
    ``controller_rate_hz``: autopilot + tracker rate [Hz]. ``home_lat_deg``,
    ``home_lon_deg``, ``home_alt_amsl_m``: the geodetic position of the boot pose.
    ``camera_translation_m`` (3,) [m], ``camera_quat_wxyz`` (4,): the camera in the body frame
    (FLU). ``camera_seed``: seed of the camera noise. ``params``: autopilot parameter
    overrides (name, value).
    """

    world: World | str | Path = DEFAULT_WORLD
    speedup: float = 1.0
    links: tuple[LinkConfig, ...] = DEFAULT_LINKS
    zenoh_listen: tuple[str, ...] = (DEFAULT_ZENOH_ENDPOINT,)
    zenoh_connect: tuple[str, ...] = ()
    vehicle_id: str = "sitl"
    signing_key: bytes | None = None
    system_id: int = 1
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    sim: QuadrotorSimParams = field(default_factory=QuadrotorSimParams)
    camera: CameraParams = field(default_factory=CameraParams)
    gains: TrackerGains = field(default_factory=TrackerGains)
    controller_rate_hz: float = 200.0
    home_lat_deg: float = 47.397742
    home_lon_deg: float = 8.545594
    home_alt_amsl_m: float = 488.0
    camera_translation_m: tuple[float, float, float] = (0.1, 0.0, 0.0)
    camera_quat_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    camera_seed: int | None = 0
    params: tuple[tuple[str, float], ...] = ()

    def __post_init__(self) -> None:
        check_positive("sitl.speedup", self.speedup)
        if self.speedup > 1000:
            raise ValueError(f"sitl.speedup must be <= 1000, got {self.speedup!r}")
        check_positive("sitl.controller_rate_hz", self.controller_rate_hz)
        if not 20.0 <= self.controller_rate_hz <= self.sim.rate_hz:
            raise ValueError(f"sitl.controller_rate_hz must lie in [20, sim.rate_hz = "
                             f"{self.sim.rate_hz}], got {self.controller_rate_hz!r}")
        if not self.links:
            raise ValueError("sitl.links must name at least one MAVLink endpoint")
        if not self.vehicle_id or any(c in self.vehicle_id for c in "/*$?# "):
            raise ValueError(f"sitl.vehicle_id must be a non-empty key segment without / * $ ? "
                             f"# or spaces, got {self.vehicle_id!r}")
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ValueError(f"sitl.signing_key must be 32 bytes, got {len(self.signing_key)}")
        VehicleIdentity(system_id=self.system_id)
        GeoFrame((0.0, 0.0, 0.0), self.home_lat_deg, self.home_lon_deg, self.home_alt_amsl_m)
        t = self.camera_translation_m
        if len(t) != 3 or not all(math.isfinite(v) for v in t):
            raise ValueError(f"sitl.camera_translation_m must be 3 finite numbers, got {t!r}")
        q = np.asarray(self.camera_quat_wxyz, dtype=float)
        if q.shape != (4,) or not np.all(np.isfinite(q)) or abs(np.linalg.norm(q) - 1) > 1e-3:
            raise ValueError(f"sitl.camera_quat_wxyz must be a unit quaternion, got "
                             f"{self.camera_quat_wxyz!r}")
        AutopilotConfig(params=self.params)

    @property
    def zenoh_enabled(self) -> bool:
        """Whether the camera is published over zenoh."""
        return bool(self.zenoh_listen or self.zenoh_connect)

    @property
    def depth_key(self) -> str:
        """The zenoh key the depth frames are published on."""
        return f"tacflight/{self.vehicle_id}/camera/depth"


def zenoh_config_json(listen: Sequence[str], connect: Sequence[str]) -> dict[str, Any]:
    """The zenoh settings of the SITL's session: peer mode, the given endpoints, multicast
    scouting off (nothing leaves the endpoints given)."""
    return {"mode": "peer", "listen/endpoints": list(listen),
            "connect/endpoints": list(connect), "scouting/multicast/enabled": False}


class Battery:
    """A simple 4S 5000 mAh battery: current from the rotor thrusts, voltage from the charge
    left (informational telemetry; no failsafe)."""

    CAPACITY_MAH = 5000.0

    def __init__(self) -> None:
        self.consumed_mah = 0.0
        self.current_a = 0.0

    def update(self, dt_s: float, total_thrust_n: float, armed: bool) -> None:
        """Draw current for ``dt_s`` [s] at ``total_thrust_n`` [N]."""
        self.current_a = (0.3 + 0.9 * total_thrust_n) if armed else 0.3
        self.consumed_mah = min(self.consumed_mah + self.current_a * dt_s / 3.6,
                                self.CAPACITY_MAH)

    @property
    def remaining(self) -> float:
        """Charge left in [0, 1]."""
        return max(0.0, 1.0 - self.consumed_mah / self.CAPACITY_MAH)

    @property
    def voltage_v(self) -> float:
        """Terminal voltage [V]."""
        return 4.0 * (3.5 + 0.7 * self.remaining) - 0.01 * self.current_a


@dataclass
class ServerStats:
    """Run statistics: ``steps`` controller steps, ``frames`` depth frames published,
    ``frame_errors``, ``slips`` (the sim fell behind the wall clock and was re-based),
    ``controller_errors`` (a command the tracker refused; the vehicle held instead), and the
    wall/sim time of the run so far (``real_time_factor`` = sim / wall)."""

    steps: int = 0
    frames: int = 0
    frame_errors: int = 0
    slips: int = 0
    controller_errors: int = 0
    wall_time_s: float = 0.0
    sim_time_s: float = 0.0

    @property
    def real_time_factor(self) -> float:
        """Sim seconds per wall second so far."""
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0 else 0.0


class SitlServer:
    """The SITL: construct with a :class:`SitlConfig`, ``await start()``, ``await stop()``
    (or ``async with``). Everything runs on the running event loop.

    The parts are attributes for tests and tools: ``world``, ``quad``
    (:class:`~sitl.quadrotor.Quadrotor`), ``tracker``, ``autopilot``, ``bridge``
    (:class:`~sitl.mavlink_io.MavlinkBridge`), ``links``, ``camera``, ``verifier`` (``None``
    without signing), ``stats``.
    """

    def __init__(self, config: SitlConfig) -> None:
        self.config = config
        world = config.world
        self.world: World = world if isinstance(world, World) else load_world(world)
        self.quad = Quadrotor(config.vehicle, config.sim, self.world)
        self.tracker = SetpointTracker(config.vehicle, config.gains)
        rest = self.quad.state
        yaw = quat_to_euler(rest.quat_wxyz)[2]
        self.geo = GeoFrame(tuple(float(v) for v in rest.position_enu_m),  # type: ignore[arg-type]
                            config.home_lat_deg, config.home_lon_deg, config.home_alt_amsl_m)
        self.autopilot = Autopilot(
            AutopilotConfig(max_thrust_n=4.0 * config.vehicle.thrust_max_n, params=config.params),
            now_s=0.0, home_enu_m=rest.position_enu_m, home_yaw_rad=yaw)
        self.bridge = MavlinkBridge(self.autopilot, self.geo,
                                    VehicleIdentity(system_id=config.system_id),
                                    clock=lambda: self.quad.time_s)
        self.verifier = (SignatureVerifier(config.signing_key)
                         if config.signing_key is not None else None)
        self.links = [MavlinkLink(cfg, link_id=i, system_id=config.system_id, component_id=1,
                                  on_message=self.bridge.handle, verifier=self.verifier)
                      for i, cfg in enumerate(config.links)]
        for link in self.links:
            self.bridge.add_link(link)
        self.camera = DepthCamera(config.camera, self.world, config.camera_seed)
        self.battery = Battery()
        self.stats = ServerStats()
        self._dt = 1.0 / config.controller_rate_hz
        self._frame_interval = 1.0 / config.camera.rate_hz
        self._next_frame_s = 0.0
        self._frame_seq = 0
        self._cam_t = np.asarray(config.camera_translation_m, dtype=float)
        self._cam_q = np.asarray(config.camera_quat_wxyz, dtype=float)
        self._record_every = max(1, round(config.controller_rate_hz / RECORD_RATE_HZ))
        self.track_times_s: list[float] = []
        """Ground truth of the flight for tools (``--record``): sample times [s] ..."""
        self.track_positions_m: list[tuple[float, float, float]] = []
        """... and true positions, world ENU [m], at :data:`RECORD_RATE_HZ`."""
        self._session: Any = None
        self._publisher: Any = None
        self._task: asyncio.Task[None] | None = None
        self._stopping = asyncio.Event()
        self._started = False

    # ----------------------------------------------------------------------------------------
    # Life cycle
    # ----------------------------------------------------------------------------------------

    @property
    def sim_time_s(self) -> float:
        """Sim time since boot [s]."""
        return self.quad.time_s

    def link_addresses(self) -> list[tuple[str, int] | None]:
        """The bound (host, port) of each link (useful with port 0)."""
        return [link.local_address for link in self.links]

    async def start(self) -> None:
        """Bind the MAVLink sockets, open zenoh, start the loop. ``OSError`` if a port is taken
        (nothing is left open)."""
        if self._started:
            return
        try:
            for link in self.links:
                await link.open()
            if self.config.zenoh_enabled:
                await self._open_zenoh()
        except BaseException:
            self._close_links()
            await self._close_zenoh()
            raise
        self._started = True
        self._stopping.clear()
        self._publish_telemetry()
        self._task = asyncio.get_running_loop().create_task(self._run(), name="sitl-loop")
        log.info("SITL up: world %s, speedup %g, MAVLink %s, zenoh %s", self.world.name,
                 self.config.speedup,
                 ", ".join(f"{link.local_address}->{link.config.remote}" for link in self.links),
                 list(self.config.zenoh_listen) or "off")

    async def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the loop (waiting at most ``timeout_s`` [s], then cancelling), close the
        sockets and zenoh."""
        self._stopping.set()
        task, self._task = self._task, None
        if task is not None:
            try:
                await asyncio.wait_for(asyncio.shield(task), timeout_s)
            except (TimeoutError, asyncio.CancelledError):
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
        self._close_links()
        await self._close_zenoh()
        self._started = False

    async def __aenter__(self) -> SitlServer:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    async def _open_zenoh(self) -> None:
        import zenoh  # local: the SITL runs without zenoh when the camera is off

        cfg = zenoh.Config()
        for key, value in zenoh_config_json(self.config.zenoh_listen,
                                            self.config.zenoh_connect).items():
            cfg.insert_json5(key, json.dumps(value))
        loop = asyncio.get_running_loop()
        self._session = await loop.run_in_executor(None, zenoh.open, cfg)
        self._publisher = self._session.declare_publisher(
            self.config.depth_key, congestion_control=zenoh.CongestionControl.DROP)

    async def _close_zenoh(self) -> None:
        session, self._session = self._session, None
        publisher, self._publisher = self._publisher, None
        if publisher is not None:
            with contextlib.suppress(Exception):
                publisher.undeclare()
        if session is not None:
            loop = asyncio.get_running_loop()
            with contextlib.suppress(Exception):
                await loop.run_in_executor(None, session.close)

    def _close_links(self) -> None:
        for link in self.links:
            link.close()

    # ----------------------------------------------------------------------------------------
    # The loop
    # ----------------------------------------------------------------------------------------

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        speedup = self.config.speedup
        wall0 = loop.time()
        sim0 = self.quad.time_s
        start_wall = wall0
        tick = max(MIN_TICK_S, min(0.01, self._dt / speedup))
        while not self._stopping.is_set():
            target = sim0 + (loop.time() - wall0) * speedup
            steps = 0
            while self.quad.time_s + 0.5 * self._dt <= target and steps < MAX_STEPS_PER_TICK:
                self.step()
                steps += 1
            if steps == MAX_STEPS_PER_TICK and self.quad.time_s + self._dt < target:
                # Behind the wall clock: re-base instead of catching up in a burst.
                self.stats.slips += 1
                wall0 = loop.time()
                sim0 = self.quad.time_s
            self.stats.wall_time_s = loop.time() - start_wall
            self.stats.sim_time_s = self.quad.time_s
            next_due = wall0 + (self.quad.time_s + self._dt - sim0) / speedup
            delay = max(tick if steps == 0 else MIN_TICK_S, next_due - loop.time())
            await asyncio.sleep(min(delay, 0.05))

    def step(self) -> None:
        """One controller step (module docstring); public so tests can drive the sim in
        lockstep without a loop."""
        quad = self.quad
        t = quad.time_s
        state = quad.state
        landed = quad.landed
        command = self.autopilot.update(t, state, landed)
        self._sync_arming()
        rotors = self._control(t, state, landed, command)
        quad.advance_to(t + self._dt, rotors)
        self.battery.update(self._dt, float(np.sum(quad.rotor_thrusts_n)), quad.armed)
        self.stats.steps += 1
        if self.stats.steps % self._record_every == 0:
            self.track_times_s.append(quad.time_s)
            p = quad.position_enu_m
            self.track_positions_m.append((float(p[0]), float(p[1]), float(p[2])))
        if self.config.zenoh_enabled and quad.time_s + 1e-9 >= self._next_frame_s:
            self._next_frame_s = max(self._next_frame_s + self._frame_interval, quad.time_s)
            self._publish_frame()
        self._publish_telemetry()

    def record(self) -> dict[str, Any]:
        """The ground truth of the run so far, JSON-ready: ``world``, the true track
        (``times_s``, ``positions_enu_m`` in world ENU at :data:`RECORD_RATE_HZ`), the boot
        pose (``origin_enu_m``: the local NED origin), ``collisions`` and ``collision_log``
        (each contact's time, position, kind, distance and speed), ``landed``, ``armed``
        and the run statistics."""
        quad = self.quad
        return {
            "world": self.world.name,
            "origin_enu_m": list(self.geo.origin_enu_m),
            "times_s": list(self.track_times_s),
            "positions_enu_m": [list(p) for p in self.track_positions_m],
            "collisions": int(quad.collisions),
            "collision_log": [
                {"time_s": float(e.time_s), "position_enu_m": [float(v) for v in e.position_enu_m],
                 "kind": e.kind, "distance_m": float(e.distance_m),
                 "speed_m_s": float(e.speed_m_s)}
                for e in quad.collision_log],
            "landed": bool(quad.landed),
            "armed": bool(quad.armed),
            "sim_time_s": float(quad.time_s),
            "frames": int(self.stats.frames),
            "slips": int(self.stats.slips),
        }

    def _sync_arming(self) -> None:
        if self.autopilot.armed and not self.quad.armed:
            self.quad.arm()
            self.tracker.reset()
        elif not self.autopilot.armed and self.quad.armed:
            self.quad.disarm()

    def _control(self, t: float, state: VehicleState, landed: bool,
                 command: TrackerCommand | None) -> np.ndarray:
        if command is None:
            return np.zeros(4)
        try:
            rotors = self.tracker.update(t, state, command, landed=landed)
        except ValueError:
            self.stats.controller_errors += 1
            fallback: TrackerCommand = Idle() if landed else TrajectorySetpoint.hold(
                state.position_enu_m)
            rotors = self.tracker.update(t, state, fallback, landed=landed)
        if not np.all(np.isfinite(rotors)):
            self.stats.controller_errors += 1
            self.tracker.reset()
            rotors = np.full(4, self.config.vehicle.hover_thrust_n)
        return rotors

    def _publish_telemetry(self) -> None:
        quad = self.quad
        thrust = float(np.sum(quad.rotor_thrusts_n)) / (4.0 * self.config.vehicle.thrust_max_n)
        self.bridge.publish(Telemetry(
            time_s=quad.time_s, state=quad.state, landed=quad.landed,
            status=self.autopilot.status(), throttle=thrust,
            ground_z_m=float(self.world.bounds_min_m[2]),
            battery_voltage_v=self.battery.voltage_v,
            battery_current_a=self.battery.current_a,
            battery_consumed_mah=self.battery.consumed_mah,
            battery_remaining=self.battery.remaining))

    # ----------------------------------------------------------------------------------------
    # Camera
    # ----------------------------------------------------------------------------------------

    def camera_pose(self, state: VehicleState | None = None) -> Pose:
        """The camera's pose in the world (body pose ∘ camera-to-body)."""
        s = self.quad.state if state is None else state
        rot = s.rotation()
        position = np.asarray(s.position_enu_m) + rot @ self._cam_t
        q = quat_multiply(np.asarray(s.quat_wxyz, dtype=float), self._cam_q)
        return Pose(position, q / np.linalg.norm(q))

    def render_frame(self) -> bytes:
        """Render the camera now and encode it (:mod:`tacflight.wire`)."""
        stamp_us = round(self.quad.time_s * 1e6)
        frame = self.camera.frame(self.camera_pose(), stamp_us * 1e-6)
        message = wire.DepthFrameMessage.from_depth_frame(
            frame, stamp_us=stamp_us, sequence=self._frame_seq & 0xFFFFFFFF,
            camera_to_body_translation_m=self._cam_t, camera_to_body_quat_wxyz=self._cam_q)
        self._frame_seq += 1
        return wire.encode_depth_frame(message)

    def _publish_frame(self) -> None:
        if self._publisher is None:
            return
        try:
            self._publisher.put(self.render_frame())
            self.stats.frames += 1
        except Exception:  # a camera or transport failure must not stop the flight
            self.stats.frame_errors += 1
            log.exception("depth frame not published")


async def run_sitl(config: SitlConfig, stop_event: asyncio.Event) -> ServerStats:
    """Run a SITL until ``stop_event`` is set, then shut it down; returns its stats."""
    server = SitlServer(config)
    await server.start()
    try:
        await stop_event.wait()
    finally:
        await server.stop()
    return server.stats

