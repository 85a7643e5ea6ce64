"""Stand-in robots on 127.0.0.1, for tests, the demo, benchmarks and trying a config without hardware.

:class:`StandInTello` is a UDP server that speaks the Tello SDK's side of the conversation::

    async with StandInTello() as drone:            # listens on 127.0.0.1, ephemeral port
        cfg = {"type": "tello", "name": "t", "host": drone.host, "port": drone.port, "local_port": 0}
        ...
        drone.commands("takeoff")                  # every "takeoff" datagram received
        drone.received                             # [Received(t, text, addr, t_kernel)]

It answers ``ok`` to ``command``, ``takeoff``, ``land``, ``emergency``, ``stop``, ``speed x``,
the moves and (in the air) ``flip x``, a value to the read commands (``battery?`` -> ``87``), and
nothing to ``rc``, like the drone. ``answers={"takeoff": "error"}`` overrides the answer of one
command word (``None``: no answer at all; ``answers={"rc": "ok"}`` answers every rc, as the SDK
2.0 table lists and some firmwares and emulators do), ``respond=False`` makes it mute,
``delay_s`` delays every answer and ``delays={"takeoff": 0.5}`` the answers of one command word
(a manoeuvre takes its time).
``state_port=P`` streams state datagrams (SDK 1.3, or 2.0 EDU with ``edu=True``) at
``state_rate_hz`` to the sender's address on port ``P`` once it has seen ``command``, as the drone
does; the height follows the flight (0 cm landed, ``flying_height_cm`` in the air);
``send_state = False`` pauses it (a drone gone from the Wi-Fi). ``first_port_only=True`` answers
only the port it first heard from, as a Tello EDU does (djitellopy binds its command port for
that reason, ``djitellopy/tello.py``).

:class:`StandInListener` is a DWM1001 listener on a pseudo-terminal: the daemon opens the pty's
slave by a stable symlink (what a udev rule gives a real listener), the caller writes TIERS lines
into the master; ``unplug()`` makes the device vanish (reads fail, the path dangles), ``plug()``
makes a new pty and re-points the symlink, like re-plugging the USB.

:class:`StandInToF` is both boards of the TIERS ToF firmware on two ptys: the listener, and node 1
(``StandInNode1``), which gates every cycle as ``Dynamic/TOF/main.c`` does. At the start of each
cycle node 1 reads one byte from its UART: the start byte releases the cycle (it prints ``S``), the
reset byte resets the sequence, anything else or nothing makes it print ``-`` and wait
``wait_s``; so the listener's lines of one cycle are written only after an ``s``, and node 1
prints its cycle counter at the end of each::

    tof = StandInToF(tmp / "uwb", tmp / "node1", cycles)   # cycles: lists of (t offset, text)
    task = asyncio.create_task(tof.run())
    ...  tof.node1.read                                       # every byte node 1 has read, in order

:class:`StandInZenohPeer` is a listening Zenoh peer that records (and :func:`describe_sample`
decodes) what the ``turtlebot4`` and ``zenoh`` backends publish. ``uwbposed standin tello`` and
``uwbposed standin turtlebot4`` run the two stand-in robots from the command line.
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import json
import os
import random
import socket
import struct
import time
import tty
from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

__all__ = ["Received", "StandInListener", "StandInNode1", "StandInTello", "StandInToF", "StandInWearer",
           "StandInZenohPeer", "cut_cycles", "describe_sample", "free_port", "free_udp_port"]


class StandInListener:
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
        # Never block the writer's loop: with nobody reading (the daemon reconnecting), a full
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


class StandInNode1(StandInListener):
    """Node 1's USB port: a pty as the listener's, whose master is also read (what the host
    writes to node 1's UART), one byte at a time as the firmware reads it.

    A pty has no wire, so the framing is emulated: each byte is turned into what node 1's 8N1
    UART reads when the host sends it with its line settings (``sources.gate.uart_reads``:
    under 7O2, ``r`` arrives as 0xF2). The host's settings are ``host_line`` (e.g. ``"7O2"``),
    else taken from the pty when the byte is read: a Linux pty keeps only PARODD and CSTOPB of
    them (not PARENB, nor CS7), so a host that set PARODD is taken as 7O (the TIERS setting),
    any other as 8N."""

    def __init__(self, link: Path, host_line: str | None = None) -> None:
        self.read = bytearray()  # every byte the host wrote, in order
        self.seen = bytearray()  # the same bytes as node 1's UART read them
        self.host_line = host_line
        super().__init__(link)

    def framing(self) -> tuple[int, str]:
        """(data bits, parity) the host sends with now."""
        if self.host_line is not None:
            return int(self.host_line[0]), self.host_line[1]
        import termios

        if self._slave is None:
            return 8, "N"
        cflag = termios.tcgetattr(self._slave)[2]
        return (7, "O") if cflag & termios.PARODD else (8, "N")

    def plug(self) -> None:
        super().plug()
        assert self._slave is not None
        # Raw from the start: else the tty echoes node 1's own output back to it until the host
        # opens the port (pyserial sets raw then).
        tty.setraw(self._slave)

    def read_byte(self) -> int | None:
        """The next byte the host wrote, or None if there is none (or the port is unplugged)."""
        if self.master is None:
            return None
        try:
            data = os.read(self.master, 1)
        except (BlockingIOError, OSError):
            return None
        if not data:
            return None
        from uwbposed.sources.gate import uart_reads

        self.read += data
        byte = uart_reads(data[0], *self.framing())
        self.seen.append(byte)
        return byte

    def pending(self) -> int:
        """Bytes the host wrote that node 1 has not read yet."""
        if self.master is None:
            return 0
        import termios

        buf = fcntl.ioctl(self.master, termios.FIONREAD, bytes(4))
        return int(struct.unpack("i", buf)[0])


class StandInToF:
    """The listener and node 1 of the TIERS ToF firmware (see the module docstring). ``cycles``:
    the listener's lines of each cycle, as (offset from the cycle's start in s, text); after the
    last, the listener goes quiet and node 1 keeps gating (``stop_after_last=False``: start over).
    ``wait_s``: node 1's wait between two reads while gated (100 ms in the firmware)."""

    def __init__(self, listener_link: Path, node1_link: Path, cycles: Sequence[Sequence[tuple[float, str]]],
                 *, byte: bytes = b"s", reset_byte: bytes = b"r", wait_s: float = 0.1,
                 stop_after_last: bool = True, host_line: str | None = None,
                 next_cycle: Callable[[], Sequence[tuple[float, str]]] | None = None) -> None:
        """``next_cycle``: called for each released cycle's lines instead of ``cycles`` (a wearer
        whose posture changes while the stand-in runs)."""
        self.listener = StandInListener(listener_link)
        self.node1 = StandInNode1(node1_link, host_line)
        self.cycles = [list(c) for c in cycles]
        self.next_cycle = next_cycle
        self.byte, self.reset_byte, self.wait_s = byte[0], reset_byte[0], wait_s
        self.stop_after_last = stop_after_last
        self.released = 0  # cycles released (an 's' read at position 0)
        self.resets = 0  # 'r' read at position 0
        self.waits = 0  # '-' printed
        self.counter = 0  # node 1's cycle counter (printed at each cycle's end)
        self.transmissions = 1  # the reset broadcasts sent (one at boot), printed at each
        self.ignored = 0  # bytes read at position 0 that were neither the start nor the reset byte
        # Node 1 booted before anyone opened its port (a host's open flushes what it printed).
        self._say(b"Singled Sided Two Way Ranging Responder Example \r\nNODE_ID 1\r\nTransmission # : 1\r\n")

    def _say(self, text: bytes) -> None:
        if self.node1.master is not None:
            self.node1.write(text)

    async def run(self) -> None:
        """Node 1's main loop: gate, range one cycle (the listener prints it), count; forever."""
        loop = asyncio.get_running_loop()
        while True:
            while True:  # position 0: one read per wait, as the firmware's loop
                b = self.node1.read_byte()
                if b == self.byte:
                    self._say(b"S\r\n")
                    break
                if b == self.reset_byte:
                    self.resets += 1
                    self.transmissions += 1
                    self._say(f"Transmission # : {self.transmissions}\r\n".encode())  # ss_reset's broadcast
                elif b is not None:
                    self.ignored += 1
                self._say(b"-")
                self.waits += 1
                await asyncio.sleep(self.wait_s)
            self.released += 1
            i = self.released - 1
            if i >= len(self.cycles) and not self.stop_after_last:
                i %= len(self.cycles)
            lines = self.next_cycle() if self.next_cycle is not None else self.cycles[i] if i < len(self.cycles) else []
            await write_cycle(self.listener, lines, loop.time())
            if not lines:
                await asyncio.sleep(self.wait_s)  # no lines left: a cycle of nothing, not a spin
            self.counter += 1
            self._say(f"{self.counter}\r\n".encode())

    def close(self) -> None:
        self.listener.unplug()
        self.node1.unplug()


