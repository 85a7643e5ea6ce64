"""The systemd notify protocol against a real Unix datagram socket standing in for systemd."""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.helpers import DyingConfig, DyingRobot, eventually
from uwbposed.components.notify import Notifier, notify_component, watchdog_interval
from uwbposed.config import Config, parse_config
from uwbposed.devtools.simulate import SimOptions, parse_script, simulate
from uwbposed.model import PostureModel
from uwbposed.service import Service


class FakeSystemd:
    """A bound datagram socket: what ``$NOTIFY_SOCKET`` names under systemd."""

    def __init__(self, address: str) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind("\0" + address[1:] if address.startswith("@") else address)
        self.sock.setblocking(False)
        self.messages: list[dict[str, str]] = []

    def drain(self) -> list[dict[str, str]]:
        while True:
            try:
                data = self.sock.recv(4096)
            except BlockingIOError:
                return self.messages
            self.messages.append(dict(line.split("=", 1) for line in data.decode().split("\n")))

    def listen(self) -> None:
        """Read as datagrams come, like systemd does: a unix datagram queue holds only a few
        (net.unix.max_dgram_qlen, 10 by default), after which senders get EAGAIN."""
        asyncio.get_running_loop().add_reader(self.sock.fileno(), self.drain)

    def close(self) -> None:
        with contextlib.suppress(RuntimeError):
            asyncio.get_running_loop().remove_reader(self.sock.fileno())
        self.sock.close()


@pytest.fixture
def systemd(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[FakeSystemd]:
    path = str(tmp_path / "notify")
    fake = FakeSystemd(path)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "200000")  # WatchdogSec=0.2: a ping every 0.1 s
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    yield fake
    fake.close()


def test_abstract_namespace_address() -> None:
    name = f"@uwbposed-test-{uuid.uuid4().hex}"
    fake = FakeSystemd(name)
    n = Notifier(name)
    try:
        assert n.send(READY=1, STATUS="multi\nline")
        assert fake.drain() == [{"READY": "1", "STATUS": "multi line"}]
    finally:
        n.close()
        fake.close()


def test_no_listener_is_not_an_error(tmp_path: Path) -> None:
    n = Notifier(str(tmp_path / "nobody"))
    assert not n.send(WATCHDOG=1)
    assert n.failed == 1
    n.close()


def test_watchdog_interval_from_env() -> None:
    me = str(os.getpid())
    assert watchdog_interval({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": me}) == 5.0
    assert watchdog_interval({"WATCHDOG_USEC": "10000000"}) == 5.0
    assert watchdog_interval({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": "1"}) is None  # not ours
    assert watchdog_interval({}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "soon"}) is None
    assert Notifier.from_env({}) is None


async def test_ready_watchdog_status_stopping(systemd: FakeSystemd, tmp_path: Path, tiny_model: Path) -> None:
    log = tmp_path / "a.uwblog"
    simulate(parse_script("up:1.5"), log, SimOptions(seed=2))
    cfg = parse_config({"source": {"replay": {"file": str(log), "speed": 1.0}},
                        "robots": [{"name": "c", "type": "console"}]})
    svc = Service(cfg, model=PostureModel.load(tiny_model))
    svc.components.append(notify_component)
    systemd.listen()
    assert await svc.run() == 0
    msgs = systemd.drain()
    assert msgs[0]["READY"] == "1"
    assert any(m.get("WATCHDOG") == "1" for m in msgs)
    assert msgs[-1]["STOPPING"] == "1"
    statuses = [m["STATUS"] for m in msgs if "STATUS" in m]
    assert any(s.startswith("posture up,") and "frames/s" in s and "robots 1/1 connected" in s for s in statuses)


async def test_no_watchdog_ping_when_a_robot_task_died(
    systemd: FakeSystemd, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    log = tmp_path / "a.uwblog"
    simulate(parse_script("standby:4"), log, SimOptions(seed=2))
    base = parse_config({"source": {"replay": {"file": str(log), "speed": 1.0}}})
    cfg = Config(base.root, [(DyingRobot, DyingConfig(name="d"))], None)
    svc = Service(cfg, use_model=False)

    def bug(now: float) -> str:
        raise ZeroDivisionError("a bug in the runner")  # a backend's own errors no longer end it

    monkeypatch.setattr(svc.runners[0], "desired", bug)
    svc.components.append(notify_component)
    systemd.listen()
    task = asyncio.create_task(svc.run())
    await eventually(lambda: "robot:d" in (svc.health() or ""))  # the runner dies at its first command
    before = len(systemd.drain())  # any ping from before the death was noticed
    await asyncio.sleep(0.5)
    pings = len([m for m in systemd.drain()[before:] if "WATCHDOG" in m])
    svc.stop_event.set()
    assert await task == 0
    assert pings == 0


def test_status_says_no_frames_rather_than_a_stale_posture(tmp_path: Path) -> None:
    from uwbposed.components.notify import status_text

    log = tmp_path / "a.uwblog"
    simulate(parse_script("standby:1"), log, SimOptions(seed=2))
    svc = Service(parse_config({"source": {"replay": str(log)}}), use_model=False)
    assert status_text(svc).startswith("posture none (no frames), 0.0 frames/s, robots 0/0 connected")
    svc.override("hover")
    assert status_text(svc).startswith("posture OVERRIDE hover")


def test_status_says_the_wearer_is_not_armed(tmp_path: Path) -> None:
    """`systemctl status` tells an operator why the robots wait: the wearer is not armed, and what
    arms them; once armed it shows the posture again."""
    from uwbposed.components.notify import status_text
    from uwbposed.model import DEFAULT_MODEL, PostureModel

    if not DEFAULT_MODEL.is_file():
        pytest.skip("no bundled models/default.onnx")
    log = tmp_path / "a.uwblog"
    simulate(parse_script("standby:1"), log, SimOptions(seed=2))
    svc = Service(parse_config({"source": {"replay": str(log)}}), model=PostureModel.load())
    assert status_text(svc).startswith("posture NOT ARMED (ctl arm, or stand still in standby)")
    stream = svc.pipeline.stream
    assert stream is not None and stream.arming is not None
    stream.arm()
    assert status_text(svc).startswith("posture NOT ARMED (arming)")
