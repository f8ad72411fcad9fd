"""The guidance loop: map -> goal -> path -> trajectory; ``step(t, state) -> Setpoint``.

One :class:`Guidance` object wires the pure components at their own rates (DESIGN.md, data
flow), with time passed in as an argument (no clock here):

* :meth:`Guidance.on_depth` integrates a depth frame into the :class:`VoxelMap` (camera rate)
  and remembers the voxels that entered or left O;
* every ``1 / guidance.replan_rate_hz`` (or at once when a new obstacle lands near the path,
  the path ends, or the MPC keeps failing) :meth:`Guidance.step` hands the map's changes to
  LPA* (one distance transform), refreshes the MPC's snapshot of the map, checks the goal
  (Algorithm 1: a new goal when the goal voxel was mapped, the vehicle is in it, the goal
  timed out or LPA* reports it unreachable) and plans a new path when the goal changed or the
  path is blocked;
* every ``trajectory.replan_period_s`` it re-solves the MPC along the path, from its own
  previous solution (a smooth reference) unless the vehicle has strayed farther than
  ``guidance.state_reset_distance_m`` from it, and samples the solution into setpoints at
  ``guidance.setpoint_rate_hz``; between solves :meth:`Guidance.step` returns those samples.

The MPC queries a frozen copy of the map taken at the replanning ticks (its corridors are
cached per map version, and a live map changes at every frame).

Phases (:class:`Phase`): ``TAKEOFF`` (climb to the home point, then turn on the spot by
``guidance.initial_scan_rad``), ``EXPLORE``, ``RETURN`` (after coverage: LPA* to the home
point, the path's last waypoint the point itself; at rest there, ``LAND``), ``LAND`` (descend
until the vertical speed stays near 0), ``DONE``; ``HOLD`` while the MPC has no solution.

Typed failures and their fallbacks (DESIGN.md, principle 6): ``MpcInfeasible`` -> fly on
along the last plan while it lasts, and once ``guidance.mpc_failures_to_hold`` of the last
``guidance.mpc_failure_window`` solves have failed, brake, hold and plan a new path from where
the vehicle is; ``GoalUnreachable`` -> a new goal; ``PlanTimeout`` -> keep the last path (the
search resumes next tick); ``StartOccupied`` -> keep the last path. Every fallback has a
counter in :class:`GuidanceCounters`.

The goal source is Algorithm 1 (:class:`~tacflight.exploration.GoalSelector`) by default;
any object with its ``select``/``goal_detected`` interface works, e.g. the nearest-frontier
baseline :class:`~tacflight.exploration.frontier.FrontierSelector`.

:func:`save_map` / :func:`load_map` keep a map in tacflight's own ``.npz`` format;
:func:`save_map` also writes OctoMap's ``.bt``, for ``octovis``
(:mod:`tacflight.mapping.octomap_bt`).
"""

from __future__ import annotations

import collections
import copy
import enum
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from scipy import ndimage

from tacflight.exploration import GoalSelector, ViewCone
from tacflight.exploration.goal_selection import first_in_sight, reachable_mask
from tacflight.mapping import FREE, OCCUPIED, UNEXPLORED, VoxelMap
from tacflight.mapping.cover import CoverField, CoverView
from tacflight.mapping.grid import VoxelGrid
from tacflight.mapping.octomap_bt import encode_bt
from tacflight.messages import DepthFrame, Pose, Setpoint, VehicleState, quat_from_euler
from tacflight.params import Config, MapParams
from tacflight.planning import GoalUnreachable, LpaStarPlanner, PlanTimeout, StartOccupied
from tacflight.planning.cost import blocking_distance_m
from tacflight.timing import StageTimes
from tacflight.trajectory import (
    MpcInfeasible,
    MpcSolution,
    PathFollower,
    TacticalMpc,
    WaypointPath,
    chi_from_kinematics,
)
from tacflight.trajectory.flatness import GRAVITY_M_S2

MAP_FORMAT_VERSION = 1
"""Version of the ``.npz`` map format written by :func:`save_map`."""

RECOVERY_SPEED_M_S = 0.1
"""The last solve before a path is given up gets ``trajectory.osqp_recovery_max_iter``
iterations if the vehicle moves slower than this [m/s] (it holds: there is time)."""

REENTRY_M = 0.6
"""How far [m] from the vehicle's voxel the planner's start may be taken when that voxel joins
no traversable voxel (:meth:`Guidance._plan_start`)."""

HOME_REST_SPEED_M_S = 0.05
"""The return lands once the vehicle is within ``guidance.home_tolerance_m`` of the home point
and slower than this [m/s] (:meth:`Guidance._replan_return`). The MPC's last centimetres home
are slow: at 0.1 m/s, generated world 5 (tactical) started landing 0.135 m short (0.025 m at
0.05, 2 s later)."""

HOME_REST_S = 0.5
"""... for this long [s] (two replanning ticks at the default 2 Hz)."""

HOME_SETTLE_S = 5.0
"""... or this long [s] after the path home ended, within twice the tolerance."""

LOOK_START_SPEED_M_S = 0.2
"""A turn on the spot to face a viewpoint's target starts only below this speed [m/s]: the
turn holds the position where it starts, and a position step under a vehicle still at speed
overshoots (soak world 7, reckless: the turn began 0.11 m before the viewpoint at 0.82 m/s,
0.42 m from a wall; the tracker ran 0.28 m past the hold, into the wall)."""


class Phase(enum.Enum):
    """What the guidance is doing."""

    TAKEOFF = "takeoff"
    EXPLORE = "explore"
    RETURN = "return"
    LAND = "land"
    DONE = "done"
    HOLD = "hold"


class GoalSource(Protocol):
    """What the guidance asks of a goal selector (Algorithm 1 or the frontier baseline)."""

    def select(self, voxel_map: VoxelMap, position_m: np.ndarray, direction: np.ndarray,
               traversable: np.ndarray) -> Any:
        """The next goal (with ``goal_enu_m`` (3,) and ``goal_voxel`` (3,)), or ``None`` when
        the map is covered."""
        ...

    def goal_detected(self, voxel_map: VoxelMap) -> bool:
        """Whether the current goal's voxel has been mapped."""
        ...


@dataclass
class GuidanceCounters:
    """Health of each stage (monotone counters)."""

    frames: int = 0
    """Depth frames integrated."""
    bad_frames: int = 0
    """Depth frames rejected by the map (``ValueError``)."""
    replans: int = 0
    """Replanning ticks (map -> planner, goal check)."""
    goals: int = 0
    """Goals selected."""
    paths: int = 0
    """Paths handed to the MPC."""
    blocked_paths: int = 0
    """Paths found blocked by the map and replanned."""
    goal_unreachable: int = 0
    """``GoalUnreachable`` from LPA* (-> new goal)."""
    goal_timeouts: int = 0
    """Goals given up after ``goal_timeout_s``."""
    plan_timeouts: int = 0
    """``PlanTimeout`` from LPA* (-> keep the last path)."""
    start_occupied: int = 0
    """``StartOccupied`` from LPA* (-> keep the last path)."""
    reentries: int = 0
    """Plans and goal selections started from the nearest traversable voxel, the vehicle's
    own joining none (out of the flight band by more than a voxel)."""
    landed_away: int = 0
    """Returns home that found home unreachable and landed away from it: at the nearest spot
    with nothing under it (``landing_spot_moves``), or where the vehicle was (the fail-safe of
    :meth:`Guidance.return_home`'s path; 0 on a mission that ends at home)."""
    landing_spot_moves: int = 0
    """Of those, the ones that first flew to the nearest reachable voxel whose column down to
    the ground the map has seen free: under the vehicle lay an obstacle or unseen space."""
    landings_unclear: int = 0
    """Landings away from home started where the vehicle was without the map having seen its
    column free down to the ground: no reachable spot had one, or the spot chosen became
    unreachable on the way."""
    mpc_solves: int = 0
    """MPC solutions."""
    mpc_infeasible: int = 0
    """``MpcInfeasible`` (-> hold)."""
    state_resets: int = 0
    """MPC solves started from the measured state instead of the previous solution."""
    unseen_holds: int = 0
    """MPC solves whose horizon was cut short of unseen space (``stop_short_of_unseen``)."""
    blind_holds: int = 0
    """MPC solves cut short because the path ahead lay outside the camera's view."""
    look_arounds: int = 0
    """Turns on the spot after standing held short of unseen space."""
    view_turns: int = 0
    """Turns on the spot at a viewpoint goal to face its target, still unmapped on arrival."""
    creeps: int = 0
    """Paths crept along into unseen space (held again after a look-around)."""
    mpc_kept_last: int = 0
    """MPC ticks that flew on along the last solution after ``MpcInfeasible`` (until
    ``guidance.mpc_failures_to_hold`` of the last ``guidance.mpc_failure_window`` solves have
    failed: that one holds and replans)."""
    plan_brakes: int = 0
    """Holds of ``MpcInfeasible`` that braked along the last solution's path
    (:class:`PlanBraking`) rather than along the velocity."""
    mpc_corridor_retries: int = 0
    """MPC solves retried with the corridors of a slower clock
    (``trajectory.corridor_lag``)."""
    mpc_reanchored: int = 0
    """Failed MPC solves rescued by a retry with the path's clock set back to the plan's start
    (``trajectory.clock_reanchor_lead_m``)."""
    mpc_paused_iterates: int = 0
    """MPC solves that flew OSQP's iterate checked at a pause, before it had converged
    (``trajectory.osqp_check_iter``)."""
    mpc_recovery_solves: int = 0
    """MPC solves retried with ``trajectory.osqp_recovery_max_iter`` iterations (the vehicle at
    rest, the path about to be given up)."""
    mpc_ticks_skipped: int = 0
    """MPC ticks not solved because a later one was already due (the caller fell behind)."""

    def as_dict(self) -> dict[str, int]:
        """The counters as a plain dict."""
        return asdict(self)


