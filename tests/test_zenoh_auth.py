"""The authenticated posture bus: only the wearer's own daemon moves a robot.

Real Zenoh sessions on 127.0.0.1: the :class:`tests.test_zenoh_net.Hub` (a listening peer) is the
bus and plays the rogue process on it, with raw puts, forged envelopes and tokens of its own; the
wearer is a real ``zenoh`` robot sealing with its key; the follower a real daemon flying a
stand-in Tello over UDP. No timing is asserted: each test waits for the event it checks.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import os
import shutil
import subprocess
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest
from structlog.testing import capture_logs

from tests.helpers import eventually
from tests.test_etc import ETC
from tests.test_turtlebot4 import FAST_RECONNECT, free_port
from tests.test_zenoh_net import Hub, follower, hub, publisher, rc, stop, tello
from uwbposed.bus import MAX_LISTED, Sealer, load_key, make_key
from uwbposed.config import ConfigError, parse_config
from uwbposed.devtools.simulate import SimOptions, parse_script, simulate
from uwbposed.devtools.standins import StandInTello
from uwbposed.model import PostureModel
from uwbposed.robots.zenoh_posture import ZenohPostureRobot
from uwbposed.service import Service
from uwbposed.types import Posture

POSTURE = "uwbposed/w1/posture"
HOVER, TAKEOFF, FORWARD = (0, 0, 0, 0), "takeoff", (0, 40, 0, 0)


def key_file(tmp: Path, name: str = "w1.key") -> Path:
    path = tmp / name
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(make_key())
    return path


def posture_json(posture: str | None, t: float | None = None, **extra: Any) -> bytes:
    return json.dumps({"t": time.time() if t is None else t, "posture": posture, "confidence": 0.9,
                       "wearer": "w1", **extra}).encode()


class Wearer:
    """The wearer's daemon's ``zenoh`` robot, sending one posture at 10 Hz as its runner would."""

    def __init__(self, endpoint: str | None, key: Path | None, **robot: Any) -> None:
        """``robot``: more of the robot's settings (``endpoint`` None: they say where it is)."""
        config = parse_config({"source": {"serial": {"port": "/dev/null"}}, "wearer": "w1", "robots": [
            {"name": "bus", "type": "zenoh", "wearer": "w1", **({"connect": [endpoint]} if endpoint else {}),
             **FAST_RECONNECT, **({"key_file": str(key)} if key else {}), **robot}]})
        self.robot = ZenohPostureRobot(config.robots[0][1], lambda _: None)  # type: ignore[arg-type]
        self.state: str | None = "standby"
        self._task: asyncio.Task[None] | None = None

    async def start(self) -> Wearer:
        await self.robot.connect()
        self._task = asyncio.create_task(self._beat())
        return self

    async def _beat(self) -> None:
        while True:
            s = self.state
            with contextlib.suppress(ConnectionError):  # between a close and a connect
                await self.robot.perform(s or "unsure", Posture(time.time(), s, s, 0.9), repeat=True)
            await asyncio.sleep(0.1)

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
        await self.robot.close()


@contextlib.asynccontextmanager
async def wearer(endpoint: str, key: Path | None) -> AsyncIterator[Wearer]:
    w = await Wearer(endpoint, key).start()
    try:
        yield w
    finally:
        await w.close()


def capture(h: Hub, key: str) -> list[tuple[bytes, bytes | None]]:
    """Every sample on ``key`` the rogue sees, with its attachment (to replay them)."""
    got: list[tuple[bytes, bytes | None]] = []

    def on(sample: Any) -> None:
        att = sample.attachment
        got.append((sample.payload.to_bytes(), att.to_bytes() if att is not None else None))

    h.tokens[f"sub:{key}"] = h.session.declare_subscriber(key, on)
    return got


