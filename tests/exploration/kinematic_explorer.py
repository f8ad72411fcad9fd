"""A kinematic explorer for tests: Algorithm 1 goals, LPA* paths, a depth camera, no dynamics.

The vehicle moves at a constant step along the planner's waypoints, looking along its direction
of motion; after every step it renders a depth frame of the world, integrates it into the map,
repairs the planner with the map's changes and replans (incrementally) to the current goal. A
new goal is selected whenever the goal voxel has been mapped, the vehicle has reached the goal's
voxel, or the planner reports the goal unreachable. Stops when Algorithm 1 reports coverage, or
at a step budget.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sitl.camera import DepthCamera
from sitl.world import World
from tacflight.exploration import GoalSelector
from tacflight.mapping import VoxelMap
from tacflight.messages import Pose
from tacflight.params import CameraParams, ExplorationParams, MapParams, PlanningParams
from tacflight.planning import GoalUnreachable, LpaStarPlanner, PlanTimeout


@dataclass
class ExplorationRun:
    """What one run produced. ``track_m``: (K, 3) positions flown [m]."""

    track_m: np.ndarray
    goals: int
    covered: bool
    steps: int
    coverage: float
    retired_boxes: int
    unreachable: int
    goal_points_m: list = field(default_factory=list)

    @property
    def distance_m(self) -> float:
        return float(np.sum(np.linalg.norm(np.diff(self.track_m, axis=0), axis=1)))


def explore(
    world: World,
    exploration: ExplorationParams,
    planning: PlanningParams,
    *,
    voxel_size_m: float = 0.2,
    camera: CameraParams | None = None,
    step_m: float = 0.2,
    max_steps: int = 3000,
    initial_turn_frames: int = 8,
) -> ExplorationRun:
    """Explore ``world`` with the kinematic vehicle; see the module docstring."""
    camera = camera or CameraParams(width_px=64, height_px=48, max_range_m=6.0)
    lo, hi = world.map_bounds(voxel_size_m)
    vm = VoxelMap(MapParams(voxel_size_m=voxel_size_m).with_bounds(lo, hi))
    cam = DepthCamera(camera, world, seed=0)
    planner = LpaStarPlanner(vm.grid, planning)
    selector = GoalSelector(exploration, vm.grid)
    position = np.asarray(world.start_m, dtype=float)
    yaw = world.start_yaw_rad
    direction = np.array([math.cos(yaw), math.sin(yaw), 0.0])

    def look(pos: np.ndarray, yaw_rad: float) -> None:
        update = vm.integrate(cam.frame(Pose.from_yaw(pos, yaw_rad)), Pose.from_yaw(pos, yaw_rad))
        planner.update_from_map(vm, update)

    # Take-off: turn on the spot once, as a real mission would before its first goal.
    for i in range(initial_turn_frames):
        look(position, yaw + 2.0 * math.pi * i / initial_turn_frames)
    track = [position.copy()]
    goal = None
    goals = 0
    unreachable = 0
    covered = False
    steps = 0
    goal_points = []
    need_goal = True
    while steps < max_steps:
        if need_goal or selector.goal_detected(vm):
            trav = planner.graph.traversable_grid()
            choice = selector.select(vm, position, direction, trav)
            if choice is None:
                covered = True
                break
            goal = choice.goal_enu_m
            goal_points.append(goal.copy())
            goals += 1
            need_goal = False
        try:
            plan = planner.plan(position, goal)
        except (GoalUnreachable, PlanTimeout):
            unreachable += 1
            need_goal = True
            continue
        wps = plan.waypoints_enu_m
        if len(wps) < 2:
            need_goal = True  # in the goal's voxel: the attempt is over
            continue
        # Advance step_m along the waypoint polyline.
        left = step_m
        pos = position.copy()
        for target in wps[1:]:
            seg = target - pos
            d = float(np.linalg.norm(seg))
            if d >= left:
                pos = pos + seg * (left / d)
                left = 0.0
                break
            pos = target.copy()
            left -= d
        move = pos - position
        if np.linalg.norm(move[:2]) > 1e-9:
            direction = move / np.linalg.norm(move)
            yaw = math.atan2(move[1], move[0])
        position = pos
        track.append(position.copy())
        steps += 1
        look(position, yaw)
    free_obs, occ_obs = world.observable(vm.grid)
    observable = free_obs | occ_obs
    coverage = float(np.count_nonzero(observable & vm.explored) / np.count_nonzero(observable))
    return ExplorationRun(
        track_m=np.asarray(track),
        goals=goals,
        covered=covered,
        steps=steps,
        coverage=coverage,
        retired_boxes=selector.boxes_retired,
        unreachable=unreachable,
        goal_points_m=goal_points,
    )
