"""The paced read's timer: a Linux timerfd read by the event loop (a fallback elsewhere)."""

from __future__ import annotations

import asyncio
import contextlib
import time

import pytest

from uwbposed.ticker import Ticker


async def test_sleeps_at_least_the_delay_again_and_again() -> None:
    ticker = Ticker()
    assert ticker.precise  # Linux: the timerfd is there
    try:
        for delay in (0.005, 0.0002, 0.02, 0.0, -1.0):
            t0 = time.monotonic()
            await ticker.sleep(delay)
            assert time.monotonic() - t0 >= max(delay, 0.0)
    finally:
        ticker.close()


async def test_a_cancelled_sleep_does_not_end_the_next_one_early() -> None:
    ticker = Ticker()
    try:
        task = asyncio.create_task(ticker.sleep(0.01))
        await asyncio.sleep(0)
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        t0 = time.monotonic()
        await ticker.sleep(0.05)  # re-arming resets the timer: the old expiry does not count
        assert time.monotonic() - t0 >= 0.05
    finally:
        ticker.close()


async def test_without_a_timerfd_it_falls_back_to_asyncio_sleep(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("uwbposed.ticker._libc", lambda: None)
    ticker = Ticker()
    assert not ticker.precise
    t0 = time.monotonic()
    await ticker.sleep(0.01)
    assert time.monotonic() - t0 >= 0.01
    ticker.close()


@pytest.mark.parametrize("precise", [True, False], ids=["timerfd", "fallback"])
async def test_sleep_until_never_returns_before_its_deadline(precise: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """It wakes early on purpose and spins the rest: however early the timer fired,
    it is never back before the deadline; a deadline passed already returns at once."""
    if not precise:
        monkeypatch.setattr("uwbposed.ticker._libc", lambda: None)
    ticker = Ticker()
    assert ticker.precise is precise
    try:
        for i in range(30):
            t = time.monotonic() + (0.0005, 0.003, 0.0001)[i % 3]
            await ticker.sleep_until(time.monotonic, t)
            assert time.monotonic() >= t
        # A deadline already passed, on a clock that never moves: back without a sleep or a spin
        # (either would never end on this clock; the timeout is only a guard against that hang).
        await asyncio.wait_for(ticker.sleep_until(lambda: 100.0, 99.0), timeout=30)
    finally:
        ticker.close()
