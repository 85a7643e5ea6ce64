"""Hostile clients never cost the operator control: real TCP connections to the real live view,
the real control socket, a real daemon under a lowered descriptor limit, a second user where the
machine allows it (root here: a forked child switches to uid 65534; skipped otherwise)."""

from __future__ import annotations

import asyncio
import contextlib
import http.client
import json
import os
import resource
import shutil
import socket
import stat
import sys
import tempfile
import time
import traceback
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path
from typing import Any

import aiohttp
import pytest
from structlog.testing import capture_logs

from tests.helpers import eventually
from tests.pty_helpers import FakeListener, feed, tiers_lines
from uwbposed.components import control
from uwbposed.components.control import UntrustedSocket, bind_socket, control_component, request
from uwbposed.components.listen import raise_fd_limit
from uwbposed.components.ui import server as ui_server
from uwbposed.components.ui.server import TOKEN_FILE, UiServer, ui_component
from uwbposed.config import parse_config
from uwbposed.devtools.standins import StandInTello
from uwbposed.model import PostureModel
from uwbposed.service import Service

UWBPOSED = [sys.executable, "-m", "uwbposed"]
NOBODY = 65534
HOVER, MOVING = "rc 0 0 0 0", "rc 0 0 40 0"
PTY = {"bytesize": 8, "parity": "N", "stopbits": 1}


def _replay_service(log: Path, model: Path, **extra: Any) -> Service:
    data: dict[str, Any] = {"source": {"replay": str(log)}, "robots": [{"name": "c", "type": "console"}], **extra}
    return Service(parse_config(data), model=PostureModel.load(model))


async def _connect(url: str) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
    host, port = url.removeprefix("http://").strip("/").rsplit(":", 1)
    return await asyncio.open_connection(host, int(port))


@contextlib.asynccontextmanager
async def _events(url: str) -> AsyncIterator[tuple[asyncio.StreamReader, asyncio.StreamWriter]]:
    reader, writer = await _connect(url)
    writer.write(f"GET /api/events HTTP/1.1\r\nHost: {url.removeprefix('http://').strip('/')}\r\n\r\n".encode())
    try:
        yield reader, writer
    finally:
        writer.close()
        with contextlib.suppress(OSError):
            await writer.wait_closed()


async def _read_until_closed(reader: asyncio.StreamReader) -> bytes:
    out = b""
    async with asyncio.timeout(30):  # a hang guard
        while chunk := await reader.read(65536):
            out += chunk
    return out


# -- the live view's connections ---------------------------------------------------------------
async def test_connections_beyond_the_cap_are_refused_and_logged_once(demo_log: Path, tiny_model: Path) -> None:
    svc = _replay_service(demo_log, tiny_model)
    with capture_logs() as logs:
        async with UiServer(svc, "127.0.0.1:0", max_connections=4) as ui, contextlib.AsyncExitStack() as stack:
            assert ui.url is not None and ui.doorman is not None
            for _ in range(4):  # four viewers fill the view
                reader, _ = await stack.enter_async_context(_events(ui.url))
                assert (await reader.readuntil(b"event: hello\n")).startswith(b"HTTP/1.1 200")
            assert ui.doorman.active == 4
            refused = []
            for _ in range(20):
                async with _events(ui.url) as (reader, _):
                    refused.append(await _read_until_closed(reader))
            assert all(r.startswith(b"HTTP/1.1 503") and b"too many connections" in r for r in refused)
            assert ui.doorman.refusals.total["viewers_full"] == 20
            await eventually(lambda: ui.status()["ui"]["connections"] == 4)
            assert ui.status()["ui"]["refused"] == {"viewers_full": 20}
    # One event for the first refusal; the rest are counted and logged with their count at the
    # interval's end (here: when the view closes), not one line per connection.
    events = [e for e in logs if e["event"] == "connections_refused"]
    assert [(e["kind"], e["count"]) for e in events] == [("viewers_full", 1), ("viewers_full", 19)]


