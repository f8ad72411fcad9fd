"""The MPC QP (13), (17)-(26): behaviour, constraints, boundary conditions and failures."""

import contextlib
import dataclasses
import math

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.optimize import linprog

from tacflight.mapping import OCCUPIED, VoxelMap
from tacflight.params import MapParams, TrajectoryParams, VehicleParams, load_config
from tacflight.trajectory import (
    MpcInfeasible,
    PathFollower,
    PointObstacles,
    TacticalMpc,
    WaypointPath,
    barrier,
    chi_from_kinematics,
    final_accel_magnitude,
)
from tacflight.trajectory.model import ACC, JERK, POS, VEL, YAW, YAW_RATE
from tacflight.trajectory.mpc import _brake_axis

VEHICLE = VehicleParams()
TACTICAL = load_config("trajectory/tactical").trajectory
RECKLESS = load_config("trajectory/reckless").trajectory
TACTICAL_R05 = dataclasses.replace(TACTICAL, collision_radius_m=0.5)
"""The tactical preset with the 0.5 m collision radius that the walls, doors and starts of the
corridor-start and door tests are drawn for (the preset's own is 0.55 m)."""


def corridor_map(length_m: float = 16.0, width_m: float = 2.8, height_m: float = 4.0
                 ) -> VoxelMap:
    """A VoxelMap of a straight corridor along x: walls at y = 0 and y = width, floor, ceiling
    (one voxel layer each, 0.2 m voxels, the solid faces of the map's outer layer, so the wall
    voxel centres are at y = -0.1 and width + 0.1)."""
    vox = 0.2
    params = MapParams(voxel_size_m=vox, bounds_min_m=(-2.0, -vox, -vox),
                       bounds_max_m=(length_m, width_m + vox, height_m + vox))
    vmap = VoxelMap(params)
    nx, ny, nz = vmap.shape
    ijk = np.argwhere(np.ones((nx, ny, nz), dtype=bool))
    shell = (ijk[:, 1] == 0) | (ijk[:, 1] == ny - 1) | (ijk[:, 2] == 0) | (ijk[:, 2] == nz - 1)
    vmap.set_state(ijk[shell], OCCUPIED)
    return vmap


def fly(params: TrajectoryParams, path: WaypointPath, obstacles, duration_s: float,
        chi0: np.ndarray | None = None):
    """Receding-horizon flight: each solution's first period executed on the model."""
    mpc = TacticalMpc(params, VEHICLE)
    follower = PathFollower(mpc, path, 0.0)
    pts = path.points_enu_m
    heading = math.atan2(*(pts[1] - pts[0])[1::-1]) if len(pts) > 1 else 0.0
    chi = chi_from_kinematics(pts[0], yaw_rad=heading) if chi0 is None else chi0
    solutions = []
    t = 0.0
    for _ in range(round(duration_s / params.replan_period_s)):
        sol = follower.plan(t, chi, obstacles)
        solutions.append(sol)
        t = round(t + params.replan_period_s, 9)
        chi = sol.state_at(t)
    return mpc, solutions


def executed_positions(solutions, params) -> np.ndarray:
    return np.array([s.states[params.replan_steps, POS] for s in solutions])


# --------------------------------------------------------------------------------------------
# Tactical behaviour (22): the corridor
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def corridor_flights():
    vmap = corridor_map()
    # Waypoints 0.1 m off the centre line (y = 1.4 between wall voxel centres at -0.1 and 2.9)
    # and 2 m above the floor of a 4 m tall corridor, so the nearest obstacle is unambiguous:
    # the y = -0.1 wall, 1.4 m away.
    path = WaypointPath(np.array([[0.0, 1.3, 2.0], [13.0, 1.3, 2.0]]))
    out = {}
    for name, params in (("reckless", RECKLESS), ("tactical", TACTICAL)):
        _, sols = fly(params, path, vmap, 14.0)
        out[name] = (vmap, executed_positions(sols, params), sols)
    return out


def test_reckless_flies_the_centre_of_a_corridor(corridor_flights) -> None:
    _, pos, _ = corridor_flights["reckless"]
    mid = pos[(pos[:, 0] > 2.0) & (pos[:, 0] < 11.0)]
    assert len(mid) > 50
    np.testing.assert_allclose(mid[:, 1], 1.3, atol=0.02)
    np.testing.assert_allclose(mid[:, 2], 2.0, atol=0.02)


def test_tactical_coasts_a_wall_of_the_corridor(corridor_flights) -> None:
    _, reck, _ = corridor_flights["reckless"]
    vmap, tac, _ = corridor_flights["tactical"]
    mid_r = reck[(reck[:, 0] > 2.0) & (reck[:, 0] < 11.0)]
    mid_t = tac[(tac[:, 0] > 2.0) & (tac[:, 0] < 11.0)]
    d_reck = vmap.obstacle_distance(mid_r).mean()
    d_tac = vmap.obstacle_distance(mid_t).mean()
    # Measured distance to the nearest obstacle (the y = -0.1 wall) drops by a clear margin ...
    assert d_tac < d_reck - 0.25
    assert np.all(mid_t[:, 1] < 1.3 - 0.25)  # toward the nearer wall, all along
    np.testing.assert_allclose(mid_t[:, 2], 2.0, atol=0.05)  # not toward floor or ceiling
    # ... but the trajectory keeps the collision radius from every obstacle point
    assert vmap.obstacle_distance(tac).min() >= TACTICAL.collision_radius_m - 0.01
    # and still makes progress along the corridor
    assert tac[-1, 0] > 12.5


# --------------------------------------------------------------------------------------------
# Constraint satisfaction
# --------------------------------------------------------------------------------------------


def room_with_pillar() -> PointObstacles:
    """A 10 x 8 x 3 m room (walls as 0.2 m voxel centres) with a 1 x 1 m pillar."""
    vox = 0.2
    g = np.arange(-0.1, 10.2, vox)
    h = np.arange(-0.1, 8.2, vox)
    z = np.arange(-0.1, 3.2, vox)
    pts = []
    for a, b in ((g, z), ):
        aa, bb = np.meshgrid(a, b)
        pts += [np.stack([aa.ravel(), np.full(aa.size, y), bb.ravel()], 1) for y in (-0.1, 8.1)]
    aa, bb = np.meshgrid(h, z)
    pts += [np.stack([np.full(aa.size, x), aa.ravel(), bb.ravel()], 1) for x in (-0.1, 10.1)]
    aa, bb = np.meshgrid(g, h)
    pts += [np.stack([aa.ravel(), bb.ravel(), np.full(aa.size, zz)], 1) for zz in (-0.1, 3.1)]
    px, py = np.meshgrid(np.arange(4.1, 5.0, vox), np.arange(3.1, 4.0, vox))
    for zz in z:
        pts.append(np.stack([px.ravel(), py.ravel(), np.full(px.size, zz)], 1))
    return PointObstacles(np.vstack(pts))


PILLAR_PATH = WaypointPath(np.array([[1.0, 2.0, 1.2], [6.0, 2.0, 1.2], [6.0, 6.0, 1.2],
                                     [2.0, 6.0, 1.6]]))


@pytest.fixture(scope="module")
def pillar_flight():
    obstacles = room_with_pillar()
    mpc, sols = fly(TACTICAL, PILLAR_PATH, obstacles, 16.0)
    return mpc, obstacles, sols


