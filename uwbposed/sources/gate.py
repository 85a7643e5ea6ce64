"""The ToF gate: node 1 of the TIERS ToF firmware, kept releasing ranging cycles.

In the firmware (TIERS/dynamic-uwb-firmware, ``Dynamic/TOF/main.c``) node 1 begins **every**
cycle of the sequence (its position 0) only once it reads the start byte ``s`` on its own UART:
until then it loops reading one byte, printing ``-`` (no newline) and sleeping 100 ms; on ``s`` it
prints ``S\\r\\n`` and ranges; on ``r`` it resets the sequence (and tells the other nodes). At the
end of each cycle it prints its cycle counter (``%d\\r\\n``). The pair lines come from the
listener, a board of its own on another USB port; node 1's port carries only this output. The
TIERS host script writes ``s`` in a loop; one ``s`` per open gives one cycle, then silence.

How the gate feeds it, never flooding its UART (at most one byte per byte of node 1's own output
that asks for one, so never faster than node 1 prints):
- on every open: ``reset_byte`` (a fresh sequence, the nodes in step again), then ``byte``;
- on each release (``S``): one ``byte``, so one is always waiting when the next cycle begins
  and the cycles run back to back, as fast as the radios range;
- on each ``-`` (node 1 found nothing to read: a byte was lost, or the reset took it): one
  ``byte``, unless one went out less than ``ANSWER_HOLDOFF_S`` ago (it may be on its way).

Node 1 prints something at least every cycle (~76 ms) or every 100 ms while it waits, so
silence for ``stall_timeout_s`` means the board or its USB is gone (or its sequence is stuck);
the port fails like the listener's (``SourceLost``) and the source reopens both, sending the
reset again.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from dataclasses import asdict, dataclass
from typing import Protocol

from uwbposed.config import GateConfig


class GatePort(Protocol):
    """What the gate needs of node 1's port (a ``sources.serial.SerialLines``, which runs the
    gate in its ``SerialSource``)."""

    async def open(self) -> None: ...
    async def close(self) -> None: ...
    async def write(self, data: bytes) -> None: ...
    def reads(self) -> AsyncIterator[tuple[float, bytes | bytearray]]: ...

# Node 1 prints '-' after a read found nothing. A byte written less than this before it may have
# been on the wire then (USB and the tty take ~1-2 ms): not lost, so not sent again.
ANSWER_HOLDOFF_S = 0.05


@dataclass
class GateStats:
    releases: int = 0  # 'S' lines: cycles node 1 began
    waits: int = 0  # '-': node 1's reads that found no start byte (each ~100 ms of waiting)
    cycle: int | None = None  # node 1's own cycle counter, last seen
    written: int = 0  # start bytes sent


class Gate:
    """Node 1's port, fed with start bytes as it asks for them. One open at a time."""

    def __init__(self, port: GatePort, settings: GateConfig) -> None:
        """``port``: node 1's port, not open yet."""
        self.settings = settings
        self.port = port
        self.stats = GateStats()
        self._byte = self.settings.byte.encode("ascii")
        self._last_write = float("-inf")
        self._tail = b""  # node 1's output since its last newline

    @property
    def name(self) -> str:
        return self.settings.port

    async def open(self) -> None:
        """Open node 1's port, reset the sequence, release the first cycle; SourceLost if not."""
        self._tail = b""
        await self.port.open()
        if self.settings.reset_byte is not None:
            await self.port.write(self.settings.reset_byte.encode("ascii"))
        await self._release()

    async def close(self) -> None:
        await self.port.close()

    async def run(self) -> None:
        """Read node 1's output and answer it, until its port fails (SourceLost)."""
        loop = asyncio.get_running_loop()
        async for _, data in self.port.reads():
            if self._wants(data, loop.time()):
                await self._release()

    def _wants(self, data: bytes | bytearray, now: float) -> int:
        """Count node 1's output; how many start bytes it asks for (0 or 1)."""
        dashes = data.count(b"-")
        self.stats.waits += dashes
        *lines, self._tail = (self._tail + data).split(b"\n")
        releases = 0
        for raw in lines:
            line = raw.strip().lstrip(b"-")
            if line == b"S":
                releases += 1
            elif line.isdigit():
                self.stats.cycle = int(line)
        if len(self._tail) > 512:  # a run of '-' that never ends (nobody answered for a minute)
            self._tail = self._tail[-1:]
        self.stats.releases += releases
        # One byte per release (the next cycle's, waiting for it); or, if node 1 found none,
        # one for it, unless one is on its way. Never more than one per read of its output.
        return 1 if releases or (dashes and now - self._last_write >= ANSWER_HOLDOFF_S) else 0

    async def _release(self) -> None:
        await self.port.write(self._byte)
        self._last_write = asyncio.get_running_loop().time()
        self.stats.written += 1

    def status(self) -> dict[str, object]:
        return {"port": self.name, **asdict(self.stats)}
