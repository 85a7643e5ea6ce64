"""Posture state: debounced classifier output.

A posture is entered when it wins ``k`` of the last ``n`` confident predictions and keeps
winning for ``hold_s`` (``long_hold_s`` for the costly ones: ``Debouncer.long_hold``). It is kept while
it has at least ``k_exit`` of the last ``n`` (hysteresis); below that the state is None (unsure)
and robots hold still. A gap in the frames starts over from unsure. All on frame time.

*Confident* means a confidence of at least ``min_confidence``. Left unset (null, the default),
the threshold is the model's own (``uwbposed.min_confidence`` in its metadata, chosen with the
model on held-out wearers, so that it means the same for every model), else
``DEFAULT_MIN_CONFIDENCE``. A value in the config overrides the model's.
"""

from __future__ import annotations

from collections import deque

from pydantic import BaseModel, ConfigDict, Field, model_validator

from uwbposed.types import Posture, Prediction

DEFAULT_MIN_CONFIDENCE = 0.6
"""The threshold for a model that carries none (and a config that sets none)."""


class PostureConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    # The defaults: chosen on the whole chain (uwbposed evaluate: held-out wearers' replayed logs through
    # the daemon), with the bundled model, inside the latency targets (k at most 0.4 s of frames,
    # takeoff/land within 1.2 s of the change); docs/model-research.md.
    n: int = Field(8, ge=1, le=200, description="window of recent predictions (frames)")
    k: int = Field(6, ge=1, description="votes of n needed to enter a posture")
    k_exit: int = Field(2, ge=0, description="votes of n below which the posture is left (unsure)")
    min_confidence: float | None = Field(
        None, ge=0.0, le=1.0,
        description="predictions below this do not vote; null: the model's own threshold (its metadata), "
        f"else {DEFAULT_MIN_CONFIDENCE}")
    hold_s: float = Field(0.0, ge=0.0, le=10.0, description="how long a posture must win before it is entered (s)")
    long_hold_s: float = Field(0.7, ge=0.0, le=10.0, description="the same for long_hold postures (s)")
    long_hold: list[str] = Field(default_factory=lambda: ["takeoff", "land"])
    gap_s: float = Field(0.5, gt=0.0, le=10.0, description="a gap between frames longer than this resets the state (s)")

    @model_validator(mode="after")
    def _votes_fit(self) -> PostureConfig:
        if self.k > self.n:
            raise ValueError(f"k ({self.k}) must not exceed n ({self.n})")
        if self.k_exit > self.k:
            raise ValueError(f"k_exit ({self.k_exit}) must not exceed k ({self.k})")
        return self


class Debouncer:
    def __init__(self, config: PostureConfig | None = None, model_min_confidence: float | None = None) -> None:
        """``model_min_confidence``: the model's own threshold (``ModelInfo.min_confidence``),
        used when the config leaves ``min_confidence`` unset. ``self.config`` is the config with
        the threshold in use filled in."""
        config = config or PostureConfig()
        if config.min_confidence is None:
            threshold = DEFAULT_MIN_CONFIDENCE if model_min_confidence is None else model_min_confidence
            config = config.model_copy(update={"min_confidence": float(threshold)})
        self.config = config
        self._votes: deque[str | None] = deque(maxlen=self.config.n)
        # Votes per label among the last n, labels with none left out (a plain dict: a Counter's
        # item access is a Python call, and this runs once per frame).
        self._counts: dict[str | None, int] = {}
        # The classes that need long_hold_s: the config's long_hold. Left unset in the daemon's
        # config, the service puts here the classes its robots map to a manoeuvre (a ONCE action:
        # takeoff, land, a flip...); the default (takeoff, land) is what the built-in mappings
        # make of the nine postures, for a debouncer that drives no robot.
        self.long_hold = frozenset(self.config.long_hold)
        self.state: str | None = None
        self._candidate: str | None = None
        self._candidate_since = 0.0
        self._last_t: float | None = None
        self.changes = 0

    def reset(self) -> None:
        self._votes.clear()
        self._counts.clear()
        self._candidate = None
        if self.state is not None:
            self.changes += 1
        self.state = None

    def push(self, t: float, pred: Prediction | None) -> Posture:
        c = self.config
        if self._last_t is not None and t - self._last_t > c.gap_s:
            self.reset()
        self._last_t = t
        if pred is not None:
            label, conf = pred.label, pred.confidence
            vote = label if conf >= (c.min_confidence or 0.0) else None  # never None here: set in __init__
        else:
            label, conf, vote = None, 0.0, None
        ballots, counts = self._votes, self._counts
        if len(ballots) == c.n:
            oldest = ballots[0]
            left = counts[oldest] - 1
            if left:
                counts[oldest] = left
            else:
                del counts[oldest]
        ballots.append(vote)
        counts[vote] = counts.get(vote, 0) + 1

        leader, votes = _leader(counts)
        if leader is not None and votes >= c.k and leader != self.state:
            if leader != self._candidate:
                self._candidate, self._candidate_since = leader, t
            hold = c.long_hold_s if leader in self.long_hold else c.hold_s
            if t - self._candidate_since >= hold - 1e-9:
                self._enter(leader)
        else:
            # No new posture is winning k of n (nobody, or the current state again): a holding
            # candidate starts over, so two short bursts never add up to one long hold.
            self._candidate = None
        if self.state is not None and counts.get(self.state, 0) < max(c.k_exit, 1):
            self._enter(None)
        return tuple.__new__(Posture, (t, self.state, label, conf))  # Posture's own __new__ is Python code

    def _enter(self, state: str | None) -> None:
        if state != self.state:
            self.state = state
            self.changes += 1
        # Leaving for unsure keeps a candidate that is already holding: its hold started when it
        # reached k votes, which is often the very frame the old state lost its k_exit.
        if state is not None:
            self._candidate = None


def _leader(counts: dict[str | None, int]) -> tuple[str | None, int]:
    best: str | None = None
    best_n = 0
    for label, n in counts.items():
        # Ties go to the alphabetically first label so the result never depends on order.
        if label is not None and (n > best_n or (n == best_n and best is not None and label < best)):
            best, best_n = label, n
    return best, best_n