def test_every_solution_satisfies_every_constraint(pillar_flight) -> None:
    mpc, obstacles, sols = pillar_flight
    p, n = TACTICAL, TACTICAL.horizon_steps
    for sol in sols:
        x = sol.states
        # (13): the returned trajectory is the model's response to the inputs
        local = mpc.discrete.simulate(x[0] - sol.offset, sol.inputs)
        np.testing.assert_allclose(local + sol.offset, x, atol=1e-9)
        # (17): every step in its corridor, and clear of every obstacle point
        for j in range(1, n + 1):
            corr = sol.corridors[sol.step_corridor[j - 1]]
            assert corr.contains(x[j:j + 1, POS], tol_m=0.01)[0]
        clearance = min(c.clearance_m for c in sol.corridors)
        assert obstacles.obstacle_distance(x[1:, POS]).min() >= clearance - 0.01
        # boxes (additions) and the yaw constraint (18)
        tol = 1.01
        first = slice(1, p.steps_per_stride + 1)
        later = slice(p.steps_per_stride + 1, None)
        for sl in (later,) if np.any(np.abs(x[0, VEL]) > p.max_speed_m_s) else (first, later):
            assert np.all(np.abs(x[sl, VEL]) <= p.max_speed_m_s * tol)
            assert np.all(np.abs(x[sl, ACC]) <= p.max_accel_m_s2 * tol)
            assert np.all(np.abs(x[sl, JERK]) <= p.max_jerk_m_s3 * tol)
            assert np.all(np.abs(x[sl, YAW_RATE]) <= p.max_yaw_rate_rad_s * tol)
        assert np.all(np.abs(sol.yaw_accel_rad_s2[:n]) <= p.max_yaw_accel_rad_s2 * tol)
        half = max(p.max_yaw_offset_rad, abs(x[0, YAW] - sol.yaw_target_rad) + 0.2)
        assert np.all(np.abs(x[1:, YAW] - sol.yaw_target_rad) <= half + 0.01)
        # boundary conditions (III-E)
        np.testing.assert_allclose(x[-1, POS], sol.terminal_point_m, atol=0.05)
        np.testing.assert_allclose(x[-1, ACC], sol.terminal_accel_m_s2, atol=0.05)
        # vehicle limits along the plan (checked and reported)
        assert sol.limits.ok
        assert sol.info.max_row_violation <= 0.05


def test_executed_flight_keeps_clear_and_within_limits(pillar_flight) -> None:
    _, obstacles, sols = pillar_flight
    samples = []
    for sol in sols:
        samples += sol.setpoints(50.0, t_from_s=sol.t0_s, duration_s=TACTICAL.replan_period_s)
    pos = np.array([s.position_enu_m for s in samples])
    assert obstacles.obstacle_distance(pos).min() >= TACTICAL.collision_radius_m - 0.02
    rotors = np.array([s.rotor_thrusts_n for s in samples])
    assert rotors.min() >= VEHICLE.thrust_min_n and rotors.max() <= VEHICLE.thrust_max_n
    assert max(abs(s.roll_rad) for s in samples) <= VEHICLE.max_roll_rad
    assert max(abs(s.pitch_rad) for s in samples) <= VEHICLE.max_pitch_rad
    # It went round the corners: past the second corner toward the end point.
    assert pos[-1, 1] > 5.0 and pos[-1, 0] < 5.0


# --------------------------------------------------------------------------------------------
# Boundary conditions (24)-(26)
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("wall_distance_m", [0.45, 1.05, 3.0])
def test_final_acceleration_follows_25_in_each_band(wall_distance_m: float) -> None:
    """A straight path along x with a wall parallel to it: the plan ends with r̈ = â(d) d̂."""
    params = dataclasses.replace(TACTICAL, shelter_distance_m=0.6, open_distance_m=1.5,
                                 open_final_accel_m_s2=1.0, final_accel_direction_blend=1.0)
    y_wall = 2.0 - wall_distance_m
    xs, zs = np.meshgrid(np.arange(-2.0, 20.0, 0.2), np.arange(0.0, 2.6, 0.2))
    wall = np.stack([xs.ravel(), np.full(xs.size, y_wall), zs.ravel()], axis=1)
    obstacles = PointObstacles(wall)
    path = WaypointPath(np.array([[0.0, 2.0, 1.2], [15.0, 2.0, 1.2]]))
    mpc = TacticalMpc(params, VEHICLE)
    chi0 = chi_from_kinematics(path.at(2.0), vel_enu_m_s=[1.0, 0.0, 0.0])  # on schedule
    sol = mpc.plan(0.0, chi0, path, 2.0, obstacles)
    d = float(obstacles.obstacle_distance(sol.terminal_point_m[None])[0])
    expected = final_accel_magnitude(d, params) * np.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(sol.terminal_accel_m_s2, expected, atol=1e-9)
    np.testing.assert_allclose(sol.states[-1, ACC], expected, atol=0.05)
    band = {0.45: 0.0, 1.05: 0.5, 3.0: 1.0}[wall_distance_m]
    assert np.linalg.norm(sol.states[-1, ACC]) == pytest.approx(band, abs=0.06)


def test_path_end_brings_the_vehicle_to_rest() -> None:
    path = WaypointPath(np.array([[0.0, 0.0, 1.2], [2.0, 0.0, 1.2]]))
    mpc = TacticalMpc(RECKLESS, VEHICLE)
    sol = mpc.plan(0.0, chi_from_kinematics([0.0, 0.0, 1.2]), path, 0.0, PointObstacles([]))
    np.testing.assert_allclose(sol.states[-1, POS], [2.0, 0.0, 1.2], atol=0.05)
    np.testing.assert_allclose(sol.states[-1, VEL], 0.0, atol=0.05)
    np.testing.assert_allclose(sol.states[-1, ACC], 0.0, atol=0.05)


@pytest.mark.parametrize("rest_on_end", [True, False])
def test_tactical_comes_to_rest_on_the_end_of_a_path_home_beside_a_wall(
        rest_on_end: bool) -> None:
    # The corridor's waypoints, 1.4 m from the nearer wall: tactical coasts that wall on the
    # way. On a path to rest on (home), nothing pulls the horizon to the wall once it lies
    # past the end, and the receding horizon brings the vehicle to rest on the end itself
    # (the return lands there); on an exploration path the pull stays, and the vehicle rests
    # between the end and the wall.
    vmap = corridor_map()
    end = np.array([4.0, 1.3, 2.0])
    path = WaypointPath(np.array([[0.0, 1.3, 2.0], end]), rest_on_end=rest_on_end)
    _, sols = fly(TACTICAL, path, vmap, 14.0)
    pos = executed_positions(sols, TACTICAL)
    assert pos[:, 1].min() < 1.3 - 0.25  # it did coast the wall
    np.testing.assert_allclose(sols[-1].states[TACTICAL.replan_steps, VEL], 0.0, atol=0.02)
    if rest_on_end:
        np.testing.assert_allclose(pos[-1], end, atol=0.02)
    else:
        assert pos[-1, 1] < end[1] - 0.1  # toward the wall at y = -0.1


