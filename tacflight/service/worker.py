"""One background thread that runs CPU-heavy calls in order, awaited from asyncio.

The guidance (map integration, LPA*, the MPC) is not thread-safe and must not run on the event
loop (a slow solve would delay the setpoint stream). :class:`SerialWorker` runs every call
submitted to it on its one thread, in submission order, and hands the result back to the
event loop as an awaitable. Unlike ``concurrent.futures.ThreadPoolExecutor`` its thread is a
daemon thread that interpreter exit does not join, so a planner stuck in a long solve cannot
hold up a shutdown past its deadline.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import queue
import threading
from collections.abc import Callable
from typing import Any, TypeVar

log = logging.getLogger(__name__)

T = TypeVar("T")

_STOP = object()


class SerialWorker:
    """A single daemon thread executing submitted calls one after another.

    ``name``: the thread's name (shows in ``py-spy`` and logs).
    """

    def __init__(self, name: str = "worker") -> None:
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()
        self.busy_since: float | None = None
        """``time.monotonic()`` at which the running call started, ``None`` when idle."""

    def submit(self, fn: Callable[..., T], *args: Any) -> asyncio.Future[T]:
        """Queue ``fn(*args)``; the returned future (of the running loop) gets its result or
        exception."""
        loop = asyncio.get_running_loop()
        future: asyncio.Future[T] = loop.create_future()
        self._queue.put((fn, args, loop, future))
        return future

    def _run(self) -> None:
        import time

        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            fn, args, loop, future = item
            self.busy_since = time.monotonic()
            try:
                result = fn(*args)
            except BaseException as exc:  # handed to the awaiting task
                self._deliver(loop, future, None, exc)
            else:
                self._deliver(loop, future, result, None)
            finally:
                self.busy_since = None

    @staticmethod
    def _deliver(loop: asyncio.AbstractEventLoop, future: asyncio.Future[Any], result: Any,
                 exc: BaseException | None) -> None:
        def settle() -> None:
            if future.done():
                return
            if exc is not None:
                future.set_exception(exc)
            else:
                future.set_result(result)

        # RuntimeError: the loop has closed, nobody waits any more.
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(settle)

    def stop(self, timeout_s: float = 0.0) -> bool:
        """Ask the thread to finish after the queued calls; wait up to ``timeout_s`` [s].
        Returns whether it has finished (a call still running keeps a daemon thread alive,
        which does not block interpreter exit)."""
        self._queue.put(_STOP)
        self._thread.join(timeout_s)
        return not self._thread.is_alive()
