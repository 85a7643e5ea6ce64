"""The Tello backend: the Ryze/DJI Tello SDK (1.3 / 2.0) over a plain asyncio datagram endpoint.

Protocol facts (the Tello SDK 2.0 user guide, docs/tello.md): UTF-8 text datagrams to the
drone's UDP 8889; it answers to the sender's source port. A Tello EDU keeps answering only the
port it first heard from (a second run from a new port hangs on its first ``command``:
djitellopy binds 8889 for that reason, ``djitellopy/tello.py``), so ours is ``local_port``
(8889), bound again on every reconnect; with ``local_port: 0`` the first ephemeral port the
kernel gave is kept likewise. ``command`` enters SDK mode.
``takeoff``/``land`` answer ``ok`` (or an error text) only when the manoeuvre ends; ``rc a b c d``
is a setpoint streamed at ``rate_hz``, sent without waiting for an answer (most drones give none,
but the SDK 2.0 table lists ``ok``/``error`` for it, and some firmwares and emulators answer it).
Without any command for 15 s the drone
lands by itself; the runner streams the safe setpoint (``rc 0 0 0 0``) even after ONCE actions,
so something is sent every 1/rate_hz s. The state stream (``key:value;`` pairs, about 10 Hz) goes
to the host's UDP 8890.

Why not djitellopy: it binds the global ports 8889 and 8890 in threads, blocks for up to 7 s per
command (20 s for takeoff) and retries by re-sending takeoff, and can take a late ``ok`` as the
answer to the next command; it also cannot talk to a stand-in drone on the same host.

Answers carry no id, so we keep one command outstanding at a time, drop whatever arrives while
none is (a stale or unsolicited answer), and treat a missing answer as a lost link: the runner
then closes this socket and reconnects (on the same port, see above), and datagrams already
waiting there are dropped before each command is sent. An ``rc``'s answer could still be taken
for a manoeuvre's (an emulator answered ``rc`` within 1 ms and ``takeoff`` after 500 ms), so
before a manoeuvre (``takeoff``, ``land``, ``flip``) the rc stream pauses ``rc_drain_s`` after its
last setpoint, and answers arriving meanwhile are dropped; and once the state stream runs, a
``takeoff``/``land`` is believed only when the drone's height shows it (up to
``FLYING_MIN_HEIGHT_CM`` after takeoff, down to 0 after land), within the manoeuvre's own timeout.
An answer is ``ok`` when it contains ``ok`` in any case (djitellopy's rule).

Beyond the nine postures' actions: ``yaw_left``/``yaw_right`` (rc yaw, ``speed_yaw``), the
flips ``flip_left``/``flip_right``/``flip_forward``/``flip_back`` (SDK ``flip l|r|f|b``, only
in the air; a flip is a manoeuvre, sent once), and ``emergency`` (the motors stop at once, in the
air too): never mapped by default, sent only once its posture was held ``confirm_s.emergency``
(1.5 s at least) after the debouncer's own hold, and never a fail-safe. It is sent at once, with
no rc pause and no wait for an answer (the EDU may give none; djitellopy's ``emergency()`` uses
``send_command_without_return``), and its silence is not a lost link.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import socket
import time
from collections.abc import Callable
from typing import Any, ClassVar, Literal

import structlog
from pydantic import Field, model_validator

from uwbposed.robots.base import ActionKind, Robot, RobotConfig, RobotError
from uwbposed.types import Posture

log = structlog.get_logger("uwbposed.tello")

FLYING_MIN_HEIGHT_CM = 20  # the state stream's h above this: the drone is in the air
GROUND_CONFIRM_S = 2.0  # h <= 0 this long (and no takeoff/land outstanding): the drone is down
STATE_CONFIRM_GRACE_S = 1.0  # past the manoeuvre's timeout, for the state stream to show its end
STATE_FRESH_S = 1.0  # a state datagram younger than this tells the drone's height now
STALE_ANSWER_LOG_LIMIT = 20  # stale answers are logged one by one up to this many

FlightState = Literal["landed", "flying", "unknown"]
FLIPS = {"left": "l", "right": "r", "forward": "f", "back": "b"}  # action flip_<way> -> SDK `flip <x>`
EMERGENCY_CONFIRM_S = 1.5  # emergency's least confirmation hold (s): the motors stop in the air
TELLO_LOCAL_PORT = 8889  # our command port by default, as djitellopy binds it


class TelloConfig(RobotConfig):
    type: Literal["tello"] = "tello"
    host: str = Field("192.168.10.1", min_length=1, description="the drone's address")
    port: int = Field(8889, gt=0, lt=65536, description="the drone's command port")
    local_port: int = Field(
        TELLO_LOCAL_PORT, ge=0, lt=65536,
        description="our command port, kept across reconnects (a Tello EDU answers only the first port it "
                    "heard from); 0: an ephemeral one, then kept; two tellos on one host need two ports")
    state_port: int | None = Field(8890, ge=0, lt=65536, description="listen for the state stream here (null: off)")
    state_timeout_s: float | None = Field(
        3.0, gt=0.0, le=60.0,
        description="the state stream, once seen, silent this long: the link is lost (null: no check)")
    speed: int = Field(40, ge=0, le=100, description="rc setpoint magnitude for moves, % of full")
    speed_lr: int | None = Field(None, ge=0, le=100, description="left/right speed (default: speed)")
    speed_fb: int | None = Field(None, ge=0, le=100, description="forward/backward speed (default: speed)")
    speed_ud: int | None = Field(None, ge=0, le=100, description="up/down speed (default: speed)")
    speed_yaw: int | None = Field(None, ge=0, le=100, description="yaw speed (default: speed)")
    answer_timeout_s: float = Field(3.0, gt=0.0, le=60.0, description="wait this long for the answer to `command` (s)")
    rc_drain_s: float = Field(
        0.3, ge=0.0, le=5.0,
        description="before takeoff/land, no rc for this long: rc answers still in flight are dropped (s)")
    takeoff_timeout_s: float = Field(20.0, gt=0.0, le=60.0, description="wait this long for takeoff's answer (s)")
    land_timeout_s: float = Field(15.0, gt=0.0, le=60.0, description="wait this long for land's answer (s)")
    flip_timeout_s: float | None = Field(
        None, gt=0.0, le=60.0, description="wait this long for a flip's answer (s; default: land_timeout_s)")
    # The runner bounds every perform() by command_timeout_s: it must outlast a takeoff.
    command_timeout_s: float = Field(25.0, gt=0.0, le=120.0, description="the runner's bound on one command (s)")
    # A drone left hovering on a dead posture source should come down rather than hover until
    # its battery is flat.
    stall_action: str | None = Field("land", description="action after stall_action_after_s of stall")

    @model_validator(mode="after")
    def _timeouts_fit(self) -> TelloConfig:
        # A manoeuvre: the rc drain, its answer, then the state stream showing it.
        longest = (self.rc_drain_s + max(self.takeoff_timeout_s, self.land_timeout_s, self.flip_timeout_s or 0.0)
                   + STATE_CONFIRM_GRACE_S)
        longest = max(longest, self.answer_timeout_s)
        if self.command_timeout_s <= longest:
            raise ValueError(
                f"command_timeout_s ({self.command_timeout_s:g}) must exceed rc_drain_s + the longest of "
                f"takeoff_timeout_s, land_timeout_s and flip_timeout_s + {STATE_CONFIRM_GRACE_S:g} s to see it in "
                "the state stream, "
                f"and answer_timeout_s ({longest:g} s in all): the runner would cut the wait short"
            )
        return self

    def axis_speed(self, axis: Literal["lr", "fb", "ud", "yaw"]) -> int:
        value: int | None = getattr(self, f"speed_{axis}")
        return self.speed if value is None else value


def rc_command(lr: int = 0, fb: int = 0, ud: int = 0, yaw: int = 0) -> str:
    """``rc a b c d``; each value clamped to the SDK's −100…100."""
    vals = (max(-100, min(100, int(v))) for v in (lr, fb, ud, yaw))
    return "rc " + " ".join(str(v) for v in vals)