def test_a_limit_ends_the_horizon_at_rest_there_and_holds_the_clock() -> None:
    # A 10 m straight path limited at 3 m: the vehicle, flying at speed, plans to stop at the
    # limit (as at a path's end) and never beyond it; the progress clock is held there and
    # runs on from the limit (not from where it would have been) once the limit is lifted.
    path = WaypointPath(np.array([[0.0, 0.0, 1.2], [10.0, 0.0, 1.2]]))
    mpc = TacticalMpc(RECKLESS, VEHICLE)
    follower = PathFollower(mpc, path, 0.0)
    chi = chi_from_kinematics([0.0, 0.0, 1.2])
    t, period = 0.0, RECKLESS.replan_period_s
    far = 0.0
    for _ in range(80):
        sol = follower.plan(t, chi, PointObstacles([]), limit_m=3.0)
        far = max(far, float(sol.states[:, 0].max()))
        t = round(t + period, 9)
        chi = sol.state_at(t)
    assert follower.limited and follower.held_s > 0.0
    np.testing.assert_allclose(sol.states[-1, POS], [3.0, 0.0, 1.2], atol=0.05)
    np.testing.assert_allclose(sol.states[-1, VEL], 0.0, atol=0.05)
    assert far <= 3.0 + 0.05  # no plan ever passes the limit
    assert abs(chi[0] - 3.0) < 0.1 and np.linalg.norm(chi[VEL]) < 0.1
    assert follower.progress_at(t - period) == pytest.approx(3.0, abs=1e-6)  # held there
    sol = follower.plan(t, chi, PointObstacles([]))  # lifted: on from the limit
    assert not follower.limited
    assert 3.0 <= follower.progress_at(t + period) < 3.0 + 2 * period * mpc.nominal_speed_m_s
    assert float(sol.states[-1, 0]) > 3.5
    with pytest.raises(ValueError, match="limit_m"):
        mpc.plan(t, chi, path, 3.0, PointObstacles([]), limit_m=math.nan)


def test_the_qp_bounds_the_horizontal_speed_by_an_octagon() -> None:
    # The per-component box alone allows 1.5 x 1.41 = 2.12 m/s on a diagonal; the octagon's
    # rows keep |ṙ_h| within 1.5 / cos(22.5°) = 1.62 m/s after the first stride.
    mpc = TacticalMpc(RECKLESS, VEHICLE)
    path = WaypointPath(np.array([[0.0, 0.0, 1.2], [30.0, 30.0, 1.2]]))
    mpc.plan(0.0, chi_from_kinematics([0.0, 0.0, 1.2]), path, 0.0, PointObstacles([]))
    _, _, a, lo, hi = mpc.last_qp
    n_t = RECKLESS.steps_per_stride
    for step, v in ((n_t + 5, (1.2, 1.2)), (2 * n_t, (-1.3, 1.3)), (n_t + 1, (1.5, -1.5))):
        z = np.zeros(mpc.n_vars)
        z[18 * step + 3 : 18 * step + 5] = v  # χ_step's horizontal velocity
        az = a @ z
        rows = [r for r in np.flatnonzero((az > hi + 1e-9) | (az < lo - 1e-9))
                if mpc.describe_row(int(r)).startswith("horizontal speed row")]
        assert rows and all(f"at step {step}" in mpc.describe_row(int(r)) for r in rows)
    z = np.zeros(mpc.n_vars)
    z[18 * (n_t + 5) + 3] = 1.5  # along an axis the bound is the box's
    speed_rows = [r for r in range(mpc.n_rows)
                  if mpc.describe_row(r).startswith("horizontal speed row")]
    az = (a @ z)[speed_rows]
    assert np.all((az <= hi[speed_rows] + 1e-9) & (az >= lo[speed_rows] - 1e-9))


def test_descent_rate_is_bounded_and_the_clock_goes_down_within_it() -> None:
    _, sols = fly(RECKLESS, WaypointPath(np.array([[0.0, 0.0, 12.0], [0.5, 0.0, 0.5]])),
                  PointObstacles([]), 10.0)
    vz = np.concatenate([s.states[:, 5] for s in sols])
    assert vz.min() >= -RECKLESS.max_descent_speed_m_s - 0.01
    assert vz.min() <= -0.7 * RECKLESS.max_descent_speed_m_s  # it does go down at speed


def wall_ahead(x_m: float = 3.1) -> PointObstacles:
    """A wall of 0.2 m voxel centres across the x axis at ``x_m``."""
    yy, zz = np.meshgrid(np.arange(-3.0, 3.01, 0.2), np.arange(-0.1, 3.2, 0.2))
    return PointObstacles(np.stack([np.full(yy.size, x_m), yy.ravel(), zz.ravel()], 1))


def lag_excess(sol, lag_s: float, window: int) -> float:
    """Largest breach [m] of a corridor half-space by r_j + τ (ṙ_{j-k} - ṙ_j), steps 1..N."""
    x = sol.states
    worst = -math.inf
    for j in range(1, len(x)):
        corr = sol.corridors[sol.step_corridor[j - 1]]
        where = x[j, POS] + lag_s * (x[max(j - window, 0), VEL] - x[j, VEL])
        worst = max(worst, float(np.max(corr.normals @ where - corr.offsets)))
    return worst


def test_tracking_lag_keeps_where_the_autopilot_will_be_in_the_corridor() -> None:
    # Straight at a wall 3.15 m ahead; the path ends 0.1 m outside the collision radius
    # (0.55 m) of it. An autopilot that follows a velocity change τ late runs on τ Δv toward
    # the wall while the vehicle brakes: with τ = 0.3 s every plan keeps that point in its
    # corridor (it brakes earlier); the paper's constraint alone lets it run past the
    # corridor's face.
    path = WaypointPath(np.array([[0.0, 0.0, 1.2], [2.5, 0.0, 1.2]]))
    wall = wall_ahead(2.5 + RECKLESS.collision_radius_m + 0.1)
    lagged = dataclasses.replace(RECKLESS, tracking_lag_s=0.3)
    mpc, sols = fly(lagged, path, wall, 6.0)
    k = mpc.lag_window_steps
    assert k == 5
    assert max(lag_excess(s, 0.3, k) for s in sols) <= 0.01
    _, plain = fly(dataclasses.replace(RECKLESS, tracking_lag_s=0.0), path, wall, 6.0)
    assert max(lag_excess(s, 0.3, k) for s in plain) > 0.05
    for run in (sols, plain):  # both arrive
        np.testing.assert_allclose(executed_positions(run, RECKLESS)[-1], [2.5, 0.0, 1.2],
                                   atol=0.05)


# --------------------------------------------------------------------------------------------
# Failures
# --------------------------------------------------------------------------------------------


def test_unavoidable_collision_raises_mpc_infeasible() -> None:
    """Flying at full speed at a wall 0.6 m ahead: no trajectory stops in time."""
    ys, zs = np.meshgrid(np.arange(-3.0, 3.0, 0.2), np.arange(0.0, 3.0, 0.2))
    wall = PointObstacles(np.stack([np.full(ys.size, 1.0), ys.ravel(), zs.ravel()], axis=1))
    path = WaypointPath(np.array([[0.0, 0.0, 1.2], [0.2, 0.0, 1.2]]))
    mpc = TacticalMpc(TACTICAL, VEHICLE)
    chi0 = chi_from_kinematics([0.0, 0.0, 1.2], vel_enu_m_s=[2.0, 0.0, 0.0])
    with pytest.raises(MpcInfeasible) as err:
        mpc.plan(0.0, chi0, path, 0.0, wall)
    assert "infeasible" in err.value.reason or "breaks" in err.value.reason
    # The failure does not poison the next solve: from rest it plans fine.
    ok = mpc.plan(0.1, chi_from_kinematics([0.0, 0.0, 1.2]), path, 0.0, wall)
    assert not ok.info.warm_started


def test_osqp_failure_raises_mpc_infeasible_with_its_status() -> None:
    params = dataclasses.replace(TACTICAL, osqp_max_iter=1)
    path = WaypointPath(np.array([[0.0, 0.0, 1.2], [5.0, 0.0, 1.2]]))
    with pytest.raises(MpcInfeasible) as err:
        TacticalMpc(params, VEHICLE).plan(0.0, chi_from_kinematics([0, 0, 1.2]), path, 0.0,
                                          PointObstacles([]))
    assert err.value.status == "OSQP_MAX_ITER_REACHED"
    assert "iteration limit" in err.value.reason


