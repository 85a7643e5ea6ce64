"""The live view's web server: aiohttp in the daemon's own event loop, no second process.

    GET  /                     the page (static HTML/CSS/JS shipped in the package, no CDN)
    GET  /api/status           ``Service.status()`` plus what the page needs, as JSON
    GET  /api/events           Server-Sent Events: ``hello`` once, ``frame`` per frame, ``status`` at ~2 Hz
    POST /api/override/{hover|land|resume}   what ``uwbposed ctl`` does; always needs the token
    POST /api/arm, /api/disarm               ``uwbposed ctl arm`` (answers once armed, or why not), ``disarm``;
                                             the token too (``/api/stance`` is ``/api/arm``)

The pipeline is never slowed by a viewer: the frame listener only appends a reference to the
frame to each client's bounded queue (the oldest is dropped when a client lags) and each client's
own task encodes and writes it. What every viewer is sent on arrival is built once and shared:
the ``hello``'s 30 s of history from rows each encoded once, the ``status`` at most once per
status interval (or when the override changes).

Clients are bounded (:mod:`uwbposed.components.listen`): at most ``ui.max_connections`` viewers at
once, and ``OPERATOR_SLOTS`` connections more that the viewers cannot take: a request that carries
the token is always served (the operator's page, its stream and buttons), one without it past
the viewers' share is answered 503 and closed; past both, a new connection is answered 503 at
once, unless one that has sent nothing yet makes room; ``ACCEPT_RATE_PER_S`` new ones a second, none when the
process nears its descriptor limit; a connection must send its request within
``REQUEST_TIMEOUT_S``, may then idle ``KEEPALIVE_TIMEOUT_S``; a viewer that reads nothing for
``WRITE_TIMEOUT_S`` is dropped.

Access: bound to loopback by default. Overrides always need the token: ``ui.token``, else one
generated at start (the daemon keeps it in an owner-only file beside its control socket, and
``uwbposed ctl ui-url`` prints the page's URL with it). With ``ui.token`` set (required off
loopback), every request needs it, as ``Authorization: Bearer <token>``, ``?token=<token>`` (the
page's and the EventSource's URL) or the cookie the server sets after a good one; anything else
gets 401. Without it, reading (the page, status, events) is open on loopback.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import math
import os
import secrets
import socket
import stat
import sys
import time
from collections import deque
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import urlsplit

import numpy as np
import numpy.typing as npt
import structlog
from aiohttp import web

from uwbposed.components.control import ControlError, prepare_dir, server_path
from uwbposed.components.listen import Doorman, fd_limit, raise_fd_limit
from uwbposed.config import UiConfig, is_loopback, parse_listen
from uwbposed.signals import on_stop_signals
from uwbposed.types import Frame, Posture, Prediction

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
TOKEN_FILE = "ui-token"  # beside the control socket, owner-only
ACCEPT_RATE_PER_S = 50.0  # new connections a second (a burst of max_connections)
LISTEN_BACKLOG = 128
REQUEST_TIMEOUT_S = 5.0  # from the connection to its first request's head
KEEPALIVE_TIMEOUT_S = 15.0  # idle between requests
WRITE_TIMEOUT_S = 30.0  # a viewer whose stream takes nothing for this long is dropped
FD_RESERVE_FRACTION = 4  # the view stops accepting with fewer than limit/4 descriptors left
OPERATOR_SLOTS = 4  # connections past ui.max_connections, for requests that carry the token
REFUSAL = (b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: text/plain\r\nContent-Length: 43\r\n"
           b"Retry-After: 5\r\nConnection: close\r\n\r\n503: too many connections to the live view\n")

Handler = Callable[[web.Request], Awaitable[web.StreamResponse]]


def _num(x: float, nd: int = 3) -> float | None:
    """A JSON-safe rounded float (None for inf/nan: no sample yet)."""
    return round(float(x), nd) if math.isfinite(x) else None


def _ages(now: float, times: npt.NDArray[np.float64]) -> list[float | None]:
    return [_num(max(0.0, now - t)) for t in times.tolist()]


def _json(data: Any) -> bytes:
    return json.dumps(data, separators=(",", ":"), default=str).encode()


def _sse(event: str, data: Any) -> bytes:
    return _sse_bytes(event, _json(data))


def _sse_bytes(event: str, data: bytes) -> bytes:
    return b"event: " + event.encode() + b"\ndata: " + data + b"\n\n"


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
    service component, ``service.components.append(UiServer(service).run)``.

    ``token``: ``ui.token``, needed by every request. ``override_token``: without ``token``, the
    one overrides need (default: a new random one); :attr:`operator_url` carries it. ``where_url``:
    where the operator finds that URL (the daemon: ``uwbposed ctl ui-url``), said to a request
    without the token."""

    def __init__(self, service: Service, listen: str = "127.0.0.1:8080", token: str | None = None, *,
                 override_token: str | None = None, max_connections: int | None = None,
                 queue_events: int = CLIENT_QUEUE_EVENTS, status_interval_s: float = STATUS_INTERVAL_S,
                 where_url: str = "the URL `uwbposed ctl ui-url` prints") -> None:
        cfg = UiConfig(listen=listen, token=token)  # the same rule as the config: off loopback needs a token
        self.service = service
        self.host, self.port = parse_listen(listen)
        self.token = token
        self.where_url = where_url
        self._secret = token or override_token or secrets.token_urlsafe(32)
        self.max_connections = max_connections or cfg.max_connections
        self.queue_events = queue_events
        self.status_interval_s = status_interval_s
        self.finished = False  # set by `replay --ui` once the recording has been played
        self.url: str | None = None
        self.operator_url: str | None = None  # url with the token: overrides work from this page
        self.doorman: Doorman | None = None
        p = service.pipeline
        a = p.assembler
        # The hello's unchanging part, encoded once; its history rows are each encoded once.
        self._hello_head = _json({
            "nodes": list(a.nodes), "pairs": [list(pair) for pair in a.pairs], "rate_hz": a.rate_hz,
            "stale_s": a.stale_s, "postures": list(service.vocabulary()), "model": service.model is not None,
            "history_s": HISTORY_S})[:-1] + b',"history":['
        self._history: deque[tuple[float, _Lazy]] = deque(maxlen=math.ceil(HISTORY_S * a.rate_hz) + 1)
        self._history_version = 0  # frames taken: the hello built for a version is shared
        self._hello: tuple[int, bytes] | None = None
        self._status_cache: tuple[float, tuple[str | None, bool], bytes] | None = None
        self._recent: dict[str, deque[list[Any]]] = {}
        self._clients: set[_Client] = set()
        self.viewer_connected = asyncio.Event()  # set when the first event stream opens
        self._dropped_gone = 0  # events dropped for clients that have since left
        self._dropped_frames_gone = 0  # of which frames
        self._closing = False
        self._frame_error_logged = False
        self._runner: web.AppRunner | None = None
        self._sock: socket.socket | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._awaiting_request: dict[asyncio.Transport, asyncio.TimerHandle] = {}
        self._operators: set[asyncio.BaseTransport] = set()  # connections that sent the token

    # -- lifecycle ------------------------------------------------------------------------
    async def start(self) -> str:
        """Bind and serve; returns the page's URL (the real port when 0 was asked)."""
        app = web.Application(middlewares=[self._guard])
        app.router.add_get("/", self._index)
        app.router.add_get("/api/status", self._status)
        app.router.add_get("/api/events", self._events)
        app.router.add_post("/api/override/{command:hover|land|resume}", self._override)
        app.router.add_post("/api/{command:arm|stance}", self._arm)
        app.router.add_post("/api/disarm", self._disarm)
        app.router.add_static("/static/", STATIC_DIR, follow_symlinks=False)
        runner = web.AppRunner(app, access_log=None, shutdown_timeout=SHUTDOWN_TIMEOUT_S,
                               keepalive_timeout=KEEPALIVE_TIMEOUT_S)
        await runner.setup()
        try:
            sock = _listen_tcp(self.host, self.port)
        except BaseException:
            await runner.cleanup()
            raise
        self._runner, self._sock = runner, sock
        host, port = sock.getsockname()[:2]
        self.url = f"http://{f'[{host}]' if ':' in host else host}:{port}/"
        self.operator_url = f"{self.url}?token={self._secret}"
        self.doorman = Doorman("ui", sock, self._admit, limit=self.max_connections + OPERATOR_SLOTS,
                               rate_per_s=ACCEPT_RATE_PER_S,
                         reserve=fd_limit() // FD_RESERVE_FRACTION, refusal=REFUSAL, make_room=self._evict_idle)
        self.service.pipeline.listeners.append(self._on_frame)
        self.service.command_listeners.append(self._on_command)
        self.service.ui_url = self.operator_url
        self._tasks = [asyncio.create_task(self.doorman.serve(), name="ui-accept"),
                       asyncio.create_task(self._status_ticker(), name="ui-status")]
        # What the operator does to use the buttons (and, with ui.token, to see the page at all).
        access = ("every request needs ui.token (?token=<ui.token> or Authorization: Bearer)" if self.token is not None
                  else f"the page is open on loopback; its buttons need the token: open {self.where_url}")
        log.info("ui_listening", url=self.url, access=access, max_connections=self.max_connections)
        return self.url

    async def close(self) -> None:
        """Stop serving: end every event stream, then the server. Never raises."""
        self._closing = True
        with contextlib.suppress(ValueError):
            self.service.pipeline.listeners.remove(self._on_frame)
        with contextlib.suppress(ValueError):
            self.service.command_listeners.remove(self._on_command)
        if self.service.ui_url == self.operator_url:
            self.service.ui_url = None
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks = []
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        if self.doorman is not None:
            self.doorman.refusals.close()
        for handle in self._awaiting_request.values():
            handle.cancel()
        self._awaiting_request.clear()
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

    async def _admit(self, conn: socket.socket) -> None:
        """Hand an accepted connection to aiohttp; it must send a request in time."""
        assert self._runner is not None and self._runner.server is not None
        loop = asyncio.get_running_loop()
        transport, _ = await loop.connect_accepted_socket(self._runner.server, conn)
        self._awaiting_request[transport] = loop.call_later(REQUEST_TIMEOUT_S, self._no_request, transport)

    def _evict_idle(self) -> bool:
        """Full: close the oldest connection that has not sent a request yet, if any, so that idle
        connections (off loopback: before any token was checked) never keep out a client that asks."""
        while self._awaiting_request:
            transport, handle = next(iter(self._awaiting_request.items()))
            del self._awaiting_request[transport]
            handle.cancel()
            if not transport.is_closing():
                assert self.doorman is not None
                self.doorman.refusals.add("evicted")
                transport.abort()
                return True
        return False

    def _no_request(self, transport: asyncio.Transport) -> None:
        del self._awaiting_request[transport]
        if not transport.is_closing():
            assert self.doorman is not None
            self.doorman.refusals.add("no_request")
            transport.close()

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
        t, values = frame.t, frame.values

        def row() -> bytes:  # encoded when a hello first needs it, then kept
            return _json([round(t, 3), [_num(v) for v in values.tolist()], label,
                          _num(conf) if conf is not None else None, state])

        self._history.append((t, _Lazy(row)))
        self._history_version += 1
        if not self._clients:
            return
        _, times = self.service.pipeline.assembler.last_samples()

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
                   "dropped_frames": self._dropped_frames_gone + sum(c.dropped_frames for c in self._clients),
                   "connections": self.doorman.active if self.doorman else 0,
                   "refused": dict(self.doorman.refusals.total) if self.doorman else {}}
        return s

    def status_json(self) -> bytes:
        """:meth:`status` encoded, shared by every client for one status interval (sooner when
        the override or the end of a replay changes it)."""
        key = (self.service.override_state, self.finished)
        now = time.monotonic()
        cached = self._status_cache
        if cached is None or cached[1] != key or now - cached[0] >= self.status_interval_s:
            cached = self._status_cache = (now, key, _json(self.status()))
        return cached[2]

    def hello_event(self) -> bytes:
        """The ``hello`` event: layout and the last 30 s, built once per frame for every viewer."""
        if self._hello is None or self._hello[0] != self._history_version:
            horizon = (self._history[-1][0] - HISTORY_S) if self._history else 0.0
            rows = b",".join(r.encode() for t, r in self._history if t >= horizon)
            self._hello = (self._history_version, _sse_bytes("hello", self._hello_head + rows + b"]}"))
        return self._hello[1]

    async def _status_ticker(self) -> None:
        while True:
            await asyncio.sleep(self.status_interval_s)
            if self._clients:
                try:
                    item = _Lazy.ready(_sse_bytes("status", self.status_json()))
                except Exception as e:  # noqa: BLE001 - e.g. a robot plugin's status(); try again next tick
                    log.warning("ui_status_error", error=f"{type(e).__name__}: {e}")
                    continue
                for c in self._clients:
                    c.put(item)

    # -- HTTP --------------------------------------------------------------------------------
    @web.middleware
    async def _guard(self, request: web.Request, handler: Handler) -> web.StreamResponse:
        if request.transport is not None and (waiting := self._awaiting_request.pop(request.transport, None)):
            waiting.cancel()  # it sent its request in time
        authorized = self._authorized(request)
        if not authorized:
            if self.token is not None:
                raise _closing(web.HTTPUnauthorized(
                    text="401: this page needs the ui token (?token=... or Authorization: Bearer ...)\n",
                    headers={"WWW-Authenticate": "Bearer"}))
            if not _loopback_host(request.host):
                # Loopback without a token: a page elsewhere must not reach us by DNS rebinding.
                raise _closing(web.HTTPForbidden(text=f"403: unexpected Host {request.host!r}\n"))
            if request.method == "POST":
                # The same authority as the owner-only control socket: only its user has the token.
                raise _closing(web.HTTPUnauthorized(
                    text=f"401: overrides need the ui token: open {self.where_url}\n",
                    headers={"WWW-Authenticate": "Bearer"}))
        if request.transport is not None:
            if authorized:
                self._operators.add(request.transport)
            elif request.transport not in self._operators and self._viewer_connections() > self.max_connections:
                # The viewers' share is full: what is left is the operator's.
                assert self.doorman is not None
                self.doorman.refusals.add("viewers_full")
                raise _closing(web.HTTPServiceUnavailable(text="503: too many connections to the live view\n",
                                                          headers={"Retry-After": "5"}))
        if request.method == "POST":
            origin = request.headers.get("Origin")
            if origin and urlsplit(origin).netloc != request.host:
                raise web.HTTPForbidden(text="403: cross-origin request refused\n")  # another site's form
        resp = await handler(request)
        if authorized and not resp.prepared:
            self._set_cookie(request, resp)
        return resp

    def _viewer_connections(self) -> int:
        """Open connections that sent a request without the token (the operator's sent it; the
        rest have sent nothing yet, and make room when the view is full)."""
        self._operators = {t for t in self._operators if not t.is_closing()}
        active = self.doorman.active if self.doorman is not None else 0
        return active - len(self._operators) - sum(not t.is_closing() for t in self._awaiting_request)

    def _authorized(self, request: web.Request) -> bool:
        given = request.query.get("token") or request.cookies.get(TOKEN_COOKIE)
        auth = request.headers.get("Authorization", "")
        if auth.startswith("Bearer "):
            given = auth[len("Bearer "):].strip()
        return given is not None and hmac.compare_digest(given.encode(), self._secret.encode())

    def _set_cookie(self, request: web.Request, resp: web.StreamResponse) -> None:
        """After a good token: the cookie, so the page's own files, stream and overrides carry it."""
        if request.cookies.get(TOKEN_COOKIE) != self._secret:
            resp.set_cookie(TOKEN_COOKIE, self._secret, httponly=True, samesite="Strict", path="/")

    async def _index(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-cache"})

    async def _status(self, request: web.Request) -> web.Response:
        return web.Response(body=self.status_json(), content_type="application/json")

    async def _override(self, request: web.Request) -> web.Response:
        command = request.match_info["command"]
        if self.finished:
            raise web.HTTPConflict(text="409: the replay has ended; its robots were already sent their safe state\n")
        self.service.override(command, via=f"ui {request.remote}")  # logged there, rate-limited
        return web.json_response({"ok": True, "override": None if command == "resume" else command})

    async def _arm(self, request: web.Request) -> web.Response:
        if self.finished:
            raise web.HTTPConflict(text="409: the replay has ended\n")
        log.warning("ui_arm", peer=request.remote)
        self._status_cache = None  # every viewer sees the arming under way at the next status
        reply = await self.service.arm()
        self._status_cache = None
        return web.json_response(reply, status=200 if reply["ok"] else 409)

    async def _disarm(self, request: web.Request) -> web.Response:
        if self.finished:
            raise web.HTTPConflict(text="409: the replay has ended\n")
        log.warning("ui_disarm", peer=request.remote)
        reply = self.service.disarm()
        self._status_cache = None
        return web.json_response(reply, status=200 if reply["ok"] else 409)

    async def _events(self, request: web.Request) -> web.StreamResponse:
        resp = web.StreamResponse(headers={"Content-Type": "text/event-stream", "Cache-Control": "no-cache",
                                           "X-Accel-Buffering": "no"})
        if self._authorized(request):
            self._set_cookie(request, resp)
        await resp.prepare(request)
        client = _Client(self.queue_events)
        self._clients.add(client)
        self.viewer_connected.set()
        try:
            async with asyncio.timeout(WRITE_TIMEOUT_S):
                await resp.write(b"retry: 1000\n" + self.hello_event()
                                 + _sse_bytes("status", self.status_json()))
            while not self._closing:
                await client.wakeup.wait()
                client.wakeup.clear()
                while client.queue and not self._closing:
                    async with asyncio.timeout(WRITE_TIMEOUT_S):
                        await resp.write(client.queue.popleft().encode())
        except ConnectionError:
            pass  # the viewer went away
        except TimeoutError:
            assert self.doorman is not None
            self.doorman.refusals.add("stalled")  # it takes nothing: its slot goes to someone else
            if request.transport is not None:
                request.transport.abort()
        finally:
            self._clients.discard(client)
            self._dropped_gone += client.dropped
            self._dropped_frames_gone += client.dropped_frames
        return resp


def _closing(exc: web.HTTPException) -> web.HTTPException:
    """A refusal that also closes the connection (a refused client keeps no slot)."""
    exc.force_close()
    return exc


def _listen_tcp(host: str, port: int) -> socket.socket:
    """A listening, non-blocking TCP socket on the first address ``host`` resolves to."""
    family, _, _, _, addr = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)[0]
    sock = socket.create_server(addr[:2], family=family, backlog=LISTEN_BACKLOG)
    sock.setblocking(False)
    return sock


