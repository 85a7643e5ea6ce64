"""A recording as the daemon's source: a .uwblog's lines in chunks, flat out or paced at a speed,
in bounded reads that give the event loop a turn (``uwbposed replay``, ``source.replay``)."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Iterator
from pathlib import Path

import structlog

from uwbposed.types import Line, LineBlock
from uwbposed.uwblog import READ_BYTES, open_uwblog

log = structlog.get_logger("uwbposed.service")

REPLAY_CHUNK_LINES = 4096  # a flat-out replay's chunk: ~17 s of log, ~10 ms of work between turns of the loop
# A paced replay's time passes with the wall's after this many reads in a row without a record
# (a run of NUL bytes; one such read, a recording's last, is only its held record).
IDLE_READS = 4
FIRST_TIME_SCAN_BYTES = 64 << 20  # where a replay looks for the first record's time (where its clock starts)


def first_time(path: Path) -> float:
    """The log time of a recording's first line (where its virtual clock starts), looked for in
    its first FIRST_TIME_SCAN_BYTES (then 0.0, as for a recording with none)."""
    for i, lines in enumerate(open_uwblog(path).line_reads()):
        if lines:
            return lines[0].t
        if (i + 1) * READ_BYTES >= FIRST_TIME_SCAN_BYTES:
            break
    return 0.0


async def replay_lines(path: Path, speed: float,
                       idle: Callable[[float], Awaitable[None]] | None = None) -> AsyncIterator[list[Line]]:
    """The lines of a .uwblog in chunks; paced at ``speed`` x real time (0: flat out). Paced,
    ``idle(t)`` is awaited after each read without a record, ``t`` the log time it has reached."""
    log_file = open_uwblog(path)
    chunks = _paced(log_file.line_reads(), speed, idle) if speed > 0 else _flat_out(log_file.line_reads())
    async for chunk in chunks:
        yield chunk
    if log_file.bad_records:
        log.warning("replay_bad_records", file=str(path), count=log_file.bad_records)


async def replay_blocks(path: Path) -> AsyncIterator[LineBlock]:
    """replay_lines(path, 0) as LineBlocks: the same lines in the same chunks (so the replay's
    clock takes the same steps), without an object per line."""
    log_file = open_uwblog(path)
    for block in log_file.block_reads(REPLAY_CHUNK_LINES):
        if block is None:  # a read without a record (a run of NUL bytes): give way all the same
            await asyncio.sleep(0)
            continue
        yield block
        if len(block) == REPLAY_CHUNK_LINES:
            await asyncio.sleep(0)
    if log_file.bad_records:
        log.warning("replay_bad_records", file=str(path), count=log_file.bad_records)


async def _flat_out(reads: Iterator[list[Line]]) -> AsyncIterator[list[Line]]:
    # Whole chunks at once, sliced in C rather than appended line by line; a read without a
    # record gives way to the loop all the same.
    held: list[Line] = []
    for lines in reads:
        if not lines:
            await asyncio.sleep(0)
            continue
        held.extend(lines)
        whole = len(held) - len(held) % REPLAY_CHUNK_LINES
        for i in range(0, whole, REPLAY_CHUNK_LINES):
            yield held[i : i + REPLAY_CHUNK_LINES]
            await asyncio.sleep(0)
        del held[:whole]
    if held:
        yield held


def _lines_giving_way(reads: Iterator[list[Line]]) -> Iterator[Line | None]:
    for lines in reads:
        yield from lines if lines else (None,)


async def _paced(reads: Iterator[list[Line]], speed: float,
                 idle: Callable[[float], Awaitable[None]] | None = None) -> AsyncIterator[list[Line]]:
    chunk: list[Line] = []
    t0_log: float | None = None
    t0_wall = time.monotonic()
    empty = 0  # reads in a row without a record
    for line in _lines_giving_way(reads):
        if line is None:  # a read without a record: what is due goes out, and the loop gets a turn
            if chunk:
                yield chunk
                chunk = []
            empty += 1
            if idle is not None and t0_log is not None and empty >= IDLE_READS:
                await idle(t0_log + (time.monotonic() - t0_wall) * speed)
            await asyncio.sleep(0)
            continue
        empty = 0
        if t0_log is None:
            t0_log = line.t
        due = t0_wall + (line.t - t0_log) / speed
        delay = due - time.monotonic()
        if delay > 0.002:
            if chunk:
                yield chunk
                chunk = []
            await asyncio.sleep(delay)
        chunk.append(line)
        if len(chunk) >= REPLAY_CHUNK_LINES:
            yield chunk
            chunk = []
            await asyncio.sleep(0)
    if chunk:
        yield chunk