# -- the config ---------------------------------------------------------------------------------------
def test_a_bus_beyond_loopback_needs_a_key_or_insecure_in_so_many_words(tmp_path: Path) -> None:
    def errors(**src: Any) -> list[str]:
        try:
            parse_config({"source": {"zenoh": {"wearer": "w1", **src}}, "robots": [{"name": "c", "type": "console"}]})
        except ConfigError as e:
            return e.errors
        return []

    assert errors(connect=["tcp/127.0.0.1:7447"]) == []  # loopback: tests, one machine
    assert errors(mode="peer", listen=["tcp/[::1]:7447"]) == []
    (e,) = errors(connect=["tcp/192.168.1.30:7447"])
    assert e.startswith("source.zenoh.insecure: an unauthenticated posture bus beyond loopback "
                        "(tcp/192.168.1.30:7447)") and "key_file" in e
    (e,) = errors(connect=["tcp/127.0.0.1:7447"], scouting=True)
    assert e.startswith("source.zenoh.insecure: ") and "(scouting)" in e
    assert errors(connect=["tcp/192.168.1.30:7447"], insecure=True) == []
    assert errors(connect=["tcp/192.168.1.30:7447"], key_file=str(key_file(tmp_path))) == []
    # The publisher's side: the documented Pi listens on every interface.
    with pytest.raises(ConfigError) as ce:
        parse_config({"source": {"serial": {"port": "/dev/null"}}, "wearer": "w1", "robots": [
            {"name": "bus", "type": "zenoh", "mode": "peer", "listen": ["tcp/0.0.0.0:7447"]}]})
    assert len(ce.value.errors) == 1 and ce.value.errors[0].startswith("robots.0.insecure: ")


def test_a_key_file_open_to_others_or_no_key_is_refused_in_one_line(tmp_path: Path) -> None:
    good = key_file(tmp_path)
    assert len(load_key(good)) == 32
    cases = {"open": (make_key(), 0o640), "short": ("abcd\n", 0o600), "not_hex": ("not a key\n", 0o600)}
    for name, (text, mode) in cases.items():
        (tmp_path / name).write_text(text)
        (tmp_path / name).chmod(mode)
    base = {"source": {"zenoh": {"wearer": "w1", "connect": ["tcp/192.168.1.30:7447"]}}, "robots": []}

    def error(path: str) -> str:
        base["source"]["zenoh"]["key_file"] = path  # type: ignore[index]
        with pytest.raises(ConfigError) as e:
            parse_config(base, base_dir=tmp_path)
        (line,) = e.value.errors
        assert "\n" not in line
        return line

    assert error("open") == (f"source.zenoh.key_file: the key file {tmp_path / 'open'} is open to group or "
                             f"others (mode 0640): chmod 600 {tmp_path / 'open'}")
    assert "holds 2 bytes: a key is 32 or more" in error("short")
    assert "holds no hex key (make one: uwbposed bus-key" in error("not_hex")
    assert "cannot read the key file" in error("missing")
    base["source"]["zenoh"]["key_file"] = "w1.key"  # type: ignore[index]
    assert parse_config(base, base_dir=tmp_path).root.source.zenoh.key_file == good  # type: ignore[union-attr]