def load_or_create_token(path: Path) -> str:
    """The override token kept in ``path`` (owner-only): the one there if it is ours, else a new one."""
    prepare_dir(path.parent)
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
        with os.fdopen(fd, encoding="ascii", errors="replace") as f:
            st = os.fstat(f.fileno())
            token = f.read(200).strip()
            if (stat.S_ISREG(st.st_mode) and st.st_uid == os.getuid() and not st.st_mode & 0o077
                    and len(token) >= 32 and token.replace("-", "").replace("_", "").isalnum() and token.isascii()):
                return token
    token = secrets.token_urlsafe(32)
    tmp = path.with_name(f".{path.name}.{os.getpid()}")
    tmp.unlink(missing_ok=True)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write(token + "\n")
    os.replace(tmp, path)
    return token


def _loopback_host(host_header: str) -> bool:
    host = host_header.rsplit(":", 1)[0] if not host_header.endswith("]") else host_header
    return is_loopback(host.strip("[]"))


async def ui_component(service: Service) -> None:
    """The ``ui:`` section of the config as a service component (a busy port is logged, not fatal:
    the robots matter more than the view of them). Without ``ui.token`` the override token is
    kept in ``ui-token`` beside the control socket, owner-only, the same from one start to the next."""
    cfg = service.config.root.ui or UiConfig()
    try:
        override_token = None
        if cfg.token is None:
            override_token = load_or_create_token(server_path(service.config.root.control.socket).parent / TOKEN_FILE)
        server = UiServer(service, cfg.listen, cfg.token, override_token=override_token,
                          max_connections=cfg.max_connections)
        await server.run(service)
    except (OSError, ControlError) as e:
        log.error("ui_failed", listen=cfg.listen, error=str(e))


async def replay_with_ui(service: Service, cfg: UiConfig) -> int:
    """``replay --ui``: serve the page while the recording plays, then keep showing its last state
    until Ctrl-C or SIGTERM, so the session can be looked at after the fact. A stop signal during
    the replay ends both at once."""
    raise_fd_limit()
    # No control socket in a replay: the URL with the token is the one printed below.
    where = ("the page with ?token=<ui.token>" if cfg.token else
             "the URL after `overrides:` that `uwbposed replay --ui` printed (its token is this replay's)")
    async with UiServer(service, cfg.listen, cfg.token, max_connections=cfg.max_connections,
                        where_url=where) as server:
        # A configured token is not printed; a generated one is this terminal's to use.
        hint = " (add ?token=<ui.token>)" if cfg.token else f" (overrides: {server.operator_url})"
        print(f"ui: {server.url}{hint}", file=sys.stderr, flush=True)
        rc = await service.run()
        if service.stop_event.is_set():
            return rc
        server.finished = True
        print("ui: replay finished; still serving the last state, Ctrl-C to quit", file=sys.stderr, flush=True)
        await _until_signal()
    return rc


async def _until_signal() -> None:
    stop = asyncio.Event()
    with on_stop_signals(stop.set):
        await stop.wait()
