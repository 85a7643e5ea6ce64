"""The live source: a serial port (the DWM1001 listener's USB CDC), read as lines.

Opened through pyserial-asyncio-fast (the maintained drop-in fork of pyserial-asyncio: same API,
fixes to its write path and close handling, and releases since 2021). A pseudo-terminal is a
real tty, so tests open one through exactly this code.

Reading does not go through the transport, though: its read path (pyserial's ``read`` does two
``select`` calls and a ``read`` per wake-up, then the StreamReader hand-off, plus an
``asyncio.timeout`` per read here) cost 2.2-2.8 % of a core at 237 lines/s, more than the daemon's
whole 2 % budget (``benchmarks/serial_read_cpu.py``). The port is opened, configured,
written to and closed by pyserial-asyncio-fast; once open, the transport's reader
is paused and the port's fd is read with ``loop.add_reader`` + ``os.read`` (0.8-1.1 %).
Only a local tty has such an fd: ``socket://`` and ``rfc2217://`` ports (and Windows) still read
through the transport's StreamReader.

The daemon reads **paced** (``pace_hz`` = the frame rate): not at every line, but once just after
each tick of the frame grid, everything the port holds. A frame at tick T holds each pair's latest
sample up to T, so nothing before T is needed sooner, and everything up to T is there at T: the
lines read then are stamped just before T, and the frame goes out at once (rather than waiting for
the first line after T, ~2 ms at the real rate). One wake-up per frame instead of one per line
(237/s): on a 2-vCPU Xeon VM reading alone cost 4.3-5.8 % of a core per arrival (a bare
``add_reader`` + ``os.read`` 2.6-3.5 %) and 0.50-0.55 % paced (``benchmarks/serial_read_cpu.py``). The port
cannot overflow meanwhile: at 115200 baud a frame period brings at most 768 bytes, and the tty
layer keeps 4 KB. ``record`` and ``enroll`` read at every arrival, for the lines' own times.

Framing: TIERS's own host code opens both boards 115200 7O2 (the ROS driver's
``scripts/listener_interface`` the listener, ``Dynamic/Control/uwb_controller`` node 1), which
are the defaults here; the boards' nRF52 UART is 8N1 (Decawave's DWM1001 examples,
``UART/UART.c``). An 8N1 board's ASCII reads intact through 7O2: bit 7 (0) falls where the
parity bit is expected, and parity is not checked (pyserial clears INPCK, and ``open`` makes sure
of it: with INPCK a 7O2 reader turns every byte whose parity does not fit into a NUL). The other
way, 7O2 delivers a byte intact only where its odd parity bit is 0 (``s``); the gate sends its
reset byte under ``set_line`` (``sources/gate.py``).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import select
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import Any, Literal

import structlog

from uwbposed.backoff import Backoff, Reconnect
from uwbposed.clock import Clock
from uwbposed.config import SerialConfig
from uwbposed.exits import UnavailableError
from uwbposed.sources.gate import Gate
from uwbposed.ticker import Ticker
from uwbposed.types import Line
from uwbposed.uwblog import decode_line

log = structlog.get_logger("uwbposed.serial")

READ_CHUNK = 4096
WRITE_TIMEOUT_S = 1.0  # a byte written to the port (the gate's) must be out within this
MAX_LINE_BYTES = 512  # a longer run without a newline is garbage: cut it into a line of its own
PACE_LAG_S = 0.00002  # a paced read this long after its tick (the float error at unix times: < 1 µs)
# Lines of a paced read are stamped this long before their tick: far more than the float error of
# t * rate at unix times (~4e-6 of a tick), so they surely fall in that tick's frame.
PACE_STAMP_LEAD_S = 1e-5


class SourceLost(UnavailableError, ConnectionError):
    """The port cannot be opened or read (it is not there, refuses its settings, or went quiet)."""


# How the user changes the line settings, named in the error of a port that refuses them: the
# config's fields, or the command line's flags (``uwbposed record``, ``enroll``).
LINE_SETTINGS_HINT = {
    "config": "check source.serial.bytesize/parity/stopbits; a pty needs bytesize 8, parity N",
    "cli": "check --bytesize/--parity/--stopbits; a pty needs --bytesize 8 --parity N",
}


class SerialLines:
    """Reads lines from one open port. ``chunks()`` ends by raising SourceLost."""

    def __init__(self, config: SerialConfig, clock: Clock, pace_hz: float | None = None,
                 settings_from: Literal["config", "cli"] = "config") -> None:
        """``pace_hz``: read once per tick of the grid k / pace_hz of ``clock`` (see the module
        docstring), lines stamped just before the tick; None: at every arrival, stamped then.
        ``settings_from``: where ``config`` came from, for the hints of its errors."""
        if pace_hz is not None and pace_hz <= 0:
            raise ValueError("pace_hz must be positive")
        self.config = config
        self.settings_hint = LINE_SETTINGS_HINT[settings_from]
        self.clock = clock
        self.pace_hz = pace_hz
        self._reader: asyncio.StreamReader | None = None  # used only when the fd is not read directly
        self._writer: asyncio.StreamWriter | None = None
        self._buf = b""
        # The direct read path (see the module docstring), set up at the end of open().
        self._loop: asyncio.AbstractEventLoop | None = None
        self._fd: int | None = None  # registered with loop.add_reader while not None
        self._pending = bytearray()  # bytes read by _on_readable, not yet taken by chunks()
        self._lost: SourceLost | None = None  # why reading stopped; raised once _pending is drained
        self._waiter: asyncio.Future[None] | None = None  # chunks() waiting for _on_readable
        self._last_data = 0.0  # loop.time() of the last read that returned bytes
        self._stall_timer: asyncio.TimerHandle | None = None
        self._saved_line: list[Any] | None = None  # the port's own termios while set_line holds another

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
                             f"({self.settings_hint})") from None
        self._buf = b""
        transport = self._writer.transport
        if os.name == "posix" and isinstance(transport.get_extra_info("serial"), serial.Serial):
            self._no_parity_check()
            await self._read_fd_directly(transport)

    def _tty_fd(self) -> int | None:
        """The open port's fd when it is a local tty (not socket://, rfc2217://, nor Windows)."""
        import serial

        ser = self._writer.transport.get_extra_info("serial") if self._writer is not None else None
        if os.name != "posix" or not isinstance(ser, serial.Serial) or not ser.is_open:
            return None
        fd: int = ser.fileno()
        return fd

    def _no_parity_check(self) -> None:
        """Input parity is never checked (INPCK, ISTRIP off): the boards send 8N1, whose bytes a
        7O2 check would turn into NULs (see the module docstring). pyserial leaves them off."""
        import termios

        fd = self._tty_fd()
        if fd is None:
            return
        attrs = termios.tcgetattr(fd)
        if attrs[0] & (termios.INPCK | termios.ISTRIP):
            attrs[0] &= ~(termios.INPCK | termios.ISTRIP)
            termios.tcsetattr(fd, termios.TCSANOW, attrs)

    async def set_line(self, bytesize: int, parity: str, stopbits: float) -> bool:
        """Switch the open port's framing once what was written is out (TCSADRAIN); False where
        the port is no local tty (nothing to switch). ``restore_line()`` goes back to the
        port's own settings. SourceLost if the port refuses."""
        import termios

        fd = self._tty_fd()
        if fd is None:
            return False
        try:
            attrs = termios.tcgetattr(fd)
            if self._saved_line is None:
                self._saved_line = [list(a) if isinstance(a, list) else a for a in attrs]
            attrs[2] = line_cflag(attrs[2], bytesize, parity, stopbits)
            await asyncio.to_thread(termios.tcsetattr, fd, termios.TCSADRAIN, attrs)
        except (termios.error, OSError) as e:
            line = f"{bytesize}{parity}{stopbits:g}"
            raise SourceLost(f"cannot switch {self.config.port} to {line}: {e.args[-1]}") from None
        return True

    async def restore_line(self) -> None:
        """Back to the port's own line settings after ``set_line`` (once what was written is out)."""
        import termios

        saved, self._saved_line = self._saved_line, None
        fd = self._tty_fd()
        if saved is None or fd is None:
            return
        try:
            await asyncio.to_thread(termios.tcsetattr, fd, termios.TCSADRAIN, saved)
        except (termios.error, OSError) as e:
            raise SourceLost(f"cannot switch {self.config.port} back to its line settings: {e.args[-1]}") from None

    async def _read_fd_directly(self, transport: Any) -> None:
        """Stop the transport reading the port, and read its fd from the loop ourselves."""
        # The transport schedules its own add_reader with call_soon when it is made (after
        # connection_made); one turn of the loop lets that run, so pausing now really removes it
        # and nothing re-adds it later (it re-adds only on resume_reading, which is never called).
        await asyncio.sleep(0)
        transport.pause_reading()
        fd: int = transport.serial.fileno()  # pyserial opened it O_NONBLOCK and leaves it so
        loop = asyncio.get_running_loop()
        self._loop, self._fd = loop, fd
        self._pending, self._lost = bytearray(), None  # a fresh start if this object is reopened
        self._last_data = loop.time()
        if self.pace_hz is not None:
            return  # chunks() reads at each tick itself, and checks for the stall there
        loop.add_reader(fd, self._on_readable)
        # The stall check: one timer per stall_timeout_s, not one per read (see _check_stall).
        self._stall_timer = loop.call_later(self.config.stall_timeout_s, self._check_stall)

    async def write(self, data: bytes) -> None:
        """Write to the port (the gate's bytes to node 1); SourceLost if it cannot take them."""
        if self._writer is None or self._writer.transport.is_closing():
            raise SourceLost(f"{self.config.port} closed")
        self._writer.write(data)
        try:
            async with asyncio.timeout(WRITE_TIMEOUT_S):
                await self._writer.drain()
        except TimeoutError:
            raise SourceLost(f"{self.config.port}: {data!r} could not be written in {WRITE_TIMEOUT_S} s") from None
        except OSError as e:
            raise SourceLost(f"{self.config.port}: {e}") from None

    def fail(self, lost: SourceLost) -> None:
        """Stop reading because of ``lost`` (the gate's port went away): ``chunks()`` raises it
        once the bytes read before are out."""
        self._stop_reading(lost)
        if self._reader is not None:  # the transport's reader (a port without a tty fd): wake it
            self._reader.feed_eof()

    def _on_readable(self) -> None:
        """The loop's callback when the fd is readable: read what is there, wake chunks()."""
        assert self._fd is not None and self._loop is not None
        try:
            data = os.read(self._fd, READ_CHUNK)
        except BlockingIOError:
            return  # a spurious wake-up: nothing to read after all
        except OSError as e:
            # EIO: the pty master is closed, or the USB device is unplugged.
            self._stop_reading(SourceLost(f"{self.config.port}: {e}"))
            return
        if not data:
            self._stop_reading(SourceLost(f"{self.config.port} closed"))
            return
        self._last_data = self._loop.time()
        self._pending += data
        self._wake()

    def _check_stall(self) -> None:
        """Raise the stall if no byte came for stall_timeout_s, else look again when it would be.

        Runs about once per stall_timeout_s while data flows: far cheaper than an
        ``asyncio.timeout`` (a timer armed and cancelled) around every read, with the same
        meaning (no data for stall_timeout_s s, measured on the loop's clock).
        """
        assert self._loop is not None
        timeout = self.config.stall_timeout_s
        silent = self._loop.time() - self._last_data
        if silent >= timeout:
            self._stall_timer = None
            self._stop_reading(SourceLost(f"no data from {self.config.port} for {timeout} s"))
        else:
            self._stall_timer = self._loop.call_later(timeout - silent, self._check_stall)

    def _stop_reading(self, lost: SourceLost) -> None:
        """Unregister the fd (a closed pty stays readable: it would spin the loop), keep why."""
        if self._lost is None:
            self._lost = lost
        if self._fd is not None and self._loop is not None:
            self._loop.remove_reader(self._fd)
            self._fd = None
        if self._stall_timer is not None:
            self._stall_timer.cancel()
            self._stall_timer = None
        self._wake()

    def _wake(self) -> None:
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(None)

    async def close(self) -> None:
        # Our reader off the fd before the transport closes the port (a closed fd must not stay
        # registered with the loop's selector).
        self._stop_reading(SourceLost(f"{self.config.port} closed"))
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
        if self.pace_hz is not None and self._loop is not None:
            async for lines in self._paced_chunks(self.pace_hz):
                yield lines
            return
        async for t, data in self.reads():
            lines = self._split(t, data)
            if lines:
                yield lines

    async def reads(self) -> AsyncIterator[tuple[float, bytes | bytearray]]:
        """The port's bytes as they arrive, with the clock's time of each read (not paced).
        Raises SourceLost when the port goes away."""
        if self._loop is None:
            async for read in self._stream_reads():
                yield read
            return
        while True:
            if self._pending:
                data, self._pending = self._pending, bytearray()  # a swap, not a copy
                yield self.clock.now(), data
            elif self._lost is not None:
                raise self._lost  # after the bytes read before it, which were just yielded
            else:
                self._waiter = self._loop.create_future()
                try:
                    await self._waiter
                finally:
                    self._waiter = None

    async def _paced_chunks(self, rate_hz: float) -> AsyncIterator[list[Line]]:
        """chunks() when paced: sleep to just after the next tick, read all there is, stamp it
        just before the latest tick passed (a late timer still puts lines in a passed frame)."""
        assert self._loop is not None
        loop, period, stall_s = self._loop, 1.0 / rate_hz, self.config.stall_timeout_s
        ticker = Ticker()  # a timerfd: asyncio.sleep would wake ~1 ms late (ticker.py)
        now = self.clock.now
        try:
            while True:
                tick = (math.floor(now() * rate_hz) + 1) * period
                await ticker.sleep_until(now, tick + PACE_LAG_S)  # within µs of it (ticker.py)
                data = self._read_available()  # raises SourceLost once the bytes before it are out
                if data:
                    self._last_data = loop.time()
                    stamp = math.floor(now() * rate_hz) * period - PACE_STAMP_LEAD_S
                    lines = self._split(stamp, data)
                    if lines:
                        yield lines
                elif loop.time() - self._last_data >= stall_s:
                    raise SourceLost(f"no data from {self.config.port} for {stall_s} s")
        finally:
            ticker.close()

    def _read_available(self) -> bytes:
        """Every byte the port holds now, without blocking; SourceLost when it is gone (after
        the bytes read before that were returned)."""
        if self._lost is not None:
            raise self._lost
        assert self._fd is not None
        parts: list[bytes] = []
        while True:
            try:
                data = os.read(self._fd, READ_CHUNK)
            except BlockingIOError:
                break
            except OSError as e:  # EIO: the pty master is closed, or the USB device is unplugged
                self._lost = SourceLost(f"{self.config.port}: {e}")
                break
            if not data:
                # pyserial sets VMIN=0 VTIME=0, so an empty read is also "nothing yet"; a port
                # gone (hung up, unplugged) polls hung up and still reads nothing.
                if _hung_up(self._fd):
                    self._lost = SourceLost(f"{self.config.port} closed")
                break
            parts.append(data)
            if len(data) < READ_CHUNK:
                break
        if not parts and self._lost is not None:
            raise self._lost
        return b"".join(parts)

    async def _stream_reads(self) -> AsyncIterator[tuple[float, bytes]]:
        """reads() for a port without a tty fd (socket://, rfc2217://): the transport reads."""
        assert self._reader is not None, "open() first"
        while True:
            try:
                async with asyncio.timeout(self.config.stall_timeout_s):
                    data = await self._reader.read(READ_CHUNK)
            except TimeoutError:
                raise SourceLost(f"no data from {self.config.port} for {self.config.stall_timeout_s} s") from None
            except OSError as e:
                raise SourceLost(f"{self.config.port}: {e}") from None
            if not data:
                raise self._lost or SourceLost(f"{self.config.port} closed")
            yield self.clock.now(), data

    def _split(self, t: float, data: bytes | bytearray) -> list[Line]:
        buf = self._buf + data  # bytes, even when data is a bytearray
        parts = buf.split(b"\n")
        self._buf = parts.pop()
        if len(self._buf) > MAX_LINE_BYTES:
            parts.append(self._buf)
            self._buf = b""
        return [Line(t, decode_line(p)) for p in parts]


