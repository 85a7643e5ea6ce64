"""The operator override over the real Unix socket, driven by the real ``uwbposed ctl``."""

from __future__ import annotations

import asyncio
import io
import json
import socket
import stat
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from structlog.testing import capture_logs

from uwbposed.components.control import ControlError, bind_socket, client_path, control_component, request
from uwbposed.config import parse_config
from uwbposed.devtools.simulate import SimOptions, parse_script, simulate
from uwbposed.model import PostureModel
from uwbposed.service import Service

UWBPOSED = [sys.executable, "-m", "uwbposed"]


def test_socket_is_owner_only_in_a_private_dir(tmp_path: Path) -> None:
    path = tmp_path / "run" / "uwbposed" / "control.sock"
    sock = bind_socket(path)
    try:
        assert stat.S_IMODE(path.stat().st_mode) == 0o600
        assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
        with pytest.raises(ControlError, match="already listening"):
            bind_socket(path)  # a second daemon must not steal the first one's socket
    finally:
        sock.close()
    # The daemon died without removing it: the next one replaces the stale socket.
    bind_socket(path).close()


def test_refuses_a_world_writable_dir_and_non_sockets(tmp_path: Path) -> None:
    d = tmp_path / "open"
    d.mkdir()
    d.chmod(0o777)
    with pytest.raises(ControlError, match="writable by other users"):
        bind_socket(d / "control.sock")
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(ControlError, match="not a socket"):
        bind_socket(f)


