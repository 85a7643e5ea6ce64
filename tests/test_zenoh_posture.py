"""The ``zenoh`` posture publisher against a real Zenoh session on 127.0.0.1 (scouting off)."""

from __future__ import annotations

import asyncio
import json
from typing import Any

import pytest

from tests.test_turtlebot4 import FAST_RECONNECT, bus, eventually, free_port
from uwbposed.clock import VirtualClock
from uwbposed.config import ConfigError, parse_config
from uwbposed.robots.runner import PostureMailbox, RobotRunner
from uwbposed.robots.zenoh_posture import ZenohPostureRobot
from uwbposed.types import POSTURES, Posture

KEY = "uwbposed/posture"


def make_robot(**cfg: Any) -> tuple[ZenohPostureRobot, list[str]]:
    config = parse_config({"source": {"serial": {"port": "/dev/null"}},
                           "robots": [{"name": "bus", "type": "zenoh", **cfg}]})
    emitted: list[str] = []
    return ZenohPostureRobot(config.robots[0][1], emitted.append), emitted  # type: ignore[arg-type]


async def test_posture_json_arrives_on_the_wearers_key_with_t_always_set() -> None:
    key = "uwbposed/w2/posture"
    async with bus(keys=(key,)) as b:
        robot, emitted = make_robot(connect=[b.endpoint], wearer="w2")
        robot.clock = VirtualClock(10.0)  # what its runner gives it
        await robot.connect()
        await robot.perform("unsure", None, repeat=False)  # before the first posture: the clock's time
        await robot.perform("forward", Posture(12.5, "forward", "forward", 0.97123), repeat=False)
        await robot.perform("unsure", Posture(13.0, None, "left", 0.41), repeat=False)
        await robot.perform("unsure", Posture(12.9, None, None, 0.0), repeat=True)  # never back in time
        await b.wait_for(lambda: len(b.received[key]) >= 4)
        await robot.close()
    got = [json.loads(p) for p in b.received[key]]
    assert got == [
        {"t": 10.0, "posture": None, "confidence": None, "wearer": "w2", "hold": None},
        {"t": 12.5, "posture": "forward", "confidence": 0.9712, "wearer": "w2", "hold": None},
        {"t": 13.0, "posture": None, "confidence": 0.41, "wearer": "w2", "hold": None},
        {"t": 13.0, "posture": None, "confidence": 0.0, "wearer": "w2", "hold": None},
    ]
    assert [json.loads(e) for e in emitted] == got  # the jsonl shows the exact text sent
    assert robot.status()["key"] == key


def test_the_key_defaults_to_the_wearers_and_key_overrides_it() -> None:
    assert make_robot(connect=["tcp/127.0.0.1:7447"])[0].key == "uwbposed/posture"  # no wearer
    robot, _ = make_robot(connect=["tcp/127.0.0.1:7447"], wearer="ann")
    assert (robot.key, robot.ranges_key) == ("uwbposed/ann/posture", "uwbposed/ann/ranges")
    robot, _ = make_robot(connect=["tcp/127.0.0.1:7447"], wearer="ann", key="team/postures", ranges=False)
    assert (robot.key, robot.ranges_key) == ("team/postures", None)