CMSPAR = 0o10000000000  # Linux's "stick" parity flag (mark/space), as pyserial defines it


def line_cflag(cflag: int, bytesize: int, parity: str, stopbits: float) -> int:
    """``cflag`` with its character size, parity and stop bits set to these."""
    import termios

    sizes = {5: termios.CS5, 6: termios.CS6, 7: termios.CS7, 8: termios.CS8}
    cflag &= ~(termios.CSIZE | termios.PARENB | termios.PARODD | CMSPAR | termios.CSTOPB)
    cflag |= sizes[bytesize]
    cflag |= {"N": 0, "E": termios.PARENB, "O": termios.PARENB | termios.PARODD,
              "M": termios.PARENB | CMSPAR | termios.PARODD, "S": termios.PARENB | CMSPAR}[parity]
    if stopbits > 1:
        cflag |= termios.CSTOPB
    return cflag


def _hung_up(fd: int) -> bool:
    """After an empty read: is the tty gone rather than just quiet? A hung-up tty (USB
    unplugged) polls HUP/ERR; readable alone is a byte that came just after the read."""
    poller = select.poll()
    poller.register(fd, select.POLLIN)
    return any(ev & (select.POLLHUP | select.POLLERR | select.POLLNVAL) for _, ev in poller.poll(0))


