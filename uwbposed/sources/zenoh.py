"""A remote wearer as the daemon's source: their postures, or their ranges, over Zenoh.

``source: {zenoh: {wearer: NAME, take: posture | ranges, connect/listen: ...}}`` subscribes to
``uwbposed/<NAME>/posture`` (and ``.../ranges`` with ``take: ranges``, classified by this daemon's
own model) and watches every wearer's liveliness token (:mod:`uwbposed.bus`). What it yields goes
through the same pipeline, runners, fail-safe, override, ``ctl`` and live view as lines from a
serial port. The wearer's operator's hold (``hold`` in their posture messages) is yielded as
:class:`HoldChanged`, whichever stream is taken: the robots here hold (or land) with theirs.

Everything received is untrusted, and refused and counted by reason (``status()["refused"]``;
the first of each reason is logged):

- with ``key_file`` (the wearer's key), a message whose envelope does not open under it
  (``unauthenticated``, ``bad_envelope``, ``bad_mac``); sent further than ``max_skew_s`` ahead
  of our wall clock (``future``) or longer ago (``stale``); of a session older than the one
  followed (``old_session``); or whose sequence number is not past the last one taken on its
  key (``replay``). A session with a later start replaces the one followed (their daemon
  restarted). What is refused changes nothing here: no lie can move the times or lock the
  publisher out. A token whose last chunk does not carry the wearer's tag is ``bad_token``.
- a message that does not decode (the decoders' reasons, ``huge_number`` among them), whose
  posture names another wearer, arrives while the wearer is not alive, goes back in time (behind
  a last time that is not itself in our future: see :meth:`ZenohSource._fresh`), or whose time
  lies more than ``max_ahead_s`` ahead of our clock.

**Alive.** Without a key: while a token of the wearer's is there. With a key: while the token
of the session followed is there *and* an authenticated message of that session came within
``lost_after_s``; so another process's token, even a copy of the real one, keeps nobody alive.
The wearer lost is yielded as :class:`Lost`: every robot goes safe at once. A wearer that just
goes silent is also a stall, like a silent serial port: each robot is safe ``stall_s`` after
the last posture. The session reconnects with backoff, as a robot's does.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections import Counter, deque
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import structlog

from uwbposed.backoff import Backoff, Reconnect
from uwbposed.bus import (
    ALIVE_ANY,
    MAX_POSTURE_BYTES,
    MAX_RANGES_BYTES,
    MAX_TOKENS,
    BadMessage,
    Envelope,
    Hold,
    WearersSeen,
    alive_chunk,
    alive_wearer,
    decode_posture,
    decode_ranges,
    load_key,
    open_envelope,
    token_sid,
    wearer_key,
)
from uwbposed.clock import Clock
from uwbposed.config import ZenohSourceConfig
from uwbposed.types import Posture, RangeSample
from uwbposed.zenoh_session import INBOX_SAMPLES, ZenohLink

log = structlog.get_logger("uwbposed.zenoh_source")


class Lost(NamedTuple):
    """The wearer is gone (their token went, their messages stopped, or our session went):
    robots go safe now."""

    reason: str


class HoldChanged(NamedTuple):
    """The wearer's operator holds their robots (``hover``, ``land``), or resumed (None)."""

    hold: Hold | None


Event = Posture | list[RangeSample] | Lost | HoldChanged


@dataclass
class _Session:
    """The wearer's publishing session followed (with a key): whose messages are taken."""

    sid: bytes
    started: float
    seq: dict[str, int] = field(default_factory=dict)  # per key, the last sequence number taken
    last: float = -math.inf  # time.monotonic() at its last authenticated message


