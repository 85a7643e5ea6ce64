"""The live serial source through the real serial stack, on pseudo-terminals.

A symlink to the pty's slave plays the udev symlink (/dev/uwb-listener); unplugging closes the
pty (reads fail, the path dangles), plugging makes a new pty and re-points the link.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import re
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Literal

import pytest
from structlog.testing import capture_logs

from tests.helpers import eventually
from tests.pty_helpers import FakeListener
from uwbposed.clock import WallClock
from uwbposed.config import SerialConfig
from uwbposed.frames import FrameAssembler
from uwbposed.sources.serial import PACE_LAG_S, PACE_STAMP_LEAD_S, SerialLines, SourceLost, _hung_up, serial_forever
from uwbposed.sources.tiers import TiersFormat
from uwbposed.types import Line

# Linux ptys refuse 7 data bits on the second tcsetattr (see test_pty_refuses_7o2): tests use 8N1.
PTY = {"bytesize": 8, "parity": "N", "stopbits": 1}
WAIT_S = 30.0  # a hang guard for anything to arrive; tests finish as soon as it does


def _cfg(link: Path, **kw: object) -> SerialConfig:
    opts: dict[str, object] = {"port": str(link), **PTY, "reconnect_min_s": 0.02, "reconnect_max_s": 0.1,
                               "stall_timeout_s": 2.0}
    opts.update(kw)
    return SerialConfig.model_validate(opts)


class Collector:
    """Runs serial_forever in a task and collects its lines."""

    def __init__(self, cfg: SerialConfig, pace_hz: float | None = None) -> None:
        self.cfg = cfg
        self.pace_hz = pace_hz
        self.stop = asyncio.Event()
        self.lines: list[Line] = []
        self.opens = 0
        self._new = asyncio.Event()
        self.task: asyncio.Task[None] | None = None

    def _on_open(self) -> None:
        self.opens += 1
        self._new.set()

    async def _run(self) -> None:
        async for chunk in serial_forever(self.cfg, WallClock(), self.stop, on_open=self._on_open,
                                          pace_hz=self.pace_hz):
            self.lines.extend(chunk)
            self._new.set()

    async def wait_for(self, text: str) -> None:
        async with asyncio.timeout(WAIT_S):
            while not any(ln.text == text for ln in self.lines):
                self._new.clear()
                await self._new.wait()

    async def feed(self, lis: FakeListener, line: bytes) -> None:
        """Write ``line`` until it is read, as a real listener keeps ranging: bytes written while
        the port is being (re)opened may be lost, as they are on a real USB port."""
        text = line.decode().strip()
        async with asyncio.timeout(WAIT_S):
            while not any(ln.text == text for ln in self.lines):
                lis.write(line)
                self._new.clear()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._new.wait(), 0.25)

    async def wait_opens(self, n: int) -> None:
        async with asyncio.timeout(WAIT_S):
            while self.opens < n:
                self._new.clear()
                await self._new.wait()

    @contextlib.asynccontextmanager
    async def running(self) -> AsyncIterator[Collector]:
        self.task = asyncio.create_task(self._run())
        try:
            yield self
        finally:
            self.stop.set()
            self.task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self.task


async def test_lines_bytewise_bursts_garbage_and_cut_lines(tmp_path: Path) -> None:
    lis = FakeListener(tmp_path / "uwb")
    port = SerialLines(_cfg(lis.link), WallClock())
    await port.open()
    try:
        await lis.write_bytewise(b"3;2;1.55;1.55;0.00;0.00\r\n")
        lis.write(b"\xff\xfe\x00junk\r\n4;5;0.90;0.91;0.00;0.00\r\n6;1;1.2")  # garbage, a line, a cut line
        lis.write(b"0;1.20;0.00;0.00\r\n" + b"x" * 600)  # the rest of it, then a run with no newline
        got: list[str] = []
        async with asyncio.timeout(WAIT_S):
            async for chunk in port.chunks():
                got.extend(ln.text for ln in chunk)
                if len(got) >= 5:
                    break
    finally:
        await port.close()
        lis.unplug()
    assert got[0] == "3;2;1.55;1.55;0.00;0.00"
    assert got[2] == "4;5;0.90;0.91;0.00;0.00"
    assert got[3] == "6;1;1.20;1.20;0.00;0.00"  # reassembled across two writes
    assert got[1].endswith("junk") and got[4].startswith("x")  # garbage kept as lines, for the parser to count


@pytest.mark.parametrize(("settings_from", "hint"), [
    ("config", "check source.serial.bytesize/parity/stopbits; a pty needs bytesize 8, parity N"),
    ("cli", "check --bytesize/--parity/--stopbits; a pty needs --bytesize 8 --parity N"),
])
async def test_pty_refuses_7o2_with_a_clear_error(tmp_path: Path, settings_from: Literal["config", "cli"],
                                                  hint: str) -> None:
    """The TIERS default 7O2 on a pty: a SourceLost naming the settings, not a termios traceback,
    in the words the user set them with (the config's fields, or record's and enroll's flags)."""
    lis = FakeListener(tmp_path / "uwb")
    port = SerialLines(_cfg(lis.link, bytesize=7, parity="O", stopbits=2), WallClock(), settings_from=settings_from)
    try:
        with pytest.raises(SourceLost, match=re.escape(hint)):
            await port.open()
    finally:
        await port.close()
        lis.unplug()


@pytest.mark.parametrize("pace_hz", [None, 15.0], ids=["at-arrival", "paced"])
async def test_unplug_and_replug_resumes_by_itself(tmp_path: Path, pace_hz: float | None) -> None:
    lis = FakeListener(tmp_path / "uwb")
    with capture_logs() as logs:
        async with Collector(_cfg(lis.link), pace_hz).running() as c:
            await c.wait_opens(1)
            await c.feed(lis, b"3;2;1.55;1.55;0.00;0.00\r\n")
            lis.unplug()  # USB gone: reads fail, the link dangles, reopening fails for a while
            await eventually(lambda: any(e["event"] == "source_retry" for e in logs))  # it retries
            lis.plug()
            await c.wait_opens(2)
            await c.feed(lis, b"4;5;0.90;0.90;0.00;0.00\r\n")
    lis.unplug()
    events = [(e["log_level"], e["event"]) for e in logs]
    assert events.count(("warning", "source_lost")) == 1
    assert events.count(("info", "source_back")) == 1
    assert ("debug", "source_retry") in events  # the retries in between are DEBUG
    assert events.index(("warning", "source_lost")) < events.index(("info", "source_back"))


@pytest.mark.parametrize("pace_hz", [None, 15.0], ids=["at-arrival", "paced"])
async def test_port_absent_at_start_then_plugged(tmp_path: Path, pace_hz: float | None) -> None:
    link = tmp_path / "uwb"
    link.symlink_to(tmp_path / "nothing-here")  # udev has not made the device yet
    with capture_logs() as logs:
        async with Collector(_cfg(link), pace_hz).running() as c:
            # Until the first attempt has failed (however long a loaded machine takes to get there).
            await eventually(lambda: any(e["event"] == "source_lost" for e in logs))
            assert c.opens == 0
            lis = FakeListener(link)
            await c.wait_opens(1)
            await c.feed(lis, b"3;2;1.55;1.55;0.00;0.00\r\n")
    lis.unplug()
    levels = [(e["log_level"], e["event"]) for e in logs]
    assert levels.count(("warning", "source_lost")) == 1
    assert levels.count(("info", "source_back")) == 1


@pytest.mark.parametrize("pace_hz", [None, 15.0], ids=["at-arrival", "paced"])
async def test_silent_port_is_reopened_and_logs_back_only_on_data(tmp_path: Path, pace_hz: float | None) -> None:
    lis = FakeListener(tmp_path / "uwb")
    with capture_logs() as logs:
        async with Collector(_cfg(lis.link, stall_timeout_s=0.1), pace_hz).running() as c:
            await c.wait_opens(3)  # no byte for stall_timeout_s: the port is reopened, repeatedly
            await c.feed(lis, b"3;2;1.55;1.55;0.00;0.00\r\n")
    lis.unplug()
    events = [(e["log_level"], e["event"]) for e in logs]
    assert events.count(("warning", "source_lost")) == 1
    assert events.count(("info", "source_back")) == 1


async def test_paced_read_puts_lines_in_the_frame_of_the_next_tick_and_emits_it_then(tmp_path: Path) -> None:
    """Paced at 15 Hz: lines written between two ticks are read at the second, stamped just
    before it; with every line up to the read in hand, that frame goes out at once (no later
    line needed), holding exactly those values."""
    lis = FakeListener(tmp_path / "uwb")
    clock = WallClock()
    port = SerialLines(_cfg(lis.link), clock, pace_hz=15.0)
    await port.open()
    fmt, asm = TiersFormat(), FrameAssembler((2, 3, 4, 5, 6))
    lines = [f"{a};{b};{1 + a / 10:.2f};{1 + a / 10:.2f};0.00;0.00" for a, b in asm.pairs]
    try:
        written = clock.now()
        lis.write("".join(s + "\r\n" for s in lines).encode())
        async with asyncio.timeout(WAIT_S):
            chunk = await anext(aiter(port.chunks()))
        read_by = clock.now()
    finally:
        await port.close()
        lis.unplug()
    assert [ln.text for ln in chunk] == lines
    stamps = {ln.t for ln in chunk}
    assert len(stamps) == 1
    tick = stamps.pop() + PACE_STAMP_LEAD_S
    assert abs(tick * 15.0 - round(tick * 15.0)) < 1e-4  # on the 15 Hz grid
    assert written < tick <= read_by  # the first tick after the write (or a later one, if slow)
    frames = []
    for ln in chunk:
        s = fmt.parse(ln.t, ln.text)
        assert s is not None
        frames += asm.push(s)
    assert frames == []  # no line after the tick has come: push alone cannot know it is over
    frames = asm.advance(read_by)  # (more than one if this test was slow past the next tick)
    assert frames and abs(frames[0].t - tick) < 1e-6
    assert frames[0].values.tolist() == pytest.approx([1 + a / 10 for a, _ in asm.pairs])


async def test_paced_reads_never_come_before_their_tick(tmp_path: Path) -> None:
    """The paced read wakes a little before each tick and spins to it: however early
    the timer fires, no read happens before its tick, so no line written after a tick ever
    lands in that tick's frame; and each read's lines carry the tick just passed."""
    lis = FakeListener(tmp_path / "uwb")
    clock = WallClock()
    port = SerialLines(_cfg(lis.link), clock, pace_hz=15.0)
    await port.open()
    reads: list[float] = []
    read = port._read_available

    def stamped_read() -> bytes:
        reads.append(clock.now())
        return read()

    port._read_available = stamped_read  # type: ignore[method-assign]
    chunks = []
    line = b"3;2;1.55;1.55;0.00;0.00\r\n"
    try:
        lis.write(line)
        async with asyncio.timeout(WAIT_S):
            async for chunk in port.chunks():
                chunks.append((reads[-1], chunk))
                if len(chunks) == 12:
                    break
                lis.write(line)
    finally:
        await port.close()
        lis.unplug()
    assert len(reads) >= 12
    for t in reads:
        assert t * 15.0 - math.floor(t * 15.0) >= PACE_LAG_S * 15.0 * 0.999  # at or after a tick
    for t, chunk in chunks:
        tick = math.floor(t * 15.0) / 15.0
        assert all(abs(ln.t - (tick - PACE_STAMP_LEAD_S)) < 1e-6 for ln in chunk)


async def test_paced_read_gives_the_bytes_before_a_hangup_then_raises(tmp_path: Path) -> None:
    lis = FakeListener(tmp_path / "uwb")
    port = SerialLines(_cfg(lis.link), WallClock(), pace_hz=15.0)
    await port.open()
    got: list[str] = []
    try:
        lis.write(b"3;2;1.55;1.55;0.00;0.00\r\n")
        with pytest.raises(SourceLost):
            async with asyncio.timeout(WAIT_S):
                async for chunk in port.chunks():
                    got.extend(ln.text for ln in chunk)
                    lis.unplug()  # the device goes after its line was read
    finally:
        await port.close()
    assert got == ["3;2;1.55;1.55;0.00;0.00"]


def test_a_quiet_port_with_a_byte_just_in_is_not_hung_up() -> None:
    """After an empty read (VMIN=0), readable alone is data arriving, not a lost port; the
    other end gone is."""
    master, slave = os.openpty()
    try:
        assert not _hung_up(slave)
        os.write(master, b"3")  # a byte arrives between the empty read and the check
        assert not _hung_up(slave)
        os.close(master)
        master = -1
        assert _hung_up(slave)
    finally:
        for fd in (master, slave):
            if fd >= 0:
                os.close(fd)
