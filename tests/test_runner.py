"""The robot runner's fail-safe timing, on a virtual clock (deterministic, no sleeps)."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math

import pytest

from uwbposed.clock import VirtualClock, settle
from uwbposed.robots.base import PostureMailbox, RobotRunner
from uwbposed.robots.console import ConsoleConfig, ConsoleRobot
from uwbposed.types import Posture


async def test_the_safe_action_goes_out_at_stall_s_after_the_last_posture() -> None:
    """Not at the next streaming tick after it: a 10 Hz stream would add up to 0.1 s."""
    clock = VirtualClock(1000.0)
    sent: list[tuple[float, str]] = []
    robot = ConsoleRobot(ConsoleConfig(name="c", rate_hz=10.0, stall_s=0.5), lambda c: sent.append((clock.now(), c)))
    mailbox = PostureMailbox()
    runner = RobotRunner(robot, clock, mailbox)
    task = asyncio.create_task(runner.run())
    try:
        t = 1000.0
        for _ in range(10):  # frames at 15 Hz, then none
            t += 1 / 15
            await clock.advance(t)
            mailbox.put(Posture(t, "up", "up", 0.95), t)
            await settle()  # as the pipeline does after a change: the runner acts at this time
        last = t
        for _ in range(30):
            t += 0.033  # time moves on in steps that do not land on any deadline
            await clock.advance(t)
    finally:
        with contextlib.suppress(asyncio.CancelledError):
            mailbox.stop()
            await asyncio.wait_for(task, 1.0)
    moving = [tc for tc in sent if tc[1] == "up"]
    hold = [tc for tc in sent if tc[1] == "hold" and tc[0] > last]
    assert moving and hold
    assert abs(hold[0][0] - (last + 0.5)) < 0.005, (hold[0][0] - last)
    assert all(c == "hold" for tt, c in sent if tt > hold[0][0])


@pytest.mark.parametrize("rate_hz", [10.0, 15.0, 30.0])
@pytest.mark.parametrize("late_s", [0.0, 0.0003])
async def test_on_a_frame_grid_re_sends_keep_their_average_rate(rate_hz: float, late_s: float) -> None:
    """Live, re-sends wait for the next frame tick (the daemon is awake then anyway); a stream
    faster than the frames is not snapped. ``late_s``: frames handled a little after their tick,
    as live."""
    clock = VirtualClock(1000.0)
    sent: list[tuple[float, str]] = []
    robot = ConsoleRobot(ConsoleConfig(name="c", rate_hz=rate_hz, stall_s=0.5),
                         lambda c: sent.append((clock.now(), c)))
    mailbox = PostureMailbox()
    runner = RobotRunner(robot, clock, mailbox)
    runner.grid_hz = 15.0
    task = asyncio.create_task(runner.run())
    try:
        for k in range(1, 151):  # 10 s of frames at 15 Hz, one posture all along
            t = 1000.0 + k / 15 + late_s
            await clock.advance(t)
            mailbox.put(Posture(t, "up", "up", 0.95), t)
            await settle()
    finally:
        mailbox.stop()
        await asyncio.wait_for(task, 1.0)
    ups = [tt for tt, c in sent if c == "up"]
    rate = (len(ups) - 1) / (ups[-1] - ups[0])
    assert rate_hz * 0.95 < rate < rate_hz * 1.05
    if rate_hz <= 15.0:
        # each re-send (after the change itself) at a frame tick (its deadline is the tick; live,
        # the paced read wakes the loop then), never more than a frame late
        assert all(-1e-6 <= tt - math.floor(tt * 15 + 1e-4) / 15 <= late_s + 1e-6 for tt in ups[1:])
        assert max(b - a for a, b in itertools.pairwise(ups)) < 1 / rate_hz + 1 / 15 + 1e-6
