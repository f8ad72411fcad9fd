"""A whole mission in process, in lockstep (no wall clock): take-off, exploration until
coverage, return to the start and landing, and the figures of the paper's Table I.

The loop runs on the sim clock at the tracker's rate (``tracker_rate_hz``, 250 Hz by default):

* the camera renders a frame at the vehicle's current (true) pose every ``1 / camera.rate_hz``
  and hands it to :meth:`tacflight.guidance.Guidance.on_depth`;
* the guidance is stepped every ``1 / guidance.setpoint_rate_hz`` with the true vehicle state
  (its own rates decide when to replan and re-solve the MPC);
* the PX4-like :class:`~sitl.tracker.SetpointTracker` turns the latest setpoint into rotor
  thrusts every tick, and the :class:`~sitl.quadrotor.Quadrotor` integrates (8) at its own rate
  (400 Hz) up to the next tick.

The run ends when the guidance has landed back at the start (``covered``), at the first
collision (``collision``), when no voxel has been explored for ``stuck_after_s`` while
exploring (``stuck``), or at ``max_sim_time_s`` (``timeout``). Same world, config and seed:
same result (the wall times aside).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sitl.camera import DepthCamera
from sitl.metrics import Track, free_space_distance_m, mission_metrics
from sitl.quadrotor import Quadrotor, QuadrotorSimParams
from sitl.tracker import SetpointTracker, TrajectorySetpoint
from sitl.world import World
from tacflight.guidance import Guidance, Phase
from tacflight.params import Config
from tacflight.timing import StageTimes

COVERAGE_MARKS = (0.5, 0.9, 0.95, 0.97)
"""Coverage fractions whose times the JSON's ``coverage_times_s`` gives (from take-off, as
``mission_time_s``; sampled once a sim second): how long a mission's tail is."""

PLANNERS = ("tactical", "frontier")
"""Goal sources: ``tactical`` (Algorithm 1 of the preset) and ``frontier`` (the
nearest-frontier baseline, Yamauchi 1997)."""


def _mark_coverage(reached: dict[str, float], coverage: float, t_s: float) -> None:
    """Record ``t_s`` for the marks of :data:`COVERAGE_MARKS` that ``coverage`` first reaches."""
    for mark in COVERAGE_MARKS[len(reached):]:
        if coverage < mark:
            break
        reached[f"{mark:.2f}"] = t_s


@dataclass
class MissionResult:
    """What one mission produced: the JSON ``figures``, the sampled ``track``, the final
    ``guidance`` (map, counters, events) and the ``phases`` (K,) at the track's samples."""

    figures: dict[str, Any]
    track: Track
    guidance: Guidance
    phases: list[str] = field(default_factory=list)