def is_ok(answer: str) -> bool:
    """The drone's success answer, however it writes it (``ok``, ``OK``, ``ok\r\n``): any answer
    containing ``ok`` in any case, as djitellopy takes it."""
    return "ok" in answer.lower()


def parse_state(text: str) -> dict[str, Any]:
    """One state datagram (SDK 1.3 or 2.0 EDU) as {key: int | float | str}.

    ``mpry:%d,%d,%d`` (EDU) stays a string; pieces without a ``:`` are ignored.
    """
    out: dict[str, Any] = {}
    for part in text.strip().split(";"):
        key, sep, value = part.partition(":")
        key = key.strip()
        if not sep or not key:
            continue
        value = value.strip()
        number: Any = value
        try:
            number = int(value)
        except ValueError:
            with contextlib.suppress(ValueError):
                number = float(value)
        out[key] = number
    return out


class _Endpoint(asyncio.DatagramProtocol):
    """Hands every datagram (and socket error) to its owner."""

    def __init__(self, on_datagram: Any, on_error: Any = None) -> None:
        self._on_datagram = on_datagram
        self._on_error = on_error

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        self._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        if self._on_error is not None:
            self._on_error(exc)


class TelloRobot(Robot):
    Config = TelloConfig
    config: TelloConfig
    ACTIONS: ClassVar[dict[str, ActionKind]] = {
        "hover": ActionKind.STREAM,
        "up": ActionKind.STREAM,
        "down": ActionKind.STREAM,
        "left": ActionKind.STREAM,
        "right": ActionKind.STREAM,
        "forward": ActionKind.STREAM,
        "backward": ActionKind.STREAM,
        "yaw_left": ActionKind.STREAM,
        "yaw_right": ActionKind.STREAM,
        "takeoff": ActionKind.ONCE,
        "land": ActionKind.ONCE,
        **{f"flip_{way}": ActionKind.ONCE for way in FLIPS},
        "emergency": ActionKind.ONCE,  # stops the motors in the air; never mapped by default
    }
    CONFIRM_S: ClassVar[dict[str, float]] = {"emergency": EMERGENCY_CONFIRM_S}
    DEFAULT_MAPPING: ClassVar[dict[str, str]] = {
        "standby": "hover",
        "takeoff": "takeoff",
        "land": "land",
        "up": "up",
        "down": "down",
        "left": "left",
        "right": "right",
        "forward": "forward",
        "backward": "backward",
    }
    SAFE_ACTION = "hover"
    LAND_ACTION = "land"
    REAL_RATE = True

    def __init__(self, config: RobotConfig, emit: Callable[[str], None]) -> None:
        if not isinstance(config, TelloConfig):
            raise TypeError(f"TelloRobot needs a TelloConfig, not {type(config).__name__}")
        super().__init__(config, emit)
        self._rc = self._rc_table()
        self._transport: asyncio.DatagramTransport | None = None
        self._state_transport: asyncio.DatagramTransport | None = None
        self._peer_ip: str | None = None
        self._waiter: asyncio.Future[str] | None = None
        self._outstanding: str | None = None
        self._sent = False  # the outstanding command left our socket
        self._lock = asyncio.Lock()
        self._link_error: OSError | None = None
        self._log = log.bind(robot=config.name)
        # Survive reconnects: the drone's flight does not end when our socket does.
        self.flight: FlightState = "landed"
        # Whether "landed" was seen (an answer to our own land or takeoff, or the state stream)
        # rather than assumed at start: only a seen "landed" may skip a land.
        self._landed_seen = False
        self.state: dict[str, Any] = {}
        self.state_at: float | None = None  # monotonic time of the last state datagram
        self.state_packets = 0
        self.state_error: str | None = None
        self.last_answer: str | None = None
        self.stale_answers = 0
        self._ground_since: float | None = None
        self._state_since_connect = False
        self._last_rc_at = float("-inf")  # loop time of the last rc sent
        self._state_seen = asyncio.Event()  # set by each state datagram (a manoeuvre's confirmation waits on it)
        self.local_port: int | None = None  # the command port bound first: bound again on each reconnect

    def _rc_table(self) -> dict[str, str]:
        c = self.config
        lr, fb, ud, yaw = c.axis_speed("lr"), c.axis_speed("fb"), c.axis_speed("ud"), c.axis_speed("yaw")
        return {
            "hover": rc_command(),
            "up": rc_command(ud=ud),
            "down": rc_command(ud=-ud),
            "left": rc_command(lr=-lr),
            "right": rc_command(lr=lr),
            "forward": rc_command(fb=fb),
            "backward": rc_command(fb=-fb),
            "yaw_left": rc_command(yaw=-yaw),
            "yaw_right": rc_command(yaw=yaw),
        }

    # -- link --------------------------------------------------------------------------------
    async def connect(self) -> None:
        c = self.config
        loop = asyncio.get_running_loop()
        self._link_error = None
        self._state_since_connect = False
        sock = self._bind_command_port()
        try:
            sock.connect((c.host, c.port))  # connected: ICMP errors come back to error_received
            transport, _ = await loop.create_datagram_endpoint(
                lambda: _Endpoint(self._on_answer, self._on_link_error), sock=sock)
        except BaseException:
            sock.close()
            raise
        self._transport = transport
        self._peer_ip = transport.get_extra_info("peername")[0]
        if c.state_port is not None and self._state_transport is None:
            await self._open_state_listener()
        answer = await self._request("command", c.answer_timeout_s)
        if not is_ok(answer):
            raise ConnectionError(f"the drone answered {answer!r} to 'command' (SDK mode refused)")

    def _bind_command_port(self) -> socket.socket:
        """Our command socket, on the port bound first (``local_port``, or the ephemeral one the
        kernel gave at the first connect): the drone answers only there. No SO_REUSEADDR: a UDP
        port is free again as soon as its socket closes, and with it a second process could bind
        the same port and silently share the drone's answers."""
        c = self.config
        port = self.local_port if self.local_port is not None else c.local_port
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            sock.bind(("0.0.0.0", port))
        except OSError as e:
            sock.close()
            if e.errno != errno.EADDRINUSE:
                raise
            if c.local_port == 0 and port != 0:
                # Ours was ephemeral and someone took it meanwhile: a new one is all we can do.
                self._log.warning("tello_port_changed", was=port)
                self.local_port = None
                return self._bind_command_port()
            raise ConnectionError(
                f"UDP port {port} (local_port) is taken: another program, a stand-in drone or another tello "
                "robot holds it; give each tello its own local_port (0: any)") from None
        self.local_port = sock.getsockname()[1]
        return sock

    async def _open_state_listener(self) -> None:
        assert self.config.state_port is not None
        loop = asyncio.get_running_loop()
        try:
            self._state_transport, _ = await loop.create_datagram_endpoint(
                lambda: _Endpoint(self._on_state), local_addr=("0.0.0.0", self.config.state_port)
            )
            self.state_error = None
        except OSError as e:
            # The state stream is a nice-to-have: fly without it rather than not at all.
            self.state_error = f"cannot listen on UDP {self.config.state_port}: {e.strerror or e}"
            self._log.warning("tello_state_unavailable", error=self.state_error)

    async def close(self) -> None:
        for t in (self._transport, self._state_transport):
            if t is not None:
                t.close()
        self._transport = self._state_transport = None
        if self._waiter is not None and not self._waiter.done():
            self._waiter.cancel()
        # A transport closes its socket on the loop's next turn: let it, so a reconnect at once
        # can bind the same port again.
        await asyncio.sleep(0)

    def _check_state_stream(self) -> None:
        """rc gets no answer, so a drone gone from the Wi-Fi shows only as its state stream
        stopping: then report the link as lost, and the runner reconnects (``command``)."""
        timeout = self.config.state_timeout_s
        if timeout is None or not self._state_since_connect or self.state_at is None:
            return
        silent = time.monotonic() - self.state_at
        if silent > timeout:
            raise ConnectionError(f"no state from the drone for {silent:.1f} s")

    def _on_link_error(self, exc: Exception) -> None:
        # ICMP port/host unreachable arrives here; the next perform reports the link as lost.
        if isinstance(exc, OSError):
            self._link_error = exc
            if self._waiter is not None and not self._waiter.done():
                self._waiter.set_exception(ConnectionError(f"{self._outstanding!r}: {exc}"))

    # -- sending -----------------------------------------------------------------------------
    def _send(self, text: str) -> None:
        if self._transport is None or self._transport.is_closing():
            raise ConnectionError("not connected to the drone")
        if self._link_error is not None:
            err, self._link_error = self._link_error, None
            raise ConnectionError(f"link to {self.config.host}:{self.config.port} lost: {err}")
        self._transport.sendto(text.encode())
        self.emit(text)

    async def _request(self, command: str, timeout_s: float) -> str:
        """Send a command that is answered and wait for its answer (one outstanding at a time)."""
        async with self._lock:
            # Let datagrams already waiting on the socket arrive now, so they are counted as
            # stale instead of being taken as the answer to this command. One turn of the loop
            # polls the socket, the next runs its read callback.
            for _ in range(2):
                await asyncio.sleep(0)
            loop = asyncio.get_running_loop()
            self._waiter = loop.create_future()
            self._outstanding = command
            self._sent = False
            try:
                self._send(command)
                self._sent = True
                async with asyncio.timeout(timeout_s):
                    answer = await self._waiter
            except TimeoutError:
                raise TimeoutError(f"no answer to {command!r} within {timeout_s:g} s") from None
            finally:
                self._waiter = None
                self._outstanding = None
            self.last_answer = answer
            return answer

    def _on_answer(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        text = data.decode("utf-8", errors="replace").strip().strip("\x00")
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(text)
            return
        self.stale_answers += 1
        # Answers nobody waits for: late ones after a timeout, or the drone's own complaints
        # (e.g. an error answered to an rc setpoint). Logged, never taken for a later command.
        if self.stale_answers <= STALE_ANSWER_LOG_LIMIT:
            report = self._log.debug if is_ok(text) else self._log.warning
            report("tello_unsolicited_answer", answer=text)

    # -- actions -----------------------------------------------------------------------------
    async def perform(self, action: str, posture: Posture | None, repeat: bool) -> None:
        self._check_state_stream()
        if action in self._rc:
            # Not awaited: an answer to it, if the drone gives one, is dropped as stale.
            self._send(self._rc[action])
            self._last_rc_at = asyncio.get_running_loop().time()
            return
        if action == "takeoff":
            if self.flight != "landed":
                self._log.info("tello_takeoff_skipped", flight=self.flight)
                return
            await self._manoeuvre("takeoff", self.config.takeoff_timeout_s, after_ok="flying")
        elif action == "land":
            # Land is the safe manoeuvre: skip it only when the drone's own fresh state says it
            # is on the ground. Our belief alone (after a restart, with no state stream) is not
            # enough: a landed drone just refuses the land, which is logged.
            if self.flight == "landed" and (self._landed_seen or self._on_ground_per_state()):
                self._log.info("tello_land_skipped", flight=self.flight)
                return
            await self._manoeuvre("land", self.config.land_timeout_s, after_ok="landed")
        elif action.startswith("flip_") and action[5:] in FLIPS:
            if self.flight == "landed":
                self._log.info("tello_flip_skipped", flight=self.flight)  # the drone flips in the air only
                return
            c = self.config
            await self._manoeuvre(f"flip {FLIPS[action[5:]]}", c.flip_timeout_s or c.land_timeout_s, after_ok="flying")
        elif action == "emergency":
            self._emergency()
        else:
            raise RobotError(f"unknown tello action {action!r}")

    def _emergency(self) -> None:
        """``emergency``: sent at once, with no rc pause, never awaited; an answer, if one comes,
        is dropped as stale. The motors are off: the drone is on the ground."""
        self._send("emergency")
        self._set_flight("landed", "emergency sent")

    async def _manoeuvre(self, command: str, timeout_s: float, after_ok: FlightState) -> None:
        """Send a manoeuvre (takeoff, land, a flip) once, wait for its answer and
        (takeoff/land, with a live state stream) for the height to show it; never re-sent here."""
        loop = asyncio.get_running_loop()
        # No rc for rc_drain_s before it: an answer to an rc still in flight arrives meanwhile,
        # with nothing outstanding, and is dropped, rather than taken for this command's.
        drain = self._last_rc_at + self.config.rc_drain_s - loop.time()
        if drain > 0:
            await asyncio.sleep(drain)
        sent_at = loop.time()
        try:
            answer = await self._request(command, timeout_s)
        except BaseException:
            # Sent but no answer (or cancelled): we cannot know whether the drone moved.
            # "unknown" blocks another takeoff and still allows land, until an answer or the
            # state stream tells us more.
            if self._sent:
                self._set_flight("unknown", f"{command}: no answer")
            raise
        if not is_ok(answer):
            if command == "takeoff" and self.flight == "landed":
                self._landed_seen = True  # a refused takeoff: it is still on the ground
            raise RobotError(f"the drone answered {answer!r} to {command!r}")
        if command in ("takeoff", "land"):
            try:
                await self._confirm(command, sent_at + timeout_s + STATE_CONFIRM_GRACE_S)
            except BaseException:
                self._set_flight("unknown", f"{command}: ok, not borne out by the height")
                raise
        self._set_flight(after_ok, f"{command}: ok")

    async def _confirm(self, command: str, deadline: float) -> None:
        """Wait until the state stream shows the manoeuvre done (takeoff: h up to
        FLYING_MIN_HEIGHT_CM; land: h down to 0), by ``deadline`` (loop time); RobotError if it
        does not. An ``ok`` that came too soon (an rc's) is then seen for what it is. Without a
        live state stream the answer is all there is, and is believed."""
        if not self._state_live():
            return
        loop = asyncio.get_running_loop()
        while not self._height_shows(command):
            left = deadline - loop.time()
            if left <= 0:
                raise RobotError(f"the drone answered ok to {command!r} but its height is "
                                 f"{self.state.get('h')} cm (state stream)")
            self._state_seen.clear()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(left):
                    await self._state_seen.wait()

    def _height_shows(self, command: str) -> bool:
        h = self.state.get("h")
        if not isinstance(h, int | float) or not self._state_live():
            return False
        return h >= FLYING_MIN_HEIGHT_CM if command == "takeoff" else h <= 0

    def _state_live(self) -> bool:
        """Whether the state stream runs now (seen since the connect, fresh)."""
        return (self.config.state_port is not None and self._state_since_connect and self.state_at is not None
                and time.monotonic() - self.state_at < STATE_FRESH_S)

    def _set_flight(self, flight: FlightState, why: str) -> None:
        self._landed_seen = flight == "landed" and not why.startswith("assumed")
        if flight != self.flight:
            self._log.info("tello_flight", flight=flight, was=self.flight, why=why)
            self.flight = flight

    # -- state stream ------------------------------------------------------------------------
    def _on_state(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        if self._peer_ip is not None and addr[0] != self._peer_ip:
            return  # another sender on our state port: not our drone
        state = parse_state(data.decode("ascii", errors="replace"))
        if not state:
            return
        now = time.monotonic()
        self.state, self.state_at = state, now
        self.state_packets += 1
        self._state_since_connect = True
        self._state_seen.set()
        h = state.get("h")
        if isinstance(h, int | float) and self._outstanding not in ("takeoff", "land"):
            self._flight_from_height(float(h), now)

    def _on_ground_per_state(self) -> bool:
        h = self.state.get("h") if self.state else None
        fresh = self.state_at is not None and time.monotonic() - self.state_at < STATE_FRESH_S
        return fresh and isinstance(h, int | float) and h <= 0

    def _flight_from_height(self, h: float, now: float) -> None:
        if h >= FLYING_MIN_HEIGHT_CM:
            self._ground_since = None
            self._set_flight("flying", f"state stream h={h:g} cm")
        elif h <= 0:
            if self._ground_since is None:
                self._ground_since = now
            elif now - self._ground_since >= GROUND_CONFIRM_S:
                self._set_flight("landed", f"state stream h={h:g} cm for {GROUND_CONFIRM_S:g} s")
        else:
            self._ground_since = None

    def status(self) -> dict[str, Any]:
        s = self.state
        out: dict[str, Any] = {
            "flight": self.flight,
            "last_answer": self.last_answer,
            "stale_answers": self.stale_answers,
        }
        if self.config.state_port is None:
            out["state"] = "disabled"
            return out
        out |= {
            "battery": s.get("bat"),
            "height_cm": s.get("h"),
            "tof_cm": s.get("tof"),
            "motor_time_s": s.get("time"),
            "state_age_s": round(time.monotonic() - self.state_at, 3) if self.state_at is not None else None,
            "state_packets": self.state_packets,
        }
        if self.state_error:
            out["state_error"] = self.state_error
        return out