class Guidance:
    """The guidance loop (module docstring).

    ``config``: every component's parameters (``config.map``'s bounds are replaced by
    ``map_bounds``). ``map_bounds``: (min (3,), max (3,)) of the map volume V, ENU [m].
    ``home_enu_m``: (3,) the hover point above the take-off spot [m]: take-off climbs to it,
    the mission returns to it and lands below it. ``goal_source``: the goal selector
    (default Algorithm 1 on ``config.exploration``). ``timing_keep``: how many of each stage's
    latest call times :attr:`times` holds (None: all; a daemon bounds it).
    """

    def __init__(self, config: Config, map_bounds: tuple[Any, Any], home_enu_m: Any,
                 goal_source: GoalSource | None = None, timing_keep: int | None = None) -> None:
        self.config = config
        self.params = config.guidance
        lo, hi = map_bounds
        map_params = config.map.with_bounds(tuple(lo), tuple(hi))
        self.home_enu_m = np.asarray(home_enu_m, dtype=float).copy()
        if self.home_enu_m.shape != (3,) or not np.all(np.isfinite(self.home_enu_m)):
            raise ValueError(f"home_enu_m must be 3 finite numbers, got {home_enu_m!r}")
        # The map's grid, as VoxelMap builds it: the band decides how far the map's field
        # is read (distance_reach_m), so it is known before the map is made.
        grid = VoxelGrid.covering(np.asarray(lo, dtype=float), np.asarray(hi, dtype=float),
                                  map_params.voxel_size_m)
        zc = grid.centers()[2]
        self._out_of_band = ((zc < self.home_enu_m[2] - self.params.flight_floor_below_home_m)
                             | (zc > self.home_enu_m[2] + self.params.flight_ceiling_above_home_m))
        band = np.flatnonzero(~self._out_of_band)
        use_cover = bool(self.params.cover_in_band_only and band.size)
        self.map = VoxelMap(map_params, distance_cap_m=distance_reach_m(config, cover=use_cover))
        assert self.map.grid == grid
        self.planner = LpaStarPlanner(self.map.grid, config.planning)
        self.goals: GoalSource = (goal_source if goal_source is not None
                                  else GoalSelector(config.exploration, self.map.grid,
                                                    _view_cone(config)))
        self.mpc = TacticalMpc(config.trajectory, config.vehicle)
        self.times = StageTimes(keep=timing_keep)
        """Wall time of each stage's calls (:mod:`tacflight.timing`; each stage's latest
        ``timing_keep`` calls are held, or all): ``map`` (a frame's integration), ``replan``
        (a replanning tick, of which ``map_to_planner``, ``goal_selection`` and ``path``),
        ``mpc`` (a solve; ``mpc_infeasible`` again for those that found nothing) and ``osqp``
        (OSQP's run time of the solves in it, as OSQP reports it). :data:`TOP_STAGES` are
        those not nested in another."""
        self._unseen_layers, self._unseen_ball = self._unseen_geometry()
        self._unseen_zone = np.zeros(self.map.shape, dtype=bool)
        self._unseen_counted: np.ndarray | None = None  # what the zone was grown from
        self._unseen_version = -1
        self._update_unseen_zone()
        self.cover: CoverField | None = None
        """Cover for the shelter terms (``guidance.cover_in_band_only``), or None: all of O
        (also when no layer of the map lies in the flight band)."""
        if use_cover:
            self.cover = CoverField(self.map.grid, int(band[0]), int(band[-1]) + 1,
                                    cap_m=cover_reach_m(config))
        self.planner.update_map(self.map.distance_grid(), None, self._shelter(),
                                self._banded_block)
        self.counters = GuidanceCounters()
        self.phase = Phase.TAKEOFF
        self.events: dict[str, float] = {}
        """Times [s] of the mission's milestones: ``takeoff``, ``explore`` (scan done),
        ``views`` (the first viewpoint goal), ``covered``, ``home`` (landing starts), ``done``
        (landed)."""
        self.goal_enu_m: np.ndarray | None = None
        self.path: WaypointPath | None = None
        self.solution: MpcSolution | None = None

        self._period = config.trajectory.replan_period_s
        self._resume = Phase.EXPLORE
        self._pending_o: list[np.ndarray] = []
        self._snapshot: VoxelMap = copy.deepcopy(self.map)
        self._obstacles = _SeenObstacles(self._snapshot, self._unseen_layers, self._cover_view())
        self._next_replan_t = -math.inf
        self._replan_now = False
        self._mpc_t0 = 0.0
        self._mpc_n = 0
        self._follower: PathFollower | None = None
        self._vertices: np.ndarray | None = None
        self._near_path: np.ndarray | None = None
        self._goal_t0 = 0.0
        self._goal_voxel: np.ndarray | None = None
        self._goal_view = False  # the goal is a viewpoint; _goal_voxel its target
        self._faced = False  # ... and the vehicle has turned to face the target there
        self._pred: np.ndarray | None = None  # the last solution's state at the next tick
        self._pred_t = -math.inf  # ... whose time this is
        self._setpoints: list[Setpoint] = []
        # The last ``guidance.mpc_failure_window`` MPC outcomes (True: the solve failed).
        self._mpc_failed: collections.deque[bool] = collections.deque(
            maxlen=self.params.mpc_failure_window)
        self._stalled_since: float | None = None
        self._look: dict[str, float] = {}  # a look-around in progress (stall, first resort)
        self._looked_at: np.ndarray | None = None  # where the last look-around was
        self._creep: tuple[float, float] | None = None  # (t0, limit at t0): last resort
        self._unseen_point: np.ndarray | None = None  # the first unseen point on the path
        self._near_ref: tuple[object, float] | None = None  # (its goal, threshold)
        h = self.map.grid.voxel_size_m
        self._footprint = self._ball_offsets(config.planning.vehicle_radius_m)
        # Voxels whose centres lie within the collision radius of any point of a voxel.
        self._near_offsets = self._ball_offsets(config.trajectory.collision_radius_m
                                                + 0.5 * math.sqrt(3.0) * h)
        self._clear_footprint_at_next_step = False
        self._hold_pos: np.ndarray | None = None
        self._brake: Braking | PlanBraking | None = None
        self._hold_yaw = 0.0
        self._takeoff: dict[str, float] = {}
        self._land: dict[str, float] = {}
        self._land_spot: np.ndarray | None = None  # where to land, home being unreachable
        self._settle_t0: float | None = None  # when the path home ended near home
        self._rest_t0: float | None = None  # since when the vehicle is at rest near home
        self._pending_phase: Phase | None = None
        self._planned_cache: tuple[Any, float, list[Setpoint]] | None = None
        self._last_step_t: float | None = None

    # ----------------------------------------------------------------------------------------
    # Inputs
    # ----------------------------------------------------------------------------------------

    def on_depth(self, frame: DepthFrame, pose: Pose) -> None:
        """Integrate a depth frame taken from ``pose`` (camera = body axes, ENU) into the map.

        A frame the map rejects is counted (``counters.bad_frames``) and dropped. A new
        obstacle near the current path brings the next replanning tick forward to the next
        :meth:`step`.
        """
        with self.times.stage("map"):
            try:
                update = self.map.integrate(frame, pose)
            except ValueError:
                self.counters.bad_frames += 1
                return
        self.counters.frames += 1
        added, removed = update.occupied_added, update.occupied_removed
        if added.size or removed.size:
            self._pending_o.append(np.concatenate([added, removed]))
            if (self._near_path is not None and added.size
                    and bool(self._near_path[added].any())):
                self._replan_now = True

    def restore(self, state_grid: np.ndarray, phase: Phase,
                events: dict[str, float] | None = None) -> None:
        """Resume a mission from a checkpoint: the voxel states ``state_grid`` (nx, ny, nz)
        uint8 (UNKNOWN / FREE / OCCUPIED, the map's shape) and the ``phase`` it was in.

        Explored voxels get the clamped log-odds on their side (as :func:`load_map`); the
        planner sees the whole map at the next replanning tick. A mission that was taking
        off finishes its take-off and scan from where the vehicle is, one that was holding
        resumes exploring, one that was returning returns, one that was landing lands.
        Raises ``ValueError`` for a grid of the wrong shape or values.
        """
        grid = np.asarray(state_grid)
        if grid.shape != self.map.shape:
            raise ValueError(f"checkpoint map has shape {grid.shape}, this map is "
                             f"{self.map.shape}")
        if grid.size and int(grid.max()) > OCCUPIED:
            raise ValueError("checkpoint map holds voxel states other than 0, 1, 2")
        changed = []
        for value in (FREE, OCCUPIED):
            ijk = np.argwhere(grid == value)
            if len(ijk):
                update = self.map.set_state(ijk, value)
                changed.append(np.concatenate([update.occupied_added,
                                               update.occupied_removed]))
        if changed:
            self._pending_o.append(np.concatenate(changed))
        if events:
            self.events.update({k: float(v) for k, v in events.items()})
        if phase is Phase.TAKEOFF:
            # Finish the take-off and its scan from where the vehicle is: the scan maps what a
            # forward camera cannot see while flying (a ceiling beam just above the flight band).
            self.phase = Phase.TAKEOFF
            self._takeoff = {}
            self._pending_phase = None
            return
        if phase is Phase.HOLD:
            phase = Phase.EXPLORE
        self._pending_phase = phase
        self.phase = phase if phase in (Phase.LAND, Phase.DONE) else Phase.HOLD
        self._clear_footprint_at_next_step = True

    def return_home(self) -> None:
        """Stop exploring and return to the home point (then land), from the next
        :meth:`step` (a ground-station "return" command)."""
        if self.phase not in (Phase.RETURN, Phase.LAND, Phase.DONE):
            self._pending_phase = Phase.RETURN

    def resume_from_hold(self) -> None:
        """Continue after the caller held the vehicle elsewhere (a failsafe, a pause): from
        the next :meth:`step`, plan afresh from the measured state (the old path's clock and
        the MPC's prediction no longer apply). Take-off and landing simply continue."""
        if self.phase in (Phase.TAKEOFF, Phase.LAND, Phase.DONE) or self._pending_phase:
            return
        self._pending_phase = self._resume

    def planned_setpoints(self) -> list[Setpoint]:
        """What a caller streams, by time, while the next :meth:`step` is being computed (time
        ordered): the current MPC solution over its whole horizon from its last MPC tick on, or
        while braking to a hold the braking profile to the stop; empty otherwise (taking off,
        landing, turning on the spot: the step's own setpoint is the plan).

        The whole horizon, not one MPC period: a solve that comes late (a slow replan, a
        loaded CPU) then leaves the vehicle flying the last solution, which keeps to the
        collision corridors and stops short of unseen space, instead of braking for a hold
        and starting again from a standstill (the daemon's ``service.planner_timeout_s``
        bounds how long)."""
        if self._setpoints:
            sol = self.solution
            cached = self._planned_cache
            if cached is None or cached[0] is not sol or cached[1] != self._setpoints[0].time_s:
                assert sol is not None
                start = self._setpoints[0].time_s
                cached = (sol, start, sol.setpoints(self.params.setpoint_rate_hz, t_from_s=start))
                self._planned_cache = cached
            return list(cached[2])
        brake = self._brake
        if brake is not None and self._last_step_t is not None and \
                brake.braking_at(self._last_step_t):
            return brake.setpoints(self._last_step_t, self.params.setpoint_rate_hz, self.config)
        return []

    # ----------------------------------------------------------------------------------------
    # The loop
    # ----------------------------------------------------------------------------------------

    def step(self, t_s: float, state: VehicleState) -> Setpoint:
        """The setpoint for time ``t_s`` [s] given the vehicle's ``state`` (ENU).

        Call at the setpoint rate or faster; the expensive work runs at its own rates (module
        docstring).
        """
        t = float(t_s)
        self._last_step_t = t
        pos = np.asarray(state.position_enu_m, dtype=float)
        if self._pending_phase is not None:
            phase, self._pending_phase = self._pending_phase, None
            if phase in (Phase.LAND, Phase.DONE):
                self.phase = phase
            else:
                if "explore" not in self.events:
                    self.events["explore"] = t
                self._start_phase(phase, t, state)
        if self.phase is Phase.TAKEOFF:
            return self._takeoff_step(t, state)
        if self.phase is Phase.LAND:
            return self._land_step(t, state)
        if self.phase is Phase.DONE:
            return _kinematic_setpoint(t, pos - np.array([0.0, 0.0, 0.3]), np.zeros(3),
                                       state.euler_rad()[2], 0.0, self.config)
        if self._clear_footprint_at_next_step or self._creep is not None:
            self._clear_footprint_at_next_step = False
            self._clear_footprint(pos)
        if self._look:
            return self._look_step(t, state)
        if self._replan_now or t >= self._next_replan_t:
            self._replan(t, state)
            if self.phase in (Phase.LAND, Phase.DONE):
                return self.step(t, state)
        # One MPC tick, the latest due: a caller that fell behind (a slow replan in the
        # daemon) gets one solve for now, not a burst of solves for times already past.
        t_mpc = None
        while self._mpc_t0 + self._mpc_n * self._period <= t + 1e-9:
            if t_mpc is not None:
                self.counters.mpc_ticks_skipped += 1
            t_mpc = self._mpc_t0 + self._mpc_n * self._period
            self._mpc_n += 1
        if t_mpc is not None:
            self._mpc_tick(t_mpc, state)
        return self._sample(t, state)

    # ----------------------------------------------------------------------------------------
    # Phases
    # ----------------------------------------------------------------------------------------

    def _takeoff_step(self, t: float, state: VehicleState) -> Setpoint:
        gp = self.params
        pos = np.asarray(state.position_enu_m, dtype=float)
        tk = self._takeoff
        if not tk:
            yaw = state.euler_rad()[2]
            tk.update(t0=t, z0=float(pos[2]), yaw0=yaw, x=float(pos[0]), y=float(pos[1]))
            self.events.setdefault("takeoff", t)
        z_home = float(self.home_enu_m[2])
        z_sp = min(z_home, tk["z0"] + gp.takeoff_climb_speed_m_s * (t - tk["t0"]))
        vz = gp.takeoff_climb_speed_m_s if z_sp < z_home else 0.0
        target = np.array([tk["x"], tk["y"], z_sp])
        yaw, yaw_rate = tk["yaw0"], 0.0
        if "scan_t0" not in tk and z_sp >= z_home and abs(pos[2] - z_home) < gp.takeoff_tolerance_m:
            tk["scan_t0"] = t
        if "scan_t0" in tk:
            turned = gp.scan_yaw_rate_rad_s * (t - tk["scan_t0"])
            if turned >= gp.initial_scan_rad:
                self._start_phase(Phase.EXPLORE, t, state)
                self.events["explore"] = t
                return self.step(t, state)
            yaw, yaw_rate = tk["yaw0"] + turned, gp.scan_yaw_rate_rad_s
        return _kinematic_setpoint(t, target, np.array([0.0, 0.0, vz]), yaw, yaw_rate,
                                   self.config)

    def _land_step(self, t: float, state: VehicleState) -> Setpoint:
        gp = self.params
        pos = np.asarray(state.position_enu_m, dtype=float)
        ld = self._land
        if not ld:
            ld.update(t0=t, z0=float(pos[2]), x=float(pos[0]), y=float(pos[1]),
                      yaw=state.euler_rad()[2], still=0.0, last=t)
            self.events["home"] = t
        dt = t - ld["last"]
        ld["last"] = t
        if t - ld["t0"] > 1.0 and abs(float(state.vel_enu_m_s[2])) < 0.1:
            ld["still"] += dt
        else:
            ld["still"] = 0.0
        if ld["still"] >= gp.land_detect_s:
            self.phase = Phase.DONE
            self.events["done"] = t
        z_sp = max(ld["z0"] - gp.land_speed_m_s * (t - ld["t0"]), float(pos[2]) - 0.3)
        return _kinematic_setpoint(t, np.array([ld["x"], ld["y"], z_sp]),
                                   np.array([0.0, 0.0, -gp.land_speed_m_s]), ld["yaw"], 0.0,
                                   self.config)

    def _start_phase(self, phase: Phase, t: float, state: VehicleState) -> None:
        self.phase = phase
        self._settle_t0 = self._rest_t0 = None
        self._land_spot = None
        self._resume = phase
        self._clear_path()
        self.goal_enu_m = None
        self._goal_voxel = None
        self._goal_view = False
        self._replan_now = True
        self._mpc_t0, self._mpc_n = t, 0
        self._pred = None
        self._hold(t, state)

    # ----------------------------------------------------------------------------------------
    # Replanning tick: map -> planner, goal, path
    # ----------------------------------------------------------------------------------------

    def _banded(self, distance_m: np.ndarray) -> np.ndarray:
        """The distance field LPA* sees: less ``guidance.planning_margin_m``, and with the voxels
        outside the height band set just above 0: blocked for the planner (below the
        clearance) but not in O (a start there may plan out)."""
        d = np.asarray(distance_m, dtype=float)
        return self._banded_block(d, tuple(slice(0, n) for n in d.shape))

    def _banded_block(self, d: np.ndarray, sl: tuple[slice, ...]) -> np.ndarray:
        """:meth:`_banded` of the part ``d`` (the box ``sl`` of the grid) of the distance field:
        what the planner's graph weighs in the box it recomputes (``block`` of
        :meth:`~tacflight.planning.graph.VoxelGraph.update`), elementwise the same."""
        margin = self.params.planning_margin_m
        # In place, whole-box passes (no gathers): this runs at every replan.
        if margin > 0:
            out = np.subtract(d, margin)
            np.maximum(out, 1e-3, out=out)
            np.copyto(out, 0.0, where=d == 0.0)  # O stays O
        else:
            out = np.array(d)
        np.minimum(out, 1e-3, out=out, where=self._out_of_band[None, None, sl[2]])
        np.minimum(out, 1e-3, out=out, where=self._unseen_zone[sl])
        return out

    def _unseen_geometry(self) -> tuple[np.ndarray, np.ndarray]:
        """The layers (nz,) bool whose unexplored voxels count as O (those above the flight
        band, with ``guidance.unseen_above_band_is_obstacle``), and the ball (odd, odd, odd)
        bool of the voxel offsets nearer to a voxel's centre than the planner's clearance
        (``planning.clearance_m`` plus ``guidance.planning_margin_m``)."""
        grid = self.map.grid
        h = grid.voxel_size_m
        zc = grid.centers()[2]
        if not self.params.unseen_above_band_is_obstacle:
            return np.zeros(zc.shape, dtype=bool), np.ones((1, 1, 1), dtype=bool)
        layers = zc > self.home_enu_m[2] + self.params.flight_ceiling_above_home_m
        clearance = self.config.planning.clearance_m + self.params.planning_margin_m
        r = math.ceil(clearance / h)
        o = np.arange(-r, r + 1)
        i, j, k = np.meshgrid(o, o, o, indexing="ij")
        ball = (i * i + j * j + k * k) * (h * h) < clearance * clearance - 1e-9
        return layers, ball

    def _update_unseen_zone(self) -> np.ndarray:
        """Bring the zone of flight-band voxels nearer than the planner's clearance to a
        counted unseen voxel up to the map; return the flat indices of the voxels that entered
        or left it.

        Incremental and exact: the zone is the counted voxels dilated by the clearance ball
        (radius r voxels), so it can change only within r of a counted voxel that changed,
        and there it depends only on the counted voxels within r again; that box alone is
        dilated anew (the camera maps the space above the band a little at a time)."""
        self._unseen_version = self.map.version
        empty = np.zeros(0, dtype=np.int64)
        counted = np.nonzero(self._unseen_layers)[0]
        in_band = np.nonzero(~self._out_of_band)[0]
        if counted.size == 0 or in_band.size == 0:
            return empty
        r = self._unseen_ball.shape[2] // 2
        # Only band layers within r of a counted layer can be in the zone.
        k0 = max(int(in_band[0]), int(counted[0]) - r)
        k1 = min(int(in_band[-1]) + 1, int(counted[-1]) + 1 + r)
        if k1 <= k0:
            return empty  # the zone stays empty
        a, b = max(k0 - r, 0), min(k1 + r, self.map.shape[2])
        unseen = (self.map.state[:, :, a:b] == UNEXPLORED) & self._unseen_layers[a:b]
        last, self._unseen_counted = self._unseen_counted, unseen
        shape = np.asarray(unseen.shape, dtype=np.int64)
        if last is None:
            lo, hi = np.zeros(3, dtype=np.int64), shape.copy()
        else:
            moved = last != unseen
            if not moved.any():
                return empty
            ijk = np.argwhere(moved)
            lo, hi = ijk.min(axis=0), ijk.max(axis=0) + 1
        # The zone voxels that may change (slab coordinates, within the zone's layers) ...
        z_lo, z_hi = np.maximum(lo - r, 0), np.minimum(hi + r, shape)
        z_lo[2], z_hi[2] = max(int(z_lo[2]), k0 - a), min(int(z_hi[2]), k1 - a)
        if z_hi[2] <= z_lo[2]:
            return empty
        # ... and the counted voxels they depend on.
        s_lo, s_hi = np.maximum(z_lo - r, 0), np.minimum(z_hi + r, shape)
        src = unseen[s_lo[0]:s_hi[0], s_lo[1]:s_hi[1], s_lo[2]:s_hi[2]]
        if src.any():
            o_lo, o_hi = z_lo - s_lo, z_hi - s_lo
            grown = ndimage.binary_dilation(src, structure=self._unseen_ball)[
                o_lo[0]:o_hi[0], o_lo[1]:o_hi[1], o_lo[2]:o_hi[2]]
        else:
            grown = np.zeros(tuple((z_hi - z_lo).tolist()), dtype=bool)
        box = self._unseen_zone[z_lo[0]:z_hi[0], z_lo[1]:z_hi[1], a + z_lo[2]:a + z_hi[2]]
        flips = np.argwhere(grown != box)
        if flips.size == 0:
            return empty
        box[...] = grown
        flips += np.array([z_lo[0], z_lo[1], a + z_lo[2]])
        return self.map.grid.flat(flips)

    def _replan(self, t: float, state: VehicleState) -> None:
        with self.times.stage("replan"):
            self._replan_timed(t, state)

    def _replan_timed(self, t: float, state: VehicleState) -> None:
        gp = self.params
        self._next_replan_t = t + 1.0 / gp.replan_rate_hz
        self._replan_now = False
        self.counters.replans += 1
        if self._unseen_version != self.map.version:
            zone_changed = self._update_unseen_zone()
            if zone_changed.size:
                self._pending_o.append(zone_changed)
        if self._pending_o:
            changed = np.unique(np.concatenate(self._pending_o))
            self._pending_o.clear()
            with self.times.stage("map_to_planner"):
                self.planner.update_map(self.map.distance_grid(), changed, self._shelter(),
                                        self._banded_block)
        self._refresh_snapshot()
        pos = np.asarray(state.position_enu_m, dtype=float)
        mission = self._resume
        if mission is Phase.RETURN:
            self._replan_return(t, state, pos)
            return
        need_goal = self.goal_enu_m is None or self.goals.goal_detected(self.map)
        if not need_goal and self._goal_voxel is not None:
            here = self.map.grid.index_of(pos.reshape(1, 3))[0]
            need_goal = bool(np.array_equal(here, self._goal_voxel))
        if not need_goal and t - self._goal_t0 > gp.goal_timeout_s:
            self.counters.goal_timeouts += 1
            need_goal = True
        if not need_goal and self._path_done(t, pos):
            if self._goal_view and not self._faced and self._follower is not None:
                # Arrived (not a path dropped on the way, at speed: that is a new goal). The
                # turn holds the vehicle where it starts, so it starts once the MPC has
                # brought the vehicle to rest at the path's end.
                if float(np.linalg.norm(state.vel_enu_m_s)) < LOOK_START_SPEED_M_S:
                    self._face_target(t, pos)
                return
            need_goal = True
        for _ in range(gp.max_goal_retries):
            if need_goal:
                direction = _direction_of(state)
                with self.times.stage("goal_selection"):
                    choice = self.goals.select(self.map, self._plan_start(pos), direction,
                                               self.planner.graph.traversable_grid())
                if choice is None:
                    self.events["covered"] = t
                    self._start_phase(Phase.RETURN, t, state)
                    self._replan_return(t, state, pos)
                    return
                self.counters.goals += 1
                self.goal_enu_m = np.asarray(choice.goal_enu_m, dtype=float).copy()
                self._goal_voxel = np.asarray(choice.goal_voxel).copy()
                self._goal_view = bool(getattr(choice, "viewpoint", False))
                if self._goal_view:
                    self.events.setdefault("views", t)  # the first viewpoint goal
                self._faced = False
                self._goal_t0 = t
                self._clear_path()
                need_goal = False
            if self.path is not None and not self._path_blocked():
                return
            outcome = self._plan_to(self.goal_enu_m, t, state, pos)
            if outcome != "unreachable":
                return
            need_goal = True

    def _refresh_snapshot(self) -> None:
        """Bring the MPC's map copy (and its obstacle view) up to the map, if it changed."""
        if self._snapshot.version != self.map.version:
            self.map.distance_grid()  # computed once, carried into the copy
            self._snapshot = copy.deepcopy(self.map)
            self._obstacles = _SeenObstacles(self._snapshot, self._unseen_layers,
                                             self._cover_view())

    def _shelter(self) -> np.ndarray | None:
        """The distance to cover κ is taken of (None: the planner's own distance field)."""
        if self.cover is None:
            return None
        self.cover.sync(self.map)
        return self.cover.distance_grid()

    def _cover_view(self) -> CoverView | None:
        if self.cover is None:
            return None
        self.cover.sync(self.map)
        return self.cover.view()

    def _replan_return(self, t: float, state: VehicleState, pos: np.ndarray) -> None:
        gp = self.params
        speed = float(np.linalg.norm(state.vel_enu_m_s))
        # Home, or, home being unreachable, the spot chosen to land at instead.
        target = self.home_enu_m if self._land_spot is None else self._land_spot
        dist = float(np.linalg.norm(pos - target))
        # Home reached: at rest within the tolerance, or at the end of the path home within
        # twice that (a vehicle that settles just outside must not circle for ever). At the
        # path's end the MPC is still bringing the vehicle to rest on the home point (its
        # clock runs ahead of the vehicle): landing there and then started 0.2-0.3 m short,
        # and the FC's LAND descends where it starts. So wait for rest, or HOME_SETTLE_S.
        # At rest means slow for HOME_REST_S: the turn-around of an overshoot is slow too
        # (generated world 7: it came in at 0.45 m/s and stood 0.1 m past the home point).
        if speed < HOME_REST_SPEED_M_S and dist < gp.home_tolerance_m:
            if self._rest_t0 is None:
                self._rest_t0 = t
        else:
            self._rest_t0 = None
        rested = self._rest_t0 is not None and t - self._rest_t0 >= HOME_REST_S - 1e-6
        if self._path_done(t, pos) and dist < 2.0 * gp.home_tolerance_m:
            if self._settle_t0 is None:
                self._settle_t0 = t
            if rested or t - self._settle_t0 >= HOME_SETTLE_S:
                self.phase = Phase.LAND
                self._clear_path()
            return
        self._settle_t0 = None
        if rested:
            self.phase = Phase.LAND
            self._clear_path()
            return
        if self.path is not None and not self._path_blocked() and not self._path_done(t, pos):
            return
        outcome = self._plan_to(target, t, state, pos)
        if outcome == "unreachable" and self._land_spot is None:
            # Home cannot be reached: land away from it, where nothing lies under the vehicle
            # (the office with a noisy camera: it found home walled off over a desk, came
            # down on the desk). The ground under a spot is known from the take-off.
            self.counters.landed_away += 1
            spot = self._landing_spot(pos)
            if spot is not None:
                self._land_spot = spot
                self.counters.landing_spot_moves += 1
                outcome = self._plan_to(spot, t, state, pos)
                if outcome in ("ok", "kept"):
                    return
        elif outcome == "unreachable":
            self.counters.landings_unclear += 1  # the spot too became unreachable
        if outcome == "unreachable" or (outcome == "here" and speed < 0.3):
            # Home (or the spot) cannot be reached, or we are in its voxel: land here.
            self.phase = Phase.LAND
            self._clear_path()

    def _landing_spot(self, pos: np.ndarray) -> np.ndarray | None:
        """Where to land, home being unreachable: the centre of the nearest voxel the planner
        can reach from the vehicle (at ``pos``) whose column the map has seen free down to the
        ground (the voxels above the ground's own, from the take-off's start height), and every
        column within the clearance paths keep (``planning.clearance_m`` and
        ``guidance.planning_margin_m``) and half a voxel of it. None, to land where the
        vehicle is: when its own footprint is so; when the ground is not known (a flight
        resumed in the air); or when no reachable voxel is so (counted,
        ``landings_unclear``)."""
        z0 = self._takeoff.get("z0")
        if z0 is None:
            return None
        grid = self.map.grid
        zc = grid.centers()[2]
        k_lo = int(np.searchsorted(zc, z0 + grid.voxel_size_m, side="right"))
        clear = np.zeros(self.map.shape, dtype=bool)
        if k_lo < self.map.shape[2]:
            free = self.map.state[:, :, k_lo:] == FREE
            clear[:, :, k_lo:] = np.cumprod(free, axis=2, dtype=np.uint8).astype(bool)
        # The whole footprint clear: every column within the paths' clearance (and half a
        # voxel) of the spot's (the rotors of a vehicle beside a desk overhang it). Within
        # the vehicle's radius only, a spot's nearest solid face could lie 0.05 m beyond the
        # rotors: a soak mission (generated world 7, noisy camera) that found its own
        # footprint clear so, 0.25 m beside a box's face, touched the box coming down.
        h = grid.voxel_size_m
        radius = self.config.planning.clearance_m + self.params.planning_margin_m
        n = math.ceil(radius / h + 0.5)
        o = np.arange(-n, n + 1)
        disc = np.hypot(o[:, None], o[None, :]) * h <= radius + 0.5 * h + 1e-9
        clear = ndimage.binary_erosion(clear, structure=disc[:, :, None])
        here = grid.index_of(np.asarray(pos, dtype=float).reshape(1, 3))[0]
        if grid.in_bounds(here.reshape(1, 3))[0] and clear[tuple(here)]:
            return None
        start = grid.index_of(self._plan_start(pos).reshape(1, 3))[0]
        spots = reachable_mask(self.planner.graph.traversable_grid(), start) & clear
        if not spots.any():
            self.counters.landings_unclear += 1
            return None
        centres = grid.center_of(np.argwhere(spots))
        return centres[int(np.argmin(np.linalg.norm(centres - pos, axis=1)))].copy()

    def _plan_to(self, goal: np.ndarray | None, t: float, state: VehicleState,
                 pos: np.ndarray) -> str:
        """Plan and hand a new path to the MPC: "ok", "here" (already in the goal's voxel),
        "unreachable", or "kept" (timeout / start occupied: the last path stays)."""
        if goal is None:
            return "unreachable"
        start = self._plan_start(pos)
        try:
            with self.times.stage("path"):
                plan = self.planner.plan(start, goal)
        except GoalUnreachable:
            self.counters.goal_unreachable += 1
            return "unreachable"
        except PlanTimeout:
            self.counters.plan_timeouts += 1
            return "kept"
        except StartOccupied:
            self.counters.start_occupied += 1
            return "kept"
        wps = np.asarray(plan.waypoints_enu_m, dtype=float)
        reentry = not np.array_equal(start, pos)
        if self._resume is Phase.RETURN and len(wps) >= 2:
            # The path home ends at the home point itself, not at its voxel's centre (up to
            # half a voxel's diagonal away): the vehicle lands where it took off.
            grid = self.map.grid
            ends = grid.index_of(np.stack([wps[-1], goal]))
            if np.array_equal(ends[0], ends[1]):
                wps = wps.copy()
                wps[-1] = goal
        if len(wps) < 2 and not reentry:
            return "here" if self._resume is Phase.RETURN else "unreachable"
        self._set_path(wps, plan.vertices, t, state, reentry)
        return "ok"

    def _plan_start(self, pos: np.ndarray) -> np.ndarray:
        """Where the planner and the goal selector start from: ``pos`` itself, unless its voxel
        is blocked and no 26-neighbour of it is traversable (LPA* plans out of a blocked start
        voxel only into a traversable neighbour). Then the centre of the nearest traversable
        voxel within :data:`REENTRY_M` that the vehicle's voxel has a line of sight to (no
        occupied voxel between: the path flies there first, straight), or, if none is in
        sight, the nearest one (the goal selector's reachable set must not collapse to the
        vehicle's voxel; a corridor the MPC cannot build makes it hold).

        Measured on generated world 12 (reckless, 50-voxel ties): the MPC, started from the
        measured state after a hold (braking a descent, 1.7 m/s² upward), climbed 0.35 m
        above the flight band's top voxel. From there LPA* found every goal unreachable and
        the goal selector's reachable set was the vehicle's voxel alone, so no partition was
        accessible: Algorithm 1 declared the map covered at 0.962 of the observable voxels,
        and home, "unreachable", the vehicle landed where it was."""
        graph = self.planner.graph
        grid = self.map.grid
        ijk = grid.index_of(pos.reshape(1, 3))[0]
        if not bool(grid.in_bounds(ijk.reshape(1, 3))[0]):
            return pos
        r = max(1, math.ceil(REENTRY_M / grid.voxel_size_m))
        lo = np.maximum(ijk - r, 0)
        hi = np.minimum(ijk + r + 1, np.asarray(grid.shape))
        trav = graph.traversable_grid(lo, hi)
        cells = np.argwhere(trav) + lo
        if cells.size == 0 or int(np.abs(cells - ijk).max(axis=1).min()) <= 1:
            return pos
        centres = grid.center_of(cells)
        dist = np.linalg.norm(centres - pos, axis=1)
        near = np.flatnonzero(dist <= REENTRY_M)
        if near.size == 0:
            return pos
        near = near[np.argsort(dist[near], kind="stable")]
        occupied = self.map.state[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] == OCCUPIED
        first = first_in_sight(occupied, cells[near] - lo, ijk - lo)
        self.counters.reentries += 1
        return centres[near[max(first, 0)]]

    def _set_path(self, waypoints: np.ndarray, vertices: np.ndarray, t: float,
                  state: VehicleState, reentry: bool = False) -> None:
        """Hand ``waypoints`` (the planner's, from its start voxel) to the MPC, from where the
        vehicle is (or is predicted to be). ``reentry``: the plan started from the nearest
        traversable voxel (:meth:`_plan_start`), which the path keeps as its first waypoint."""
        start = np.asarray(state.position_enu_m, dtype=float)
        vel = np.asarray(state.vel_enu_m_s, dtype=float)
        if self._pred is not None:
            start, vel = self._pred[0:3].copy(), self._pred[3:6].copy()
        pts = [start, *(waypoints if reentry else waypoints[1:])]
        progress0 = 0.0
        tp = self.config.trajectory
        speed = float(np.linalg.norm(vel))
        v_start = tp.corner_speed_fraction_min * self.mpc.nominal_speed_m_s
        if speed > v_start:
            # A run-up behind the vehicle, so the path's clock starts at the current speed
            # rather than at the slow end-of-path speed.
            run = min(1.0, (speed * speed - v_start * v_start) / (2.0 * tp.path_accel_m_s2))
            if run > 0.02:
                pts.insert(0, start - vel / speed * run)
                progress0 = run
        self.path = WaypointPath(np.asarray(pts), rest_on_end=self._resume is Phase.RETURN)
        self._follower = PathFollower(self.mpc, self.path, self._next_mpc_time(t), progress0)
        self._vertices = np.asarray(vertices)
        self._near_path = self._neighbourhood(self._vertices)
        self.counters.paths += 1

    def _on_stall(self, t: float, pos: np.ndarray) -> None:
        """Held short of unseen space, standing still: first look around where we are (a turn
        on the spot shows what the camera was turned away from); held again at the same
        place after that, creep into the unseen space at ``guidance.creep_speed_m_s`` (what
        a forward camera cannot see, straight above or below, no turn shows)."""
        looked = self._looked_at
        if (looked is None or float(np.linalg.norm(pos - looked)) > 0.5) and \
                self._turn_can_show(pos):
            self.counters.look_arounds += 1
            self._looked_at = pos.copy()
            self._look = {"t0": t}
            return
        if self._creep is None and self._follower is not None:
            self.counters.creeps += 1
            self._creep = (t, self._follower.progress_at(t))

    def _face_target(self, t: float, pos: np.ndarray) -> None:
        """At a viewpoint goal with its target still unmapped: turn on the spot to face the
        target (the path ends there heading along its last leg, which need not point at it)."""
        assert self._goal_voxel is not None
        self._faced = True
        self.counters.view_turns += 1
        d = self.map.grid.center_of(self._goal_voxel.reshape(1, 3))[0] - pos
        self._look = {"t0": t, "face": math.atan2(d[1], d[0])}

    def _look_step(self, t: float, state: VehicleState) -> Setpoint:
        """One step of a look-around: turn ``guidance.initial_scan_rad`` (at least a full
        turn) on the spot at the scan rate, then go on along the path (replanned if what was
        seen blocks it). A look that faces a viewpoint's target (:meth:`_face_target`) turns
        the short way until the target is mapped, or the turn has swept the camera's
        horizontal field of view across it."""
        gp = self.params
        look = self._look
        face = look.get("face")
        if "yaw0" not in look:
            yaw0 = state.euler_rad()[2]
            look["yaw0"] = yaw0
            look["sign"] = 1.0
            self._hold_pos = np.asarray(state.position_enu_m, dtype=float).copy()
            point = self._unseen_point
            if face is not None:
                off = (face - yaw0 + math.pi) % (2.0 * math.pi) - math.pi
                look["sign"] = -1.0 if off < 0.0 else 1.0
                look["limit"] = abs(off) + math.radians(self.config.camera.hfov_deg) / 2.0
            elif point is not None:  # turn the short way toward what it waits to see
                d = np.asarray(point, dtype=float) - self._hold_pos
                off = (math.atan2(d[1], d[0]) - yaw0 + math.pi) % (2.0 * math.pi) - math.pi
                look["sign"] = -1.0 if off < 0.0 else 1.0
            self._setpoints = []
            self._pred = None
        turned = gp.scan_yaw_rate_rad_s * (t - look["t0"])
        if face is not None:
            opened = self.goals.goal_detected(self.map) or turned >= look["limit"]
        elif t >= look.get("next_check", -math.inf):  # the way ahead opened: stop turning
            look["next_check"] = t + self._period
            if self._follower is not None and self.path is not None:
                self._refresh_snapshot()
            opened = self._follower is None or self._way_open(look["t0"])
        else:
            opened = False
        if opened or turned >= max(gp.initial_scan_rad, 2.0 * math.pi):
            self._look = {}
            self._hold_yaw = look["yaw0"] + look["sign"] * turned
            if self._follower is not None:  # the path's clock stood still meanwhile
                self._follower.held_s += t - look["t0"]
            self._replan_now = True  # the path stays unless what was seen blocks it
            self._mpc_t0, self._mpc_n = t, 0
            return self.step(t, state)
        assert self._hold_pos is not None
        sign = look["sign"]
        return _kinematic_setpoint(t, self._hold_pos, np.zeros(3), look["yaw0"] + sign * turned,
                                   sign * gp.scan_yaw_rate_rad_s, self.config)

    def _turn_can_show(self, pos: np.ndarray) -> bool:
        """Whether the first unseen point on the path lies within the camera's vertical field
        of view from ``pos`` (then a turn on the spot can show it; straight above or below,
        no turn does)."""
        point = self._unseen_point
        if point is None:
            return True
        d = np.asarray(point, dtype=float) - pos
        half = math.radians(self.config.camera.vfov_deg) / 2.0
        return abs(float(d[2])) <= math.tan(half) * float(np.hypot(d[0], d[1]))

    def _blind_limit(self, t: float, state: VehicleState) -> float | None:
        """Do not run ahead of the camera: while the path ahead (its direction over the next
        metre) lies outside the camera's horizontal field of view, the MPC may plan no farther
        than ``BLIND_STEP_M`` beyond the progress due now, so the vehicle waits for its yaw to
        turn instead of flying fast where it does not look (office, tactical: a contact at
        1.9 m/s with the camera 90 degrees off). None when the path ahead is in view."""
        follower, path = self._follower, self.path
        assert follower is not None and path is not None
        s_now = follower.progress_at(t)
        if s_now >= path.length_m - 1e-9:
            return None
        a = path.at(np.array([s_now]))[0]
        b = path.at(np.array([min(s_now + 1.0, path.length_m)]))[0]
        d = b - a
        if float(np.hypot(d[0], d[1])) < 0.3:  # climbing or descending: no heading to face
            return None
        yaw = state.euler_rad()[2]
        off = (math.atan2(d[1], d[0]) - yaw + math.pi) % (2.0 * math.pi) - math.pi
        if abs(off) <= math.radians(self.config.camera.hfov_deg) / 2.0:
            return None
        return s_now + BLIND_STEP_M

    def _way_open(self, t_held: float) -> bool:
        """Whether the path ahead of the progress held at ``t_held`` is seen for at least a
        stopping distance plus the collision radius (the end of a look-around)."""
        assert self._follower is not None and self.path is not None
        limit = self._unseen_limit(t_held)
        if limit is None:
            return True
        tp = self.config.trajectory
        stop_m = tp.max_speed_m_s ** 2 / (2.0 * tp.path_accel_m_s2)
        return limit >= min(self._follower.progress_at(t_held) + stop_m, self.path.length_m)

    def _ball_offsets(self, r: float) -> np.ndarray:
        """Voxel offsets (K, 3) whose centres lie within ``r`` [m] of a voxel centre (with the
        vehicle's radius, ``planning.vehicle_radius_m``: its footprint)."""
        h = self.map.grid.voxel_size_m
        n = math.ceil(r / h)
        o = np.arange(-n, n + 1)
        ijk = np.stack(np.meshgrid(o, o, o, indexing="ij"), axis=-1).reshape(-1, 3)
        return ijk[np.linalg.norm(ijk * h, axis=1) <= r + 1e-9]

    def _clear_footprint(self, pos: np.ndarray) -> None:
        """The space the vehicle occupies is free: its unexplored voxels there become FREE
        (done on resuming in the air, from a checkpoint that may predate the last views, so
        the vehicle is not boxed in by unseen space it stands in; and while creeping, so the
        way it crept is seen free on the way back)."""
        grid = self.map.grid
        here = grid.index_of(np.asarray(pos, dtype=float).reshape(1, 3))[0]
        ijk = here + self._footprint
        ijk = ijk[grid.in_bounds(ijk)]
        if ijk.size == 0:
            return
        unseen = self.map.state[ijk[:, 0], ijk[:, 1], ijk[:, 2]] == UNEXPLORED
        if unseen.any():
            self.map.set_state(ijk[unseen], FREE)

    def _unseen_limit(self, t: float, pos: np.ndarray | None = None) -> float | None:
        """The arc length along the path the MPC may plan to (``guidance.
        stop_short_of_unseen``), over the samples (every half voxel, from the progress due now,
        or from the vehicle's position ``pos`` along the path if that is behind it, to as far
        as a horizon can reach): ``trajectory.collision_radius_m`` before the first
        sample whose voxel is unexplored (it may lie behind the progress due now: the follower
        then holds where it is), and short of the first sample nearer than that radius to an
        unexplored voxel of the flight band (:meth:`_unseen_nearby`: the vehicle does not
        close in on space it has not seen, beside the path as well as on it); None if there
        is neither."""
        follower, path = self._follower, self.path
        assert follower is not None and path is not None
        tp = self.config.trajectory
        grid = self.map.grid
        s_now = follower.progress_at(t)
        reach = tp.horizon_steps * tp.dt_s * tp.max_speed_m_s + tp.collision_radius_m
        s_to = min(path.length_m, s_now + reach)
        step = 0.5 * grid.voxel_size_m
        s_from = s_now if pos is None else min(s_now, path.project(pos, s_now - 1.0, s_now))
        samples = np.arange(s_from, s_to + 1e-9, step)
        if samples.size == 0:
            return None
        points = path.at(samples)
        ijk = np.clip(grid.index_of(points), 0, np.asarray(grid.shape) - 1)
        unseen = self._snapshot.state[ijk[:, 0], ijk[:, 1], ijk[:, 2]] == UNEXPLORED
        limit: float | None = None
        if unseen.any():
            k = int(np.argmax(unseen))
            limit = float(samples[k]) - tp.collision_radius_m
            self._unseen_point = points[k].copy()
        near = (self._unseen_nearby(points, ijk) if self.params.stop_short_of_unseen_beside
                else None)
        if near is not None:
            k, voxel_centre = near
            beside = float(samples[k]) - step
            if limit is None or beside < limit:
                limit = beside
                self._unseen_point = voxel_centre
        if limit is None:
            self._creep = None
            return None
        if self._creep is not None:
            t0, s0 = self._creep
            limit = max(limit, s0 + self.params.creep_speed_m_s * (t - t0))
        return limit

    def _unseen_nearby(self, points: np.ndarray, ijk: np.ndarray
                       ) -> tuple[int, np.ndarray] | None:
        """The first of the path samples ``points`` (S, 3) (voxels ``ijk``; the first is where
        the vehicle is due or is) that lies nearer than ``trajectory.collision_radius_m`` to an
        unexplored voxel centre of the flight band (or, for a goal whose first path starts
        nearer than that, nearer than that start, less half a voxel, and at least the
        planner's clearance), and that voxel's centre (3,); None if none does. The own
        voxel's rule of :meth:`_unseen_limit` covers a sample inside unexplored space.

        The planner and the MPC keep their distance from occupied voxels only; a face the
        camera has not seen is free space to them (generated world 4, reckless: the path's
        last 0.3 m went back toward a box face the camera, turned away, had not seen, its end
        0.4 m from the face's voxel centres, and the vehicle hit it at 0.45 m/s)."""
        grid = self.map.grid
        radius = self.config.trajectory.collision_radius_m
        h = grid.voxel_size_m
        # The voxels within reach of any sample's voxel (consecutive samples share voxels),
        # then the distances from every sample to the unexplored ones among them.
        # (Unique voxels by flat index: the same lexicographic order as np.unique(axis=0).)
        own = _unique_voxels(ijk, grid.shape)
        cells = (own[:, None, :] + self._near_offsets[None, :, :]).reshape(-1, 3)
        shape = np.asarray(grid.shape)
        cells = cells[np.all((cells >= 0) & (cells < shape), axis=1)]
        state = self._snapshot.state
        unseen = ((state[cells[:, 0], cells[:, 1], cells[:, 2]] == UNEXPLORED)
                  & ~self._out_of_band[cells[:, 2]])
        found = _unique_voxels(cells[unseen], grid.shape)
        centres = grid.origin + (found + 0.5) * h
        if len(found):
            dist = np.linalg.norm(centres[None, :, :] - points[:, None, :], axis=2)
            nearest = dist.min(axis=1)
        else:
            dist, nearest = np.empty((len(points), 0)), np.full(len(points), np.inf)
        ref = self._near_ref
        if ref is None or ref[0] is not self.goal_enu_m:
            # Set once a goal, where its first path starts: a threshold taken afresh at each
            # progress (or each replanned path) would let the vehicle, held at the limit, edge
            # in and lower it tick by tick. Never below the planner's clearance.
            start = nearest[0] - 0.5 * h
            ref = (self.goal_enu_m, radius if nearest[0] >= radius
                   else max(start, self.config.planning.clearance_m))
            self._near_ref = ref
        hits = np.flatnonzero(nearest < ref[1])
        if hits.size == 0:
            return None
        k = int(hits[0])
        return k, centres[int(np.argmin(dist[k]))].copy()

    def _clear_path(self) -> None:
        self._stalled_since = None
        self._creep = None
        self.path = None
        self._follower = None
        self._vertices = None
        self._near_path = None

    def _path_blocked(self) -> bool:
        if self._vertices is None:
            return True
        weights = self.planner.graph.weight_np[self._vertices[1:]]
        blocked = bool(np.any(np.isinf(weights)))
        if blocked:
            self.counters.blocked_paths += 1
        return blocked

    def _path_done(self, t: float, pos: np.ndarray) -> bool:
        if self._follower is None or self.path is None:
            return True
        if self._stalled_since is not None and \
                t - self._stalled_since >= self.params.unseen_stall_s:
            self._stalled_since = None
            self._on_stall(t, pos)
        end = self.path.points_enu_m[-1]
        return self._follower.finished(t) and float(np.linalg.norm(pos - end)) < 0.5

    def _neighbourhood(self, vertices: np.ndarray) -> np.ndarray:
        """A flat boolean mask (n_voxels,) of the voxels within the clearance (plus one voxel)
        of a path."""
        grid = self.map.grid
        ijk = self.planner.graph.ijk_of_vertex(vertices)
        r = math.ceil(self.config.planning.clearance_m / grid.voxel_size_m) + 1
        d = np.arange(-r, r + 1)
        offs = np.stack(np.meshgrid(d, d, d, indexing="ij"), axis=-1).reshape(-1, 3)
        near = (ijk[:, None, :] + offs[None, :, :]).reshape(-1, 3)
        near = near[grid.in_bounds(near)]
        mask = np.zeros(grid.n_voxels, dtype=bool)
        mask[grid.flat(near)] = True
        return mask

    # ----------------------------------------------------------------------------------------
    # MPC tick and setpoints
    # ----------------------------------------------------------------------------------------

    def _next_mpc_time(self, t: float) -> float:
        return self._mpc_t0 + self._mpc_n * self._period if self._mpc_n else t

    def _mpc_tick(self, t: float, state: VehicleState) -> None:
        if self._follower is None:
            self._hold(t, state)
            return
        pos = np.asarray(state.position_enu_m, dtype=float)
        chi0 = self._pred
        if chi0 is not None and abs(self._pred_t - t) > 1e-9:
            # Ticks were skipped: start from the last solution at this tick's time.
            sol = self.solution
            chi0 = sol.state_at(t) if sol is not None and t <= sol.end_s else None
        if chi0 is None or float(np.linalg.norm(chi0[0:3] - pos)) > \
                self.params.state_reset_distance_m:
            if chi0 is not None:
                self.counters.state_resets += 1
            chi0 = _chi_of_state(state)
            # From the measured state (after a hold, or off the plan), the path goes on from
            # where the vehicle is along it, not from where its clock ran to meanwhile.
            f = self._follower
            s_clock = f.progress_at(t)
            f.hold_at(t, f.path.project(pos, min(f.last_progress_m, s_clock) - 1.0, s_clock))
        limit = self._unseen_limit(t, pos) if self.params.stop_short_of_unseen else None
        if self.params.stop_short_of_unseen:
            blind = self._blind_limit(t, state)
            if blind is not None:
                self.counters.blind_holds += 1
                limit = blind if limit is None else min(limit, blind)
        t0 = time.perf_counter()
        sol = self._solve(t, chi0, limit)
        limit_failures = self.params.mpc_failures_to_hold
        if (sol is None and self._failures_with_this_one() >= limit_failures
                and float(np.linalg.norm(state.vel_enu_m_s)) < RECOVERY_SPEED_M_S):
            # The path is about to be given up, and the vehicle holds at rest: a hard QP
            # (feasible, but slow to converge: a start just outside a corridor face) gets one
            # patient try, so the same path, replanned, does not fail for ever.
            self.counters.mpc_recovery_solves += 1
            tp = self.config.trajectory
            sol = self._solve(t, chi0, limit, max(tp.osqp_recovery_max_iter, tp.osqp_max_iter),
                              tp.recovery_corridor_lag or None)
        spent = time.perf_counter() - t0
        self.times.add("mpc", spent)
        if sol is None:
            self.times.add("mpc_infeasible", spent)
        self.counters.mpc_corridor_retries = self.mpc.n_corridor_retries
        self.counters.mpc_paused_iterates = self.mpc.n_paused_iterates
        self._mpc_failed.append(sol is None)
        if sol is None:
            self.counters.mpc_infeasible += 1
            failures = sum(self._mpc_failed)
            prev = self.solution
            if (prev is not None and self._setpoints and self._phase_flying()
                    and failures < limit_failures
                    and t + self._period <= prev.end_s + 1e-9):
                # The last solution was feasible (corridors, limits, short of unseen space):
                # fly on along it while the next ticks retry. Braking at once from a vehicle
                # that had drifted inside the collision radius in a turn (tracking error
                # 0.1-0.15 m behind the setpoint) is what ran it into the obstacle (soak
                # worlds 7, 11, 14, 15): a step in acceleration it follows 0.1-0.2 s late.
                self.counters.mpc_kept_last += 1
                self._setpoints = prev.setpoints(self.params.setpoint_rate_hz, t_from_s=t,
                                                 duration_s=self._period + 1e-9)
                self._pred = prev.state_at(t + self._period)
                self._pred_t = t + self._period
                return
            self._pred = None
            self._hold(t, state, prev if self._phase_flying() else None)
            if failures >= limit_failures:
                self._mpc_failed.clear()
                self._clear_path()
                self._replan_now = True
            return
        self.counters.mpc_solves += 1
        if self._follower.limited:
            self.counters.unseen_holds += 1
            slow = float(np.linalg.norm(state.vel_enu_m_s)) < 0.2
            if not slow:
                self._stalled_since = None
            elif self._stalled_since is None:
                self._stalled_since = t
        else:
            self._stalled_since = None
        self.solution = sol
        self.phase = self._resume
        self._hold_pos = None
        self._setpoints = sol.setpoints(self.params.setpoint_rate_hz, t_from_s=t,
                                        duration_s=self._period + 1e-9)
        self._pred = sol.state_at(t + self._period)
        self._pred_t = t + self._period

    def _failures_with_this_one(self) -> int:
        """The failures among the last ``guidance.mpc_failure_window`` solves if the one just
        made failed (before it is recorded)."""
        kept = self.params.mpc_failure_window - 1
        return 1 + (sum(list(self._mpc_failed)[-kept:]) if kept else 0)

    def _solve(self, t: float, chi0: np.ndarray, limit: float | None,
               max_iter: int | None = None,
               corridor_lag: float | None = None) -> MpcSolution | None:
        """One MPC plan along the follower's path (None: infeasible), with ``max_iter`` and
        ``corridor_lag`` as :meth:`PathFollower.plan`; OSQP's own run time of its solves goes
        to :attr:`times` as stage ``osqp``."""
        follower = self._follower
        assert follower is not None
        rescued = follower.n_reanchored
        try:
            return follower.plan(t, chi0, self._obstacles, limit, max_iter=max_iter,
                                 corridor_lag=corridor_lag)
        except MpcInfeasible:
            return None
        finally:
            self.counters.mpc_reanchored += follower.n_reanchored - rescued
            if self.mpc.last_osqp_s is not None:
                self.times.add("osqp", self.mpc.last_osqp_s)

    def _phase_flying(self) -> bool:
        return self.phase in (Phase.EXPLORE, Phase.RETURN)

    def _hold(self, t: float, state: VehicleState, along: MpcSolution | None = None) -> None:
        """Stop and hold (the fallback of ``MpcInfeasible``): a vehicle still moving brakes at
        ``trajectory.max_accel_m_s2`` along the path of the last solution ``along`` while
        that covers the stop (:class:`PlanBraking`), else along its velocity
        (:class:`Braking`), and holds where that stops it."""
        if self._hold_pos is None:
            self._hold_yaw = state.euler_rad()[2]
            decel = self.config.trajectory.max_accel_m_s2
            brake: Braking | PlanBraking | None = None
            pos = np.asarray(state.position_enu_m, dtype=float)
            if along is not None:
                brake = PlanBraking.along(along, t, decel, self._hold_yaw, decel, pos)
            if brake is not None:
                self.counters.plan_brakes += 1
            else:
                brake = Braking(t, pos.copy(), np.asarray(state.vel_enu_m_s, dtype=float).copy(),
                                decel, self._hold_yaw)
            self._brake = brake if brake.stop_time_s > 0.0 else None
            self._hold_pos = brake.stop_position_enu_m
        if self.phase not in (Phase.TAKEOFF, Phase.LAND, Phase.DONE):
            self.phase = Phase.HOLD
        self._setpoints = []
        self._pred = None

    def _sample(self, t: float, state: VehicleState) -> Setpoint:
        if self._setpoints:
            times = [sp.time_s for sp in self._setpoints]
            k = int(np.searchsorted(times, t + 1e-9, side="right")) - 1
            return self._setpoints[max(k, 0)]
        if self._hold_pos is None:
            self._hold_pos = np.asarray(state.position_enu_m, dtype=float).copy()
            self._hold_yaw = state.euler_rad()[2]
            self._brake = None
        brake = self._brake
        if brake is not None and brake.braking_at(t):
            return brake.at(t, self.config)
        return _kinematic_setpoint(t, self._hold_pos, np.zeros(3), self._hold_yaw, 0.0,
                                   self.config)

    # ----------------------------------------------------------------------------------------

    def save_map(self, path: str | Path) -> Path:
        """Write the map: OctoMap's ``.bt`` for a path ending in ``.bt``, else tacflight's
        ``.npz`` (:func:`save_map`)."""
        return save_map(self.map, path)


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------


