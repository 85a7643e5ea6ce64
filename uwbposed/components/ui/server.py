"""The live view's web server: aiohttp in the daemon's own event loop, no second process.

    GET  /                     the page (static HTML/CSS/JS shipped in the package, no CDN)
    GET  /api/status           ``Service.status()`` plus what the page needs, as JSON
    GET  /api/events           Server-Sent Events: ``hello`` once, ``frame`` per frame, ``status`` at ~2 Hz
    POST /api/override/{hover|land|resume}   what ``uwbposed ctl`` does

The pipeline is never slowed by a viewer: the frame listener only appends a reference to the
frame to each client's bounded queue (the oldest is dropped when a client lags) and each client's
own task encodes and writes it.

Access: bound to loopback by default. With ``ui.token`` set (required off loopback), every
request needs it as ``Authorization: Bearer <token>``, ``?token=<token>`` (the page's and the
EventSource's URL) or the cookie the server sets after a good one; anything else gets 401.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import math
import signal
import sys
from collections import deque
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import urlsplit

import numpy as np
import numpy.typing as npt
import structlog
from aiohttp import web

from uwbposed.config import UiConfig, is_loopback, parse_listen
from uwbposed.types import POSTURES, Frame, Posture, Prediction

if TYPE_CHECKING:
    from uwbposed.service import Service

log = structlog.get_logger("uwbposed.components.ui")

STATIC_DIR = Path(__file__).with_name("static")
STATUS_INTERVAL_S = 0.5  # the robots' and counters' refresh on the page
CLIENT_QUEUE_EVENTS = 64  # ~4 s of frames at 15 Hz: a lagging viewer sees fresh data, not old
HISTORY_S = 30.0  # what a newly opened page gets to fill its plot
RECENT_COMMANDS = 8  # per robot, consecutive repeats folded into one row
SHUTDOWN_TIMEOUT_S = 1.0  # open event streams are closed by us; this only bounds stragglers
TOKEN_COOKIE = "uwbposed_token"

Handler = Callable[[web.Request], Awaitable[web.StreamResponse]]


def _num(x: float, nd: int = 3) -> float | None:
    """A JSON-safe rounded float (None for inf/nan: no sample yet)."""
    return round(float(x), nd) if math.isfinite(x) else None


def _ages(now: float, times: npt.NDArray[np.float64]) -> list[float | None]:
    return [_num(max(0.0, now - t)) for t in times.tolist()]


def _sse(event: str, data: Any) -> bytes:
    return f"event: {event}\ndata: {json.dumps(data, separators=(',', ':'), default=str)}\n\n".encode()


class _Lazy:
    """An event encoded the first time a client writes it, then shared by every client."""

    __slots__ = ("_data", "_encode", "is_frame")

    def __init__(self, encode: Callable[[], bytes], *, is_frame: bool = False) -> None:
        self._encode: Callable[[], bytes] | None = encode
        self._data = b""
        self.is_frame = is_frame  # so drops of frames can be counted apart from status events

    @classmethod
    def ready(cls, data: bytes) -> _Lazy:
        item = cls(lambda: data)
        item.encode()
        return item

    def encode(self) -> bytes:
        if self._encode is not None:
            self._data, self._encode = self._encode(), None
        return self._data


class _Client:
    def __init__(self, maxlen: int) -> None:
        self.queue: deque[_Lazy] = deque(maxlen=maxlen)
        self.wakeup = asyncio.Event()
        self.dropped = 0
        self.dropped_frames = 0

    def put(self, item: _Lazy) -> None:
        if len(self.queue) == self.queue.maxlen:
            self.dropped += 1  # deque(maxlen) drops the oldest itself
            self.dropped_frames += self.queue[0].is_frame
        self.queue.append(item)
        self.wakeup.set()


class UiServer:
    """The web UI of one :class:`Service`. ``async with UiServer(service) as ui: ...`` or, as a
    service component, ``service.components.append(UiServer(service).run)``."""

    def __init__(self, service: Service, listen: str = "127.0.0.1:8080", token: str | None = None, *,
                 queue_events: int = CLIENT_QUEUE_EVENTS, status_interval_s: float = STATUS_INTERVAL_S) -> None:
        UiConfig(listen=listen, token=token)  # the same rule as the config: off loopback needs a token
        self.service = service
        self.host, self.port = parse_listen(listen)
        self.token = token
        self.queue_events = queue_events
        self.status_interval_s = status_interval_s
        self.finished = False  # set by `replay --ui` once the recording has been played
        self.url: str | None = None
        p = service.pipeline
        self._pairs = [list(pair) for pair in p.assembler.pairs]
        self._history: deque[tuple[float, list[float], str | None, float | None, str | None]] = deque(
            maxlen=math.ceil(HISTORY_S * p.assembler.rate_hz) + 1)
        self._recent: dict[str, deque[list[Any]]] = {}
        self._clients: set[_Client] = set()
        self.viewer_connected = asyncio.Event()  # set when the first event stream opens
        self._dropped_gone = 0  # events dropped for clients that have since left
        self._dropped_frames_gone = 0  # of which frames
        self._closing = False
        self._frame_error_logged = False
        self._runner: web.AppRunner | None = None
        self._ticker: asyncio.Task[None] | None = None

    # -- lifecycle ------------------------------------------------------------------------
    async def start(self) -> str:
        """Bind and serve; returns the page's URL (the real port when 0 was asked)."""
        app = web.Application(middlewares=[self._guard])
        app.router.add_get("/", self._index)
        app.router.add_get("/api/status", self._status)
        app.router.add_get("/api/events", self._events)
        app.router.add_post("/api/override/{command:hover|land|resume}", self._override)
        app.router.add_static("/static/", STATIC_DIR, follow_symlinks=False)
        runner = web.AppRunner(app, access_log=None, shutdown_timeout=SHUTDOWN_TIMEOUT_S)
        await runner.setup()
        try:
            await web.TCPSite(runner, self.host, self.port).start()
        except BaseException:
            await runner.cleanup()
            raise
        self._runner = runner
        host, port = runner.addresses[0][:2]
        self.url = f"http://{f'[{host}]' if ':' in host else host}:{port}/"
        self.service.pipeline.listeners.append(self._on_frame)
        self.service.command_listeners.append(self._on_command)
        self._ticker = asyncio.create_task(self._status_ticker(), name="ui-status")
        log.info("ui_listening", url=self.url, token=self.token is not None)
        return self.url

    async def close(self) -> None:
        """Stop serving: end every event stream, then the server. Never raises."""
        self._closing = True
        with contextlib.suppress(ValueError):
            self.service.pipeline.listeners.remove(self._on_frame)
        with contextlib.suppress(ValueError):
            self.service.command_listeners.remove(self._on_command)
        if self._ticker is not None:
            self._ticker.cancel()
            await asyncio.gather(self._ticker, return_exceptions=True)
            self._ticker = None
        for c in self._clients:
            c.wakeup.set()
        if self._runner is not None:
            runner, self._runner = self._runner, None
            await runner.cleanup()

    async def __aenter__(self) -> UiServer:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def run(self, service: Service | None = None) -> None:
        """A service component: serve until cancelled."""
        await self.start()
        try:
            await asyncio.Event().wait()
        finally:
            await self.close()

    # -- data from the pipeline (synchronous, must stay cheap) ---------------------------------
    def _on_frame(self, frame: Frame, pred: Prediction | None, posture: Posture | None) -> None:
        try:
            self._take_frame(frame, pred, posture)
        except Exception as e:  # noqa: BLE001 - a bug in the view must never stop the robots' pipeline
            if not self._frame_error_logged:
                self._frame_error_logged = True
                log.error("ui_frame_error", error=f"{type(e).__name__}: {e}")

    def _take_frame(self, frame: Frame, pred: Prediction | None, posture: Posture | None) -> None:
        label = pred.label if pred is not None else None
        conf = pred.confidence if pred is not None else None
        state = posture.state if posture is not None else None
        self._history.append((frame.t, frame.values.tolist(), label, conf, state))
        if not self._clients:
            return
        _, times = self.service.pipeline.assembler.last_samples()
        t, values = frame.t, frame.values

        def encode() -> bytes:
            return _sse("frame", {
                "t": round(t, 3), "d": [_num(v) for v in values.tolist()], "age": _ages(t, times),
                "label": label, "confidence": _num(conf) if conf is not None else None, "posture": state,
            })

        item = _Lazy(encode, is_frame=True)
        for c in self._clients:
            c.put(item)

    def _on_command(self, t: float, robot: str, command: str) -> None:
        rows = self._recent.setdefault(robot, deque(maxlen=RECENT_COMMANDS))
        if rows and rows[-1][1] == command:
            rows[-1][0], rows[-1][2] = round(t, 3), rows[-1][2] + 1
        else:
            rows.append([round(t, 3), command, 1])

    # -- payloads ---------------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        """``Service.status()`` and what the page shows besides: live pair ages, recent commands."""
        svc = self.service
        s = svc.status()
        now = svc.clock.now()
        values, times = svc.pipeline.assembler.last_samples()
        s["t"] = round(now, 3)
        s["ranges"] = {"d": [_num(v) if math.isfinite(tt) else None for v, tt in zip(values.tolist(), times.tolist(),
                                                                                    strict=True)],
                       "age": _ages(now, times)}
        s["recent_commands"] = {name: [list(r) for r in rows] for name, rows in self._recent.items()}
        s["override"] = svc.override_state  # the service's own, not one runner's mailbox
        s["source"] = {**s.get("source", {}), "replay": svc.replay.name if svc.replay else None,
                       "speed": svc.speed, "finished": self.finished}
        s["ui"] = {"clients": len(self._clients), "dropped": self._dropped_gone + sum(c.dropped for c in self._clients),
                   "dropped_frames": self._dropped_frames_gone + sum(c.dropped_frames for c in self._clients)}
        return s

    def hello(self) -> dict[str, Any]:
        svc = self.service
        a = svc.pipeline.assembler
        horizon = (self._history[-1][0] - HISTORY_S) if self._history else 0.0
        return {
            "nodes": list(a.nodes), "pairs": self._pairs, "rate_hz": a.rate_hz, "stale_s": a.stale_s,
            "postures": list(POSTURES), "model": svc.model is not None, "history_s": HISTORY_S,
            "history": [[round(t, 3), [_num(v) for v in d], lab, _num(c) if c is not None else None, st]
                        for t, d, lab, c, st in self._history if t >= horizon],
        }

    async def _status_ticker(self) -> None:
        while True:
            await asyncio.sleep(self.status_interval_s)
            if self._clients:
                try:
                    item = _Lazy.ready(_sse("status", self.status()))
                except Exception as e:  # noqa: BLE001 - e.g. a robot plugin's status(); try again next tick
                    log.warning("ui_status_error", error=f"{type(e).__name__}: {e}")
                    continue
                for c in self._clients:
                    c.put(item)

    # -- HTTP --------------------------------------------------------------------------------
    @web.middleware
    async def _guard(self, request: web.Request, handler: Handler) -> web.StreamResponse:
        set_cookie = False
        if self.token is not None:
            given = request.query.get("token") or request.cookies.get(TOKEN_COOKIE)
            auth = request.headers.get("Authorization", "")
            if auth.startswith("Bearer "):
                given = auth[len("Bearer "):].strip()
            if not given or not hmac.compare_digest(given.encode(), self.token.encode()):
                raise web.HTTPUnauthorized(text="401: this page needs the ui token (?token=... or "
                                                "Authorization: Bearer ...)\n", headers={"WWW-Authenticate": "Bearer"})
            set_cookie = request.cookies.get(TOKEN_COOKIE) != self.token
        elif not _loopback_host(request.host):
            # Loopback without a token: a page elsewhere must not reach us by DNS rebinding.
            raise web.HTTPForbidden(text=f"403: unexpected Host {request.host!r}\n")
        if request.method == "POST":
            origin = request.headers.get("Origin")
            if origin and urlsplit(origin).netloc != request.host:
                raise web.HTTPForbidden(text="403: cross-origin request refused\n")  # another site's form
        resp = await handler(request)
        if set_cookie and not resp.prepared:
            resp.set_cookie(TOKEN_COOKIE, self.token or "", httponly=True, samesite="Strict", path="/")
        return resp

    async def _index(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-cache"})

    async def _status(self, request: web.Request) -> web.Response:
        return web.json_response(self.status(), dumps=lambda d: json.dumps(d, default=str))

    async def _override(self, request: web.Request) -> web.Response:
        command = request.match_info["command"]
        if self.finished:
            raise web.HTTPConflict(text="409: the replay has ended; its robots were already sent their safe state\n")
        self.service.override(command)
        log.warning("ui_override", command=command, peer=request.remote)
        return web.json_response({"ok": True, "override": None if command == "resume" else command})

    async def _events(self, request: web.Request) -> web.StreamResponse:
        resp = web.StreamResponse(headers={"Content-Type": "text/event-stream", "Cache-Control": "no-cache",
                                           "X-Accel-Buffering": "no"})
        if self.token is not None and request.cookies.get(TOKEN_COOKIE) != self.token:
            resp.set_cookie(TOKEN_COOKIE, self.token, httponly=True, samesite="Strict", path="/")
        await resp.prepare(request)
        client = _Client(self.queue_events)
        self._clients.add(client)
        self.viewer_connected.set()
        try:
            await resp.write(b"retry: 1000\n" + _sse("hello", self.hello()) + _sse("status", self.status()))
            while not self._closing:
                await client.wakeup.wait()
                client.wakeup.clear()
                while client.queue and not self._closing:
                    await resp.write(client.queue.popleft().encode())
        except ConnectionError:
            pass  # the viewer went away
        finally:
            self._clients.discard(client)
            self._dropped_gone += client.dropped
            self._dropped_frames_gone += client.dropped_frames
        return resp


def _loopback_host(host_header: str) -> bool:
    host = host_header.rsplit(":", 1)[0] if not host_header.endswith("]") else host_header
    return is_loopback(host.strip("[]"))


async def ui_component(service: Service) -> None:
    """The ``ui:`` section of the config as a service component (a busy port is logged, not fatal:
    the robots matter more than the view of them)."""
    cfg = service.config.root.ui or UiConfig()
    server = UiServer(service, cfg.listen, cfg.token)
    try:
        await server.run(service)
    except OSError as e:
        log.error("ui_failed", listen=cfg.listen, error=str(e))


async def replay_with_ui(service: Service, cfg: UiConfig) -> int:
    """``replay --ui``: serve the page while the recording plays, then keep showing its last state
    until Ctrl-C or SIGTERM, so the session can be looked at after the fact. A stop signal during
    the replay ends both at once."""
    async with UiServer(service, cfg.listen, cfg.token) as server:
        hint = " (add ?token=<ui.token>)" if cfg.token else ""
        print(f"ui: {server.url}{hint}", file=sys.stderr, flush=True)
        rc = await service.run()
        if service.stop_event.is_set():
            return rc
        server.finished = True
        print("ui: replay finished; still serving the last state, Ctrl-C to quit", file=sys.stderr, flush=True)
        await _until_signal()
    return rc


async def _until_signal() -> None:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    sigs = (signal.SIGINT, signal.SIGTERM)
    for sig in sigs:
        loop.add_signal_handler(sig, stop.set)
    try:
        await stop.wait()
    finally:
        for sig in sigs:
            loop.remove_signal_handler(sig)
