"""When the daemon starts a mission: ``auto_start`` or a ``start`` command asks for one, a
failed arming is tried again until it flies, and the mission after it waits for ``start``.

The mission loop runs against stand-ins for its steps (healthy at once, an arming that fails
as often as told, a flight that lands at once) on a vehicle clock 1,000 times the wall's (5 s
between armings: 5 ms), so each rule is seen in milliseconds."""

from __future__ import annotations

import asyncio
import dataclasses

import pytest

from tacflight.service.daemon import FlightDaemon, MissionPhase
from tests.service.test_resume_rules import _daemon


class _Steps:
    """Counts what the mission loop does; the first ``failures`` armings fail."""

    def __init__(self, d: FlightDaemon, failures: int) -> None:
        self.failures = failures
        self.arms = 0
        self.flights = 0
        d._healthy_now = lambda: []  # type: ignore[method-assign]
        d._arm_and_take_off = self.arm  # type: ignore[method-assign]
        d._fly_until_landed = self.fly  # type: ignore[method-assign]
        d._write_map_file = self.nothing  # type: ignore[method-assign]
        d._try_resume = self.no_resume  # type: ignore[method-assign]

    async def arm(self) -> bool:
        self.arms += 1
        return self.arms > self.failures

    async def fly(self) -> None:
        self.flights += 1

    async def nothing(self) -> None:
        return None

    async def no_resume(self) -> bool:
        return False


async def _until(predicate, what: str) -> None:
    for _ in range(500):
        if predicate():
            return
        await asyncio.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


def _fast(d: FlightDaemon, **service) -> FlightDaemon:
    d.config = dataclasses.replace(d.config, service=dataclasses.replace(
        d.config.service, time_scale=1000.0, **service))
    d.sp = d.config.service
    return d


def _run(d: FlightDaemon, scenario) -> None:
    async def main() -> None:
        task = asyncio.get_running_loop().create_task(d._mission_task())
        try:
            await scenario()
        finally:
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task

    asyncio.run(main())


@pytest.mark.parametrize("failures", [1, 3])
def test_auto_start_arms_again_after_a_failed_arming(tmp_path, failures):
    d = _fast(_daemon(tmp_path))
    steps = _Steps(d, failures)

    async def scenario() -> None:
        await _until(lambda: steps.flights == 1, "the mission to fly")
        assert steps.arms == failures + 1
        # The mission after it waits for a start command.
        await _until(lambda: d.phase is MissionPhase.READY, "ready")
        await asyncio.sleep(0.05)
        assert (steps.arms, steps.flights) == (failures + 1, 1)
        d._on_command("start")
        await _until(lambda: steps.flights == 2, "the second mission")
        assert steps.arms == failures + 2

    _run(d, scenario)


def test_a_start_command_stays_asked_for_until_arming_succeeds(tmp_path):
    d = _fast(_daemon(tmp_path), auto_start=False)
    steps = _Steps(d, failures=2)

    async def scenario() -> None:
        await _until(lambda: d.phase is MissionPhase.READY, "ready")
        await asyncio.sleep(0.05)
        assert steps.arms == 0  # auto_start = false: nothing before the command
        d._on_command("start")
        await _until(lambda: steps.flights == 1, "the mission to fly")
        assert steps.arms == 3

    _run(d, scenario)


def test_auto_start_does_not_start_another_mission_after_a_resumed_one(tmp_path):
    d = _fast(_daemon(tmp_path), resume=True)
    steps = _Steps(d, failures=0)

    async def resumed() -> bool:
        return True

    d._try_resume = resumed  # type: ignore[method-assign]

    async def scenario() -> None:
        await _until(lambda: d.phase is MissionPhase.READY, "ready")
        await asyncio.sleep(0.05)
        assert (steps.arms, steps.flights) == (0, 1)  # the resumed flight only

    _run(d, scenario)


@pytest.mark.parametrize("command", ["pause", "land"])
def test_a_pause_or_land_command_withdraws_the_start_between_armings(tmp_path, command):
    # Every arming fails; the vehicle clock runs at the wall's pace (5 s between armings).
    d = _daemon(tmp_path)
    steps = _Steps(d, failures=1000)

    async def scenario() -> None:
        await _until(lambda: steps.arms == 1, "the first arming")
        d._on_command(command)
        await _until(lambda: d.phase is MissionPhase.READY, "ready")
        assert steps.arms == 1  # not tried again
        d._on_command("start")
        await _until(lambda: steps.arms == 2, "the arming the start asks for")

    _run(d, scenario)
