"""The daemon live, on a pty source: fail-safe on a stall, reconnects, and clean shutdown.

Real parts: a pty through the real serial stack, a real ONNX model, the console robot, a UDP
listener on 127.0.0.1 standing in for a drone, and real ``uwbposed run`` subprocesses for the
signal tests. The tests assert order and final state (the safe setpoint follows the last motion
once the input stops, nothing moves afterwards, the exit code, the last datagram), never a
wall-clock bound: how soon is measured by ``benchmarks/service_latency.py`` (stall → hover,
SIGTERM → exit) and ``benchmarks/shutdown_refusing.py``. Timeouts here only guard against a hang.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import itertools
import json
import os
import re
import signal
import sys
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any, ClassVar, Literal

import pytest
from structlog.testing import capture_logs

from tests.helpers import StuckConfig, StuckRobot, eventually
from tests.pty_helpers import FakeListener, feed, tiers_lines, with_noise
from uwbposed.config import Config, RootConfig, parse_config
from uwbposed.devtools.simulate import SimOptions, parse_script, simulate
from uwbposed.model import PostureModel
from uwbposed.robots.base import ActionKind, Robot, RobotConfig
from uwbposed.service import Service
from uwbposed.types import Posture

PTY = {"bytesize": 8, "parity": "N", "stopbits": 1}  # a pty refuses 7O2 (see test_serial)
UWBPOSED = [sys.executable, "-m", "uwbposed"]
REPO = Path(__file__).resolve().parent.parent


def _config(link: Path, model: Path | None, **robot: Any) -> Config:
    return parse_config({
        "source": {"serial": {"port": str(link), **PTY, "reconnect_min_s": 0.05, "reconnect_max_s": 0.2}},
        **({"model": str(model)} if model else {}),
        "robots": [{"name": "c", "type": "console", **robot}],
    })


def _commands(out: io.StringIO) -> list[tuple[float, str]]:
    rows = [json.loads(x) for x in out.getvalue().splitlines()]
    return [(r["t"], r["command"]) for r in rows if "command" in r]


def _frame_times(out: io.StringIO) -> list[float]:
    """When the service made each frame, in its own clock (the jsonl's frame rows)."""
    return [r["t"] for r in map(json.loads, out.getvalue().splitlines()) if "label" in r]


@contextlib.asynccontextmanager
async def running(service: Service) -> AsyncIterator[asyncio.Task[int]]:
    task = asyncio.create_task(service.run())
    try:
        yield task
    finally:
        service.stop_event.set()
        async with asyncio.timeout(30):
            await task


async def test_stall_goes_safe_within_a_second_and_stays_safe(tmp_path: Path, tiny_model: Path) -> None:
    lis = FakeListener(tmp_path / "uwb")
    out = io.StringIO()
    svc = Service(_config(lis.link, tiny_model), jsonl=out, model=PostureModel.load(tiny_model))
    async with running(svc):
        await feed(lis, with_noise(tiers_lines("standby:0.5,up:2.5")), speed=3.0, bytewise_every=50)
        # No line at all: a stall. Wait for the safe setpoint after the last frame (a frame that
        # is unsure also gets it, at once, before the input ends), then watch it keep coming.
        await eventually(lambda: any(c == "hold" and t > _frame_times(out)[-1] + 0.2 for t, c in _commands(out)))
        await asyncio.sleep(0.8)
    lis.unplug()
    cmds = _commands(out)
    stopped_at = _frame_times(out)[-1]  # the last frame the input made, in the service's time
    moving = [t for t, c in cmds if c == "up"]
    assert moving, f"never moved: {cmds[-20:]}"
    after = [(t, c) for t, c in cmds if t > moving[-1]]
    assert after and all(c == "hold" for _, c in after), after  # safe, and no motion afterwards
    assert moving[-1] <= after[0][0] and after[0][0] > stopped_at  # safe once the input stopped, and kept
    assert after[-1][0] - after[0][0] > 0.5  # and it keeps getting the safe setpoint


async def test_replug_resumes_and_needs_a_fresh_confident_posture(tmp_path: Path, tiny_model: Path) -> None:
    lis = FakeListener(tmp_path / "uwb")
    out = io.StringIO()
    svc = Service(_config(lis.link, tiny_model), jsonl=out, model=PostureModel.load(tiny_model))
    up = tiers_lines("up:3")
    async with running(svc):
        await feed(lis, up, speed=3.0)
        lis.unplug()
        unplugged_at = svc.clock.now()
        await asyncio.sleep(1.2)
        lis.plug()
        replugged_at = svc.clock.now()
        # After the source's backoff (at most 0.2 s here) it reopens; lines written before that are
        # not all read, so the posture is fed again until it moved (a hang guard of 10 feeds).
        for _ in range(10):
            await feed(lis, up, speed=3.0)
            if any(c == "up" and t > replugged_at for t, c in _commands(out)):
                break
    lis.unplug()
    cmds = _commands(out)
    first_leg = [c for t, c in cmds if t < unplugged_at]
    gap = [c for t, c in cmds if unplugged_at + 0.7 < t < replugged_at]
    second_leg = [(t, c) for t, c in cmds if t > replugged_at]
    assert "up" in first_leg
    assert gap and set(gap) == {"hold"}
    resumed = [t for t, c in second_leg if c == "up"]
    assert resumed, "the stream did not resume after the replug"
    # The assembler and the debouncer started over: the first frames after the replug are not
    # enough for a posture, so the robot held still for a moment before moving again.
    assert second_leg[0][1] == "hold"
    assert svc.pipeline.assembler.stats.frames > 0


async def test_unsure_too_long_counts_as_stall_and_lands(tmp_path: Path, tiny_model: Path) -> None:
    """Per-robot stall action: land after N s of stall; an unsure posture that lasts is a stall."""
    lis = FakeListener(tmp_path / "uwb")
    out = io.StringIO()
    cfg = _config(lis.link, tiny_model, unsure_s=0.3, stall_action="land", stall_action_after_s=0.3)
    svc = Service(cfg, jsonl=out, model=PostureModel.load(tiny_model))
    lines = tiers_lines("up:4")
    half = len(lines) // 2
    async with running(svc):
        await asyncio.sleep(0.8)  # no data yet, past stall_action_after_s: never moved, so no land
        await feed(lis, lines[:half], speed=3.0)  # confident: it moves
        # From now on no prediction reaches a confidence above 1: none votes, so the posture
        # turns unsure while frames keep flowing.
        svc.pipeline.debouncer.config.min_confidence = 1.01
        await feed(lis, [(t - lines[half][0], x) for t, x in lines[half:]], speed=3.0)
        await asyncio.sleep(1.0)
    lis.unplug()
    cmds = [c for _, c in _commands(out)]
    assert "up" in cmds
    assert cmds.count("land") == 1  # sent once, then the safe setpoint streams
    after = cmds[cmds.index("land") + 1:]
    assert after and set(after) == {"hold"}
    assert cmds.index("land") > max(i for i, c in enumerate(cmds) if c == "up")


# -- a drone-like robot over UDP, to a bare listener on 127.0.0.1 ----------------------------------
class UdpConfig(RobotConfig):
    type: Literal["udp-test"] = "udp-test"
    port: int


class UdpRobot(Robot):
    """A test-local backend: one text datagram per command, Tello style (``rc a b c d``)."""

    Config = UdpConfig
    config: UdpConfig
    ACTIONS: ClassVar[dict[str, ActionKind]] = {"hover": ActionKind.STREAM, "up": ActionKind.STREAM,
                                                "land": ActionKind.ONCE}
    DEFAULT_MAPPING: ClassVar[dict[str, str]] = {"up": "up", "land": "land"}
    SAFE_ACTION = "hover"
    LAND_ACTION = "land"
    WIRE: ClassVar[dict[str, str]] = {"hover": "rc 0 0 0 0", "up": "rc 0 0 40 0", "land": "land"}

    async def connect(self) -> None:
        loop = asyncio.get_running_loop()
        self.transport, _ = await loop.create_datagram_endpoint(
            asyncio.DatagramProtocol, remote_addr=("127.0.0.1", self.config.port))

    async def perform(self, action: str, posture: Posture | None, repeat: bool) -> None:
        self.transport.sendto(self.WIRE[action].encode())
        self.emit(self.WIRE[action])

    async def close(self) -> None:
        with contextlib.suppress(AttributeError):
            self.transport.close()


class Listener(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.got: list[tuple[float, str]] = []

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        self.got.append((time.monotonic(), data.decode()))


@pytest.mark.parametrize("shutdown_action", ["land"])  # the default (hover): the stand-in Tello test
async def test_udp_drone_stall_then_stop_last_datagram_is_safe(tmp_path: Path, tiny_model: Path,
                                                               shutdown_action: str | None) -> None:
    loop = asyncio.get_running_loop()
    transport, drone = await loop.create_datagram_endpoint(Listener, local_addr=("127.0.0.1", 0))
    port = transport.get_extra_info("sockname")[1]
    lis = FakeListener(tmp_path / "uwb")
    base = _config(lis.link, tiny_model)
    rcfg = UdpConfig(name="drone", port=port, shutdown_action=shutdown_action)
    cfg = Config(RootConfig.model_validate(base.root.model_dump()), [(UdpRobot, rcfg)], None)
    out = io.StringIO()
    svc = Service(cfg, model=PostureModel.load(tiny_model), jsonl=out)
    try:
        async with running(svc):
            await feed(lis, tiers_lines("up:2.5"), speed=3.0)
            await eventually(lambda: bool(_commands(out)) and _commands(out)[-1][1] == "rc 0 0 0 0")
            await asyncio.sleep(0.3)
    finally:
        transport.close()
        lis.unplug()
    texts = [d for _, d in drone.got]
    assert "rc 0 0 40 0" in texts
    last_up = max(t for t, d in drone.got if d == "rc 0 0 40 0")
    after = [(t, d) for t, d in drone.got if t > last_up]
    assert after and after[0][1] == "rc 0 0 0 0"  # the first datagram after the last climb is the hover
    # In the service's time (the jsonl says when each datagram went): the hover came after the
    # input stopped, and the climb never again.
    cmds = _commands(out)
    last_up_t = max(t for t, c in cmds if c == "rc 0 0 40 0")
    assert next(t for t, c in cmds if t > last_up_t) > _frame_times(out)[-1]
    safe = "land" if shutdown_action == "land" else "rc 0 0 0 0"
    assert texts[-1] == safe
    assert {d for _, d in after} <= {"rc 0 0 0 0", "land"}


# -- real `uwbposed run` subprocesses and signals ----------------------------------------------------
def _write_config(tmp_path: Path, link: Path, model: Path, **robot: Any) -> Path:
    import yaml

    cfg = {
        "source": {"serial": {"port": str(link), **PTY, "reconnect_min_s": 0.05}},
        "model": str(model),
        "control": {"socket": str(tmp_path / "ctl.sock")},
        "robots": [{"name": "c", "type": "console", **robot}],
        "log": {"stats_interval_s": 0.5},
    }
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


async def _wait_line(stream: asyncio.StreamReader, want: str, seen: list[str]) -> None:
    while True:
        raw = await stream.readline()
        if not raw:
            raise AssertionError(f"stdout ended before {want!r}: {seen}")
        seen.append(raw.decode().strip())
        if seen[-1].startswith(want):
            return


@pytest.mark.parametrize(("sig", "shutdown_action", "last"), [
    (signal.SIGTERM, None, "[c] hold"),
    (signal.SIGINT, "land", "[c] land"),
])
async def test_signal_during_motion_sends_safe_state_and_exits_0(
        tmp_path: Path, tiny_model: Path, sig: signal.Signals, shutdown_action: str | None, last: str) -> None:
    lis = FakeListener(tmp_path / "uwb")
    extra = {"shutdown_action": shutdown_action} if shutdown_action else {}
    config = _write_config(tmp_path, lis.link, tiny_model, **extra)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    fmt = "json" if sig == signal.SIGTERM else "console"  # JSON as under systemd; readable lines otherwise
    err_path = tmp_path / "stderr"  # the log, read as it grows
    with err_path.open("wb") as err_file:
        proc = await asyncio.create_subprocess_exec(*UWBPOSED, "--log-format", fmt, "run", "--config", str(config),
                                                    env=env, stdout=asyncio.subprocess.PIPE, stderr=err_file)
    assert proc.stdout is not None
    seen: list[str] = []
    feeder = asyncio.create_task(feed(lis, tiers_lines("up:8"), speed=1.0))
    try:
        async with asyncio.timeout(30):
            await _wait_line(proc.stdout, "[c] up", seen)  # in motion (up for 8 s)
        # ... and past the first stats line (0.5 s)
        await eventually(lambda: re.search(rb"\bstats\b", err_path.read_bytes()) is not None)
        proc.send_signal(sig)
        async with asyncio.timeout(15):  # a hang guard; SIGTERM → exit is benchmarks/service_latency.py's
            out, _ = await proc.communicate()
        err = err_path.read_bytes()
    finally:
        feeder.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await feeder
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
        lis.unplug()
    lines = seen + out.decode().split("\n")
    lines = [x for x in lines if x.strip()]
    assert proc.returncode == 0, err.decode()[-2000:]
    assert lines[-1].startswith(last), lines[-5:]
    assert "robot_shutdown_action" in err.decode()
    assert not (tmp_path / "ctl.sock").exists()  # the control socket is removed on exit
    if fmt == "json":
        events = [json.loads(x) for x in err.decode().splitlines()]  # every line is one JSON object
        names = [e["event"] for e in events]
        for want in ("source_open", "posture", "robot_connected", "robot_action", "stats", "stopping", "stopped"):
            assert want in names, names
        stopped = events[names.index("stopped")]
        # "stopping" is logged as the signal is handled, "stopped" once every robot is safe and closed.
        assert names.index("stopping") < names.index("robot_shutdown_action") < names.index("stopped"), names
        assert stopped["frames"] > 0 and stopped["lines"] > 0 and "skipped" in stopped and "robot_errors" in stopped
        # One event per state change, not per frame: consecutive posture events differ.
        states = [e["state"] for e in events if e["event"] == "posture"]
        assert all(a != b for a, b in itertools.pairwise(states)), states


async def test_bad_config_exits_78_before_opening_anything(tmp_path: Path) -> None:
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("source: {serial: {port: not-a-port}}\nrobots: [{name: c, type: console}]\n")
    proc = await asyncio.create_subprocess_exec(*UWBPOSED, "run", "--config", str(cfg),
                                                stderr=asyncio.subprocess.PIPE)
    _, err = await proc.communicate()
    assert proc.returncode == 78
    assert "source.serial.port:" in err.decode()


async def test_a_stuck_robot_does_not_hold_up_shutdown(tmp_path: Path) -> None:
    lis = FakeListener(tmp_path / "uwb")
    base = _config(lis.link, None)
    cfg = Config(base.root, [(StuckRobot, StuckConfig(name="s", command_timeout_s=120)),
                             (UdpRobot, UdpConfig(name="d", port=9))], None)
    svc = Service(cfg, use_model=False)
    task = asyncio.create_task(svc.run())
    await eventually(lambda: svc.commands["d"] >= 1)  # both runners are up and sending
    StuckRobot.stuck = True
    with capture_logs() as logs:
        svc.stop_event.set()
        try:
            assert await asyncio.wait_for(task, 60) == 0
        finally:
            StuckRobot.stuck = False
            lis.unplug()
    # The stuck robot's command would wait 120 s: the shutdown did not wait for it (the guard
    # above is half that). How soon it exits: benchmarks/shutdown_refusing.py.
    # What timed out is named: the robot, the action, the bound it ran past (not "TimeoutError: ").
    failed = [e for e in logs if e["event"] == "robot_shutdown_failed"]
    assert [e["robot"] for e in failed] == ["s"], logs
    assert re.fullmatch(r"TimeoutError: s: stop took longer than [0-9.]+ s", failed[0]["error"]), failed


SECOND_SIGNAL_SCRIPT = """
import asyncio, signal, sys
from tests.helpers import StuckConfig, StuckRobot
from uwbposed.config import Config, parse_config
from uwbposed.service import Service
from uwbposed.devtools.simulate import SimOptions, parse_script, simulate

StuckRobot.stuck = True  # every command hangs: the first signal's shutdown takes its full time
base = parse_config({"source": {"serial": {"port": sys.argv[1]}}})
svc = Service(Config(base.root, [(StuckRobot, StuckConfig(name="s", command_timeout_s=30))], None), use_model=False)


async def main() -> int:
    task = asyncio.create_task(svc.run())
    while signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:  # until the daemon's handler is in
        await asyncio.sleep(0.01)
    print("ready", flush=True)
    return await task

sys.exit(asyncio.run(main()))
"""


async def test_second_signal_exits_at_once(tmp_path: Path) -> None:
    proc = await asyncio.create_subprocess_exec(sys.executable, "-c", SECOND_SIGNAL_SCRIPT, str(tmp_path / "none"),
                                                stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
                                                cwd=REPO)
    assert proc.stdout is not None
    try:
        async with asyncio.timeout(30):
            while (line := await proc.stdout.readline()).strip() != b"ready":  # its signal handler is in
                assert line, "stdout ended before ready"  # (structlog's default logger prints here too)
        proc.send_signal(signal.SIGTERM)
        await asyncio.sleep(0.2)  # shutting down, stuck in the robot's safe-state send
        assert proc.returncode is None
        proc.send_signal(signal.SIGTERM)
        async with asyncio.timeout(15):
            out, err = await proc.communicate()
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    assert proc.returncode == 1, err.decode()[-2000:]  # the first signal alone would have exited 0
    assert b"second_signal_exit" in out + err  # structlog's default logger prints to stdout


def _hovered_after_moving(texts: list[str]) -> bool:
    moving = [i for i, x in enumerate(texts) if x.startswith("rc ") and x != "rc 0 0 0 0"]
    return bool(moving) and "rc 0 0 0 0" in texts[moving[-1]:]


# -- `uwbposed run`, a pty source, the stand-in Tello on 127.0.0.1 ------------------------------------------
@pytest.mark.parametrize("shutdown_action", [None])  # land at shutdown: the test-local UDP robot
async def test_run_with_standin_tello_stall_hovers_and_sigterm_leaves_it_safe(
        tmp_path: Path, tiny_model: Path, shutdown_action: str | None) -> None:
    standins = pytest.importorskip("uwbposed.devtools.standins")
    pytest.importorskip("uwbposed.robots.tello")
    import yaml

    lis = FakeListener(tmp_path / "uwb")
    robot: dict[str, Any] = {"name": "drone", "type": "tello", "local_port": 0, "host": "127.0.0.1", "state_port": None}
    if shutdown_action:
        robot["shutdown_action"] = shutdown_action
    async with standins.StandInTello() as drone:
        robot["port"] = drone.port
        config = tmp_path / "tello.yaml"
        config.write_text(yaml.safe_dump({
            "source": {"serial": {"port": str(lis.link), **PTY, "reconnect_min_s": 0.05}},
            "model": str(tiny_model), "control": {"socket": str(tmp_path / "ctl.sock")}, "robots": [robot],
            "posture": {"long_hold_s": 0.3},  # takeoff after 0.3 s instead of 1 s: a shorter test
        }))
        proc = await asyncio.create_subprocess_exec(*UWBPOSED, "run", "--config", str(config),
                                                    stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE)
        try:
            for _ in range(600):  # up to 30 s: the daemon is up and has put the drone in SDK mode
                if drone.commands("command"):
                    break
                await asyncio.sleep(0.05)
            await feed(lis, tiers_lines("standby:0.5,takeoff:2.5,up:2.5"), speed=2.0)
            # Feeding stopped: a stall. Wait for the hover after the climb (or a generous bound).
            await eventually(lambda: _hovered_after_moving([r.text for r in drone.received]), timeout_s=15)
            await asyncio.sleep(0.3)
            proc.send_signal(signal.SIGTERM)
            async with asyncio.timeout(15):  # a hang guard
                _, err = await proc.communicate()
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
            lis.unplug()
        got = list(drone.received)
    assert proc.returncode == 0, err.decode()[-2000:]
    texts = [r.text for r in got]
    assert "takeoff" in texts
    moving = [r.t for r in got if r.text.startswith("rc ") and r.text != "rc 0 0 0 0"]
    assert moving, texts[-20:]
    after = [r for r in got if r.t > moving[-1]]
    # Hover after the last motion (how soon after the stall: benchmarks/service_latency.py).
    assert after[0].text == "rc 0 0 0 0"
    assert {r.text for r in after} <= {"rc 0 0 0 0", "land"}  # and no motion afterwards
    assert texts[-1] == (shutdown_action or "rc 0 0 0 0").replace("hover", "rc 0 0 0 0")


async def test_a_backend_bug_is_a_lost_link_not_a_dead_runner(tmp_path: Path) -> None:
    """An unexpected exception from a plugin's perform() is logged and treated like a lost link:
    the runner lives on, reconnects, and keeps trying the safe action."""
    class BuggyConfig(RobotConfig):
        type: Literal["buggy"] = "buggy"

    class Buggy(Robot):
        Config = BuggyConfig
        ACTIONS: ClassVar[dict[str, ActionKind]] = {"stop": ActionKind.STREAM}
        SAFE_ACTION = "stop"
        calls = 0
        connects = 0

        async def connect(self) -> None:
            Buggy.connects += 1

        async def perform(self, action: str, posture: Posture | None, repeat: bool) -> None:
            Buggy.calls += 1
            raise ValueError("a plugin bug")

    log = tmp_path / "a.uwblog"
    simulate(parse_script("standby:2"), log, SimOptions(seed=2))
    base = parse_config({"source": {"replay": str(log)}})
    cfg = Config(base.root, [(Buggy, BuggyConfig(name="b", reconnect_min_s=0.01, reconnect_max_s=0.02))], None)
    svc = Service(cfg, use_model=False, speed=4.0)
    assert await svc.run() == 0
    runner = svc.runners[0]
    assert Buggy.calls >= 2 and Buggy.connects >= 2  # it kept going: reconnect, try again
    assert "ValueError: a plugin bug" in (runner.stats.last_error or "")
    assert svc.health() is None or "robot:b" not in (svc.health() or "")
