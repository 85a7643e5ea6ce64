"""Clocks. Everything after the source runs on the samples' time.

Live, that is the host's time (:class:`WallClock`). In replay it is a :class:`VirtualClock`
that the replay advances to each line's log time: robot tasks sleeping on it wake at exactly
the log time they asked for, in order, so a replay at any speed sends the same commands at the
same log times, and tests need no sleeps.
"""

from __future__ import annotations

import asyncio
import contextlib
import heapq
import itertools
import time
from collections.abc import Generator
from typing import Protocol


class Wakeup:
    """A one-loop-step event: ``set()`` resolves the waiters' futures directly, so a task
    woken by it runs at the very next turn of the loop (no helper task in between), which is
    what keeps a virtual-time replay deterministic."""

    def __init__(self) -> None:
        self._flag = False
        self._waiters: list[asyncio.Future[None]] = []

    def is_set(self) -> bool:
        return self._flag

    def set(self) -> None:
        self._flag = True
        for f in self._waiters:
            if not f.done():
                f.set_result(None)
        self._waiters.clear()

    def clear(self) -> None:
        self._flag = False

    def add_waiter(self, fut: asyncio.Future[None]) -> None:
        waiters = self._waiters
        if waiters:  # drop the ones already resolved by their deadline (usually the one before)
            if len(waiters) == 1:
                if waiters[0].done():
                    waiters.clear()
            else:
                waiters[:] = [f for f in waiters if not f.done()]
        waiters.append(fut)

    async def wait(self, seconds: float) -> bool:
        """Wall-clock wait, for what is not on the samples' time (reconnect delays); True if set.

        One future, resolved by whichever comes first, the timer or ``set()``: a robot's 10 Hz
        stream wakes once per setpoint (``asyncio.wait_for`` took three more turns of the loop
        to cancel and reap its inner wait)."""
        if self._flag:
            return True
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[None] = loop.create_future()
        self.add_waiter(fut)
        timer = loop.call_later(seconds, _resolve, fut)
        try:
            await fut
        finally:
            timer.cancel()
        return self._flag


def _resolve(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)


class Clock(Protocol):
    def now(self) -> float: ...

    async def sleep_until(self, t: float) -> None: ...

    async def wait_event(self, event: Wakeup, deadline: float) -> bool:
        """Wait for ``event`` or until ``deadline``; True if the event was set."""
        ...

    def working(self) -> contextlib.AbstractContextManager[None]:
        """Around wall-clock work on the samples' time (a robot's command on the wire): a
        replay's clock does not move on meanwhile."""
        ...


_NOTHING: contextlib.AbstractContextManager[None] = contextlib.nullcontext()


class WallClock:
    """Unix time that never goes backwards (monotonic, offset to the epoch once)."""

    def __init__(self) -> None:
        self._offset = time.time() - time.monotonic()

    def now(self) -> float:
        return time.monotonic() + self._offset

    async def sleep_until(self, t: float) -> None:
        await asyncio.sleep(max(0.0, t - self.now()))

    async def wait_event(self, event: Wakeup, deadline: float) -> bool:
        return await event.wait(max(0.0, deadline - self.now()))

    def working(self) -> contextlib.AbstractContextManager[None]:
        return _NOTHING  # live, time does not wait for anyone


class VirtualClock:
    """Time set by the replay; sleepers wake in deadline order as it advances."""

    def __init__(self, start: float = 0.0) -> None:
        self._now = start
        self._working = _Working(self)
        self._heap: list[tuple[float, int, asyncio.Future[None]]] = []
        self._seq = itertools.count()
        # Robots in the middle of a command (awaiting a drone's "ok" on the wall clock): time
        # waits for them, so a flat-out replay stamps each command at the log time a real-time
        # one would. Their commands are bounded by their own timeouts.
        self._busy = 0
        self._quiet = asyncio.Event()
        self._quiet.set()

    def working(self) -> contextlib.AbstractContextManager[None]:
        return self._working

    def now(self) -> float:
        return self._now

    async def sleep_until(self, t: float) -> None:
        if t <= self._now:
            await asyncio.sleep(0)
            return
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        heapq.heappush(self._heap, (t, next(self._seq), fut))
        await fut

    async def wait_event(self, event: Wakeup, deadline: float) -> bool:
        # Due already: no turn of the loop. A task woken by advance() then runs on to a real
        # wait within the one turn that settle() gives it (commands on the wire are covered by
        # working()), which is what keeps that turn enough.
        if event._flag or deadline <= self._now:
            return event._flag
        # One future, resolved by whichever comes first: the deadline or the event. A task
        # cancelled meanwhile cancels it (Task.cancel), and both then skip it as done.
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        heapq.heappush(self._heap, (deadline, next(self._seq), fut))
        event.add_waiter(fut)
        await fut
        return event._flag

    def advance_nowait(self, t: float) -> bool:
        """``advance(t)`` when it has no one to wake and no one to wait for, as for most frames
        of a replay (no coroutine made); False: it has, ``await advance(t)`` instead."""
        if self._busy or (self._heap and self._heap[0][0] <= t):
            return False
        if t > self._now:
            self._now = t
        return True

    async def advance(self, t: float) -> None:
        """Move time to ``t``, waking every sleeper due by then at its own deadline."""
        if self._busy:
            await self._quiet.wait()
        while self._heap and self._heap[0][0] <= t:
            deadline, _, fut = heapq.heappop(self._heap)
            if fut.done():  # woken by its event already, or cancelled
                continue
            self._now = max(self._now, deadline)
            fut.set_result(None)
            # Let the woken task run up to its next await at this time (settle(), inlined).
            await _TURN
            if self._busy:
                await self._quiet.wait()
        self._now = max(self._now, t)

    def pending(self) -> int:
        return sum(1 for _, _, f in self._heap if not f.done())


class _Working(contextlib.AbstractContextManager[None]):
    """VirtualClock.working(): one object reused (a generator context manager costs ~3 µs per
    command of a flat-out replay)."""

    def __init__(self, clock: VirtualClock) -> None:
        self._clock = clock

    def __enter__(self) -> None:
        c = self._clock
        c._busy += 1
        c._quiet.clear()

    def __exit__(self, *exc: object) -> None:
        c = self._clock
        c._busy -= 1
        if c._busy == 0:
            c._quiet.set()


class _Turn:
    """``await _TURN``: ``await asyncio.sleep(0)`` (one bare yield to the loop) without its two
    coroutine frames."""

    def __await__(self) -> Generator[None, None, None]:
        yield


_TURN = _Turn()


async def settle() -> None:
    """Yield to the loop so woken tasks run before time moves on: a task woken by a resolved
    future runs at the next turn, up to its next wait (one turn costs ~8 µs of a flat-out
    replay's time, so one is given)."""
    await _TURN