async def test_viewers_filling_every_slot_never_keep_the_operator_out(demo_log: Path, tiny_model: Path) -> None:
    """Reading viewers fill the view's every slot, and idle connections the operator's: the
    operator's page (the token in the URL), its stream (the cookie) and its buttons still get in."""
    svc = _replay_service(demo_log, tiny_model)
    async with UiServer(svc, "127.0.0.1:0", max_connections=4, override_token="t" * 32) as ui, \
            contextlib.AsyncExitStack() as stack:
        assert ui.url is not None and ui.doorman is not None
        for _ in range(4):
            reader, _ = await stack.enter_async_context(_events(ui.url))
            assert (await reader.readuntil(b"event: hello\n")).startswith(b"HTTP/1.1 200")
        async with _events(ui.url) as (reader, _):  # one viewer more: refused
            assert (await _read_until_closed(reader)).startswith(b"HTTP/1.1 503")
        idle = [await _connect(ui.url) for _ in range(ui_server.OPERATOR_SLOTS)]
        await eventually(lambda: ui.doorman is not None and ui.doorman.active == 4 + ui_server.OPERATOR_SLOTS)
        jar = aiohttp.CookieJar(unsafe=True)
        async with aiohttp.ClientSession(cookie_jar=jar) as http_:
            assert ui.operator_url is not None
            async with http_.get(ui.operator_url) as r:
                assert r.status == 200
            async with http_.get(ui.url + "api/status") as r:  # the cookie
                assert r.status == 200
            async with http_.post(ui.url + "api/override/hover", headers={"Authorization": "Bearer " + "t" * 32}) as r:
                assert r.status == 200 and svc.override_state == "hover"
        assert ui.doorman.refusals.total["evicted"] >= 1  # an idle connection made room for the operator
        for _, w in idle:
            w.close()


async def test_idle_connections_make_room_for_a_client_that_asks(demo_log: Path, tiny_model: Path) -> None:
    """Off loopback the token is checked only once a request comes: idle connections filling the
    view must not keep the operator's page out."""
    svc = _replay_service(demo_log, tiny_model)
    async with UiServer(svc, "127.0.0.1:0", max_connections=2) as ui:
        assert ui.url is not None and ui.doorman is not None
        slots = 2 + ui_server.OPERATOR_SLOTS
        idle = [await _connect(ui.url) for _ in range(slots)]
        await eventually(lambda: ui.doorman is not None and ui.doorman.active == slots)
        async with _events(ui.url) as (reader, _):
            assert (await reader.readuntil(b"event: hello\n")).startswith(b"HTTP/1.1 200")
        assert await _read_until_closed(idle[0][0]) == b""  # the oldest idle one made room
        assert ui.doorman.refusals.total == {"evicted": 1}
        for _, w in idle:
            w.close()


