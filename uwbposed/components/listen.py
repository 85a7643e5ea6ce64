"""Accepting connections without letting clients take what the robots and the operator need.

The live view's TCP port and the control socket are each served by a :class:`Doorman`, the daemon's
only accept loop:

- at most ``limit`` connections open at once; one beyond is accepted, sent a short refusal and
  closed at once (no parser, no task: a few microseconds), unless ``make_room`` closes one that
  has not yet said anything (the live view's: so idle connections cannot keep clients out that
  ask at once);
- at most ``rate_per_s`` accepts a second (a bucket of ``limit``): past it the listening socket is
  not read until a token is due, so a connect flood waits in the kernel's backlog, costing the
  event loop nothing;
- nothing once the process is within ``reserve`` descriptors of its limit: an accepted socket gets
  the lowest free descriptor, so its number tells how full the table is; the live view's reserve is
  larger than the control socket's, so the view stops first and the source, the robots and the
  operator keep the last descriptors;
- an accept that fails (EMFILE, ENFILE, ENOBUFS, ENOMEM, anything but a client gone before it
  was accepted) pauses accepting for ``ACCEPT_PAUSE_S`` instead of spinning on a socket that
  stays readable, and never ends the loop: the operator's socket must keep being served.

Every refusal is counted by kind (:class:`Refusals`) and logged once per kind per
``REFUSAL_LOG_INTERVAL_S`` with the count since the last, never once per connection.

:func:`raise_fd_limit` lifts the soft descriptor limit toward the hard one at the daemon's start.
"""

from __future__ import annotations

import asyncio
import contextlib
import resource
import socket
import time
from collections import Counter
from collections.abc import Awaitable, Callable

import structlog

log = structlog.get_logger("uwbposed.components.listen")

FD_LIMIT_TARGET = 65536  # the soft limit asked for at start (never above the hard limit)
ACCEPT_PAUSE_S = 0.5  # after an accept failed for want of descriptors or memory
REFUSAL_LOG_INTERVAL_S = 10.0


def fd_limit() -> int:
    """The process's soft descriptor limit."""
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    return soft if soft != resource.RLIM_INFINITY else FD_LIMIT_TARGET


def raise_fd_limit() -> tuple[int, int]:
    """Lift the soft RLIMIT_NOFILE to the hard limit (at most ``FD_LIMIT_TARGET``), as systemd
    advises for a program that does not use select(); returns (soft, hard) after. Never lowers it."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = FD_LIMIT_TARGET if hard == resource.RLIM_INFINITY else min(hard, FD_LIMIT_TARGET)
    if soft != resource.RLIM_INFINITY and soft < want:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))
            soft = want
        except (ValueError, OSError) as e:
            log.warning("fd_limit_not_raised", soft=soft, hard=hard, error=str(e))
    log.info("fd_limit", soft=soft, hard=hard)
    return soft, hard


class Refusals:
    """Refused connections of one listener, by kind: the first of a kind is logged at once, the
    rest of its interval are counted and logged with their count when the interval ends."""

    def __init__(self, listener: str, interval_s: float = REFUSAL_LOG_INTERVAL_S) -> None:
        self.listener = listener
        self.interval_s = interval_s
        self.total: Counter[str] = Counter()  # since the start, for the status
        self._pending: Counter[str] = Counter()
        self._windows: dict[str, asyncio.TimerHandle] = {}

    def add(self, kind: str, error: str | None = None) -> None:
        self.total[kind] += 1
        if kind in self._windows:
            self._pending[kind] += 1
            return
        extra = {"error": error} if error else {}
        log.warning("connections_refused", listener=self.listener, kind=kind, count=1, **extra)
        self._windows[kind] = asyncio.get_running_loop().call_later(self.interval_s, self._flush, kind)

    def _flush(self, kind: str) -> None:
        n = self._pending.pop(kind, 0)
        if not n:
            del self._windows[kind]
            return
        log.warning("connections_refused", listener=self.listener, kind=kind, count=n, interval_s=self.interval_s)
        self._windows[kind] = asyncio.get_running_loop().call_later(self.interval_s, self._flush, kind)

    def close(self) -> None:
        """Log what is still counted and stop the timers."""
        for kind, handle in list(self._windows.items()):
            handle.cancel()
            if self._pending.get(kind):
                log.warning("connections_refused", listener=self.listener, kind=kind, count=self._pending[kind])
        self._windows.clear()
        self._pending.clear()


class Doorman:
    """Accept on ``sock`` (listening, non-blocking) until cancelled; each admitted connection goes
    to ``admit`` (awaited: it hands the socket to its transport and returns). ``check`` may refuse
    a connection by returning a kind (the control socket's peer credentials); ``make_room``, called
    when full, may close a connection to let the new one in (True if it did)."""

    def __init__(self, name: str, sock: socket.socket, admit: Callable[[socket.socket], Awaitable[None]], *,
                 limit: int, rate_per_s: float, reserve: int, refusal: bytes,
                 check: Callable[[socket.socket], str | None] | None = None,
                 make_room: Callable[[], bool] | None = None) -> None:
        self.name = name
        self.sock = sock
        self.limit = limit
        self.rate_per_s = rate_per_s
        self.refusal = refusal
        self.refusals = Refusals(name)
        self.fd_ceiling = fd_limit() - reserve  # an accepted descriptor this high: too few left
        self._admit = admit
        self._check = check
        self._make_room = make_room
        self._open: set[socket.socket] = set()
        self._tokens = float(limit)
        self._filled_at = time.monotonic()

    @property
    def active(self) -> int:
        """Connections open now (their transports close the sockets when they end)."""
        self._open = {s for s in self._open if s.fileno() != -1}
        return len(self._open)

    async def serve(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            await self._take_token()
            try:
                conn, _ = await loop.sock_accept(self.sock)
            except ConnectionAbortedError:
                continue  # the client left before it was accepted
            except OSError as e:
                self.refusals.add("accept_failed", f"{type(e).__name__}: {e}")  # it waits in the backlog
                await asyncio.sleep(ACCEPT_PAUSE_S)
                continue
            kind = self._refuse_kind(conn)
            if kind is not None:
                self.refusals.add(kind)
                self._refuse(conn, kind)
                continue
            self._open.add(conn)
            try:
                await self._admit(conn)
            except OSError:
                conn.close()  # gone before its transport was made

    def _refuse_kind(self, conn: socket.socket) -> str | None:
        if conn.fileno() >= self.fd_ceiling:
            return "descriptors"
        full = len(self._open) >= self.limit and self.active >= self.limit
        if full and not (self._make_room is not None and self._make_room()):
            return "full"
        return self._check(conn) if self._check is not None else None

    def _refuse(self, conn: socket.socket, kind: str) -> None:
        with contextlib.suppress(OSError):
            conn.setblocking(False)
            if kind != "peer":
                conn.send(self.refusal)  # a fresh socket's buffer takes a short answer at once
        conn.close()

    async def _take_token(self) -> None:
        now = time.monotonic()
        self._tokens = min(float(self.limit), self._tokens + (now - self._filled_at) * self.rate_per_s)
        self._filled_at = now
        if self._tokens < 1.0:
            await asyncio.sleep((1.0 - self._tokens) / self.rate_per_s)
            self._tokens, self._filled_at = 1.0, time.monotonic()
        self._tokens -= 1.0
