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
- on every open: ``reset_byte`` (a fresh sequence, the nodes in step again); node 1 answers it
  with ``Transmission # : N`` (its reset broadcast) and then ``-``, up to 100 ms later as it reads
  one byte per 100 ms; only then ``byte``, so no second start byte follows on that ``-``
  (``reset_confirm_s`` without them: ``byte`` anyway, ``gate_reset_unconfirmed`` logged);
- on each release (``S``): one ``byte``, so one is always waiting when the next cycle begins
  and the cycles run back to back, as fast as the radios range;
- on each ``-`` (node 1 found nothing to read: a byte was lost, or the reset took it): one
  ``byte``, unless one went out less than ``ANSWER_HOLDOFF_S`` ago (it may be on its way).

Framing: node 1's UART is the nRF52's, 8N1 (Decawave's DWM1001 examples, ``UART/UART.c``), while
TIERS's ``uwb_controller`` opens its port 7O2, the default here. A 7O2 byte reaches an 8N1 UART
as its 7 data bits with the parity bit as bit 7 (:func:`uart_reads`): ``s`` (0x73, odd already)
intact, ``r`` (0x72) as 0xF2, which the firmware ignores. So the reset byte goes out under
``reset_line`` (8N1) where the port's own settings would change it, and the port goes back to
them once node 1 has answered the reset (or ``reset_confirm_s`` passed).

Node 1 prints something at least every cycle (~76 ms) or every 100 ms while it waits, so
silence for ``stall_timeout_s`` means the board or its USB is gone (or its sequence is stuck);
the port fails like the listener's (``SourceLost``) and the source reopens both, sending the
reset again.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from dataclasses import asdict, dataclass
from typing import Protocol

import structlog

from uwbposed.config import GateConfig, SerialConfig

log = structlog.get_logger("uwbposed.gate")


class GatePort(Protocol):
    """What the gate needs of node 1's port (a ``sources.serial.SerialLines``, which runs the
    gate in its ``SerialSource``)."""

    config: SerialConfig

    async def open(self) -> None: ...
    async def close(self) -> None: ...
    async def write(self, data: bytes) -> None: ...
    def reads(self) -> AsyncIterator[tuple[float, bytes | bytearray]]: ...
    async def set_line(self, bytesize: int, parity: str, stopbits: float) -> bool: ...
    async def restore_line(self) -> None: ...


def parse_line(text: str) -> tuple[int, str, float]:
    """``8N1``, ``7O2``, ``8E1.5`` -> (bytesize, parity, stopbits)."""
    return int(text[0]), text[1], float(text[2:])


def uart_reads(byte: int, bytesize: int, parity: str) -> int:
    """The byte an 8N1 UART (node 1's nRF52) reads when the host sends ``byte`` with ``bytesize``
    data bits and ``parity``: after the start bit it samples 8 bits, which are the data bits, then
    the parity bit, then stop bits (1). With 8 data bits it reads the byte itself (a parity bit of
    0 where it wants the stop bit is a framing error, the byte still read)."""
    data = [(byte >> i) & 1 for i in range(bytesize)]
    ones = sum(data)
    extra = {"N": [], "E": [ones & 1], "O": [1 - (ones & 1)], "M": [1], "S": [0]}[parity]
    bits = (data + extra + [1] * 8)[:8]  # then stop bits and the idle line: 1
    return sum(b << i for i, b in enumerate(bits))

# Node 1 prints '-' after a read found nothing. A byte written less than this before it may have
# been on the wire then (USB and the tty take ~1-2 ms): not lost, so not sent again.
ANSWER_HOLDOFF_S = 0.05


@dataclass
class GateStats:
    releases: int = 0  # 'S' lines: cycles node 1 began
    waits: int = 0  # '-': node 1's reads that found no start byte (each ~100 ms of waiting)
    cycle: int | None = None  # node 1's own cycle counter, last seen
    written: int = 0  # start bytes sent
    resets: int = 0  # reset bytes sent (one per open)
    reset_confirmed: bool | None = None  # node 1 answered the last reset ('Transmission # : N', '-')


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
            await self._reset(self.settings.reset_byte.encode("ascii"))
        await self._release()

    async def _reset(self, byte: bytes) -> None:
        """Send the reset byte, under ``reset_line`` if the port's own settings would change it
        on the wire, and wait for node 1's answer (``Transmission # : N``, then ``-``)."""
        c, line = self.port.config, self.settings.reset_line
        switched = False
        if line is not None and uart_reads(byte[0], c.bytesize, c.parity) != byte[0]:
            switched = await self.port.set_line(*parse_line(line))
        try:
            await self.port.write(byte)
            self.stats.resets += 1
            self.stats.reset_confirmed = await self._reset_answered(self.settings.reset_confirm_s)
        finally:
            if switched:
                await self.port.restore_line()
        if not self.stats.reset_confirmed:
            log.warning("gate_reset_unconfirmed", port=self.name, waited_s=self.settings.reset_confirm_s,
                        hint="check gate.reset_line and the port's line settings")

    async def _reset_answered(self, within_s: float) -> bool:
        """Read node 1's output until its answer to the reset (a ``Transmission`` line, then
        ``-``), at most ``within_s``; what it printed before counts as usual, asks for nothing."""
        seen_reset = False
        reads = self.port.reads()
        try:
            async with asyncio.timeout(within_s):
                async for _, data in reads:
                    for raw in self._lines(data):
                        if raw.strip().lstrip(b"-").startswith(b"Transmission"):
                            seen_reset = True
                    if seen_reset and b"-" in self._tail:
                        self._tail = b""
                        return True
        except TimeoutError:
            return False
        finally:
            with contextlib.suppress(Exception):
                await reads.aclose()  # type: ignore[attr-defined]
        return False

    async def close(self) -> None:
        await self.port.close()

    async def run(self) -> None:
        """Read node 1's output and answer it, until its port fails (SourceLost)."""
        loop = asyncio.get_running_loop()
        async for _, data in self.port.reads():
            if self._wants(data, loop.time()):
                await self._release()

    def _lines(self, data: bytes | bytearray) -> list[bytes]:
        """Count node 1's output (waits, releases, its counter); its complete lines."""
        self.stats.waits += data.count(b"-")
        *lines, self._tail = (self._tail + data).split(b"\n")
        for raw in lines:
            line = raw.strip().lstrip(b"-")
            if line == b"S":
                self.stats.releases += 1
            elif line.isdigit():
                self.stats.cycle = int(line)
        if len(self._tail) > 512:  # a run of '-' that never ends (nobody answered for a minute)
            self._tail = self._tail[-1:]
        return lines

    def _wants(self, data: bytes | bytearray, now: float) -> int:
        """Count node 1's output; how many start bytes it asks for (0 or 1)."""
        dashes = data.count(b"-")
        lines = self._lines(data)
        releases = sum(1 for raw in lines if raw.strip().lstrip(b"-") == b"S")
        # One byte per release (the next cycle's, waiting for it); or, if node 1 found none,
        # one for it, unless one is on its way. Never more than one per read of its output.
        return 1 if releases or (dashes and now - self._last_write >= ANSWER_HOLDOFF_S) else 0

    async def _release(self) -> None:
        await self.port.write(self._byte)
        self._last_write = asyncio.get_running_loop().time()
        self.stats.written += 1

    def status(self) -> dict[str, object]:
        return {"port": self.name, **asdict(self.stats)}