def test_an_iterate_at_the_iteration_limit_is_used_only_if_it_checks_out() -> None:
    # Tolerances OSQP cannot reach in 150 iterations: it stops at the limit with an iterate
    # that, re-simulated, keeps every constraint, so the solve stands (and says so); the same
    # at 1 iteration breaks them and raises, naming the limit and the broken constraint.
    path = WaypointPath(np.array([[0.0, 0.0, 1.2], [5.0, 0.0, 1.2]]))
    chi0 = chi_from_kinematics([0, 0, 1.2])
    params = dataclasses.replace(TACTICAL, osqp_eps_abs=1e-12, osqp_eps_rel=1e-12,
                                 osqp_max_iter=150)
    sol = TacticalMpc(params, VEHICLE).plan(0.0, chi0, path, 0.0, PointObstacles([]))
    assert sol.info.status == "OSQP_MAX_ITER_REACHED" and sol.info.iterations == 150
    reference = TacticalMpc(TACTICAL, VEHICLE).plan(0.0, chi0, path, 0.0, PointObstacles([]))
    np.testing.assert_allclose(sol.states[:, POS], reference.states[:, POS], atol=0.01)
    params = dataclasses.replace(TACTICAL, osqp_max_iter=1)
    with pytest.raises(MpcInfeasible, match="iteration limit, and its last iterate breaks"):
        TacticalMpc(params, VEHICLE).plan(0.0, chi0, path, 0.0, PointObstacles([]))


def test_an_iteration_limit_for_one_solve_only() -> None:
    # A limit of 1 iteration fails; the same MPC with 2,000 for one solve plans, and OSQP is
    # back at the configured limit after it.
    path = WaypointPath(np.array([[0.0, 0.0, 1.2], [5.0, 0.0, 1.2]]))
    chi0 = chi_from_kinematics([0, 0, 1.2])
    mpc = TacticalMpc(dataclasses.replace(TACTICAL, osqp_max_iter=1), VEHICLE)
    with pytest.raises(MpcInfeasible, match="iteration limit"):
        mpc.plan(0.0, chi0, path, 0.0, PointObstacles([]))
    sol = mpc.plan(0.0, chi0, path, 0.0, PointObstacles([]), max_iter=2000)
    assert 1 < sol.info.iterations <= 2000
    mpc.reset()  # cold again: the next solve has the configured limit
    with pytest.raises(MpcInfeasible, match="iteration limit"):
        mpc.plan(0.0, chi0, path, 0.0, PointObstacles([]))


def _unreachable_tolerances(**changes: int) -> TrajectoryParams:
    """Tolerances OSQP cannot reach: every solve runs to its limit (or a pause)."""
    return dataclasses.replace(TACTICAL, osqp_eps_abs=1e-12, osqp_eps_rel=1e-12, **changes)


def test_a_solve_paused_and_gone_on_gives_the_iterates_of_one_uninterrupted_solve() -> None:
    # Pauses every 100 iterations whose iterate is made to fail the check: OSQP goes on from
    # where it stopped, and the result is bit for bit the uninterrupted solve's, whether OSQP
    # converges on the way (the cold solve from a moving start) or runs to the limit.
    path = WaypointPath(np.array([[0.0, 0.0, 1.2], [5.0, 0.0, 1.2]]))
    for chi0 in (chi_from_kinematics([0, 0, 1.2], [0.5, 0.2, 0.0]),
                 chi_from_kinematics([0, 0, 1.2])):
        whole = TacticalMpc(_unreachable_tolerances(osqp_max_iter=300, osqp_check_iter=0),
                            VEHICLE)
        paused = TacticalMpc(_unreachable_tolerances(osqp_max_iter=300, osqp_check_iter=100),
                             VEHICLE)
        checks: list[int] = []
        real_check = paused._check

        def failing_pauses(res, *args, real_check=real_check, checks=checks):
            checks.append(int(res.info.iter))
            if (sum(checks) < 300
                    and res.info.status in ("maximum iterations reached", "solved inaccurate")):
                return MpcInfeasible("made to fail", "test")
            return real_check(res, *args)

        paused._check = failing_pauses  # type: ignore[method-assign]
        for t in (0.0, 0.1):  # a cold solve, then a warm one
            a = whole.plan(t, chi0, path, 0.0, PointObstacles([]))
            checks.clear()
            b = paused.plan(t, chi0, path, 0.0, PointObstacles([]))
            assert sum(checks) == b.info.iterations == a.info.iterations
            assert a.info.status == b.info.status
            np.testing.assert_array_equal(a.states, b.states)
            np.testing.assert_array_equal(a.inputs, b.inputs)
            if a.info.iterations > 100:
                assert checks[0] == 100 and len(checks) >= 2


def test_a_paused_iterate_that_checks_out_is_flown() -> None:
    # With unreachable tolerances and a pause at 100 iterations the solve stops there: the
    # iterate keeps every constraint (it passed the check) and is near the converged plan
    # (2 cm apart at the horizon's end).
    path = WaypointPath(np.array([[0.0, 0.0, 1.2], [5.0, 0.0, 1.2]]))
    chi0 = chi_from_kinematics([0, 0, 1.2])
    mpc = TacticalMpc(_unreachable_tolerances(osqp_check_iter=100), VEHICLE)
    sol = mpc.plan(0.0, chi0, path, 0.0, PointObstacles([]))
    assert sol.info.iterations == 100
    assert sol.info.status in ("OSQP_MAX_ITER_REACHED", "OSQP_SOLVED_INACCURATE")
    reference = TacticalMpc(TACTICAL, VEHICLE).plan(0.0, chi0, path, 0.0, PointObstacles([]))
    np.testing.assert_allclose(sol.states[:, POS], reference.states[:, POS], atol=0.05)
    # Off (0), the same solve runs to the limit.
    whole = TacticalMpc(_unreachable_tolerances(osqp_check_iter=0, osqp_max_iter=600),
                        VEHICLE).plan(0.0, chi0, path, 0.0, PointObstacles([]))
    assert whole.info.iterations == 600


@pytest.mark.parametrize("value", [30, -50, 410])
def test_the_check_interval_is_a_multiple_of_the_rho_interval(value: int) -> None:
    with pytest.raises(ValueError, match="osqp_check_iter"):
        dataclasses.replace(TACTICAL, osqp_check_iter=value)


def test_path_through_an_obstacle_raises_mpc_infeasible() -> None:
    path = WaypointPath(np.array([[0.0, 0.0, 1.2], [4.0, 0.0, 1.2]]))
    block = PointObstacles(np.array([[1.0, 0.0, 1.2]]))
    with pytest.raises(MpcInfeasible, match="no collision corridor"):
        TacticalMpc(TACTICAL, VEHICLE).plan(0.0, chi_from_kinematics([0, 0, 1.2]), path, 0.0,
                                            block)


def test_a_plan_reports_osqps_own_run_time_of_its_solves() -> None:
    # What the guidance's `osqp` timing stage records: OSQP's reported run time of the plan's
    # solves (setup and solve the first time, update and solve after), None without a QP.
    path = WaypointPath(np.array([[0.0, 0.0, 1.2], [4.0, 0.0, 1.2]]))
    mpc = TacticalMpc(TACTICAL, VEHICLE)
    assert mpc.last_osqp_s is None
    first = mpc.plan(0.0, chi_from_kinematics([0, 0, 1.2]), path, 0.0, PointObstacles([]))
    assert mpc.last_osqp_s == pytest.approx(first.info.setup_time_s + first.info.solve_time_s,
                                            rel=0.05)
    second = mpc.plan(0.1, first.state_at(0.1), path, 0.1, PointObstacles([]))
    assert mpc.last_osqp_s == pytest.approx(second.info.update_time_s + second.info.solve_time_s,
                                            rel=0.05)
    with pytest.raises(MpcInfeasible, match="no collision corridor"):
        mpc.plan(0.2, chi_from_kinematics([0, 0, 1.2]), path, 0.0,
                 PointObstacles(np.array([[1.0, 0.0, 1.2]])))
    assert mpc.last_osqp_s is None


