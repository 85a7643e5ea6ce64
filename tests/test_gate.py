"""The ToF gate: node 1 of the TIERS ToF firmware fed its start byte before every cycle, through
the real serial stack, on two pseudo-terminals (the stand-in of both boards, ``StandInToF``: node
1 releases one cycle of the listener's lines only after an ``s``)."""

from __future__ import annotations

import asyncio
import contextlib
import os
import sys
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest
from structlog.testing import capture_logs

from tests.helpers import eventually
from tests.pty_helpers import tiers_cycles
from uwbposed.clock import WallClock
from uwbposed.components.ui.server import UiServer
from uwbposed.config import ConfigError, SerialConfig, parse_config
from uwbposed.devtools.standins import StandInToF
from uwbposed.model import PostureModel
from uwbposed.service import Service
from uwbposed.sources.serial import SerialSource, SourceState, serial_forever
from uwbposed.sources.tiers import TiersFormat
from uwbposed.types import Line
from uwbposed.uwblog import open_uwblog

PTY = {"bytesize": 8, "parity": "N", "stopbits": 1}  # Linux ptys hold 8N1 only
FAST = {"reconnect_min_s": 0.02, "reconnect_max_s": 0.1, "stall_timeout_s": 1.0}
GATE_WAIT = {"reset_confirm_s": 10.0}  # the stand-in answers a reset as soon as it reads it; a loaded machine is slow


@pytest.fixture(scope="module")
def cycles() -> list[list[tuple[float, str]]]:
    return tiers_cycles("standby:4,up:4,standby:4", seed=3)


@contextlib.asynccontextmanager
async def boards(tmp_path: Path, cycles: list[list[tuple[float, str]]], **kw: Any) -> AsyncIterator[StandInToF]:
    tof = StandInToF(tmp_path / "uwb", tmp_path / "node1", cycles, **kw)
    task = asyncio.create_task(tof.run())
    try:
        yield tof
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        tof.close()


def _cfg(tof: StandInToF, **kw: Any) -> SerialConfig:
    return SerialConfig.model_validate({"port": str(tof.listener.link), **PTY, **FAST,
                                        "gate": {"port": str(tof.node1.link), **GATE_WAIT}, **kw})


async def test_without_the_gate_node_1_releases_nothing(tmp_path: Path, cycles: list[Any]) -> None:
    """The stand-in is strict: the listener's port stays silent until node 1 reads an 's'."""
    async with boards(tmp_path, cycles) as tof:
        await eventually(lambda: tof.waits >= 3)  # three reads found nothing: '-' each
        assert tof.released == 0 and tof.listener.dropped == 0


async def test_the_gate_keeps_every_cycle_coming_and_never_floods_node_1(tmp_path: Path, cycles: list[Any]) -> None:
    async with boards(tmp_path, cycles) as tof:
        source = SerialSource(_cfg(tof), WallClock())
        await source.open()
        fmt = TiersFormat()
        lines: list[Line] = []
        most_pending = 0
        try:
            async with asyncio.timeout(60):
                async for chunk in source.chunks():
                    lines.extend(chunk)
                    most_pending = max(most_pending, tof.node1.pending())
                    if tof.released >= 40:
                        break
            gate = source.gate
            assert gate is not None
            await eventually(lambda: gate.stats.releases >= 39)
        finally:
            await source.close()
    # The reset first, then the start byte; every release answered with one byte ahead.
    assert bytes(tof.node1.read[:2]) == b"rs" and tof.resets == 1
    assert set(bytes(tof.node1.read[2:])) == {ord("s")}
    # Never flooding: no more bytes than node 1's releases and waits asked for (one each), and
    # never more than two waiting in its UART.
    assert gate.stats.written <= 2 + gate.stats.releases + gate.stats.waits
    assert most_pending <= 2
    # The listener's lines of the released cycles came through; node 1's counter was seen.
    samples = fmt.parse_many(lines)
    want = sum(len(c) for c in cycles[: tof.released - 1])
    assert len(lines) >= want > 0 and len(samples) > 0.8 * want
    assert gate.stats.cycle is not None and gate.stats.cycle >= 38