def test_bus_key_makes_an_owner_only_key_and_never_overwrites(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    from uwbposed.cli import main

    path = tmp_path / "w1.key"
    assert main(["bus-key", str(path)]) == 0
    assert path.stat().st_mode & 0o777 == 0o600 and len(load_key(path)) == 32
    first = path.read_bytes()
    assert main(["bus-key", str(path)]) == 73  # EX_CANTCREAT
    assert path.read_bytes() == first
    assert capsys.readouterr().err.count("\n") == 1


# -- a rogue on the bus ---------------------------------------------------------------------------------
async def test_a_rogue_without_the_key_moves_nothing(tmp_path: Path) -> None:
    """No real wearer: a rogue's token and postures (bare, forged, huge) never fly the drone."""
    key = key_file(tmp_path)
    other = load_key(key_file(tmp_path, "other.key"))
    async with hub() as h, StandInTello() as drone:
        svc = Service(parse_config(follower(h.endpoint, "w1", [tello(drone)], key_file=str(key))))
        task = asyncio.create_task(svc.run())
        remote = svc.remote
        assert remote is not None
        await eventually(lambda: remote.link.connected and drone.commands("command"))
        h.token("uwbposed/w1/alive")
        h.token("uwbposed/w1/alive/0011223344556677")
        h.token("uwbposed/w1/alive/0011223344556677.00112233445566778899aabbccddeeff")
        forger = Sealer(other)  # sealed, but with a key that is not the wearer's
        h.token(forger.token_key("w1"))
        with capture_logs() as logs:
            async with asyncio.timeout(30):
                while not {"unauthenticated", "bad_envelope", "bad_mac", "bad_token"} <= set(remote.refused):
                    for posture in ("standby", "takeoff", "forward"):
                        payload = posture_json(posture)
                        h.put(POSTURE, payload)
                        h.session.put(POSTURE, payload, attachment=b"\x01" + bytes(9))
                        h.session.put(POSTURE, payload, attachment=forger.seal(POSTURE, payload))
                        h.session.put(POSTURE, b'{"t": ' + b"9" * 400 + b', "posture": "forward"}')
                    await asyncio.sleep(0.05)
        assert not remote.alive and remote.received == 0
        assert remote.refused["bad_token"] == 4
        assert not [e for e in logs if e["log_level"] in ("error", "critical")]
        assert drone.commands("takeoff") == [] and {rc(c) for c in drone.commands("rc")} <= {HOVER}
        await stop(svc, task)


async def test_the_real_wearer_is_followed_and_no_lie_locks_it_out(tmp_path: Path) -> None:
    key = key_file(tmp_path)
    secret = load_key(key)
    async with hub() as h, StandInTello() as drone:
        svc = Service(parse_config(follower(h.endpoint, "w1", [tello(drone)], key_file=str(key))))
        task = asyncio.create_task(svc.run())
        remote, runner = svc.remote, svc.runners[0]
        assert remote is not None
        await eventually(lambda: remote.link.connected)
        seen = capture(h, POSTURE)
        async with wearer(h.endpoint, key) as w:
            await eventually(lambda: remote.alive and runner.stats.last_action == "hover", 30)
            w.state = "takeoff"
            await eventually(lambda: drone.commands("takeoff") == ["takeoff"], 30)
            w.state = "forward"
            await eventually(lambda: rc(drone.commands()[-1]) == FORWARD, 30)
            # Sealed with the real key by a clock 4.5 s ahead, or 10 s behind (an old capture), a
            # capture replayed at once, a bare message from far ahead: refused, each by its reason.
            ahead, old = Sealer(secret, lambda: time.time() + 4.5), Sealer(secret, lambda: time.time() - 10)
            for sealer, reason in ((ahead, "future"), (old, "stale")):
                payload = posture_json("backward", time.time() + 4.5)
                h.session.put(POSTURE, payload, attachment=sealer.seal(POSTURE, payload))
                await eventually(lambda reason=reason: remote.refused[reason] >= 1)  # type: ignore[misc]
            payload, attachment = [m for m in seen if m[1] and m[1][1:9] == w.robot._sealer.sid][-1]
            h.session.put(POSTURE, payload, attachment=attachment)
            await eventually(lambda: remote.refused["replay"] >= 1)
            h.put(POSTURE, posture_json("backward", time.time() + 4.5))
            await eventually(lambda: remote.refused["unauthenticated"] >= 1)
            # The real wearer goes on being taken: nothing was refused for going back in time.
            n = remote.received
            w.state = "standby"
            await eventually(lambda: remote.received >= n + 20 and runner.stats.last_action == "hover")
            assert "time_backwards" not in remote.refused and "old_session" not in remote.refused
            assert {rc(c) for c in drone.commands("rc")} <= {HOVER, FORWARD}  # never backward
            # Their daemon restarts: a new session with a later start replaces the old; the old
            # one's messages (a fresh capture) are refused from then on.
            before = [m for m in seen if m[1] and m[1][1:9] == w.robot._sealer.sid][-1]
            await w.robot.close()
            await w.robot.connect()
            await eventually(lambda: remote.alive and remote.status()["session"] == w.robot._sealer.sid.hex())
            h.session.put(POSTURE, before[0], attachment=before[1])
            await eventually(lambda: remote.refused["old_session"] + remote.refused["stale"] >= 1)
        await stop(svc, task)


async def test_a_rogue_token_never_keeps_a_dead_wearer_alive(tmp_path: Path) -> None:
    """A copy of the real token (and a bare one) held by a rogue: the wearer still goes lost once
    its daemon's messages stop, and the robot is safe."""
    key = key_file(tmp_path)
    async with hub() as h, StandInTello() as drone:
        svc = Service(parse_config(follower(h.endpoint, "w1", [tello(drone, stall_s=5.0)], key_file=str(key))))
        task = asyncio.create_task(svc.run())
        remote, runner = svc.remote, svc.runners[0]
        assert remote is not None
        await eventually(lambda: remote.link.connected)
        with capture_logs() as logs:  # all along: on a loaded machine the wearer may be lost (and back) before
            w = await Wearer(h.endpoint, key).start()
            await eventually(lambda: remote.alive, 30)
            assert w.robot.alive_key is not None
            h.token(w.robot.alive_key)  # the rogue holds the very same token
            h.token("uwbposed/w1/alive")
            w.state = "takeoff"
            await eventually(lambda: drone.commands("takeoff") == ["takeoff"], 30)
            w.state = "forward"
            await eventually(lambda: rc(drone.commands()[-1]) == FORWARD, 30)
            await w.close()  # the wearer's daemon is gone; its token lives on in the rogue's copy
            await eventually(lambda: not remote.alive and runner.stats.fail_safe, 30)
        lost = [e["reason"] for e in logs if e["event"] == "remote_wearer_lost"]
        assert lost and lost[-1] == "no authenticated message for 1 s", lost
        n = len(drone.received)
        await eventually(lambda: len(drone.received) > n + 3)
        assert rc(drone.commands()[-1]) == HOVER  # long before stall_s (5 s)
        await stop(svc, task)


# -- the operator's hold, across machines --------------------------------------------------------------
async def test_followers_obey_the_wearers_operator(tmp_path: Path, tiny_model: Path) -> None:
    """``ctl hover`` / ``land`` / ``resume`` on the wearer's daemon: a follower's drone hovers,
    lands and flies on with it; the follower's own resume does not lift the wearer's hold."""
    key = key_file(tmp_path)
    log = tmp_path / "w1.uwblog"
    simulate(parse_script("standby:4,takeoff:4,forward:120"), log, SimOptions(seed=3))
    model = PostureModel.load(tiny_model)
    async with hub() as h, StandInTello() as drone:
        out = io.StringIO()
        fol = Service(parse_config(follower(h.endpoint, "w1", [tello(drone)], key_file=str(key))), jsonl=out)
        fol_task = asyncio.create_task(fol.run())
        assert fol.remote is not None
        await eventually(lambda: fol.remote.link.connected)  # type: ignore[union-attr]
        pub = Service(parse_config(publisher(log, "w1", h.endpoint, 1.0, key_file=str(key))), model=model)
        pub_task = asyncio.create_task(pub.run())
        runner = fol.runners[0]
        await eventually(lambda: rc(drone.commands()[-1]) == FORWARD, 60)
        pub.override("hover")
        await eventually(lambda: runner.mailbox.override == "hover" and rc(drone.commands()[-1]) == HOVER)
        assert fol.status()["remote"]["hold"] == "hover"
        fol.override("resume")  # the follower's operator cannot lift the wearer's operator's hold
        await asyncio.sleep(0.3)
        assert runner.mailbox.override == "hover" and rc(drone.commands()[-1]) == HOVER
        pub.override("resume")
        await eventually(lambda: runner.mailbox.override is None and rc(drone.commands()[-1]) == FORWARD)
        pub.override("land")
        await eventually(lambda: "land" in drone.commands())
        assert runner.mailbox.override == "land"
        pub.override("resume")
        await eventually(lambda: runner.mailbox.override is None)
        pub.stop_event.set()
        assert await pub_task == 0
        await stop(fol, fol_task)


# -- a flood of tokens ----------------------------------------------------------------------------------
async def test_a_flood_of_tokens_bounds_the_status_and_keeps_the_wearer(tmp_path: Path) -> None:
    key = key_file(tmp_path)
    n = 2000
    async with hub() as h:
        svc = Service(parse_config(follower(h.endpoint, "w1", [{"name": "c", "type": "console"}],
                                            key_file=str(key))))
        task = asyncio.create_task(svc.run())
        remote = svc.remote
        assert remote is not None
        await eventually(lambda: remote.link.connected)
        async with wearer(h.endpoint, key):
            await eventually(lambda: remote.alive, 30)
            await asyncio.to_thread(lambda: [h.token(f"uwbposed/r{i}/alive") for i in range(n)])
            # Tokens past the follower's bound are counted (unlisted), or dropped unseen in the flood.
            await eventually(lambda: svc.status()["wearers_unlisted"] + remote.refused["token_overflow"]
                             + remote.link.dropped()["token_overflow"] >= n + 1 - MAX_LISTED, 60)
            status = svc.status()
            assert len(status["wearers_seen"]) == MAX_LISTED and remote.alive
            assert len(json.dumps(status)) < 16_000
        await stop(svc, task)



# -- zenoh's own transport security: the hardened set-up on 127.0.0.1 -------------------------------
def make_certificates(d: Path) -> None:
    """A CA and a certificate of it for each of pi, base-station and rogue (names for localhost)."""
    def run(*cmd: str) -> None:
        subprocess.run(["openssl", *cmd], cwd=d, check=True, capture_output=True)

    run("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-keyout", "ca.key",
        "-out", "ca.pem", "-days", "2", "-subj", "/CN=test CA")
    (d / "san.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    for name in ("pi", "base-station", "rogue"):
        run("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-keyout", f"{name}.key",
            "-out", f"{name}.csr", "-subj", f"/CN={name}")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
            "-out", f"{name}.pem", "-days", "2", "-extfile", "san.ext")


def hardened_json5(d: Path, side: str) -> Path:
    """The example's json5 (etc/hardened/) with this test's certificate paths."""
    text = (ETC / "hardened" / f"{side}-zenoh.json5").read_text(encoding="utf-8")
    for name in ("ca", "pi", "base"):
        text = text.replace(f"/etc/uwbposed/tls/{name}.", f"{d}/{'base-station' if name == 'base' else name}.")
    path = d / f"{side}-zenoh.json5"
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl makes the test certificates")
async def test_the_hardened_set_up_keeps_a_rogue_with_a_certificate_off_the_bus(tmp_path: Path) -> None:
    """mTLS and access control of etc/hardened/: the base station follows the Pi; a process with
    a certificate of the same CA but another name reaches nobody; one without cannot connect."""
    import zenoh

    make_certificates(tmp_path)
    key = key_file(tmp_path)
    port = free_port()
    w = await Wearer(None, key, mode="peer", listen=[f"tls/127.0.0.1:{port}"], require_peer=False,
                     zenoh_config=str(hardened_json5(tmp_path, "pi"))).start()
    try:
        svc = Service(parse_config(follower(f"tls/localhost:{port}", "w1", [{"name": "c", "type": "console"}],
                                            key_file=str(key), zenoh_config=str(hardened_json5(tmp_path, "base")))))
        task = asyncio.create_task(svc.run())
        remote = svc.remote
        assert remote is not None
        await eventually(lambda: remote.alive and remote.received > 0, 30)

        def client(cert: str | None) -> Any:
            c = zenoh.Config()
            c.insert_json5("mode", '"client"')
            c.insert_json5("scouting/multicast/enabled", "false")
            c.insert_json5("connect/endpoints", json.dumps([f"tls/localhost:{port}"]))
            tls: dict[str, Any] = {"root_ca_certificate": str(tmp_path / "ca.pem"), "enable_mtls": True}
            if cert:
                tls |= {"connect_certificate": str(tmp_path / f"{cert}.pem"),
                        "connect_private_key": str(tmp_path / f"{cert}.key")}
            c.insert_json5("transport/link/tls", json.dumps(tls))
            return zenoh.open(c)

        with pytest.raises(zenoh.ZError):
            await asyncio.to_thread(client, None)
        rogue = await asyncio.to_thread(client, "rogue")
        try:
            for _ in range(20):
                rogue.put(POSTURE, posture_json("takeoff"))
                await asyncio.sleep(0.05)
            n = remote.received
            await eventually(lambda: remote.received >= n + 5)  # the wearer's messages came on meanwhile
        finally:
            await asyncio.to_thread(rogue.close)
        assert remote.refused == {}  # the rogue's puts never reached the base station at all
        await stop(svc, task)
    finally:
        await w.close()