async def write_cycle(listener: StandInListener, lines: Sequence[tuple[float, str]], start: float) -> None:
    """The listener prints one cycle's lines, each at its offset from ``start`` (loop time)."""
    loop = asyncio.get_running_loop()
    for offset, text in lines:
        delay = start + offset - loop.time()
        if delay > 0:
            await asyncio.sleep(delay)
        if listener.master is not None:
            listener.write(text.encode("utf-8", errors="replace") + b"\r\n")


def cut_cycles(lines: Sequence[tuple[float, str]]) -> list[list[tuple[float, str]]]:
    """Listener lines (time, text) cut into the firmware's ranging cycles (``CYCLE_S`` each), each
    as (offset from the cycle's start, text)."""
    from uwbposed.devtools.simulate import CYCLE_S

    if not lines:
        return []
    t0 = lines[0][0]
    cycles: dict[int, list[tuple[float, str]]] = {}
    for t, text in lines:
        k = int((t - t0) // CYCLE_S)
        cycles.setdefault(k, []).append((t - t0 - k * CYCLE_S, text))
    return [cycles[k] for k in sorted(cycles)]


class StandInWearer:
    """A wearer of the five nodes and the TIERS ToF boards on two ptys, for trying the guided
    ``enroll`` and ``collect`` (and ``record``, ``run``) with no hardware: the listener prints
    the lines of whichever posture the wearer holds now (``hold(name)``), simulated from the body
    geometry of real recordings (``uwbposed.devtools.simulate``; a posture's lines are simulated
    once, ``seconds`` long, and looped), or a recording's lines looped (``recording``); node 1
    gates every cycle as the firmware does (``StandInToF``: an ``s`` before each, ``r`` resets,
    each byte read as its 8N1 UART would). ``gate=False``: no node 1, the listener ranges on
    its own, a cycle every ``CYCLE_S``. ``listener_link`` and ``node1_link`` name the ptys, as
    udev symlinks would."""

    def __init__(self, listener_link: Path, node1_link: Path | None, *, posture: str = "standby",
                 options: Any = None, seconds: float = 8.0, recording: Path | None = None) -> None:
        from uwbposed.devtools.simulate import SimOptions, geometry

        self.postures = list(geometry()["postures"])
        self.options = options or SimOptions(banner=False)
        self.seconds = seconds
        self.posture = ""
        self._cycles: dict[str, list[list[tuple[float, str]]]] = {}
        self._at = 0
        self.recording = recording
        if recording is not None:
            from uwbposed.uwblog import open_uwblog

            self._cycles[""] = cut_cycles([(ln.t, ln.text) for ln in open_uwblog(recording).lines()])
            if not self._cycles[""]:
                raise ValueError(f"{recording}: no lines to play")
        else:
            self.hold(posture)
        self.tof = (StandInToF(listener_link, node1_link, [], next_cycle=self.next_cycle)
                    if node1_link is not None else None)
        self.listener = self.tof.listener if self.tof is not None else StandInListener(listener_link)
        self.cycles_written = 0

    def hold(self, posture: str) -> None:
        """The wearer holds ``posture`` from the next cycle on; ValueError if it is no posture."""
        if self.recording is not None:
            raise ValueError("a recording is played as it is: no posture to hold")
        if posture not in self.postures:
            raise ValueError(f"unknown posture {posture!r}; one of {', '.join(self.postures)}")
        if posture not in self._cycles:
            self._cycles[posture] = self._simulate(posture)
        if posture != self.posture:
            self.posture, self._at = posture, 0

    def _simulate(self, posture: str) -> list[list[tuple[float, str]]]:
        import dataclasses
        import tempfile

        from uwbposed.devtools.simulate import Segment, simulate
        from uwbposed.uwblog import open_uwblog

        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / f"{posture}.uwblog"
            seed = self.options.seed + self.postures.index(posture)
            simulate([Segment(posture, self.seconds)], path, dataclasses.replace(self.options, seed=seed))
            return cut_cycles([(ln.t, ln.text) for ln in open_uwblog(path).lines()])

    def next_cycle(self) -> list[tuple[float, str]]:
        cycles = self._cycles[self.posture if self.recording is None else ""]
        lines = cycles[self._at % len(cycles)]
        self._at += 1
        self.cycles_written += 1
        return lines

    async def run(self) -> None:
        """Range forever: through node 1's gate, or (no node 1) a cycle every ``CYCLE_S``."""
        from uwbposed.devtools.simulate import CYCLE_S

        self.listener.write(b"Singled Sided Two Way Ranging Listener Example\r\n")
        if self.tof is not None:
            await self.tof.run()
            return
        loop = asyncio.get_running_loop()
        start = loop.time()
        while True:
            await write_cycle(self.listener, self.next_cycle(), start)
            start += CYCLE_S
            await asyncio.sleep(max(0.0, start - loop.time()))

    def close(self) -> None:
        if self.tof is not None:
            self.tof.close()
        else:
            self.listener.unplug()


class Received(NamedTuple):
    t: float  # time.monotonic() when the stand-in handled it
    text: str
    addr: tuple[str, int]
    # Unix time the kernel queued the datagram on the stand-in's socket (SIOCGSTAMPNS, Linux),
    # None elsewhere: the arrival itself, without the stand-in's own wake-up and loop delay.
    t_kernel: float | None = None


SIOCGSTAMPNS = 0x8907  # linux/sockios.h: the receive time of the last datagram read, as a timespec
STAMP_PROBES = 500  # at most this many probe datagrams (1 ms apart) while the kernel turns stamping on


def _kernel_stamp(fd: int) -> float | None:
    """The kernel's receive time of the last datagram read on ``fd`` (unix time), or None."""
    try:
        raw = fcntl.ioctl(fd, SIOCGSTAMPNS, bytes(16))
    except OSError:  # not Linux, or nothing received yet
        return None
    sec, nsec = struct.unpack("qq", raw)
    return float(sec) + float(nsec) * 1e-9


def _enable_stamps(sock: socket.socket) -> None:
    """Turn on the kernel's receive stamps of ``sock`` before it receives anything, and wait
    until they are live.

    The first SIOCGSTAMPNS turns them on for the socket, but when no other socket of the host
    has them on, Linux starts stamping arrivals a moment later (a deferred work item): a datagram
    that comes before gets no stamp, and SIOCGSTAMPNS gives it the time of the call instead. So
    probe datagrams go through the socket until one is stamped at its send, not at its read 1 ms
    later. (SO_TIMESTAMPNS would not do: with it the kernel keeps the stamp for recvmsg's
    ancillary data, which asyncio's transport does not read, and SIOCGSTAMPNS answers ENOENT.)"""
    _kernel_stamp(sock.fileno())
    host, port = sock.getsockname()[:2]
    sock.settimeout(1.0)  # a probe that never comes back ends the probing, it does not hang the start
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe, contextlib.suppress(TimeoutError):
        for _ in range(STAMP_PROBES):
            probe.sendto(b"", ("127.0.0.1" if host == "0.0.0.0" else host, port))
            sent = time.time()  # the datagram is queued on sock by now (loopback delivers in sendto)
            time.sleep(0.001)
            sock.recv(1)
            stamp = _kernel_stamp(sock.fileno())
            if stamp is None or stamp <= sent:  # no stamps here at all, or stamped on arrival
                return


_OK_WORDS = frozenset(
    {"command", "takeoff", "land", "emergency", "stop", "streamon", "streamoff", "speed", "up", "down", "left",
     "right", "forward", "back", "cw", "ccw", "flip", "go", "curve", "wifi", "mon", "moff"}
)


_handed_out: set[int] = set()


def _ephemeral_low() -> int:
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768  # Linux's default


def free_port(udp: bool = False) -> int:
    """A port on 127.0.0.1 that was free a moment ago (for a listener a test must name), never
    handed out before by this process. It lies below the kernel's ephemeral range, so no socket
    bound to port 0 in the meantime (a stand-in's, a Zenoh session's) can take it first."""
    kind = socket.SOCK_DGRAM if udp else socket.SOCK_STREAM
    low = _ephemeral_low()
    rng = random.Random(os.getpid() ^ time.monotonic_ns())
    for _ in range(200 if low > 11000 else 0):
        port = rng.randrange(10000, low)
        if port in _handed_out:
            continue
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
        _handed_out.add(port)
        return port
    with socket.socket(socket.AF_INET, kind) as s:  # no room below the range: any free port
        s.bind(("127.0.0.1", 0))
        found: int = s.getsockname()[1]
        return found


def free_udp_port() -> int:
    """:func:`free_port` for UDP."""
    return free_port(udp=True)


@dataclass
class _Flight:
    flying: bool = False
    took_off_at: float | None = None
    motor_time_s: float = 0.0


class StandInTello(asyncio.DatagramProtocol):
    def __init__(self, *, host: str = "127.0.0.1", port: int = 0, respond: bool = True,
                 answers: dict[str, str | None] | None = None, delay_s: float = 0.0,
                 delays: dict[str, float] | None = None, battery: int = 87,
                 state_port: int | None = None, state_rate_hz: float = 10.0, edu: bool = False,
                 flying_height_cm: int = 80, first_port_only: bool = False,
                 on_datagram: Callable[[Received, str | None], None] | None = None) -> None:
        """``on_datagram(received, answer)``: called for each datagram, with the answer it gets
        (None: none), e.g. to print the conversation (``uwbposed standin tello``).
        ``first_port_only``: answer (and stream state to) only the address and port the first
        datagram came from, as a Tello EDU does; the others are counted in ``ignored``."""
        self.host = host
        self.port = port  # the bound port once started
        self.respond = respond
        self.answers = dict(answers or {})
        self.delay_s = delay_s
        self.delays = dict(delays or {})
        self.battery = battery
        self.state_port = state_port
        self.state_rate_hz = state_rate_hz
        self.edu = edu
        self.flying_height_cm = flying_height_cm
        self.on_datagram = on_datagram
        self.first_port_only = first_port_only
        self.first_peer: tuple[str, int] | None = None
        self.ignored = 0  # datagrams left unanswered: not from the first peer (first_port_only)
        self.send_state = True
        self.received: list[Received] = []
        self._flight = _Flight()
        self._transport: asyncio.DatagramTransport | None = None
        self._fd: int | None = None
        self._state_transport: asyncio.DatagramTransport | None = None
        self._state_to: tuple[str, int] | None = None
        self._tasks: set[asyncio.Task[None]] = set()

    # -- lifecycle ---------------------------------------------------------------------------
    async def start(self) -> StandInTello:
        loop = asyncio.get_running_loop()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((self.host, self.port))
            await asyncio.to_thread(_enable_stamps, sock)  # every datagram from now on carries its own
            sock.setblocking(False)
            self._transport, _ = await loop.create_datagram_endpoint(lambda: self, sock=sock)
        except BaseException:
            sock.close()
            raise
        self.port = self._transport.get_extra_info("sockname")[1]
        self._fd = sock.fileno()
        if self.state_port is not None:
            self._state_transport, _ = await loop.create_datagram_endpoint(
                asyncio.DatagramProtocol, local_addr=(self.host, 0))
            self._spawn(self._stream_state())
        return self

    async def stop(self) -> None:
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        for t in (self._transport, self._state_transport):
            if t is not None:
                t.close()
        self._transport = self._state_transport = None
        self._fd = None

    async def __aenter__(self) -> StandInTello:
        return await self.start()

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    # -- what was received -------------------------------------------------------------------
    @property
    def flying(self) -> bool:
        return self._flight.flying

    def commands(self, word: str | None = None) -> list[str]:
        """Every datagram text received, or those whose first word is ``word``."""
        return [r.text for r in self.received if word is None or r.text.split(" ", 1)[0] == word]

    # -- the drone's side --------------------------------------------------------------------
    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        text = data.decode("utf-8", errors="replace")
        # asyncio's transport hands each datagram over as soon as it has read it, so the last
        # datagram read on the socket is this one.
        stamp = _kernel_stamp(self._fd) if self._fd is not None else None
        received = Received(time.monotonic(), text, (str(addr[0]), int(addr[1])), stamp)
        self.received.append(received)
        if self.first_peer is None:
            self.first_peer = received.addr
        if self.first_port_only and received.addr != self.first_peer:
            self.ignored += 1
            if self.on_datagram is not None:
                self.on_datagram(received, None)
            return
        word = text.split(" ", 1)[0]
        if word == "command" and self.state_port is not None:
            self._state_to = (str(addr[0]), self.state_port)
        answer = self._answer(word, text) if self.respond else None
        if self.on_datagram is not None:
            self.on_datagram(received, answer)
        if answer is None:
            return
        delay = self.delays.get(word, self.delay_s)
        if delay > 0:
            self._spawn(self._answer_later(answer, addr, word, delay))
        else:
            self._reply(answer, addr, word)

    def _answer(self, word: str, text: str) -> str | None:
        if word in self.answers:
            return self.answers[word]
        if word == "rc":
            return None  # the SDK: rc gets no answer
        if word == "flip" and not self._flight.flying:
            return "error Not flying"  # a flip is for the air
        if word in _OK_WORDS:
            return "ok"
        reads = {"battery?": str(self.battery), "speed?": "100.0", "time?": f"{int(self._motor_time())}s",
                 "height?": f"{self._height() // 10}dm", "sdk?": "20" if self.edu else "unknown command: sdk?",
                 "sn?": "0TQZSTANDIN01", "wifi?": "90", "temp?": "60~62C"}
        return reads.get(word, f"unknown command: {text}")

    def _reply(self, answer: str, addr: tuple[str | Any, int], word: str) -> None:
        if self._transport is None:
            return
        if answer.lower() == "ok":
            if word == "takeoff":
                self._flight.flying, self._flight.took_off_at = True, time.monotonic()
            elif word in ("land", "emergency"):
                self._flight.motor_time_s = self._motor_time()
                self._flight.flying, self._flight.took_off_at = False, None
        self._transport.sendto(answer.encode(), addr)

    async def _answer_later(self, answer: str, addr: tuple[str | Any, int], word: str, delay: float) -> None:
        await asyncio.sleep(delay)
        self._reply(answer, addr, word)

    def _motor_time(self) -> float:
        f = self._flight
        return f.motor_time_s + (time.monotonic() - f.took_off_at if f.took_off_at is not None else 0.0)

    def _height(self) -> int:
        return self.flying_height_cm if self._flight.flying else 0

    def state_text(self) -> str:
        """One state datagram as the drone sends it."""
        h = self._height()
        tof = h + 10 if self._flight.flying else 10
        text = (f"pitch:0;roll:0;yaw:0;vgx:0;vgy:0;vgz:0;templ:60;temph:62;tof:{tof};h:{h};bat:{self.battery};"
                f"baro:{120.5 + h / 100:.2f};time:{int(self._motor_time())};agx:0.00;agy:0.00;agz:-1000.00;\r\n")
        if self.edu:
            text = "mid:-1;x:0;y:0;z:0;mpry:0,0,0;" + text
        return text

    async def _stream_state(self) -> None:
        period = 1.0 / self.state_rate_hz
        while True:
            await asyncio.sleep(period)
            if self.send_state and self._state_to is not None and self._state_transport is not None:
                with contextlib.suppress(OSError):
                    self._state_transport.sendto(self.state_text().encode(), self._state_to)

    def _spawn(self, coro: Any) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)


