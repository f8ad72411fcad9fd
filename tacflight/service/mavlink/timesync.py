"""The vehicle's clock seen from ours: TIMESYNC round trips, filtered; message stamps as a
fallback.

Pure: times come in as arguments. Local times are seconds on our clock (the link's ``clock``,
monotonic); vehicle times are seconds since the vehicle booted. ``time_scale`` is vehicle
seconds per local second (1 on a real vehicle; the speed-up of a sped-up SITL).

* **Round trips.** We send TIMESYNC(tc1 = 0, ts1 = our time in ns); the vehicle answers
  tc1 = its time in ns, ts1 echoed. A reply received at local ``t_recv`` for a request sent
  at ``t_send`` says that the vehicle's clock read ``tc1`` at about the local midpoint
  ``(t_send + t_recv) / 2``, within half the round-trip time. Of the last ``window`` replies
  (none older than ``max_sample_age_s``) the one with the shortest round trip is used:
  ``vehicle(t) = tc1 + time_scale × (t - midpoint)``. A round trip over ``max_rtt_s`` is
  discarded. A reply that disagrees with the estimate by more than both round trips allow
  (plus ``jump_tolerance_s`` vehicle seconds) means the vehicle's clock jumped or changed
  pace (a SITL that fell behind and re-based): the older samples are dropped (``jumps``).
* **Fallback: message stamps.** A message stamped with vehicle time ``s`` and received at
  local ``t`` bounds the vehicle's clock from below (``vehicle(t) >= s``: the stamp is never
  from the future). The tightest bound of the last ``stamp_window_s`` local seconds is used
  when there is no round trip: it reads late by the smallest transport delay seen.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True)
class TimeSample:
    """One TIMESYNC round trip: ``rtt_s`` [local s], ``midpoint_local_s``, ``vehicle_s`` (the
    vehicle's time at the midpoint), ``received_local_s``."""

    rtt_s: float
    midpoint_local_s: float
    vehicle_s: float
    received_local_s: float


class TimeSync:
    """The estimator (module docstring)."""

    def __init__(self, time_scale: float = 1.0, *, window: int = 8,
                 max_sample_age_s: float = 30.0, max_rtt_s: float = 1.0,
                 stamp_window_s: float = 2.0, max_pending: int = 16,
                 jump_tolerance_s: float = 0.01) -> None:
        if not time_scale > 0:
            raise ValueError(f"time_scale must be > 0, got {time_scale!r}")
        self.time_scale = float(time_scale)
        self._window = int(window)
        self._max_age = float(max_sample_age_s)
        self._max_rtt = float(max_rtt_s)
        self._stamp_window = float(stamp_window_s)
        self._max_pending = int(max_pending)
        self._jump_tolerance = float(jump_tolerance_s)
        self._samples: deque[TimeSample] = deque(maxlen=self._window)
        self._pending: dict[int, float] = {}
        self._stamps: deque[tuple[float, float]] = deque()
        self._last_ts1 = 0
        self.replies = 0
        self.discarded = 0
        self.jumps = 0

    def reset(self) -> None:
        """Forget everything (the vehicle rebooted)."""
        self._samples.clear()
        self._pending.clear()
        self._stamps.clear()

    # round trips --------------------------------------------------------------------------

    def request(self, now_local_s: float) -> int:
        """A fresh ``ts1`` [ns] for a TIMESYNC request sent now (unique, increasing)."""
        ts1 = max(int(now_local_s * 1e9), self._last_ts1 + 1, 1)
        self._last_ts1 = ts1
        self._pending[ts1] = float(now_local_s)
        while len(self._pending) > self._max_pending:
            del self._pending[next(iter(self._pending))]
        return ts1

    def on_reply(self, ts1_ns: int, tc1_ns: int, now_local_s: float) -> bool:
        """A TIMESYNC reply (tc1 != 0); ``True`` if it answered one of our requests and was
        kept as a sample."""
        sent = self._pending.pop(int(ts1_ns), None)
        if sent is None:
            return False
        self.replies += 1
        rtt = float(now_local_s) - sent
        if not 0.0 <= rtt <= self._max_rtt or tc1_ns <= 0:
            self.discarded += 1
            return False
        sample = TimeSample(rtt, 0.5 * (sent + float(now_local_s)), tc1_ns * 1e-9,
                            float(now_local_s))
        best = self.best_sample(float(now_local_s))
        if best is not None:
            predicted = best.vehicle_s + self.time_scale * (sample.midpoint_local_s
                                                            - best.midpoint_local_s)
            bound = self.time_scale * 0.5 * (sample.rtt_s + best.rtt_s) + self._jump_tolerance
            if abs(sample.vehicle_s - predicted) > bound:
                self.jumps += 1
                self._samples.clear()  # the clock jumped or changed pace: start afresh
        self._samples.append(sample)
        return True

    def best_sample(self, now_local_s: float) -> TimeSample | None:
        """The round trip in use now (the shortest recent one), or ``None``."""
        fresh = [s for s in self._samples if now_local_s - s.received_local_s <= self._max_age]
        return min(fresh, key=lambda s: s.rtt_s) if fresh else None

    # message stamps -----------------------------------------------------------------------

    def on_vehicle_stamp(self, vehicle_s: float, now_local_s: float) -> None:
        """A message stamped ``vehicle_s`` [vehicle s since boot] received at
        ``now_local_s``."""
        offset = float(vehicle_s) - self.time_scale * float(now_local_s)
        stamps = self._stamps
        # keep a monotonic deque of offsets (largest first), so the max is at the front
        while stamps and stamps[-1][1] <= offset:
            stamps.pop()
        stamps.append((float(now_local_s), offset))
        while stamps and now_local_s - stamps[0][0] > self._stamp_window:
            stamps.popleft()

    # the estimate -------------------------------------------------------------------------

    def source(self, now_local_s: float) -> str | None:
        """``"timesync"``, ``"stamps"`` or ``None``: what :meth:`vehicle_time` uses now."""
        if self.best_sample(now_local_s) is not None:
            return "timesync"
        if self._stamps and now_local_s - self._stamps[-1][0] <= self._max_age:
            return "stamps"
        return None

    def vehicle_time(self, now_local_s: float) -> float | None:
        """The vehicle's clock [s since boot] at local time ``now_local_s``, or ``None``."""
        best = self.best_sample(now_local_s)
        if best is not None:
            return best.vehicle_s + self.time_scale * (now_local_s - best.midpoint_local_s)
        if self._stamps and now_local_s - self._stamps[-1][0] <= self._max_age:
            return self._stamps[0][1] + self.time_scale * now_local_s
        return None

    def rtt_s(self, now_local_s: float) -> float | None:
        """Round-trip time of the sample in use [local s], or ``None``."""
        best = self.best_sample(now_local_s)
        return None if best is None else best.rtt_s