async def test_a_lost_gate_is_a_source_fault_and_it_comes_back_with_a_reset(tmp_path: Path, cycles: list[Any]) -> None:
    async with boards(tmp_path, cycles, stop_after_last=False) as tof:
        state = SourceState(str(tof.listener.link))
        stop = asyncio.Event()
        lines: list[Line] = []

        async def collect() -> None:
            async for chunk in serial_forever(_cfg(tof), WallClock(), stop, state=state):
                lines.extend(chunk)

        task = asyncio.create_task(collect())
        try:
            with capture_logs() as logs:
                await eventually(lambda: tof.released >= 5)
                tof.node1.unplug()  # node 1's USB pulled: the gate's reads fail
                await eventually(lambda: state.fault is not None)
                assert state.fault is not None and state.fault.startswith("gate: ")
                assert state.status()["fault"] == state.fault
                released = tof.released
                await asyncio.sleep(0.3)  # retries meanwhile fail: node 1's link dangles
                assert tof.released <= released + 1  # nothing more is released while it is down
                tof.node1.plug()
                await eventually(lambda: tof.released >= released + 5)
                await eventually(lambda: state.fault is None)
        finally:
            stop.set()
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
    events = [e["event"] for e in logs]
    assert "source_lost" in events and "source_back" in events
    lost = next(e for e in logs if e["event"] == "source_lost")
    assert lost["gate"] == str(tof.node1.link) and lost["error"].startswith("gate: ")
    assert tof.resets >= 2  # the reset byte again after the reconnect
    status = state.status()["gate"]
    assert status is not None and status["port"] == str(tof.node1.link) and status["releases"] > 0


async def test_the_daemon_with_a_gate_makes_frames_and_reports_a_lost_gate(tmp_path: Path, tiny_model: Path,
                                                                           cycles: list[Any]) -> None:
    async with boards(tmp_path, cycles, stop_after_last=False) as tof:
        cfg = parse_config({"source": {"serial": {"port": str(tof.listener.link), **PTY, **FAST,
                                                  "gate": {"port": str(tof.node1.link)}}},
                            "model": str(tiny_model), "robots": [{"name": "c", "type": "console"}],
                            "control": {"enabled": False}})
        svc = Service(cfg, model=PostureModel.load(tiny_model))
        task = asyncio.create_task(svc.run())
        try:
            await eventually(lambda: svc.pipeline.assembler.stats.frames >= 30, timeout_s=30)
            s = svc.status()
            assert s["source"]["fault"] is None and s["source"]["gate"]["releases"] > 0
            tof.node1.unplug()
            await eventually(lambda: svc.status()["source"]["fault"] is not None)
            # The live view's status: the fault beside the view's own source keys.
            view = UiServer(svc, "127.0.0.1:0").status()["source"]
            assert view["fault"].startswith("gate: ") and view["replay"] is None and view["gate"]["releases"] > 0
            # No lines come while it is down: the robot goes to its fail-safe.
            await eventually(lambda: svc.runners[0].stats.fail_safe, timeout_s=10)
            assert svc.health() is None  # a lost source is retried, not a reason to restart
            tof.node1.plug()
            await eventually(lambda: svc.status()["source"]["fault"] is None, timeout_s=10)
        finally:
            svc.stop_event.set()
            assert await task == 0


async def test_record_with_a_gate_port(tmp_path: Path, cycles: list[Any]) -> None:
    async with boards(tmp_path, cycles) as tof:
        out = tmp_path / "r.uwblog"
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "uwbposed", "record", "--port", str(tof.listener.link), "--gate-port",
            str(tof.node1.link), "--bytesize", "8", "--parity", "N", "--stopbits", "1", "--duration", "2",
            "--output", str(out), stderr=asyncio.subprocess.PIPE, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        async with asyncio.timeout(60):
            _, err = await proc.communicate()
    assert proc.returncode == 0, err.decode()
    log = open_uwblog(out)
    assert log.header["gate"] == str(tof.node1.link)
    assert tof.released >= 2 and len(list(log.lines())) >= len(cycles[0])  # more than one cycle's worth


def test_gate_config() -> None:
    base = {"port": "/dev/uwb-listener"}
    c = SerialConfig.model_validate({**base, "gate": {"port": "/dev/uwb-node1", "baudrate": 9600}})
    g = c.gate_serial()
    assert (g.port, g.baudrate, g.bytesize, g.parity, g.stopbits, g.gate) == ("/dev/uwb-node1", 9600, 7, "O", 2, None)
    assert c.gate is not None and (c.gate.byte, c.gate.reset_byte) == ("s", "r")
    for bad, words in (({"port": "/dev/uwb-listener"}, "gate.port is the listener's port"),
                       ({"port": "node1"}, "source.serial.gate.port: 'node1' is not a serial device path"),
                       ({"port": "/dev/n", "byte": "ss"}, "source.serial.gate.byte:")):
        with pytest.raises(ConfigError) as e:
            parse_config({"source": {"serial": {**base, "gate": bad}}})
        assert any(words in x for x in e.value.errors), e.value.errors
    with pytest.raises(ConfigError) as e:
        parse_config({"source": {"serial": {**base, "start_byte": "s"}}})
    assert e.value.errors == ["source.serial: start_byte is replaced by gate: {port: <node 1's port>} (node 1 waits "
                              "for 's' before every cycle, on its own USB port)"]


def test_record_and_enroll_name_a_bad_gate_option() -> None:
    import subprocess

    r = subprocess.run([sys.executable, "-m", "uwbposed", "record", "--port", "/dev/null", "--gate-port", "node1",
                        "--output", "/nonexistent/x.uwblog"], capture_output=True, text=True, check=False)
    assert r.returncode == 64 and r.stderr.startswith("error: --gate-port: 'node1' is not a serial device path"), \
        r.stderr