class StandInZenohPeer:
    """A listening Zenoh peer (scouting off) that records every sample arriving on ``keys`` (key
    expressions; ``**`` is everything): what zenoh-bridge-ros2dds is to the ``turtlebot4``
    backend, and a subscriber of the ``zenoh`` posture stream. Robots connect to ``endpoint``.

    ``received[key]``: the payloads that came on each concrete key, in order; ``on_sample(key,
    payload)`` is called for each, on the event loop. ``lease_ms``: the lease it announces (how
    soon a robot finds it silent after it vanished). ``answers={key: answer}``: a queryable on
    each key (a ROS service or action part, as the bridge serves one), answering a query's
    payload with ``answer(payload)`` (None: no reply yet, the query held open until the peer
    closes, as the bridge holds one until the robot answers), on a Zenoh thread; ``queries[key]``:
    the payloads asked."""

    def __init__(self, endpoint: str, keys: Sequence[str] = ("**",), lease_ms: int | None = None,
                 on_sample: Callable[[str, bytes], None] | None = None,
                 answers: Mapping[str, Callable[[bytes], bytes | None]] | None = None) -> None:
        self.endpoint = endpoint
        self.keys = list(keys)
        self.lease_ms = lease_ms
        self.on_sample = on_sample
        self.answers = dict(answers or {})
        self.queries: defaultdict[str, list[bytes]] = defaultdict(list)
        self._unanswered: list[Any] = []
        self.received: defaultdict[str, list[bytes]] = defaultdict(list)
        self.arrived = asyncio.Event()  # set at each sample; clear it to wait for the next
        self._session: Any = None
        self._subs: list[Any] = []

    async def open(self) -> StandInZenohPeer:
        import zenoh

        loop = asyncio.get_running_loop()

        def on_sample(sample: Any) -> None:  # a Zenoh thread: hand it to the loop
            loop.call_soon_threadsafe(self._got, str(sample.key_expr), bytes(sample.payload.to_bytes()))

        def on_query(key: str, answer: Callable[[bytes], bytes | None]) -> Callable[[Any], None]:
            def reply(query: Any) -> None:  # a Zenoh thread
                payload = bytes(query.payload.to_bytes()) if query.payload is not None else b""
                self.queries[key].append(payload)
                if (data := answer(payload)) is not None:
                    query.reply(query.key_expr, data)
                else:
                    self._unanswered.append(query)  # held open: the asker waits, as on a goal under way
            return reply

        def open_blocking() -> None:
            cfg = zenoh.Config()
            cfg.insert_json5("mode", '"peer"')
            cfg.insert_json5("scouting/multicast/enabled", "false")
            cfg.insert_json5("listen/endpoints", json.dumps([self.endpoint]))
            if self.lease_ms:
                cfg.insert_json5("transport/link/tx/lease", str(self.lease_ms))
            self._session = zenoh.open(cfg)
            self._subs = [self._session.declare_subscriber(k, on_sample) for k in self.keys]
            self._subs += [self._session.declare_queryable(k, on_query(k, answer))
                           for k, answer in self.answers.items()]

        await asyncio.to_thread(open_blocking)
        return self

    def _got(self, key: str, payload: bytes) -> None:
        if self._session is not None:
            self.received[key].append(payload)
            self.arrived.set()
            if self.on_sample is not None:
                self.on_sample(key, payload)

    async def close(self) -> None:
        session, subs = self._session, self._subs
        self._session, self._subs = None, []
        self._unanswered.clear()

        def close_blocking() -> None:
            for sub in subs:
                sub.undeclare()
            session.close()

        if session is not None:
            await asyncio.to_thread(close_blocking)

    async def __aenter__(self) -> StandInZenohPeer:
        return await self.open()

    async def __aexit__(self, *exc: object) -> None:
        await self.close()


