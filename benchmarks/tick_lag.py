"""How late a sleep to the next 15 Hz frame tick wakes: asyncio.sleep, a timerfd, and the paced
read's ``Ticker.sleep_until`` (a timerfd to a little before the tick, then a spin).

    .venv/bin/python benchmarks/tick_lag.py [--ticks 60]

The paced serial read (uwbposed/sources/serial.py) waits for each frame tick; every frame waits as
long as the timer is late. Prints p50 / p90 / max lateness in ms for each, and for sleep_until the
CPU it spent per tick (its spin).
"""

from __future__ import annotations

import argparse
import asyncio
import math
import time
from collections.abc import Awaitable, Callable

import numpy as np

from uwbposed.ticker import Ticker


async def lateness(sleep: Callable[[float], Awaitable[None]], ticks: int) -> list[float]:
    out = []
    for _ in range(ticks):
        now = time.time()
        tick = (math.floor(now * 15) + 1) / 15
        await sleep(tick - now)
        out.append(time.time() - tick)
    return out


async def run(ticks: int) -> None:
    ticker = Ticker()

    async def until(delay: float) -> None:
        await ticker.sleep_until(time.time, time.time() + delay)

    try:
        modes = (("asyncio.sleep", asyncio.sleep), (f"Ticker.sleep (timerfd: {ticker.precise})", ticker.sleep),
                 ("Ticker.sleep_until", until))
        for name, sleep in modes:
            c0 = time.process_time()
            ms = np.array(await lateness(sleep, ticks)) * 1e3
            cpu_ms = (time.process_time() - c0) / ticks * 1e3
            print(f"{name:34s} late by p50 {np.percentile(ms, 50):.3f}  p90 {np.percentile(ms, 90):.3f}  "
                  f"max {ms.max():.3f} ms   CPU {cpu_ms:.3f} ms a tick")
    finally:
        ticker.close()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ticks", type=int, default=60)
    asyncio.run(run(ap.parse_args().ticks))


if __name__ == "__main__":
    main()
