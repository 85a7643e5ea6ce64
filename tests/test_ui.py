"""The web UI over real HTTP on 127.0.0.1: status, access rules, the event stream, overrides."""

from __future__ import annotations

import asyncio
import io
import json
import os
import signal
import subprocess
import sys
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import aiohttp
import pytest

from uwbposed.components.ui.server import UiServer, _Client, _Lazy, ui_component
from uwbposed.config import ConfigError, parse_config
from uwbposed.model import PostureModel
from uwbposed.service import Service

TOKEN = "s3cret-token-for-tests"


def _service(log: Path, model: Path, speed: float = 0.0, jsonl: io.StringIO | None = None,
             ui: dict[str, Any] | None = None, runtime_dir: Path | None = None) -> Service:
    data: dict[str, Any] = {"source": {"replay": str(log)}, "robots": [{"name": "c", "type": "console"}]}
    if ui is not None:
        data["ui"] = ui
    if runtime_dir is not None:  # where the ui component keeps its override token
        data["control"] = {"socket": str(runtime_dir / "control.sock")}
    return Service(parse_config(data), model=PostureModel.load(model), speed=speed, jsonl=jsonl)


async def _sse(resp: aiohttp.ClientResponse) -> AsyncIterator[tuple[str, Any]]:
    """(event, data) pairs of a Server-Sent Events stream."""
    event, data = "message", ""
    async for raw in resp.content:
        line = raw.decode().rstrip("\n")
        if not line:
            if data:
                yield event, json.loads(data)
            event, data = "message", ""
        elif line.startswith("event: "):
            event = line[7:]
        elif line.startswith("data: "):
            data += line[6:]


# -- config ----------------------------------------------------------------------------------------
def test_non_loopback_needs_a_token(demo_log: Path) -> None:
    base = {"source": {"replay": str(demo_log)}}
    with pytest.raises(ConfigError) as e:
        parse_config({**base, "ui": {"listen": "0.0.0.0:8080"}})
    assert e.value.errors == ["ui: listening on 0.0.0.0 (not loopback) needs a ui.token"]
    assert parse_config({**base, "ui": {"listen": "0.0.0.0:8080", "token": TOKEN}}).root.ui is not None
    for ok in ("127.0.0.1:8080", "localhost:0", "[::1]:8080"):
        assert parse_config({**base, "ui": {"listen": ok}}).root.ui is not None
    with pytest.raises(ConfigError) as e:
        parse_config({**base, "ui": {"listen": "8080"}})
    assert e.value.errors == ["ui.listen: '8080' is not HOST:PORT (e.g. 127.0.0.1:8080)"]
    with pytest.raises(ConfigError):
        parse_config({**base, "ui": {"listen": "127.0.0.1:99999"}})