TWIST_CDR_BYTES = 52  # a Twist: the 4-byte encapsulation header and six float64; TwistStamped is longer


def describe_sample(payload: bytes) -> str:
    """What a robot sent, in one line: a posture stream message, a ``cmd_vel`` Twist or
    TwistStamped (CDR), else its size."""
    from uwbposed.robots.turtlebot4 import decode_twist

    with contextlib.suppress(ValueError):
        m = json.loads(payload)
        if isinstance(m, dict) and "posture" in m:
            return (f"posture {m['posture'] or '(unsure)'}  confidence {m.get('confidence')}  "
                    f"wearer {m.get('wearer')}  t {m.get('t')}")
    message = "Twist" if len(payload) == TWIST_CDR_BYTES else "TwistStamped"
    try:
        msg = decode_twist(message, payload)
    except Exception:  # noqa: BLE001 - rosbags raises several types on bytes that are not this message
        return f"{len(payload)} bytes (neither a posture message nor a Twist)"
    twist = msg.twist if message == "TwistStamped" else msg
    text = f"{message} linear.x={twist.linear.x:.2f} angular.z={twist.angular.z:.2f}"
    if message == "TwistStamped":
        text += f"  stamp {msg.header.stamp.sec}.{msg.header.stamp.nanosec:09d} frame_id {msg.header.frame_id!r}"
    return text