def test_client_finds_no_socket_with_a_clear_message(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("RUNTIME_DIRECTORY", str(tmp_path))
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    if Path("/run/uwbposed/control.sock").exists():
        pytest.skip("a real daemon runs here")
    with pytest.raises(ControlError, match="is the daemon running"):
        client_path(None)


async def _ctl(*args: str) -> tuple[int, str, str]:
    proc = await asyncio.create_subprocess_exec(*UWBPOSED, "ctl", *args, stdout=asyncio.subprocess.PIPE,
                                                stderr=asyncio.subprocess.PIPE)
    out, err = await proc.communicate()
    assert proc.returncode is not None
    return proc.returncode, out.decode(), err.decode()


async def eventually(cond: Callable[[], bool], timeout_s: float, step_s: float = 0.005) -> None:
    """Poll ``cond`` until true; fail after ``timeout_s`` (a generous bound, not a measurement)."""
    for _ in range(int(timeout_s / step_s) + 1):
        if cond():
            return
        await asyncio.sleep(step_s)
    raise AssertionError(f"not true after {timeout_s} s")


def _commands(out: io.StringIO) -> list[str]:
    return [r["command"] for r in map(json.loads, out.getvalue().splitlines()) if "command" in r]


async def test_hover_land_resume_status(tmp_path: Path, tiny_model: Path) -> None:
    log = tmp_path / "up.uwblog"
    # A replay far longer than the test (which stops it): three `uwbposed ctl` start-ups on a loaded
    # machine must never outlast the wearer's "up".
    simulate(parse_script("up:120"), log, SimOptions(seed=4))
    sock = tmp_path / "ctl" / "control.sock"
    cfg = parse_config({"source": {"replay": {"file": str(log), "speed": 1.0}},
                        "control": {"socket": str(sock)}, "robots": [{"name": "c", "type": "console"}]})
    out = io.StringIO()
    svc = Service(cfg, jsonl=out, model=PostureModel.load(tiny_model))
    svc.components.append(control_component)
    run = asyncio.create_task(svc.run())
    try:
        await eventually(lambda: "up" in _commands(out), 10)
        rc, text, err = await _ctl("hover", "--socket", str(sock))
        assert rc == 0, err
        assert "override: hover" in text
        n_hover = len(_commands(out))
        await asyncio.sleep(0.4)
        rc, text, _ = await _ctl("status", "--socket", str(sock))
        status = json.loads(text)
        assert status["override"] == "hover" and status["posture"] == "up"  # the wearer still says up
        assert status["robots"]["c"]["connected"] is True
        n_land = len(_commands(out))
        rc, text, _ = await _ctl("land", "--socket", str(sock))
        assert rc == 0
        await eventually(lambda: "land" in _commands(out)[n_land:], 10)
        await asyncio.sleep(0.4)  # some holds after the land
        n_resume = len(_commands(out))
        answer = await asyncio.to_thread(request, sock, "resume")
        assert answer == {"ok": True, "override": None}
        await eventually(lambda: "up" in _commands(out)[n_resume:], 10)
        bad = await asyncio.to_thread(request, sock, "fly")
        assert bad["ok"] is False and "unknown command" in bad["error"]
    finally:
        svc.stop_event.set()
        await run
    cmds = _commands(out)
    held = cmds[n_hover:n_land]
    assert held and set(held) == {"hold"}  # held until land: no "up" although the wearer says up
    landed = [c for c in cmds[n_land:] if c != "hold"]
    assert landed[:2] == ["land", "up"]  # land once, then hold until resume, then the wearer again
    resumed = cmds.index("up", n_land)
    assert cmds[n_land:resumed].count("land") == 1
    assert not sock.exists()


async def test_the_operator_arms_and_disarms_the_wearer(tmp_path: Path, tiny_model: Path) -> None:
    """`ctl arm` takes the next 3 s of the wearer's standby (a new anchor, the calibration) and
    answers once they armed; `ctl disarm` holds the robots until the wearer is armed again, and
    the status says why. A model with no arming refuses it with a clear error, and `ctl` exits 1."""
    log = tmp_path / "standby.uwblog"
    simulate(parse_script("standby:120"), log, SimOptions(seed=5))
    sock = tmp_path / "ctl" / "control.sock"
    cfg = parse_config({"source": {"replay": {"file": str(log), "speed": 1.0}}, "arming": "operator",
                        "control": {"socket": str(sock)}, "robots": [{"name": "c", "type": "console"}]})
    out = io.StringIO()
    svc = Service(cfg, jsonl=out, model=PostureModel.load())
    svc.components.append(control_component)
    with capture_logs() as logs:
        run = asyncio.create_task(svc.run())
        try:
            await eventually(lambda: (svc.status()["stance"] or {}).get("anchor_m") is not None, 30)
            await asyncio.sleep(4.0)  # well past where automatic arming would have armed
            status = svc.status()
            assert status["arming"]["armed"] is False and "ctl arm" in status["robots"]["c"]["waiting"]
            answer = await asyncio.to_thread(request, sock, "arm", 12.0)
            assert answer == {"ok": True, "armed": "operator", "calibration": {"standby": 0.0}}, answer
            assert svc.status()["arming"]["armed"] and svc.status()["robots"]["c"]["waiting"] is None
            rc, text, err = await _ctl("disarm", "--socket", str(sock))
            assert rc == 0 and "disarmed" in text, err
            assert svc.status()["arming"]["armed"] is False
            rc, text, err = await _ctl("arm", "--socket", str(sock))
            assert rc == 0 and "armed: the robots follow the wearer" in text, err
        finally:
            svc.stop_event.set()
            await run
    events = [e["event"] for e in logs if e["event"] in ("arm_requested", "armed", "disarmed")]
    assert events == ["arm_requested", "armed", "disarmed", "arm_requested", "armed"], events
    svc2 = Service(cfg, jsonl=io.StringIO(), model=PostureModel.load(tiny_model))
    svc2.components.append(control_component)
    run2 = asyncio.create_task(svc2.run())
    try:
        await eventually(sock.exists, 30)
        rc, text, err = await _ctl("arm", "--socket", str(sock))
        assert rc == 1 and "nothing gates the robots" in err
        assert svc2.status()["arming"] is None
    finally:
        svc2.stop_event.set()
        await run2


async def test_override_reaches_robots_at_once_not_at_their_next_tick(tmp_path: Path, tiny_model: Path) -> None:
    """The runner wakes on the mailbox change. With a robot ticking every 100 s of log time, a
    hold that came from its tick would be 100 s after its previous command; the override's comes
    at once (the bounds here are far below the tick, and far above any loaded machine's delay)."""
    log = tmp_path / "up.uwblog"
    simulate(parse_script("up:60"), log, SimOptions(seed=5))  # outlasts the test, which stops it
    sock = tmp_path / "c.sock"
    cfg = parse_config({"source": {"replay": {"file": str(log), "speed": 1.0}},
                        "control": {"socket": str(sock)},
                        "robots": [{"name": "c", "type": "console", "rate_hz": 0.01}]})
    out = io.StringIO()
    svc = Service(cfg, jsonl=out, model=PostureModel.load(tiny_model))
    svc.components.append(control_component)
    run = asyncio.create_task(svc.run())
    try:
        await eventually(lambda: "up" in _commands(out), 10)
        before = len(_commands(out))
        await asyncio.to_thread(request, sock, "hover")
        await eventually(lambda: len(_commands(out)) > before, 30)
    finally:
        svc.stop_event.set()
        await run
    rows = [r for r in map(json.loads, out.getvalue().splitlines()) if "command" in r]
    assert rows[before]["command"] == "hold" and rows[before - 1]["command"] == "up"
    assert rows[before]["t"] - rows[before - 1]["t"] < 50.0  # not the robot's 100 s tick: the mailbox woke it


async def test_status_without_robots_and_a_stale_client(tmp_path: Path) -> None:
    """A client that connects and says nothing is dropped; the server keeps serving."""
    log = tmp_path / "s.uwblog"
    simulate(parse_script("standby:3"), log, SimOptions(seed=6))
    sock = tmp_path / "c.sock"
    cfg = parse_config({"source": {"replay": {"file": str(log), "speed": 1.0}}, "control": {"socket": str(sock)}})
    svc = Service(cfg, use_model=False)
    svc.components.append(control_component)
    run = asyncio.create_task(svc.run())
    silent = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        await eventually(sock.exists, 5)
        silent.connect(str(sock))
        answer = await asyncio.to_thread(request, sock, "status")
        assert answer["ok"] and answer["status"]["robots"] == {}
        flood = await asyncio.to_thread(request, sock, "x" * 5000)  # no newline within the limit
        assert flood == {"ok": False, "error": "request too long"}
        assert (await asyncio.to_thread(request, sock, "status"))["ok"]  # still serving
    finally:
        silent.close()
        svc.stop_event.set()
        await run
    assert not sock.exists()  # removed on exit


@pytest.mark.parametrize("mode", [0o777, 0o770])
def test_run_refuses_to_start_where_its_control_socket_cannot_be_trusted(tmp_path: Path, demo_log: Path,
                                                                          mode: int) -> None:
    """A daemon whose operator could be cut off (or impersonated) must not drive robots: exit 77
    before anything is opened, naming the field."""
    import subprocess

    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(mode)
    cfg = tmp_path / "c.yaml"
    cfg.write_text(json.dumps({"source": {"replay": {"file": str(demo_log), "speed": 1}},
                               "robots": [{"name": "c", "type": "console"}],
                               "control": {"socket": str(shared / "ctl.sock")}}))
    r = subprocess.run([sys.executable, "-m", "uwbposed", "run", "--config", str(cfg)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 77, r.stderr
    assert r.stderr.startswith("error: control.socket: ") and "writable by other users" in r.stderr
    assert "not starting" in r.stderr and not (shared / "ctl.sock").exists()