class SerialSource:
    """The live source: the listener's port and, when ``config.gate`` is set, node 1's (the ToF
    gate, ``sources/gate.py``), opened, read and closed together. A gate that fails fails the
    source: ``chunks()`` raises its SourceLost (``gate: …``), so the reconnect with backoff, the
    robots' fail-safe (no lines, no fresh posture) and the reports are the listener's."""

    def __init__(self, config: SerialConfig, clock: Clock, pace_hz: float | None = None,
                 settings_from: Literal["config", "cli"] = "config") -> None:
        self.config = config
        self.listener = SerialLines(config, clock, pace_hz, settings_from=settings_from)
        self.gate = (Gate(SerialLines(config.gate_serial(), clock, settings_from=settings_from), config.gate)
                     if config.gate else None)
        self._gate_task: asyncio.Task[None] | None = None

    async def open(self) -> None:
        """Open both (the gate first: it resets the sequence and releases the first cycle);
        SourceLost if either cannot be, with nothing left open."""
        try:
            if self.gate is not None:
                try:
                    await self.gate.open()
                except SourceLost as e:
                    raise SourceLost(f"gate: {e}") from None
            await self.listener.open()
        except BaseException:
            await self.close()
            raise
        if self.gate is not None:
            self._gate_task = asyncio.create_task(self.gate.run(), name=f"gate:{self.gate.name}")
            self._gate_task.add_done_callback(self._gate_ended)

    def _gate_ended(self, task: asyncio.Task[None]) -> None:
        if task.cancelled():
            return
        e = task.exception()
        self.listener.fail(SourceLost(f"gate: {e}" if isinstance(e, SourceLost) else f"gate: {e!r}"))

    async def chunks(self) -> AsyncIterator[list[Line]]:
        """The listener's lines (SerialLines.chunks); SourceLost when either port goes away."""
        async for lines in self.listener.chunks():
            yield lines

    async def close(self) -> None:
        if self._gate_task is not None:
            self._gate_task.cancel()
            await asyncio.gather(self._gate_task, return_exceptions=True)
            self._gate_task = None
        if self.gate is not None:
            await self.gate.close()
        await self.listener.close()


