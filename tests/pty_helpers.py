"""A stand-in DWM1001 listener on a pseudo-terminal, for tests through the real serial stack.

The daemon opens the pty's slave side by a stable symlink (what a udev rule gives a real
listener); the test writes TIERS lines into the master side, one byte at a time or in bursts,
with garbage and cut lines. ``unplug()`` makes the device vanish (the reader sees EIO, the
path dangles); ``plug()`` makes a new pty and re-points the symlink, like re-plugging the USB.

Fact found out here: Linux ptys accept 7O2 from tcsetattr without an error but keep CS8 and no
parity (only CSTOPB/PARODD stick), so the TIERS default settings open fine on a pty and the
bytes pass through 8-bit clean.
"""

from __future__ import annotations

import asyncio
import os
import random
from collections.abc import Iterable, Sequence
from pathlib import Path

from uwbposed.simulate import SimOptions, parse_script, simulate
from uwbposed.uwblog import open_uwblog


class FakeListener:
    def __init__(self, link: Path) -> None:
        self.link = link
        self.master: int | None = None
        self._slave: int | None = None
        self.dropped = 0
        self.plug()

    def plug(self) -> None:
        """A new pty; the symlink now points at it (atomically, like udev re-creating it)."""
        self.unplug()
        self.master, self._slave = os.openpty()
        # Never block the test's loop: with nobody reading (the daemon reconnecting), a full
        # pty buffer drops bytes, as a real USB CDC port with no reader does.
        os.set_blocking(self.master, False)
        tmp = self.link.with_name(self.link.name + ".new")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(os.ttyname(self._slave))
        os.replace(tmp, self.link)

    def unplug(self) -> None:
        """Close both sides: the daemon's reads fail and the symlink dangles."""
        for fd in (self.master, self._slave):
            if fd is not None:
                os.close(fd)
        self.master = self._slave = None

    def write(self, data: bytes) -> None:
        assert self.master is not None, "unplugged"
        view = memoryview(data)
        while view:
            try:
                n = os.write(self.master, view)
            except BlockingIOError:
                self.dropped += len(view)
                return
            view = view[n:]

    async def write_bytewise(self, data: bytes) -> None:
        """One byte per write, yielding between them: lines arrive cut across reads."""
        for i in range(len(data)):
            self.write(data[i : i + 1])
            await asyncio.sleep(0)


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