def test_malformed_input_is_a_value_error() -> None:
    path = WaypointPath(np.array([[0.0, 0.0, 1.2], [4.0, 0.0, 1.2]]))
    mpc = TacticalMpc(TACTICAL, VEHICLE)
    with pytest.raises(ValueError, match="chi0"):
        mpc.plan(0.0, np.zeros(12), path, 0.0, PointObstacles([]))
    with pytest.raises(ValueError, match="progress"):
        mpc.plan(0.0, np.zeros(14), path, -1.0, PointObstacles([]))


# --------------------------------------------------------------------------------------------
# Numerics: fixed structure, weight updates, warm start, barrier
# --------------------------------------------------------------------------------------------


def test_constraint_matrix_is_built_once_and_weights_pushed_on_change() -> None:
    path = WaypointPath(np.array([[0.0, 0.0, 1.2], [6.0, 0.0, 1.2], [6.0, 6.0, 1.2]]))
    every = dataclasses.replace(TACTICAL, weight_update_tolerance=0.0)
    mpc_every, sols = fly(every, path, PointObstacles([]), 2.0)
    assert all(s.info.weights_updated for s in sols)
    assert all(s.info.warm_started for s in sols[1:])
    a_first = mpc_every.last_qp[2]
    mpc_lazy, sols_lazy = fly(dataclasses.replace(TACTICAL, weight_update_tolerance=1e6),
                              path, PointObstacles([]), 2.0)
    assert mpc_lazy.n_weight_updates == 1  # the setup only
    assert mpc_lazy.last_qp[2] is mpc_lazy._a_matrix
    assert a_first.nnz == mpc_lazy.last_qp[2].nnz
    # Held weights change the cost's curvature only, not its targets: the plans agree closely.
    d = np.abs(sols[-1].states[:, POS] - sols_lazy[-1].states[:, POS]).max()
    assert d < 0.1


def test_warm_solves_carry_rho_and_beat_a_fresh_setup_of_the_same_qp() -> None:
    """Every warm solve, started from the carried-over previous solution with the carried ρ,
    takes fewer ADMM iterations than a fresh OSQP setup of exactly the same QP with the same
    settings, and than one started at the same ρ, so the warm start itself helps too (iteration
    counts are deterministic; no timings)."""
    import osqp

    path = WaypointPath(np.array([[0.0, 0.0, 1.2], [6.0, 0.0, 1.2], [6.0, 6.0, 1.2]]))
    mpc = TacticalMpc(TACTICAL, VEHICLE)
    follower = PathFollower(mpc, path, 0.0)
    chi = chi_from_kinematics([0.0, 0.0, 1.2])
    warm, cold, cold_same_rho, rhos = [], [], [], []
    for k in range(40):
        t = round(k * TACTICAL.replan_period_s, 9)
        sol = follower.plan(t, chi, PointObstacles([]))
        chi = sol.state_at(t + TACTICAL.replan_period_s)
        rhos.append(sol.info.rho)
        if k < 5:
            continue
        fresh = osqp.OSQP()
        fresh.setup(*mpc.last_qp, **mpc.osqp_settings())
        res = fresh.solve(raise_error=False)
        assert res.info.status == "solved"
        # the last QP as returned is the one OSQP solved: the fresh solve's trajectory agrees
        # with the plan to 2 cm, OSQP's tolerance (1e-3) on a near-flat optimum (5.5 mm
        # measured; the QP of the step before, one ΔT back along the path, is ~0.1 m off at
        # 1 m/s); the inputs, the snap, agree only to that tolerance
        pos = np.asarray(res.x)[: 18 * TACTICAL.horizon_steps].reshape(-1, 18)[:, :3]
        np.testing.assert_allclose(pos, sol.states[:-1, POS] - sol.offset[POS], atol=0.02)
        warm.append(sol.info.iterations)
        cold.append(res.info.iter)
        fresh = osqp.OSQP()
        fresh.setup(*mpc.last_qp, **{**mpc.osqp_settings(), "rho": sol.info.rho})
        cold_same_rho.append(fresh.solve(raise_error=False).info.iter)
    assert rhos[0] == pytest.approx(0.1)  # OSQP's default at setup
    assert all(math.isfinite(r) and r > 0 for r in rhos)
    assert any(abs(r - 0.1) > 0.05 for r in rhos[1:])  # then the carried one
    assert all(w < c for w, c in zip(warm, cold, strict=True))
    assert np.median(warm) <= 0.5 * np.median(cold)
    assert all(w <= c for w, c in zip(warm, cold_same_rho, strict=True))
    assert np.median(warm) < np.median(cold_same_rho)


def test_barrier_weights_come_from_the_previous_solution() -> None:
    path = WaypointPath(np.array([[0.0, 0.0, 1.2], [8.0, 0.0, 1.2]]))
    params = dataclasses.replace(TACTICAL, weight_update_tolerance=0.0)
    mpc = TacticalMpc(params, VEHICLE)
    first = mpc.plan(0.0, chi_from_kinematics([0, 0, 1.2]), path, 0.0, PointObstacles([]))
    np.testing.assert_array_equal(first.barrier_weights, 1.0)  # no previous solution: g = 1
    second = mpc.plan(0.1, first.state_at(0.1), path, 0.1, PointObstacles([]))
    g = barrier(first.flat, VEHICLE)
    expected = np.minimum(1.0 / g[np.minimum(np.arange(params.horizon_steps) + 1,
                                             params.horizon_steps)], params.barrier_weight_max)
    np.testing.assert_allclose(second.barrier_weights, expected)
    assert np.any(second.barrier_weights != 1.0)
    # A previous solution that breaches a limit gets the capped weight.
    tight = dataclasses.replace(VEHICLE, max_pitch_rad=1e-3)
    g_tight = barrier(first.flat, tight)
    assert np.any(g_tight == 0.0)


def test_setpoints_sample_the_trajectory_at_the_control_rate() -> None:
    path = WaypointPath(np.array([[0.0, 0.0, 1.2], [6.0, 2.0, 1.5]]))
    sol = TacticalMpc(TACTICAL, VEHICLE).plan(3.0, chi_from_kinematics([0, 0, 1.2]), path, 0.0,
                                              PointObstacles([]))
    sps = sol.setpoints(50.0)
    assert len(sps) == 50 * 3 + 1
    np.testing.assert_allclose([s.time_s for s in sps], 3.0 + np.arange(151) / 50.0)
    for k in (0, 5, 50, 150):
        j = k // 5
        np.testing.assert_allclose(sps[k].position_enu_m, sol.states[j, POS], atol=1e-9)
        np.testing.assert_allclose(sps[k].vel_enu_m_s, sol.states[j, VEL], atol=1e-9)
        np.testing.assert_allclose(sps[k].acc_enu_m_s2, sol.states[j, ACC], atol=1e-9)
    for s in sps:
        assert s.position_enu_m.shape == (3,) and s.rotor_thrusts_n.shape == (4,)
        assert np.linalg.norm(s.quat_wxyz) == pytest.approx(1.0)
        assert s.rotor_thrusts_n.sum() == pytest.approx(s.thrust_n)
        assert s.thrust_n == pytest.approx(
            VEHICLE.mass_kg * np.linalg.norm(s.acc_enu_m_s2 + np.array([0, 0, 9.80665])))
    # Between samples the state is the exact ZOH response (continuous position and velocity).
    pos = np.array([s.position_enu_m for s in sps])
    assert np.max(np.linalg.norm(np.diff(pos, axis=0), axis=1)) < 0.05


