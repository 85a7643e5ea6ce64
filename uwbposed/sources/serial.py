"""The live source: a serial port (the DWM1001 listener's USB CDC), read as lines.

Opened through pyserial-asyncio-fast (the maintained drop-in fork of pyserial-asyncio: same API,
fixes to its write path and close handling, and releases since 2021). A pseudo-terminal is a
real tty, so tests open one through exactly this code.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Any

import structlog

from uwbposed.backoff import Backoff
from uwbposed.clock import Clock
from uwbposed.config import SerialConfig
from uwbposed.types import Line
from uwbposed.uwblog import decode_line

log = structlog.get_logger("uwbposed.serial")

READ_CHUNK = 4096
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
        except serial.SerialException as e:
            raise SourceLost(f"cannot open {c.port}: {e}") from None
        self._buf = b""
        if c.start_byte:
            # The gate node (node 1) starts the ranging cycle when it reads this byte.
            self._writer.write(c.start_byte.encode("ascii"))
            await self._writer.drain()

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
    config: SerialConfig, clock: Clock, stop: asyncio.Event
) -> AsyncIterator[list[Line]]:
    """Lines from the port, reopening it with backoff whenever it fails or vanishes.

    One WARNING when the source is lost, DEBUG while retrying, one INFO when it is back.
    """
    backoff = Backoff(config.reconnect_min_s, config.reconnect_max_s)
    lost_since: float | None = None
    while not stop.is_set():
        port = SerialLines(config, clock)
        try:
            await port.open()
            if lost_since is not None:
                log.info("source_back", port=config.port, down_s=round(clock.now() - lost_since, 2))
            else:
                log.info("source_open", port=config.port)
            lost_since = None
            backoff.reset()
            async for lines in port.chunks():
                yield lines
        except SourceLost as e:
            if lost_since is None:
                lost_since = clock.now()
                log.warning("source_lost", port=config.port, error=str(e))
            else:
                log.debug("source_retry", port=config.port, error=str(e))
        finally:
            await port.close()
        try:
            async with asyncio.timeout(backoff.next_delay()):
                await stop.wait()
        except TimeoutError:
            pass
