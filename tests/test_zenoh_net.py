"""Across machines: wearers' postures and ranges on Zenoh, robots driven by another daemon.

Real Zenoh sessions on 127.0.0.1 (scouting off, explicit endpoints), real daemons (in this process,
and one ``uwbposed run`` subprocess that is killed), real ONNX models, stand-in Tellos on UDP.
The :class:`Hub` is a listening Zenoh peer that every daemon connects to as a client (what a
router or the base station's listening daemon is), and that can put raw payloads and liveliness
tokens of its own, to play a misbehaving publisher.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import math
import signal
import subprocess
import sys
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from tests.helpers import eventually
from tests.test_turtlebot4 import FAST_RECONNECT, free_port
from uwbposed.bus import (
    BadMessage,
    RangesEncoder,
    decode_posture,
    decode_ranges,
    encode_posture,
)
from uwbposed.config import ConfigError, parse_config
from uwbposed.devtools.simulate import SimOptions, parse_script, simulate
from uwbposed.devtools.standins import StandInTello
from uwbposed.model import PostureModel
from uwbposed.service import Service

UWBPOSED = [sys.executable, "-m", "uwbposed"]
FAST_SOURCE = {"reconnect_min_s": 0.05, "reconnect_max_s": 0.2, "connect_timeout_s": 0.5}


class Hub:
    """A listening Zenoh peer on 127.0.0.1 that can put raw payloads and declare tokens."""

    def __init__(self, port: int | None = None) -> None:
        self.endpoint = f"tcp/127.0.0.1:{port or free_port()}"
        self.session: Any = None
        self.tokens: dict[str, Any] = {}

    async def open(self) -> Hub:
        import zenoh

        def open_blocking() -> Any:
            cfg = zenoh.Config()
            cfg.insert_json5("mode", '"peer"')
            cfg.insert_json5("scouting/multicast/enabled", "false")
            cfg.insert_json5("listen/endpoints", json.dumps([self.endpoint]))
            return zenoh.open(cfg)

        self.session = await asyncio.to_thread(open_blocking)
        return self

    def put(self, key: str, payload: bytes | str) -> None:
        self.session.put(key, payload.encode() if isinstance(payload, str) else payload)

    def token(self, key: str, alive: bool = True) -> None:
        if alive:
            self.tokens[key] = self.session.liveliness().declare_token(key)
        else:
            self.tokens.pop(key).undeclare()

    async def close(self) -> None:
        def close_blocking() -> None:
            for t in self.tokens.values():
                t.undeclare()
            self.session.close()

        await asyncio.to_thread(close_blocking)


@contextlib.asynccontextmanager
async def hub(port: int | None = None) -> AsyncIterator[Hub]:
    h = await Hub(port).open()
    try:
        yield h
    finally:
        await h.close()


def follower(endpoint: str, wearer: str, robots: list[dict[str, Any]], take: str = "posture",
             **source: Any) -> dict[str, Any]:
    return {"source": {"zenoh": {"connect": [endpoint], "wearer": wearer, "take": take, **FAST_SOURCE, **source}},
            "robots": robots}


def tello(drone: StandInTello, name: str = "t", **extra: Any) -> dict[str, Any]:
    return {"name": name, "type": "tello", "local_port": 0, "host": drone.host, "port": drone.port, "state_port": None,
            "answer_timeout_s": 0.5, "reconnect_min_s": 0.05, "reconnect_max_s": 0.2, **extra}


def publisher(log: Path, wearer: str, endpoint: str, speed: float, **robot: Any) -> dict[str, Any]:
    return {"source": {"replay": {"file": str(log), "speed": speed}}, "wearer": wearer,
            "robots": [{"name": "bus", "type": "zenoh", "connect": [endpoint], **FAST_RECONNECT, **robot}]}


def rc(text: str) -> tuple[int, ...] | None:
    word, *vals = text.split()
    return tuple(int(v) for v in vals) if word == "rc" else None


async def stop(svc: Service, task: asyncio.Task[int]) -> None:
    svc.stop_event.set()
    assert await task == 0


# -- the encodings ----------------------------------------------------------------------------------
def test_ranges_round_trip_and_damage_is_refused_by_reason() -> None:
    pairs = ((2, 3), (2, 4), (3, 4))
    enc = RangesEncoder(pairs)
    values = np.array([1.25, 0.5, 17.0], dtype=np.float32)
    payload = enc.encode(1765689600.125, values)
    assert len(payload) == 10 + 6 * 3
    got = decode_ranges(payload)
    assert got.t == 1765689600.125 and got.pairs == pairs and got.values.tolist() == values.tolist()

    def reason(data: bytes) -> str:
        with pytest.raises(BadMessage) as e:
            decode_ranges(data)
        return e.value.reason

    assert reason(payload[:5]) == "truncated"
    assert reason(b"\x02" + payload[1:]) == "unknown_version"
    assert reason(payload[:-1]) == "bad_length"
    assert reason(payload + b"\x00") == "bad_length"
    assert reason(enc.encode(math.inf, values)) == "bad_time"
    assert reason(RangesEncoder(((2, 3), (2, 3), (3, 4))).encode(1.0, values)) == "bad_pairs"
    assert reason(payload[:10] + bytes([3, 2]) + payload[12:]) == "bad_pairs"  # a > b
    for bad in (np.nan, -1.0, 5000.0):
        assert reason(enc.encode(1.0, np.array([1.0, bad, 1.0], dtype=np.float32))) == "bad_distance"
    with pytest.raises(ValueError, match=r"node ids 0\.\.255"):
        RangesEncoder(((2, 300),))


def test_posture_json_is_checked_field_by_field() -> None:
    good = encode_posture(12.5, "left", 0.91234, "ann")
    assert json.loads(good) == {"t": 12.5, "posture": "left", "confidence": 0.9123, "wearer": "ann", "hold": None}
    assert decode_posture(good.encode()) == (12.5, "left", 0.9123, "ann", None)
    assert decode_posture(b'{"t": 3, "posture": null, "confidence": null, "extra": [1]}') == \
        (3.0, None, None, None, None)
    assert decode_posture(encode_posture(1, None, None, "ann", "land").encode()).hold == "land"

    def reason(data: bytes | str) -> str:
        with pytest.raises(BadMessage) as e:
            decode_posture(data.encode() if isinstance(data, str) else data)
        return e.value.reason

    assert reason(b"\xff\xfe") == "not_json"
    assert reason("{") == "not_json"
    assert reason("[1, 2]") == "not_an_object"
    assert reason('{"posture": "up"}') == "bad_time"
    assert reason('{"t": true, "posture": "up"}') == "bad_time"
    assert reason('{"t": NaN, "posture": "up"}') == "bad_time"
    assert reason('{"t": 1, "posture": "Fly!"}') == "unknown_posture"  # not a class name
    assert reason('{"t": 1, "posture": 7}') == "unknown_posture"
    assert decode_posture(b'{"t": 1, "posture": "climb"}').posture == "climb"  # a class of the wearer's own model
    assert reason('{"t": 1, "posture": "up", "confidence": 1.5}') == "bad_confidence"
    assert reason('{"t": 1, "posture": "up", "wearer": 5}') == "bad_wearer"
    assert reason(json.dumps({"t": 1, "pad": "x" * 2000})) == "too_large"
    assert reason('{"t": 1, "posture": "up", "hold": "fly"}') == "bad_hold"
    # Huge numbers anywhere in the object: refused by reason, never an exception of another kind.
    assert reason('{"t": ' + "9" * 400 + ', "posture": "up"}') == "huge_number"
    assert reason('{"t": 1, "posture": "up", "extra": -' + "9" * 21 + '}') == "huge_number"
    assert reason('{"t": 1e400, "posture": "up"}') == "huge_number"
    assert reason('{"t": 1, "confidence": ' + "1" * 900 + '}') == "huge_number"
    assert reason('{"t": Infinity, "posture": "up"}') == "bad_time"
    assert decode_posture(b'{"t": 12345678901234567890, "posture": "up"}').t == 12345678901234567890.0  # 20 digits


@pytest.mark.parametrize(("data", "words"), [
    ({"source": {"zenoh": {"connect": ["tcp/127.0.0.1:7447"]}}},
     "source.zenoh.wearer: name the wearer to follow"),
    ({"source": {"zenoh": {"connect": ["tcp/127.0.0.1:7447"], "wearer": "a"}}, "wearer": "b"},
     "source.zenoh.wearer: 'a' differs from the top-level wearer 'b'"),
    ({"source": {"zenoh": {"connect": ["tcp/127.0.0.1:7447"], "wearer": "a", "take": "frames"}}},
     "source.zenoh.take: "),
    ({"source": {"zenoh": {"connect": [], "wearer": "a"}}}, "source.zenoh.connect: a client needs an endpoint"),
    ({"source": {"zenoh": {"connect": ["tcp/127.0.0.1:7447"], "wearer": "a/b"}}}, "source.zenoh.wearer: "),
    ({"source": {"zenoh": {"connect": ["tcp/127.0.0.1:7447"], "wearer": "a"},
                 "serial": {"port": "/dev/ttyACM0"}}}, "source: give exactly one of"),
    ({"source": {"serial": {"port": "/dev/ttyACM0"}}, "wearer": "ann smith"}, "wearer: "),
    (follower("tcp/127.0.0.1:7447", "a", [{"name": "z", "type": "zenoh", "connect": ["tcp/127.0.0.1:7447"]}]),
     "robots.0: would publish as 'a', whom source.zenoh follows (a loop)"),
])
def test_bad_zenoh_source_settings_name_the_field(data: dict[str, Any], words: str) -> None:
    with pytest.raises(ConfigError) as e:
        parse_config(data)
    assert len(e.value.errors) == 1, e.value.errors
    assert e.value.errors[0].startswith(words), e.value.errors


def test_a_follower_may_republish_under_a_wearer_of_its_own() -> None:
    cfg = parse_config(follower("tcp/127.0.0.1:7447", "a", [
        {"name": "z", "type": "zenoh", "connect": ["tcp/127.0.0.1:7447"], "wearer": "a-relayed"}]))
    assert cfg.root.wearer == "a" and cfg.root.source.zenoh is not None and cfg.root.source.zenoh.wearer == "a"


# -- a misbehaving publisher ---------------------------------------------------------------------------
async def test_untrusted_postures_are_refused_and_counted_and_liveliness_decides() -> None:
    async with hub() as h:
        out = io.StringIO()
        svc = Service(parse_config(follower(h.endpoint, "ann", [{"name": "c", "type": "console", "stall_s": 5.0}])),
                      jsonl=out)
        assert svc.model is None  # postures need no model here
        task = asyncio.create_task(svc.run())
        remote = svc.remote
        assert remote is not None
        await eventually(lambda: remote.link.connected)
        key = "uwbposed/ann/posture"
        now = time.time()

        def msg(t: float, posture: str | None, **extra: Any) -> str:
            return json.dumps({"t": t, "posture": posture, "confidence": 0.9, "wearer": "ann", **extra})

        # Before the token: not taken. (Put again until it arrives: the hub may not know the
        # follower's subscriber yet when its session is up.)
        async with asyncio.timeout(15):
            while not remote.refused["not_alive"]:
                h.put(key, msg(now, "up"))
                await asyncio.sleep(0.1)
        h.token("uwbposed/ann/alive")
        await eventually(lambda: remote.alive)
        h.put(key, msg(now, "up"))
        await eventually(lambda: svc.runners[0].stats.last_action == "up")
        for payload in (b"not json", msg(now + 1, "Fly!"), msg(now - 10, "down"), msg(now + 3600, "down"),
                        msg(now + 1, "down", wearer="bob"), msg(now + 1, "down", pad="x" * 2000),
                        msg(now + 1, "down").replace(f"{now + 1}", "9" * 400)):
            h.put(key, payload)
        h.put(key, msg(now + 1, "forward"))  # in order after all that
        await eventually(lambda: svc.runners[0].stats.last_action == "forward")
        h.put(key, msg(now + 1, None))  # their daemon unsure, or its operator holding: hold here too
        await eventually(lambda: svc.runners[0].stats.last_action == "hold")
        status = svc.status()["remote"]
        assert status["received"] == 3
        assert status["refused"] == {"not_alive": 1, "not_json": 1, "unknown_posture": 1, "time_backwards": 1,
                                     "time_ahead": 1, "wrong_wearer": 1, "too_large": 1, "huge_number": 1}
        assert [c for r in map(json.loads, out.getvalue().splitlines()) if (c := r.get("command")) != "hold"] \
            == ["up", "forward"]  # nothing refused ever reached the robot

        # The token goes (the publisher died): safe at once, not stall_s (5 s) later.
        h.token("uwbposed/ann/alive", alive=False)
        await eventually(lambda: svc.runners[0].stats.fail_safe)
        assert svc.runners[0].stats.last_action == "hold" and not remote.alive
        # A new session of theirs may start its times over (a replay started again).
        h.token("uwbposed/ann/alive")
        await eventually(lambda: remote.alive)
        h.put(key, msg(now - 100, "left"))
        await eventually(lambda: svc.runners[0].stats.last_action == "left")
        assert svc.status()["wearers_seen"] == ["ann"]
        await stop(svc, task)


async def test_a_message_from_the_future_locks_nobody_out() -> None:
    """Unauthenticated (loopback): a message 4.5 s ahead passes max_ahead_s, but the wearer's next
    ones, behind it, are still taken: a last time in our future is no order to keep."""
    async with hub() as h:
        svc = Service(parse_config(follower(h.endpoint, "ann", [{"name": "c", "type": "console", "stall_s": 5.0}])))
        task = asyncio.create_task(svc.run())
        remote, runner = svc.remote, svc.runners[0]
        assert remote is not None
        h.token("uwbposed/ann/alive")
        await eventually(lambda: remote.alive)
        key = "uwbposed/ann/posture"
        h.put(key, encode_posture(time.time() + 4.5, "up", 0.9, "ann"))
        await eventually(lambda: runner.stats.last_action == "up")
        for _ in range(3):
            h.put(key, encode_posture(time.time(), "down", 0.9, "ann"))
            await asyncio.sleep(0.05)
        await eventually(lambda: remote.received >= 4 and runner.stats.last_action == "down")
        assert "time_backwards" not in remote.refused
        await stop(svc, task)


async def test_a_lost_bus_is_safe_at_once_and_reconnected_with_backoff() -> None:
    port = free_port()
    svc = Service(parse_config(follower(f"tcp/127.0.0.1:{port}", "ann", [{"name": "c", "type": "console"}])))
    task = asyncio.create_task(svc.run())
    remote, runner = svc.remote, svc.runners[0]
    assert remote is not None
    await eventually(lambda: remote.refused == {} and not remote.link.connected)  # nobody there yet: retrying
    for _ in range(2):  # the bus comes, goes, and comes back on the same endpoint
        async with hub(port) as h:
            h.token("uwbposed/ann/alive")
            await eventually(lambda: remote.alive)
            h.put("uwbposed/ann/posture", encode_posture(time.time(), "up", 0.9, "ann"))
            await eventually(lambda: runner.stats.last_action == "up" and not runner.stats.fail_safe)
        await eventually(lambda: not remote.link.connected and runner.stats.fail_safe)
        assert runner.stats.last_action == "hold" and not remote.alive
    await stop(svc, task)


async def test_a_token_reported_twice_is_still_lost_when_it_goes() -> None:
    """Zenoh reports the tokens on one key as one (two daemons of one wearer: one put, and one
    delete once both are gone); a put seen twice must not outlive the delete."""
    async with hub() as h:
        svc = Service(parse_config(follower(h.endpoint, "ann", [{"name": "c", "type": "console", "stall_s": 5.0}])))
        task = asyncio.create_task(svc.run())
        remote = svc.remote
        assert remote is not None
        h.token("uwbposed/ann/alive")
        await eventually(lambda: remote.alive)
        remote._on_alive("uwbposed/ann/alive", True)  # the history's put and the live one, both delivered
        h.token("uwbposed/ann/alive", alive=False)
        await eventually(lambda: not remote.alive)
        await stop(svc, task)


async def test_a_wearer_gone_quiet_is_a_stall() -> None:
    async with hub() as h:
        svc = Service(parse_config(follower(h.endpoint, "ann", [{"name": "c", "type": "console", "stall_s": 2.0}])))
        task = asyncio.create_task(svc.run())
        remote, runner = svc.remote, svc.runners[0]
        assert remote is not None
        h.token("uwbposed/ann/alive")
        await eventually(lambda: remote.alive)
        h.put("uwbposed/ann/posture", encode_posture(time.time(), "up", 0.9, "ann"))
        await eventually(lambda: runner.stats.last_action == "up")
        # Nothing more: the token is still there, but the posture goes stale after stall_s.
        await eventually(lambda: runner.stats.fail_safe)
        assert runner.stats.last_action == "hold" and remote.alive and remote.status()["silent_s"] >= 2.0
        await stop(svc, task)


# -- daemon A replays, daemon B flies; A dies -----------------------------------------------------------
def _publisher_file(tmp_path: Path, log: Path, model: Path, port: int) -> Path:
    cfg = {"source": {"replay": {"file": str(log), "speed": 1.0}}, "model": str(model), "wearer": "alice",
           "control": {"enabled": False},
           "robots": [{"name": "bus", "type": "zenoh", "mode": "peer", "listen": [f"tcp/127.0.0.1:{port}"],
                       "require_peer": False}]}
    path = tmp_path / "a.yaml"
    path.write_text(yaml.safe_dump(cfg), encoding="utf-8")
    return path


async def test_b_flies_a_stand_in_tello_on_as_postures_and_is_safe_once_a_dies(
        tmp_path: Path, tiny_model: Path) -> None:
    log = tmp_path / "a.uwblog"
    simulate(parse_script("standby:4,takeoff:4,forward:60"), log, SimOptions(seed=3))
    port = free_port()
    with (tmp_path / "a.stderr").open("wb") as err:
        a = await asyncio.create_subprocess_exec(
            *UWBPOSED, "run", "--config", str(_publisher_file(tmp_path, log, tiny_model, port)),
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err)
    try:
        async with StandInTello() as drone:
            out = io.StringIO()
            svc = Service(parse_config(follower(f"tcp/127.0.0.1:{port}", "alice", [tello(drone)])), jsonl=out)
            task = asyncio.create_task(svc.run())
            forward = (0, 40, 0, 0)
            await eventually(lambda: sum(rc(c) == forward for c in drone.commands()) >= 3, timeout_s=60)
            assert drone.commands("takeoff") == ["takeoff"]
            assert svc.status()["remote"]["alive"] and svc.status()["wearers_seen"] == ["alice"]
            a.send_signal(signal.SIGKILL)  # no shutdown: its last word was "forward"
            await a.wait()
            killed_at = len(drone.received)
            runner = svc.runners[0]
            await eventually(lambda: runner.stats.fail_safe and runner.stats.last_action == "hover")
            assert not svc.status()["remote"]["alive"]
            await eventually(lambda: len(drone.received) > killed_at + 3)  # the hover streams on
            after = [rc(c) for c in drone.commands()[killed_at:]]
            # At most the setpoints already on their way, then hover and only hover.
            first_hover = after.index((0, 0, 0, 0))
            assert set(after[:first_hover]) <= {forward}
            assert set(after[first_hover:]) == {(0, 0, 0, 0)}
            assert runner.stats.errors == 0
            await stop(svc, task)
    finally:
        if a.returncode is None:
            a.kill()
            await a.wait()


# -- two wearers, two robots, one bus -----------------------------------------------------------------
async def test_two_wearers_on_one_bus_drive_two_robots_without_crosstalk(tmp_path: Path, tiny_model: Path) -> None:
    logs = {}
    for wearer, script, seed in (("alice", "standby:3,takeoff:3,up:6,standby:1", 11),
                                 ("bob", "standby:3,takeoff:3,down:6,standby:1", 12)):
        logs[wearer] = tmp_path / f"{wearer}.uwblog"
        simulate(parse_script(script), logs[wearer], SimOptions(seed=seed))
    model = PostureModel.load(tiny_model)
    async with hub() as h, StandInTello() as drone_a, StandInTello() as drone_b:
        # One daemon per robot on the robot host: alice's postures for one, bob's ranges
        # (classified here) for the other.
        fa = Service(parse_config(follower(h.endpoint, "alice", [tello(drone_a, "ta")])))
        fb = Service(parse_config(follower(h.endpoint, "bob", [tello(drone_b, "tb")], take="ranges")), model=model)
        followers = [asyncio.create_task(fa.run()), asyncio.create_task(fb.run())]
        for f in (fa, fb):
            assert f.remote is not None
            await eventually(lambda f=f: f.remote.link.connected)  # type: ignore[union-attr]
        # One daemon per wearer, each with its listener (a replay here).
        pa = Service(parse_config(publisher(logs["alice"], "alice", h.endpoint, 2.0)), model=model)
        pb = Service(parse_config(publisher(logs["bob"], "bob", h.endpoint, 2.0)), model=model)
        pub_a, pub_b = asyncio.create_task(pa.run()), asyncio.create_task(pb.run())
        await eventually(lambda: set(fa.status()["wearers_seen"]) == {"alice", "bob"}, timeout_s=30)
        assert await pub_a == 0 and await pub_b == 0
        await eventually(lambda: fa.runners[0].stats.fail_safe and fb.runners[0].stats.fail_safe)
        for f, task in zip((fa, fb), followers, strict=True):
            await stop(f, task)
    assert pb.status()["robots"]["bus"]["ranges_sent"] > 0
    # (bob's first heartbeats, which bob's follower reads for the hold, may outrun his token)
    assert fb.status()["remote"]["received"] > 0 and set(fb.status()["remote"]["refused"]) <= {"not_alive"}
    climbs = {rc(c) for c in drone_a.commands() if rc(c)}
    sinks = {rc(c) for c in drone_b.commands() if rc(c)}
    assert drone_a.commands("takeoff") == ["takeoff"] and drone_b.commands("takeoff") == ["takeoff"]
    assert (0, 0, 40, 0) in climbs and (0, 0, -40, 0) not in climbs  # alice's up, never bob's down
    assert (0, 0, -40, 0) in sinks and (0, 0, 40, 0) not in sinks



async def test_the_live_view_lists_the_wearers_on_the_bus() -> None:
    import aiohttp

    from uwbposed.components.ui.server import UiServer

    async with hub() as h:
        svc = Service(parse_config(follower(h.endpoint, "ann", [{"name": "c", "type": "console"}])))
        task = asyncio.create_task(svc.run())
        for wearer in ("ann", "bob"):
            h.token(f"uwbposed/{wearer}/alive")
        async with UiServer(svc, "127.0.0.1:0") as ui, aiohttp.ClientSession() as http:
            assert ui.url is not None
            await eventually(lambda: svc.status()["wearers_seen"] == ["ann", "bob"])
            async with http.get(ui.url + "api/status") as r:
                s = await r.json()
            async with http.get(ui.url + "static/app.js") as r:
                page = await r.text()
        assert s["wearers_seen"] == ["ann", "bob"] and s["wearer"] == "ann"
        assert s["remote"]["wearer"] == "ann" and s["remote"]["alive"] is True and s["remote"]["take"] == "posture"
        assert "wearers_seen" in page  # the page shows them
        h.token("uwbposed/bob/alive", alive=False)
        await eventually(lambda: svc.status()["wearers_seen"] == ["ann"])
        await stop(svc, task)


def test_replaying_a_recording_with_a_followers_config_replays_it(demo_log: Path, tiny_model: Path) -> None:
    svc = Service(parse_config(follower("tcp/127.0.0.1:7447", "ann", [{"name": "c", "type": "console"}])),
                  replay=demo_log, model=PostureModel.load(tiny_model))
    assert svc.remote is None and svc.replay == demo_log and svc.runners[0].grid_hz is None
