"""Helpers for tests through the real serial stack: the stand-in DWM1001 listener on a
pseudo-terminal (``uwbposed.devtools.standins.StandInListener``: the daemon opens the pty's slave by a
stable symlink, as a udev rule gives a real listener; the test writes TIERS lines into the master,
one byte at a time or in bursts, with garbage and cut lines; ``unplug()``/``plug()``), and
simulated TIERS lines.

Fact found out here: Linux ptys accept 7O2 from tcsetattr without an error but keep CS8 and no
parity (only CSTOPB/PARODD stick), so the TIERS default settings open fine on a pty and the
bytes pass through 8-bit clean.
"""

from __future__ import annotations

import asyncio
import random
from collections.abc import Iterable, Sequence
from pathlib import Path

from uwbposed.devtools.simulate import SimOptions, parse_script, simulate
from uwbposed.devtools.standins import StandInListener
from uwbposed.uwblog import open_uwblog

FakeListener = StandInListener  # the tests' name for it


def tiers_lines(script: str, seed: int = 0) -> list[tuple[float, str]]:
    """Simulated listener lines (offset from the first line's time, text) for a posture script."""
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "sim.uwblog"
        simulate(parse_script(script), path, SimOptions(seed=seed, banner=True))
        lines = list(open_uwblog(path).lines())
    t0 = lines[0].t if lines else 0.0
    return [(ln.t - t0, ln.text) for ln in lines]


def with_noise(lines: Sequence[tuple[float, str]], seed: int = 0, rate: float = 0.05) -> list[tuple[float, str]]:
    """Add garbage lines, cut lines and stray bytes, as a live port has them."""
    rng = random.Random(seed)
    out: list[tuple[float, str]] = []
    for t, text in lines:
        r = rng.random()
        if r < rate / 3:
            out.append((t, "\x00\xff garbage ;;;"))
        elif r < 2 * rate / 3:
            out.append((t, text[: rng.randrange(1, max(2, len(text)))]))  # a line cut short
        elif r < rate:
            out.append((t, "RESET 1 2, ori 3 des 4 pos 5"))
        out.append((t, text))
    return out


async def feed(listener: FakeListener, lines: Iterable[tuple[float, str]], speed: float = 1.0,
               bytewise_every: int = 0) -> None:
    """Write ``lines`` at their own pace (``speed`` x real time), CRLF-terminated like the
    firmware; every ``bytewise_every``-th line goes one byte at a time."""
    loop = asyncio.get_running_loop()
    start = loop.time()
    for i, (t, text) in enumerate(lines):
        delay = start + t / speed - loop.time()
        if delay > 0:
            await asyncio.sleep(delay)
        data = text.encode("utf-8", errors="replace") + b"\r\n"
        if bytewise_every and i % bytewise_every == 0:
            await listener.write_bytewise(data)
        else:
            listener.write(data)


def tiers_cycles(script: str, seed: int = 0) -> list[list[tuple[float, str]]]:
    """Simulated listener lines of a posture script, cut into the firmware's ranging cycles: for
    each cycle, its lines as (offset from the cycle's start, text) (``StandInToF``'s cycles)."""
    from uwbposed.devtools.simulate import CYCLE_S

    cycles: dict[int, list[tuple[float, str]]] = {}
    for t, text in tiers_lines(script, seed):
        k = int(t // CYCLE_S)
        cycles.setdefault(k, []).append((t - k * CYCLE_S, text))
    return [cycles[k] for k in sorted(cycles)]
