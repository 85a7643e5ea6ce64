"""Watching the stance anchor: confirm it on a recognised standby, take it anew when it was wrong.

A model with an anchored stance baseline (``FeatureSpec.baseline_s``) reads the ankle range
relative to the stream's first seconds, which are meant to be the wearer's standby. Nothing makes
them so: the daemon may start while the wearer is stepping into place, holding ``forward``, or
before the nodes are on. Anchored on ``forward``, the wearer's later ``forward`` reads as feet
together, which the model takes for ``land``.

So the stance is *unconfirmed* until the model itself has recognised standby: at least
``CONFIRM_FRACTION`` of the last ``CONFIRM_S`` seconds of predictions say ``standby`` at the
model's own confidence, checked once the anchor is taken. Until then only standby comes out of the model (any other
class is no prediction, as while the feature window fills): the robots hold still, and no drone
takes off or lands on an anchor nobody vouched for. Started in standby, as the daemon asks, the
anchor's own seconds confirm it. Each such standby stretch (one check per ``CONFIRM_S``) also
checks the anchor: if the least ankle range over the stretch's standby frames lies more than
``REANCHOR_M`` from the anchor, that least value becomes the anchor, from the next frame on.
Ankles held far closer than the anchor (``NARROW_M`` for ``NARROW_S``) move it too, without the
model: its standby may not read as standby on an anchor taken wide. ``uwbposed ctl stance``
remains the operator's way to take it anew; docs/model-research.md has the figures.

Before any of that, :class:`BodyCheck` keeps frames no body gives (a range under the model's
body floors: nodes lying together) out of the model, the window and the anchor; when the nodes
are put on after a second of such frames, the stream starts anew, as after a reconnect.

The watch counts predictions (``CONFIRM_S`` and ``NARROW_S`` at the model's frame rate) and
warns on frame time, never the wall clock, so a replay and the live daemon, frame by frame or in
chunks, take the same steps.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

CONFIRM_S = 3.0
"""Seconds of recognised standby that confirm (or re-take) the stance anchor."""
CONFIRM_FRACTION = 0.9
"""The share of those seconds' predictions that must say standby."""
REANCHOR_M = 0.05
"""A recognised standby whose least ankle range lies further than this from the anchor moves it
(metres; the stance veto acts at 0.15 m)."""
NARROW_M = 0.15
NARROW_S = 1.0
"""Ankles held closer than the anchor by more than NARROW_M for NARROW_S: the anchor was taken
wide (no posture is held with the feet that much closer than standby), and the widest of those
frames becomes it, whatever the model says."""
WAITING_WARN_S = 30.0
"""While unconfirmed, a ``waiting`` event every this many seconds of frames (the daemon warns:
the robots are waiting for a standby)."""
STANDBY = "standby"


@dataclass
class StanceEvent:
    """``kind``: ``confirmed`` (the anchor stands), ``reanchored`` (``anchor`` moved to ``to``,
    ``because`` a recognised ``standby`` or ``narrow`` ankles said so) or ``waiting`` (still
    unconfirmed after ``waited_s`` of frames)."""

    kind: str
    t: float
    anchor: float
    to: float | None = None
    because: str | None = None
    waited_s: float | None = None


@dataclass
class StanceWatch:
    """Per prediction (``step``), in order: whether the stance is confirmed, and a new anchor
    when a recognised standby says the old one was wrong."""

    frames: int  # CONFIRM_S of frames
    min_confidence: float  # a standby prediction below this does not count
    narrow_frames: int = 15  # NARROW_S of frames
    confirmed: bool = False
    events: list[StanceEvent] = field(default_factory=list)
    reanchors: int = 0

    def __post_init__(self) -> None:
        self._need = math.ceil(CONFIRM_FRACTION * self.frames - 1e-9)
        self._rows: deque[tuple[bool, float]] = deque(maxlen=self.frames)  # (standby, raw ankle range)
        self._count = 0  # standby rows among them
        self._cool = 0  # rows until the next check
        self._narrow = 0  # rows in a row held narrower than the anchor by NARROW_M
        self._narrow_widest = -math.inf
        self._since: float | None = None  # the first prediction watched
        self._warn_at = WAITING_WARN_S

    @classmethod
    def for_rate(cls, rate_hz: float, min_confidence: float) -> StanceWatch:
        return cls(max(1, round(CONFIRM_S * rate_hz)), min_confidence, max(1, round(NARROW_S * rate_hz)))

    def clear(self) -> None:
        """Forget the recent rows (the anchor is being taken anew); keep the confirmation."""
        self._rows.clear()
        self._count = self._cool = self._narrow = 0

    def step(self, t: float, standby: bool, confidence: float, raw: float, taking: bool,
             anchor: float) -> float | None:
        """One prediction: is it a confident standby, the row's raw ankle range, is the anchor
        still being taken, the anchor now. Returns the new anchor, or None to keep it."""
        ok = standby and confidence >= self.min_confidence
        if not self.confirmed:
            self._since = t if self._since is None else self._since
            if t - self._since >= self._warn_at - 1e-9:
                self.events.append(StanceEvent("waiting", t, anchor, waited_s=t - self._since))
                self._warn_at += WAITING_WARN_S
        rows = self._rows
        if len(rows) == self.frames:
            self._count -= rows[0][0]
        rows.append((ok, raw))
        self._count += ok
        if taking or raw >= anchor - NARROW_M:
            self._narrow = 0
        else:
            self._narrow_widest = raw if not self._narrow else max(self._narrow_widest, raw)
            self._narrow += 1
            if self._narrow >= self.narrow_frames:
                self.clear()  # the rows before were read on the old anchor
                self.reanchors += 1
                self.events.append(StanceEvent("reanchored", t, anchor, self._narrow_widest, "narrow"))
                return self._narrow_widest
        if self._cool:
            self._cool -= 1
            return None
        if taking or len(rows) < self.frames or self._count < self._need:
            return None
        self._cool = self.frames - 1
        least = min(r for s, r in rows if s)
        moved = abs(least - anchor) > REANCHOR_M
        self._narrow = 0
        if moved:
            self.reanchors += 1
            self.events.append(StanceEvent("reanchored", t, anchor, least, "standby"))
        if not self.confirmed:
            self.confirmed = True
            self.events.append(StanceEvent("confirmed", t, least if moved else anchor))
        return least if moved else None


