"""The turtlebot4 backend against real Zenoh sessions on 127.0.0.1 (scouting off).

The test's :class:`Bus` plays the zenoh-bridge-ros2dds end: a Zenoh peer listening on a free
port that records what arrives on its keys; the backend connects to it as a client.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import threading
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import pytest
from structlog.testing import capture_logs

from uwbposed.clock import WallClock
from uwbposed.config import ConfigError, parse_config
from uwbposed.devtools.simulate import truth_from_header
from uwbposed.devtools.standins import StandInZenohPeer, free_port
from uwbposed.model import PostureModel
from uwbposed.robots.runner import PostureMailbox, RobotRunner
from uwbposed.robots.turtlebot4 import MAX_ANGULAR_RAD_S, MAX_LINEAR_M_S, TurtleBot4Robot, decode_twist
from uwbposed.service import Service
from uwbposed.types import Posture
from uwbposed.uwblog import open_uwblog

CMD_VEL = "robot1/cmd_vel"
POSTURE_KEY = "uwbposed/sim/posture"  # the zenoh robot of wearer "sim"
FAST_RECONNECT = {"reconnect_min_s": 0.05, "reconnect_max_s": 0.2, "connect_timeout_s": 0.2}


class Bus(StandInZenohPeer):
    """The stand-in peer (``uwbposed standin turtlebot4``) on a free port of 127.0.0.1, with the
    waits these tests need."""

    def __init__(self, port: int, keys: list[str], lease_ms: int | None = None) -> None:
        super().__init__(f"tcp/127.0.0.1:{port}", keys, lease_ms)

    async def wait_for(self, done: Callable[[], bool], within_s: float = 15.0) -> None:
        async with asyncio.timeout(within_s):
            while not done():
                self.arrived.clear()
                await self.arrived.wait()

    async def settle(self, done: Callable[[], bool], quiet_s: float = 1.0) -> None:
        """Wait until ``done()``, or until nothing more arrives for ``quiet_s``."""
        while not done():
            self.arrived.clear()
            try:
                await asyncio.wait_for(self.arrived.wait(), quiet_s)
            except TimeoutError:
                return

    def twists(self, message: str = "Twist", key: str = CMD_VEL) -> list[tuple[float, float]]:
        out = []
        for payload in self.received[key]:
            m = decode_twist(message, payload)
            twist = m.twist if message == "TwistStamped" else m
            out.append((twist.linear.x, twist.angular.z))
        return out


@contextlib.asynccontextmanager
async def bus(port: int | None = None, keys: tuple[str, ...] = (CMD_VEL,),
              lease_ms: int | None = None) -> AsyncIterator[Bus]:
    b = Bus(port or free_port(), list(keys), lease_ms)
    await b.open()
    try:
        yield b
    finally:
        await b.close()


async def eventually(done: Callable[[], bool], within_s: float = 15.0) -> None:
    """Poll a runner's state (it has no event to wait on) until ``done()``. The bound is generous
    for a loaded CI machine; it measures nothing."""
    for _ in range(int(within_s / 0.01)):
        if done():
            return
        await asyncio.sleep(0.01)
    raise AssertionError(f"not within {within_s} s")


def tb4_config(endpoint: str, **extra: Any) -> dict[str, Any]:
    return {"name": "tb4", "type": "turtlebot4", "connect": [endpoint], "namespace": "robot1", **extra}


def make_robot(cfg: dict[str, Any], emitted: list[str] | None = None) -> TurtleBot4Robot:
    config = parse_config({"source": {"serial": {"port": "/dev/null"}}, "robots": [cfg]})
    _, rcfg = config.robots[0]
    sink = emitted if emitted is not None else []
    return TurtleBot4Robot(rcfg, sink.append)  # type: ignore[arg-type]


@pytest.mark.parametrize("message", ["Twist", "TwistStamped"])
async def test_cmd_vel_decodes_to_the_expected_twist(message: str) -> None:
    emitted: list[str] = []
    async with bus() as b:
        robot = make_robot(tb4_config(b.endpoint, message=message, frame_id="base_link"), emitted)
        await robot.connect()
        for action in ("forward", "backward", "turn_left", "turn_right", "stop"):
            await robot.perform(action, None, repeat=False)
        await b.wait_for(lambda: len(b.received[CMD_VEL]) >= 6)
        assert robot.status()["sent"] == 6
        # What Zenoh knows of the bridge's subscriber and transport it learns on its own threads.
        await eventually(lambda: robot.status()["subscribed"] is True and len(robot.status()["peers"]) == 1)
        await robot.close()
        assert robot.link.session is None
    v, w = 0.2, 0.5  # the defaults
    # connect() sends a zero twist first.
    assert b.twists(message) == [(0.0, 0.0), (v, 0.0), (-v, 0.0), (0.0, w), (0.0, -w), (0.0, 0.0)]
    assert emitted[1] == "robot1/cmd_vel linear.x=0.20 angular.z=0.00"
    assert emitted[3] == "robot1/cmd_vel linear.x=0.00 angular.z=0.50"
    if message == "TwistStamped":
        m = decode_twist(message, b.received[CMD_VEL][0])
        assert m.header.frame_id == "base_link"
        assert abs(m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 - time.time()) < 60
        # 4 encapsulation + 8 stamp + 4 length + "base_link\0" + 2 pad to 8 + 6 float64 = 76
        # (68 with an empty frame_id).
        assert len(b.received[CMD_VEL][0]) == 76
    else:
        assert {len(p) for p in b.received[CMD_VEL]} == {52}
        assert b.received[CMD_VEL][0][:4] == b"\x00\x01\x00\x00"  # CDR little-endian header


async def test_speeds_are_configurable_and_empty_namespace_is_plain_cmd_vel() -> None:
    async with bus(keys=("cmd_vel",)) as b:
        robot = make_robot({**tb4_config(b.endpoint, linear_speed=0.46, angular_speed=1.9), "namespace": ""})
        assert robot.key == "cmd_vel"
        await robot.connect()
        await robot.perform("backward", None, repeat=False)
        await robot.perform("turn_right", None, repeat=True)
        await b.wait_for(lambda: len(b.received["cmd_vel"]) >= 3)
        await robot.close()
    assert b.twists(key="cmd_vel") == [(0.0, 0.0), (-0.46, 0.0), (0.0, -1.9)]


@pytest.mark.parametrize(("namespace", "key"), [
    ("robot1", "robot1/cmd_vel"),  # the bridge's -n /robot1 and the robot's /cmd_vel, or a robot namespaced /robot1
    ("fleet/robot1", "fleet/robot1/cmd_vel"),  # -n /fleet and a robot namespaced /robot1
])
def test_the_namespace_is_the_whole_key_prefix(namespace: str, key: str) -> None:
    cfg = parse_config({"source": {"serial": {"port": "/dev/null"}},
                        "robots": [{**tb4_config("tcp/127.0.0.1:7447"), "namespace": namespace}]})
    assert cfg.robots[0][1].key == key  # type: ignore[attr-defined]


async def test_connect_fails_fast_without_a_router() -> None:
    robot = make_robot(tb4_config(f"tcp/127.0.0.1:{free_port()}", **FAST_RECONNECT))
    with pytest.raises(ConnectionError, match="zenoh"):
        await robot.connect()
    await robot.close()
    # A listening peer with nobody there is not connected either.
    peer = make_robot({"name": "p", "type": "turtlebot4", "mode": "peer", "connect_timeout_s": 0.2,
                       "listen": [f"tcp/127.0.0.1:{free_port()}"]})
    with pytest.raises(ConnectionError, match="no router or peer"):
        await peer.connect()
    await peer.close()
    with pytest.raises(ConnectionError):
        await peer.perform("stop", None, repeat=False)


async def test_an_open_cut_short_by_the_runner_is_closed_when_it_completes() -> None:
    """The runner bounds connect() by command_timeout_s; zenoh.open in its thread cannot be
    stopped, so the session it opens after the cancel must be closed, not leaked."""
    async with bus() as b:
        events: list[str] = []  # appended on a Zenoh thread; list.append is atomic
        listener = b._session.info.declare_transport_events_listener(lambda e: events.append(str(e.kind)))
        robot = make_robot({"name": "p", "type": "turtlebot4", "mode": "peer", "connect": [b.endpoint]})
        task = asyncio.create_task(robot.connect())
        await asyncio.sleep(0)  # into the thread
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert robot.link.session is None
        # The abandoned session did come up, and is closed once its open returns.
        await eventually(lambda: len(events) == 2)
        assert events == ["SampleKind.PUT", "SampleKind.DELETE"]
        assert not b._session.info.peers_zid()
        listener.undeclare()
        await robot.close()


async def _feed(mailbox: PostureMailbox, clock: WallClock, state: str, stop: asyncio.Event) -> None:
    """Fresh postures every 50 ms, as the pipeline would hand them over."""
    while not stop.is_set():
        mailbox.put(Posture(clock.now(), state, state, 0.9), clock.now())
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), 0.05)


async def test_a_repeated_close_event_does_not_lose_a_bridge_still_connected() -> None:
    """Zenoh may report one transport's close twice, or the close of a duplicate transport to the
    same node: the link keeps the node while the session still lists a transport to it."""
    async with bus() as b:
        robot = make_robot(tb4_config(b.endpoint), [])
        await robot.connect()
        link = robot.link
        (zid,) = link.peers()
        link._on_transport(link._generation, zid, False)  # the event Zenoh sends twice
        assert link.connected and link.peers() == [zid]
        await robot.perform("forward", None, repeat=False)
        await b.wait_for(lambda: len(b.received[CMD_VEL]) >= 2)
    # The bridge really gone: its close leaves no transport, and the link has none.
    await eventually(lambda: not link.connected)
    assert link.peers() == []
    await robot.close()


async def test_a_close_seen_while_the_node_is_still_listed_is_believed_on_a_second_look() -> None:
    """A closing transport may linger in the session's list a moment after its close event: the
    link looks again, and the bridge gone is gone."""
    async with bus() as b:
        robot = make_robot(tb4_config(b.endpoint), [])
        await robot.connect()
        link = robot.link
        (zid,) = link.peers()
        listed = link._open_zids
        lingering = [True]

        def first_look_lingers() -> set[str]:
            if lingering[0]:
                lingering[0] = False
                return listed() | {zid}
            return listed()

        link._open_zids = first_look_lingers  # type: ignore[method-assign]
    await eventually(lambda: not lingering[0])  # the close event came, and found it listed
    await eventually(lambda: not link.connected)  # the second look did not
    assert link.peers() == []
    await robot.close()


async def test_a_bridge_without_the_subscriber_is_joined_and_named() -> None:
    """The bridge is up but nothing subscribes to cmd_vel yet (its ROS side is not): connect waits
    for a subscriber within connect_timeout_s, then goes on and says so."""
    with capture_logs() as logs:
        async with bus(keys=("robot2/**",)) as b:
            robot = make_robot(tb4_config(b.endpoint, **FAST_RECONNECT))
            await robot.connect()
            assert robot.status()["subscribed"] is False and len(robot.status()["peers"]) == 1
            await robot.close()
    (warned,) = [e for e in logs if e["event"] == "zenoh_no_subscriber"]
    assert warned["keys"] == [CMD_VEL]


async def test_late_router_is_joined_and_lost_router_gets_zero_velocity_first() -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    robot = make_robot(tb4_config(endpoint, rate_hz=20, **FAST_RECONNECT))
    clock, mailbox, stop = WallClock(), PostureMailbox(), asyncio.Event()
    runner = RobotRunner(robot, clock, mailbox)
    feeder = asyncio.create_task(_feed(mailbox, clock, "forward", stop))
    task = asyncio.create_task(runner.run())
    try:
        # The router is not there yet: the runner retries with backoff.
        await eventually(lambda: runner.stats.last_error is not None)
        assert not runner.stats.connected and "zenoh" in runner.stats.last_error
        async with bus(port) as b:  # the router appears late
            await b.wait_for(lambda: len(b.received[CMD_VEL]) >= 5)
            assert b.twists()[0] == (0.0, 0.0)
            assert set(b.twists()[1:5]) == {(0.2, 0.0)}
            assert runner.stats.connected
        # The router vanished: the runner notices, and keeps trying.
        await eventually(lambda: not runner.stats.connected)
        lost_at = time.monotonic()
        await asyncio.sleep(0.3)
        async with bus(port) as b:  # back again, on the same endpoint
            await b.wait_for(lambda: len(b.received[CMD_VEL]) >= 5)
            back_s = time.monotonic() - lost_at
            twists = b.twists()
        assert twists[0] == (0.0, 0.0), "the first message after a reconnect is a stop"
        assert set(twists[1:5]) == {(0.2, 0.0)}
        assert runner.stats.reconnects >= 2
        print(f"reconnected {back_s:.2f} s after the loss (router was away 0.3 s)")
    finally:
        stop.set()
        mailbox.stop()
        await asyncio.gather(feeder, task)
        await runner.shutdown(asyncio.get_running_loop().time() + 30)
    assert robot.link.session is None


class BlackHoleProxy:
    """A TCP relay on 127.0.0.1 that can go silent without closing anything: a router out of
    Wi-Fi range, which no TCP close announces."""

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self.port = free_port()
        self.silent = asyncio.Event()
        self.audible = asyncio.Event()
        self.audible.set()
        self._tasks: set[asyncio.Task[None]] = set()
        self._writers: list[asyncio.StreamWriter] = []
        self._server: asyncio.Server | None = None

    async def __aenter__(self) -> BlackHoleProxy:
        self._server = await asyncio.start_server(self._client, "127.0.0.1", self.port)
        return self

    async def __aexit__(self, *_: object) -> None:
        assert self._server is not None
        self._server.close()
        for w in self._writers:
            w.close()
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        await self._server.wait_closed()

    def go_silent(self, silent: bool) -> None:
        (self.audible.clear if silent else self.audible.set)()

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            up_r, up_w = await asyncio.open_connection("127.0.0.1", self.target_port)
        except OSError:
            writer.close()
            return
        self._writers += [writer, up_w]
        for a, b in ((reader, up_w), (up_r, writer)):
            task = asyncio.create_task(self._pump(a, b))
            self._tasks.add(task)

    async def _pump(self, src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
        with contextlib.suppress(OSError):
            while data := await src.read(65536):
                await self.audible.wait()  # while silent, hold every byte: nothing gets through
                dst.write(data)
                await dst.drain()
        dst.close()


async def test_router_lost_without_a_close_is_found_by_its_lease() -> None:
    """Zenoh expires a silent link after the *other end's* lease (its transport/link/tx/lease):
    for the bridge, configure a short lease there (ours, ``lease_s``, is what the bridge uses)."""
    port = free_port()
    async with bus(port, lease_ms=1000) as b, BlackHoleProxy(port) as proxy:
        robot = make_robot(tb4_config(f"tcp/127.0.0.1:{proxy.port}", rate_hz=20, **FAST_RECONNECT))
        clock, mailbox, stop = WallClock(), PostureMailbox(), asyncio.Event()
        runner = RobotRunner(robot, clock, mailbox)
        feeder = asyncio.create_task(_feed(mailbox, clock, "forward", stop))
        task = asyncio.create_task(runner.run())
        try:
            await b.wait_for(lambda: len(b.received[CMD_VEL]) >= 3)
            proxy.go_silent(True)
            silent_at = time.monotonic()
            await eventually(lambda: not runner.stats.connected, within_s=20)
            found_s = time.monotonic() - silent_at
            assert "no router or peer" in (runner.stats.last_error or "")
            before = len(b.received[CMD_VEL])
            proxy.go_silent(False)
            # The bytes held on the old link arrive late (forward); the new session starts with a
            # stop, then the runner re-enters forward.
            await b.wait_for(lambda: (0.0, 0.0) in b.twists()[before:])
            after_stop = before + b.twists()[before:].index((0.0, 0.0)) + 1
            await b.wait_for(lambda: len(b.received[CMD_VEL]) >= after_stop + 2)
            assert set(b.twists()[after_stop:after_stop + 2]) == {(0.2, 0.0)}
            print(f"silent router found after {found_s:.2f} s (its lease 1 s)")
        finally:
            stop.set()
            mailbox.stop()
            await asyncio.gather(feeder, task)
            await runner.shutdown(asyncio.get_running_loop().time() + 30)


@pytest.mark.parametrize(
    ("field", "value", "words"),
    [
        ("linear_speed", 0.5, "above the TurtleBot 4's limit of 0.46"),
        ("angular_speed", 2.0, "above the TurtleBot 4's limit of 1.9"),
        ("linear_speed", -0.1, "greater than 0"),
        ("namespace", "/robot1", "may not start or end with '/'"),
        ("namespace", "robot1/", "may not start or end with '/'"),
        ("namespace", "a//b", "may not contain '//'"),
        ("namespace", "robot*", "may not contain"),
        ("message", "Twist2", "'Twist' or 'TwistStamped'"),
        ("connect", ["192.168.1.20:7447"], "<protocol>/<address>"),
        ("connect", [], "a client needs an endpoint"),
        ("tls", {"root_ca_certificate": "/nonexistent/ca.pem"}, "no such file"),
        ("tls", {"no_such_setting": True}, "unknown key"),
    ],
)
def test_bad_settings_name_the_field(field: str, value: Any, words: str) -> None:
    robot = {**tb4_config("tcp/127.0.0.1:7447"), field: value}
    with pytest.raises(ConfigError) as e:
        parse_config({"source": {"serial": {"port": "/dev/null"}}, "robots": [robot]})
    assert len(e.value.errors) == 1, e.value.errors
    assert e.value.errors[0].startswith(f"robots.0.{field}: ")
    assert words in e.value.errors[0]


def test_limits_and_tls_settings_reach_zenoh(tmp_path: Path) -> None:
    from uwbposed.zenoh_session import zenoh_config

    ca = tmp_path / "ca.pem"
    ca.write_text("not a real certificate; zenoh reads it only on open\n")
    config = parse_config({"source": {"serial": {"port": "/dev/null"}}, "robots": [
        tb4_config("tls/192.168.1.20:7447", linear_speed=MAX_LINEAR_M_S, angular_speed=MAX_ANGULAR_RAD_S,
                   tls={"root_ca_certificate": str(ca), "verify_name_on_connect": False})]})
    zc = zenoh_config(config.robots[0][1])  # type: ignore[arg-type]
    assert json.loads(zc.get_json("transport/link/tls/root_ca_certificate")) == str(ca)
    assert json.loads(zc.get_json("transport/link/tls/verify_name_on_connect")) is False
    assert json.loads(zc.get_json("scouting/multicast/enabled")) is False
    assert json.loads(zc.get_json("mode")) == "client"


def test_default_mapping_is_the_papers_ground_robot() -> None:
    robot = make_robot(tb4_config("tcp/127.0.0.1:7447", mapping={"up": "forward"}))
    mapping = TurtleBot4Robot.validate_mapping(robot.config)
    assert mapping == {"standby": "stop", "forward": "forward", "backward": "backward", "left": "turn_left",
                       "right": "turn_right", "up": "forward"}
    with pytest.raises(ConfigError, match="unknown action"):
        parse_config({"source": {"serial": {"port": "/dev/null"}},
                      "robots": [tb4_config("tcp/127.0.0.1:7447", mapping={"up": "fly"})]})


def _segment(truth: list[dict[str, Any]], t: float, margin: float) -> str | None:
    """The scripted posture at ``t`` if ``t`` is well inside its segment (the debouncer needs time)."""
    for s in truth:
        if float(s["start"]) + margin <= t < float(s["end"]):
            return str(s["posture"])
    return None


async def test_replay_drives_robot1_cmd_vel_and_publishes_postures(demo_log: Path, tiny_model: Path) -> None:
    """On a simulated log: a replay with a turtlebot4 and a zenoh robot."""
    threads_before = set(threading.enumerate())
    async with bus(keys=(CMD_VEL, POSTURE_KEY)) as b:
        cfg = parse_config({"source": {"replay": str(demo_log)}, "wearer": "sim", "robots": [
            tb4_config(b.endpoint, **FAST_RECONNECT),
            {"name": "bus", "type": "zenoh", "connect": [b.endpoint], "wearer": "sim", "rate_hz": 1.0,
             **FAST_RECONNECT},
        ]})
        out = io.StringIO()
        # Speed 10 (3.5 s): the replay does not wait for robots to connect, and at speed 0 the
        # first seconds of log time would pass while the Zenoh session opens.
        svc = Service(cfg, jsonl=out, model=PostureModel.load(tiny_model), speed=10.0)
        assert await svc.run() == 0
        rows = [json.loads(x) for x in out.getvalue().splitlines()]
        sent = [r for r in rows if r.get("robot") == "tb4"]
        reports = [r for r in rows if r.get("robot") == "bus"]
        await b.settle(lambda: len(b.received[CMD_VEL]) >= len(sent)
                       and len(b.received[POSTURE_KEY]) >= len(reports))
        twists = b.twists()
        postures = [json.loads(p) for p in b.received[POSTURE_KEY]]
    await asyncio.get_running_loop().shutdown_default_executor()
    # (a closing thread that has handed back its result may take a moment to end)
    await eventually(lambda: set(threading.enumerate()) <= threads_before)  # no thread left behind
    assert svc.runners[0].robot.link.session is None  # type: ignore[attr-defined]

    # What was sent, at which log time (the jsonl has the values put on the wire).
    commanded = [(float(r["t"]), _twist_of(r["command"])) for r in sent]
    truth = truth_from_header(open_uwblog(demo_log).header)
    span = truth[-1]["end"] - truth[0]["start"]
    rate = (len(sent) - 1) / (commanded[-1][0] - commanded[0][0])
    assert 9.0 < rate < 11.5, f"{rate:.2f} Hz of log time"  # rate_hz 10, plus one message per change
    seen: dict[str, set[tuple[int, int]]] = {}
    for t, (lin, ang) in commanded:
        assert abs(lin) <= MAX_LINEAR_M_S and abs(ang) <= MAX_ANGULAR_RAD_S
        posture = _segment(truth, t, margin=1.5)
        if posture is not None:
            seen.setdefault(posture, set()).add((_sign(lin), _sign(ang)))
    assert seen["forward"] == {(1, 0)}
    assert seen["backward"] == {(-1, 0)}
    assert seen["left"] == {(0, 1)}
    assert seen["right"] == {(0, -1)}
    for still in ("standby", "up", "down", "takeoff", "land"):
        assert seen[still] == {(0, 0)}, still
    # What arrived decodes to what was sent, in order. Congestion control is "drop" (a put never
    # stalls the loop; the next setpoint follows 1/rate_hz later), so a loaded host may lose a few.
    assert _is_subsequence(twists, [tw for _, tw in commanded])
    assert len(twists) >= 0.95 * len(sent), f"{len(sent) - len(twists)} of {len(sent)} lost"
    assert twists[-1] == (0.0, 0.0)  # shutdown (and the stall at the end) stop the robot

    # The posture stream: every change at once plus a heartbeat, the same text as the jsonl.
    assert _is_subsequence(postures, [json.loads(r["command"]) for r in reports])
    assert len(postures) >= 0.95 * len(reports)
    assert {p["wearer"] for p in postures} == {"sim"}
    states = [p["posture"] for p in postures]
    changes = [s for i, s in enumerate(states) if i == 0 or s != states[i - 1]]
    for posture in ("standby", "takeoff", "up", "forward", "left", "right", "backward", "down", "land"):
        assert posture in changes
    assert len(postures) < 2 * span  # about 1 Hz heartbeats, not a message per frame


def _sign(x: float) -> int:
    return (x > 0) - (x < 0)


def _twist_of(command: str) -> tuple[float, float]:
    """``robot1/cmd_vel linear.x=0.20 angular.z=0.00`` -> (0.2, 0.0)."""
    fields = dict(part.split("=") for part in command.split()[1:])
    return float(fields["linear.x"]), float(fields["angular.z"])


def _is_subsequence(part: list[Any], whole: list[Any]) -> bool:
    it = iter(whole)
    return all(any(x == y for y in it) for x in part)


def test_example_config_turtlebot4_is_valid(tmp_path: Path) -> None:
    from tests.test_etc import etc_with_keys
    from uwbposed.config import load_config

    config = load_config(etc_with_keys(tmp_path) / "turtlebot4.yaml")
    (_, tb4), (_, postures) = config.robots
    assert tb4.type == "turtlebot4" and tb4.key == "robot1/cmd_vel"  # type: ignore[attr-defined]
    assert postures.type == "zenoh"


def test_example_config_tello_and_turtlebot4_is_valid(tmp_path: Path) -> None:
    pytest.importorskip("uwbposed.robots.tello")
    from tests.test_etc import etc_with_keys
    from uwbposed.config import load_config

    config = load_config(etc_with_keys(tmp_path) / "tello_turtlebot4.yaml")
    assert [cfg.type for _, cfg in config.robots] == ["tello", "turtlebot4", "zenoh"]


# -- dock / undock: the Create 3's ROS 2 actions, as the bridge serves them (Zenoh queryables) -----

DOCK = "robot1/dock/_action"
ACCEPTED = b"\x00\x01\x00\x00" + b"\x01\x00\x00\x00" + bytes(8)  # accepted, (pad), stamp 0
DOCKED = b"\x00\x01\x00\x00" + b"\x04\x01"  # status succeeded (4), is_docked


def dock_bus(port: int, send_goal: bytes | None = ACCEPTED, result: bytes | None = DOCKED) -> Bus:
    b = Bus(port, [CMD_VEL])
    b.answers = {f"{DOCK}/send_goal": lambda _q: send_goal, f"{DOCK}/get_result": lambda _q: result,
                 f"{DOCK}/cancel_goal": lambda _q: None}
    return b


async def test_dock_sends_the_goal_and_waits_for_its_result() -> None:
    """A posture of the wearer's own mapped to dock: the robot is stopped, the goal sent to the
    bridge's send_goal queryable (its UUID, then the empty goal's byte), its result asked for with
    the same UUID; a ONCE action (a manoeuvre: the long hold)."""
    b = dock_bus(free_port())
    await b.open()
    emitted: list[str] = []
    try:
        robot = make_robot(tb4_config(b.endpoint, mapping={"home": "dock"}), emitted)
        assert TurtleBot4Robot.validate_mapping(robot.config, ("standby", "home"))["home"] == "dock"
        await robot.connect()
        await robot.perform("forward", None, repeat=False)
        await robot.perform("dock", None, repeat=False)
        await b.wait_for(lambda: len(b.received[CMD_VEL]) >= 3)
        await robot.close()
    finally:
        await b.close()
    (goal,) = b.queries[f"{DOCK}/send_goal"]
    (asked,) = b.queries[f"{DOCK}/get_result"]
    assert len(goal) == 4 + 16 + 1 and goal[:4] == b"\x00\x01\x00\x00" and goal[-1] == 0
    assert asked == goal[:20]  # the same goal's result
    assert b.twists()[-1] == (0.0, 0.0)  # stopped before the goal
    assert emitted[-2:] == ["robot1/cmd_vel linear.x=0.00 angular.z=0.00", f"{DOCK}/send_goal"]


@pytest.mark.parametrize(("send_goal", "result", "words"), [
    (None, DOCKED, "no action server answered on robot1/dock/_action/send_goal"),
    (b"\x00\x01\x00\x00" + bytes(12), DOCKED, "the robot refused the goal"),
    (ACCEPTED, b"\x00\x01\x00\x00\x06\x00", "dock: aborted"),
])
async def test_a_dock_that_fails_is_refused(send_goal: bytes | None, result: bytes, words: str) -> None:
    from uwbposed.robots.base import RobotError

    b = dock_bus(free_port(), send_goal, result)
    await b.open()
    try:
        # Short where nobody answers; where the stand-in answers, long enough for a loaded machine.
        robot = make_robot(tb4_config(b.endpoint, goal_timeout_s=0.3 if send_goal is None else 3.0))
        await robot.connect()
        with pytest.raises(RobotError, match=words):
            await robot.perform("dock", None, repeat=False)
        await robot.close()
    finally:
        await b.close()


async def test_a_dock_under_way_when_the_daemon_stops_is_cancelled() -> None:
    b = dock_bus(free_port(), result=None)  # the robot never finishes
    await b.open()
    try:
        robot = make_robot(tb4_config(b.endpoint, dock_timeout_s=3.0))
        await robot.connect()
        task = asyncio.create_task(robot.perform("dock", None, repeat=False))
        await eventually(lambda: bool(b.queries[f"{DOCK}/get_result"]))
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        await eventually(lambda: bool(b.queries[f"{DOCK}/cancel_goal"]))
        (cancel,) = b.queries[f"{DOCK}/cancel_goal"]
        assert cancel[4:20] == b.queries[f"{DOCK}/send_goal"][0][4:20]  # that goal
        await robot.close()
    finally:
        await b.close()


CANCELING = b"\x00\x01\x00\x00" + b"\x00" + bytes(3) + b"\x00\x00\x00\x00"  # ERROR_NONE, no goals listed


async def test_a_dock_that_times_out_is_cancelled_and_logged() -> None:
    """zenoh answers a query that times out with an error reply: the goal is cancelled by its id,
    the cancel logged with the server's answer, and the dock refused."""
    from uwbposed.robots.base import RobotError

    b = dock_bus(free_port(), result=None)  # the robot never finishes
    b.answers[f"{DOCK}/cancel_goal"] = lambda _q: CANCELING
    await b.open()
    try:
        robot = make_robot(tb4_config(b.endpoint, dock_timeout_s=0.5))
        await robot.connect()
        with capture_logs() as logs, pytest.raises(RobotError, match=r"dock: no result within 0.5 s \(Timeout\)"):
            await robot.perform("dock", None, repeat=False)
        (cancel,) = b.queries[f"{DOCK}/cancel_goal"]
        goal = b.queries[f"{DOCK}/send_goal"][0][4:20]
        assert cancel == b"\x00\x01\x00\x00" + goal + bytes(8)  # that goal, stamp 0
        (entry,) = [e for e in logs if e["event"] == "turtlebot4_goal_cancelled"]
        assert entry["goal_id"] == goal.hex() and entry["answer"] == "canceling"
        assert entry["why"] == "no result within 0.5 s (Timeout)"
        await robot.close()
    finally:
        await b.close()


