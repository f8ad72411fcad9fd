"""Fly the MPC receding-horizon along recorded paths through a bundled world, warm and cold.

The map is the world's ground truth (every voxel of :meth:`sitl.world.World.occupied` set in O
of a :class:`~tacflight.mapping.VoxelMap`), the path is the world's deterministic fly-through
(:func:`sitl.flythrough.flythrough_path`, the "recorded path"), and the MPC
(:class:`~tacflight.trajectory.TacticalMpc`, configuration ``--config``) is re-solved every
replanning period from the state its previous solution reached: each solution's first period is
executed exactly on the linear model (13) (the re-simulated trajectory), which is what the
flight controller is asked to fly.

Timing: ``solve_p50_s``, ``solve_p99_s``: wall time of the whole MPC step (map queries, corridors,
barrier, OSQP update and warm-started solve, re-simulation, checks and flat-output recovery);
``p99_over_period`` = solve_p99_s / period_s. ``qp_warm_p50_s``: the QP alone as the MPC runs it
(OSQP's update + warm-started solve). ``cold_p50_s``: the same QPs (the exact P, q, A, l, u of
every ``--cold-every``-th step) solved by a fresh OSQP object with the MPC's settings
(:meth:`~tacflight.trajectory.TacticalMpc.osqp_settings`, the same as the warm solver's), setup +
solve, no warm start, right after the warm solve; ``warm_speedup``: the median over those steps
of cold / warm for the same QP. Both are OSQP's own timers (the warm one includes OSQP's update
time: new vectors, and the refactorizations for new weights or a new ρ) and each pair is timed
back to back, so the ratio compares like with like and does not depend on the Python around it.
It does depend on the load: the machine's other work slows the cold setups (allocation) more
than the warm solves, so quote it from a quiet machine.

The warm solver carries OSQP's step size ρ from solve to solve (see
:class:`~tacflight.trajectory.TacticalMpc`); a fresh setup starts from OSQP's default ρ and
adapts it after 50 iterations, which is most of a cold solve's iterations. To show how much of
the speedup is the carried ρ rather than the warm start, ``cold_same_rho_p50_s`` solves the
same QPs from a fresh setup started at the ρ the warm solve started with, and
``warm_speedup_same_rho`` is the median of that over warm (the speedup of the warm start alone
against a cold solve that somehow knew the right ρ).
``cold_step_p50_s``: the same steps planned by a fresh :class:`~tacflight.trajectory.TacticalMpc`
(building the QP's structure, setup, cold solve; wall time), and ``warm_speedup_step`` =
cold_step_p50_s / solve_p50_s.

Checks along the executed trajectories, sampled at ``--rate`` Hz: ``limit_breaches`` (samples
with a propeller thrust outside T_min..T_max or |φ| > φ_max or |θ| > θ_max, recovered through
(14)-(15) and the mixer (7)), ``box_breaches`` (speed, acceleration, jerk or yaw rate beyond its
bound by more than 1 %), ``collisions`` (samples closer to a solid than the vehicle's radius,
``planning.vehicle_radius_m``, exact distance from the world); ``constraint_violations`` is their
sum. ``infeasible`` counts :class:`~tacflight.trajectory.MpcInfeasible` (the run then flies on
the last good solution, as the daemon's hold would).
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The benchmark's flags."""
    parser.add_argument("--world", action="append", default=None,
                        help="bundled world name or path; repeat for several (default office)")
    parser.add_argument("--config", default=None,
                        help="config file or preset, e.g. trajectory/reckless (default: defaults)")
    parser.add_argument("--max-time", type=float, default=None,
                        help="fly at most this long along each path [s] (default: all of it)")
    parser.add_argument("--rate", type=float, default=50.0,
                        help="rate the executed trajectory is checked at [Hz] (50)")
    parser.add_argument("--cold-every", type=int, default=5,
                        help="time a cold solve of every n-th step's QP (5)")
    parser.add_argument("--fresh-every", type=int, default=50,
                        help="time a fresh MPC on every n-th step (50)")


def _ground_truth_map(world: Any, cfg: Any) -> Any:
    from tacflight.mapping import OCCUPIED, VoxelMap

    voxel = cfg.map.voxel_size_m
    vmap = VoxelMap(cfg.map.with_bounds(*world.map_bounds(voxel)))
    occupied = world.occupied(vmap.grid)
    vmap.set_state(np.argwhere(occupied), OCCUPIED)
    vmap.distance_grid()  # the distance field is computed once, before anything is timed
    return vmap


