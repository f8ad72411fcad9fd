"""The daemon's holds brake: a failsafe hold, and the end of a plan that ran out, stream the
braking profile (position, velocity and deceleration) down to a stop instead of a position
step at the current position (from which a tracker overshoots)."""

from __future__ import annotations

import numpy as np
import pytest

from tacflight.guidance import Phase
from tacflight.messages import Setpoint, VehicleState, quat_from_euler
from tacflight.service.daemon import MissionPhase, _Plan
from tests.service.test_resume_rules import _daemon


def _moving_setpoint(t: float, pos, vel) -> Setpoint:
    return Setpoint(time_s=t, position_enu_m=np.asarray(pos, float),
                    vel_enu_m_s=np.asarray(vel, float), acc_enu_m_s2=np.zeros(3), yaw_rad=0.5,
                    yaw_rate_rad_s=0.0, thrust_n=10.0, quat_wxyz=quat_from_euler(0, 0, 0.5),
                    roll_rad=0.0, pitch_rad=0.0, body_rates_rad_s=np.zeros(3),
                    rotor_thrusts_n=np.full(4, 2.5))


def test_a_plan_that_ran_out_brakes_from_where_it_ended(tmp_path):
    d = _daemon(tmp_path)
    d.phase = MissionPhase.EXPLORE
    a = d.config.core.trajectory.max_accel_m_s2
    end = np.array([1.0, 0.0, 1.2])
    d._plan = _Plan([_moving_setpoint(9.9, end - np.array([0.1, 0.0, 0.0]), [1.0, 0, 0]),
                     _moving_setpoint(10.0, end, [1.0, 0.0, 0.0])], 9.9, Phase.EXPLORE)
    kind, sp = d.current_setpoint(10.0)
    assert kind == "setpoint" and sp.time_s == 10.0  # the plan itself
    late = 10.0 + 1.0 / d.sp.guidance_rate_hz + 0.05
    kind, sp = d.current_setpoint(late)
    assert kind == "setpoint"
    tau = late - 10.0
    assert sp.vel_enu_m_s[0] == pytest.approx(1.0 - a * tau)
    assert sp.position_enu_m[0] == pytest.approx(end[0] + tau - 0.5 * a * tau * tau)
    np.testing.assert_allclose(sp.acc_enu_m_s2, [-a, 0.0, 0.0])
    assert sp.yaw_rad == 0.5
    kind, (where, yaw) = d.current_setpoint(10.0 + 2.0 / a)
    assert kind == "hold" and yaw == 0.5
    np.testing.assert_allclose(where, end + np.array([1.0 / (2 * a), 0.0, 0.0]))


def test_a_failsafe_hold_brakes_from_the_measured_state(tmp_path):
    d = _daemon(tmp_path)
    a = d.config.core.trajectory.max_accel_m_s2
    here, v = np.array([0.5, 0.5, 1.0]), np.array([0.0, -1.2, 0.0])
    d._hold_here(VehicleState(10.0, here, v, quat_from_euler(0.0, 0.0, 0.0), np.zeros(3)))
    stop = here + v * (1.2 / a) / 2
    np.testing.assert_allclose(d.hold_position(), stop)
    kind, sp = d.current_setpoint(10.1)
    assert kind == "setpoint"
    assert -1.2 < sp.vel_enu_m_s[1] < 0.0 and sp.acc_enu_m_s2[1] == pytest.approx(a)
    kind, (where, _yaw) = d.current_setpoint(10.0 + 1.2 / a + 0.01)
    assert kind == "hold"
    np.testing.assert_allclose(where, stop)
    # Standing still, the hold is where it stands.
    d._hold_here(VehicleState(20.0, here, np.zeros(3), quat_from_euler(0, 0, 0), np.zeros(3)))
    kind, (where, _yaw) = d.current_setpoint(20.0)
    assert kind == "hold"
    np.testing.assert_allclose(where, here)
