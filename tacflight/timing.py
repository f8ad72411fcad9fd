"""Wall time spent in each stage of the guidance loop, for the real-time budget.

The guidance runs its stages at their own rates (map integration at the camera rate, the MPC
every period, replanning on map change); a companion computer keeps up only if each stage's
calls fit their period. :class:`StageTimes` records every call's wall time
(``time.perf_counter``) per stage and summarizes them: calls, total, mean, and the median,
99th percentile and worst [ms] of the latest calls (all of them, or a window). It only
measures: nothing in the loop reads it, so lockstep runs stay deterministic (the figures are
left out when runs are compared, see ``sitl.mission.WALL_KEYS``).
"""

from __future__ import annotations

import time
from array import array
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np


class StageTimes:
    """Per-stage call durations [s] (module docstring). ``keep``: hold only each stage's latest
    ``keep`` to ``2 keep`` calls (a daemon flies for hours); None: all of them. The counts and
    totals are of every call either way."""

    def __init__(self, keep: int | None = None) -> None:
        if keep is not None and keep < 1:
            raise ValueError(f"keep must be None or >= 1, got {keep!r}")
        self.keep = keep
        self._calls: dict[str, array] = {}
        self._totals: dict[str, list[float]] = {}  # stage: [calls, total_s]

    def add(self, stage: str, seconds: float) -> None:
        """Record one call of ``stage`` that took ``seconds`` of wall time."""
        calls = self._calls.get(stage)
        if calls is None:
            calls = self._calls[stage] = array("d")
            self._totals[stage] = [0, 0.0]
        calls.append(seconds)
        totals = self._totals[stage]
        totals[0] += 1
        totals[1] += seconds
        if self.keep is not None and len(calls) >= 2 * self.keep:
            del calls[: len(calls) - self.keep]

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Time the ``with`` block as one call of stage ``name`` (also when it raises)."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add(name, time.perf_counter() - t0)

    def total_s(self, stage: str) -> float:
        """Wall time of all calls of ``stage`` [s] (0 if it never ran)."""
        totals = self._totals.get(stage)
        return float(totals[1]) if totals is not None else 0.0

    def totals(self) -> dict[str, float]:
        """Wall time of all calls of each stage so far [s], in the order first seen (take it
        before and after a piece of work to see which stages the work spent its time in:
        :func:`describe_spent`)."""
        return {name: float(t[1]) for name, t in list(self._totals.items())}

    def summary(self, last: int | None = None) -> dict[str, dict[str, Any]]:
        """For each stage, in the order first seen: ``calls``, ``total_s`` and ``mean_ms`` of
        every call; ``p50_ms``, ``p99_ms`` and ``max_ms`` of its ``window_calls`` latest ones
        (``last``, or all that are held).

        Safe to call from another thread than the one recording (the daemon's telemetry): it
        reads a copy of each list, taken under the GIL."""
        out: dict[str, dict[str, Any]] = {}
        for name, calls in list(self._calls.items()):
            mine = calls[-last:] if last else calls[:]  # a copy: the recorder may append
            n, total = self._totals[name]
            a = np.frombuffer(mine, dtype=float) if len(mine) else np.zeros(1)
            out[name] = {
                "calls": int(n),
                "total_s": float(total),
                "mean_ms": 1e3 * float(total) / max(1, int(n)),
                "window_calls": len(mine),
                "p50_ms": 1e3 * float(np.percentile(a, 50)),
                "p99_ms": 1e3 * float(np.percentile(a, 99)),
                "max_ms": 1e3 * float(a.max()),
            }
        return out


def format_summary(summary: dict[str, dict[str, Any]], wall_s: float | None = None) -> str:
    """A plain-text table of :meth:`StageTimes.summary` (and each stage's share of
    ``wall_s``, if given)."""
    lines = [f"{'stage':<16} {'calls':>7} {'total [s]':>10} {'share':>6} {'mean':>8} "
             f"{'p50':>8} {'p99':>8} {'max [ms]':>9}"]
    for name, s in summary.items():
        share = f"{100 * s['total_s'] / wall_s:5.1f}%" if wall_s else "     -"
        lines.append(f"{name:<16} {s['calls']:>7d} {s['total_s']:>10.2f} {share:>6} "
                     f"{s['mean_ms']:>8.2f} {s['p50_ms']:>8.2f} {s['p99_ms']:>8.2f} "
                     f"{s['max_ms']:>9.2f}")
    return "\n".join(lines)


def describe_spent(spent_s: float, before: dict[str, float], after: dict[str, float],
                   top: tuple[str, ...], counters_before: dict[str, int] | None = None,
                   counters_after: dict[str, int] | None = None) -> str:
    """One line on what ``spent_s`` [s] of wall time went to: each stage whose total grew from
    ``before`` to ``after`` (:meth:`StageTimes.totals`), largest first, in ms; what the
    ``top`` stages (those not nested in another) leave unaccounted, as ``outside stages``;
    and the counters that changed from ``counters_before`` to ``counters_after``, with their
    change (e.g. ``mpc 812 ms, osqp 790 ms, replan 21 ms, outside stages 9 ms;
    mpc_recovery_solves +1``)."""
    grown = sorted(((after[k] - before.get(k, 0.0), k) for k in after
                    if after[k] - before.get(k, 0.0) > 0.0), reverse=True)
    parts = [f"{name} {1e3 * dt:.0f} ms" for dt, name in grown]
    inside = sum(after.get(k, 0.0) - before.get(k, 0.0) for k in top)
    parts.append(f"outside stages {1e3 * max(spent_s - inside, 0.0):.0f} ms")
    text = ", ".join(parts)
    if counters_before is not None and counters_after is not None:
        moved = [f"{k} {v - counters_before.get(k, 0):+d}"
                 for k, v in counters_after.items() if v != counters_before.get(k, 0)]
        if moved:
            text += "; " + ", ".join(moved)
    return text