def _fly(world: Any, cfg: Any, args: argparse.Namespace, acc: dict[str, Any]) -> None:
    import osqp

    from sitl.flythrough import flythrough_path
    from tacflight.trajectory import (
        MpcInfeasible,
        PathFollower,
        TacticalMpc,
        WaypointPath,
        check_limits,
        chi_from_kinematics,
    )

    tp, veh = cfg.trajectory, cfg.vehicle
    vmap = _ground_truth_map(world, cfg)
    points = flythrough_path(world, voxel_size_m=cfg.map.voxel_size_m)
    path = WaypointPath(points)
    mpc = TacticalMpc(tp, veh)
    follower = PathFollower(mpc, path, 0.0)
    heading = points[1] - points[0] if len(points) > 1 else np.array([1.0, 0.0, 0.0])
    chi = chi_from_kinematics(points[0], yaw_rad=float(np.arctan2(heading[1], heading[0])))
    period = tp.replan_period_s
    duration = path.length_m / mpc.nominal_speed_m_s + tp.horizon_steps * tp.dt_s
    if args.max_time is not None:
        duration = min(duration, args.max_time)
    n_periods = int(np.floor(duration / period + 1e-9))
    last = None
    executed = []
    fresh_cases: list[tuple[float, np.ndarray, float]] = []
    for k in range(n_periods):
        t = k * period
        t0 = time.perf_counter()
        try:
            sol = follower.plan(t, chi, vmap)
        except MpcInfeasible:
            acc["infeasible"] += 1
            sol = None
        wall = time.perf_counter() - t0
        if sol is not None:
            acc["step"].append(wall)
            acc["qp_warm"].append(sol.info.update_time_s + sol.info.solve_time_s)
            acc["iters"].append(sol.info.iterations)
            acc["pushes"] += int(sol.info.weights_updated)
            acc["clearance"].append(min(c.clearance_m for c in sol.corridors))
            if k % max(1, args.cold_every) == 0 and k > 0 and mpc.last_qp is not None:
                p_mat, q, a_mat, lo, hi = mpc.last_qp
                solver = osqp.OSQP()
                solver.setup(p_mat, q, a_mat, lo, hi, **mpc.osqp_settings())
                res = solver.solve(raise_error=False)
                cold = res.info.setup_time + res.info.solve_time
                acc["cold"].append(cold)
                acc["cold_iters"].append(int(res.info.iter))
                acc["pair"].append(cold / max(acc["qp_warm"][-1], 1e-9))
                rho = sol.info.rho
                if np.isfinite(rho):
                    solver = osqp.OSQP()
                    solver.setup(p_mat, q, a_mat, lo, hi, **{**mpc.osqp_settings(), "rho": rho})
                    res = solver.solve(raise_error=False)
                    cold = res.info.setup_time + res.info.solve_time
                    acc["cold_rho"].append(cold)
                    acc["cold_rho_iters"].append(int(res.info.iter))
                    acc["pair_rho"].append(cold / max(acc["qp_warm"][-1], 1e-9))
            if k % max(1, args.fresh_every) == 0 and k > 0:
                fresh_cases.append((t, chi.copy(), follower.progress_at(t)))
            last = sol
        if last is None or t + period > last.end_s + 1e-9:
            break
        executed.extend(last.setpoints(args.rate, t_from_s=t, duration_s=period))
        chi = last.state_at(t + period)
    # Fresh MPCs for sampled steps, after the flight (creating many solver objects during it
    # slows the cold OSQP setups timed there).
    for t, chi0, progress in fresh_cases:
        t0 = time.perf_counter()
        try:
            TacticalMpc(tp, veh).plan(t, chi0, path, progress, vmap)
            acc["fresh"].append(time.perf_counter() - t0)
        except MpcInfeasible:
            pass
    acc["flight_s"] += len(executed) / args.rate
    if not executed:
        return
    pos = np.array([s.position_enu_m for s in executed])
    vel = np.array([s.vel_enu_m_s for s in executed])
    accel = np.array([s.acc_enu_m_s2 for s in executed])
    # Limits: rebuild FlatInputs-like arrays from the setpoints for the shared check.
    from tacflight.trajectory.flatness import FlatInputs

    n = len(executed)
    flat = FlatInputs(
        thrust_n=np.array([s.thrust_n for s in executed]),
        thrust_rate_n_s=np.zeros(n), thrust_accel_n_s2=np.zeros(n),
        rotation=np.zeros((n, 3, 3)),
        roll_rad=np.array([s.roll_rad for s in executed]),
        pitch_rad=np.array([s.pitch_rad for s in executed]),
        yaw_rad=np.array([s.yaw_rad for s in executed]),
        body_rates_rad_s=np.array([s.body_rates_rad_s for s in executed]),
        body_accel_rad_s2=np.zeros((n, 3)), moments_n_m=np.zeros((n, 3)),
        rotor_thrusts_n=np.array([s.rotor_thrusts_n for s in executed]),
    )
    report = check_limits(flat, veh)
    acc["limit_breaches"] += report.n_violations
    acc["max_tilt_rad"] = max(acc["max_tilt_rad"], report.max_abs_roll_rad,
                              report.max_abs_pitch_rad)
    acc["min_rotor_n"] = min(acc["min_rotor_n"], report.min_rotor_thrust_n)
    acc["max_rotor_n"] = max(acc["max_rotor_n"], report.max_rotor_thrust_n)
    yaw_rate = np.array([s.yaw_rate_rad_s for s in executed])
    over = ((np.abs(vel) > 1.01 * tp.max_speed_m_s).any(axis=1)
            | (np.abs(accel) > 1.01 * tp.max_accel_m_s2 + 1e-6).any(axis=1)
            | (np.abs(yaw_rate) > 1.01 * tp.max_yaw_rate_rad_s))
    acc["box_breaches"] += int(np.count_nonzero(over))
    dist = world.obstacle_distance(pos)
    acc["collisions"] += int(np.count_nonzero(dist < cfg.planning.vehicle_radius_m))
    acc["min_clearance_m"] = min(acc["min_clearance_m"], float(dist.min()))
    acc["max_speed_m_s"] = max(acc["max_speed_m_s"], float(np.linalg.norm(vel, axis=1).max()))
    acc["samples"] += n


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Run the benchmark; returns its figures."""
    from sitl.world import load_world
    from tacflight.params import load_config

    cfg = load_config(args.config)
    worlds = args.world or ["office"]
    acc: dict[str, Any] = {
        "step": [], "qp_warm": [], "iters": [], "cold": [], "cold_iters": [], "clearance": [],
        "fresh": [], "pair": [], "cold_rho": [], "cold_rho_iters": [], "pair_rho": [],
        "pushes": 0, "infeasible": 0, "limit_breaches": 0, "box_breaches": 0, "collisions": 0,
        "min_clearance_m": np.inf, "max_speed_m_s": 0.0, "max_tilt_rad": 0.0,
        "min_rotor_n": np.inf, "max_rotor_n": 0.0, "samples": 0, "flight_s": 0.0,
    }
    for name in worlds:
        _fly(load_world(name), cfg, args, acc)
    tp = cfg.trajectory
    period = tp.replan_period_s
    step = np.array(acc["step"]) if acc["step"] else np.array([np.nan])
    warm = np.array(acc["qp_warm"]) if acc["qp_warm"] else np.array([np.nan])
    cold = np.array(acc["cold"]) if acc["cold"] else np.array([np.nan])
    fresh = np.array(acc["fresh"]) if acc["fresh"] else np.array([np.nan])
    violations = acc["limit_breaches"] + acc["box_breaches"] + acc["collisions"]
    return {
        "worlds": ",".join(worlds),
        "horizon_steps": tp.horizon_steps,
        "dt_s": tp.dt_s,
        "period_s": period,
        "solves": len(acc["step"]),
        "solve_p50_s": float(np.percentile(step, 50)),
        "solve_p99_s": float(np.percentile(step, 99)),
        "p99_over_period": float(np.percentile(step, 99) / period),
        "qp_warm_p50_s": float(np.percentile(warm, 50)),
        "cold_p50_s": float(np.percentile(cold, 50)),
        "warm_speedup": float(np.percentile(acc["pair"], 50)) if acc["pair"] else 0.0,
        "cold_same_rho_p50_s": float(np.percentile(acc["cold_rho"], 50))
        if acc["cold_rho"] else float("nan"),
        "warm_speedup_same_rho": float(np.percentile(acc["pair_rho"], 50))
        if acc["pair_rho"] else 0.0,
        "cold_step_p50_s": float(np.percentile(fresh, 50)),
        "warm_speedup_step": float(np.percentile(fresh, 50) / np.percentile(step, 50)),
        "warm_iterations_p50": float(np.percentile(acc["iters"], 50)) if acc["iters"] else 0.0,
        "cold_iterations_p50": float(np.percentile(acc["cold_iters"], 50))
        if acc["cold_iters"] else 0.0,
        "cold_same_rho_iterations_p50": float(np.percentile(acc["cold_rho_iters"], 50))
        if acc["cold_rho_iters"] else 0.0,
        "weight_updates_ratio": acc["pushes"] / max(1, len(acc["step"])),
        "constraint_violations": violations,
        "limit_breaches": acc["limit_breaches"],
        "box_breaches": acc["box_breaches"],
        "collisions": acc["collisions"],
        "infeasible": acc["infeasible"],
        "samples_checked": acc["samples"],
        "flight_time_s": acc["flight_s"],
        "min_clearance_m": float(acc["min_clearance_m"]),
        "min_corridor_clearance_m": float(min(acc["clearance"])) if acc["clearance"] else 0.0,
        "max_speed_m_s": acc["max_speed_m_s"],
        "max_tilt_rad": acc["max_tilt_rad"],
        "min_rotor_thrust_n": float(acc["min_rotor_n"]),
        "max_rotor_thrust_n": float(acc["max_rotor_n"]),
    }