def run_mission(
    world: World,
    config: Config,
    *,
    world_name: str = "",
    preset_name: str = "",
    seed: int = 0,
    planner: str = "tactical",
    max_sim_time_s: float = 1800.0,
    tracker_rate_hz: float = 250.0,
    record_rate_hz: float = 10.0,
    stuck_after_s: float = 120.0,
    progress: Callable[[float, float, str], None] | None = None,
) -> MissionResult:
    """Fly one mission (module docstring) and measure it.

    ``planner``: one of :data:`PLANNERS`. ``progress(t_s, coverage, phase)``: called about
    once a sim second (e.g. a progress bar). Raises ``ValueError`` for an unknown planner.
    """
    if planner not in PLANNERS:
        raise ValueError(f"planner must be one of {', '.join(PLANNERS)}, got {planner!r}")
    wall0 = time.perf_counter()
    cpu0 = time.process_time()
    voxel = config.map.voxel_size_m
    bounds = world.map_bounds(voxel)
    home = np.asarray(world.start_m, dtype=float)
    goal_source = None
    if planner == "frontier":
        from tacflight.exploration.frontier import FrontierSelector

        goal_source = FrontierSelector(world.grid(voxel))
    guidance = Guidance(config, bounds, home, goal_source)
    quad = Quadrotor(config.vehicle, QuadrotorSimParams(), world)
    quad.arm()
    tracker = SetpointTracker(config.vehicle)
    camera = DepthCamera(config.camera, world, seed=seed)
    free_obs, occ_obs = world.observable(guidance.map.grid)
    observable = free_obs | occ_obs
    n_observable = int(np.count_nonzero(observable))

    dt = 1.0 / tracker_rate_hz
    cam_every = max(1, round(tracker_rate_hz / config.camera.rate_hz))
    sp_every = max(1, round(tracker_rate_hz / config.guidance.setpoint_rate_hz))
    rec_every = max(1, round(tracker_rate_hz / record_rate_hz))
    prog_every = round(tracker_rate_hz)
    n_max = math.floor(max_sim_time_s * tracker_rate_hz)
    times: list[float] = []
    positions: list[np.ndarray] = []
    phases: list[str] = []
    terminated = "timeout"
    last_explored = -1
    last_progress_t = 0.0
    explored_at_cov: int | None = None
    coverage_at_views: float | None = None  # when the first viewpoint goal was chosen
    reached: dict[str, float] = {}  # coverage mark -> sim time it was first reached [s]
    setpoint = None
    tracking_errors: list[float] = []  # |position - setpoint position| in flight [m]
    sim_times = StageTimes()
    clock = time.perf_counter
    k = 0
    for k in range(n_max + 1):
        t = k * dt
        state = quad.state
        if k % cam_every == 0:
            pose = state.pose()
            t0 = clock()
            frame = camera.frame(pose, t)
            sim_times.add("sim_camera", clock() - t0)
            guidance.on_depth(frame, pose)
        if k % sp_every == 0 or setpoint is None:
            t0 = clock()
            new_setpoint = guidance.step(t, state)
            sim_times.add("guidance_step", clock() - t0)
            if new_setpoint is not setpoint:
                setpoint = new_setpoint
                command = TrajectorySetpoint.from_setpoint(setpoint)
        if k % rec_every == 0:
            times.append(t)
            positions.append(state.position_enu_m.copy())
            phases.append(guidance.phase.value)
            if (setpoint is not None and not quad.landed
                    and guidance.phase in (Phase.EXPLORE, Phase.HOLD, Phase.RETURN)):
                tracking_errors.append(float(np.linalg.norm(
                    state.position_enu_m - setpoint.position_enu_m)))
        if "views" in guidance.events and coverage_at_views is None:
            coverage_at_views = int(np.count_nonzero(observable & guidance.map.explored)) / max(
                1, n_observable)
        if "covered" in guidance.events and explored_at_cov is None:
            explored_at_cov = int(np.count_nonzero(observable & guidance.map.explored))
            _mark_coverage(reached, explored_at_cov / max(1, n_observable), t)
        if k % prog_every == 0:
            if explored_at_cov is None and len(reached) < len(COVERAGE_MARKS):
                _mark_coverage(reached, int(np.count_nonzero(
                    observable & guidance.map.explored)) / max(1, n_observable), t)
            if guidance.phase in (Phase.EXPLORE, Phase.HOLD) and explored_at_cov is None:
                explored = int(np.count_nonzero(guidance.map.state))
                if explored > last_explored:
                    last_explored, last_progress_t = explored, t
                elif t - last_progress_t > stuck_after_s:
                    terminated = "stuck"
                    break
            if progress is not None:
                cov = int(np.count_nonzero(observable & guidance.map.explored)) / max(
                    1, n_observable)
                progress(t, cov, guidance.phase.value)
        if quad.crashed:
            terminated = "collision"
            break
        if guidance.phase is Phase.DONE and quad.landed:
            quad.disarm()
            terminated = "covered"
            break
        t0 = clock()
        rotors = tracker.update(t, state, command, landed=quad.landed)
        quad.advance_to(t + dt, rotors)
        sim_times.add("sim_physics", clock() - t0)
    t_end = k * dt
    if not times or times[-1] < t_end:
        times.append(t_end)
        positions.append(quad.position_enu_m.copy())
        phases.append(guidance.phase.value)
    wall = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0
    track = Track(np.asarray(times), np.asarray(positions))
    if explored_at_cov is None:
        explored_at_cov = int(np.count_nonzero(observable & guidance.map.explored))
    ev = guidance.events
    figures: dict[str, Any] = {
        "world": world_name or world.name,
        "preset": preset_name,
        "planner": planner,
        "seed": seed,
        "voxel_size_m": voxel,
    }
    explored_final = int(np.count_nonzero(observable & guidance.map.explored))
    figures.update(mission_metrics(
        world, track, explored_observable=explored_final, observable=n_observable,
        voxel_size_m=voxel, t_takeoff_s=ev.get("takeoff", 0.0), t_covered_s=ev.get("covered"),
        t_end_s=t_end))
    figures["free_space_obstacle_distance_m"] = free_space_distance_m(
        world, float(home[2]), voxel,
        config.planning.clearance_m + config.guidance.planning_margin_m)
    # Coverage of the map the mission hands over (at touchdown), and at the end of exploration
    # (the paper's mission time); the rates are of the latter.
    figures["coverage_at_mission_end"] = explored_at_cov / max(1, n_observable)
    t_takeoff = ev.get("takeoff", 0.0)
    figures["coverage_times_s"] = {mark: round(max(0.0, t_mark - t_takeoff), 2)
                                   for mark, t_mark in reached.items()}
    t_views = ev.get("views")
    figures["views_from_s"] = (None if t_views is None
                               else round(max(0.0, t_views - t_takeoff), 2))
    figures["coverage_at_views"] = coverage_at_views
    mt = figures["mission_time_s"]
    figures["exploration_rate_voxels_per_s"] = explored_at_cov / mt if mt else 0.0
    figures["exploration_rate_m3_per_s"] = explored_at_cov * voxel**3 / mt if mt else 0.0
    figures.update({
        "collisions": quad.collisions,
        "collision_log": [
            {"time_s": float(e.time_s), "position_enu_m": [float(v) for v in e.position_enu_m],
             "kind": e.kind, "distance_m": float(e.distance_m), "speed_m_s": float(e.speed_m_s)}
            for e in quad.collision_log],
        "tracking_error_m": _spread(tracking_errors),
        "landed": bool(quad.landed and guidance.phase is Phase.DONE),
        "landing_error_m": float(np.linalg.norm(quad.position_enu_m[:2] - home[:2])),
        "sim_time_s": t_end,
        "wall_s": wall,
        "realtime_factor": t_end / wall if wall > 0 else math.inf,
        "cpu_s": cpu,
        "realtime_factor_cpu": t_end / cpu if cpu > 0 else math.inf,
        "terminated": terminated,
        "timing": {**guidance.times.summary(), **sim_times.summary()},
        "counters": guidance.counters.as_dict(),
        "goal_selection": _goal_figures(guidance.goals),
    })
    return MissionResult(figures, track, guidance, phases)


