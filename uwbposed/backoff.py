"""Capped exponential backoff with jitter, and :class:`Reconnect`: the one reconnect policy of
the daemon, used by every source and robot."""

from __future__ import annotations

import math
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any


@dataclass
class Backoff:
    min_s: float = 0.5
    max_s: float = 10.0
    factor: float = 2.0
    jitter: float = 0.2  # fraction of the delay, drawn uniformly either side
    failures: int = 0
    _rng: random.Random = field(default_factory=random.Random, repr=False)

    def next_delay(self) -> float:
        delay = min(self.max_s, self.min_s * self.factor**self.failures)
        self.failures += 1
        return max(0.0, delay * (1.0 + self._rng.uniform(-self.jitter, self.jitter)))

    def reset(self) -> None:
        self.failures = 0


@dataclass
class Reconnect:
    """One link's reconnects, the one way the daemon waits for a device or peer: the backoff
    between attempts, and what it says about them.

    The first failure is a WARNING (``{event}_lost`` with the reason), the retries after it DEBUG
    (``{event}_retry``), and while it goes on a WARNING reminder (``{event}_still_lost``, with the
    attempts and how long) first ``remind_s`` after the loss, then at doubling intervals up to
    ``remind_max_s``: a device that is not there never goes quiet in the log. The first success
    after a loss is one INFO (``{event}_back``). ``fields`` go on every line (the port, the robot);
    ``names`` replaces some of the four event names (``lost``, ``retry``, ``still_lost``,
    ``back``; a name None: not logged).
    """

    log: Any
    event: str
    backoff: Backoff = field(default_factory=Backoff)
    remind_s: float = 10.0
    remind_max_s: float = 300.0
    fields: dict[str, Any] = field(default_factory=dict)
    clock: Callable[[], float] = time.monotonic
    names: dict[str, str | None] = field(default_factory=dict)
    lost_since: float | None = None
    attempts: int = 0
    _remind_at: float = math.inf
    _remind_every: float = 0.0

    @property
    def lost(self) -> bool:
        return self.lost_since is not None

    def _say(self, kind: str, report: Callable[..., None], **fields: Any) -> None:
        name = self.names.get(kind, f"{self.event}_{kind}")
        if name is not None:
            report(name, **fields)

    def failed(self, error: str, *, exc_info: bool = False, **extra: Any) -> float:
        """Log one failed attempt (``exc_info``: with the traceback, a plugin's bug) and return
        how long to wait before the next."""
        delay = self.backoff.next_delay()
        now = self.clock()
        self.attempts += 1
        fields = {**self.fields, **extra, "error": error, "retry_in_s": round(delay, 2)}
        if self.lost_since is None:
            self.lost_since = now
            self._remind_every = self.remind_s
            self._remind_at = now + self._remind_every
            self._say("lost", self.log.exception if exc_info else self.log.warning, **fields)
        elif now >= self._remind_at:
            self._remind_every = min(self.remind_max_s, self._remind_every * 2)
            self._remind_at = now + self._remind_every
            self._say("still_lost", self.log.exception if exc_info else self.log.warning, attempts=self.attempts,
                      down_s=round(now - self.lost_since, 1), **fields)
        else:
            self._say("retry", self.log.exception if exc_info else self.log.debug, **fields)
        return delay

    def succeeded(self) -> bool:
        """The link works again (data flows, the peer answered): one INFO if it had been lost.
        True if it had been."""
        self.backoff.reset()
        if self.lost_since is None:
            return False
        self._say("back", self.log.info, **self.fields, down_s=round(self.clock() - self.lost_since, 2),
                  attempts=self.attempts)
        self.lost_since, self.attempts, self._remind_at = None, 0, math.inf
        return True
