"""Integrate a fly-through into the VoxelMap and into OctoMap, and compare speed and maps.

The same rendered depth frames (a fly-through of a bundled world) go into tacflight's
:class:`~tacflight.mapping.VoxelMap` and into OctoMap's ``OcTree.insertPointCloud`` (same origin,
same maximum range, same log-odds), one after the other in the same run. Only the insertion
calls are timed: rendering, and building OctoMap's world-frame point cloud from the depth image,
are not (that conversion is OctoMap's extra cost in a real pipeline, left out in its favour).
A pixel with no return becomes a point just beyond the maximum range, which OctoMap truncates
to a free-space ray, as the VoxelMap does.

Figures: ``tacflight_points_per_s`` and ``octomap_points_per_s`` (pixels integrated per
second of insertion time), ``speedup`` (their ratio), ``occupied_iou`` and ``free_iou`` (the
agreement of the two maps over the voxels of V: intersection over union of the occupied and of
the explored-free voxels), and ``derived_p50_ms`` (median time to refresh the box-count tables
and the distance field after a frame, what the planner needs next) against ``frame_period_ms``.
Beside it, frame by frame on the same frames, the distance field of a map capped where the
guidance caps it (``distance_cap_m``, :func:`tacflight.guidance.distance_reach_m` of
``--preset``): ``distance_full_ms`` and ``distance_capped_ms`` (their sum over the frames),
``distance_cap_speedup`` (their ratio) and ``distance_cap_mismatches`` (voxels where the capped
field is not the full one within the cap and +inf beyond; 0 unless it is wrong).
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The benchmark's flags."""
    parser.add_argument("--world", default="office", help="bundled world name or path")
    parser.add_argument("--width", type=int, default=640, help="image width [px] (640)")
    parser.add_argument("--height", type=int, default=480, help="image height [px] (480)")
    parser.add_argument("--voxel", type=float, default=0.2, help="voxel size [m] (0.2)")
    parser.add_argument("--range", type=float, default=8.0, help="max range [m] (8)")
    parser.add_argument("--frames", type=int, default=40, help="frames of the fly-through (40)")
    parser.add_argument("--repeat", type=int, default=3, help="timing repetitions, best kept (3)")
    parser.add_argument("--preset", default="tactical-greedy",
                        help="the preset whose distance cap the capped field takes "
                             "(tactical-greedy)")


def _octomap_cloud(frame_depth: np.ndarray, rays: np.ndarray, scale: np.ndarray, pose: Any,
                   max_range_m: float, min_range_m: float, offset_m: float) -> np.ndarray:
    """World-frame end points (N, 3) for OctoMap: hits a little beyond the surface (as the
    VoxelMap takes them), no-return pixels just beyond the maximum range."""
    ranges = frame_depth * scale
    finite = np.isfinite(frame_depth)
    hit = finite & (frame_depth > 0) & (ranges >= min_range_m) & (ranges <= max_range_m)
    no_return = ~finite | (finite & (ranges > max_range_m))
    t = np.zeros(frame_depth.shape)
    t[hit] = frame_depth[hit] * (1.0 + offset_m / ranges[hit])
    t[no_return] = (max_range_m + 1.0) / scale[no_return]
    use = hit | no_return
    points_cam = rays[use] * t[use][:, None]
    return points_cam @ pose.rotation().T + np.asarray(pose.position_enu_m)