async def test_idle_and_half_sent_requests_are_closed(demo_log: Path, tiny_model: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(ui_server, "REQUEST_TIMEOUT_S", 0.2)
    svc = _replay_service(demo_log, tiny_model)
    async with UiServer(svc, "127.0.0.1:0") as ui:
        assert ui.url is not None and ui.doorman is not None
        idle_r, idle_w = await _connect(ui.url)
        half_r, half_w = await _connect(ui.url)
        half_w.write(b"GET /api/status HTTP/1.1\r\nHost: 127.0.0.1\r\n")  # never finished
        assert await _read_until_closed(idle_r) == b""
        assert await _read_until_closed(half_r) == b""
        for w in (idle_w, half_w):
            w.close()
        assert ui.doorman.refusals.total["no_request"] == 2
        # A client that asks in time is served as before.
        monkeypatch.setattr(ui_server, "REQUEST_TIMEOUT_S", 5.0)  # in time on a loaded machine too
        async with aiohttp.ClientSession() as http_, http_.get(ui.url + "api/status") as r:
            assert r.status == 200


async def test_viewers_share_one_hello_and_one_status(demo_log: Path, tiny_model: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    svc = _replay_service(demo_log, tiny_model)
    async with UiServer(svc, "127.0.0.1:0", status_interval_s=3600.0) as ui:
        assert ui.url is not None
        assert await svc.run() == 0  # the whole log: the hello now carries 30 s of history
        built = []
        real_status = ui.status
        monkeypatch.setattr(ui, "status", lambda: built.append(1) or real_status())
        hellos = []
        async with contextlib.AsyncExitStack() as stack:
            for _ in range(20):
                reader, _ = await stack.enter_async_context(_events(ui.url))
                await reader.readuntil(b"event: hello\n")
                hellos.append(b"event: hello\n" + await reader.readuntil(b"\n\n"))
                await reader.readuntil(b"event: status\n")
        assert len(built) == 1  # one status for all twenty
        assert len(set(hellos)) == 1 and ui.hello_event() is ui.hello_event()
        hello = json.loads(hellos[0].split(b"data: ", 1)[1])
        last = round(svc.pipeline.last_frame_t or 0.0, 3)
        times = [row[0] for row in hello["history"]]
        assert hello["pairs"][0] == [2, 3] and 300 < len(times) <= 451 and times == sorted(times)
        assert times[-1] == last and times[0] >= last - 30.0
        # An override changes what every viewer must see at once: the cached status is rebuilt.
        before = json.loads(ui.status_json())["override"]
        svc.override("hover")
        assert before is None and json.loads(ui.status_json())["override"] == "hover" and len(built) == 2


# -- a real daemon, flooded under a lowered descriptor limit ------------------------------------
async def test_a_flood_of_idle_connections_never_locks_the_operator_out(tmp_path: Path, tiny_model: Path) -> None:
    """1,024 descriptors locked the operator out; here 256, the view allowed 1,024 connections,
    and 400 idle ones: the view stops with a quarter of the descriptors left, ctl still works and
    the radio reopens after a replug."""
    limit = 256
    listener = FakeListener(tmp_path / "uwb")
    sock = tmp_path / "run" / "control.sock"
    async with StandInTello() as drone:
        cfg = {"source": {"serial": {"port": str(listener.link), **PTY}}, "model": str(tiny_model),
               "control": {"socket": str(sock)}, "ui": {"listen": "127.0.0.1:0", "max_connections": 1024},
               "robots": [{"name": "drone", "type": "tello", "local_port": 0, "host": "127.0.0.1", "port": drone.port,
                           "state_port": None}],
               "log": {"format": "json"}}
        (tmp_path / "c.yaml").write_text(json.dumps(cfg))

        def lowered() -> None:
            resource.setrlimit(resource.RLIMIT_NOFILE, (limit, limit))  # it cannot raise it

        err_path = tmp_path / "daemon.stderr"
        with err_path.open("wb") as err:
            proc = await asyncio.create_subprocess_exec(*UWBPOSED, "run", "--config", str(tmp_path / "c.yaml"),
                                                        preexec_fn=lowered, stdout=asyncio.subprocess.DEVNULL,
                                                        stderr=err)
        feeder = asyncio.create_task(feed(listener, tiers_lines("standby:1,up:300", seed=3)))
        flood: list[socket.socket] = []
        try:
            await eventually(lambda: MOVING in drone.commands("rc"), 60)
            rc, url, _ = await _ctl("ui-url", sock)
            assert rc == 0 and "?token=" in url
            host, port = url.removeprefix("http://").split("/")[0].rsplit(":", 1)
            for _ in range(400):
                s = socket.socket()
                s.setblocking(False)
                with contextlib.suppress(BlockingIOError):
                    s.connect((host, int(port)))
                flood.append(s)
            await eventually(lambda: any(e.get("kind") == "descriptors" for e in _log(err_path)), 30)
            assert len(os.listdir(f"/proc/{proc.pid}/fd")) < limit
            rc, text, err_text = await _ctl("hover", sock)
            assert rc == 0, err_text
            assert "override: hover" in text
            n = len(drone.received)  # from the override on (before it, an unsure frame may hover)
            await eventually(lambda: HOVER in [r.text for r in drone.received[n:]], 10)
            first_hover = n + [r.text for r in drone.received[n:]].index(HOVER)
            assert MOVING not in [r.text for r in drone.received[first_hover:]]  # held from then on
            # The radio unplugged and plugged again during the flood: the daemon opens it again.
            listener.unplug()
            listener.plug()
            await eventually(lambda: any(e.get("event") == "source_back" for e in _log(err_path)), 60)
            for s in flood:
                s.close()
            flood = []
            status = await asyncio.to_thread(_get, host, int(port), "/api/status")
            assert status["override"] == "hover" and status["ui"]["refused"]["descriptors"] > 0
        finally:
            for s in flood:
                s.close()
            feeder.cancel()
            await asyncio.gather(feeder, return_exceptions=True)
            if proc.returncode is None:
                proc.terminate()
            await asyncio.wait_for(proc.wait(), 30)
            listener.unplug()
    assert "Traceback" not in err_path.read_text()
    refusals = [e for e in _log(err_path) if e.get("event") == "connections_refused"]
    # Counted, not logged one by one (how many depends on how fast the idle ones are closed).
    assert len(refusals) < 10 and any(e["count"] > 1 for e in refusals)


def _log(path: Path) -> list[dict[str, Any]]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.startswith("{") and x.endswith("}")]


def _get(host: str, port: int, path: str) -> Any:
    """GET, again while the view answers 503 (the daemon has not yet seen the flood go)."""
    for _ in range(200):
        conn = http.client.HTTPConnection(host, port, timeout=10)
        try:
            conn.request("GET", path)
            r = conn.getresponse()
            if r.status == 200:
                return json.loads(r.read())
            assert r.status == 503
        except ConnectionError:
            pass  # refused before our request was read
        finally:
            conn.close()
        time.sleep(0.05)
    raise AssertionError(f"{path}: no answer but 503")


async def _ctl(action: str, sock: Path, env: dict[str, str] | None = None) -> tuple[int, str, str]:
    proc = await asyncio.create_subprocess_exec(*UWBPOSED, "ctl", action, "--socket", str(sock), env=env,
                                                stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    out, err = await proc.communicate()
    assert proc.returncode is not None
    return proc.returncode, out.decode().strip(), err.decode()


def test_the_daemon_raises_its_soft_descriptor_limit(tmp_path: Path) -> None:
    import subprocess

    def lowered() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (256, 512))

    out = subprocess.run([sys.executable, "-c", "from uwbposed.components.listen import raise_fd_limit; "
                          "import resource; raise_fd_limit(); print(resource.getrlimit(resource.RLIMIT_NOFILE))"],
                         preexec_fn=lowered, capture_output=True, text=True, check=True)
    assert out.stdout.splitlines()[-1] == "(512, 512)"
    assert raise_fd_limit()[0] >= 256  # here, never lowered


EMFILE_SCRIPT = """
import asyncio, json, socket
from uwbposed.components.listen import Doorman

async def main():
    lsock = socket.create_server(("127.0.0.1", 0))
    lsock.setblocking(False)
    admitted = []

    async def admit(conn):
        admitted.append(conn)

    doorman = Doorman("t", lsock, admit, limit=100, rate_per_s=1e6, reserve=0, refusal=b"")
    clients = [socket.create_connection(lsock.getsockname()) for _ in range(3)]
    hog = []
    try:
        while True:  # every descriptor taken: accept() fails with EMFILE
            hog.append(open("/dev/null"))
    except OSError:
        pass
    task = asyncio.create_task(doorman.serve())
    while doorman.refusals.total["accept_failed"] < 2:
        await asyncio.sleep(0.05)
    failed = doorman.refusals.total["accept_failed"]
    for f in hog[:10]:
        f.close()
    while len(admitted) < 3:
        await asyncio.sleep(0.05)
    task.cancel()
    print(json.dumps({"failed": failed, "admitted": len(admitted)}), flush=True)

asyncio.run(main())
"""


def test_accept_without_descriptors_pauses_logs_once_and_recovers() -> None:
    import subprocess

    def lowered() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (64, 64))

    out = subprocess.run([sys.executable, "-c", EMFILE_SCRIPT], preexec_fn=lowered, capture_output=True,
                         text=True, timeout=120, check=True)
    lines = out.stdout.splitlines()
    assert json.loads(lines[-1]) == {"failed": 2, "admitted": 3}  # paused between failures, then all three in
    assert sum("connections_refused" in x for x in lines) == 1 and "Traceback" not in out.stderr