TOP_STAGES = ("map", "replan", "mpc")
"""The stages of :attr:`Guidance.times` that no other stage contains (``map_to_planner``,
``goal_selection`` and ``path`` run inside ``replan``; ``osqp`` and ``mpc_infeasible`` inside
``mpc``): their times add up to the time spent in timed stages."""


PLAN_BRAKE_MAX_OFFSET_M = 0.3
"""A hold brakes along the last solution's path (:class:`PlanBraking`) only while the vehicle is
within this much [m] of it (the tracking error in hard turns is 0.1-0.2 m)."""


class _StopProfile:
    """What :class:`Braking` and :class:`PlanBraking` share: a stop from ``t0_s`` that takes
    ``stop_time_s``, sampled by ``at``."""

    t0_s: float

    @property
    def stop_time_s(self) -> float:
        raise NotImplementedError

    def at(self, t_s: float, config: Config) -> Setpoint:
        raise NotImplementedError

    def braking_at(self, t_s: float) -> bool:
        """Whether it is still braking at ``t_s``."""
        return 0.0 <= t_s - self.t0_s < self.stop_time_s

    def setpoints(self, t_from_s: float, rate_hz: float, config: Config) -> list[Setpoint]:
        """The profile sampled at ``rate_hz`` from ``t_from_s`` to the stop, then the stop."""
        end = self.t0_s + self.stop_time_s
        n = max(0, math.ceil((end - t_from_s) * rate_hz - 1e-9))
        out = [self.at(t_from_s + k / rate_hz, config) for k in range(n)]
        out.append(self.at(max(end, t_from_s), config))
        return out


