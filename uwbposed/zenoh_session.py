"""One Zenoh session per robot backend, with the asyncio side of it done once.

eclipse-zenoh 1.x for Python has no asyncio API: ``zenoh.open`` blocks (so it runs in a
thread), and callbacks run on Zenoh's own threads (so they hand results to the loop with
``loop.call_soon_threadsafe``).

How "connected" is known (zenoh 1.x):
- client mode: ``zenoh.open`` raises ``ZError`` when no endpoint of ``connect`` answers within
  ``connect/timeout_ms`` (our ``connect_timeout_s``; zenoh retries inside it), because
  ``connect/exit_on_failure`` is true for clients. We set it for peers too, so a peer that cannot
  reach its ``connect`` endpoints fails the same way instead of retrying in the background.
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
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import re
from pathlib import Path
from typing import Any, Literal

import structlog
from pydantic import Field, ValidationInfo, field_validator

from uwbposed.robots.base import RobotConfig

log = structlog.get_logger("uwbposed.zenoh")

# Settings of zenoh's ``transport/link/tls`` section (zenoh 1.x) that name a file.
_TLS_FILE_KEYS = ("root_ca_certificate", "listen_private_key", "listen_certificate",
                  "connect_private_key", "connect_certificate")
_KEY_FORBIDDEN = ("*", "$", "?", "#")  # wildcard and selector characters: not a publishable key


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


class ZenohRobotConfig(RobotConfig):
    """The Zenoh part of a robot's config, shared by the ``turtlebot4`` and ``zenoh`` backends.

    Cross-field checks are field validators (fields are validated in this order) so that each
    error names its field."""

    mode: Literal["client", "peer"] = Field("client", description="client of a router (the bridge), or a peer")
    scouting: bool = Field(False, description="multicast scouting (off: only the endpoints given)")
    listen: list[str] = Field(default_factory=list, description="endpoints to listen on, e.g. tcp/0.0.0.0:7447")
    connect: list[str] = Field(default_factory=list, validate_default=True,
                               description="endpoints to connect to, e.g. tcp/192.168.1.20:7447")
    tls: dict[str, str | bool | int] | None = Field(
        None, description="zenoh transport/link/tls settings, e.g. root_ca_certificate: /etc/uwbposed/ca.pem")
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


def zenoh_config(cfg: ZenohRobotConfig) -> Any:
    """The ``zenoh.Config`` for these settings; ValueError naming the setting zenoh refused."""
    import zenoh

    zc = zenoh.Config()
    items: list[tuple[str, Any]] = [
        ("mode", cfg.mode),
        ("scouting/multicast/enabled", cfg.scouting),
        ("connect/endpoints", cfg.connect),
        ("listen/endpoints", cfg.listen),
        # Fail the open at once when the endpoints do not answer (the default for clients only):
        # the runner retries with its backoff, and the daemon keeps running meanwhile.
        ("connect/exit_on_failure", bool(cfg.connect)),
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


class ZenohLink:
    """A Zenoh session with its publishers, opened and closed from asyncio."""

    def __init__(self, cfg: ZenohRobotConfig, name: str) -> None:
        self.cfg = cfg
        self.name = name
        self.session: Any = None
        self.publishers: dict[str, Any] = {}
        self._listener: Any = None
        self._transports: dict[str, int] = {}  # zid -> open transports, kept on the loop thread
        self._generation = 0  # events of an older session, still queued on the loop, are ignored
        self._changed = asyncio.Event()
        self._log = log.bind(robot=name)

    @property
    def connected(self) -> bool:
        return self.session is not None and (bool(self._transports) or not self.cfg.require_peer)

    def peers(self) -> list[str]:
        return sorted(self._transports)

    async def open(self, keys: list[str]) -> None:
        """Open the session and declare a publisher per key; ConnectionError if nobody is there."""
        import zenoh

        if self.session is not None:
            return
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.cfg.connect_timeout_s  # the open and the wait for a peer share it
        self._generation += 1
        generation = self._generation

        def on_event(event: Any) -> None:  # on a Zenoh thread
            zid, opened = str(event.transport.zid), event.kind == zenoh.SampleKind.PUT
            with contextlib.suppress(RuntimeError):  # the loop closed: nobody left to tell
                loop.call_soon_threadsafe(self._on_transport, generation, zid, opened)

        def open_blocking() -> tuple[Any, Any, dict[str, Any]]:
            session: Any = zenoh.open(zenoh_config(self.cfg))
            try:
                listener = session.info.declare_transport_events_listener(on_event, history=True)
                pubs = {k: session.declare_publisher(k,
                                                     congestion_control=zenoh.CongestionControl.DROP)
                        for k in keys}
            except BaseException:
                session.close()
                raise
            return session, listener, pubs

        self._transports.clear()
        fut = asyncio.ensure_future(asyncio.to_thread(open_blocking))
        try:
            self.session, self._listener, self.publishers = await asyncio.shield(fut)
        except asyncio.CancelledError:
            # The thread cannot be stopped: close whatever it opens once it is done.
            fut.add_done_callback(_close_abandoned)
            raise
        except zenoh.ZError as e:
            raise ConnectionError(f"zenoh: {_short(e)}") from None
        if self.cfg.require_peer:
            await self._wait_for_peer(deadline)
        self._log.info("zenoh_open", mode=self.cfg.mode, peers=self.peers(), keys=keys)

    def _on_transport(self, generation: int, zid: str, opened: bool) -> None:
        if generation != self._generation:
            return
        n = self._transports.get(zid, 0) + (1 if opened else -1)
        if n > 0:
            self._transports[zid] = n
        else:
            self._transports.pop(zid, None)
        if not opened and not self._transports and self.session is not None:
            self._log.warning("zenoh_no_route", lost=zid)
        self._changed.set()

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

    def check(self) -> None:
        """Raise ConnectionError when a put would reach nobody."""
        if self.session is None:
            raise ConnectionError("zenoh: session not open")
        if not self.connected:
            raise ConnectionError("zenoh: no router or peer connected")

    def put(self, key: str, payload: bytes) -> None:
        """Publish; ConnectionError when not connected. A put does not block (congestion: drop)."""
        import zenoh

        self.check()
        try:
            self.publishers[key].put(payload)
        except zenoh.ZError as e:
            raise ConnectionError(f"zenoh: put on {key} failed: {e}") from None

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
        """Undeclare the publishers and the listener, then close the session. Never raises."""
        session, listener, pubs = self.session, self._listener, list(self.publishers.values())
        self.session, self._listener, self.publishers = None, None, {}
        self._transports.clear()
        self._generation += 1
        if session is None:
            return
        fut = asyncio.ensure_future(asyncio.to_thread(_close_blocking, session, listener, pubs))
        try:
            await asyncio.shield(fut)
        except asyncio.CancelledError:
            raise  # the thread finishes the close on its own
        except Exception as e:  # noqa: BLE001 - close never raises
            self._log.warning("zenoh_close_failed", error=f"{type(e).__name__}: {e}")
        else:
            self._log.info("zenoh_closed")


def _close_blocking(session: Any, listener: Any, publishers: list[Any]) -> None:
    # Undeclare before closing (a closed session makes undeclare a no-op, but say what we mean).
    for pub in publishers:
        with contextlib.suppress(Exception):
            pub.undeclare()
    if listener is not None:
        with contextlib.suppress(Exception):
            listener.undeclare()
    session.close()


def _close_abandoned(fut: asyncio.Future[tuple[Any, Any, dict[str, Any]]]) -> None:
    # On the loop thread, but rare (an open outlived the runner's timeout) and a close takes ~1 ms.
    if fut.cancelled() or fut.exception() is not None:
        return
    session, listener, pubs = fut.result()
    _close_blocking(session, listener, list(pubs.values()))
