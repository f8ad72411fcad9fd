"""Guidance unit tests: phases, the fallbacks of the typed failures, return and landing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tacflight.guidance import (
    HOME_REST_S,
    HOME_REST_SPEED_M_S,
    HOME_SETTLE_S,
    LOOK_START_SPEED_M_S,
    Braking,
    Guidance,
    Phase,
    PlanBraking,
    load_map,
    save_map,
)
from tacflight.mapping import OCCUPIED
from tacflight.messages import VehicleState, quat_from_euler
from tacflight.params import load_config
from tacflight.planning import GoalUnreachable
from tacflight.trajectory import MpcInfeasible

BOUNDS = ((-0.2, -0.2, -0.2), (6.2, 4.2, 3.2))
HOME = np.array([1.5, 1.5, 1.2])


def _state(t: float, pos: np.ndarray, vel: np.ndarray | None = None,
           yaw: float = 0.0) -> VehicleState:
    return VehicleState(t, np.asarray(pos, dtype=float),
                        np.zeros(3) if vel is None else np.asarray(vel, dtype=float),
                        quat_from_euler(0.0, 0.0, yaw), np.zeros(3), np.zeros(3))


def _tactical(**guidance: object):
    """The tactical-greedy config with the given guidance parameters changed."""
    import dataclasses

    cfg = load_config("tactical-greedy")
    return dataclasses.replace(cfg, guidance=dataclasses.replace(cfg.guidance, **guidance))


def _guidance(**goal_source: object) -> Guidance:
    cfg = load_config("tactical-greedy")
    return Guidance(cfg, BOUNDS, HOME, **goal_source)  # type: ignore[arg-type]


class _FixedGoals:
    """A goal source returning the given goals in turn, then None (covered)."""

    def __init__(self, goals: list[np.ndarray]) -> None:
        self.goals = list(goals)
        self.calls = 0

    def select(self, voxel_map, position_m, direction, traversable):
        self.calls += 1
        if not self.goals:
            return None
        goal = np.asarray(self.goals.pop(0), dtype=float)

        class _Choice:
            goal_enu_m = goal
            goal_voxel = voxel_map.grid.index_of(goal.reshape(1, 3))[0]

        return _Choice()

    def goal_detected(self, voxel_map) -> bool:
        return False


def _see_free(g: Guidance, x_max: float) -> None:
    """Mark every voxel whose centre lies west of ``x_max`` as seen free."""
    ijk = np.argwhere(np.ones(g.map.shape, dtype=bool))
    west = g.map.grid.center_of(ijk)[:, 0] < x_max
    g.map.set_state(ijk[west], 1)


def _fly_to_explore(g: Guidance) -> float:
    """Step a perfectly tracking vehicle through the take-off; returns the time."""
    t = 0.0
    pos = np.array([g.home_enu_m[0], g.home_enu_m[1], 0.1])
    while g.phase is Phase.TAKEOFF and t < 60.0:
        sp = g.step(t, _state(t, pos, yaw=0.0))
        pos = np.asarray(sp.position_enu_m)
        t += 0.02
    return t


def test_takeoff_climbs_scans_then_explores() -> None:
    g = _guidance(goal_source=_FixedGoals([np.array([4.0, 2.0, 1.2])]))
    sp = g.step(0.0, _state(0.0, [HOME[0], HOME[1], 0.1]))
    assert g.phase is Phase.TAKEOFF
    assert sp.vel_enu_m_s[2] > 0 and sp.position_enu_m[2] < HOME[2]
    t = _fly_to_explore(g)
    assert g.phase in (Phase.EXPLORE, Phase.HOLD)
    scan = g.config.guidance.initial_scan_rad / g.config.guidance.scan_yaw_rate_rad_s
    assert t >= scan
    assert "explore" in g.events


def test_at_rest_the_last_try_before_giving_up_a_path_gets_more_iterations(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # Solves that fail at the usual iteration limit but not with the recovery's: the first
    # two failures fly on along the last solution; the third, with the vehicle at rest, is
    # retried once with trajectory.osqp_recovery_max_iter and the corridors of the slower
    # clock of trajectory.recovery_corridor_lag, and its plan is flown instead of a hold and a
    # replan (generated worlds 5 and 2 hovered for ever without them).
    g = _guidance(goal_source=_FixedGoals([np.array([4.0, 2.0, 1.2])]))
    t = _fly_to_explore(g)
    g.step(t, _state(t, HOME))
    last = g.solution
    assert last is not None
    real_plan = g.mpc.plan
    limits: list[object] = []

    lags: list[object] = []

    def slow_to_converge(*args: object, max_iter: object = None, corridor_lag: object = None,
                         **kwargs: object) -> object:
        limits.append(max_iter)
        lags.append(corridor_lag)
        if max_iter is None:
            raise MpcInfeasible("iteration limit")
        return real_plan(*args, max_iter=max_iter, corridor_lag=corridor_lag,  # type: ignore
                         **kwargs)

    monkeypatch.setattr(g.mpc, "plan", slow_to_converge)
    period = g.config.trajectory.replan_period_s
    for k in (1, 2):
        tk = t + k * period
        g.step(tk, _state(tk, last.state_at(tk)[0:3]))
    assert g.counters.mpc_kept_last == 2 and g.counters.mpc_recovery_solves == 0
    t3 = t + 3 * period
    g.step(t3, _state(t3, last.state_at(t3)[0:3]))
    assert g.counters.mpc_recovery_solves == 1
    assert limits[-2:] == [None, g.config.trajectory.osqp_recovery_max_iter]
    assert g.config.trajectory.recovery_corridor_lag > 0.0
    assert lags[-2:] == [None, g.config.trajectory.recovery_corridor_lag]
    assert g.phase is not Phase.HOLD and g.solution is not last
    assert g.counters.mpc_infeasible == 2  # the retried one found a trajectory


def test_mpc_infeasible_brakes_to_a_stop_and_holds(monkeypatch: pytest.MonkeyPatch) -> None:
    # MpcInfeasible while moving at 1.2 m/s along x: the setpoints brake along -x at the MPC's
    # acceleration limit (position, velocity and acceleration feed-forward) and then hold at
    # rest where that stops the vehicle, v^2 / (2a) ahead; standing still, it holds in place.
    # The first two infeasible ticks in a row fly on along the last solution (a feasible
    # plan); the third brakes.
    g = _guidance(goal_source=_FixedGoals([np.array([4.0, 2.0, 1.2])]))
    t = _fly_to_explore(g)
    g.step(t, _state(t, HOME))
    last = g.solution
    assert last is not None

    def fail(*args: object, **kwargs: object) -> None:
        raise MpcInfeasible("test")

    monkeypatch.setattr(g.mpc, "plan", fail)
    here, v = np.array([1.6, 1.4, 1.25]), 1.2
    a = g.config.trajectory.max_accel_m_s2
    period = g.config.trajectory.replan_period_s
    for k in (1, 2):
        tk = t + k * period
        kept = g.step(tk, _state(tk, last.state_at(tk)[0:3]))
        assert g.counters.mpc_kept_last == k and g.phase is not Phase.HOLD
        np.testing.assert_allclose(kept.position_enu_m, last.state_at(kept.time_s)[0:3],
                                   atol=1e-9)
    t += 2 * period + 0.01
    sp = g.step(t + 0.2, _state(t + 0.2, here, vel=[v, 0.0, 0.0]))
    assert g.counters.mpc_infeasible >= 3
    assert g.phase is Phase.HOLD and g.counters.plan_brakes == 0  # off the plan: straight
    assert here[0] <= sp.position_enu_m[0] <= here[0] + v * v / (2 * a) + 1e-9
    assert 0.0 <= sp.vel_enu_m_s[0] < v
    np.testing.assert_allclose(sp.acc_enu_m_s2, [-a, 0.0, 0.0])
    later = g.planned_setpoints()[-1]  # the braking profile ends at rest at the stop point
    assert t + 0.2 - period < later.time_s - v / a <= t + 0.2 + 1e-9  # from the MPC tick
    np.testing.assert_allclose(later.position_enu_m, here + np.array([v * v / (2 * a), 0.0, 0.0]))
    np.testing.assert_allclose(later.vel_enu_m_s, 0.0)
    np.testing.assert_allclose(later.acc_enu_m_s2, 0.0)

    still = _guidance(goal_source=_FixedGoals([np.array([4.0, 2.0, 1.2])]))
    t = _fly_to_explore(still)
    monkeypatch.setattr(still.mpc, "plan", fail)
    for k in (1, 2, 3):
        sp = still.step(t + k * period, _state(t + k * period, here))
    assert still.phase is Phase.HOLD
    np.testing.assert_allclose(sp.position_enu_m, here)
    np.testing.assert_allclose(sp.vel_enu_m_s, 0.0)


@pytest.mark.parametrize("window", [3, 5])
def test_failures_that_alternate_with_successes_brake_within_the_window(
        monkeypatch: pytest.MonkeyPatch, window: int) -> None:
    # Failed solves between successful ones (fail, solve, fail, solve, fail): each failure
    # flies on along the last plan until guidance.mpc_failures_to_hold (3) of the last
    # guidance.mpc_failure_window solves have failed. With a window of 5 the third failure
    # holds (brakes) and gives up the path; with 3 (failures in a row) it never does.
    cfg = _tactical(mpc_failure_window=window)
    g = Guidance(cfg, BOUNDS, HOME, goal_source=_FixedGoals([np.array([4.0, 2.0, 1.2])]))
    t = _fly_to_explore(g)
    g.step(t, _state(t, HOME))
    assert g.solution is not None
    real_plan = g.mpc.plan
    tick = [0]

    def odd_ticks_fail(*args: object, **kwargs: object) -> object:
        if tick[0] % 2 == 1:
            raise MpcInfeasible("test")
        return real_plan(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(g.mpc, "plan", odd_ticks_fail)
    period = cfg.trajectory.replan_period_s
    phases = []
    for k in range(1, 6):
        tick[0] = k
        tk = t + k * period
        assert g.solution is not None
        g.step(tk, _state(tk, g.solution.state_at(tk)[0:3]))
        phases.append(g.phase)
    assert g.counters.mpc_infeasible == 3
    # The one that gives the path up gets the patient retry at rest (it fails too).
    assert g.counters.mpc_recovery_solves == (1 if window == 5 else 0)
    if window == 5:
        assert g.counters.mpc_kept_last == 2
        assert phases[-1] is Phase.HOLD and Phase.HOLD not in phases[:-1]
    else:
        assert g.counters.mpc_kept_last == 3
        assert Phase.HOLD not in phases


def test_braking_profile_stops_where_v2_over_2a_puts_it() -> None:
    cfg = load_config("tactical-greedy")
    p0, v0, a = np.array([1.0, 2.0, 1.2]), np.array([0.6, -0.8, 0.0]), 2.0  # 1 m/s
    b = Braking(10.0, p0, v0, a, 0.3)
    assert b.stop_time_s == pytest.approx(0.5)
    np.testing.assert_allclose(b.stop_position_enu_m, p0 + v0 * 0.25)  # v t_stop / 2
    mid = b.at(10.25, cfg)
    np.testing.assert_allclose(mid.vel_enu_m_s, 0.5 * v0)
    np.testing.assert_allclose(mid.acc_enu_m_s2, -a * v0)  # |v0| = 1: along -v0
    sps = b.setpoints(10.0, 50.0, cfg)
    times = [s.time_s for s in sps]
    assert times[0] == 10.0 and times == sorted(times) and len(sps) == 26
    np.testing.assert_allclose(sps[-1].position_enu_m, b.stop_position_enu_m)
    np.testing.assert_allclose(sps[-1].vel_enu_m_s, 0.0)
    speeds = [float(np.linalg.norm(s.vel_enu_m_s)) for s in sps]
    assert all(np.diff(speeds) <= 1e-12)
    assert all(s.yaw_rad == 0.3 for s in sps)
    slow = Braking(0.0, p0, np.array([0.01, 0.0, 0.0]), a, 0.0)
    assert slow.stop_time_s == 0.0 and not slow.braking_at(0.0)
    np.testing.assert_allclose(slow.at(0.0, cfg).position_enu_m, p0)


class _ArcPlan:
    """An MpcSolution stand-in for :meth:`PlanBraking.along`: a circle of radius R about
    ``centre`` in the horizontal plane at z = 1, flown at ``speed`` from t0 for ``span_s``."""

    def __init__(self, t0: float, speed: float, radius: float, span_s: float) -> None:
        self.t0_s, self.speed, self.radius = t0, speed, radius
        self.end_s = t0 + span_s
        self.centre = np.array([1.0, 1.0, 1.0])

    def angle(self, t: np.ndarray) -> np.ndarray:
        return self.speed * (np.asarray(t, dtype=float) - self.t0_s) / self.radius

    def states_at(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        th = self.angle(np.clip(t_s, self.t0_s, self.end_s))
        chi = np.zeros((len(th), 14))
        chi[:, 0] = self.centre[0] + self.radius * np.cos(th)
        chi[:, 1] = self.centre[1] + self.radius * np.sin(th)
        chi[:, 2] = self.centre[2]
        chi[:, 3] = -self.speed * np.sin(th)
        chi[:, 4] = self.speed * np.cos(th)
        return chi, np.zeros((len(th), 3)), np.zeros(len(th))


def test_plan_braking_stops_on_the_plans_curve_where_v2_over_2a_puts_it() -> None:
    # A plan turning on a 1 m circle at 1 m/s: braking along it at 2 m/s^2 stays on the circle
    # (a straight stop along the velocity leaves it by 2.5 cm at the stop's 0.25 m), slows at
    # 2 m/s^2 along the tangent plus the centripetal v^2 / R, and stops 0.25 m of arc on.
    cfg = load_config("tactical-greedy")
    plan, a = _ArcPlan(5.0, 1.0, 1.0, 2.0), 2.0
    b = PlanBraking.along(plan, 5.2, a, 0.4, max_lateral_m_s2=3.0)  # type: ignore[arg-type]
    assert b is not None
    assert b.stop_time_s == pytest.approx(0.5)
    th_stop = plan.angle(np.array(5.2)) + 0.25 / plan.radius
    np.testing.assert_allclose(
        b.stop_position_enu_m, plan.centre + np.array([math.cos(th_stop), math.sin(th_stop), 0.0]),
        atol=1e-4)
    sps = b.setpoints(5.2, 50.0, cfg)
    assert len(sps) == 26 and all(s.yaw_rad == 0.4 for s in sps)
    for sp in sps[:-1]:
        tau = sp.time_s - 5.2
        v = 1.0 - a * tau
        rel = sp.position_enu_m - plan.centre
        assert float(np.linalg.norm(rel)) == pytest.approx(plan.radius, abs=2e-4)
        assert float(np.linalg.norm(sp.vel_enu_m_s)) == pytest.approx(v, abs=1e-9)
        assert float(rel @ sp.vel_enu_m_s) == pytest.approx(0.0, abs=1e-3)  # tangent
        inward = -rel / float(np.linalg.norm(rel))
        assert float(sp.acc_enu_m_s2 @ inward) == pytest.approx(v * v / plan.radius, abs=0.02)
        tangent = sp.vel_enu_m_s / max(v, 1e-9)
        if v > 0.05:
            assert float(sp.acc_enu_m_s2 @ tangent) == pytest.approx(-a, abs=0.02)
    np.testing.assert_allclose(sps[-1].position_enu_m, b.stop_position_enu_m)
    np.testing.assert_allclose(sps[-1].vel_enu_m_s, 0.0)
    np.testing.assert_allclose(sps[-1].acc_enu_m_s2, 0.0)
    straight = Braking(5.2, sps[0].position_enu_m, sps[0].vel_enu_m_s, a, 0.4)
    off = float(np.linalg.norm(straight.stop_position_enu_m - plan.centre)) - plan.radius
    assert off > 0.025  # what the plan's curve saves


def test_plan_braking_is_none_where_the_plan_cannot_carry_the_stop() -> None:
    # Too slow to brake, a plan shorter than the stop, a bend too sharp for the lateral
    # limit, a start outside the plan's horizon, or a vehicle off the plan: the hold brakes
    # straight instead.
    a = 2.0
    assert PlanBraking.along(_ArcPlan(0.0, 0.04, 1.0, 2.0), 0.0, a, 0.0,  # type: ignore
                             3.0) is None
    assert PlanBraking.along(_ArcPlan(0.0, 1.0, 1.0, 0.2), 0.0, a, 0.0,  # type: ignore
                             3.0) is None  # 0.2 m of plan, 0.25 m of stop
    assert PlanBraking.along(_ArcPlan(0.0, 1.0, 0.3, 2.0), 0.0, a, 0.0,  # type: ignore
                             3.0) is None  # 1 / 0.3 = 3.3 m/s^2 at the start
    assert PlanBraking.along(_ArcPlan(0.0, 1.0, 0.3, 2.0), 0.0, a, 0.0,  # type: ignore
                             3.5) is not None
    assert PlanBraking.along(_ArcPlan(0.0, 1.0, 1.0, 2.0), 2.5, a, 0.0,  # type: ignore
                             3.0) is None
    # The vehicle more than PLAN_BRAKE_MAX_OFFSET_M (0.3 m) off the plan's point (2, 1, 1).
    arc = _ArcPlan(0.0, 1.0, 1.0, 2.0)
    assert PlanBraking.along(arc, 0.0, a, 0.0, 3.0,  # type: ignore[arg-type]
                             np.array([2.29, 1.0, 1.0])) is not None
    assert PlanBraking.along(arc, 0.0, a, 0.0, 3.0,  # type: ignore[arg-type]
                             np.array([2.0, 1.0, 1.31])) is None


def test_the_hold_of_failed_solves_brakes_along_the_last_plan_while_on_it(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # Three failed solves with the vehicle on the last solution at speed: the hold brakes
    # along that solution's path (PlanBraking), every braking setpoint on it, and holds at
    # rest where the stop ends.
    g = _guidance(goal_source=_FixedGoals([np.array([4.0, 2.0, 1.2])]))
    _see_free(g, x_max=6.2)
    t = _fly_to_explore(g)
    g.step(t, _state(t, HOME))
    period = g.config.trajectory.replan_period_s
    for k in range(1, 11):  # speed up along the plan
        tk = t + k * period
        assert g.solution is not None
        chi = g.solution.state_at(tk)
        g.step(tk, _state(tk, chi[0:3], chi[3:6]))
    t += 10 * period
    last = g.solution
    assert last is not None

    def fail(*args: object, **kwargs: object) -> None:
        raise MpcInfeasible("test")

    monkeypatch.setattr(g.mpc, "plan", fail)
    for k in (1, 2, 3):
        tk = t + k * period
        chi = last.state_at(tk)
        g.step(tk, _state(tk, chi[0:3], chi[3:6]))
    t3 = t + 3 * period
    assert g.phase is Phase.HOLD and g.counters.plan_brakes == 1
    speed = float(np.linalg.norm(last.state_at(t3)[3:6]))
    assert speed > 0.3
    planned = g.planned_setpoints()
    a = g.config.trajectory.max_accel_m_s2
    assert abs(planned[-1].time_s - (t3 + speed / a)) < period  # from the MPC tick
    np.testing.assert_allclose(planned[-1].vel_enu_m_s, 0.0)
    dense = last.states_at(np.linspace(t3, last.end_s, 2000))[0][:, 0:3]
    for sp in planned:
        assert float(np.min(np.linalg.norm(dense - sp.position_enu_m, axis=1))) < 2e-3
    arc = float(np.sum(np.linalg.norm(np.diff(dense[np.linalg.norm(
        dense - dense[0], axis=1) <= 1.0], axis=0), axis=1)))
    assert arc > speed * speed / (2 * a)


def test_planned_setpoints_span_the_whole_horizon_or_the_braking() -> None:
    # What the daemon streams while the next solve runs: the whole MPC solution (so that a
    # late solve does not leave it without a plan), and while braking into a hold, the braking
    # profile down to the stop.
    g = _guidance(goal_source=_FixedGoals([np.array([4.0, 2.0, 1.2])]))
    t = _fly_to_explore(g)
    pos = np.asarray(g.step(t, _state(t, HOME)).position_enu_m)
    sol = g.solution
    assert sol is not None
    planned = g.planned_setpoints()
    rate = g.params.setpoint_rate_hz
    assert planned[0].time_s == pytest.approx(sol.t0_s)
    assert planned[-1].time_s == pytest.approx(sol.end_s, abs=1.0 / rate)
    assert planned[-1].time_s - planned[0].time_s > 10 * g.config.trajectory.replan_period_s
    np.testing.assert_allclose(planned[0].position_enu_m, sol.state_at(sol.t0_s)[0:3])
    assert g.planned_setpoints()[5].time_s == planned[5].time_s  # cached, same solution

    g._hold(t + 0.1, _state(t + 0.1, pos, vel=[1.0, 0.0, 0.0]))
    g._last_step_t = t + 0.1
    braking = g.planned_setpoints()
    a = g.config.trajectory.max_accel_m_s2
    assert len(braking) > 1
    assert braking[-1].time_s == pytest.approx(t + 0.1 + 1.0 / a)
    np.testing.assert_allclose(braking[-1].position_enu_m, pos + np.array([0.5 / a, 0.0, 0.0]))
    np.testing.assert_allclose(braking[-1].vel_enu_m_s, 0.0)


def test_a_late_step_solves_the_latest_mpc_tick_only() -> None:
    # A caller that fell 0.5 s behind (five MPC periods) gets one solve, for now, started from
    # the last solution at that time; not five solves for times already past.
    g = _guidance(goal_source=_FixedGoals([np.array([4.0, 2.0, 1.2])]))
    t = _fly_to_explore(g)
    g.step(t, _state(t, HOME))
    period = g.config.trajectory.replan_period_s
    solves, skipped = g.counters.mpc_solves, g.counters.mpc_ticks_skipped
    prev = g.solution
    assert prev is not None
    late = t + 5 * period + 0.01
    expected_start = prev.state_at(prev.t0_s + 5 * period)
    g.step(late, _state(late, expected_start[0:3], vel=expected_start[3:6]))
    assert g.counters.mpc_solves + g.counters.mpc_infeasible == solves + 1
    assert g.counters.mpc_ticks_skipped == skipped + 4
    assert g.solution is not None and g.solution.t0_s == pytest.approx(prev.t0_s + 5 * period)
    np.testing.assert_allclose(g.solution.state_at(g.solution.t0_s)[0:3], expected_start[0:3],
                               atol=1e-6)


def test_goal_unreachable_selects_a_new_goal(monkeypatch: pytest.MonkeyPatch) -> None:
    goals = _FixedGoals([np.array([4.0, 2.0, 1.2]), np.array([3.0, 3.0, 1.2])])
    g = _guidance(goal_source=goals)
    real_plan = g.planner.plan
    first = {"done": False}

    def plan(start, goal, **kw):
        if not first["done"]:
            first["done"] = True
            raise GoalUnreachable("test")
        return real_plan(start, goal, **kw)

    monkeypatch.setattr(g.planner, "plan", plan)
    _fly_to_explore(g)
    assert g.counters.goal_unreachable == 1
    assert goals.calls == 2
    np.testing.assert_allclose(g.goal_enu_m, [3.0, 3.0, 1.2])
    assert g.path is not None


@pytest.mark.parametrize("home", [HOME, HOME + np.array([0.09, -0.08, 0.05])],
                         ids=["HOME", "HOME-offset"])
def test_return_and_land_after_coverage(home: np.ndarray) -> None:
    # One goal away from home, then covered: the guidance flies there, back home and lands on
    # the home point (HOME lies on a voxel face, the other nowhere special: the path home ends
    # on the point, not on its voxel's centre).
    goal = np.array([4.0, 2.6, 1.2])
    g = Guidance(load_config("tactical-greedy"), BOUNDS, home,
                 goal_source=_FixedGoals([goal]))  # type: ignore[arg-type]
    _see_free(g, x_max=math.inf)  # a room it has seen: it flies there and back
    t = _fly_to_explore(g)
    pos = home.copy()
    vel = np.zeros(3)
    floor = 0.1
    far = 0.0
    land_start = None
    while g.phase is not Phase.DONE and t < 200.0:
        sp = g.step(t, _state(t, pos, vel))
        if land_start is None and g.phase is Phase.LAND:
            land_start = (pos.copy(), vel.copy())
        # A perfectly tracking vehicle standing on a floor.
        pos = np.asarray(sp.position_enu_m, dtype=float).copy()
        vel = np.asarray(sp.vel_enu_m_s, dtype=float).copy()
        if pos[2] <= floor:
            pos[2], vel[2] = floor, 0.0
        far = max(far, float(np.linalg.norm(pos - home)))
        t += 0.02
    assert g.phase is Phase.DONE
    assert far > 2.0  # it went to the goal
    assert g.events["explore"] < g.events["covered"] < g.events["home"] < g.events["done"]
    # Landing started nearly at rest (below HOME_REST_SPEED_M_S: the last few centimetres of
    # the MPC's approach) on the home point (where an FC's LAND descends), and touched down
    # there.
    assert land_start is not None
    assert np.linalg.norm(land_start[1]) < HOME_REST_SPEED_M_S
    assert np.linalg.norm(land_start[0] - home) < 0.06
    assert np.linalg.norm(pos[:2] - home[:2]) < 0.06
    assert pos[2] == pytest.approx(floor)


def test_the_turn_around_of_an_overshoot_past_home_is_not_rest() -> None:
    # Arriving, the vehicle is thrown 0.15 m past the home point and stands still there for an
    # instant, when the guidance looks (the turn-around of an overshoot: PX4's lag at the end
    # of a brisk approach). Landing does not start there: the vehicle is flown back and lands
    # on the home point.
    goal = np.array([4.0, 2.6, 1.2])
    g = _guidance(goal_source=_FixedGoals([goal]))
    _see_free(g, x_max=math.inf)
    t = _fly_to_explore(g)
    past = HOME + 0.15 * (HOME - goal) / np.linalg.norm(HOME - goal)
    pos, vel = HOME.copy(), np.zeros(3)
    thrown = False
    still: int | None = None  # standing still at `past` until this many replans
    land_start = None
    while g.phase is not Phase.DONE and t < 200.0:
        sp = g.step(t, _state(t, pos, vel))
        if land_start is None and g.phase is Phase.LAND:
            land_start = pos.copy()
        pos = np.asarray(sp.position_enu_m, dtype=float).copy()
        vel = np.asarray(sp.vel_enu_m_s, dtype=float).copy()
        if not thrown and "covered" in g.events and np.linalg.norm(pos - HOME) < 0.1:
            thrown, still = True, g.counters.replans + 1
        if still is not None:
            if g.counters.replans < still:
                pos, vel = past.copy(), np.zeros(3)
            else:
                still = None
        if pos[2] <= 0.1:
            pos[2], vel[2] = 0.1, 0.0
        t += 0.02
    assert thrown and g.phase is Phase.DONE
    assert land_start is not None
    assert np.linalg.norm(land_start - HOME) < 0.06


def test_a_vehicle_that_never_reads_at_rest_at_home_lands_after_the_settle_time() -> None:
    # A velocity estimate biased by 0.15 m/s (above HOME_REST_SPEED_M_S) never reads at rest:
    # once the path home has ended the vehicle lands anyway, HOME_SETTLE_S later.
    goal = np.array([4.0, 2.6, 1.2])
    g = _guidance(goal_source=_FixedGoals([goal]))
    _see_free(g, x_max=math.inf)
    t = _fly_to_explore(g)
    bias = np.array([0.0, 0.15, 0.0])
    assert np.linalg.norm(bias) > HOME_REST_SPEED_M_S
    pos, vel = HOME.copy(), np.zeros(3)
    land_start = None
    while g.phase is not Phase.DONE and t < 200.0:
        sp = g.step(t, _state(t, pos, vel + (bias if "covered" in g.events else 0.0)))
        if land_start is None and g.phase is Phase.LAND:
            land_start = t
        pos = np.asarray(sp.position_enu_m, dtype=float).copy()
        vel = np.asarray(sp.vel_enu_m_s, dtype=float).copy()
        if pos[2] <= 0.1:
            pos[2], vel[2] = 0.1, 0.0
        t += 0.02
    assert g.phase is Phase.DONE
    assert land_start is not None
    assert np.linalg.norm(pos[:2] - HOME[:2]) < 0.1
    # It waited: the path home (2.9 m at about 1 m/s) ends well before this.
    assert land_start - g.events["covered"] > HOME_SETTLE_S


def test_map_round_trip(tmp_path) -> None:
    g = _guidance()
    g.map.set_state(np.array([[3, 4, 5], [10, 10, 3]]), OCCUPIED)
    written = save_map(g.map, tmp_path / "map")
    loaded = load_map(written)
    np.testing.assert_array_equal(loaded.state, g.map.state)
    assert loaded.voxel_size_m == g.map.voxel_size_m


def test_params_name_the_field() -> None:
    from tacflight.params import GuidanceParams

    with pytest.raises(ValueError, match="guidance.replan_rate_hz"):
        GuidanceParams(replan_rate_hz=-1.0)
    with pytest.raises(ValueError, match="guidance.max_goal_retries"):
        GuidanceParams(max_goal_retries=0)
    assert math.isclose(load_config("tactical-greedy").guidance.replan_rate_hz, 2.0)


def test_restore_from_a_checkpoint_resumes_exploring_with_the_map() -> None:
    # A first guidance maps an obstacle; a second one, restored from its voxel states in the
    # air, has the same map, skips the take-off and explores from where the vehicle is.
    first = _guidance()
    first.map.set_state(np.array([[5, 19, 6], [6, 19, 6]]), OCCUPIED)
    first.map.set_state(np.array([[8, 8, 6], [9, 8, 6]]), 1)
    second = _guidance(goal_source=_FixedGoals([np.array([4.0, 2.0, 1.2])]))
    second.restore(first.map.state, Phase.EXPLORE, {"takeoff": 3.0, "explore": 12.0})
    np.testing.assert_array_equal(second.map.state, first.map.state)
    here = np.array([2.0, 2.0, 1.2])
    sp = second.step(50.0, _state(50.0, here))
    assert second.phase in (Phase.EXPLORE, Phase.HOLD)
    assert second.events["takeoff"] == 3.0
    assert second.path is not None  # it planned to the goal from where it is
    np.testing.assert_allclose(second.path.points_enu_m[0], here, atol=0.3)
    assert np.linalg.norm(np.asarray(sp.position_enu_m) - here) < 0.5
    with pytest.raises(ValueError, match="shape"):
        second.restore(np.zeros((3, 3, 3), np.uint8), Phase.EXPLORE)


def test_return_home_command_returns_then_lands() -> None:
    g = _guidance(goal_source=_FixedGoals([np.array([4.0, 2.6, 1.2])]))
    t = _fly_to_explore(g)
    g.return_home()
    pos = HOME.copy()
    g.step(t, _state(t, pos))
    assert g.phase is not Phase.LAND  # already home, but at rest only from now on
    # At rest on the home point for HOME_REST_S (the next replanning tick): landing starts.
    t_rest = t + HOME_REST_S
    while g.phase is not Phase.LAND and t < t_rest + 0.05:
        t += 0.02
        g.step(t, _state(t, pos))
    assert g.phase is Phase.LAND
    assert t >= t_rest
    assert "covered" not in g.events


def test_home_unreachable_lands_where_the_vehicle_is_and_counts_it(
        monkeypatch: pytest.MonkeyPatch) -> None:
    g = _guidance(goal_source=_FixedGoals([np.array([4.0, 2.6, 1.2])]))
    t = _fly_to_explore(g)
    assert g.counters.landed_away == 0

    def plan(start, goal, **kw):
        raise GoalUnreachable("test: home walled off")

    monkeypatch.setattr(g.planner, "plan", plan)
    g.return_home()
    away = np.array([4.0, 2.6, 1.2])
    g.step(t + 1.0, _state(t + 1.0, away))
    assert g.phase is Phase.LAND and g.counters.landed_away == 1
    assert g.path is None
    # Nothing under it is mapped, and no spot is seen clear: it lands here all the same.
    assert g.counters.landings_unclear == 1 and g.counters.landing_spot_moves == 0


@pytest.mark.parametrize("desk", [True, False], ids=["over-a-desk", "over-the-floor"])
def test_home_unreachable_lands_at_the_nearest_spot_with_nothing_under_it(
        monkeypatch: pytest.MonkeyPatch, desk: bool) -> None:
    # The room seen free; home walled off (the planner says so of home only). Over a desk
    # (x 3.4-4.6, y 2.0-3.2, up to 0.8 m) the vehicle flies to the nearest voxel whose
    # column down to the ground is seen free and lands there; over the floor it lands at once.
    away = np.array([4.0, 2.6, 1.2])
    g = _guidance(goal_source=_FixedGoals([away]))
    _see_free(g, x_max=math.inf)
    lo, hi = g.map.grid.index_of(np.array([[3.41, 2.01, 0.01], [4.59, 3.19, 0.79]]))
    desk_ijk = np.argwhere(np.ones(hi - lo + 1, dtype=bool)) + lo
    if desk:
        g.map.set_state(desk_ijk, OCCUPIED)
    t = _fly_to_explore(g)
    real_plan = g.planner.plan

    def plan(start, goal, **kw):
        if np.allclose(goal, HOME):
            raise GoalUnreachable("test: home walled off")
        return real_plan(start, goal, **kw)

    monkeypatch.setattr(g.planner, "plan", plan)
    g.return_home()
    pos, vel, floor = away.copy(), np.zeros(3), 0.1
    while g.phase is not Phase.DONE and t < 120.0:
        sp = g.step(t, _state(t, pos, vel))
        pos = np.asarray(sp.position_enu_m, dtype=float).copy()
        vel = np.asarray(sp.vel_enu_m_s, dtype=float).copy()
        if pos[2] <= floor:
            pos[2], vel[2] = floor, 0.0
        t += 0.02
    assert g.phase is Phase.DONE and pos[2] == pytest.approx(floor)
    assert g.counters.landed_away == 1 and g.counters.landings_unclear == 0
    on_desk = bool(np.all((pos[:2] > [3.4 - 0.25, 2.0 - 0.25]) & (pos[:2] < [4.6 + 0.25,
                                                                           3.2 + 0.25])))
    if desk:
        # Off the desk by the clearance paths keep (0.4 m: within the vehicle's radius alone
        # the rotors stopped 0.06 m from the desk's edge), at the desk's nearest free column.
        assert g.counters.landing_spot_moves == 1
        assert not on_desk, pos
        gap = np.maximum(np.maximum([3.4, 2.0] - pos[:2], pos[:2] - [4.6, 3.2]), 0.0)
        keep = g.config.planning.clearance_m + g.config.guidance.planning_margin_m
        assert float(np.hypot(*gap)) >= keep - 1e-6, (pos, keep)
        assert np.linalg.norm(pos[:2] - away[:2]) < 1.2
    else:
        assert g.counters.landing_spot_moves == 0
        assert np.linalg.norm(pos[:2] - away[:2]) < 0.1


def test_resume_from_hold_replans_from_the_measured_state() -> None:
    g = _guidance(goal_source=_FixedGoals([np.array([4.0, 2.0, 1.2]), np.array([3., 3., 1.2])]))
    t = _fly_to_explore(g)
    paths = g.counters.paths
    elsewhere = np.array([2.5, 1.0, 1.1])
    g.resume_from_hold()
    g.step(t + 5.0, _state(t + 5.0, elsewhere))
    assert g.counters.paths > paths
    np.testing.assert_allclose(g.path.points_enu_m[0], elsewhere, atol=0.3)


def _band_top_weights(g: Guidance, ij: tuple[int, int]) -> tuple[float, float, int]:
    """Planner weights at the top in-band voxel of column ``ij`` and at the in-band voxel a
    whole clearance below the first layer above the band; and the index of that layer."""
    zc = g.map.grid.centers()[2]
    above = np.nonzero(zc > HOME[2] + g.params.flight_ceiling_above_home_m)[0][0]
    clearance = g.config.planning.clearance_m + g.params.planning_margin_m
    k_clear = above - math.ceil(clearance / g.map.grid.voxel_size_m - 1e-9)
    graph = g.planner.graph
    w = graph.weight_np[graph.vertex_of_ijk(np.array([[*ij, above - 1], [*ij, k_clear]]))]
    return float(w[0]), float(w[1]), int(above)


def test_unseen_space_above_the_band_keeps_the_vehicle_a_clearance_below_it() -> None:
    # A forward camera does not see straight up (a ceiling beam just above the band): while
    # the space above the flight band is unseen, the band's voxels within the planner's
    # clearance of it are blocked and its voxels are obstacle points for the MPC. Seen free,
    # they are neither.
    g = _guidance(goal_source=_FixedGoals([np.array([4.0, 2.0, 1.2])]))
    ij = (20, 12)
    top, below, above = _band_top_weights(g, ij)
    assert math.isinf(top) and math.isfinite(below)
    lo, hi = g.map.grid.center_of(np.array([[*ij, above], [*ij, above]]))
    box = (lo - 0.05, hi + 0.05)
    assert len(g._obstacles.obstacle_points_in_box(*box)) == 1
    assert len(g.map.obstacle_points_in_box(*box)) == 0  # not in the map's O

    t = _fly_to_explore(g)
    nx, ny, nz = g.map.shape
    seen = np.argwhere(np.ones((nx, ny, nz - above), dtype=bool)) + np.array([0, 0, above])
    g.map.set_state(seen, 1)  # everything above the band seen free
    g.step(t + 1.0, _state(t + 1.0, HOME))
    top, below, _ = _band_top_weights(g, ij)
    assert math.isfinite(top) and math.isfinite(below)
    assert len(g._obstacles.obstacle_points_in_box(*box)) == 0


class _RecordingGoals(_FixedGoals):
    """:class:`_FixedGoals` that records the positions it is asked from and takes every goal
    as detected (so each replanning tick selects anew)."""

    def __init__(self, goals: list[np.ndarray]) -> None:
        super().__init__(goals)
        self.positions: list[np.ndarray] = []

    def select(self, voxel_map, position_m, direction, traversable):
        self.positions.append(np.asarray(position_m, dtype=float).copy())
        return super().select(voxel_map, position_m, direction, traversable)

    def goal_detected(self, voxel_map) -> bool:
        return True


@pytest.mark.parametrize("above_top_voxels", [1, 2])
def test_a_vehicle_above_the_band_plans_and_selects_from_the_band(above_top_voxels: int) -> None:
    # The tracker may leave the vehicle above the band's top voxel (generated world 12: the MPC
    # started from a measured upward acceleration climbed 0.35 m). One voxel above, LPA* plans
    # out of the blocked voxel into a traversable neighbour; two above, that voxel joins no
    # traversable voxel, and the plan and the goal selection start from the nearest one (from
    # the vehicle's voxel, nothing would be reachable and the selector would call the map
    # covered).
    goals = [np.array([4.0, 2.0, 1.2]), np.array([4.0, 3.0, 1.2]), np.array([3.0, 3.0, 1.2])]
    rec = _RecordingGoals(goals)
    g = _guidance(goal_source=rec)
    t = _fly_to_explore(g)
    g.map.set_state(np.argwhere(np.ones(g.map.shape, dtype=bool)), 1)  # all seen free
    grid = g.map.grid
    zc = grid.centers()[2]
    top = int(np.nonzero(zc <= HOME[2] + g.params.flight_ceiling_above_home_m)[0][-1])
    ij = grid.index_of(np.array([[2.5, 1.5, 1.0]]))[0][:2]
    pos = grid.center_of(np.array([[*ij, top + above_top_voxels]]))[0] + np.array([0, 0, 0.05])
    band_top = grid.center_of(np.array([[*ij, top]]))[0]
    calls = rec.calls
    g.step(t + 1.0, _state(t + 1.0, pos))
    g.step(t + 2.0, _state(t + 2.0, pos))
    assert rec.calls > calls
    asked = rec.positions[-1]
    path = g.path.points_enu_m
    np.testing.assert_allclose(path[0], pos, atol=0.01)  # the MPC's prediction of it
    if above_top_voxels == 1:
        np.testing.assert_allclose(asked, pos, atol=1e-9)
        assert g.counters.reentries == 0
    else:
        np.testing.assert_allclose(asked, band_top, atol=1e-9)
        np.testing.assert_allclose(path[1], band_top, atol=1e-9)
        assert g.counters.reentries >= 1
        assert g.counters.goal_unreachable == 0


def test_the_start_from_the_band_is_one_the_vehicle_has_a_line_of_sight_to(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # Of the traversable voxels within reach, the nearest one the vehicle's voxel sees: the
    # path flies there straight, so not through an occupied voxel.
    g = _guidance()
    grid = g.map.grid
    ijk = grid.index_of(np.array([[2.5, 1.5, 2.0]]))[0]
    below, aside = ijk + np.array([0, 0, -2]), ijk + np.array([2, 0, -2])
    mask = np.zeros(grid.shape, dtype=bool)
    mask[tuple(below)] = mask[tuple(aside)] = True
    graph = g.planner.graph
    monkeypatch.setattr(graph, "traversable_grid", lambda lo=None, hi=None: (
        mask if lo is None else mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]))
    pos = grid.center_of(ijk.reshape(1, 3))[0]
    assert np.linalg.norm(grid.center_of(aside.reshape(1, 3))[0] - pos) <= 0.6
    np.testing.assert_allclose(g._plan_start(pos), grid.center_of(below.reshape(1, 3))[0])
    g.map.set_state((ijk + np.array([0, 0, -1])).reshape(1, 3), OCCUPIED)
    np.testing.assert_allclose(g._plan_start(pos), grid.center_of(aside.reshape(1, 3))[0])
    assert g.counters.reentries == 2
    mask[tuple(aside)] = False  # nothing in sight: the nearest, so that something is reachable
    np.testing.assert_allclose(g._plan_start(pos), grid.center_of(below.reshape(1, 3))[0])
    mask[tuple(below)] = False  # nothing within reach: from the vehicle's voxel
    np.testing.assert_allclose(g._plan_start(pos), pos)


def test_unseen_space_above_the_band_can_be_turned_off() -> None:
    import dataclasses

    cfg = _tactical(unseen_above_band_is_obstacle=False)
    g = Guidance(cfg, BOUNDS, HOME)
    top, below, _ = _band_top_weights(g, (20, 12))
    assert math.isfinite(top) and math.isfinite(below)
    with pytest.raises(ValueError, match="guidance.unseen_above_band_is_obstacle"):
        dataclasses.replace(cfg.guidance, unseen_above_band_is_obstacle=1)


def _fly(g: Guidance, t: float, until_s: float) -> tuple[float, list[tuple[float, ...]]]:
    """Step a perfectly tracking vehicle from home to ``until_s``; (t, [(t, x, speed, yaw
    rate)])."""
    pos, vel = HOME.copy(), np.zeros(3)
    trace = []
    while t < until_s:
        sp = g.step(t, _state(t, pos, vel))
        pos = np.asarray(sp.position_enu_m, dtype=float).copy()
        vel = np.asarray(sp.vel_enu_m_s, dtype=float).copy()
        trace.append((t, float(pos[0]), float(np.linalg.norm(vel)), float(sp.yaw_rate_rad_s)))
        t += 0.02
    return t, trace


@pytest.mark.parametrize("stop", [True, False])
def test_the_vehicle_stops_short_of_unseen_space_looks_around_then_creeps(stop: bool) -> None:
    # Seen free up to x = 3 m, unseen beyond (no camera here: nothing new is ever seen), a
    # goal at x = 5.5 m: the vehicle stops the MPC's collision radius short of the unseen
    # space, stands, turns on the spot, stops again and then creeps on at the creep speed.
    # Without the rule it flies into the unseen space at speed.
    cfg = _tactical(stop_short_of_unseen=stop)
    g = Guidance(cfg, BOUNDS, HOME, goal_source=_FixedGoals([np.array([5.5, 1.5, 1.2])]))
    edge = 3.0
    _see_free(g, x_max=edge)
    t = _fly_to_explore(g)
    t, trace = _fly(g, t, t + 40.0)
    _times, xs, speeds, yaw_rates = (np.array(v) for v in zip(*trace, strict=True))
    radius = cfg.trajectory.collision_radius_m
    beyond = xs > edge - radius + 0.5 * g.map.grid.voxel_size_m + 0.05
    if not stop:
        assert xs.max() > edge + 0.5 and speeds[xs > edge].max() > 0.6
        assert g.counters.unseen_holds == 0
        return
    assert g.counters.unseen_holds > 0
    assert g.counters.look_arounds == 1 and g.counters.creeps == 1
    turning = np.nonzero(np.abs(yaw_rates) > 0.5 * cfg.guidance.scan_yaw_rate_rad_s)[0]
    assert turning.size  # it looked around ...
    # ... before it went past the stop (to within the sampling of the path, half a voxel)
    assert not beyond[: turning[0] + 1].any()
    assert beyond.any() and xs.max() > edge + 0.5  # then it crept on into unseen space
    out = slice(0, int(np.argmax(xs)))  # (on the way back, through its own footprint, not)
    assert speeds[out][xs[out] > edge].max() <= cfg.guidance.creep_speed_m_s + 0.1


@pytest.mark.parametrize(("beside_m", "rule"), [(0.4, True), (0.8, True), (0.4, False)])
def test_the_vehicle_stops_short_of_unseen_space_beside_the_path(beside_m: float,
                                                                 rule: bool) -> None:
    # Everything seen free but a block of unseen voxels in the flight band, its nearest voxel
    # centres beside_m to the side of a straight path east (the path's own voxels all seen):
    # 0.4 m, nearer than the collision radius, and the vehicle stops short of it (where the
    # path comes within the radius of those centres), looks around and creeps past; 0.8 m,
    # or with the rule off, and it flies past at speed. (The planner and the MPC see only
    # occupied voxels: an unseen face there is free space to them.)
    cfg = _tactical(stop_short_of_unseen_beside=rule)
    g = Guidance(cfg, BOUNDS, HOME, goal_source=_FixedGoals([np.array([5.5, 1.5, 1.2])]))
    _see_free(g, x_max=6.0)
    ijk = np.argwhere(np.ones(g.map.shape, dtype=bool))
    c = g.map.grid.center_of(ijk)
    h = g.map.grid.voxel_size_m
    near_y = HOME[1] + beside_m
    block = ((np.abs(c[:, 0] - 3.2) < h) & (c[:, 1] > near_y - 0.5 * h)
             & (c[:, 1] < near_y + 2.5 * h) & (np.abs(c[:, 2] - HOME[2]) < 2.5 * h))
    g.map.set_state(ijk[block], 0)
    assert abs(c[block][:, 1].min() - near_y) < 1e-6
    t = _fly_to_explore(g)
    t, trace = _fly(g, t, t + 40.0)
    _times, xs, speeds, yaw_rates = (np.array(v) for v in zip(*trace, strict=True))
    radius = cfg.trajectory.collision_radius_m
    if beside_m > radius or not rule:
        assert g.counters.look_arounds == 0 and g.counters.creeps == 0
        assert speeds[(xs > 2.6) & (xs < 3.8)].max() > 0.6
        return
    stop_x = c[block][:, 0].min() - math.sqrt(radius ** 2 - beside_m ** 2)
    # (Nothing is ever seen here: it stops, looks and creeps again on the way back.)
    assert g.counters.unseen_holds > 0 and g.counters.look_arounds >= 1
    assert g.counters.creeps >= 1
    turning = np.nonzero(np.abs(yaw_rates) > 0.5 * cfg.guidance.scan_yaw_rate_rad_s)[0]
    assert turning.size
    assert xs[: turning[0] + 1].max() <= stop_x + 0.5 * h + 0.05  # stopped short of it
    assert xs.max() > 3.8  # then crept past
    out = np.arange(len(xs)) < int(np.argmax(xs))  # (on the way out)
    passing = out & (xs > stop_x + 0.1) & (xs < 3.4)
    assert passing.any() and speeds[passing].max() <= cfg.guidance.creep_speed_m_s + 0.1


def test_the_space_the_vehicle_occupies_is_marked_free() -> None:
    # A vehicle resumed in the air in unseen space is not boxed in by the space it occupies:
    # its footprint (the voxels within its radius) becomes FREE, and nothing else does; O
    # voxels stay O.
    g = _guidance()
    here = np.array([3.0, 2.0, 1.5])
    ijk = g.map.grid.index_of(here.reshape(1, 3))
    g.map.set_state(ijk + np.array([[1, 0, 0]]), OCCUPIED)
    g.restore(g.map.state, Phase.EXPLORE)
    g.step(50.0, _state(50.0, here))
    centres = g.map.grid.center_of(np.argwhere(g.map.explored))
    near = np.linalg.norm(centres - g.map.grid.center_of(ijk), axis=1)
    assert near.max() <= g.config.planning.vehicle_radius_m + 1e-9
    assert len(centres) == len(g._footprint)
    assert g.map.state[tuple((ijk + np.array([1, 0, 0]))[0])] == OCCUPIED


class _ViewpointGoal:
    """One viewpoint goal (the point to fly to, the target to see from there), then None."""

    def __init__(self, goal: np.ndarray, target: np.ndarray, viewpoint: bool) -> None:
        self.goal, self.target, self.viewpoint = goal, target, viewpoint
        self.calls = 0

    def select(self, voxel_map, position_m, direction, traversable):
        self.calls += 1
        if self.calls > 1:
            return None
        outer = self

        class _Choice:
            goal_enu_m = outer.goal
            goal_voxel = voxel_map.grid.index_of(outer.target.reshape(1, 3))[0]
            viewpoint = outer.viewpoint

        return _Choice()

    def goal_detected(self, voxel_map) -> bool:
        return False


def _exploring_toward(goal: np.ndarray, target: np.ndarray,
                      viewpoint: bool) -> tuple[Guidance, float]:
    """A guidance with one (viewpoint) goal, the room seen free, taken off and exploring:
    (the guidance, the time [s])."""
    g = _guidance(goal_source=_ViewpointGoal(goal, target, viewpoint))
    _see_free(g, x_max=6.0)
    return g, _fly_to_explore(g)


@pytest.mark.parametrize("viewpoint", [True, False])
def test_at_a_viewpoint_the_vehicle_turns_to_face_the_target(viewpoint: bool) -> None:
    # Flying east to a viewpoint whose target lies due north (90 deg left of the arrival
    # heading): arrived, the vehicle turns left on the spot until the camera's horizontal
    # field of view has swept across the target (90 deg + half the hfov), once, and then
    # asks for the next goal. A goal that is not a viewpoint gets no such turn.
    goal, target = np.array([3.5, 1.5, 1.2]), np.array([3.5, 3.9, 1.2])
    g, t = _exploring_toward(goal, target, viewpoint)
    pos, vel, yaw = HOME.copy(), np.zeros(3), 0.0
    yaws, near = [], []
    while g.goals.calls < 2 and t < 60.0:
        sp = g.step(t, _state(t, pos, vel, yaw))
        pos = np.asarray(sp.position_enu_m, dtype=float).copy()
        vel = np.asarray(sp.vel_enu_m_s, dtype=float).copy()
        yaw = float(sp.yaw_rad)
        yaws.append(yaw)
        near.append(float(np.linalg.norm(pos - goal)) < 0.5)
        t += 0.02
    assert g.goals.calls == 2  # the next goal was asked for
    yaws_a, near_a = np.unwrap(np.array(yaws)), np.array(near)
    if not viewpoint:
        assert g.counters.view_turns == 0
        assert abs(yaws_a[-1] - yaws_a[np.argmax(near_a)]) < math.radians(20)
        return
    assert g.counters.view_turns == 1
    arrived = int(np.argmax(near_a))
    turn = yaws_a[-1] - yaws_a[arrived]
    want = math.pi / 2 + math.radians(g.config.camera.hfov_deg) / 2
    assert turn == pytest.approx(want, abs=math.radians(15))
    # It turned at the viewpoint, not on the way.
    assert np.abs(np.diff(yaws_a[:arrived])).max() < math.radians(5)


def test_a_viewpoint_path_dropped_on_the_way_gets_no_turn_at_speed() -> None:
    # The path to a viewpoint dropped mid-flight (three infeasible MPC solves in a row clear
    # it): that is no arrival. A turn on the spot there would hold the vehicle where it is,
    # at speed (it overshot into a wall so on a generated world); it asks for a new goal.
    goal, target = np.array([5.5, 1.5, 1.2]), np.array([5.5, 3.9, 1.2])
    g, t = _exploring_toward(goal, target, True)
    pos, vel = HOME.copy(), np.zeros(3)
    while float(np.linalg.norm(vel)) < 0.8 and t < 30.0:
        sp = g.step(t, _state(t, pos, vel))
        pos = np.asarray(sp.position_enu_m, dtype=float).copy()
        vel = np.asarray(sp.vel_enu_m_s, dtype=float).copy()
        t += 0.02
    assert float(np.linalg.norm(vel)) >= 0.8 and g.goals.calls == 1
    g._clear_path()
    g._replan_now = True
    g.step(t, _state(t, pos, vel))
    assert g.counters.view_turns == 0 and not g._look
    assert g.goals.calls == 2


@pytest.mark.parametrize("in_band", [True, False])
def test_the_floor_is_no_cover_for_the_shelter_cost(in_band: bool) -> None:
    # A mapped floor 1 m below a vehicle in the band lies inside the tactical shelter band
    # [μ6, μ7]: counted as cover it draws every path down to it, whatever the walls. Only the
    # wall at x = 0 (every height) is cover with cover_in_band_only, so κ is 1 in the middle
    # of the room and near its minimum 0.8 m from the wall; the MPC's r_O is the wall's, not
    # the floor's.
    from tacflight.planning.cost import weighing

    cfg = _tactical(cover_in_band_only=in_band)
    g = Guidance(cfg, BOUNDS, HOME, goal_source=_FixedGoals([np.array([4.0, 2.0, 1.2])]))
    grid = g.map.grid
    centres = grid.center_of(np.argwhere(np.ones(g.map.shape, dtype=bool)))
    states = np.full(len(centres), 1, dtype=np.uint8)  # all seen free...
    states[(centres[:, 2] < 0.0) | (centres[:, 0] < 0.0)] = OCCUPIED  # ...but floor, west wall
    g.restore(states.reshape(g.map.shape), Phase.EXPLORE)
    g.step(50.0, _state(50.0, HOME))
    graph = g.planner.graph
    mid = grid.index_of(np.array([[4.0, 2.0, 0.9]]))
    near = grid.index_of(np.array([[0.7, 2.0, 0.9]]))  # 0.8 m from the wall's centres
    w_mid, w_near = graph.weight_np[graph.vertex_of_ijk(np.vstack([mid, near]))]
    floor_d = float(g.map.distance_grid()[tuple(mid[0])])
    assert floor_d == pytest.approx(1.0)
    point = np.array([[4.0, 2.0, 0.9]])
    r_o = g._obstacles.nearest_obstacle_point(point)[0]
    # The MPC's distance bands (24)-(26) keep all of O: the floor.
    d_bands = g._obstacles.obstacle_distance(point)[0]
    assert d_bands == pytest.approx(float(g.map.obstacle_distance(point)[0]))
    assert d_bands < 1.5
    if in_band:
        assert w_mid == 1.0
        assert w_near == pytest.approx(cfg.planning.shelter_cost_min)
        assert r_o[0] < 0.0 and abs(r_o[2] - 0.9) < 0.2  # on the wall, at flight height
    else:
        assert w_mid == pytest.approx(float(weighing(
            np.array([floor_d - g.params.planning_margin_m]), cfg.planning)[0]))
        assert w_mid < 0.7
        assert r_o[2] < 0.0  # on the floor


def test_the_turn_at_a_viewpoint_starts_only_once_the_vehicle_is_at_rest() -> None:
    # The path's end counts as reached within 0.5 m of it, where the MPC is still braking;
    # the turn holds the position where it starts, so it waits until the vehicle is slow.
    goal, target = np.array([3.5, 1.5, 1.2]), np.array([3.5, 3.9, 1.2])
    g, t = _exploring_toward(goal, target, True)
    pos, vel = HOME.copy(), np.zeros(3)
    speed_at_turn = None
    while g.goals.calls < 2 and t < 60.0:
        state = _state(t, pos, vel)
        before = g.counters.view_turns
        sp = g.step(t, state)
        if g.counters.view_turns > before:
            speed_at_turn = float(np.linalg.norm(vel))
            gap = float(np.linalg.norm(pos - goal))
        pos = np.asarray(sp.position_enu_m, dtype=float).copy()
        vel = np.asarray(sp.vel_enu_m_s, dtype=float).copy()
        t += 0.02
    assert speed_at_turn is not None and g.counters.view_turns == 1
    assert speed_at_turn < LOOK_START_SPEED_M_S
    assert gap < 0.5


def test_the_unseen_zone_kept_incrementally_is_the_dilation_of_the_unseen_space() -> None:
    # The zone the planner keeps its clearance from (unseen voxels above the band, dilated by
    # the clearance ball, in the band) is brought up to date box by box: after random map
    # changes it is what a dilation of the whole grid gives, and the reported changes are
    # exactly the voxels that entered or left it.
    from scipy import ndimage

    g = Guidance(_tactical(), BOUNDS, HOME)
    rng = np.random.default_rng(3)

    def full() -> np.ndarray:
        unseen = (g.map.state == 0) & g._unseen_layers[None, None, :]
        grown = ndimage.binary_dilation(unseen, structure=g._unseen_ball)
        return grown & ~g._out_of_band[None, None, :]

    assert np.array_equal(g._unseen_zone, full()) and g._unseen_zone.any()
    every = np.argwhere(np.ones(g.map.shape, dtype=bool))
    g.map.set_state(every[g._unseen_layers[every[:, 2]]], 1)  # all above the band seen
    before = g._unseen_zone.copy()
    changed = g._update_unseen_zone()
    assert not g._unseen_zone.any()
    assert np.array_equal(np.sort(changed), np.flatnonzero(before))
    shape = np.asarray(g.map.shape)
    n_changed = 0
    for _ in range(40):
        centre = rng.integers(0, shape)
        ijk = np.clip(centre + rng.integers(-3, 4, size=(int(rng.integers(1, 30)), 3)), 0,
                      shape - 1)
        g.map.set_state(ijk, int(rng.choice([0, 0, 1, 2])))
        before = g._unseen_zone.copy()
        changed = g._update_unseen_zone()
        expected = full()
        assert np.array_equal(g._unseen_zone, expected)
        assert np.array_equal(np.sort(changed), np.flatnonzero(expected != before))
        n_changed += changed.size
    assert n_changed > 0


@pytest.mark.parametrize("preset", ["tactical-greedy", "reckless-systematic"])
@pytest.mark.parametrize("cover", [True, False])
def test_the_capped_distance_field_gives_the_planner_and_the_mpc_what_a_full_one_does(
        preset: str, cover: bool) -> None:
    """The guidance caps its map's distance field (``distance_reach_m``): LPA*'s weights from
    it equal those from an uncapped map of the same O, and where it says "beyond the cap" the
    MPC's final condition (25) is the one the true distance gives; the cover field, capped at
    μ7 where the MPC ignores r_O (reckless), gives the weights an uncapped one does."""
    import dataclasses

    from tacflight.guidance import distance_reach_m
    from tacflight.mapping import VoxelMap
    from tacflight.mapping.cover import CoverField
    from tacflight.planning.cost import node_weights
    from tacflight.trajectory.reference import final_accel_magnitude

    cfg = load_config(preset)
    cfg = dataclasses.replace(cfg, guidance=dataclasses.replace(cfg.guidance,
                                                                cover_in_band_only=cover))
    g = Guidance(cfg, BOUNDS, HOME)
    assert g.map._field.cap_m == distance_reach_m(cfg, cover)
    full = VoxelMap(g.map.params)
    rng = np.random.default_rng(11)
    ijk = np.stack([rng.integers(0, s, 6) for s in g.map.shape], axis=-1)
    for m in (g.map, full):
        m.set_state(ijk, OCCUPIED)
    assert np.isinf(g.map.distance_grid()).any()  # the cap is reached somewhere
    shelter = full_shelter = g._shelter()
    if g.cover is not None:  # the cover field, capped for reckless trajectories, and a full one
        assert g.cover._field.cap_m == (cfg.planning.shelter_max_m if preset.startswith("reck")
                                        else math.inf)
        full_cover = CoverField(g.map.grid, g.cover.k0, g.cover.k1)
        full_cover.sync(full)
        full_shelter = full_cover.distance_grid()
    h = g.map.voxel_size_m
    np.testing.assert_array_equal(
        node_weights(g._banded(g.map.distance_grid()), cfg.planning, h, shelter),
        node_weights(g._banded(full.distance_grid()), cfg.planning, h, full_shelter))
    lo, hi = np.asarray(BOUNDS[0]), np.asarray(BOUNDS[1])
    points = rng.uniform(lo, hi, size=(3000, 3))
    beyond = np.isinf(g.map.obstacle_distance(points))
    assert beyond.any()
    top = cfg.trajectory.open_final_accel_m_s2
    assert all(final_accel_magnitude(float(d), cfg.trajectory) == top
               for d in full.obstacle_distance(points[beyond]))


def test_without_a_band_layer_there_is_no_cover_and_the_field_reaches_to_mu7() -> None:
    """A home so high above the map that no layer lies in the flight band: κ then reads O's
    own field, so the map's field is capped no shorter than μ7 (plus the margin)."""
    from tacflight.guidance import distance_reach_m

    cfg = load_config("reckless-systematic")
    g = Guidance(cfg, BOUNDS, np.array([1.5, 1.5, 9.0]))
    assert g.cover is None
    cap = g.map._field.cap_m
    assert cap == distance_reach_m(cfg, cover=False)
    assert cap >= cfg.planning.shelter_max_m + cfg.guidance.planning_margin_m
    assert cap > distance_reach_m(cfg, cover=True)