# -- the nodes on a body --------------------------------------------------------------------------
BODY_FLOOR_QUANTILE = 0.001
BODY_FLOOR_FRACTION = 0.5
BODY_FLOOR_MIN_M = 0.3
BODY_FLOOR_SKIP = 3
"""A model's body floors (``uwbposed.body_floor_m``, made by :func:`body_floors` from its training
frames): per pair, half the 0.1th percentile of its training ranges; a floor under 0.3 m is none
(wrist to belly, ankle to ankle: pairs that come close on a body). Fitted on the four recorded
wearers, or on any three of them, the floors are wrist to ankle 0.40-0.64 m and belly to ankle
0.46-0.58 m, and the least range of the wearer left out is 1.5 times its floor or more. Nodes
piled on a table range under all of them. Up to BODY_FLOOR_SKIP least ranges of a pair are never
the floor's: in an enrollment's few hundred frames the 0.1th percentile is the least one, and one
glitched range would otherwise take the floor (and the check) away."""
OFF_BODY_S = 1.0
"""Frames below a floor this long in a row: the nodes are off the body (``off`` event). The next
frame above every floor starts the stream anew (``on``): a new stance anchor, to be confirmed."""


def body_floors(X: npt.NDArray[np.floating[Any]]) -> list[float]:
    """The body floors of training frames ``X`` (frames, pairs), in metres; 0: no floor."""
    if len(X) == 0:
        return [0.0] * (X.shape[1] if X.ndim == 2 else 0)
    X = np.asarray(X, np.float64)
    ranked = np.sort(X, axis=0)  # NaN last
    valid = (~np.isnan(X)).sum(axis=0)
    floors = []
    for j, n in enumerate(valid):
        if n == 0:
            floors.append(0.0)
            continue
        col = ranked[:n, j]
        least = max(float(np.quantile(col, BODY_FLOOR_QUANTILE)), float(col[min(BODY_FLOOR_SKIP, n - 1)]))
        f = BODY_FLOOR_FRACTION * least
        floors.append(round(f, 3) if f >= BODY_FLOOR_MIN_M else 0.0)
    return floors


@dataclass
class BodyEvent:
    """``kind``: ``off`` (``pairs`` read under their floors for OFF_BODY_S) or ``on`` (back above)."""

    kind: str
    t: float
    pairs: list[str] = field(default_factory=list)


class BodyCheck:
    """Per frame (``step``), in order: is it a body's, and does the stream start anew here."""

    def __init__(self, floors: Sequence[float], pair_names: Sequence[str], frames: int) -> None:
        self._checks = [(j, float(f)) for j, f in enumerate(floors) if f > 0]
        self._cols = np.array([j for j, _ in self._checks], np.intp)
        self._floors = np.array([f for _, f in self._checks], np.float32)
        self._names = list(pair_names)
        self.frames = frames
        self.on_body = True
        self.off_frames = 0  # frames below a floor, in all
        self.events: list[BodyEvent] = []
        self._off = 0  # in a row

    @classmethod
    def for_rate(cls, floors: Sequence[float], pair_names: Sequence[str], rate_hz: float) -> BodyCheck:
        return cls(floors, pair_names, max(1, round(OFF_BODY_S * rate_hz)))

    def mask(self, rows: npt.NDArray[np.float32]) -> npt.NDArray[np.bool_]:
        """Which of ``rows`` (frames, pairs) are above every floor (NaN, a missing range, is)."""
        below = np.asarray((rows[:, self._cols] < self._floors).any(axis=1), bool)
        return ~below

    def step(self, t: float, values: Sequence[float] | npt.NDArray[np.float32]) -> tuple[bool, bool]:
        """One frame: (above every floor, the stream starts anew at it)."""
        low = [j for j, f in self._checks if values[j] < f]
        if low:
            self.off_frames += 1
            self._off += 1
            if self._off >= self.frames and self.on_body:
                self.on_body = False
                self.events.append(BodyEvent("off", t, [self._names[j] for j in low]))
            return False, False
        self._off = 0
        if self.on_body:
            return True, False
        self.on_body = True
        self.events.append(BodyEvent("on", t))
        return True, True

    def clear_run(self) -> None:
        """Frames of a chunk all above every floor, taken without ``step``."""
        self._off = 0