def test_hold_at_sets_the_clock_back_to_where_the_vehicle_is() -> None:
    # A vehicle that braked fell behind its clock: the progress due now becomes where it is
    # (and then runs on at the planned speed from there); a vehicle ahead changes nothing.
    mpc = TacticalMpc(TrajectoryParams(), VEHICLE)
    path = WaypointPath(np.array([[0.0, 1.4, 1.0], [20.0, 1.4, 1.0]]))
    follower = PathFollower(mpc, path, 0.0)
    s5 = follower.progress_at(5.0)
    assert s5 > 3.0
    follower.hold_at(5.0, 1.0)
    assert follower.progress_at(5.0) == pytest.approx(1.0, abs=0.02)
    later = follower.progress_at(6.0) - follower.progress_at(5.0)
    assert later == pytest.approx(mpc.clock_for(path).speed_at(1.0), rel=0.1)
    follower.hold_at(5.0, 10.0)
    assert follower.progress_at(5.0) == pytest.approx(1.0, abs=0.02)


# --------------------------------------------------------------------------------------------
# Starts the hard problem cannot take: a start outside its corridor, a turn away from ψ_f
# --------------------------------------------------------------------------------------------


def test_a_start_just_outside_the_corridor_widens_that_face_over_the_first_stride_only(
        ) -> None:
    # A wall of voxel centres at x = 1 and a path leading away from it: the corridor's +x face
    # is at 1 - 0.5 (the collision radius). The vehicle hovers 6 cm past it, where the
    # tracker's lag can leave it; at rest it cannot be back inside one step later.
    wall = wall_ahead(1.0)
    path = WaypointPath(np.array([[0.4, 0.0, 1.2], [-3.0, 0.0, 1.2]]))
    chi0 = chi_from_kinematics([0.56, 0.0, 1.2], yaw_rad=math.pi)
    hard = dataclasses.replace(TACTICAL_R05, corridor_start_tolerance_m=0.0)
    with pytest.raises(MpcInfeasible):
        TacticalMpc(hard, VEHICLE).plan(0.0, chi0, path, 0.0, wall)
    sol = TacticalMpc(TACTICAL_R05, VEHICLE).plan(0.0, chi0, path, 0.0, wall)
    x = sol.states[:, 0]
    n_t = TACTICAL_R05.steps_per_stride
    assert x[1 : n_t + 1].max() <= 0.56 + 0.01  # never farther out than it started
    assert x[n_t + 1 :].max() <= 0.5 + 0.01  # from the second stride the corridor holds


def test_a_start_farther_outside_than_the_tolerance_stays_infeasible() -> None:
    # 0.3 m past the face (0.2 m from the wall's centres): more than corridor_start_tolerance_m.
    path = WaypointPath(np.array([[0.4, 0.0, 1.2], [-3.0, 0.0, 1.2]]))
    chi0 = chi_from_kinematics([0.8, 0.0, 1.2], yaw_rad=math.pi)
    with pytest.raises(MpcInfeasible):
        TacticalMpc(TACTICAL_R05, VEHICLE).plan(0.0, chi0, path, 0.0, wall_ahead(1.0))


def test_only_the_faces_a_start_lies_outside_of_are_widened() -> None:
    # The QP's collision bounds with the tolerance against without it: from inside the
    # corridor (at rest, 4 cm short of the +x face) they are the same; from 6 cm past it only
    # faces of the first stride differ, each moved out to the start and no farther.
    path = WaypointPath(np.array([[0.4, 0.0, 1.2], [-3.0, 0.0, 1.2]]))
    hard = dataclasses.replace(TACTICAL_R05, corridor_start_tolerance_m=0.0)
    n_t = TACTICAL_R05.steps_per_stride
    for x0, widened in ((0.46, False), (0.56, True)):
        chi0 = chi_from_kinematics([x0, 0.0, 1.2], yaw_rad=math.pi)
        bounds = []
        for params in (TACTICAL_R05, hard):
            mpc = TacticalMpc(params, VEHICLE)
            with contextlib.suppress(MpcInfeasible):  # the QP was posed all the same
                mpc.plan(0.0, chi0, path, 0.0, wall_ahead(1.0))
            bounds.append(mpc.last_qp[4])
        rows = np.flatnonzero(bounds[0] != bounds[1])
        assert (rows.size > 0) == widened, x0
        for r in rows:
            name = mpc.describe_row(int(r))
            assert name.startswith("collision half-space (17)"), name
            assert int(name.rsplit(" ", 1)[1]) <= n_t, name
        # The initial-state rows hold χ_0 in the solve's coordinates: the start's own value.
        at_start = mpc.normals @ bounds[0][POS]
        for r in rows:
            k = int(mpc.describe_row(int(r)).split()[3])
            assert bounds[0][r] == pytest.approx(at_start[k]) and bounds[0][r] > bounds[1][r]


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_the_quickest_stop_of_an_axis_against_hand_computation(sign: float) -> None:
    times = [0.0, 0.2, 1.0 / 3.0, 8.0 / 15.0, 1.0]
    # 1 m/s, jerk 15 m/s³, deceleration bound 3 m/s²: the acceleration ramps to -3 in 0.2 s
    # (0.18 m, 0.7 m/s left), holds for 2/15 s until 0.3 m/s are left (the last ramp's share,
    # 3² / (2 · 15)), and ramps back to 0 in 0.2 s as the velocity reaches 0: 4/15 m in all.
    pos, vel = _brake_axis(sign * 1.0, 0.0, 15.0, -3.0, 3.0, times)
    np.testing.assert_allclose(pos, sign * np.array([0.0, 0.18, 0.74 / 3.0, 4.0 / 15.0,
                                                     4.0 / 15.0]), atol=1e-12)
    np.testing.assert_allclose(vel, sign * np.array([1.0, 0.7, 0.3, 0.0, 0.0]), atol=1e-12)
    # No deceleration bound in reach: A = √15, the two ramps of A / 15 s each, 1/√15 m.
    pos, vel = _brake_axis(sign * 1.0, 0.0, 15.0, -10.0, 10.0, [2.0 / math.sqrt(15.0), 2.0])
    np.testing.assert_allclose(pos, sign / math.sqrt(15.0) * np.ones(2), atol=1e-12)
    np.testing.assert_allclose(vel, [0.0, 0.0], atol=1e-12)
    # Braking hard already at 0.1 m/s: ramping the acceleration to 0 stops it on the way,
    # at t = (3 - √6) / 15.
    t_stop = (3.0 - math.sqrt(6.0)) / 15.0
    pos, vel = _brake_axis(sign * 0.1, sign * -3.0, 15.0, -3.0, 3.0, [t_stop, 1.0])
    x_stop = 0.1 * t_stop - 1.5 * t_stop**2 + 2.5 * t_stop**3
    np.testing.assert_allclose(pos, sign * np.array([x_stop, x_stop]), atol=1e-12)
    np.testing.assert_allclose(vel, [0.0, 0.0], atol=1e-12)
    # Still accelerating toward the face: it runs on farther than from the speed alone.
    ahead, _ = _brake_axis(sign * 1.0, sign * 2.0, 15.0, -3.0, 3.0, [1.0])
    assert sign * ahead[0] > 4.0 / 15.0 + 0.1
    assert _brake_axis(0.0, 0.0, 15.0, -3.0, 3.0, [0.0, 0.5]) == ([0.0, 0.0], [0.0, 0.0])


