"""Recent vehicle states on the vehicle's clock, and the pose at any instant among them.

Pure (numpy). States are :class:`~tacflight.messages.VehicleState` in ENU / FLU with
``time_s`` on the vehicle clock [s since boot], appended in time order.
"""

from __future__ import annotations

import bisect

import numpy as np

from tacflight.messages import Pose, VehicleState
from tacflight.service.frames import quat_integrate, quat_slerp


class StateBuffer:
    """A ring buffer of the last ``span_s`` vehicle seconds of states (at most ``max_len``).

    :meth:`pose_at` / :meth:`state_at` interpolate between the two states around a time
    (position, velocity and body rates linearly, attitude by slerp); past the newest state
    they extrapolate at most ``max_extrapolation_s`` (position along the velocity, attitude
    along the body rates); before the oldest, or across a gap of more than ``max_gap_s``
    between two states, they give ``None``.
    """

    def __init__(self, span_s: float = 3.0, *, max_len: int = 2000,
                 max_extrapolation_s: float = 0.1, max_gap_s: float = 0.5) -> None:
        self.span_s = float(span_s)
        self.max_len = int(max_len)
        self.max_extrapolation_s = float(max_extrapolation_s)
        self.max_gap_s = float(max_gap_s)
        self._times: list[float] = []
        self._states: list[VehicleState] = []

    def __len__(self) -> int:
        return len(self._states)

    def clear(self) -> None:
        """Forget every state."""
        self._times.clear()
        self._states.clear()

    @property
    def latest(self) -> VehicleState | None:
        """The newest state."""
        return self._states[-1] if self._states else None

    @property
    def span(self) -> tuple[float, float] | None:
        """(oldest, newest) time held [vehicle s]."""
        return (self._times[0], self._times[-1]) if self._times else None

    def append(self, state: VehicleState) -> bool:
        """Add ``state``; ``False`` (not added) unless it is newer than the newest."""
        t = float(state.time_s)
        if self._times and t <= self._times[-1]:
            return False
        self._times.append(t)
        self._states.append(state)
        cut = bisect.bisect_left(self._times, t - self.span_s)
        cut = max(cut, len(self._times) - self.max_len)
        if cut > 0:
            del self._times[:cut]
            del self._states[:cut]
        return True

    def state_at(self, t_s: float) -> VehicleState | None:
        """The state at vehicle time ``t_s`` [s] (class docstring), or ``None``."""
        times = self._times
        if not times:
            return None
        t = float(t_s)
        i = bisect.bisect_right(times, t)
        if i == 0:
            return self._states[0] if t == times[0] else None
        a = self._states[i - 1]
        if i == len(times):
            dt = t - times[-1]
            if dt > self.max_extrapolation_s:
                return None
            if dt == 0.0:
                return a
            return VehicleState(
                time_s=t,
                position_enu_m=np.asarray(a.position_enu_m) + dt * np.asarray(a.vel_enu_m_s),
                vel_enu_m_s=np.asarray(a.vel_enu_m_s).copy(),
                quat_wxyz=quat_integrate(np.asarray(a.quat_wxyz), a.body_rates_rad_s, dt),
                body_rates_rad_s=np.asarray(a.body_rates_rad_s).copy(),
                acc_enu_m_s2=a.acc_enu_m_s2)
        b = self._states[i]
        ta, tb = times[i - 1], times[i]
        if tb - ta > self.max_gap_s:
            return None
        f = (t - ta) / (tb - ta)

        def lerp(u: np.ndarray, v: np.ndarray) -> np.ndarray:
            return (1.0 - f) * np.asarray(u, dtype=float) + f * np.asarray(v, dtype=float)

        acc = None
        if a.acc_enu_m_s2 is not None and b.acc_enu_m_s2 is not None:
            acc = lerp(a.acc_enu_m_s2, b.acc_enu_m_s2)
        return VehicleState(
            time_s=t, position_enu_m=lerp(a.position_enu_m, b.position_enu_m),
            vel_enu_m_s=lerp(a.vel_enu_m_s, b.vel_enu_m_s),
            quat_wxyz=quat_slerp(np.asarray(a.quat_wxyz), np.asarray(b.quat_wxyz), f),
            body_rates_rad_s=lerp(a.body_rates_rad_s, b.body_rates_rad_s), acc_enu_m_s2=acc)

    def pose_at(self, t_s: float) -> Pose | None:
        """The pose (position ENU [m], attitude body FLU -> ENU) at vehicle time ``t_s`` [s],
        or ``None`` (class docstring)."""
        s = self.state_at(t_s)
        return None if s is None else Pose(np.asarray(s.position_enu_m),
                                           np.asarray(s.quat_wxyz))