def _octomap_grid_states(tree: Any, grid: Any) -> tuple[np.ndarray, np.ndarray]:
    """OctoMap's leaves expanded onto ``grid``: (occupied, free) boolean arrays."""
    occupied = np.zeros(grid.shape, dtype=bool)
    free = np.zeros(grid.shape, dtype=bool)
    h = grid.voxel_size_m
    for leaf in tree.begin_leafs():
        centre = np.asarray(leaf.getCoordinate(), dtype=float)
        size = float(leaf.getSize())
        lo = np.rint((centre - size / 2 - grid.origin) / h).astype(np.int64)
        hi = lo + max(1, round(size / h))
        lo, hi = np.clip(lo, 0, grid.shape), np.clip(hi, 0, grid.shape)
        if np.any(hi <= lo):
            continue
        target = occupied if tree.isNodeOccupied(leaf) else free
        target[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]] = True
    return occupied, free


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.count_nonzero(a | b)
    return 1.0 if union == 0 else np.count_nonzero(a & b) / union


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Run the benchmark; returns its figures."""
    import octomap

    from sitl.camera import DepthCamera
    from sitl.flythrough import flythrough_poses
    from sitl.world import load_world
    from tacflight.guidance import distance_reach_m
    from tacflight.mapping import FREE, OCCUPIED, VoxelMap
    from tacflight.mapping.projection import pixel_rays, range_per_depth
    from tacflight.params import CameraParams, MapParams, load_config

    world = load_world(args.world)
    camera = CameraParams(
        width_px=args.width, height_px=args.height, max_range_m=args.range
    )
    map_params = MapParams(voxel_size_m=args.voxel).with_bounds(*world.map_bounds(args.voxel))
    grid_origin = np.asarray(map_params.bounds_min_m)
    if not np.allclose(np.rint(grid_origin / args.voxel) * args.voxel, grid_origin, atol=1e-9):
        raise ValueError(
            f"the map origin {grid_origin.tolist()} is not on OctoMap's {args.voxel} m lattice"
        )
    poses = flythrough_poses(world, voxel_size_m=args.voxel, max_poses=args.frames)
    renderer = DepthCamera(camera, world)
    frames = [renderer.frame(pose, stamp_s=i / camera.rate_hz) for i, pose in enumerate(poses)]
    n_points = len(frames) * camera.width_px * camera.height_px

    ours_s = []
    for _ in range(args.repeat):
        vmap = VoxelMap(map_params)
        start = time.perf_counter()
        for frame, pose in zip(frames, poses, strict=True):
            vmap.integrate(frame, pose)
        ours_s.append(time.perf_counter() - start)

    # Derived state after each frame (what the planner asks for next), timed separately; and
    # the distance field of a map capped where the guidance caps it, frame by frame beside
    # the full one.
    derived = []
    full_s, capped_s = [], []
    cap = distance_reach_m(load_config(args.preset), cover=True)
    vmap_d = VoxelMap(map_params)
    vmap_c = VoxelMap(map_params, distance_cap_m=cap)
    mismatches = 0
    for frame, pose in zip(frames, poses, strict=True):
        vmap_d.integrate(frame, pose)
        vmap_c.integrate(frame, pose)
        start = time.perf_counter()
        vmap_d.box_counts(np.zeros(3, dtype=np.int64), np.asarray(vmap_d.shape))
        derived.append(time.perf_counter() - start)
        start = time.perf_counter()
        d_full = vmap_d.distance_grid()
        full_s.append(time.perf_counter() - start)
        derived[-1] += full_s[-1]
        start = time.perf_counter()
        d_cap = vmap_c.distance_grid()
        capped_s.append(time.perf_counter() - start)
        mismatches += int(np.count_nonzero(d_cap != np.where(d_full <= cap, d_full, np.inf)))

    rays, scale = pixel_rays(camera), range_per_depth(camera)
    clouds = [
        _octomap_cloud(f.depth_m.astype(np.float64), rays, scale, p, camera.max_range_m,
                       camera.min_range_m, map_params.hit_offset_m)
        for f, p in zip(frames, poses, strict=True)
    ]
    octo_s = []
    tree = None
    for _ in range(args.repeat):
        tree = octomap.OcTree(args.voxel)
        tree.setProbHit(0.7)
        tree.setProbMiss(0.4)
        tree.setClampingThresMin(0.1192)
        tree.setClampingThresMax(0.971)
        start = time.perf_counter()
        for cloud, pose in zip(clouds, poses, strict=True):
            tree.insertPointCloud(cloud, np.asarray(pose.position_enu_m, dtype=float),
                                  maxrange=camera.max_range_m)
        octo_s.append(time.perf_counter() - start)

    octo_occupied, octo_free = _octomap_grid_states(tree, vmap.grid)
    ours_occupied = vmap.state == OCCUPIED
    ours_free = vmap.state == FREE
    ours_best, octo_best = min(ours_s), min(octo_s)
    return {
        "world": world.name,
        "frames": len(frames),
        "resolution": f"{camera.width_px}x{camera.height_px}",
        "voxel_size_m": args.voxel,
        "max_range_m": camera.max_range_m,
        "points": n_points,
        "tacflight_points_per_s": n_points / ours_best,
        "octomap_points_per_s": n_points / octo_best,
        "speedup": octo_best / ours_best,
        "occupied_iou": _iou(ours_occupied, octo_occupied),
        "free_iou": _iou(ours_free, octo_free),
        "tacflight_frame_ms": 1e3 * ours_best / len(frames),
        "octomap_frame_ms": 1e3 * octo_best / len(frames),
        "derived_p50_ms": 1e3 * float(np.median(derived)),
        "distance_cap_m": cap,
        "distance_full_ms": 1e3 * sum(full_s),
        "distance_capped_ms": 1e3 * sum(capped_s),
        "distance_cap_speedup": sum(full_s) / max(sum(capped_s), 1e-12),
        "distance_cap_mismatches": mismatches,
        "frame_period_ms": 1e3 / camera.rate_hz,
        "map_voxels": vmap.grid.n_voxels,
        "explored_voxels": int(np.count_nonzero(vmap.state)),
    }
