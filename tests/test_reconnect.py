"""The one reconnect helper: what it says about a link that is not there, and when."""

from __future__ import annotations

import asyncio
import contextlib
from pathlib import Path

from structlog.testing import capture_logs

from tests.helpers import eventually
from uwbposed.backoff import Backoff, Reconnect
from uwbposed.clock import WallClock
from uwbposed.config import SerialConfig
from uwbposed.sources.serial import serial_forever


class _Log:
    def __init__(self) -> None:
        self.lines: list[tuple[str, str, dict[str, object]]] = []

    def __getattr__(self, level: str) -> object:
        return lambda event, **kw: self.lines.append((level, event, kw))


def test_first_failure_warns_then_debug_with_reminders_at_growing_intervals() -> None:
    now = [0.0]
    log = _Log()
    r = Reconnect(log, "source", Backoff(1.0, 1.0, jitter=0.0), remind_s=10.0, remind_max_s=40.0,
                  fields={"port": "/dev/x"}, clock=lambda: now[0])
    for _ in range(200):  # 200 s of one attempt a second
        assert r.failed("waiting for /dev/x (not present)") == 1.0
        now[0] += 1.0
    levels = [(lv, ev) for lv, ev, _ in log.lines]
    assert levels[0] == ("warning", "source_lost") and log.lines[0][2]["port"] == "/dev/x"
    reminders = [i for i, (_, ev) in enumerate(levels) if ev == "source_still_lost"]
    # 10 s after the loss, then 20, 40, 40, ... apart: never quiet, never a flood.
    assert reminders == [10, 30, 70, 110, 150, 190]
    assert all(levels[i][0] == "warning" for i in reminders)
    assert {lv for i, (lv, _) in enumerate(levels) if i and i not in reminders} == {"debug"}
    assert log.lines[reminders[1]][2]["attempts"] == 31
    assert r.succeeded() and log.lines[-1][:2] == ("info", "source_back")
    assert not r.succeeded()  # back once only
    assert r.backoff.failures == 0


def test_names_replace_events_and_none_is_silent() -> None:
    log = _Log()
    r = Reconnect(log, "robot", names={"lost": "robot_connect_failed", "back": None}, clock=lambda: 0.0)
    r.failed("refused")
    r.failed("refused")
    assert [ev for _, ev, _ in log.lines] == ["robot_connect_failed", "robot_retry"]
    r.succeeded()
    assert len(log.lines) == 2


async def test_a_serial_port_that_is_not_there_is_named_and_waited_for(tmp_path: Path) -> None:
    port = tmp_path / "ttyACM7"  # no such device
    cfg = SerialConfig(port=str(port), reconnect_min_s=0.01, reconnect_max_s=0.02)
    stop = asyncio.Event()

    async def run() -> None:
        async for _ in serial_forever(cfg, WallClock(), stop):
            pass

    with capture_logs() as logs:
        task = asyncio.create_task(run())
        try:
            await eventually(lambda: sum(e["event"] == "source_retry" for e in logs) >= 3)
        finally:
            stop.set()
            with contextlib.suppress(asyncio.CancelledError):
                await task
    lost = next(e for e in logs if e["event"] == "source_lost")
    assert lost["log_level"] == "warning"
    assert lost["error"] == f"waiting for {port} (not present): check the cable or the udev rule"
