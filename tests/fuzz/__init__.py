"""Bounded fuzz runs (hypothesis) of the loaders and decoders that take outside input: each
bad input must end in a counted ``ValueError``, never another exception, a crash or a hang.

:func:`tally` runs one input under a hang guard and counts the outcome; :func:`report` logs
the counts (``pytest tests/fuzz -o log_cli=true --log-cli-level=INFO`` shows them).
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
from collections import Counter
from collections.abc import Callable, Iterator
from typing import Any

log = logging.getLogger("tests.fuzz")

HANG_S = 20
"""An input that keeps a loader busy this long [s] counts as a hang (a failure)."""


class Hang(Exception):
    """Raised in the main thread when one input took longer than :data:`HANG_S`."""


@contextlib.contextmanager
def hang_guard(seconds: int = HANG_S) -> Iterator[None]:
    """Fail with :class:`Hang` if the block runs longer than ``seconds`` (SIGALRM; a no-op off
    the main thread)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def on_alarm(signum: int, frame: Any) -> None:
        raise Hang(f"one input ran longer than {seconds} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def tally(counts: Counter[str], fn: Callable[[], Any]) -> tuple[str, Any]:
    """Run ``fn()``: ``("accepted", result)`` or ``("rejected", the ValueError)``, counted in
    ``counts``. Any other exception propagates (hypothesis then shrinks and reports it)."""
    with hang_guard():
        try:
            result = fn()
        except ValueError as exc:
            counts["rejected"] += 1
            return "rejected", exc
    counts["accepted"] += 1
    return "accepted", result


def report(name: str, counts: Counter[str]) -> None:
    """Log how many inputs a fuzz run tried, accepted and rejected."""
    log.info("fuzz %s: %d inputs, %d accepted, %d rejected (ValueError)", name,
             sum(counts.values()), counts["accepted"], counts["rejected"])