@pytest.mark.parametrize(("result", "cancelled"), [
    (b"\x00\x01\x00\x00\x06\x00", False),  # aborted: over already
    (b"\x00\x01\x00\x00\x05\x00", False),  # canceled
    (b"\x00\x01", True),  # unreadable
    (b"\x00\x01\x00\x00\x02\x00", True),  # executing, as a result: not over
])
async def test_a_goal_that_does_not_succeed_is_cancelled_unless_it_is_over(result: bytes, cancelled: bool) -> None:
    from uwbposed.robots.base import RobotError

    b = dock_bus(free_port(), result=result)
    await b.open()
    try:
        robot = make_robot(tb4_config(b.endpoint, goal_timeout_s=3.0))
        await robot.connect()
        with pytest.raises(RobotError, match="dock: "):
            await robot.perform("dock", None, repeat=False)
        assert bool(b.queries[f"{DOCK}/cancel_goal"]) is cancelled
        await robot.close()
    finally:
        await b.close()


@pytest.mark.parametrize("header", [b"\x00\x01\x00\x00", b"\x00\x01\x00\x03", b"\x00\x00\x00\x00",
                                    b"\x00\x00\x00\x02", b"\x00\x07\x00\x01"])
def test_replies_are_judged_by_the_endianness_bit_alone(header: bytes) -> None:
    """XTypes 1.3 writers put the padding count in the options bytes (cyclonedds #1805); the bridge
    checks only ``header[1] & 1`` and passes the server's header through."""
    from uwbposed.robots.turtlebot4 import cancel_return_code, cdr_order, goal_accepted, goal_status

    assert cdr_order(header + b"\x01") == ("<" if header[1] & 1 else ">")
    assert goal_accepted(header + b"\x01" + bytes(11)) and not goal_accepted(header + bytes(12))
    assert goal_status(header + b"\x04\x01") == 4 and goal_status(header + b"\xfe") == -2
    assert cancel_return_code(header + b"\x03" + bytes(7)) == 3
    assert goal_status(header) is None and not goal_accepted(header[:3])