@dataclass
class SourceState:
    """What the live source is doing, for the status, the live view and the watchdog's reader:
    ``fault`` is why no lines come (the listener's or the gate's port lost), None while they do."""

    port: str
    fault: str | None = None
    source: SerialSource | None = None  # the one open now (or being opened)

    def status(self) -> dict[str, Any]:
        gate = self.source.gate if self.source is not None else None
        return {"port": self.port, "fault": self.fault, "gate": gate.status() if gate is not None else None}


async def serial_forever(
    config: SerialConfig, clock: Clock, stop: asyncio.Event, on_open: Callable[[], None] | None = None,
    pace_hz: float | None = None, state: SourceState | None = None,
) -> AsyncIterator[list[Line]]:
    """Lines from the port (and its gate: SerialSource), reopening them with backoff whenever
    either fails or vanishes; ``pace_hz`` as for SerialLines; ``state`` kept up to date.

    The reports are :class:`~uwbposed.backoff.Reconnect`'s: ``source_lost`` (WARNING), DEBUG
    retries with a ``source_still_lost`` reminder at growing intervals, ``source_back`` once
    lines flow again (an open port that stays silent is not back). A device path that is not
    there is named as such. ``on_open`` runs each time the port is (re)opened, before its first
    line: the pipeline forgets the values it had, so no frame mixes ranges from before and after
    the gap.
    """
    gate = config.gate.port if config.gate is not None else None
    reconnect = Reconnect(log, "source", Backoff(config.reconnect_min_s, config.reconnect_max_s),
                          fields={"port": config.port, "gate": gate})
    first = True
    while not stop.is_set():
        port = SerialSource(config, clock, pace_hz)
        if state is not None:
            state.source = port
        try:
            await port.open()
            if on_open is not None:
                on_open()
            if first:
                log.info("source_open", port=config.port, gate=gate)
                first = False
            async for lines in port.chunks():
                # Back means data again, not just an open port: a reopened port that stays
                # silent (radio unpowered) must not log "back" at every retry.
                if reconnect.succeeded() and state is not None:
                    state.fault = None
                yield lines
        except (SourceLost, OSError) as e:
            # OSError too: a port that vanishes between open and the first read (or a byte
            # written to an unplugged gate) fails there, not in chunks().
            reason = absent_device(config.port) or (f"gate: {absent_device(gate)}" if absent_device(gate) else str(e))
            if state is not None:
                state.fault = reason
            delay = reconnect.failed(reason)
        else:
            delay = reconnect.failed(f"{config.port} closed")
        finally:
            await port.close()
        if stop.is_set():
            break
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(delay):
                await stop.wait()


def absent_device(port: str | None) -> str | None:
    """What to tell the user when a device path is not there, and where to look (None: it is
    there, or is no local path)."""
    if port is not None and port.startswith("/") and not os.path.exists(port):
        return f"waiting for {port} (not present): check the cable or the udev rule"
    return None
