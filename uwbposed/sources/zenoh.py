"""A remote wearer as the daemon's source: their postures, or their ranges, over Zenoh.

``source: {zenoh: {wearer: NAME, take: posture | ranges, connect/listen: ...}}`` subscribes to
``uwbposed/<NAME>/posture`` (or ``.../ranges``, classified by this daemon's own model) and watches
every wearer's liveliness token (:mod:`uwbposed.bus`). What it yields goes through the same
pipeline, runners, fail-safe, override, ``ctl`` and live view as lines from a serial port.

Everything received is untrusted: a message that does not decode, whose posture is no class name or names
another wearer, arrives while the wearer's token is absent, goes back in time, or lies more than
``max_ahead_s`` ahead of our clock is refused and counted by reason (``status()["refused"]``);
the first of each reason is logged. The wearer's token going away (their daemon died or lost the
network) is yielded as :class:`Lost`: every robot goes safe at once. A wearer that just goes
silent is a stall like a silent serial port: each robot is safe ``stall_s`` after the last
posture. The session reconnects with backoff, as a robot's does.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections import Counter, deque
from collections.abc import AsyncIterator
from typing import Any, NamedTuple

import structlog

from uwbposed.backoff import Backoff, Reconnect
from uwbposed.bus import (
    ALIVE_ANY,
    MAX_POSTURE_BYTES,
    MAX_RANGES_BYTES,
    BadMessage,
    alive_wearer,
    decode_posture,
    decode_ranges,
    wearer_key,
)
from uwbposed.clock import Clock
from uwbposed.config import ZenohSourceConfig
from uwbposed.types import Posture, RangeSample
from uwbposed.zenoh_session import INBOX_SAMPLES, ZenohLink

log = structlog.get_logger("uwbposed.zenoh_source")


class Lost(NamedTuple):
    """The wearer is gone (their token went, or our session did): robots go safe now."""

    reason: str


Event = Posture | list[RangeSample] | Lost


class ZenohSource:
    def __init__(self, config: ZenohSourceConfig, clock: Clock) -> None:
        if config.wearer is None:
            raise ValueError("a Zenoh source follows a wearer: source.zenoh.wearer")
        self.config = config
        self.clock = clock
        self.wearer = config.wearer
        self.take = config.take
        self.key = wearer_key(self.wearer, config.take)
        self.link = ZenohLink(config, f"source:{self.wearer}")
        self.received = 0
        self.refused: Counter[str] = Counter()
        self.alive = False  # the followed wearer's token is there
        self.wearers_seen: set[str] = set()
        self.last_received: float | None = None  # our clock, at the last message taken
        self._last_t = -math.inf  # the time of the last message taken (theirs)
        self._events: deque[Event] = deque()
        self._wakeup = asyncio.Event()

    def status(self) -> dict[str, Any]:
        now = self.clock.now()
        return {"wearer": self.wearer, "take": self.take, "key": self.key, "connected": self.link.connected,
                "peers": self.link.peers(), "alive": self.alive, "received": self.received,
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
        handler = self._on_posture if self.take == "posture" else self._on_ranges
        max_bytes = MAX_POSTURE_BYTES if self.take == "posture" else MAX_RANGES_BYTES
        while not stop.is_set():
            try:
                await self.link.open(subscribe={self.key: handler}, max_bytes=max_bytes,
                                     watch={ALIVE_ANY: self._on_alive})
            except ConnectionError as e:
                delay = reconnect.failed(str(e))
                await self.link.close()
            else:
                log.info("zenoh_source_open", wearer=self.wearer, take=self.take, key=self.key, peers=self.link.peers())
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
                    await wake.wait()
        finally:
            for w in waits:
                w.cancel()
            await asyncio.gather(*waits, return_exceptions=True)

    def _forget(self) -> None:
        """The session is gone: its tokens and times with it."""
        self.alive, self._last_t = False, -math.inf
        self.wearers_seen.clear()
        self._events.clear()

    def _push(self, event: Event) -> None:
        if len(self._events) >= INBOX_SAMPLES:  # the pipeline is not keeping up: keep the newest
            self._events.popleft()
            self.refused["overflow"] += 1
        self._events.append(event)
        self._wakeup.set()

    # -- on the loop, per sample ----------------------------------------------------------------
    def _on_alive(self, key: str, alive: bool) -> None:
        wearer = alive_wearer(key)
        if wearer is None:
            return
        if wearer != self.wearer:
            (self.wearers_seen.add if alive else self.wearers_seen.discard)(wearer)
            return
        # Zenoh reports a key's tokens as one: a put when the first appears (a restarted daemon's
        # overlapping the old one's is no second put), a delete when the last is gone. A put seen
        # twice (the history and the live one) is still one token.
        if alive and not self.alive:
            self.alive = True
            self._last_t = -math.inf  # a new session of theirs: its times may start over (a replay)
            self.wearers_seen.add(wearer)
            log.info("remote_wearer_alive", wearer=wearer)
        elif not alive and self.alive:
            self.alive = False
            self.wearers_seen.discard(wearer)
            log.warning("remote_wearer_lost", wearer=wearer)
            self._push(Lost("liveliness token gone"))

    def _refuse(self, reason: str, detail: str = "") -> None:
        first = reason not in self.refused
        self.refused[reason] += 1
        (log.warning if first else log.debug)("remote_message_refused", wearer=self.wearer, reason=reason,
                                              detail=detail)

    def _fresh(self, t: float) -> bool:
        """A message at its time ``t`` may be taken: the wearer is alive, and t is in order."""
        if not self.alive:
            self._refuse("not_alive")
        elif t < self._last_t:
            self._refuse("time_backwards", f"{t:.6f} after {self._last_t:.6f}")
        elif t > self.clock.now() + self.config.max_ahead_s:
            self._refuse("time_ahead", f"{t:.6f} is {t - self.clock.now():.1f} s ahead of ours")
        else:
            self._last_t = t
            self.received += 1
            self.last_received = self.clock.now()
            return True
        return False

    def _on_posture(self, key: str, payload: bytes) -> None:
        try:
            msg = decode_posture(payload)
        except BadMessage as e:
            self._refuse(e.reason, str(e))
            return
        if msg.wearer is not None and msg.wearer != self.wearer:
            self._refuse("wrong_wearer", msg.wearer[:40])
        elif self._fresh(msg.t):
            self._push(Posture(msg.t, msg.posture, msg.posture, msg.confidence or 0.0))

    def _on_ranges(self, key: str, payload: bytes) -> None:
        try:
            ranges = decode_ranges(payload)
        except BadMessage as e:
            self._refuse(e.reason, str(e))
            return
        if self._fresh(ranges.t):
            t = ranges.t
            self._push([RangeSample(t, a, b, m) for (a, b), m in zip(ranges.pairs, ranges.values.tolist(),
                                                                      strict=True)])
