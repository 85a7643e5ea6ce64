"""The operator override's requests (``ctl``, the live view's buttons), coalesced and rate-limited.

A request that asks for what already holds changes nothing: no robot is woken, nothing is
sent. A change to a stronger hold (none < ``hover`` < ``land``) always goes through at once: a
stop never waits. Any other change (a weaker hold, ``resume``) takes a token of a bucket of
``BURST`` refilled at ``RATE_PER_S``: a person's hover, land, resume goes through at once; with
no token left the change waits for the next one, and only the last request asked for by then is
applied (a hover asked for meanwhile cancels a waiting resume). So a client with the token that
posts thousands of overrides a second moves the robots a few times a second at most.

Changes are logged (WARNING ``override``) once per ``LOG_INTERVAL_S`` at most, the first at once;
the rest of the interval's changes and requests are logged with their counts when it ends.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections import Counter
from collections.abc import Callable

import structlog

log = structlog.get_logger("uwbposed.override")

BURST = 5.0
RATE_PER_S = 2.0
LOG_INTERVAL_S = 1.0
COMMANDS = ("hover", "land", "resume")
_RANK = {None: 0, "hover": 1, "land": 2}


class OverrideLimiter:
    """Applies override requests through ``apply(value)`` (None: resume), as the module says."""

    def __init__(self, apply: Callable[[str | None], None], *, burst: float = BURST,
                 rate_per_s: float = RATE_PER_S, log_interval_s: float = LOG_INTERVAL_S) -> None:
        self._apply = apply
        self.state: str | None = None  # what holds now
        self.wanted: str | None = None  # the last request's
        self.burst, self.rate_per_s, self.log_interval_s = burst, rate_per_s, log_interval_s
        self._tokens = burst
        self._filled_at = time.monotonic()
        self._timer: asyncio.TimerHandle | None = None
        self.counts: Counter[str] = Counter()  # requests since the start: applied, unchanged, waited
        self._unlogged: Counter[str] = Counter()
        self._log_timer: asyncio.TimerHandle | None = None

    def request(self, command: str, via: str = "") -> str | None:
        """The value (None: resume) the robots are held to once this request is applied; raises
        ValueError for an unknown command."""
        if command not in COMMANDS:
            raise ValueError(f"unknown override {command!r}")
        value = None if command == "resume" else command
        self.wanted = value
        if value == self.state:
            self._cancel()
            self._count("unchanged", None, via)
        elif _RANK[value] > _RANK[self.state] or self._take_token():
            self._cancel()
            self._set(value, via)
        elif self._timer is None:
            self._count("waited", None, via)
            try:
                loop = asyncio.get_running_loop()
            except RuntimeError:  # no loop to wait on: applied at once
                self._set(value, via)
            else:
                self._timer = loop.call_later(self._wait_s(), self._due, via)
        else:
            self._count("waited", None, via)
        return value

    def close(self) -> None:
        self._cancel()
        if self._log_timer is not None:
            self._log_timer.cancel()
            self._log_timer = None
            self._flush_log()

    def _set(self, value: str | None, via: str) -> None:
        self.state = value
        self._apply(value)
        self._count("applied", value, via)

    def _due(self, via: str) -> None:
        self._timer = None
        if self.wanted == self.state:
            return
        if _RANK[self.wanted] > _RANK[self.state] or self._take_token():
            self._set(self.wanted, via)
        else:  # (another took the token meanwhile)
            self._timer = asyncio.get_running_loop().call_later(self._wait_s(), self._due, via)

    def _cancel(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None

    def _refill(self) -> None:
        now = time.monotonic()
        self._tokens = min(self.burst, self._tokens + (now - self._filled_at) * self.rate_per_s)
        self._filled_at = now

    def _take_token(self) -> bool:
        self._refill()
        if self._tokens < 1.0:
            return False
        self._tokens -= 1.0
        return True

    def _wait_s(self) -> float:
        self._refill()
        return max(0.0, (1.0 - self._tokens) / self.rate_per_s)

    def _count(self, kind: str, value: str | None, via: str) -> None:
        """Log the first request of an interval at once, count the rest (see the module)."""
        self.counts[kind] += 1
        if self._log_timer is not None:
            self._unlogged[kind] += 1
            return
        log.warning("override", command=(self.wanted or "resume") if kind != "applied" else (value or "resume"),
                    result=kind, holding=self.state or "none", via=via or None)
        with contextlib.suppress(RuntimeError):  # (no loop: every request is logged)
            self._log_timer = asyncio.get_running_loop().call_later(self.log_interval_s, self._flush_log)

    def _flush_log(self) -> None:
        self._log_timer = None
        if not self._unlogged:
            return
        counts = dict(self._unlogged)
        self._unlogged.clear()
        log.warning("overrides_coalesced", interval_s=self.log_interval_s, holding=self.state or "none",
                    requests=sum(counts.values()), **counts)
        self._log_timer = asyncio.get_running_loop().call_later(self.log_interval_s, self._flush_log)