@dataclass(frozen=True)
class Braking(_StopProfile):
    """A stop along the velocity at a constant deceleration, then a hold where it stops: the
    setpoints of every hold (the guidance's on ``MpcInfeasible``, the daemon's failsafes and
    the end of a plan that ran out). A position step at the current position instead lets a
    tracker overshoot by 0.2 m at 0.8 m/s (into a box, on generated world 14).

    ``t0_s`` [s]: when braking starts, on the caller's clock; ``position_enu_m``,
    ``vel_enu_m_s`` (3,): the state then; ``decel_m_s2`` > 0; ``yaw_rad``: held throughout.
    Slower than ``MIN_SPEED_M_S`` it holds at once.
    """

    t0_s: float
    position_enu_m: np.ndarray
    vel_enu_m_s: np.ndarray
    decel_m_s2: float
    yaw_rad: float

    MIN_SPEED_M_S = 0.05

    @property
    def stop_time_s(self) -> float:
        """How long braking takes [s] (0 when slow enough to hold at once)."""
        speed = float(np.linalg.norm(self.vel_enu_m_s))
        return speed / self.decel_m_s2 if speed > self.MIN_SPEED_M_S else 0.0

    @property
    def stop_position_enu_m(self) -> np.ndarray:
        """Where it stops and holds (3,) [m]."""
        return (np.asarray(self.position_enu_m, dtype=float)
                + 0.5 * np.asarray(self.vel_enu_m_s, dtype=float) * self.stop_time_s)

    def at(self, t_s: float, config: Config) -> Setpoint:
        """The setpoint at ``t_s``: position, velocity and deceleration of the braking
        profile as feed-forward, then the stop point at rest."""
        tau = t_s - self.t0_s
        if self.braking_at(t_s):
            v0 = np.asarray(self.vel_enu_m_s, dtype=float)
            back = -v0 / float(np.linalg.norm(v0))
            a = self.decel_m_s2
            return _kinematic_setpoint(
                t_s, np.asarray(self.position_enu_m, dtype=float) + v0 * tau
                + 0.5 * a * tau * tau * back, v0 + a * tau * back, self.yaw_rad, 0.0, config,
                acceleration=a * back)
        return _kinematic_setpoint(t_s, self.stop_position_enu_m, np.zeros(3), self.yaw_rad,
                                   0.0, config)

