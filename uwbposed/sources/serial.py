"""The live source: a serial port (the DWM1001 listener's USB CDC), read as lines.

Opened through pyserial-asyncio-fast (the maintained drop-in fork of pyserial-asyncio: same API,
fixes to its write path and close handling, and releases since 2021). A pseudo-terminal is a
real tty, so tests open one through exactly this code.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Callable
from typing import Any

import structlog

from uwbposed.backoff import Backoff
from uwbposed.clock import Clock
from uwbposed.config import SerialConfig
from uwbposed.types import Line
from uwbposed.uwblog import decode_line

log = structlog.get_logger("uwbposed.serial")

READ_CHUNK = 4096
START_BYTE_TIMEOUT_S = 1.0
MAX_LINE_BYTES = 512  # a longer run without a newline is garbage: cut it into a line of its own


class SourceLost(ConnectionError):
    pass


class SerialLines:
    """Reads lines from one open port. ``chunks()`` ends by raising SourceLost."""

    def __init__(self, config: SerialConfig, clock: Clock) -> None:
        self.config = config
        self.clock = clock
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._buf = b""

    async def open(self) -> None:
        import termios

        import serial
        import serial_asyncio_fast

        c = self.config
        kwargs: dict[str, Any] = {
            "url": c.port,
            "baudrate": c.baudrate,
            "bytesize": c.bytesize,
            "parity": c.parity,
            "stopbits": c.stopbits,
        }
        try:
            self._reader, self._writer = await serial_asyncio_fast.open_serial_connection(**kwargs)
        except (serial.SerialException, OSError) as e:
            raise SourceLost(f"cannot open {c.port}: {e}") from None
        except termios.error as e:
            # Not an OSError. Seen on Linux ptys: 7 data bits are taken once (kept as CS8
            # silently), then the next tcsetattr fails with EINVAL. A device refusing the line
            # settings fails the same way, or a port vanishing between open and configure.
            setting = f"{c.bytesize}{c.parity}{c.stopbits:g}"
            raise SourceLost(f"cannot configure {c.port} as {c.baudrate} baud {setting}: {e.args[-1]} "
                             "(check source.serial.bytesize/parity/stopbits; a pty needs bytesize 8, parity N)"
                             ) from None
        self._buf = b""
        if c.start_byte:
            # The gate node (node 1) starts the ranging cycle when it reads this byte.
            self._writer.write(c.start_byte.encode("ascii"))
            try:
                async with asyncio.timeout(START_BYTE_TIMEOUT_S):
                    await self._writer.drain()
            except TimeoutError:
                raise SourceLost(f"{c.port}: the start byte could not be written in {START_BYTE_TIMEOUT_S} s") from None

    async def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            try:
                async with asyncio.timeout(1.0):
                    await self._writer.wait_closed()
            except (OSError, TimeoutError):
                pass
        self._reader = self._writer = None

    async def chunks(self) -> AsyncIterator[list[Line]]:
        """Lines as they arrive, grouped by read. Raises SourceLost when the port goes away."""
        assert self._reader is not None
        while True:
            try:
                async with asyncio.timeout(self.config.stall_timeout_s):
                    data = await self._reader.read(READ_CHUNK)
            except TimeoutError:
                raise SourceLost(f"no data from {self.config.port} for {self.config.stall_timeout_s} s") from None
            except OSError as e:
                raise SourceLost(f"{self.config.port}: {e}") from None
            if not data:
                raise SourceLost(f"{self.config.port} closed")
            t = self.clock.now()
            lines = self._split(t, data)
            if lines:
                yield lines

    def _split(self, t: float, data: bytes) -> list[Line]:
        buf = self._buf + data
        parts = buf.split(b"\n")
        self._buf = parts.pop()
        if len(self._buf) > MAX_LINE_BYTES:
            parts.append(self._buf)
            self._buf = b""
        return [Line(t, decode_line(p)) for p in parts]


async def serial_forever(
    config: SerialConfig, clock: Clock, stop: asyncio.Event, on_open: Callable[[], None] | None = None
) -> AsyncIterator[list[Line]]:
    """Lines from the port, reopening it with backoff whenever it fails or vanishes.

    One WARNING when the source is lost, DEBUG while retrying, one INFO when it is back.
    ``on_open`` runs each time the port is (re)opened, before its first line: the pipeline
    forgets the values it had, so no frame mixes ranges from before and after the gap.
    """
    backoff = Backoff(config.reconnect_min_s, config.reconnect_max_s)
    lost_since: float | None = None
    first = True
    while not stop.is_set():
        port = SerialLines(config, clock)
        try:
            await port.open()
            if on_open is not None:
                on_open()
            if first:
                log.info("source_open", port=config.port)
                first = False
            async for lines in port.chunks():
                # Back means data again, not just an open port: a reopened port that stays
                # silent (radio unpowered) must not log "back" at every retry.
                if lost_since is not None:
                    log.info("source_back", port=config.port, down_s=round(clock.now() - lost_since, 2),
                             attempts=backoff.failures)
                    lost_since = None
                backoff.reset()
                yield lines
        except (SourceLost, OSError) as e:
            # OSError too: a port that vanishes between open and the first read (or a start
            # byte written to an unplugged device) fails there, not in chunks().
            if lost_since is None:
                lost_since = clock.now()
                log.warning("source_lost", port=config.port, error=str(e))
            else:
                log.debug("source_retry", port=config.port, error=str(e))
        finally:
            await port.close()
        if stop.is_set():
            break
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(backoff.next_delay()):
                await stop.wait()
