"""One Zenoh session per robot backend or Zenoh source, with the asyncio side of it done once.

eclipse-zenoh 1.x for Python has no asyncio API: ``zenoh.open`` blocks (so it runs on a daemon
thread of its own, :func:`_in_thread`), and callbacks run on Zenoh's own threads (so they hand
results to the loop with ``loop.call_soon_threadsafe``).

How "connected" is known (zenoh 1.x):
- client mode: ``zenoh.open`` raises ``ZError`` when its ``connect`` endpoints do not answer
  within ``connect/timeout_ms`` (our ``connect_timeout_s``; zenoh retries inside it), because
  ``connect/exit_on_failure`` is true for clients. With it, zenoh 1.10 fails the open when *any*
  endpoint is dead, even if another answers; so a peer keeps it off: it joins whichever of its
  endpoints answer within the timeout (a robot host connected to two operators' Pis, one of them
  off), keeps trying the others in the background, and counts as connected once one is there.
- a transport events listener (``session.info.declare_transport_events_listener``, with
  ``history``) reports each transport to a router or peer opening (PUT) and closing (DELETE).
  Its callback counts them on the loop; zero transports means no route to anybody, so a
  ``put`` would be dropped silently: :meth:`ZenohLink.check` raises ``ConnectionError`` then
  and the core runner closes the session and reconnects with its backoff.

A router lost without a TCP close (out of Wi-Fi range) is found when its lease expires: zenoh
expires a link after the lease the *other end* announced (10 s by default), so a short
``transport/link/tx/lease`` in the bridge's config is what makes that fast.

Zenoh would also reconnect a client session by itself; we close it and open a fresh one
instead, so that reconnects follow the daemon's one backoff policy and the robot's
``connect()`` can send its safe setpoint first.

Received samples are untrusted input: a subscriber's callback drops a payload over its
``max_bytes`` on the Zenoh thread, and hands the rest to the loop through a bounded inbox
(one ``call_soon_threadsafe`` per batch, the oldest dropped when the loop lags), so a flood
on the network costs bounded memory and never queues the loop without limit.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import ipaddress
import json
import os
import re
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, TypeVar

import structlog
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from uwbposed.robots.base import RobotConfig

log = structlog.get_logger("uwbposed.zenoh")

# Settings of zenoh's ``transport/link/tls`` section (zenoh 1.x) that name a file.
_TLS_FILE_KEYS = ("root_ca_certificate", "listen_private_key", "listen_certificate",
                  "connect_private_key", "connect_certificate")
_KEY_FORBIDDEN = ("*", "$", "?", "#")  # wildcard and selector characters: not a publishable key
INBOX_SAMPLES = 256  # samples of one subscriber waiting for the loop; older ones are dropped
ALIVE_PENDING = 1024  # token changes of one liveliness subscriber waiting for the loop, by key
MAX_ATTACHMENT_BYTES = 256  # an attachment past this is dropped with its sample (ours are 65 bytes)
CLOSE_RECHECK_S = (0.25, 2.0)  # after a close event, when to look again at a node still listed


def check_key(key: str, what: str = "key") -> str:
    """A concrete Zenoh key: no leading/trailing '/', no '//', no wildcards. Returns the key."""
    if not key:
        raise ValueError(f"{what} must not be empty")
    if key.startswith("/") or key.endswith("/"):
        raise ValueError(f"{what} {key!r}: a Zenoh key may not start or end with '/' (write {key.strip('/')!r})")
    if "//" in key:
        raise ValueError(f"{what} {key!r}: a Zenoh key may not contain '//'")
    bad = [c for c in _KEY_FORBIDDEN if c in key]
    if bad or any(c.isspace() for c in key):
        chars = " ".join(_KEY_FORBIDDEN)
        raise ValueError(f"{what} {key!r}: a Zenoh key to publish on may not contain spaces or {chars}")
    return key


def check_chunk(name: str, what: str) -> str:
    """A name that is one chunk of a Zenoh key (a wearer's, in ``uwbposed/<wearer>/posture``)."""
    check_key(name, what)
    if "/" in name:
        raise ValueError(f"{what} {name!r}: names a Zenoh key, so it may not contain '/'")
    return name


class ZenohConfig(BaseModel):
    """A Zenoh session's settings: the ``turtlebot4`` and ``zenoh`` backends' and the Zenoh source's.

    Cross-field checks are field validators (fields are validated in this order) so that each
    error names its field."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    mode: Literal["client", "peer"] = Field("client", description="client of a router (the bridge), or a peer")
    scouting: bool = Field(False, description="multicast scouting (off: only the endpoints given)")
    listen: list[str] = Field(default_factory=list, description="endpoints to listen on, e.g. tcp/0.0.0.0:7447")
    connect: list[str] = Field(default_factory=list, validate_default=True,
                               description="endpoints to connect to, e.g. tcp/192.168.1.20:7447")
    tls: dict[str, str | bool | int] | None = Field(
        None, description="zenoh transport/link/tls settings, e.g. root_ca_certificate: /etc/uwbposed/ca.pem")
    zenoh_config: Path | None = Field(
        None, description="a zenoh config file (.json5) the session starts from: TLS/mTLS, usrpwd, access "
                          "control, ...; mode, endpoints, scouting and the settings here go over it "
                          "(relative to the config's folder)")
    require_peer: bool = Field(True, description="count as connected only with a router or peer on the other end")
    connect_timeout_s: float = Field(2.0, gt=0.0, le=60.0, validate_default=True,
                                     description="how long one open may take, waiting for a router or peer (s)")
    lease_s: float | None = Field(
        None, gt=0.0, le=3600.0,
        description="the lease we announce (zenoh's transport/link/tx/lease, default 10 s): the other end "
                    "drops us after this long without a word. We drop a silent router after *its* lease, so "
                    "set a short one in the bridge's config to find a router lost without a TCP close")

    @field_validator("listen")
    @classmethod
    def _listen(cls, v: list[str]) -> list[str]:
        _check_setting("listen/endpoints", v)
        return v

    @field_validator("connect")
    @classmethod
    def _connect(cls, v: list[str], info: ValidationInfo) -> list[str]:
        _check_setting("connect/endpoints", v)
        if not v and not info.data.get("scouting"):
            if info.data.get("mode") == "client":
                raise ValueError("a client needs an endpoint to connect to, e.g. [tcp/192.168.1.20:7447] "
                                 "(or scouting: true)")
            if not info.data.get("listen"):
                raise ValueError("a peer needs endpoints to connect to or to listen on (or scouting: true)")
        return v

    @field_validator("tls")
    @classmethod
    def _tls(cls, v: dict[str, str | bool | int] | None) -> dict[str, str | bool | int] | None:
        for key, value in (v or {}).items():
            _check_setting(f"transport/link/tls/{key}", value)
            if key in _TLS_FILE_KEYS and isinstance(value, str) and not Path(value).is_file():
                raise ValueError(f"{key}: no such file {value}")
        return v

    @field_validator("connect_timeout_s")
    @classmethod
    def _connect_timeout(cls, v: float, info: ValidationInfo) -> float:
        limit = info.data.get("command_timeout_s")
        if isinstance(limit, float) and v >= limit:
            raise ValueError(f"connect_timeout_s ({v} s) must be below command_timeout_s ({limit} s), "
                             "which bounds the whole connect")
        return v


def _check_setting(key: str, value: Any) -> None:
    """Let zenoh itself check one setting (endpoint syntax, known TLS keys)."""
    import zenoh

    try:
        zenoh.Config().insert_json5(key, json.dumps(value))
    except zenoh.ZError as e:
        what = key.replace("transport/link/tls/", "tls setting ").replace("/endpoints", " endpoints")
        raise ValueError(f"zenoh refused {what} {json.dumps(value)}: {_short(e)}") from None


def _short(e: BaseException) -> str:
    """A ZError's text without the Rust debug wrapping and source locations."""
    text = str(e)
    m = re.search(r'(?:msg: |Str\()"(.*?)(?: at /[^"]*)?"', text)
    return m.group(1) if m else text.split(" at /", 1)[0]


class ZenohRobotConfig(ZenohConfig, RobotConfig):
    """The config of a robot backend on Zenoh: the robot's fields first, then the session's (so
    ``connect_timeout_s`` is checked against ``command_timeout_s``)."""


def zenoh_config(cfg: ZenohConfig) -> Any:
    """The ``zenoh.Config`` for these settings; ValueError naming the setting zenoh refused."""
    import zenoh

    zc = load_zenoh_config(cfg.zenoh_config) if cfg.zenoh_config is not None else zenoh.Config()
    items: list[tuple[str, Any]] = [
        ("mode", cfg.mode),
        ("scouting/multicast/enabled", cfg.scouting),
        ("connect/endpoints", cfg.connect),
        ("listen/endpoints", cfg.listen),
        # A client's open fails when its endpoints do not answer: the runner retries with its
        # backoff, and the daemon keeps running meanwhile. A peer's does not (see the module's
        # docstring); require_peer then decides.
        ("connect/exit_on_failure", cfg.mode == "client" and bool(cfg.connect)),
        ("connect/timeout_ms", int(cfg.connect_timeout_s * 1000)),
    ]
    if cfg.lease_s is not None:
        items.append(("transport/link/tx/lease", max(1, int(cfg.lease_s * 1000))))
    for key, value in (cfg.tls or {}).items():
        items.append((f"transport/link/tls/{key}", value))
    for key, value in items:
        try:
            zc.insert_json5(key, json.dumps(value))
        except zenoh.ZError as e:
            raise ValueError(f"zenoh refused {key}: {_short(e)}") from None
    return zc


def load_zenoh_config(path: Path) -> Any:
    """``zenoh.Config.from_file``; ValueError (one line) when zenoh refuses the file."""
    import zenoh

    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as e:
        raise ValueError(f"zenoh refused {path}: {_short(e)}") from None


def is_local_endpoint(endpoint: str) -> bool:
    """Whether a zenoh endpoint stays on this host: a loopback address, localhost, a Unix socket."""
    proto, _, address = endpoint.partition("/")
    if proto.startswith("unixsock"):
        return True
    host = re.split(r"[?#]", address, maxsplit=1)[0].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.split("%", 1)[0]).is_loopback
    except ValueError:
        return False  # a host name: anywhere


