"""The robot runner's fail-safe timing, on a virtual clock (deterministic, no sleeps)."""

from __future__ import annotations

import asyncio
import contextlib
import itertools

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


async def test_on_a_frame_grid_re_sends_fall_on_its_ticks_at_the_same_average_rate() -> None:
    clock = VirtualClock(1000.0)
    sent: list[tuple[float, str]] = []
    robot = ConsoleRobot(ConsoleConfig(name="c", rate_hz=10.0, stall_s=0.5), lambda c: sent.append((clock.now(), c)))
    mailbox = PostureMailbox()
    runner = RobotRunner(robot, clock, mailbox)
    runner.grid_hz = 15.0
    task = asyncio.create_task(runner.run())
    try:
        t = 1000.0
        for _ in range(150):  # 10 s of frames at 15 Hz, one posture all along
            t += 1 / 15
            await clock.advance(t)
            mailbox.put(Posture(t, "up", "up", 0.95), t)
            await settle()
    finally:
        mailbox.stop()
        await asyncio.wait_for(task, 1.0)
    ups = [tt for tt, c in sent if c == "up"]
    repeats = ups[1:]  # the first is the change itself, sent at once
    assert all(abs(tt * 15 - round(tt * 15)) < 1e-6 for tt in repeats)  # each on a frame tick
    rate = (len(ups) - 1) / (ups[-1] - ups[0])
    assert 9.5 < rate < 10.5
    assert max(b - a for a, b in itertools.pairwise(ups)) < 0.14  # never more than a frame late