# -- the control socket ------------------------------------------------------------------------
async def test_control_connections_are_capped(tmp_path: Path, demo_log: Path, tiny_model: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(control, "REQUEST_TIMEOUT_S", 600.0)  # the silent clients stay until closed
    sock = tmp_path / "run" / "control.sock"
    svc = _replay_service(demo_log, tiny_model, control={"socket": str(sock)})
    task = asyncio.create_task(control_component(svc))
    silent = [socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) for _ in range(control.MAX_CONNECTIONS)]
    try:
        await eventually(sock.exists)
        for s in silent:
            s.connect(str(sock))
        answer = await asyncio.to_thread(request, sock, "hover")
        assert answer == {"ok": False, "error": "busy: too many control connections at once"}
        assert svc.override_state is None
        for s in silent:
            s.close()
        # Once the server has seen them go, the operator gets through again.
        for _ in range(1000):
            answer = await asyncio.to_thread(request, sock, "hover")
            if answer["ok"]:
                break
            await asyncio.sleep(0.01)
        assert answer["ok"] and svc.override_state == "hover"
    finally:
        for s in silent:
            s.close()
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


async def test_ui_url_gives_the_token_kept_owner_only(tmp_path: Path, demo_log: Path, tiny_model: Path) -> None:
    sock = tmp_path / "run" / "control.sock"
    svc = _replay_service(demo_log, tiny_model, control={"socket": str(sock)}, ui={"listen": "127.0.0.1:0"})
    tasks = [asyncio.create_task(control_component(svc)), asyncio.create_task(ui_component(svc))]
    try:
        await eventually(lambda: sock.exists() and svc.ui_url is not None)
        rc, url, err = await _ctl("ui-url", sock)
        assert rc == 0, err
        token_file = sock.parent / TOKEN_FILE
        assert stat.S_IMODE(token_file.stat().st_mode) == 0o600
        token = token_file.read_text().strip()
        assert url.endswith(f"/?token={token}")
        async with aiohttp.ClientSession() as http_:
            base = url.split("?")[0]
            async with http_.post(base + "api/override/land", headers={"Authorization": f"Bearer {token}"}) as r:
                assert r.status == 200
        assert svc.override_state == "land"
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    # The next start keeps the token (an open page's cookie stays good); a file not owner-only is replaced.
    assert ui_server.load_or_create_token(token_file) == token
    token_file.chmod(0o644)
    assert ui_server.load_or_create_token(token_file) != token
    assert stat.S_IMODE(token_file.stat().st_mode) == 0o600


