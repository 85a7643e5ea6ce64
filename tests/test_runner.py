"""The robot runner's fail-safe timing, on a virtual clock (deterministic, no sleeps)."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uwbposed.clock import VirtualClock, WallClock, settle
from uwbposed.robots.console import ConsoleConfig, ConsoleRobot
from uwbposed.robots.runner import PostureMailbox, RobotRunner, bounded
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


# -- bounded(): a command's timeout, armed only if the command waits ------------------

async def test_bounded_runs_a_command_that_never_waits_without_a_timer(monkeypatch: pytest.MonkeyPatch) -> None:
    done: list[str] = []

    async def send() -> None:
        done.append("sent")

    def no_timer(_seconds: float) -> None:
        raise AssertionError("a timer was armed for a command that never waits")

    monkeypatch.setattr(asyncio, "timeout", no_timer)
    await bounded(send(), 1.0)
    assert done == ["sent"]


async def test_bounded_goes_on_with_a_command_that_waits_step_by_step() -> None:
    loop = asyncio.get_running_loop()
    steps: list[str] = []
    answer: asyncio.Future[str] = loop.create_future()
    failing: asyncio.Future[str] = loop.create_future()
    loop.call_later(0.01, answer.set_result, "ok")
    loop.call_later(0.02, failing.set_exception, ConnectionError("link down"))

    async def command() -> None:
        steps.append("sent")
        steps.append(await answer)
        await asyncio.sleep(0)  # a bare yield to the loop
        try:
            await failing  # an exception thrown back into the command, caught there
        except ConnectionError as e:
            steps.append(str(e))
        await asyncio.sleep(0.01)
        steps.append("done")

    await bounded(command(), 1.0)
    assert steps == ["sent", "ok", "link down", "done"]


async def test_bounded_times_out_a_command_that_hangs_and_lets_it_clean_up() -> None:
    cleaned: list[bool] = []

    async def hangs() -> None:
        try:
            await asyncio.sleep(30)
        finally:
            cleaned.append(True)

    with pytest.raises(TimeoutError):
        await bounded(hangs(), 0.05)
    assert cleaned == [True]


async def test_bounded_passes_a_commands_errors_and_a_cancellation_through() -> None:
    async def refused_at_once() -> None:
        raise ValueError("refused")

    async def refused_later() -> None:
        await asyncio.sleep(0.01)
        raise ValueError("refused later")

    with pytest.raises(ValueError, match="refused"):
        await bounded(refused_at_once(), 1.0)
    with pytest.raises(ValueError, match="refused later"):
        await bounded(refused_later(), 1.0)

    cleaned: list[bool] = []

    async def waits() -> None:
        try:
            await asyncio.sleep(30)
        finally:
            cleaned.append(True)

    task = asyncio.create_task(bounded(waits(), 10.0))
    await asyncio.sleep(0.01)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert cleaned == [True]


@pytest.mark.parametrize("live", [False, True], ids=["virtual", "wall"])
async def test_an_override_over_stale_input_holds_without_spinning(live: bool) -> None:
    """The operator's hover, then the input stops: the robot keeps getting the safe setpoint at
    its rate, and the runner sleeps between them (a passed stall deadline once made it wake at
    every turn of the loop: 100 % of a core live, a hang in a virtual-time replay)."""
    clock: Any = WallClock() if live else VirtualClock(1000.0)
    sent: list[str] = []
    robot = ConsoleRobot(ConsoleConfig(name="c", rate_hz=10.0, stall_s=0.2), lambda c: sent.append(c))
    mailbox = PostureMailbox()
    runner = RobotRunner(robot, clock, mailbox)
    waits = 0
    wait_event = clock.wait_event

    async def counted(event: Any, deadline: float) -> bool:
        nonlocal waits
        waits += 1
        return bool(await wait_event(event, deadline))

    clock.wait_event = counted
    task = asyncio.create_task(runner.run())
    try:
        async with asyncio.timeout(5.0):
            t = clock.now()
            mailbox.put(Posture(t, "up", "up", 0.95), t)
            await settle()
            mailbox.set_override("hover")
            await settle()
            # 0.6 s with no posture at all: the stall deadline (0.2 s) passes under the override.
            for _ in range(6):
                if live:
                    await asyncio.sleep(0.1)
                else:
                    await clock.advance(clock.now() + 0.1)
    finally:
        mailbox.stop()
        await asyncio.wait_for(task, 1.0)
    assert sent[-1] == "hold" and sent.count("hold") >= 3
    assert waits < 30, waits  # one wake-up per setpoint (10 Hz) and a few, not one per loop turn


async def test_advance_nowait_moves_time_only_when_no_one_is_due_or_busy() -> None:
    """A replay's frames step the clock without a coroutine when nothing is due; a
    sleeper due by then, or a robot mid-command, sends it through advance() instead."""
    clock = VirtualClock(10.0)
    assert clock.advance_nowait(11.0) and clock.now() == 11.0
    assert clock.advance_nowait(10.5) and clock.now() == 11.0  # never backwards
    woke: list[float] = []

    async def sleeper() -> None:
        await clock.sleep_until(12.0)
        woke.append(clock.now())

    task = asyncio.create_task(sleeper())
    await settle()
    assert clock.advance_nowait(11.9) and not woke
    assert not clock.advance_nowait(12.5) and clock.now() == 11.9  # someone is due: not here
    await clock.advance(12.5)
    await task
    assert woke == [12.0] and clock.now() == 12.5
    with clock.working():
        assert not clock.advance_nowait(13.0)  # a command on the wire: time waits for it
    assert clock.advance_nowait(13.0) and clock.now() == 13.0


async def test_bounded_takes_a_plugins_awaitable_of_another_kind() -> None:
    """A backend whose perform returns a future (not a coroutine) is awaited under the timeout."""
    loop = asyncio.get_running_loop()
    answered: asyncio.Future[None] = loop.create_future()
    loop.call_later(0.01, answered.set_result, None)
    await bounded(answered, 1.0)  # type: ignore[arg-type]
    assert answered.done()
    with pytest.raises(TimeoutError):
        await bounded(loop.create_future(), 0.05)  # type: ignore[arg-type]


# -- desired(): its common-case shortcut answers as the whole rule does ---------------

_STATES = st.sampled_from([None, "standby", "up", "land", "takeoff"])
_STEP = st.tuples(
    st.floats(0.0, 3.0),  # time since the last step
    st.one_of(st.none(), _STATES),  # a new frame's state (None: unsure), or no frame
    st.booleans(),  # whether this step brings a frame at all
    st.sampled_from([None, None, None, "hover", "land"]),  # the operator override
)


@given(steps=st.lists(_STEP, min_size=1, max_size=60))
@settings(max_examples=300, deadline=None)
def test_desired_shortcut_answers_as_the_whole_rule(steps: list[tuple[float, str | None, bool, str | None]]) -> None:
    """Two runners see the same mailboxes and times; one asks desired(), the other the full rule
    (_desired): the same action at every step, and the same fail-safe state after it."""
    cfg = ConsoleConfig(name="c", stall_s=0.5, unsure_s=1.0, stall_action="land", stall_action_after_s=2.0)
    runners = []
    for _ in range(2):
        mailbox = PostureMailbox()
        runners.append(RobotRunner(ConsoleRobot(cfg, lambda c: None), VirtualClock(0.0), mailbox))
    fast, full = runners
    fast._moved = full._moved = True
    t = 0.0
    for dt, state, frame, override in steps:
        t += dt
        for r in runners:
            r.mailbox.override = override
            if frame:
                r.mailbox.put(Posture(t, state, state, 0.9), t)
        assert fast.desired(t) == full._desired(t)
        assert (fast._stall_since, fast._unsure_since, fast.stats.fail_safe) == (
            full._stall_since, full._unsure_since, full.stats.fail_safe)
