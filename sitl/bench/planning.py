"""Replan after every map update with incremental LPA* and with from-scratch A*, and compare.

A fly-through of a bundled world (:func:`sitl.flythrough.flythrough_poses`) is rendered frame by
frame and integrated into a :class:`~tacflight.mapping.VoxelMap`, so the map grows as it would
in flight. After each frame the vehicle (at the frame's pose) replans to one fixed goal, the
last point of the whole tour (``--frames`` limits how much of the tour is replayed):

* **LPA***: :meth:`LpaStarPlanner.update_map` with the frame's O changes (the incremental weight
  update) then :meth:`LpaStarPlanner.plan` (repair of the previous search, the vehicle having
  moved: D* Lite's k_m). Both calls are timed.
* **A***: :func:`astar_plan` from scratch on the *same* graph, costs and heuristic (the weight
  update is not charged to it). Timed.

Rendering, integration and the map's distance transform are shared and not timed. Figures:
``replans`` (updates after which both planned), ``lpa_median_ms``, ``astar_median_ms``,
``speedup`` (ratio of the medians), ``cost_mismatches`` (replans whose path costs differ by more
than 1e-9 relative, or where only one of them found a path), plus expansion counts.
"""

from __future__ import annotations

import argparse
import time
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The benchmark's flags."""
    parser.add_argument("--world", default="office", help="bundled world name or path (office)")
    parser.add_argument("--voxel", type=float, default=0.2, help="voxel size [m] (0.2)")
    parser.add_argument(
        "--frames", type=int, default=0, help="fly-through frames to replay (0: the whole tour)"
    )
    parser.add_argument("--step", type=float, default=0.25, help="fly-through step [m] (0.25)")
    parser.add_argument(
        "--config", default=None, help="config preset or file for [planning] (default params)"
    )
    parser.add_argument("--width", type=int, default=160, help="image width [px] (160)")
    parser.add_argument("--height", type=int, default=120, help="image height [px] (120)")


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Run the benchmark; returns the figures (see the module docstring)."""
    import dataclasses

    import numpy as np

    from sitl.camera import DepthCamera
    from sitl.flythrough import flythrough_poses
    from sitl.world import load_world
    from tacflight.mapping import VoxelMap
    from tacflight.params import MapParams, load_config
    from tacflight.planning import GoalUnreachable, LpaStarPlanner, astar_plan

    config = load_config(args.config)
    world = load_world(args.world)
    tour = flythrough_poses(world, voxel_size_m=args.voxel, step_m=args.step)
    goal = np.asarray(tour[-1].position_enu_m, dtype=float)
    poses = tour[: args.frames] if args.frames > 0 else tour
    camera = dataclasses.replace(config.camera, width_px=args.width, height_px=args.height)
    lo, hi = world.map_bounds(args.voxel)
    vm = VoxelMap(MapParams(voxel_size_m=args.voxel).with_bounds(lo, hi))
    cam = DepthCamera(camera, world, seed=0)
    planning = config.planning
    planner = LpaStarPlanner(vm.grid, planning)

    lpa_ms: list[float] = []
    astar_ms: list[float] = []
    lpa_exp: list[int] = []
    astar_exp: list[int] = []
    mismatches = 0
    unreachable = 0
    for pose in poses:
        update = vm.integrate(cam.frame(pose), pose)
        distance = vm.distance_grid()  # the map's EDT: shared, not timed
        o_changed = np.concatenate([update.occupied_added, update.occupied_removed])
        start = np.asarray(pose.position_enu_m, dtype=float)

        t0 = time.perf_counter()
        lpa_plan = None
        try:
            if o_changed.size:
                planner.update_map(distance, o_changed)
            lpa_plan = planner.plan(start, goal)
        except GoalUnreachable:
            pass
        t1 = time.perf_counter()
        try:
            astar = astar_plan(planner.graph, start, goal)
        except GoalUnreachable:
            astar = None
        t2 = time.perf_counter()

        if lpa_plan is None and astar is None:
            unreachable += 1
            continue
        if lpa_plan is None or astar is None:
            mismatches += 1
            continue
        lpa_ms.append(1e3 * (t1 - t0))
        astar_ms.append(1e3 * (t2 - t1))
        lpa_exp.append(lpa_plan.expansions)
        astar_exp.append(astar.expansions)
        scale = max(abs(astar.cost), 1e-12)
        if abs(lpa_plan.cost - astar.cost) > 1e-9 * scale:
            mismatches += 1

    lpa_median = float(np.median(lpa_ms)) if lpa_ms else float("nan")
    astar_median = float(np.median(astar_ms)) if astar_ms else float("nan")
    return {
        "world": world.name,
        "voxels": vm.grid.n_voxels,
        "frames": len(poses),
        "tour_poses": len(tour),
        "replans": len(lpa_ms),
        "unreachable": unreachable,
        "lpa_median_ms": lpa_median,
        "astar_median_ms": astar_median,
        "speedup": astar_median / lpa_median if lpa_ms else float("nan"),
        "lpa_total_s": float(np.sum(lpa_ms)) / 1e3,
        "astar_total_s": float(np.sum(astar_ms)) / 1e3,
        "lpa_median_expansions": float(np.median(lpa_exp)) if lpa_exp else float("nan"),
        "astar_median_expansions": float(np.median(astar_exp)) if astar_exp else float("nan"),
        "cost_mismatches": mismatches,
        "shelter_cost_min": planning.shelter_cost_min,
    }