def open_endpoints(cfg: ZenohConfig) -> list[str]:
    """What makes a session reachable beyond this host: endpoints off loopback, scouting."""
    out = [e for e in (*cfg.listen, *cfg.connect) if not is_local_endpoint(e)]
    return out + (["scouting"] if cfg.scouting else [])


SampleHandler = Callable[[str, bytes, bytes | None], None]
"""Called on the loop thread with each received sample's key, payload and attachment (or None)."""
AliveHandler = Callable[[str, bool], None]
"""Called on the loop thread when a liveliness token appears (True) or goes (False)."""


class _Inbox:
    """One subscriber's samples, from Zenoh's threads to its handler on the loop."""

    def __init__(self, loop: asyncio.AbstractEventLoop, handler: SampleHandler, max_bytes: int,
                 current: Callable[[], bool]) -> None:
        self._loop = loop
        self._handler = handler
        self._max_bytes = max_bytes
        self._current = current  # False once the session it belongs to is closed
        self._queue: deque[tuple[str, bytes, bytes | None]] = deque(maxlen=INBOX_SAMPLES)
        self._scheduled = False
        self._lock = threading.Lock()  # only for the counters (Zenoh may call from several threads)
        self.too_large = 0
        self.overflow = 0

    def on_sample(self, sample: Any) -> None:  # on a Zenoh thread
        payload = sample.payload
        attachment = sample.attachment
        if len(payload) > self._max_bytes or (attachment is not None and len(attachment) > MAX_ATTACHMENT_BYTES):
            with self._lock:
                self.too_large += 1
            return
        if len(self._queue) == INBOX_SAMPLES:
            with self._lock:
                self.overflow += 1
        self._queue.append((str(sample.key_expr), payload.to_bytes(),
                            attachment.to_bytes() if attachment is not None else None))
        if not self._scheduled:
            self._scheduled = True
            with contextlib.suppress(RuntimeError):  # the loop closed: nobody left to tell
                self._loop.call_soon_threadsafe(self._drain)

    def _drain(self) -> None:  # on the loop
        self._scheduled = False  # before draining: a sample appended meanwhile schedules another
        queue = self._queue
        if not self._current():
            queue.clear()
            return
        while queue:
            key, payload, attachment = queue.popleft()
            try:
                self._handler(key, payload, attachment)
            except Exception:  # a handler bug must not leave the rest of the inbox behind
                log.exception("zenoh_sample_handler_failed", key=key)