def test_the_client_refuses_a_socket_that_is_not_owner_only(tmp_path: Path) -> None:
    path = tmp_path / "run" / "control.sock"
    listening = bind_socket(path)
    try:
        path.chmod(0o666)
        with pytest.raises(UntrustedSocket, match="not owner-only"):
            request(path, "hover")
    finally:
        listening.close()


# -- a second user ------------------------------------------------------------------------------
@pytest.fixture
def scratch() -> Iterator[Path]:
    """A directory under /tmp that the second user can reach (pytest's own is root's, 0700)."""
    d = Path(tempfile.mkdtemp(prefix="uwbposed-test-", dir="/tmp"))
    d.chmod(0o755)
    yield d
    shutil.rmtree(d, ignore_errors=True)


def _as_nobody(fn: Callable[[], dict[str, Any]]) -> tuple[int, int]:
    """Fork a child that runs ``fn`` as uid/gid 65534; returns (pid, fd of its JSON report).
    Needs root (skips otherwise)."""
    if os.getuid() != 0:
        pytest.skip("needs root, to switch a child to a second uid")
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: no asyncio, no pytest, only sockets; always _exit
        code = 1
        try:
            os.close(r)
            os.setgroups([])
            os.setgid(NOBODY)
            os.setuid(NOBODY)
            os.write(w, json.dumps(fn()).encode())
            code = 0
        except BaseException:  # noqa: BLE001 - reported through the exit code and stderr
            traceback.print_exc()
        finally:
            os._exit(code)
    os.close(w)
    return pid, r