@dataclass(frozen=True)
class PlanBraking(_StopProfile):
    """A stop along the path of the last MPC solution, at a constant deceleration along it,
    then a hold where it stops: the hold of ``MpcInfeasible`` while that solution still
    covers the stop. The solution kept the corridors (17); a stop along it keeps them, where
    a straight stop along the velocity (:class:`Braking`) leaves a plan that was turning
    along a corridor face: from 0.45 m to 0.26 m of an obstacle's surface at 1.1 m/s, on a
    generated world, 1.4 cm from contact.

    Build it with :meth:`along`. ``t0_s`` [s]: when braking starts; ``arc_m`` (K,): the arc
    length of the samples (strictly increasing, from 0); ``points_m``, ``tangents``,
    ``bends_1_m`` (K, 3): the plan's positions, unit tangents and dT/ds [1/m] there;
    ``speed_m_s``: the plan's speed at ``t0_s``; ``decel_m_s2`` > 0; ``yaw_rad``: held.
    """

    t0_s: float
    arc_m: np.ndarray
    points_m: np.ndarray
    tangents: np.ndarray
    bends_1_m: np.ndarray
    speed_m_s: float
    decel_m_s2: float
    yaw_rad: float

    SAMPLE_S = 0.01
    """Time step [s] of the plan's samples."""

    @classmethod
    def along(cls, solution: MpcSolution, t0_s: float, decel_m_s2: float, yaw_rad: float,
              max_lateral_m_s2: float, position_m: np.ndarray | None = None
              ) -> PlanBraking | None:
        """The stop along ``solution`` from ``t0_s``, or None where it cannot be one:
        ``t0_s`` lies outside the horizon, the vehicle at ``position_m`` (if given) is more
        than ``PLAN_BRAKE_MAX_OFFSET_M`` from the plan's point then, the plan is slower than
        ``Braking.MIN_SPEED_M_S`` there, its path from there is shorter than the stop
        (v² / 2a), or it bends so sharply that the stop's centripetal acceleration
        v² |dT/ds| would exceed ``max_lateral_m_s2`` somewhere."""
        if not solution.t0_s - 1e-9 <= t0_s < solution.end_s:
            return None
        times = np.arange(t0_s, solution.end_s + 0.5 * cls.SAMPLE_S, cls.SAMPLE_S)
        chi = solution.states_at(times)[0]
        if position_m is not None and float(np.linalg.norm(
                chi[0, 0:3] - np.asarray(position_m, dtype=float))) > PLAN_BRAKE_MAX_OFFSET_M:
            return None
        speed = float(np.linalg.norm(chi[0, 3:6]))
        if speed <= Braking.MIN_SPEED_M_S:
            return None
        points = chi[:, 0:3]
        step = np.linalg.norm(np.diff(points, axis=0), axis=1)
        keep = np.concatenate([[True], step > 1e-6])
        points = points[keep]
        arc = np.concatenate([[0.0], np.cumsum(step[keep[1:]])])
        need = speed * speed / (2.0 * decel_m_s2)
        if len(arc) < 3 or arc[-1] < need:
            return None
        tangents = np.gradient(points, arc, axis=0, edge_order=2)
        tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
        bends = np.gradient(tangents, arc, axis=0, edge_order=2)
        within = arc <= need + 1e-9
        # At arc s the stop's speed squared is v0² - 2 a s.
        lateral = (speed * speed - 2.0 * decel_m_s2 * arc[within]) * \
            np.linalg.norm(bends[within], axis=1)
        if float(np.max(lateral)) > max_lateral_m_s2:
            return None
        return cls(t0_s, arc, points, tangents, bends, speed, decel_m_s2, yaw_rad)

    @property
    def stop_time_s(self) -> float:
        """How long braking takes [s]."""
        return self.speed_m_s / self.decel_m_s2

    def _at_arc(self, s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        def interp(values: np.ndarray) -> np.ndarray:
            return np.array([np.interp(s, self.arc_m, values[:, i]) for i in range(3)])

        tangent = interp(self.tangents)
        return interp(self.points_m), tangent / float(np.linalg.norm(tangent)), \
            interp(self.bends_1_m)

    @property
    def stop_position_enu_m(self) -> np.ndarray:
        """Where it stops and holds (3,) [m]: v² / 2a along the plan's path."""
        return self._at_arc(self.speed_m_s * self.stop_time_s / 2.0)[0]

    def at(self, t_s: float, config: Config) -> Setpoint:
        """The setpoint at ``t_s``: the plan's point at the stop's arc length, the speed
        along its tangent and the deceleration plus the centripetal v² dT/ds as
        feed-forward, then the stop point at rest."""
        if not self.braking_at(t_s):
            return _kinematic_setpoint(t_s, self.stop_position_enu_m, np.zeros(3),
                                       self.yaw_rad, 0.0, config)
        tau = max(t_s - self.t0_s, 0.0)
        v = self.speed_m_s - self.decel_m_s2 * tau
        point, tangent, bend = self._at_arc(self.speed_m_s * tau
                                            - 0.5 * self.decel_m_s2 * tau * tau)
        return _kinematic_setpoint(t_s, point, v * tangent, self.yaw_rad, 0.0, config,
                                   acceleration=-self.decel_m_s2 * tangent + v * v * bend)


BLIND_STEP_M = 0.25
"""How far [m] the MPC may plan along a path whose direction lies outside the camera's view."""


class _SeenObstacles:
    """The obstacle query the MPC sees: the map snapshot's O, plus (for the collision
    constraints (17) only) the unexplored voxels above the flight band (``guidance.
    unseen_above_band_is_obstacle``); r_O of the blend (22) is the cover's nearest point
    (``guidance.cover_in_band_only``; O's when ``cover`` is None), d2(·, O) of the distance
    bands (24)-(26) stays O's (see that parameter)."""

    def __init__(self, snapshot: VoxelMap, layers: np.ndarray,
                 cover: CoverView | None = None) -> None:
        self._map = snapshot
        self._shelter: VoxelMap | CoverView = snapshot if cover is None else cover
        self._layers = layers
        self._any = bool(layers.any())
        self.version = snapshot.version

    def obstacle_points_in_box(self, lo_m: np.ndarray, hi_m: np.ndarray) -> np.ndarray:
        points = self._map.obstacle_points_in_box(lo_m, hi_m)
        if not self._any:
            return points
        unseen = self._map.points_in_box(lo_m, hi_m, UNEXPLORED, self._layers)
        return np.concatenate([points, unseen]) if len(unseen) else points

    def nearest_obstacle_point(self, points_m: np.ndarray) -> np.ndarray:
        return self._shelter.nearest_obstacle_point(points_m)

    def obstacle_distance(self, points_m: np.ndarray) -> np.ndarray:
        return self._map.obstacle_distance(points_m)


def _unique_voxels(ijk: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """The distinct voxels (M, 3) of in-grid indices ``ijk`` (K, 3), in lexicographic order
    (as ``np.unique(ijk, axis=0)``, through the flat indices, which is much cheaper)."""
    flat = np.unique((ijk[:, 0] * shape[1] + ijk[:, 1]) * shape[2] + ijk[:, 2])
    return np.stack(np.unravel_index(flat, shape), axis=-1).astype(ijk.dtype, copy=False)


def _direction_of(state: VehicleState) -> np.ndarray:
    """Direction of motion (3,): the velocity, or the heading when hovering."""
    vel = np.asarray(state.vel_enu_m_s, dtype=float)
    speed = float(np.linalg.norm(vel))
    if speed > 0.3:
        return vel / speed
    yaw = state.euler_rad()[2]
    return np.array([math.cos(yaw), math.sin(yaw), 0.0])


def _chi_of_state(state: VehicleState) -> np.ndarray:
    """χ (14,) from a measured state (jerk 0, acceleration if known)."""
    rates = np.asarray(state.body_rates_rad_s, dtype=float)
    yaw_rate = float((state.rotation() @ rates)[2])
    acc = None if state.acc_enu_m_s2 is None else np.asarray(state.acc_enu_m_s2, dtype=float)
    return chi_from_kinematics(np.asarray(state.position_enu_m, dtype=float),
                               np.asarray(state.vel_enu_m_s, dtype=float),
                               state.euler_rad()[2], yaw_rate, acc)


def _kinematic_setpoint(t: float, position: np.ndarray, velocity: np.ndarray, yaw: float,
                        yaw_rate: float, config: Config,
                        acceleration: np.ndarray | None = None) -> Setpoint:
    """A :class:`Setpoint` at a position with velocity (and acceleration) feed-forward; its
    attitude and thrust fields are those of a level hover (informative only)."""
    veh = config.vehicle
    hover = veh.mass_kg * GRAVITY_M_S2
    return Setpoint(
        time_s=t,
        position_enu_m=np.asarray(position, dtype=float).copy(),
        vel_enu_m_s=np.asarray(velocity, dtype=float).copy(),
        acc_enu_m_s2=np.zeros(3) if acceleration is None else
        np.asarray(acceleration, dtype=float).copy(),
        yaw_rad=float(yaw),
        yaw_rate_rad_s=float(yaw_rate),
        thrust_n=hover,
        quat_wxyz=quat_from_euler(0.0, 0.0, float(yaw)),
        roll_rad=0.0,
        pitch_rad=0.0,
        body_rates_rad_s=np.array([0.0, 0.0, float(yaw_rate)]),
        rotor_thrusts_n=np.full(4, hover / 4.0),
    )


def save_map(voxel_map: VoxelMap, path: str | Path) -> Path:
    """Save a map. A path ending in ``.bt``: an OctoMap binary tree of the voxel states, for
    ``octovis`` (:func:`~tacflight.mapping.octomap_bt.encode_bt`; states only, and
    :func:`load_map` does not read it). Any other: ``.npz`` (the suffix made so), with
    ``format_version``, ``state`` (nx, ny, nz) uint8, ``log_odds`` (nx, ny, nz) float32,
    ``origin_m`` (3,), ``voxel_size_m``, ``bounds_min_m``, ``bounds_max_m`` and the log-odds
    parameters. Returns the path written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".bt":
        path.write_bytes(encode_bt(voxel_map.state, voxel_map.grid.origin,
                                   voxel_map.voxel_size_m))
        return path
    if path.suffix != ".npz":
        path = path.with_suffix(".npz")
    p = voxel_map.params
    np.savez_compressed(
        path,
        format_version=np.int64(MAP_FORMAT_VERSION),
        state=np.asarray(voxel_map.state),
        log_odds=np.asarray(voxel_map.log_odds),
        origin_m=voxel_map.grid.origin,
        voxel_size_m=np.float64(voxel_map.voxel_size_m),
        bounds_min_m=np.asarray(p.bounds_min_m, dtype=float),
        bounds_max_m=np.asarray(p.bounds_max_m, dtype=float),
        log_odds_params=np.array([p.log_odds_hit, p.log_odds_miss, p.log_odds_min,
                                  p.log_odds_max, p.hit_offset_m]),
    )
    return path


def load_map(path: str | Path) -> VoxelMap:
    """Load a map written by :func:`save_map`. The voxel states are restored exactly; each
    explored voxel's log-odds is set to the clamp on its side (``VoxelMap.set_state``), so
    later frames override it as they would a long-observed voxel. Raises ``ValueError`` for
    an unknown format version or inconsistent arrays."""
    with np.load(Path(path)) as data:
        version = int(data["format_version"])
        if version != MAP_FORMAT_VERSION:
            raise ValueError(f"{path}: map format version {version} is not supported "
                             f"(expected {MAP_FORMAT_VERSION})")
        hit, miss, lo, hi, offset = (float(v) for v in data["log_odds_params"])
        params = MapParams(
            voxel_size_m=float(data["voxel_size_m"]),
            bounds_min_m=tuple(float(v) for v in data["bounds_min_m"]),  # type: ignore[arg-type]
            bounds_max_m=tuple(float(v) for v in data["bounds_max_m"]),  # type: ignore[arg-type]
            log_odds_hit=hit, log_odds_miss=miss, log_odds_min=lo, log_odds_max=hi,
            hit_offset_m=offset,
        )
        state = np.asarray(data["state"])
    vmap = VoxelMap(params)
    if state.shape != vmap.shape:
        raise ValueError(f"{path}: state has shape {state.shape}, the bounds give {vmap.shape}")
    for value in (FREE, OCCUPIED):
        ijk = np.argwhere(state == value)
        if len(ijk):
            vmap.set_state(ijk, value)
    return vmap


def distance_reach_m(config: Config, cover: bool) -> float:
    """How far [m] the guidance reads the distance field of O, and what it caps the map's
    field at (:class:`~tacflight.mapping.VoxelMap` ``distance_cap_m``): beyond it every reader
    answers as it would at any larger distance, so the capped field flies the same mission.

    * LPA*'s weights (:func:`~tacflight.planning.cost.node_weights`) read d2 less
      ``guidance.planning_margin_m`` (:meth:`Guidance._banded`): for blocking up to the
      clearance plus half a voxel, and for κ up to μ7 unless κ is taken of the distance to
      ``cover`` (:class:`~tacflight.mapping.cover.CoverField`, ``guidance.cover_in_band_only``).
    * The MPC's final condition (25) reads d2(r̂_{k+ν_s}, O) from a point, through its voxel,
      up to μ16 (constant beyond): a voxel beyond the cap puts the point at least the cap
      less √3/2 voxel away.

    One voxel more on top of the larger of the two.
    """
    h = config.map.voxel_size_m
    planner = blocking_distance_m(config.planning, h)
    if not cover:
        planner = max(planner, config.planning.shelter_max_m)
    planner += config.guidance.planning_margin_m
    mpc = config.trajectory.open_distance_m + math.sqrt(3.0) / 2.0 * h
    return max(planner, mpc) + h


def cover_reach_m(config: Config) -> float:
    """How far [m] the guidance reads the distance to cover, and what it caps the cover field
    at: κ of (5) reads it up to μ7 (1 beyond), and r_O of (22) at any distance, unless the
    MPC's blend ignores r_O (μ13 = 1, the reckless trajectories: r̃ is then the stride's end
    waypoint alone). So μ7 for those, +inf otherwise."""
    if config.trajectory.coast_blend >= 1.0:
        return config.planning.shelter_max_m
    return math.inf


def _view_cone(config: Config) -> ViewCone | None:
    """The camera's view cone for viewpoint goals (``guidance.view_goals``), or None."""
    gp, cam = config.guidance, config.camera
    if not gp.view_goals:
        return None
    half = math.radians(cam.vfov_deg) / 2.0 * gp.view_fov_fraction
    return ViewCone(slope=math.tan(half), range_m=cam.max_range_m * gp.view_fov_fraction,
                    width_slope=math.tan(math.radians(cam.hfov_deg) / 2.0),
                    height_slope=math.tan(math.radians(cam.vfov_deg) / 2.0),
                    sight_range_m=cam.max_range_m)