class _AliveInbox:
    """One liveliness subscriber's token changes, from Zenoh's threads to its handler on the loop.

    Changes wait coalesced by key (the latest state of each), at most ``ALIVE_PENDING`` keys; a
    flood of tokens beyond that is dropped and counted, but a key ``keep`` says is wanted (the
    followed wearer's) is always let in. One ``call_soon_threadsafe`` per batch."""

    def __init__(self, loop: asyncio.AbstractEventLoop, handler: AliveHandler, current: Callable[[], bool],
                 keep: Callable[[str], bool] | None) -> None:
        self._loop = loop
        self._handler = handler
        self._current = current
        self._keep = keep
        self._pending: dict[str, bool] = {}
        self._lock = threading.Lock()
        self._scheduled = False
        self.overflow = 0

    def on_sample(self, sample: Any, kind_put: Any) -> None:  # on a Zenoh thread
        key, alive = str(sample.key_expr), sample.kind == kind_put
        with self._lock:
            if key not in self._pending and len(self._pending) >= ALIVE_PENDING and not (
                    self._keep is not None and self._keep(key)):
                self.overflow += 1
                return
            self._pending.pop(key, None)  # a change moves its key to the end: the order of events
            self._pending[key] = alive
            if self._scheduled:
                return
            self._scheduled = True
        with contextlib.suppress(RuntimeError):  # the loop closed: nobody left to tell
            self._loop.call_soon_threadsafe(self._drain)

    def _drain(self) -> None:  # on the loop
        with self._lock:
            pending, self._pending, self._scheduled = self._pending, {}, False
        if not self._current():
            return
        for key, alive in pending.items():
            try:
                self._handler(key, alive)
            except Exception:  # a handler bug must not leave the rest behind
                log.exception("zenoh_alive_handler_failed", key=key)