def qp_is_feasible(mpc: TacticalMpc) -> bool:
    """Whether the constraints l <= A z <= u of ``mpc``'s last QP hold anywhere (a linear
    program, exact where OSQP's iterations are not)."""
    _, _, a, lo, hi = mpc.last_qp
    a = sp.csr_matrix(a)
    eq = lo == hi
    up, down = ~eq & (hi < 1e20), ~eq & (lo > -1e20)
    res = linprog(np.zeros(a.shape[1]), A_ub=sp.vstack([a[up], -a[down]]),
                  b_ub=np.concatenate([hi[up], -lo[down]]), A_eq=a[eq], b_eq=lo[eq],
                  bounds=(None, None), method="highs")
    return res.status == 0


def test_a_start_nearer_a_face_than_it_can_stop_widens_that_face_to_the_stop() -> None:
    # The face at 0.5 (a wall at x = 1, collision radius 0.5); the vehicle 0.1 m short of it at
    # 0.3 m/s toward it, on a path leading away. Its quickest stop (jerk and acceleration at
    # their bounds) ends near the face and the lag term's row runs past it: the hard QP has no
    # solution, and the start tolerance lets the first stride follow the stop.
    wall = wall_ahead(1.0)
    path = WaypointPath(np.array([[0.4, 0.0, 1.2], [-3.0, 0.0, 1.2]]))
    chi0 = chi_from_kinematics([0.4, 0.0, 1.2], [0.3, 0.0, 0.0], yaw_rad=math.pi)
    hard = TacticalMpc(dataclasses.replace(TACTICAL_R05, corridor_start_tolerance_m=0.0), VEHICLE)
    with contextlib.suppress(MpcInfeasible):  # posed all the same
        hard.plan(0.0, chi0, path, 0.0, wall, max_iter=1)
    assert not qp_is_feasible(hard)
    # Cold, OSQP needs more than its 2,000 iterations on this thin problem (in flight the
    # solves are warm, and the guidance's recovery solve has osqp_recovery_max_iter).
    mpc = TacticalMpc(TACTICAL_R05, VEHICLE)
    sol = mpc.plan(0.0, chi0, path, 0.0, wall, max_iter=TACTICAL_R05.osqp_recovery_max_iter)
    assert qp_is_feasible(mpc)
    n_t, tau, k = TACTICAL_R05.steps_per_stride, TACTICAL_R05.tracking_lag_s, mpc.lag_window_steps
    x, v = sol.states[:, 0], sol.states[:, 3]
    rows = np.array([x[j] + tau * (v[max(j - k, 0)] - v[j]) for j in range(1, n_t + 1)])
    assert rows.max() > 0.5 + 0.005  # it needed the room
    assert rows.max() <= 0.5 + TACTICAL_R05.corridor_start_tolerance_m + 0.01
    assert x[n_t + 1:].max() <= 0.5 + 0.01  # from the second stride the corridor holds
    # Against the hard QP from the same start, only first-stride collision rows were widened,
    # each by at most the tolerance; from the same place at rest nothing is.
    widened, unwidened = mpc.last_qp[4], hard.last_qp[4]
    changed = np.flatnonzero(widened != unwidened)
    assert changed.size > 0
    for r in changed:
        name = mpc.describe_row(int(r))
        assert name.startswith("collision half-space (17)"), name
        assert int(name.rsplit(" ", 1)[1]) <= n_t, name
        assert 0.0 < widened[r] - unwidened[r] <= TACTICAL_R05.corridor_start_tolerance_m + 1e-9
    rest_chi = chi_from_kinematics([0.4, 0.0, 1.2], yaw_rad=math.pi)
    for m in (mpc, hard):
        m.plan(0.0, rest_chi, path, 0.0, wall)
    np.testing.assert_array_equal(mpc.last_qp[4], hard.last_qp[4])


def test_a_stop_past_the_tolerance_is_not_widened_for() -> None:
    # At 1.3 m/s from 0.2 m short of the face the quickest stop runs 0.2 m past it: no face
    # moves by more than the tolerance, and the QP has no solution.
    path = WaypointPath(np.array([[0.3, 0.0, 1.2], [-3.0, 0.0, 1.2]]))
    chi0 = chi_from_kinematics([0.3, 0.0, 1.2], [1.3, 0.0, 0.0], yaw_rad=math.pi)
    hard = dataclasses.replace(TACTICAL, corridor_start_tolerance_m=0.0)
    mpcs = [TacticalMpc(params, VEHICLE) for params in (TACTICAL, hard)]
    for mpc in mpcs:
        with pytest.raises(MpcInfeasible):
            mpc.plan(0.0, chi0, path, 0.0, wall_ahead(1.0))
    widened, built = mpcs[0].last_qp[4], mpcs[1].last_qp[4]
    assert np.all(widened - built <= TACTICAL.corridor_start_tolerance_m + 1e-9)
    assert not qp_is_feasible(mpcs[0])


def test_the_start_tolerance_is_bounded() -> None:
    for bad in (-0.1, 0.3):
        with pytest.raises(ValueError, match="corridor_start_tolerance_m"):
            dataclasses.replace(TACTICAL, corridor_start_tolerance_m=bad)


def test_a_turn_away_from_the_yaw_target_runs_on_feasibly_and_comes_back() -> None:
    # ψ_f = 0 (the path runs along +x); the vehicle is at 1.4 rad, turning away at the yaw-rate
    # bound. At the yaw-acceleration bound it stops 1.5² / (2 x 2) = 0.56 rad farther on, past
    # ψ_max + 0.2: the bound must be widened past that, or no trajectory exists.
    path = WaypointPath(np.array([[0.0, 0.0, 1.2], [5.0, 0.0, 1.2]]))
    chi0 = chi_from_kinematics([0.0, 0.0, 1.2], yaw_rad=1.4)
    chi0[YAW_RATE] = TACTICAL.max_yaw_rate_rad_s
    sol = TacticalMpc(TACTICAL, VEHICLE).plan(0.0, chi0, path, 0.0, PointObstacles([]))
    yaw = sol.states[:, YAW]
    stop = 1.4 + TACTICAL.max_yaw_rate_rad_s ** 2 / (2 * TACTICAL.max_yaw_accel_rad_s2)
    assert yaw.max() >= stop - 0.1  # it could not stop sooner
    assert abs(yaw[-1]) < 1.0  # and turns back toward the target


def door_wall() -> PointObstacles:
    """A wall of 0.2 m voxel centres at y = 11.5 and 11.7 with a door between the jambs'
    centres at x = 24.3 and 25.7: the door's corridor lets x from 24.8 to 25.2 (the collision
    radius 0.5 m), as in the bundled office where the MPC stalled (tactical, 191-198 s)."""
    xs = np.round(np.arange(20.1, 30.0, 0.2), 3)
    xs = xs[(xs <= 24.31) | (xs >= 25.69)]
    return PointObstacles(np.array([[x, y, z] for x in xs for y in (11.5, 11.7)
                                    for z in np.arange(0.1, 3.0, 0.2)]))


