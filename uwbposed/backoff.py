"""Capped exponential backoff with jitter: the one reconnect policy of the daemon."""

from __future__ import annotations

import random
from dataclasses import dataclass, field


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