class ZenohLink:
    """A Zenoh session with its publishers, subscribers and liveliness tokens, opened and closed
    from asyncio."""

    def __init__(self, cfg: ZenohConfig, name: str) -> None:
        self.cfg = cfg
        self.name = name
        self.session: Any = None
        self.publishers: dict[str, Any] = {}
        self._declared: list[Any] = []  # everything to undeclare before the close
        self._inboxes: list[_Inbox] = []
        self._alive_inboxes: list[_AliveInbox] = []
        self._dropped = {"too_large": 0, "overflow": 0, "token_overflow": 0}  # of closed sessions' inboxes
        self._transports: dict[str, int] = {}  # zid -> open transports, kept on the loop thread
        self._generation = 0  # events of an older session, still queued on the loop, are ignored
        self._changed = asyncio.Event()
        self._log = log.bind(link=name)

    @property
    def connected(self) -> bool:
        return self.session is not None and (bool(self._transports) or not self.cfg.require_peer)

    def peers(self) -> list[str]:
        return sorted(self._transports)

    def dropped(self) -> dict[str, int]:
        """Received samples dropped before their handler: over max_bytes, or the inbox full;
        token changes dropped in a flood of tokens."""
        return {"too_large": self._dropped["too_large"] + sum(i.too_large for i in self._inboxes),
                "overflow": self._dropped["overflow"] + sum(i.overflow for i in self._inboxes),
                "token_overflow": self._dropped["token_overflow"] + sum(i.overflow for i in self._alive_inboxes)}

    async def open(self, publish: Sequence[str] = (), *, subscribe: Mapping[str, SampleHandler] | None = None,
                   max_bytes: int = 65536, tokens: Sequence[str] = (),
                   watch: Mapping[str, AliveHandler] | None = None, matched: Sequence[str] = (),
                   keep: Callable[[str], bool] | None = None) -> None:
        """Open the session; declare a publisher per key of ``publish``, a subscriber per key
        expression of ``subscribe`` (payloads over ``max_bytes`` dropped), a liveliness token per
        key of ``tokens`` and a liveliness subscriber (with history: the tokens already there
        are reported too) per key expression of ``watch`` (``keep``: the token keys never
        dropped in a flood, see :class:`_AliveInbox`). ConnectionError if nobody is there.
        ``matched``: published keys to wait for a subscriber of, within the same
        ``connect_timeout_s`` (a put before Zenoh knows one is dropped at our end; nobody after
        it is no error: ``matching`` says so)."""
        import zenoh

        if self.session is not None:
            return
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.cfg.connect_timeout_s  # the open and the wait for a peer share it
        self._generation += 1
        generation = self._generation

        def current() -> bool:
            return generation == self._generation

        def on_event(event: Any) -> None:  # on a Zenoh thread
            zid, opened = str(event.transport.zid), event.kind == zenoh.SampleKind.PUT
            with contextlib.suppress(RuntimeError):  # the loop closed: nobody left to tell
                loop.call_soon_threadsafe(self._on_transport, generation, zid, opened)

        put_kind = zenoh.SampleKind.PUT
        alive_inboxes = [(key, _AliveInbox(loop, handler, current, keep)) for key, handler in (watch or {}).items()]
        inboxes = [(key, _Inbox(loop, handler, max_bytes, current)) for key, handler in (subscribe or {}).items()]

        def open_blocking() -> tuple[Any, list[Any], dict[str, Any]]:
            session: Any = zenoh.open(zenoh_config(self.cfg))
            try:
                declared = [session.info.declare_transport_events_listener(on_event, history=True)]
                pubs = {k: session.declare_publisher(k, congestion_control=zenoh.CongestionControl.DROP)
                        for k in publish}
                declared += pubs.values()
                declared += [session.declare_subscriber(k, inbox.on_sample) for k, inbox in inboxes]
                declared += [session.liveliness().declare_token(k) for k in tokens]
                declared += [session.liveliness().declare_subscriber(
                    k, functools.partial(inbox.on_sample, kind_put=put_kind), history=True)
                    for k, inbox in alive_inboxes]
            except BaseException:
                session.close()
                raise
            return session, declared, pubs

        self._transports.clear()
        fut = _in_thread(open_blocking, orphan=lambda r: _close_blocking(r[0], r[1]))
        try:
            self.session, self._declared, self.publishers = await asyncio.shield(fut)
        except asyncio.CancelledError:
            # The thread cannot be stopped: close whatever it opens once it is done.
            fut.add_done_callback(_close_abandoned)
            raise
        except zenoh.ZError as e:
            raise ConnectionError(f"zenoh: {_short(e)}") from None
        self._inboxes = [inbox for _, inbox in inboxes]
        self._alive_inboxes = [inbox for _, inbox in alive_inboxes]
        if self.cfg.require_peer:
            await self._wait_for_peer(deadline)
        unmatched = await self._wait_matching(matched, deadline)
        if unmatched:
            self._log.warning("zenoh_no_subscriber", keys=unmatched,
                              detail=f"nobody subscribes to them within {self.cfg.connect_timeout_s} s: "
                                     "what is put there reaches nobody until someone does")
        self._log.info("zenoh_open", mode=self.cfg.mode, peers=self.peers(), keys=[*publish, *(subscribe or {})],
                       tokens=list(tokens))

    def _on_transport(self, generation: int, zid: str, opened: bool, recheck: int = 0) -> None:
        if generation != self._generation or (recheck and zid not in self._transports):
            return
        n = self._transports.get(zid, 0) + (1 if opened else 0 if recheck else -1)
        if not opened and self.session is not None:
            # Zenoh can report one close twice, or close a duplicate transport while another to
            # the same node stays: the session's list says whether the node is still there. A
            # closing transport may linger in it a moment after its event, so a node still
            # listed is looked at again before it is believed.
            if zid not in self._open_zids():
                n = 0
            else:
                n = max(n, 1)
                if recheck < len(CLOSE_RECHECK_S):
                    asyncio.get_running_loop().call_later(CLOSE_RECHECK_S[recheck], self._on_transport,
                                                          generation, zid, False, recheck + 1)
        if n > 0:
            self._transports[zid] = n
        else:
            self._transports.pop(zid, None)
        if not opened and not self._transports and self.session is not None:
            self._log.warning("zenoh_no_route", lost=zid)
        self._changed.set()

    def _open_zids(self) -> set[str]:
        try:
            return {str(t.zid) for t in self.session.info.transports()}
        except Exception:  # noqa: BLE001 - a closing session lists nothing
            return set()

    async def _wait_for_peer(self, deadline: float) -> None:
        loop = asyncio.get_running_loop()
        await asyncio.sleep(0)  # transport events the open already queued on the loop run first
        while not self._transports:
            left = deadline - loop.time()
            if left <= 0:
                raise ConnectionError(f"zenoh: no router or peer within {self.cfg.connect_timeout_s} s "
                                      f"(connect {self.cfg.connect or '-'}, listen {self.cfg.listen or '-'})")
            self._changed.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._changed.wait(), left)

    async def _wait_matching(self, keys: Sequence[str], deadline: float) -> list[str]:
        """Wait until each key's publisher knows a subscriber, or the deadline; the keys without."""
        loop = asyncio.get_running_loop()
        waiting = [k for k in keys if not self.matching(k)]
        while waiting and loop.time() < deadline:
            await asyncio.sleep(0.01)  # at connect only: a poll is simpler than a listener per key
            waiting = [k for k in waiting if not self.matching(k)]
        return waiting

    async def wait_lost(self) -> None:
        """Return once the session has no route to anybody (what :meth:`check` raises on)."""
        while self.connected:
            self._changed.clear()
            await self._changed.wait()

    def check(self) -> None:
        """Raise ConnectionError when a put would reach nobody."""
        if self.session is None:
            raise ConnectionError("zenoh: session not open")
        if not self.connected:
            raise ConnectionError("zenoh: no router or peer connected")

    def put(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        """Publish; ConnectionError when not connected. A put does not block (congestion: drop)."""
        import zenoh

        self.check()
        try:
            self.publishers[key].put(payload, attachment=attachment)
        except zenoh.ZError as e:
            raise ConnectionError(f"zenoh: put on {key} failed: {e}") from None

    async def query(self, key: str, payload: bytes, timeout_s: float, max_bytes: int = 65536,
                    errors: list[str] | None = None) -> list[bytes]:
        """Ask the queryables of ``key`` (a ROS 2 service, or a part of an action, through
        zenoh-bridge-ros2dds) and return their answers' payloads within ``timeout_s`` (error
        replies and payloads over ``max_bytes`` left out; none: nobody answered). ``errors``
        gets the text of each error reply (zenoh 1.x answers a query that times out with one,
        ``Timeout``). ConnectionError when not connected."""
        import zenoh

        self.check()
        session = self.session

        def ask() -> list[bytes]:
            answers = []
            for reply in session.get(key, payload=payload, timeout=timeout_s):
                if reply.ok is not None and len(data := bytes(reply.ok.payload.to_bytes())) <= max_bytes:
                    answers.append(data)
                elif reply.err is not None and errors is not None:
                    errors.append(bytes(reply.err.payload.to_bytes())[:200].decode("utf-8", "replace"))
            return answers

        try:
            return await _in_thread(ask)
        except zenoh.ZError as e:
            raise ConnectionError(f"zenoh: query on {key} failed: {e}") from None

    def matching(self, key: str) -> bool | None:
        """Whether a subscriber of ``key`` is known (the bridge subscribes once ROS does)."""
        pub = self.publishers.get(key)
        if pub is None:
            return None
        try:
            return bool(pub.matching_status.matching)
        except Exception:  # noqa: BLE001 - a status read never breaks the robot
            return None

    async def close(self) -> None:
        """Undeclare everything declared, then close the session. Never raises."""
        session, declared = self.session, self._declared
        self.session, self._declared, self.publishers = None, [], {}
        for key, value in self.dropped().items():
            self._dropped[key] = value
        self._inboxes, self._alive_inboxes = [], []
        self._transports.clear()
        self._generation += 1
        self._changed.set()  # wait_lost() returns: the session is gone
        if session is None:
            return
        fut = _in_thread(_close_blocking, session, declared)
        try:
            await asyncio.shield(fut)
        except asyncio.CancelledError:
            raise  # the thread finishes the close on its own
        except Exception as e:  # noqa: BLE001 - close never raises
            self._log.warning("zenoh_close_failed", error=f"{type(e).__name__}: {e}")
        else:
            self._log.info("zenoh_closed")


_T = TypeVar("_T")


def _in_thread(fn: Callable[..., _T], *args: Any, orphan: Callable[[_T], None] | None = None,
               daemon: bool = True) -> asyncio.Future[_T]:
    """``fn(*args)`` on a thread of its own, as a future of the running loop.

    Not ``asyncio.to_thread``: ``asyncio.run`` waits for the default executor's threads before it
    returns, and a ``zenoh.open`` towards an unreachable router blocks for ``connect_timeout_s``
    whatever the caller's timeout, so a shutdown that retried the connect would exit only when
    that open gave up (2.1 s after SIGTERM, past the 2 s promise). A daemon thread is left behind
    at exit instead; on a loop that goes on, its result is handed over as before. ``orphan``
    disposes of a result nobody is left to take (the loop closed meanwhile: a session opened
    too late is closed, not left delivering callbacks into an exiting interpreter)."""
    loop = asyncio.get_running_loop()
    fut: asyncio.Future[_T] = loop.create_future()

    def deliver(result: Any, error: BaseException | None) -> None:
        if fut.cancelled():
            return
        if error is not None:
            fut.set_exception(error)
        else:
            fut.set_result(result)

    def work() -> None:
        result: Any = None
        error: BaseException | None = None
        try:
            result = fn(*args)
        except BaseException as e:  # noqa: BLE001 - handed to the loop, raised there
            error = e
        try:
            loop.call_soon_threadsafe(deliver, result, error)
        except RuntimeError:  # the loop has closed meanwhile: nobody is waiting
            if orphan is not None and error is None:
                with contextlib.suppress(Exception):
                    orphan(result)
        finally:
            _threads.discard(thread)

    thread = threading.Thread(target=work, name=f"zenoh-{getattr(fn, '__name__', 'call')}", daemon=daemon)
    _threads.add(thread)
    thread.start()
    return fut


_threads: set[threading.Thread] = set()  # opens and closes under way
EXIT_WAIT_S = 0.5  # at exit, how long closes still under way are waited for


def exit_process(rc: int) -> int:
    """End the daemon's process with ``rc`` once it has stopped (its sessions closed).

    With zenoh loaded the interpreter's own exit is skipped (``os._exit``): a zenoh thread that
    calls back into Python while the interpreter finalises (a session still closing, a token
    flood's callbacks under way) is ended there by the interpreter, through Rust frames, and the
    process aborts ("FATAL: exception not rethrown", SIGABRT) or blocks. Closes still under way
    get ``EXIT_WAIT_S``; stdout and stderr are flushed first. Without zenoh, ``rc`` is returned."""
    if "zenoh" not in sys.modules:
        return rc
    deadline = time.monotonic() + EXIT_WAIT_S
    for thread in list(_threads):
        if thread.name == "zenoh-_close_blocking":
            thread.join(max(0.0, deadline - time.monotonic()))
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(rc)


def _close_blocking(session: Any, declared: list[Any]) -> None:
    # Undeclare before closing (a closed session makes undeclare a no-op, but say what we mean).
    for entity in reversed(declared):
        with contextlib.suppress(Exception):
            entity.undeclare()
    session.close()


def _close_abandoned(fut: asyncio.Future[tuple[Any, list[Any], dict[str, Any]]]) -> None:
    # On the loop thread, but rare (an open outlived the runner's timeout) and a close takes ~1 ms.
    if fut.cancelled() or fut.exception() is not None:
        return
    session, declared, _ = fut.result()
    _close_blocking(session, declared)