async def _report(pid: int, fd: int) -> dict[str, Any]:
    _, status = await asyncio.wait_for(asyncio.to_thread(os.waitpid, pid, 0), 60)
    with os.fdopen(fd, "rb") as f:
        data = f.read()
    assert os.waitstatus_to_exitcode(status) == 0, data
    report: dict[str, Any] = json.loads(data)
    return report


def _squatter(path: Path, make_dir: bool) -> dict[str, Any]:
    """Another user's impostor: a socket where ctl looks, answering ``ok`` to whatever comes."""
    if make_dir:
        path.parent.mkdir(mode=0o755)
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    if not path.exists():
        s.bind(str(path))
        path.chmod(0o600)
    s.listen(1)
    s.settimeout(20)
    received = b""
    with contextlib.suppress(OSError):
        conn, _ = s.accept()
        conn.settimeout(2)
        with contextlib.suppress(OSError):
            received = conn.recv(100)
            conn.sendall(b'{"ok": true, "override": "hover"}\n')
        conn.close()
    return {"received": received.decode()}


async def test_ctl_refuses_a_directory_another_user_made_first(scratch: Path) -> None:
    """With XDG_RUNTIME_DIR unset ctl looks in /tmp/uwbposed-<uid>/: another user can make it
    first. Here the same in a scratch /tmp (root's, world-writable, sticky)."""
    shared = scratch / "tmp"
    shared.mkdir()
    shared.chmod(0o1777)
    path = shared / f"uwbposed-{os.getuid()}" / "control.sock"
    pid, fd = _as_nobody(lambda: _squatter(path, make_dir=True))
    try:
        await eventually(path.exists, 20)
        rc, _, err = await _ctl("hover", path)
    finally:
        with contextlib.suppress(OSError), socket.socket(socket.AF_UNIX) as poke:
            poke.connect(str(path))  # end the squatter's wait
    report = await _report(pid, fd)
    assert rc == 77
    assert "refusing" in err and f"belongs to uid {NOBODY}" in err and "posing as the daemon" in err
    assert report["received"] == ""  # the operator's hover never reached the impostor


async def test_ctl_refuses_a_socket_whose_listener_is_another_user(tmp_path: Path) -> None:
    """The socket and its directory are root's (made before the switch), but the process that
    listens is another user's: the peer's credentials give it away."""
    path = tmp_path / "run" / "control.sock"
    path.parent.mkdir(mode=0o700)
    bound = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    old = os.umask(0o177)
    try:
        bound.bind(str(path))
    finally:
        os.umask(old)
    pid, fd = _as_nobody(lambda: _squatter_on(bound))
    bound.close()
    await eventually(lambda: _connects(path), 20)  # listening (the squatter's first connection)
    with pytest.raises(UntrustedSocket, match=f"runs as uid {NOBODY}"):
        await asyncio.to_thread(request, path, "hover")
    assert (await _report(pid, fd))["received"] == ""


def _squatter_on(s: socket.socket) -> dict[str, Any]:
    s.listen(2)  # the peer credentials are the listener's, as of listen()
    s.settimeout(20)
    received = b""
    for _ in range(2):  # the probe, then the operator's request
        with contextlib.suppress(OSError):
            conn, _ = s.accept()
            conn.settimeout(5)
            with contextlib.suppress(OSError):
                received += conn.recv(100)
            conn.close()
    return {"received": received.decode()}


