"""The PX4-like autopilot logic: mode encoding, parameters, arming and mode rules, offboard
availability and loss failsafes, auto-disarm, setpoint validation (pure, synthetic states),
and closed-loop take-off / hold / land / RTL / POSCTL / attitude flight on the simulated
quadrotor (lockstep through ``SitlServer.step``, no sockets)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl.autopilot import (
    PARAM_DEFS,
    AttitudeTarget,
    Autopilot,
    AutopilotConfig,
    FlightMode,
    LandedState,
    ManualInput,
    MavCmd,
    MavResult,
    MavState,
    Parameters,
    ParamType,
    PositionTarget,
)
from sitl.server import SitlConfig, SitlServer
from sitl.tracker import AttitudeSetpoint, Idle, TrajectorySetpoint
from sitl.world import World
from tacflight.messages import VehicleState, quat_from_euler

NAN7 = [math.nan] * 7
ROOM = World.from_table({"name": "room", "bounds_min": [0.0, 0.0, 0.0],
                         "bounds_max": [12.0, 10.0, 4.0], "start": [3.0, 3.0, 1.0]})


def state(position=(0.0, 0.0, 0.1), yaw=0.0, vel=(0.0, 0.0, 0.0), t=0.0) -> VehicleState:
    return VehicleState(time_s=t, position_enu_m=np.array(position, dtype=float),
                        vel_enu_m_s=np.array(vel, dtype=float),
                        quat_wxyz=quat_from_euler(0.0, 0.0, yaw),
                        body_rates_rad_s=np.zeros(3))


def hold_sp(position=(0.0, 0.0, 2.0)) -> PositionTarget:
    return PositionTarget(position_enu_m=np.array(position, dtype=float), yaw_rad=0.0)


def flying(now: float = 0.0, position=(0.0, 0.0, 2.0), **config) -> Autopilot:
    """An autopilot armed and airborne in HOLD at ``position``."""
    ap = Autopilot(AutopilotConfig(**config), home_enu_m=(0.0, 0.0, 0.1))
    ap.update(now, state(), landed=True)
    assert ap.handle_command(MavCmd.COMPONENT_ARM_DISARM, [1, 0, 0, 0, 0, 0, 0], now) \
        is MavResult.ACCEPTED
    ap.update(now, state(position), landed=False)
    assert ap.set_mode(129, 4, 3, now) is MavResult.ACCEPTED
    ap.pop_status_texts()
    return ap


def offboard(now: float = 0.0, **config) -> Autopilot:
    ap = flying(now, **config)
    assert ap.on_position_target(hold_sp(), now)
    assert ap.set_mode(129, 6, 0, now) is MavResult.ACCEPTED
    assert ap.mode is FlightMode.OFFBOARD
    return ap


# --------------------------------------------------------------------------------------------
# Encodings and parameters
# --------------------------------------------------------------------------------------------


def test_custom_mode_and_base_mode_encode_as_px4():
    """custom_mode = main << 16 | sub << 24; base_mode as PX4 (POSCTL disarmed 81, OFFBOARD
    armed 145, Hold armed 157)."""
    assert FlightMode.OFFBOARD.custom_mode == 0x00060000
    assert FlightMode.HOLD.custom_mode == 0x03040000
    assert FlightMode.TAKEOFF.custom_mode == 0x02040000
    assert FlightMode.LAND.custom_mode == 0x06040000
    assert FlightMode.RTL.custom_mode == 0x05040000
    assert FlightMode.POSCTL.custom_mode == 0x00030000
    assert FlightMode.POSCTL.base_mode(armed=False) == 81
    assert FlightMode.OFFBOARD.base_mode(armed=True) == 145
    assert FlightMode.HOLD.base_mode(armed=True) == 157
    for mode in FlightMode:
        assert FlightMode.from_custom_mode(mode.custom_mode) is mode
    assert FlightMode.from_custom_mode(0x04040000) is None  # MISSION: not flown


def test_parameters_follow_px4_names_types_and_order():
    params = Parameters()
    assert list(params.names) == sorted(params.names)
    for name in ("MIS_TAKEOFF_ALT", "COM_OF_LOSS_T", "COM_OBL_RC_ACT", "COM_DISARM_LAND",
                 "COM_DISARM_PRFLT"):
        assert name in params
    assert params.get("MIS_TAKEOFF_ALT") == 2.5
    assert params.definition("MIS_TAKEOFF_ALT").type is ParamType.REAL32
    assert params.definition("COM_OBL_RC_ACT").type is ParamType.INT32
    assert params.get("COM_OBL_RC_ACT") == 5 and isinstance(params.get("COM_OBL_RC_ACT"), int)
    assert all(len(d.name) <= 16 for d in PARAM_DEFS)
    assert params.index(params.names[3]) == 3


@pytest.mark.parametrize(("name", "value", "why"), [
    ("MIS_TAKEOFF_ALT", math.nan, "finite"),
    ("MIS_TAKEOFF_ALT", -3.0, "must lie in"),
    ("COM_OBL_RC_ACT", 2.5, "integer"),
    ("COM_OBL_RC_ACT", 9, "must lie in"),
    ("MAV_SYS_ID", 2, "read-only"),
    ("NO_SUCH_PARAM", 1.0, "unknown"),
])
def test_parameter_sets_are_validated_and_leave_the_value(name, value, why):
    params = Parameters()
    before = params.get(name) if name in params else None
    outcome = params.set(name, value)
    assert not outcome.accepted and why in (outcome.reason or "")
    if before is not None:
        assert params.get(name) == before


def test_parameter_set_accepts_and_overrides_validate():
    params = Parameters({"COM_OF_LOSS_T": 0.5})
    assert params.get("COM_OF_LOSS_T") == 0.5
    assert params.set("COM_OBL_RC_ACT", 4.0).value == 4
    with pytest.raises(ValueError, match="COM_OF_LOSS_T"):
        Parameters({"COM_OF_LOSS_T": -1.0})
    with pytest.raises(ValueError, match="autopilot.max_thrust_n"):
        AutopilotConfig(max_thrust_n=0.0)
    with pytest.raises(ValueError, match="autopilot.params"):
        AutopilotConfig(params=(("BOGUS", 1.0),))


# --------------------------------------------------------------------------------------------
# Arming and commands
# --------------------------------------------------------------------------------------------


def test_arm_and_disarm_rules():
    ap = Autopilot(home_enu_m=(0.0, 0.0, 0.1))
    ap.update(0.0, state(), landed=True)
    assert ap.mode is FlightMode.POSCTL and not ap.armed
    assert ap.system_status is MavState.STANDBY
    for bad in (2.0, -1.0, math.nan, 1e30):
        assert ap.handle_command(MavCmd.COMPONENT_ARM_DISARM, [bad] + [0] * 6, 0.0) \
            is MavResult.UNSUPPORTED
    assert ap.handle_command(MavCmd.COMPONENT_ARM_DISARM, [0.5, 0, 0, 0, 0, 0, 0], 0.0) \
        is MavResult.ACCEPTED  # lroundf(0.5) = 1: arm
    assert ap.armed and ap.system_status is MavState.ACTIVE
    assert ap.arm(0.1) is MavResult.ACCEPTED  # already armed
    ap.update(0.2, state((0.0, 0.0, 1.0)), landed=False)
    assert ap.disarm(0.3) is MavResult.TEMPORARILY_REJECTED  # in the air
    assert any("not landed" in t.text for t in ap.pop_status_texts())
    assert ap.handle_command(MavCmd.COMPONENT_ARM_DISARM, [0, 21196, 0, 0, 0, 0, 0], 0.4) \
        is MavResult.ACCEPTED and not ap.armed  # forced


def test_arming_is_refused_in_land_rtl_and_offboard_without_setpoints():
    ap = Autopilot()
    ap.update(0.0, state(), landed=True)
    assert ap.handle_command(MavCmd.NAV_LAND, NAN7, 0.0) is MavResult.ACCEPTED
    assert ap.arm(0.0) is MavResult.TEMPORARILY_REJECTED
    assert ap.arm(0.0, forced=True) is MavResult.ACCEPTED
    ap.disarm(0.1)
    assert ap.mode is FlightMode.HOLD  # LAND gives way to Hold on disarm
    assert ap.on_position_target(hold_sp(), 0.2)
    assert ap.set_mode(1, 6, 0, 0.2) is MavResult.ACCEPTED  # disarmed offboard is allowed
    assert ap.arm(5.0) is MavResult.TEMPORARILY_REJECTED  # setpoints are stale by now


def test_unknown_commands_are_unsupported():
    ap = Autopilot()
    assert ap.handle_command(31000, NAN7, 0.0) is MavResult.UNSUPPORTED
    assert ap.handle_command(MavCmd.DO_SET_HOME, [0, 0, 0, 0, math.nan, math.nan, math.nan],
                             0.0) is MavResult.DENIED
    assert ap.handle_command(MavCmd.DO_SET_HOME, [0, 0, 0, 0, 0, 0, 0], 0.0,
                             target_enu_m=[1.0, 2.0, 0.1]) is MavResult.ACCEPTED
    np.testing.assert_allclose(ap.home_enu_m, [1.0, 2.0, 0.1])


@pytest.mark.parametrize(("base", "main", "sub", "result", "mode"), [
    (129, 4, 3, MavResult.ACCEPTED, FlightMode.HOLD),
    (1, 4, 2, MavResult.ACCEPTED, FlightMode.TAKEOFF),
    (1, 4, 6, MavResult.ACCEPTED, FlightMode.LAND),
    (1, 4, 5, MavResult.ACCEPTED, FlightMode.RTL),
    (1, 3, 0, MavResult.ACCEPTED, FlightMode.POSCTL),
    (1, 6, 0, MavResult.TEMPORARILY_REJECTED, FlightMode.POSCTL),  # no setpoints
    (1, 1, 0, MavResult.TEMPORARILY_REJECTED, FlightMode.POSCTL),  # MANUAL: no RC
    (1, 7, 0, MavResult.TEMPORARILY_REJECTED, FlightMode.POSCTL),  # STABILIZED
    (1, 4, 4, MavResult.TEMPORARILY_REJECTED, FlightMode.POSCTL),  # MISSION: none
    (1, 4, 0, MavResult.TEMPORARILY_REJECTED, FlightMode.POSCTL),  # AUTO: mission
    (1, 4, 99, MavResult.TEMPORARILY_REJECTED, FlightMode.POSCTL),
    (1, 42, 0, MavResult.TEMPORARILY_REJECTED, FlightMode.POSCTL),
    (64 | 8, 0, 0, MavResult.ACCEPTED, FlightMode.POSCTL),  # base mode: manual + guided
    (4, 0, 0, MavResult.TEMPORARILY_REJECTED, FlightMode.POSCTL),  # base mode: auto
])
def test_do_set_mode_decodes_like_px4(base, main, sub, result, mode):
    ap = Autopilot()
    ap.update(0.0, state(), landed=True)
    assert ap.handle_command(MavCmd.DO_SET_MODE, [base, main, sub, 0, 0, 0, 0], 0.0) is result
    assert ap.mode is mode
    if result is not MavResult.ACCEPTED:
        assert ap.pop_status_texts(), "a refused mode is explained in a STATUSTEXT"


def test_offboard_needs_fresh_setpoints():
    ap = flying(0.0)
    assert ap.set_mode(129, 6, 0, 0.0) is MavResult.TEMPORARILY_REJECTED
    ap.on_position_target(hold_sp(), 1.0)
    assert ap.set_mode(129, 6, 0, 2.01) is MavResult.TEMPORARILY_REJECTED  # 1.01 s old
    assert ap.set_mode(129, 6, 0, 1.99) is MavResult.ACCEPTED
    ap.params.set("COM_OF_LOSS_T", 0.5)
    assert not ap.offboard_signal_ok(1.6)


def test_takeoff_command_and_altitudes():
    ap = Autopilot(home_enu_m=(0.0, 0.0, 0.1))
    ap.update(0.0, state(), landed=True)
    assert ap.handle_command(MavCmd.NAV_TAKEOFF, NAN7, 0.0) is MavResult.ACCEPTED
    assert ap.mode is FlightMode.TAKEOFF and not ap.armed  # PX4 takes off once armed
    assert ap.update(0.1, state(), landed=True) is None
    ap.arm(0.2)
    cmd = ap.update(0.3, state(), landed=True)
    assert isinstance(cmd, TrajectorySetpoint)
    assert ap.handle_command(MavCmd.NAV_TAKEOFF, NAN7, 0.4,
                             target_enu_m=[math.nan, math.nan, 1.7]) is MavResult.ACCEPTED
    assert any("minimum takeoff altitude" in t.text for t in ap.pop_status_texts())
    assert ap.params.set("MIS_TAKEOFF_ALT", 1.0).accepted
    assert ap.handle_command(MavCmd.NAV_TAKEOFF, NAN7, 0.4,
                             target_enu_m=[math.nan, math.nan, 1.7]) is MavResult.ACCEPTED
    assert not ap.pop_status_texts()  # 1.7 is above home + MIS_TAKEOFF_ALT: taken as is
    z = 0.1
    for k in range(400):
        cmd = ap.update(0.5 + 0.01 * k, state((0.0, 0.0, z)), landed=False)
        z = float(cmd.position_enu_m[2]) if isinstance(cmd, TrajectorySetpoint) else z
    assert ap.mode is FlightMode.HOLD
    assert cmd.position_enu_m[2] == pytest.approx(1.7)
    assert ap.landed_state is LandedState.IN_AIR


# --------------------------------------------------------------------------------------------
# Offboard setpoints and loss
# --------------------------------------------------------------------------------------------


def test_offboard_flies_the_latest_setpoint():
    ap = offboard(0.0)
    ap.on_position_target(PositionTarget(vel_enu_m_s=np.array([1.0, 0.0, 0.0]),
                                         yaw_rate_rad_s=0.2), 0.05)
    cmd = ap.update(0.1, state((0.0, 0.0, 2.0)), landed=False)
    assert isinstance(cmd, TrajectorySetpoint)
    np.testing.assert_allclose(cmd.vel_enu_m_s, [1.0, 0.0, 0.0])
    assert cmd.yaw_rate_rad_s == pytest.approx(0.2)
    ap.on_attitude_target(AttitudeTarget(quat_from_euler(0.1, 0.0, 0.0), None, 0.5), 0.15)
    cmd = ap.update(0.2, state((0.0, 0.0, 2.0)), landed=False)
    assert isinstance(cmd, AttitudeSetpoint)
    assert cmd.thrust_n == pytest.approx(0.5 * ap.config.max_thrust_n)
    assert ap.accepted_setpoints == 3


@pytest.mark.parametrize(("target", "why"), [
    (PositionTarget(np.array([1.0, 2.0, 3.0]), error="a field the type_mask uses is not "
                                                     "finite"), "not finite"),
    (PositionTarget(np.array([math.inf, 0.0, 2.0])), "not finite"),
    (PositionTarget(np.array([1.0, math.nan, 2.0])), "x and y"),
    (PositionTarget(np.array([1.0, 1.0, math.nan])), "axis z"),
    (PositionTarget(), "no position"),
    (PositionTarget(np.array([1e9, 0.0, 2.0])), "out of range"),
    (PositionTarget(vel_enu_m_s=np.array([500.0, 0.0, 0.0])), "out of range"),
    (PositionTarget(np.array([1.0, 1.0, 1.0]), yaw_rate_rad_s=1e6), "yaw rate"),
    (AttitudeTarget(np.array([1.0, 0.0, 0.0, 0.0]), None, 1.5), "thrust"),
    (AttitudeTarget(np.zeros(4), None, 0.5), "quaternion"),
    (AttitudeTarget(None, np.array([math.nan, 0.0, 0.0]), 0.5), "body rates"),
    (AttitudeTarget(None, None, 0.5), "neither"),
])
def test_bad_setpoints_are_rejected_with_a_statustext_and_the_vehicle_holds(target, why):
    ap = offboard(0.0)
    ap.on_position_target(PositionTarget(vel_enu_m_s=np.array([2.0, 0.0, 0.0])), 0.05)
    accepted = (ap.on_position_target(target, 0.1) if isinstance(target, PositionTarget)
                else ap.on_attitude_target(target, 0.1))
    assert not accepted and ap.rejected_setpoints == 1
    texts = ap.pop_status_texts()
    assert any(why in t.text and "rejected" in t.text for t in texts)
    cmd = ap.update(0.2, state((5.0, 1.0, 2.0)), landed=False)
    assert isinstance(cmd, TrajectorySetpoint)
    np.testing.assert_allclose(cmd.position_enu_m, [0.0, 0.0, 2.0])  # held where it was
    assert ap.mode is FlightMode.OFFBOARD
    ap.on_position_target(hold_sp((1.0, 1.0, 2.0)), 0.3)
    cmd = ap.update(0.35, state((5.0, 1.0, 2.0)), landed=False)
    np.testing.assert_allclose(cmd.position_enu_m, [1.0, 1.0, 2.0])  # a valid one resumes


def test_rejected_setpoint_statustexts_are_rate_limited():
    ap = offboard(0.0)
    for k in range(50):
        ap.on_position_target(PositionTarget(), 0.1 + 0.01 * k)
    assert ap.rejected_setpoints == 50
    assert len([t for t in ap.pop_status_texts() if "rejected" in t.text]) == 1


def test_offboard_loss_fails_safe_to_hold_with_critical_status_until_a_mode_change():
    ap = offboard(0.0)
    for k in range(1, 11):  # setpoints at 10 Hz for a second
        ap.on_position_target(hold_sp(), 0.1 * k)
        ap.update(0.1 * k, state((0.0, 0.0, 2.0)), landed=False)
    assert ap.mode is FlightMode.OFFBOARD and ap.system_status is MavState.ACTIVE
    ap.update(1.9, state((0.0, 0.0, 2.0)), landed=False)
    assert ap.mode is FlightMode.OFFBOARD  # 0.9 s: still fine
    ap.update(2.05, state((0.3, 0.0, 2.0)), landed=False)
    assert ap.mode is FlightMode.HOLD and ap.failsafe
    assert ap.system_status is MavState.CRITICAL
    assert any("Failsafe" in t.text for t in ap.pop_status_texts())
    cmd = ap.update(2.1, state((0.4, 0.0, 2.0)), landed=False)
    np.testing.assert_allclose(cmd.position_enu_m, [0.3, 0.0, 2.0])  # holds where it was
    assert ap.set_mode(129, 4, 3, 3.0) is MavResult.ACCEPTED  # the user takes over
    assert not ap.failsafe and ap.system_status is MavState.ACTIVE


@pytest.mark.parametrize(("action", "mode", "armed"), [
    (0, FlightMode.POSCTL, True), (3, FlightMode.RTL, True), (4, FlightMode.LAND, True),
    (5, FlightMode.HOLD, True), (7, FlightMode.HOLD, False), (6, FlightMode.HOLD, False),
])
def test_offboard_loss_action_follows_com_obl_rc_act(action, mode, armed):
    ap = offboard(0.0, params=(("COM_OBL_RC_ACT", action),))
    ap.update(1.5, state((0.0, 0.0, 2.0)), landed=False)
    assert ap.mode is mode and ap.armed is armed
    if action == 6:
        assert ap.system_status is MavState.FLIGHT_TERMINATION
        ap.update(3.0, state(), landed=True)
        assert ap.arm(3.1) is MavResult.TEMPORARILY_REJECTED
    elif armed:
        assert ap.system_status is MavState.CRITICAL


def test_offboard_loss_while_disarmed_just_leaves_offboard():
    ap = Autopilot()
    ap.update(0.0, state(), landed=True)
    ap.on_position_target(hold_sp(), 0.0)
    ap.set_mode(1, 6, 0, 0.0)
    ap.update(2.0, state(), landed=True)
    assert ap.mode is FlightMode.HOLD and not ap.failsafe
    assert ap.system_status is MavState.STANDBY


# --------------------------------------------------------------------------------------------
# Auto-disarm and landed state
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("prflt", "disarmed_at"), [(10.0, 10.0), (3.0, 3.0), (0.0, None)])
def test_auto_disarm_without_takeoff(prflt, disarmed_at):
    ap = Autopilot(AutopilotConfig(params=(("COM_DISARM_PRFLT", prflt),)))
    ap.update(0.0, state(), landed=True)
    ap.arm(0.0)
    t = 0.0
    while t < 12.0 and ap.armed:
        t = round(t + 0.05, 3)
        ap.update(t, state(), landed=True)
    if disarmed_at is None:
        assert ap.armed
    else:
        assert not ap.armed and t == pytest.approx(disarmed_at, abs=0.06)


def test_auto_disarm_after_landing():
    ap = flying(0.0)
    assert ap.landed_state is LandedState.IN_AIR
    ap.handle_command(MavCmd.NAV_LAND, NAN7, 20.0)
    ap.update(20.0, state((0.0, 0.0, 1.0)), landed=False)
    assert ap.landed_state is LandedState.LANDING
    ap.update(21.0, state(), landed=True)
    assert ap.landed_state is LandedState.ON_GROUND
    assert isinstance(ap.update(22.9, state(), landed=True), Idle) and ap.armed
    ap.update(23.01, state(), landed=True)
    assert not ap.armed and ap.mode is FlightMode.HOLD


def test_manual_control_in_posctl_flies_body_velocities():
    ap = flying(0.0)
    ap.set_mode(129, 3, 0, 0.0)
    ap.on_manual_control(ManualInput(forward=0.5, left=0.0, up=0.0, yaw_ccw=0.0), 0.0)
    cmd = ap.update(0.1, state((0.0, 0.0, 2.0), yaw=math.pi / 2), landed=False)
    np.testing.assert_allclose(cmd.vel_enu_m_s, [0.0, 5.0, 0.0], atol=1e-9)  # facing north
    cmd = ap.update(1.0, state((0.0, 3.0, 2.0), yaw=math.pi / 2), landed=False)
    np.testing.assert_allclose(cmd.position_enu_m, [0.0, 0.0, 2.0])  # sticks timed out: hold
    assert np.all(np.isnan(cmd.vel_enu_m_s))
    ap.on_manual_control(ManualInput(forward=0.0, left=0.0, up=0.5, yaw_ccw=-0.2), 1.1)
    cmd = ap.update(1.2, state((0.0, 3.0, 2.0), yaw=math.pi / 2), landed=False)
    assert cmd.vel_enu_m_s[2] == pytest.approx(1.5) and cmd.yaw_rate_rad_s < 0.0


# --------------------------------------------------------------------------------------------
# Closed loop on the simulated quadrotor (lockstep, no network)
# --------------------------------------------------------------------------------------------


def lockstep(**kw) -> SitlServer:
    return SitlServer(SitlConfig(world=ROOM, zenoh_listen=(), **kw))


def run(server: SitlServer, seconds: float, until=None) -> float:
    end = server.sim_time_s + seconds
    while server.sim_time_s < end:
        server.step()
        if until is not None and until(server):
            break
    return server.sim_time_s


def test_take_off_hold_land_and_auto_disarm_closed_loop():
    s = lockstep()
    ap = s.autopilot
    home = s.quad.position_enu_m
    assert ap.arm(s.sim_time_s) is MavResult.ACCEPTED
    ap.handle_command(MavCmd.NAV_TAKEOFF, NAN7, s.sim_time_s)
    run(s, 10.0, until=lambda srv: srv.autopilot.mode is FlightMode.HOLD)
    assert ap.mode is FlightMode.HOLD
    run(s, 3.0)
    pos = s.quad.position_enu_m
    assert pos[2] == pytest.approx(home[2] + 2.5, abs=0.05)
    np.testing.assert_allclose(pos[:2], home[:2], atol=0.05)
    ap.handle_command(MavCmd.NAV_LAND, NAN7, s.sim_time_s)
    t_land = run(s, 10.0, until=lambda srv: srv.quad.landed)
    assert s.quad.landed and ap.armed
    run(s, 3.0, until=lambda srv: not srv.autopilot.armed)
    assert not ap.armed and s.sim_time_s - t_land == pytest.approx(2.0, abs=0.05)
    assert s.quad.collisions == 0


def test_return_to_launch_climbs_returns_and_lands_closed_loop():
    s = lockstep(params=(("RTL_RETURN_ALT", 2.0), ("MIS_TAKEOFF_ALT", 0.9)))
    ap = s.autopilot
    home = s.quad.position_enu_m
    ap.arm(0.0)
    ap.handle_command(MavCmd.NAV_TAKEOFF, NAN7, 0.0)
    run(s, 8.0, until=lambda srv: srv.autopilot.mode is FlightMode.HOLD)
    ap.handle_command(MavCmd.DO_REPOSITION, [-1, 1, 0, math.nan, 0, 0, 0], s.sim_time_s,
                      target_enu_m=home + np.array([4.0, 3.0, 0.9]))
    run(s, 10.0)
    np.testing.assert_allclose(s.quad.position_enu_m, home + np.array([4.0, 3.0, 0.9]),
                               atol=0.1)
    ap.handle_command(MavCmd.NAV_RETURN_TO_LAUNCH, NAN7, s.sim_time_s)
    max_z = 0.0
    end = s.sim_time_s + 25.0
    while s.sim_time_s < end and (ap.armed or not s.quad.landed):
        s.step()
        max_z = max(max_z, s.quad.position_enu_m[2])
    assert max_z == pytest.approx(home[2] + 2.0, abs=0.1)  # climbed to RTL_RETURN_ALT first
    assert s.quad.landed and not ap.armed
    np.testing.assert_allclose(s.quad.position_enu_m[:2], home[:2], atol=0.3)
    assert s.quad.collisions == 0


def test_offboard_attitude_hover_and_body_rates_closed_loop():
    s = lockstep()
    ap = s.autopilot
    ap.arm(0.0)
    ap.handle_command(MavCmd.NAV_TAKEOFF, NAN7, 0.0)
    run(s, 8.0, until=lambda srv: srv.autopilot.mode is FlightMode.HOLD)
    run(s, 2.0)
    z0 = s.quad.position_enu_m[2]
    hover = s.config.vehicle.hover_thrust_n * 4 / ap.config.max_thrust_n
    level = quat_from_euler(0.0, 0.0, 0.0)
    ap.on_attitude_target(AttitudeTarget(level, None, hover), s.sim_time_s)
    assert ap.set_mode(129, 6, 0, s.sim_time_s) is MavResult.ACCEPTED
    end = s.sim_time_s + 2.0
    while s.sim_time_s < end:
        ap.on_attitude_target(AttitudeTarget(level, None, hover), s.sim_time_s)
        run(s, 0.05)
    assert s.quad.position_enu_m[2] == pytest.approx(z0, abs=0.15)
    assert abs(s.quad.roll_rad) < 0.02
    end = s.sim_time_s + 1.0
    while s.sim_time_s < end:
        ap.on_attitude_target(AttitudeTarget(None, np.array([0.0, 0.0, 0.5]), hover),
                              s.sim_time_s)
        run(s, 0.05)
    assert s.quad.state.body_rates_rad_s[2] == pytest.approx(0.5, abs=0.1)