async def test_changes_at_once_and_heartbeat_at_rate_on_log_time() -> None:
    """On the virtual clock: a change goes out at its frame's time, repeats at rate_hz."""
    async with bus(keys=("team/postures",)) as b:
        robot, emitted = make_robot(connect=[b.endpoint], key="team/postures", rate_hz=1.0, stall_s=5.0)
        clock, mailbox = VirtualClock(100.0), PostureMailbox()
        runner = RobotRunner(robot, clock, mailbox)
        task = asyncio.create_task(runner.run())
        await eventually(lambda: runner.stats.connected)
        t = 100.0
        for i in range(60):  # 15 Hz frames: 2 s of "up", then 2 s of "down"
            t = 100.0 + i / 15
            await clock.advance(t)
            mailbox.put(Posture(t, "up" if i < 30 else "down", None, 0.9), t)
            for _ in range(3):
                await asyncio.sleep(0)
        mailbox.stop()
        await task
        await runner.shutdown(asyncio.get_running_loop().time() + 30)
        await b.wait_for(lambda: len(b.received["team/postures"]) >= len(emitted))
    got = [json.loads(p) for p in b.received["team/postures"]]
    # "unsure" before the first posture, "up" at once at its frame's time, then heartbeats, "down"
    # at once, and the safe "unsure" on shutdown.
    changes = [g for i, g in enumerate(got) if i == 0 or g["posture"] != got[i - 1]["posture"]]
    assert [c["posture"] for c in changes] == [None, "up", "down", None]
    assert changes[1]["t"] == pytest.approx(100.0) and changes[2]["t"] == pytest.approx(102.0)
    assert 2 <= sum(g["posture"] == "up" for g in got) <= 3  # 2 s at 1 Hz
    assert 2 <= sum(g["posture"] == "down" for g in got) <= 3


def test_actions_report_every_posture_and_unsure_is_safe() -> None:
    robot, _ = make_robot(connect=["tcp/127.0.0.1:7447"])
    assert ZenohPostureRobot.validate_mapping(robot.config) == {p: p for p in POSTURES}
    assert ZenohPostureRobot.SAFE_ACTION == "unsure"
    # 10 Hz: a daemon driving robots from the stream is safe stall_s (0.5 s) after its last message.
    assert robot.config.rate_hz == 10.0 and robot.key == KEY


@pytest.mark.parametrize(("cfg", "field", "words"), [
    ({"key": "/uwbposed/posture"}, "key", "may not start or end with '/'"),
    ({"key": "uwbposed/**"}, "key", "may not contain"),
    ({"mode": "router"}, "mode", "'client' or 'peer'"),
    ({"wearer": "a/b"}, "wearer", "may not contain '/'"),
    ({"wearer": "a b"}, "wearer", "may not contain spaces"),
    ({"connect": [], "mode": "peer"}, "connect", "a peer needs endpoints"),
])
def test_bad_settings_name_the_field(cfg: dict[str, Any], field: str, words: str) -> None:
    with pytest.raises(ConfigError) as e:
        make_robot(**{"connect": ["tcp/127.0.0.1:7447"], **cfg})
    assert len(e.value.errors) == 1, e.value.errors
    assert e.value.errors[0].startswith(f"robots.0.{field}: ") and words in e.value.errors[0]


async def test_listening_peer_publisher_reaches_a_late_subscriber() -> None:
    """A peer that listens (require_peer off) is up with nobody there, and serves who comes."""
    import zenoh

    port = free_port()
    robot, _ = make_robot(mode="peer", listen=[f"tcp/127.0.0.1:{port}"], connect=[], require_peer=False,
                          **FAST_RECONNECT)
    await robot.connect()
    await robot.perform("standby", None, repeat=False)  # nobody there yet: fine, not an error
    loop, got = asyncio.get_running_loop(), asyncio.Queue[bytes]()

    def open_subscriber() -> tuple[Any, Any]:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"client"')
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        session = zenoh.open(cfg)
        sub = session.declare_subscriber(
            KEY, lambda s: loop.call_soon_threadsafe(got.put_nowait, bytes(s.payload.to_bytes())))
        return session, sub

    session, sub = await asyncio.to_thread(open_subscriber)
    try:
        async with asyncio.timeout(30):
            while got.empty():
                await robot.perform("left", Posture(1.0, "left", "left", 1.0), repeat=True)
                await asyncio.sleep(0.05)
        assert json.loads(await got.get())["posture"] == "left"
    finally:
        await asyncio.to_thread(lambda: (sub.undeclare(), session.close()))
        await robot.close()
