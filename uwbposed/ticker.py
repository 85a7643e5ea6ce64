"""A precise sleep for the paced serial read: a Linux timerfd read by the event loop.

``asyncio.sleep`` wakes through ``epoll_wait``'s whole-millisecond timeout: measured here it
wakes 1.0 ms late at the median and 2.4 ms at p90, and every frame of a paced read waits that
long. A timerfd is the kernel's own high-resolution timer, as an fd the loop reads:
0.28 ms late at the median, 0.31 ms at most, on the same machine. Where there is no timerfd
(not Linux, or libc without it) this falls back to ``asyncio.sleep``.

Even so the timerfd wakes the loop late, ~0.28 ms on a 2-vCPU Xeon VM, and a paced read
waited that long every frame: ``sleep_until`` wakes a little early and spins to the deadline.
"""

from __future__ import annotations

import asyncio
import ctypes
import functools
import os
import sys
from collections.abc import Callable

_CLOCK_MONOTONIC = 1
_TFD_NONBLOCK = os.O_NONBLOCK
_TFD_CLOEXEC = getattr(os, "O_CLOEXEC", 0)


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


@functools.cache
def _libc() -> ctypes.CDLL | None:
    """libc's timerfd calls, loaded once (the process's own symbols: no ldconfig lookup)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.timerfd_create.argtypes = [ctypes.c_int, ctypes.c_int]
        libc.timerfd_settime.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Itimerspec), ctypes.c_void_p]
    except (OSError, AttributeError):
        return None
    return libc


# sleep_until: wake this long before the deadline at first, then as early as the timer has
# lately been late: a running estimate of its 80th percentile lateness, up 0.8 step after a wake
# past the deadline, down 0.2 step after one before it, so a rare long delay moves it by one step.
EARLY_START_S = 0.0003
EARLY_STEP_S = 0.00002
EARLY_MAX_S = 0.001


class Ticker:
    """``await ticker.sleep(delay)``, precise to a fraction of a millisecond; ``sleep_until``,
    to a few µs. One sleeper at a time; ``close()`` when done."""

    def __init__(self) -> None:
        self._libc = _libc()
        self._fd: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._waiter: asyncio.Future[None] | None = None
        self._spec = _Itimerspec()
        self._early = EARLY_START_S
        if self._libc is not None:
            fd = self._libc.timerfd_create(_CLOCK_MONOTONIC, _TFD_NONBLOCK | _TFD_CLOEXEC)
            if fd >= 0:
                self._fd = fd

    @property
    def precise(self) -> bool:
        """True if a timerfd is used (else asyncio.sleep)."""
        return self._fd is not None

    async def sleep(self, delay: float) -> None:
        if self._fd is None or self._libc is None:
            await asyncio.sleep(delay)
            return
        if delay <= 0:
            await asyncio.sleep(0)
            return
        loop = asyncio.get_running_loop()
        if self._loop is not loop:
            if self._loop is not None:
                self._loop.remove_reader(self._fd)
            loop.add_reader(self._fd, self._fired)
            self._loop = loop
        whole = int(delay)
        self._spec.it_value.tv_sec = whole
        self._spec.it_value.tv_nsec = max(1, int((delay - whole) * 1e9))  # 0 would disarm it
        if self._libc.timerfd_settime(self._fd, 0, ctypes.byref(self._spec), None) != 0:
            await asyncio.sleep(delay)  # cannot happen with these arguments; never fail a read over it
            return
        self._waiter = loop.create_future()
        try:
            await self._waiter
        finally:
            self._waiter = None

    async def sleep_until(self, now: Callable[[], float], t: float) -> None:
        """Until ``t`` on the clock ``now``: a sleep to a little before it, then a spin on the
        clock; never back before ``t`` (late only when the timer itself is). The timerfd wakes the loop
        ~0.28 ms late here; waking that much earlier and spinning costs ~0.05 ms of CPU a call
        (benchmarks/tick_lag.py). Without a timerfd: asyncio.sleep, no spin."""
        if not self.precise:
            await asyncio.sleep(max(0.0, t - now()))
            return
        early = self._early
        delay = t - now() - early
        await self.sleep(delay)
        woke = now()
        if delay > 0:
            step = EARLY_STEP_S * (0.8 if woke > t else -0.2)
            self._early = min(EARLY_MAX_S, max(0.0, early + step))
        while woke < t:
            woke = now()

    def _fired(self) -> None:
        assert self._fd is not None
        try:
            os.read(self._fd, 8)  # the expiry count; reading it re-arms readiness
        except BlockingIOError:
            return  # a stale readiness (the timer was re-armed since): not this sleep's expiry
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(None)

    def close(self) -> None:
        if self._fd is None:
            return
        if self._loop is not None and not self._loop.is_closed():
            self._loop.remove_reader(self._fd)
        os.close(self._fd)
        self._fd = self._loop = None