def test_a_hover_beside_the_next_corridor_retries_with_a_slower_clock_and_keeps_clear(
        ) -> None:
    # Hovering 0.14 m beside the door's corridor, which the path's clock is due on 0.5 s on:
    # from rest it cannot be inside by then.
    start = [24.66, 12.04, 0.9]
    path = WaypointPath(np.array([start, [24.9, 11.9, 0.9], [24.9, 10.3, 0.9],
                                  [24.9, 8.0, 0.9]]))
    chi0 = chi_from_kinematics(start, yaw_rad=-math.pi / 2)
    walls = door_wall()
    assert TACTICAL_R05.corridor_lag == 0.0  # off by default
    no_retry = TacticalMpc(TACTICAL_R05, VEHICLE)
    with pytest.raises(MpcInfeasible):
        no_retry.plan(0.0, chi0, path, 0.0, walls)
    assert no_retry.n_corridor_retries == 0
    lagged = dataclasses.replace(TACTICAL_R05, corridor_lag=1.0)
    mpc = TacticalMpc(lagged, VEHICLE)
    sol = mpc.plan(0.0, chi0, path, 0.0, walls)
    assert mpc.n_corridor_retries == 1
    # The retry kept the first segment's corridor longer than the clock would have...
    first_door_step = int(np.argmax(sol.step_corridor > 0))
    assert first_door_step * TACTICAL_R05.dt_s > 0.5 + 1e-9
    # ...and the trajectory is clear of the wall: where the autopilot will have the vehicle
    # (tracking_lag_s) inside each step's own corridor, and the planned positions about the
    # collision radius from every obstacle point (the lag term lets r itself lie a few
    # centimetres past a face while the vehicle speeds up away from it).
    assert lag_excess(sol, lagged.tracking_lag_s, mpc.lag_window_steps) <= 0.011
    d = np.linalg.norm(sol.states[:, None, POS] - walls.points_m[None, :, :], axis=2)
    assert d.min() >= TACTICAL_R05.collision_radius_m - 0.05
    # A second solve along the same path goes on from it, through the door.
    follower = PathFollower(mpc, path, 0.0)
    chi, t = chi0, 0.0
    for _ in range(40):
        sol = follower.plan(t, chi, walls)
        t = round(t + TACTICAL_R05.replan_period_s, 9)
        chi = sol.state_at(t)
        d = np.linalg.norm(chi[None, POS] - walls.points_m, axis=1)
        assert d.min() >= TACTICAL_R05.collision_radius_m - 0.05
    assert chi[1] < 11.0  # through the door


@pytest.mark.parametrize("preset", ["tactical", "reckless"])
@pytest.mark.parametrize("lead_m", [0.3, 0.8])
def test_a_clock_ahead_of_a_hover_is_set_back_when_the_qp_fails(preset: str,
                                                                lead_m: float) -> None:
    # Hovering on the path 1.3 m before a turn into the door, with the clock lead_m further
    # on: the steps are due in the door's corridor (x 24.8-25.2) sooner than the vehicle can
    # get there from rest, and the QP fails. Retried from where the vehicle is along the
    # path, it is solved, clear of the wall, and the clock goes on from there.
    params = TACTICAL if preset == "tactical" else RECKLESS
    assert 0.0 < params.clock_reanchor_lead_m < lead_m
    walls = door_wall()
    path = WaypointPath(np.array([[22.0, 12.4, 0.9], [24.9, 12.4, 0.9], [24.9, 10.0, 0.9],
                                  [24.9, 8.0, 0.9]]))
    here = 1.6
    chi0 = chi_from_kinematics(path.at(here), yaw_rad=0.0)
    off = PathFollower(TacticalMpc(dataclasses.replace(params, clock_reanchor_lead_m=0.0),
                                   VEHICLE), path, 0.0, here + lead_m)
    with pytest.raises(MpcInfeasible):
        off.plan(0.0, chi0, walls)
    assert off.n_reanchor_tries == 0
    follower = PathFollower(TacticalMpc(params, VEHICLE), path, 0.0, here + lead_m)
    sol = follower.plan(0.0, chi0, walls)
    assert (follower.n_reanchor_tries, follower.n_reanchored) == (1, 1)
    assert sol.progress_m == pytest.approx(here, abs=1e-6)
    assert follower.last_progress_m == pytest.approx(here, abs=1e-6)
    assert follower.progress_at(0.0) == pytest.approx(here, abs=1e-6)
    assert follower.progress_at(1.0) > here + 0.2  # and runs on
    d = np.linalg.norm(sol.states[:, None, POS] - walls.points_m[None, :, :], axis=2)
    assert d.min() >= params.collision_radius_m - 0.05


def test_a_failure_with_the_clock_not_ahead_is_not_retried() -> None:
    # The hover beside the door's corridor (below): the clock is where the vehicle is, so
    # there is nothing to set back, and the failure stands.
    start = [24.66, 12.04, 0.9]
    path = WaypointPath(np.array([start, [24.9, 11.9, 0.9], [24.9, 10.3, 0.9],
                                  [24.9, 8.0, 0.9]]))
    follower = PathFollower(TacticalMpc(TACTICAL, VEHICLE), path, 0.0)
    with pytest.raises(MpcInfeasible):
        follower.plan(0.0, chi_from_kinematics(start, yaw_rad=-math.pi / 2), door_wall())
    assert follower.n_reanchor_tries == 0


def test_the_clock_reanchor_lead_is_a_nonnegative_number() -> None:
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="trajectory.clock_reanchor_lead_m"):
            dataclasses.replace(TACTICAL, clock_reanchor_lead_m=bad)


def test_the_corridor_lag_is_a_nonnegative_number() -> None:
    for bad in (-0.5, float("nan")):
        with pytest.raises(ValueError, match="trajectory.corridor_lag"):
            dataclasses.replace(TACTICAL, corridor_lag=bad)
    for bad in (-0.5, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="trajectory.recovery_corridor_lag"):
            dataclasses.replace(TACTICAL, recovery_corridor_lag=bad)


def test_one_solve_can_take_its_own_corridor_lag() -> None:
    # The hover beside the door's corridor (above) with the lag off in the parameters: a
    # solve given corridor_lag=1 retries with the slower clock (the guidance's recovery solve
    # does), and one given 0 on parameters with the lag on does not.
    start = [24.66, 12.04, 0.9]
    path = WaypointPath(np.array([start, [24.9, 11.9, 0.9], [24.9, 10.3, 0.9],
                                  [24.9, 8.0, 0.9]]))
    chi0 = chi_from_kinematics(start, yaw_rad=-math.pi / 2)
    walls = door_wall()
    mpc = TacticalMpc(TACTICAL_R05, VEHICLE)
    with pytest.raises(MpcInfeasible):
        mpc.plan(0.0, chi0, path, 0.0, walls)
    sol = mpc.plan(0.0, chi0, path, 0.0, walls, corridor_lag=1.0)
    assert mpc.n_corridor_retries == 1 and sol.corridors_lagged
    lagged = TacticalMpc(dataclasses.replace(TACTICAL_R05, corridor_lag=1.0), VEHICLE)
    with pytest.raises(MpcInfeasible):
        lagged.plan(0.0, chi0, path, 0.0, walls, corridor_lag=0.0)
    assert lagged.n_corridor_retries == 0
    follower = PathFollower(TacticalMpc(TACTICAL_R05, VEHICLE), path, 0.0)
    sol = follower.plan(0.0, chi0, walls, corridor_lag=1.0)
    assert sol.corridors_lagged
    # The clock runs slower until the next plan, by the lag of this solve.
    period = TACTICAL_R05.replan_period_s
    assert follower.held_s == pytest.approx(period / 2.0)
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="corridor_lag"):
            mpc.plan(0.0, chi0, path, 0.0, walls, corridor_lag=bad)