async def test_an_xtypes_reply_over_the_bridge_is_understood() -> None:
    b = dock_bus(free_port(), send_goal=b"\x00\x01\x00\x03" + b"\x01" + bytes(11),
                 result=b"\x00\x00\x00\x02\x04\x01")  # padding count 3; a big-endian result
    await b.open()
    try:
        robot = make_robot(tb4_config(b.endpoint, goal_timeout_s=3.0))
        await robot.connect()
        await robot.perform("dock", None, repeat=False)  # succeeded: no RobotError
        assert not b.queries[f"{DOCK}/cancel_goal"]
        await robot.close()
    finally:
        await b.close()


def test_connect_timeout_is_below_the_command_timeout() -> None:
    robot = tb4_config("tcp/127.0.0.1:7447", command_timeout_s=10, dock_timeout_s=5, connect_timeout_s=10)
    with pytest.raises(ConfigError) as e:
        parse_config({"source": {"serial": {"port": "/dev/null"}}, "robots": [robot]})
    assert [err.split(" (")[0] for err in e.value.errors] == ["robots.0.connect_timeout_s: connect_timeout_s"]
    assert "below command_timeout_s" in e.value.errors[0]


def test_command_timeout_must_outlast_a_dock() -> None:
    with pytest.raises(ConfigError, match=r"command_timeout_s \(30\) must exceed goal_timeout_s \+ dock_timeout_s"):
        make_robot(tb4_config("tcp/127.0.0.1:7447", command_timeout_s=30))
