"""``uwbposed standin tello|turtlebot4``: the stand-in robots as commands, driven over real UDP
and Zenoh on 127.0.0.1, as a user trying a config without hardware would."""

from __future__ import annotations

import asyncio
import json
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from tests.test_turtlebot4 import free_port
from uwbposed.config import parse_config
from uwbposed.devtools.standins import describe_sample, free_udp_port
from uwbposed.robots.turtlebot4 import twist_cdr
from uwbposed.service import Service

UWBPOSED = [sys.executable, "-m", "uwbposed"]
WAIT_S = 30.0  # a hang guard only


@contextmanager
def _command(*args: str) -> Iterator[subprocess.Popen[str]]:
    """``uwbposed ARGS`` running, its first line (the banner) read; stopped by Ctrl-C at the end."""
    proc = subprocess.Popen([*UWBPOSED, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    try:
        banner = proc.stdout.readline()
        assert banner.startswith("stand-in"), banner + (proc.stderr.read() if proc.stderr else "")
        yield proc
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            # Read what is left while it stops: a stand-in blocked on a full pipe never would.
            # One Ctrl-C, even sent while it is blocked so (uwbposed.signals: never lost).
            proc.communicate(timeout=WAIT_S)
        finally:
            proc.kill()


def test_standin_tello_answers_streams_state_and_prints_each_datagram() -> None:
    port, state_port = free_udp_port(), free_udp_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as state, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sdk:
        state.bind(("127.0.0.1", state_port))
        for s in (state, sdk):
            s.settimeout(WAIT_S)
        with _command("standin", "tello", "--port", str(port), "--state-port", str(state_port)) as proc:
            assert proc.stdout is not None
            answers = []
            for text in ("command", "battery?", "takeoff"):
                sdk.sendto(text.encode(), ("127.0.0.1", port))
                answers.append(sdk.recv(100).decode())
            sdk.sendto(b"rc 0 0 20 0", ("127.0.0.1", port))  # no answer, as the drone
            assert answers == ["ok", "87", "ok"]
            printed = [proc.stdout.readline() for _ in range(4)]
            assert [line.split("  ", 2)[2].strip() for line in printed] == [
                "command  -> ok", "battery?  -> 87", "takeoff  -> ok", "rc 0 0 20 0"]
            data = state.recv(1000).decode()  # the state stream, to the sender's state port
            assert "bat:87;" in data and data.endswith("\r\n")
        assert proc.returncode == 0


def test_standin_tello_first_port_only_answers_as_an_edu() -> None:
    port = free_udp_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as first, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as other:
        first.settimeout(WAIT_S)
        with _command("standin", "tello", "--port", str(port), "--no-state", "--first-port-only") as proc:
            assert proc.stdout is not None
            first.sendto(b"command", ("127.0.0.1", port))
            assert first.recv(100) == b"ok"
            other.sendto(b"command", ("127.0.0.1", port))  # a new port: no answer
            first.sendto(b"battery?", ("127.0.0.1", port))
            assert first.recv(100) == b"87"
            printed = [proc.stdout.readline() for _ in range(3)]
        first_port = first.getsockname()[1]
    assert printed[0].rstrip().endswith("command  -> ok")
    assert printed[1].rstrip().endswith(f"command  (not answered: the first datagram came from port {first_port})")
    assert printed[2].rstrip().endswith("battery?  -> 87")


def test_standin_tello_on_a_taken_port_is_one_line() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        r = subprocess.run([*UWBPOSED, "standin", "tello", "--port", str(port)], capture_output=True, text=True,
                           timeout=WAIT_S)
    assert r.returncode == 69
    assert r.stderr.strip() == f"error: cannot listen on 127.0.0.1:{port}: Address already in use"


def test_standin_turtlebot4_prints_what_the_robots_send(demo_log: Path) -> None:
    """A replay's turtlebot4 and zenoh robots connect to the stand-in, which decodes cmd_vel from
    its CDR and prints the posture stream."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with _command("standin", "turtlebot4", "--listen", endpoint) as proc:
        assert proc.stdout is not None
        cfg = parse_config({"source": {"replay": str(demo_log)}, "robots": [
            {"name": "tb4", "type": "turtlebot4", "connect": [endpoint], "namespace": "robot1"},
            {"name": "bus", "type": "zenoh", "connect": [endpoint]}]})
        service = Service(cfg)
        assert asyncio.run(service.run()) == 0
        assert service.commands["tb4"] > 0 and service.commands["bus"] > 0
        seen = {"robot1/cmd_vel": "", "uwbposed/posture": ""}
        while not all(seen.values()):
            line = proc.stdout.readline()
            assert line, "the stand-in ended"
            _, key, what = line.rstrip("\n").split("  ", 2)
            seen[key] = seen[key] or what
    assert seen["robot1/cmd_vel"].startswith("Twist linear.x=")
    assert seen["uwbposed/posture"].startswith("posture ")
    assert proc.returncode == 0


def test_describe_sample() -> None:
    assert describe_sample(twist_cdr("Twist", 0.2, -0.5)) == "Twist linear.x=0.20 angular.z=-0.50"
    stamped = describe_sample(twist_cdr("TwistStamped", 0.0, 0.5, "base_link", stamp_ns=1_500_000_000))
    assert stamped == "TwistStamped linear.x=0.00 angular.z=0.50  stamp 1.500000000 frame_id 'base_link'"
    msg = json.dumps({"t": 1.5, "posture": None, "confidence": 0.9, "wearer": "zoe"}).encode()
    assert describe_sample(msg) == "posture (unsure)  confidence 0.9  wearer zoe  t 1.5"
    assert describe_sample(b"\x01\x02") == "2 bytes (neither a posture message nor a Twist)"