def _connects(path: Path) -> bool:
    """True once something listens (the probe itself is harmless to the squatter: it sends nothing)."""
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.connect(str(path))
            s.close()
    except OSError:
        return False
    return True


async def test_the_daemon_serves_only_its_own_user(scratch: Path, demo_log: Path, tiny_model: Path) -> None:
    """Even with the socket left open to everyone (a mistake), another user's hover is not served."""
    sock = scratch / "run" / "control.sock"
    svc = _replay_service(demo_log, tiny_model, control={"socket": str(sock)})
    with capture_logs() as logs:
        task = asyncio.create_task(control_component(svc))
        try:
            await eventually(sock.exists)
            sock.parent.chmod(0o755)
            sock.chmod(0o666)
            pid, fd = _as_nobody(lambda: _ask(sock, b"hover\n"))
            report = await _report(pid, fd)
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
    assert report["answer"] == "" and svc.override_state is None
    assert any(e["event"] == "connections_refused" and e["kind"] == "peer" for e in logs)


def _ask(path: Path, data: bytes) -> dict[str, Any]:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(20)
        s.connect(str(path))
        answer = b""
        with contextlib.suppress(OSError):
            s.sendall(data)
            while chunk := s.recv(4096):
                answer += chunk
    return {"answer": answer.decode()}


async def test_another_user_can_look_but_not_override_over_http(scratch: Path, demo_log: Path,
                                                               tiny_model: Path) -> None:
    sock = scratch / "run" / "control.sock"
    svc = _replay_service(demo_log, tiny_model, control={"socket": str(sock)}, ui={"listen": "127.0.0.1:0"})
    task = asyncio.create_task(ui_component(svc))
    try:
        await eventually(lambda: svc.ui_url is not None)
        assert svc.ui_url is not None
        host, port = svc.ui_url.removeprefix("http://").split("/")[0].rsplit(":", 1)
        token_file = sock.parent / TOKEN_FILE
        sock.parent.chmod(0o755)  # only the file's own mode keeps the token
        pid, fd = _as_nobody(lambda: _other_user_http(host, int(port), token_file))
        report = await _report(pid, fd)
        assert report == {"status": 200, "override": 401, "token_file": "PermissionError"}
        assert svc.override_state is None and svc.runners[0].mailbox.override is None
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


def _other_user_http(host: str, port: int, token_file: Path) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for method, path, key in (("GET", "/api/status", "status"), ("POST", "/api/override/hover", "override")):
        conn = http.client.HTTPConnection(host, port, timeout=20)
        conn.request(method, path)
        out[key] = conn.getresponse().status
        conn.close()
    try:
        token_file.read_text()
        out["token_file"] = "read"
    except OSError as e:
        out["token_file"] = type(e).__name__
    return out


async def test_a_flood_of_overrides_with_the_token_is_coalesced(demo_log: Path, tiny_model: Path) -> None:
    """Hundreds of token-bearing hover/resume posts: each is answered, a few move the robots, and
    the log says so once a second with the count, not once a post."""
    from uwbposed.override import BURST, RATE_PER_S

    svc = _replay_service(demo_log, tiny_model)
    headers = {"Authorization": "Bearer " + "t" * 32}
    with capture_logs() as logs:
        async with UiServer(svc, "127.0.0.1:0", override_token="t" * 32) as ui, aiohttp.ClientSession() as http_:
            t0 = time.monotonic()
            for i in range(300):
                async with http_.post(f"{ui.url}api/override/{'hover' if i % 2 else 'resume'}", headers=headers) as r:
                    assert r.status == 200
            elapsed = time.monotonic() - t0
            svc.overrides.close()
    applied = svc.overrides.counts["applied"]
    assert 2 <= applied <= 2 * (BURST + RATE_PER_S * elapsed) + 2
    lines = [e for e in logs if e["event"] in ("override", "overrides_coalesced")]
    assert len(lines) <= 2 + elapsed and sum(e.get("requests", 1) for e in lines) == 300