def _spread(values: list[float]) -> dict[str, float | None]:
    """Median, 99th percentile and largest of ``values`` (None each if there are none)."""
    if not values:
        return {"p50": None, "p99": None, "max": None}
    a = np.asarray(values)
    return {"p50": float(np.median(a)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}


def _goal_figures(goals: Any) -> dict[str, int]:
    """What the goal source did: goals chosen, viewpoint goals among them, viewpoints not
    taken (too little to see), boxes retired and the voxels given up (those a source has)."""
    names = ("goals_selected", "viewpoint_goals", "views_rejected", "boxes_retired")
    out = {name: int(getattr(goals, name)) for name in names if hasattr(goals, name)}
    retired = getattr(goals, "retired", None)
    if retired is not None:
        out["retired_voxels"] = int(np.count_nonzero(retired))
    return out


WALL_KEYS = ("wall_s", "realtime_factor", "cpu_s", "realtime_factor_cpu", "timing")
"""Figures that depend on the wall clock (left out when comparing runs for determinism).
``cpu_s``: the process's CPU time over the mission (``time.process_time``), and
``realtime_factor_cpu`` sim seconds per CPU second: on a shared machine the wall-clock factor
follows the machine's load (the same mission ran at 9.9 and at 5.6), the CPU one much less.
``timing``: per stage (:mod:`tacflight.timing`), the guidance's (``map``, ``replan``,
``map_to_planner``, ``goal_selection``, ``path``, ``mpc``, ``mpc_infeasible``, ``osqp``) and
the loop's (``guidance_step``, a whole :meth:`~tacflight.guidance.Guidance.step`;
``sim_camera``, a rendered frame; ``sim_physics``, a tick of the tracker and the quadrotor):
calls, total [s], mean, median, 99th percentile and worst [ms]."""


def progress_bar(stream: Any = None) -> Callable[[float, float, str], None] | None:
    """A one-line progress bar on ``stream`` (default stderr) if it is a terminal, else None."""
    out = sys.stderr if stream is None else stream
    if not (hasattr(out, "isatty") and out.isatty()):
        return None

    def show(t_s: float, coverage: float, phase: str) -> None:
        width = 30
        filled = round(width * min(1.0, coverage))
        bar = "#" * filled + "-" * (width - filled)
        out.write(f"\r[{bar}] {100 * coverage:5.1f} %  sim {t_s:7.1f} s  {phase:<8}")
        out.flush()

    return show