TIERS_LINE = {"bytesize": 7, "parity": "O", "stopbits": 2}  # what TIERS's uwb_controller opens node 1 with


def opened_as_7o2(source: SerialSource) -> None:
    """Make the gate's port 7O2 once open, as far as a pty holds it. pyserial-asyncio-fast cannot
    open a pty 7O2 (its second tcsetattr asks again for CS7, which a pty refuses: EINVAL), so the
    port opens 8N1 and is then set 7O2 by termios: a Linux pty keeps PARODD and CSTOPB, from
    which the stand-in's node 1 takes the host's framing, and the gate sees a 7O2 config."""
    import termios

    from uwbposed.sources.serial import line_cflag

    assert source.gate is not None
    port = source.gate.port
    opener = port.open

    async def open_7o2() -> None:
        await opener()
        fd = port._tty_fd()  # type: ignore[attr-defined]
        attrs = termios.tcgetattr(fd)
        attrs[2] = line_cflag(attrs[2], 7, "O", 2)
        termios.tcsetattr(fd, termios.TCSANOW, attrs)
        port.config = port.config.model_copy(update=TIERS_LINE)

    port.open = open_7o2  # type: ignore[method-assign]


def test_what_an_8n1_uart_reads_of_each_framing() -> None:
    """Under 7O2 the parity bit lands in bit 7: 's' (0x73, five ones) intact, 'r' (0x72) as 0xF2."""
    from uwbposed.sources.gate import uart_reads

    assert uart_reads(ord("s"), 7, "O") == 0x73 and uart_reads(ord("r"), 7, "O") == 0xF2
    assert uart_reads(ord("r"), 7, "E") == 0x72 and uart_reads(ord("s"), 7, "E") == 0xF3
    assert uart_reads(ord("r"), 7, "N") == 0xF2  # the stop bit in bit 7
    assert all(uart_reads(b, 8, p) == b for b in range(256) for p in "NEO")


async def test_the_reset_reaches_node_1_under_7o2_by_8n1(tmp_path: Path, cycles: list[Any]) -> None:
    """TIERS's framing on node 1's port (7O2): the reset byte goes out under 8N1 and node 1 (an 8N1
    UART, emulated on the pty) reads 'r' and resets; then 7O2 again, and 's' releases the cycles."""
    async with boards(tmp_path, cycles, stop_after_last=False) as tof:
        source = SerialSource(_cfg(tof), WallClock())
        opened_as_7o2(source)
        await source.open()
        try:
            await eventually(lambda: tof.released >= 3)
        finally:
            await source.close()
    assert tof.resets == 1 and tof.ignored == 0
    assert bytes(tof.node1.read[:2]) == b"rs" and bytes(tof.node1.seen[:2]) == b"rs"
    assert source.gate is not None and source.gate.stats.reset_confirmed is True


async def test_a_reset_under_7o2_alone_is_lost_and_said_so(tmp_path: Path, cycles: list[Any]) -> None:
    """reset_line: null sends 'r' under the port's 7O2: node 1 reads 0xF2 and ignores it; the gate
    says so and releases the cycles anyway."""
    async with boards(tmp_path, cycles, stop_after_last=False) as tof:
        gate = {"port": str(tof.node1.link), **PTY, "reset_line": None, "reset_confirm_s": 0.3}
        source = SerialSource(_cfg(tof, gate=gate), WallClock())
        opened_as_7o2(source)
        with capture_logs() as logs:
            await source.open()
            try:
                await eventually(lambda: tof.released >= 2)
            finally:
                await source.close()
    # (A loaded machine may stall the source and reopen it: one 0xF2 per open, never a reset.)
    assert tof.resets == 0 and tof.ignored >= 1 and tof.node1.seen[0] == 0xF2
    assert source.gate is not None and source.gate.stats.reset_confirmed is False
    assert [e["event"] for e in logs].count("gate_reset_unconfirmed") == tof.ignored


async def test_no_stray_start_byte_after_the_reset(tmp_path: Path, cycles: list[Any]) -> None:
    """The first 's' goes out after node 1's '-' that follows its reset, so the '-' asks for no
    second one: across opens node 1's UART never holds more than the one next cycle's byte."""
    async with boards(tmp_path, cycles, stop_after_last=False) as tof:
        most_pending = 0
        for _ in range(4):
            source = SerialSource(_cfg(tof), WallClock())
            await source.open()
            start = tof.released
            try:
                async with asyncio.timeout(60):
                    async for _chunk in source.chunks():
                        most_pending = max(most_pending, tof.node1.pending())
                        if tof.released >= start + 4:
                            break
            finally:
                await source.close()
            gate = source.gate
            assert gate is not None and gate.stats.reset_confirmed is True
            assert gate.stats.written <= gate.stats.releases + 1
    assert most_pending <= 1 and tof.resets == 4
