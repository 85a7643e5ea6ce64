"""How late a sleep to the next 15 Hz frame tick wakes: asyncio.sleep vs the paced read's timerfd.

    .venv/bin/python benchmarks/tick_lag.py [--ticks 60]

The paced serial read (uwbposed/sources/serial.py) sleeps to just after each frame tick; every
frame waits as long as the timer is late. Prints p50 / p90 / max lateness in ms for both.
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
    try:
        for name, sleep in (("asyncio.sleep", asyncio.sleep), (f"Ticker (timerfd: {ticker.precise})", ticker.sleep)):
            ms = np.array(await lateness(sleep, ticks)) * 1e3
            print(f"{name:28s} late by p50 {np.percentile(ms, 50):.3f}  p90 {np.percentile(ms, 90):.3f}  "
                  f"max {ms.max():.3f} ms")
    finally:
        ticker.close()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ticks", type=int, default=60)
    asyncio.run(run(ap.parse_args().ticks))


if __name__ == "__main__":
    main()