def test_replay_ui_off_loopback_without_token_is_refused(demo_log: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from uwbposed.cli import main

    assert main(["replay", str(demo_log), "--ui", "0.0.0.0:8080"]) == 64
    assert "needs a ui.token" in capsys.readouterr().err


def test_client_queue_drops_the_oldest() -> None:
    c = _Client(maxlen=3)
    for i in range(5):
        c.put(_Lazy.ready(str(i).encode()))
    assert [x.encode() for x in c.queue] == [b"2", b"3", b"4"]
    assert c.dropped == 2
    assert c.dropped_frames == 0  # none of them was a frame
    c.put(_Lazy(lambda: b"f", is_frame=True))
    c.put(_Lazy.ready(b"5"))
    c.put(_Lazy.ready(b"6"))
    c.put(_Lazy.ready(b"7"))  # this one pushes the frame out
    assert c.dropped == 6 and c.dropped_frames == 1


# -- HTTP ------------------------------------------------------------------------------------------
async def test_status_and_page_on_loopback_without_token(demo_log: Path, tiny_model: Path) -> None:
    svc = _service(demo_log, tiny_model)
    async with UiServer(svc, "127.0.0.1:0") as ui, aiohttp.ClientSession() as http:
        assert ui.url is not None and ui.url.startswith("http://127.0.0.1:")
        async with http.get(ui.url + "api/status") as r:
            assert r.status == 200
            s = await r.json()
        assert s["robots"]["c"]["connected"] is False
        assert s["source"] == {"replay": demo_log.name, "speed": 0.0, "finished": False}
        assert s["ranges"]["d"] == [None] * 10  # nothing read yet
        for path, kind in (("", "text/html"), ("static/app.js", "javascript"), ("static/style.css", "text/css")):
            async with http.get(ui.url + path) as r:
                assert r.status == 200 and kind in r.headers["Content-Type"]
        # A page on another site reaching us through DNS rebinding, or posting a form to us.
        async with http.get(ui.url + "api/status", headers={"Host": "evil.example:80"}) as r:
            assert r.status == 403
        assert ui.operator_url is not None
        token = ui.operator_url.split("?token=")[1]
        async with http.post(ui.url + "api/override/resume", headers={"Origin": "http://evil.example",
                                                                      "Authorization": f"Bearer {token}"}) as r:
            assert r.status == 403
        async with http.get(ui.url + "static/../server.py") as r:
            assert r.status in (403, 404)


async def test_token_is_enforced(demo_log: Path, tiny_model: Path) -> None:
    svc = _service(demo_log, tiny_model)
    # The rule is the same on any address; the test binds loopback so nothing leaves the machine.
    async with UiServer(svc, "127.0.0.1:0", TOKEN) as ui, aiohttp.ClientSession() as http:
        assert ui.url is not None
        for path in ("", "api/status", "api/events", "static/app.js"):
            async with http.get(ui.url + path) as r:
                assert r.status == 401, path
        async with http.get(ui.url + "api/status", headers={"Authorization": "Bearer wrong-token"}) as r:
            assert r.status == 401
        async with http.get(ui.url + "api/status?token=wrong-token") as r:
            assert r.status == 401
        async with http.post(ui.url + "api/override/hover") as r:
            assert r.status == 401
        assert svc.runners[0].mailbox.override is None
        async with http.get(ui.url + "api/status", headers={"Authorization": f"Bearer {TOKEN}"}) as r:
            assert r.status == 200
    # The page opened with ?token= sets a cookie, so its own scripts and styles load.
    jar = aiohttp.CookieJar(unsafe=True)  # a browser keeps cookies of an IP address; aiohttp only when told
    async with UiServer(svc, "127.0.0.1:0", TOKEN) as ui, aiohttp.ClientSession(cookie_jar=jar) as http:
        async with http.get(f"{ui.url}?token={TOKEN}") as r:
            assert r.status == 200
        async with http.get(f"{ui.url}static/app.js") as r:
            assert r.status == 200


async def test_override_reaches_the_service(demo_log: Path, tiny_model: Path) -> None:
    svc = _service(demo_log, tiny_model)
    jar = aiohttp.CookieJar(unsafe=True)
    async with UiServer(svc, "127.0.0.1:0") as ui, aiohttp.ClientSession(cookie_jar=jar) as http:
        mb = svc.runners[0].mailbox
        # Reading is open on loopback; an override is not, whoever the local user.
        async with http.post(f"{ui.url}api/override/hover") as r:
            assert r.status == 401 and "ctl ui-url" in await r.text()
        assert mb.override is None and svc.override_state is None
        # The operator's URL (what `uwbposed ctl ui-url` prints) sets the cookie the page's buttons send.
        assert ui.operator_url is not None and ui.operator_url.startswith(f"{ui.url}?token=")
        async with http.get(ui.operator_url) as r:
            assert r.status == 200
        for command, expect in (("hover", "hover"), ("land", "land"), ("resume", None)):
            async with http.post(f"{ui.url}api/override/{command}") as r:
                assert r.status == 200
                assert await r.json() == {"ok": True, "override": expect}
            assert mb.override == expect
            async with http.get(f"{ui.url}api/status") as r:
                assert (await r.json())["override"] == expect
        async with http.post(f"{ui.url}api/override/takeoff") as r:
            assert r.status in (404, 405)
    async with UiServer(svc, "127.0.0.1:0", override_token=TOKEN) as ui, aiohttp.ClientSession() as http:
        async with http.post(f"{ui.url}api/override/hover", headers={"Authorization": "Bearer wrong-token"}) as r:
            assert r.status == 401
        async with http.post(f"{ui.url}api/override/hover", headers={"Authorization": f"Bearer {TOKEN}"}) as r:
            assert r.status == 200
        assert mb.override == "hover"


async def test_the_listening_line_says_what_the_buttons_need(demo_log: Path, tiny_model: Path) -> None:
    from structlog.testing import capture_logs

    svc = _service(demo_log, tiny_model)
    with capture_logs() as logs:
        async with UiServer(svc, "127.0.0.1:0"):
            pass
        async with UiServer(svc, "127.0.0.1:0", TOKEN):
            pass
    loopback, tokened = [e for e in logs if e["event"] == "ui_listening"]
    assert "token" not in loopback and "`uwbposed ctl ui-url`" in loopback["access"]
    assert "every request needs ui.token" in tokened["access"] and TOKEN not in str(tokened)


async def test_arm_and_disarm_buttons_need_the_token(demo_log: Path, tiny_model: Path) -> None:
    """POST api/arm and api/disarm (with the token): the status shows the wearer disarmed and why
    every robot waits; a model with no arming answers 409."""
    svc = Service(parse_config({"source": {"replay": str(demo_log)}, "robots": [{"name": "c", "type": "console"}]}),
                  model=PostureModel.load())
    async with UiServer(svc, "127.0.0.1:0", override_token=TOKEN) as ui, aiohttp.ClientSession() as http:
        for path in ("api/arm", "api/disarm"):
            async with http.post(f"{ui.url}{path}") as r:
                assert r.status == 401
        async with http.get(f"{ui.url}api/status", headers={"Authorization": f"Bearer {TOKEN}"}) as r:
            status = await r.json()
        assert status["arming"]["armed"] is False and "ctl arm" in status["waiting"]
        assert status["robots"]["c"]["waiting"]  # (not started here: not connected)
        async with http.post(f"{ui.url}api/disarm", headers={"Authorization": f"Bearer {TOKEN}"}) as r:
            assert r.status == 200 and await r.json() == {"ok": True, "armed": False}
    plain = _service(demo_log, tiny_model)
    async with UiServer(plain, "127.0.0.1:0", override_token=TOKEN) as ui, aiohttp.ClientSession() as http:
        async with http.post(f"{ui.url}api/arm", headers={"Authorization": f"Bearer {TOKEN}"}) as r:
            assert r.status == 409 and "nothing gates the robots" in (await r.json())["error"]
        async with http.get(f"{ui.url}api/status", headers={"Authorization": f"Bearer {TOKEN}"}) as r:
            assert (await r.json())["arming"] is None


async def test_an_event_per_frame_while_replaying(demo_log: Path, tiny_model: Path) -> None:
    out = io.StringIO()
    svc = _service(demo_log, tiny_model, speed=20.0, jsonl=out)
    # A queue longer than the log: this test counts every frame; the page itself uses a short one.
    async with UiServer(svc, "127.0.0.1:0", queue_events=100_000) as ui, aiohttp.ClientSession() as http:
        frames: list[dict[str, Any]] = []
        statuses: list[dict[str, Any]] = []
        all_read = asyncio.Event()
        async with http.get(f"{ui.url}api/events") as resp:
            assert resp.headers["Content-Type"] == "text/event-stream"
            events = _sse(resp)
            kind, hello = await anext(events)
            assert kind == "hello"
            assert hello["pairs"][0] == [2, 3] and len(hello["pairs"]) == 10 and hello["history"] == []

            async def read() -> None:
                async for kind, data in events:
                    (frames if kind == "frame" else statuses).append(data)
                    if kind == "frame" and len(frames) == svc.pipeline.assembler.stats.frames and svc_done.is_set():
                        all_read.set()

            svc_done = asyncio.Event()
            reader = asyncio.create_task(read())
            assert await svc.run() == 0
            svc_done.set()
            if len(frames) < svc.pipeline.assembler.stats.frames:
                await asyncio.wait_for(all_read.wait(), 10)
            reader.cancel()
            await asyncio.gather(reader, return_exceptions=True)
    rows = [json.loads(x) for x in out.getvalue().splitlines()]
    truth = [r for r in rows if "label" in r]
    assert len(frames) == len(truth) == svc.pipeline.assembler.stats.frames > 300
    assert [f["t"] for f in frames] == [round(r["t"], 3) for r in truth]
    assert [f["posture"] for f in frames] == [r["posture"] for r in truth]
    assert [f["label"] for f in frames] == [r["label"] for r in truth]
    assert all(len(f["d"]) == 10 and all(0 <= a <= 0.3 for a in f["age"]) for f in frames)
    assert {"takeoff", "up", "left", "land"} <= {f["posture"] for f in frames}
    assert statuses and statuses[0]["robots"]["c"]["action"] is None
    assert any(s["recent_commands"].get("c") for s in statuses)
    # After the end the clock ran on (the replay's tail): every pair is now stale.
    assert all(age > 0.3 for age in ui.status()["ranges"]["age"])


async def test_a_failing_view_never_stops_the_pipeline(demo_log: Path, tiny_model: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    svc = _service(demo_log, tiny_model)
    async with UiServer(svc, "127.0.0.1:0") as ui:
        ui._clients.add(_Client(4))  # as if a viewer were connected, so the listener does its work

        def broken() -> None:
            raise RuntimeError("view bug")

        monkeypatch.setattr(svc.pipeline.assembler, "last_samples", broken)
        assert await svc.run() == 0
    assert svc.pipeline.assembler.stats.frames > 300 and svc.pipeline.postures["land"] == 1


async def test_ui_component_runs_with_the_service(demo_log: Path, tiny_model: Path, tmp_path: Path) -> None:
    svc = _service(demo_log, tiny_model, ui={"listen": "127.0.0.1:0"}, runtime_dir=tmp_path)
    svc.components.append(ui_component)
    assert await svc.run() == 0
    # Stopped with the service, and unhooked from it.
    assert svc.pipeline.listeners == [] and svc.command_listeners == []


async def test_busy_port_is_reported_not_fatal(demo_log: Path, tiny_model: Path, tmp_path: Path) -> None:
    svc = _service(demo_log, tiny_model)
    async with UiServer(svc, "127.0.0.1:0") as first:
        assert first.url is not None
        port = first.url.rsplit(":", 1)[1].strip("/")
        svc2 = _service(demo_log, tiny_model, ui={"listen": f"127.0.0.1:{port}"}, runtime_dir=tmp_path)
        svc2.components.append(ui_component)
        assert await svc2.run() == 0


# -- the command line ------------------------------------------------------------------------------
def test_replay_with_ui_serves_until_interrupted(demo_log: Path, tiny_model: Path, tmp_path: Path) -> None:
    config = tmp_path / "replay.yaml"
    config.write_text(json.dumps({"source": {"replay": str(demo_log)}, "model": str(tiny_model),
                                  "ui": {"listen": "127.0.0.1:0"}}))  # JSON is YAML
    # A bare --ui takes the config's address.
    cmd = [sys.executable, "-m", "uwbposed", "replay", str(demo_log), "--config", str(config), "--ui", "--speed", "0"]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        assert proc.stderr is not None
        url = operator_url = None
        for line in proc.stderr:
            if line.startswith("ui: http://"):
                # ui: http://127.0.0.1:PORT/ (overrides: http://127.0.0.1:PORT/?token=...)
                url, operator_url = line.split()[1], line.split()[3].rstrip(")")
            if "replay finished" in line:
                break
        assert url is not None and url.startswith("http://127.0.0.1:")
        status = asyncio.run(_get_json(url + "api/status"))
        assert status["source"]["finished"] is True
        assert status["frames"] > 300
        assert operator_url is not None and operator_url.startswith(url + "?token=")
        token = operator_url.split("?token=")[1]
        assert asyncio.run(_post_status(url + "api/override/hover")) == 401  # the terminal's token is needed
        # No control socket here: the refusal points at the URL this replay printed, not `ctl ui-url`.
        refusal = asyncio.run(_post_text(url + "api/override/hover"))
        assert "ctl ui-url" not in refusal and "`uwbposed replay --ui` printed" in refusal
        assert asyncio.run(_post_status(url + "api/override/hover", token)) == 409  # nothing left to hold
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err
        assert '"summary"' in err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


async def _get_json(url: str) -> Any:
    async with aiohttp.ClientSession() as http, http.get(url) as r:
        assert r.status == 200
        return await r.json()


async def _post_text(url: str) -> str:
    async with aiohttp.ClientSession() as http, http.post(url) as r:
        return await r.text()


async def _post_status(url: str, token: str | None = None) -> int:
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    async with aiohttp.ClientSession() as http, http.post(url, headers=headers) as r:
        return r.status
