"""Trajectory planning: the tactical MPC of paper III (eqs. 6-26), one OSQP QP a step.

* :mod:`~tacflight.trajectory.model`: the output-feedback-linearized model (9)-(12), its ZOH
  discretization (13) and the thrust extension (6)/(16);
* :mod:`~tacflight.trajectory.flatness`: flat-output recovery (7), (14)-(15): thrust,
  attitude, body rates, moments, propeller thrusts; the limit check and the barrier (23);
* :mod:`~tacflight.trajectory.corridor`: the collision half-spaces (17), fixed-normal
  corridors around the planner's segments;
* :mod:`~tacflight.trajectory.reference`: the path, its clock (when the vehicle is due where),
  the boundary conditions (24)-(26);
* :mod:`~tacflight.trajectory.obstacles`: what the MPC asks of the map (a VoxelMap answers);
* :mod:`~tacflight.trajectory.mpc`: the QP (13), (17)-(23), its receding-horizon use
  (:class:`PathFollower`) and the :class:`~tacflight.messages.Setpoint` stream.

Typical use, every ``replan_period_s``::

    mpc = TacticalMpc(config.trajectory, config.vehicle)
    follower = PathFollower(mpc, WaypointPath(planner_waypoints), t0_s)
    solution = follower.plan(t_s, chi, voxel_map)         # raises MpcInfeasible
    setpoints = solution.setpoints(50.0, t_from_s=t_s, duration_s=mpc.params.replan_period_s)
    chi = solution.state_at(t_s + mpc.params.replan_period_s)  # next solve starts here

Failures are typed: :class:`MpcInfeasible` (the caller holds).
"""

from tacflight.trajectory.corridor import (
    Corridor,
    CorridorError,
    build_corridor,
    corridor_normals,
)
from tacflight.trajectory.flatness import (
    FlatInputs,
    LimitReport,
    barrier,
    check_limits,
    mixer_matrix,
    recover,
)
from tacflight.trajectory.model import DiscreteModel, LinearModel, thrust_extension, zoh
from tacflight.trajectory.mpc import (
    MpcInfeasible,
    MpcSolution,
    PathFollower,
    SolveInfo,
    TacticalMpc,
    chi_from_kinematics,
)
from tacflight.trajectory.obstacles import ObstacleQuery, PointObstacles
from tacflight.trajectory.reference import (
    PathClock,
    WaypointPath,
    final_accel_magnitude,
    final_acceleration,
)

__all__ = [
    "Corridor",
    "CorridorError",
    "DiscreteModel",
    "FlatInputs",
    "LimitReport",
    "LinearModel",
    "MpcInfeasible",
    "MpcSolution",
    "ObstacleQuery",
    "PathClock",
    "PathFollower",
    "PointObstacles",
    "SolveInfo",
    "TacticalMpc",
    "WaypointPath",
    "barrier",
    "build_corridor",
    "check_limits",
    "chi_from_kinematics",
    "corridor_normals",
    "final_accel_magnitude",
    "final_acceleration",
    "mixer_matrix",
    "recover",
    "thrust_extension",
    "zoh",
]