class ZenohSource:
    def __init__(self, config: ZenohSourceConfig, clock: Clock) -> None:
        if config.wearer is None:
            raise ValueError("a Zenoh source follows a wearer: source.zenoh.wearer")
        self.config = config
        self.clock = clock
        self.wearer = config.wearer
        self.take = config.take
        self.key = wearer_key(self.wearer, config.take)
        self.posture_key = wearer_key(self.wearer, "posture")  # the hold comes with the postures
        self._alive_prefix = wearer_key(self.wearer, "alive")
        self.link = ZenohLink(config, f"source:{self.wearer}")
        self.received = 0
        self.refused: Counter[str] = Counter()
        self.alive = False
        self.hold: Hold | None = None
        self.wearers_seen = WearersSeen()
        self.last_received: float | None = None  # our clock, at the last message taken
        self._secret: bytes | None = None
        self._tokens: dict[str, bytes | None] = {}  # the followed wearer's token keys -> their sid
        self._session: _Session | None = None
        self._last_t: dict[str, float] = {}  # per key, the time of the last message taken (theirs)
        self._events: deque[Event] = deque()
        self._wakeup = asyncio.Event()

    @property
    def authenticated(self) -> bool:
        return self.config.key_file is not None

    def status(self) -> dict[str, Any]:
        now = self.clock.now()
        session = self._session
        return {"wearer": self.wearer, "take": self.take, "key": self.key, "connected": self.link.connected,
                "peers": self.link.peers(), "alive": self.alive, "authenticated": self.authenticated,
                "session": session.sid.hex() if session is not None else None, "hold": self.hold,
                "received": self.received,
                "refused": dict(self.refused) | {k: v for k, v in self.link.dropped().items() if v},
                "silent_s": round(now - self.last_received, 3) if self.last_received is not None else None}

    async def events(self, stop: asyncio.Event) -> AsyncIterator[Event]:
        """What the wearer sends, until ``stop``; the session is reopened with backoff whenever it
        fails or loses every peer (one WARNING, then DEBUG while retrying)."""
        cfg = self.config
        reconnect = Reconnect(log, "zenoh_source", Backoff(cfg.reconnect_min_s, cfg.reconnect_max_s),
                              fields={"wearer": self.wearer},
                              names={"lost": "zenoh_source_connect_failed", "retry": "zenoh_source_connect_failed",
                                     "back": None})
        subscribe = {self.posture_key: self._on_posture}
        if self.take == "ranges":
            subscribe[self.key] = self._on_ranges
        while not stop.is_set():
            try:
                self._secret = load_key(cfg.key_file) if cfg.key_file is not None else None
                await self.link.open(subscribe=subscribe, max_bytes=max(MAX_POSTURE_BYTES, MAX_RANGES_BYTES),
                                     watch={ALIVE_ANY: self._on_alive}, keep=self._keep)
            except (ConnectionError, ValueError) as e:
                delay = reconnect.failed(str(e))
                await self.link.close()
            else:
                log.info("zenoh_source_open", wearer=self.wearer, take=self.take, key=self.key, peers=self.link.peers(),
                         authenticated=self.authenticated)
                reconnect.succeeded()
                delay = reconnect.backoff.next_delay()
                try:
                    async for event in self._until_lost(stop):
                        yield event
                finally:
                    await self.link.close()
                    self._forget()
                yield Lost("zenoh session lost")
                if not stop.is_set():
                    log.warning("zenoh_source_lost", wearer=self.wearer)
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(delay):
                    await stop.wait()

    async def _until_lost(self, stop: asyncio.Event) -> AsyncIterator[Event]:
        wake = self._wakeup
        waits = [asyncio.ensure_future(self.link.wait_lost()), asyncio.ensure_future(stop.wait())]
        for w in waits:
            w.add_done_callback(lambda _: wake.set())
        try:
            while True:
                while self._events:
                    yield self._events.popleft()
                if any(w.done() for w in waits):
                    return
                wake.clear()
                if not self._events:
                    # With a key, the wearer is lost lost_after_s after their last message: wake then.
                    session = self._session
                    due = session.last + self.config.lost_after_s if self.alive and session is not None else None
                    with contextlib.suppress(TimeoutError):
                        async with asyncio.timeout(None if due is None else max(0.0, due - time.monotonic())):
                            await wake.wait()
                    self._update_alive()
        finally:
            for w in waits:
                w.cancel()
            await asyncio.gather(*waits, return_exceptions=True)

    def _forget(self) -> None:
        """The session is gone: its tokens and times with it."""
        self.alive, self._session, self.hold = False, None, None
        self._last_t.clear()
        self._tokens.clear()
        self.wearers_seen.clear()
        self._events.clear()

    def _push(self, event: Event) -> None:
        if len(self._events) >= INBOX_SAMPLES:  # the pipeline is not keeping up: keep the newest
            self._events.popleft()
            self.refused["overflow"] += 1
        self._events.append(event)
        self._wakeup.set()

    # -- liveliness -------------------------------------------------------------------------------
    def _keep(self, key: str) -> bool:  # on a Zenoh thread: the tokens never dropped in a flood
        if alive_wearer(key) != self.wearer:
            return False
        if self._secret is None:
            return True
        try:
            token_sid(self._secret, self.wearer, alive_chunk(key))
        except BadMessage:
            return False
        return True

    def _on_alive(self, key: str, alive: bool) -> None:
        self.wearers_seen.update(key, alive)
        if alive_wearer(key) != self.wearer:
            return
        if not alive:
            self._tokens.pop(key, None)
        elif key not in self._tokens:
            try:
                if self._secret is not None:
                    sid: bytes | None = token_sid(self._secret, self.wearer, alive_chunk(key))
                else:  # without a key any token of theirs counts (the sid, when there is one, is not checked)
                    sid = None
                    if len(self._tokens) >= MAX_TOKENS:
                        raise BadMessage("too_many_tokens")
            except BadMessage as e:
                self._refuse(e.reason, str(e))
                return
            self._tokens[key] = sid
        self._update_alive()

    def _update_alive(self) -> None:
        """Alive or not by the rules of the module's docstring; the change logged, a loss yielded."""
        if self._secret is None:
            alive = bool(self._tokens)
        else:
            s = self._session
            alive = (s is not None and s.sid in self._tokens.values()
                     and time.monotonic() - s.last <= self.config.lost_after_s)
        if alive and not self.alive:
            self.alive = True
            if self._secret is None:  # their token is back: a new session, whose times may start over
                self._last_t.clear()
            log.info("remote_wearer_alive", wearer=self.wearer,
                     session=self._session.sid.hex() if self._session is not None else None)
        elif not alive and self.alive:
            self.alive = False
            s = self._session
            silent = s is not None and s.sid in self._tokens.values()
            reason = f"no authenticated message for {self.config.lost_after_s:g} s" if silent else \
                "liveliness token gone"
            log.warning("remote_wearer_lost", wearer=self.wearer, reason=reason)
            self._push(Lost(reason))

    # -- messages, on the loop ------------------------------------------------------------------
    def _refuse(self, reason: str, detail: str = "") -> None:
        first = reason not in self.refused
        self.refused[reason] += 1
        (log.warning if first else log.debug)("remote_message_refused", wearer=self.wearer, reason=reason,
                                              detail=detail)

    def _authentic(self, key: str, payload: bytes, attachment: bytes | None) -> bool:
        """With a key: the message opens under it, is fresh, of the session followed (or a later
        one, which is followed from now) and past its key's last sequence number."""
        secret = self._secret
        if secret is None:
            return True
        try:
            env = open_envelope(secret, key, payload, attachment)
        except BadMessage as e:
            self._refuse(e.reason, str(e))
            return False
        now = time.time()
        skew = self.config.max_skew_s
        if env.sent > now + skew or env.started > now + skew:
            self._refuse("future", f"sent {env.sent - now:.1f} s ahead of our clock")
            return False
        if env.sent < now - skew:
            self._refuse("stale", f"sent {now - env.sent:.1f} s ago")
            return False
        session = self._session
        if session is None or env.sid != session.sid:
            if session is not None and env.started <= session.started:
                self._refuse("old_session", env.sid.hex())
                return False
            session = self._new_session(env)
        if env.seq <= session.seq.get(key, 0):
            self._refuse("replay", f"sequence {env.seq} after {session.seq.get(key, 0)}")
            return False
        session.seq[key] = env.seq
        session.last = time.monotonic()
        self._update_alive()
        return True

    def _new_session(self, env: Envelope) -> _Session:
        old = self._session
        self._session = _Session(env.sid, env.started)
        self._last_t.clear()  # a new session of theirs: its times may start over (a replay)
        log.info("remote_session", wearer=self.wearer, session=env.sid.hex(),
                 replaces=old.sid.hex() if old is not None else None)
        return self._session

    def _fresh(self, key: str, t: float) -> bool:
        """A message at its time ``t`` may be taken: the wearer is alive, and t is in order. A time
        behind the last one taken counts as going back only while that last one is not ahead of
        our clock by more than ``max_skew_s``: a message from the future (a lie on an
        unauthenticated bus, a clock put back) locks nobody out."""
        last = self._last_t.get(key, -math.inf)
        if not self.alive:
            self._refuse("not_alive")
        elif t < last <= self.clock.now() + self.config.max_skew_s:
            self._refuse("time_backwards", f"{t:.6f} after {last:.6f}")
        elif t > self.clock.now() + self.config.max_ahead_s:
            self._refuse("time_ahead", f"{t:.6f} is {t - self.clock.now():.1f} s ahead of ours")
        else:
            self._last_t[key] = t
            self.received += 1
            self.last_received = self.clock.now()
            return True
        return False

    def _on_posture(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        if not self._authentic(key, payload, attachment):
            return
        try:
            msg = decode_posture(payload)
        except BadMessage as e:
            self._refuse(e.reason, str(e))
            return
        if msg.wearer is not None and msg.wearer != self.wearer:
            self._refuse("wrong_wearer", msg.wearer[:40])
        elif self._fresh(key, msg.t):
            if msg.hold != self.hold:
                self.hold = msg.hold
                log.warning("remote_hold", wearer=self.wearer, hold=msg.hold)
                self._push(HoldChanged(msg.hold))
            if self.take == "posture":
                self._push(Posture(msg.t, msg.posture, msg.posture, msg.confidence or 0.0))

    def _on_ranges(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        if not self._authentic(key, payload, attachment):
            return
        try:
            ranges = decode_ranges(payload)
        except BadMessage as e:
            self._refuse(e.reason, str(e))
            return
        if self._fresh(key, ranges.t):
            t = ranges.t
            self._push([RangeSample(t, a, b, m) for (a, b), m in zip(ranges.pairs, ranges.values.tolist(),
                                                                      strict=True)])
