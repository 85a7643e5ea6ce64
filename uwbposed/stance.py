"""Arming: the robots' one gate, opened on the wearer's own standby, and the standby calibration.

A model with an anchored stance baseline (``FeatureSpec.baseline_s``) reads the ankle range
relative to the stream's first seconds, which are meant to be the wearer's standby, and every
model reads a new wearer's standby only as well as that body resembles the ones it was trained
on. So the wearer is *disarmed* until their standby has been seen: until then only ``standby``
comes out of the model (any other class is no prediction, as while the feature window fills),
the robots hold their safe state, and no drone takes off or lands on a reading nobody vouched for.

Arming takes ``ARM_S`` seconds of frames, and comes in two ways:

- **automatic**: the last ``ARM_S`` seconds (once the anchor is taken) are steady (half the
  pairs or more move less than ``STEADY_M``) and a standby *calibration* of at most
  ``AUTO_BIAS_MAX`` makes ``ARM_SHARE`` of them read standby;
- **the operator** (``arm()``: ``uwbposed ctl arm``, the live view's Arm button): "the wearer
  stands in standby now". The anchor is taken anew from the next ``ARM_S`` seconds, and they
  arm if they are steady, on the body, and a calibration of at most ``OPERATOR_BIAS_MAX`` makes
  them read standby; else the arming is refused with one line that says why.

The calibration (``bias``) is the least shift of standby's log-probability that makes
``ARM_SHARE`` of the arming seconds read standby, plus ``BIAS_MARGIN`` (none when they already
do). It only ever adds to standby, so it never makes takeoff, land or any other class more
likely; it is reset with the arming. A standby that already reads right costs nothing: bias 0.

While armed, a stretch of recognised standby (``CONFIRM_FRACTION`` of ``ARM_S``) whose least
ankle range lies more than ``REANCHOR_M`` from the anchor moves the anchor (the arming itself
does the same). Three seconds are a small sample of a standby: every later steady stretch whose
ranges are the arming's again (each pair's median within ``SAME_M``) joins the calibration, which
rises to what all of them need (the last ``MAX_CALIBRATION_S``), never down: brought down on a
stretch that read well, it let half-misread standbys elsewhere through as takeoff
(``benchmarks/stance_start.py``, docs/model-research.md). Ankles held
``NARROW_M`` closer than the anchor for ``NARROW_S`` move it at once, model or not: no posture is
held with the feet that much closer than standby, so the anchor (and the calibration on it) was
taken on something else; that disarms, and the arming starts over on the new anchor. ``disarm()``
and a new stream (a reconnect, the nodes put on) take the arming back too.

Before any of that, :class:`BodyCheck` keeps frames no body gives (a range under the model's
body floors: nodes lying together) out of the model, the window and the anchor; when the nodes
are put on after a second of such frames, the stream starts anew, as after a reconnect.

Everything counts frames and frame time, never the wall clock, so a replay and the live daemon,
frame by frame or in chunks, take the same steps.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

ARM_S = 3.0
"""Seconds of frames that arm the wearer (and that the calibration is fitted on)."""
ARM_SHARE = 0.95
"""The share of those frames that must read standby once calibrated."""
BIAS_MARGIN = 0.1
"""Added to the least calibration that reads them standby (log-probability)."""
AUTO_BIAS_MAX = 2.0
"""The most calibration automatic arming may fit: a posture whose standby lies further down
the model's classes than this is not taken for standby (log-probability)."""
OPERATOR_BIAS_MAX = 4.0
"""The most calibration the operator's arming may fit; past it the model cannot be trusted on
this wearer's standby, and the arming is refused (enroll the wearer)."""
STEADY_M = 0.15
"""Steady: over the arming seconds, half the pairs or more span less than this between their
10th and 90th percentile (metres). Still postures span 0.07-0.14 m (99th percentile over the
recorded wearers' 3 s windows); a window across a change of posture 0.11-0.7 m."""
ARM_RETRY_FRAMES = 5
"""Disarmed, automatic arming looks at the last ARM_S every this many frames (a third of a
second at 15 Hz), not at every frame: each look runs the model over the window."""
MIN_FRAMES_SHARE = 0.8
"""The arming seconds must hold at least this share of their frames (the rest: missing frames,
frames off the body)."""
CONFIRM_FRACTION = 0.9
"""While armed: the share of a stretch's predictions that must say standby (at the model's own
confidence) for it to check the anchor."""
REANCHOR_M = 0.05
"""A recognised standby whose least ankle range lies further than this from the anchor moves it
(metres; the stance veto acts at 0.15 m)."""
NARROW_M = 0.15
NARROW_S = 1.0
"""Ankles held closer than the anchor by more than NARROW_M for NARROW_S: the anchor was taken
wide, and the widest of those frames becomes it, whatever the model says."""
SAME_M = 0.2
SAME_FRAMES = 5
"""While armed, a frame whose last SAME_FRAMES frames have every pair's median within SAME_M of
the arming's (metres) is the wearer's standby again: it joins the calibration."""
CALIBRATION_TELL = 0.25
"""A risen calibration is told (a ``calibrated`` event) when it has risen this much since."""
MAX_CALIBRATION_S = 30.0
"""The calibration is fitted on at most this many seconds of the wearer's standby frames."""
WAITING_WARN_S = 30.0
"""While disarmed, a ``waiting`` event every this many seconds of frames."""
STANDBY = "standby"
HOW_TO_ARM = ("stand still in standby, feet together, for 3 s, or arm by hand while the wearer stands "
              "in standby (`uwbposed ctl arm`, or Arm in the live view)")


@dataclass
class ArmEvent:
    """``kind``: ``armed`` (``how``: auto or operator, with ``bias``), ``disarmed`` (``reason``),
    ``refused`` (the operator's arming, ``reason``), ``calibrated`` (the calibration rose to
    ``bias`` on more of the wearer's standby), ``reanchored`` (``anchor`` moved to ``to``,
    ``because`` a recognised ``standby`` or ``narrow`` ankles said so) or ``waiting`` (still
    disarmed after ``waited_s`` of frames)."""

    kind: str
    t: float
    anchor: float
    to: float | None = None
    because: str | None = None
    waited_s: float | None = None
    how: str | None = None
    bias: float | None = None
    reason: str | None = None


def least_bias(logp: npt.NDArray[np.float64], standby: int, share: float = ARM_SHARE) -> float:
    """The least shift of column ``standby`` of log-probabilities ``logp`` (rows, classes) that
    makes ``share`` of the rows' argmax standby (ties go to standby only where it is the first
    class, as argmax does); inf where no shift does (a row whose standby is impossible)."""
    n = len(logp)
    if n == 0:
        return math.inf
    if logp.shape[1] == 1:
        return 0.0
    k = max(1, math.ceil(share * n - 1e-9))
    return float(np.sort(frame_needs(logp, standby))[k - 1])


def frame_needs(logp: npt.NDArray[np.float64], standby: int) -> npt.NDArray[np.float64]:
    """Per row of log-probabilities (rows, classes), the shift of standby's that makes its
    argmax standby: strictly above an earlier class (argmax takes the first), inf where standby
    is impossible."""
    others = logp.copy()
    others[:, standby] = -np.inf
    need = others.max(axis=1) - logp[:, standby]
    if standby > 0:
        need = np.nextafter(need, np.inf)
    out: npt.NDArray[np.float64] = np.maximum(need, 0.0)
    return out


def log_probs(probs: npt.NDArray[np.float32]) -> npt.NDArray[np.float64]:
    with np.errstate(divide="ignore"):
        out: npt.NDArray[np.float64] = np.log(np.asarray(probs, np.float64))
    return out


def calibrate(probs: npt.NDArray[np.float32], standby: int, bias: float) -> npt.NDArray[np.float32]:
    """Probabilities (rows, classes) with standby's log-probability raised by ``bias`` (>= 0),
    renormalised: every other class loses the same share."""
    out = np.array(probs, np.float32, copy=True)
    out[:, standby] *= np.float32(math.exp(bias))
    out /= out.sum(axis=1, keepdims=True)
    return out


def steadiness(values: npt.NDArray[np.float32]) -> float:
    """The median over pairs of each pair's 10th-90th percentile span of ``values`` (frames,
    pairs), in metres (missing ranges left out)."""
    with np.errstate(all="ignore"):
        # np.percentile where nothing is missing: the same figures, without nanpercentile's
        # column-by-column path (a tenth of the time)
        pct = np.nanpercentile if np.isnan(values).any() else np.percentile
        lo, hi = pct(values, [10, 90], axis=0)
    spans = hi - lo
    spans = spans[~np.isnan(spans)]
    return float(np.median(spans)) if len(spans) else math.inf


Predict = Callable[[npt.NDArray[np.float32]], npt.NDArray[np.float32]]
"""Feature rows -> class probabilities (the model, for re-reading the arming seconds)."""


@dataclass(slots=True)
class _Row:
    t: float
    features: npt.NDArray[np.float32]
    raw: float  # the anchored feature column before the anchor (the ankle range's)
    values: npt.NDArray[np.float32]  # the frame's ranges
    need: float  # the calibration that reads it standby (frame_needs)


@dataclass
class Arming:
    """Per prediction (``step``), in order: whether the wearer is armed, the calibration, and a
    new anchor when the ankles say the old one was wrong."""

    frames: int  # ARM_S of frames
    classes: tuple[str, ...]  # the model's
    min_confidence: float  # a standby prediction below this does not count for the anchor check
    predict: Predict
    column: int  # the anchored feature column
    scale: float  # its baseline_scale
    narrow_frames: int = 15  # NARROW_S of frames
    auto: bool = True  # automatic arming (else only the operator's)
    anchored: bool = True  # the model has a stance anchor (else the anchor rules do nothing)
    armed: bool = False
    how: str | None = None
    bias: float = 0.0
    events: list[ArmEvent] = field(default_factory=list)
    reanchors: int = 0
    refusal: str | None = None  # the last refused arming's reason, until the next arming

    def __post_init__(self) -> None:
        self.standby = self.classes.index(STANDBY)
        self._need = math.ceil(CONFIRM_FRACTION * self.frames - 1e-9)
        self._rows: deque[_Row] = deque(maxlen=self.frames)
        self._standby_rows: deque[bool] = deque(maxlen=self.frames)  # while armed: recognised standby
        self._count = 0  # True among them
        self._cool = 0  # rows until the next anchor check
        self._narrow = 0  # rows in a row held narrower than the anchor by NARROW_M
        self._narrow_widest = -math.inf
        self._since: float | None = None  # the first prediction watched while disarmed
        self._warn_at = WAITING_WARN_S
        self._requested = False  # the operator asked; the window starts at the next row
        self._until: float | None = None  # the operator's window ends at this frame time
        self._ref: npt.NDArray[np.float64] | None = None  # the arming's per-pair medians
        # each calibration frame's need (the shift that reads it standby)
        self._cal: deque[float] = deque(maxlen=max(1, round(MAX_CALIBRATION_S / ARM_S)) * self.frames)
        self._told = 0.0  # the calibration last logged
        self._retry = 0  # frames until automatic arming looks again

    @classmethod
    def for_rate(cls, rate_hz: float, classes: Sequence[str], min_confidence: float, predict: Predict, column: int,
                 scale: float, *, auto: bool = True, anchored: bool = True) -> Arming:
        return cls(max(1, round(ARM_S * rate_hz)), tuple(classes), min_confidence, predict, column, scale,
                   max(1, round(NARROW_S * rate_hz)), auto, anchored)

    @property
    def reference(self) -> npt.NDArray[np.float64] | None:
        """The arming's per-pair medians (None: not armed)."""
        return self._ref

    # -- the operator ----------------------------------------------------------------------------
    @property
    def pending(self) -> bool:
        """The operator's arming is under way (its seconds are being read)."""
        return self._requested or self._until is not None

    def request(self) -> None:
        """The operator: the wearer stands in standby now; the next ARM_S seconds arm them."""
        self._disarm(None, None)
        self._requested = True

    def begin(self, t: float) -> bool:
        """At a row, before its features: True if the operator's window starts here (the
        caller takes the anchor anew from this row on)."""
        if not self._requested:
            return False
        self._requested = False
        self._until = t + ARM_S
        self._rows.clear()
        return True

    def disarm(self, t: float, reason: str) -> None:
        self._requested, self._until = False, None
        self._disarm(t, reason)

    def abandon(self, t: float, reason: str) -> None:
        """The stream starts anew (a reconnect, the nodes put on): an operator's arming under way
        is refused, and the arming is taken back."""
        if self.pending:
            self._refuse(t, reason)
        self.disarm(t, reason)

    def _disarm(self, t: float | None, reason: str | None) -> None:
        was = self.armed
        self.armed, self.how, self.bias = False, None, 0.0
        self._ref = None
        self._cal.clear()
        self._standby_rows.clear()
        self._count = self._cool = 0
        self._since, self._warn_at = None, WAITING_WARN_S
        if was and t is not None:
            self.events.append(ArmEvent("disarmed", t, math.nan, reason=reason))

    def _refuse(self, t: float, reason: str) -> None:
        self._requested, self._until = False, None
        self.refusal = reason
        self.events.append(ArmEvent("refused", t, math.nan, how="operator", reason=reason))

    # -- every row -------------------------------------------------------------------------------
    def same_runs(self, values: npt.NDArray[np.float32]) -> list[bool]:
        """Per frame of ``values`` (frames, pairs; the next ones, in order): whether its last
        SAME_FRAMES frames, with the rows before them, have every pair's median within SAME_M of
        the arming's (the wearer's standby again, by its ranges). All False before an arming."""
        n, k = len(values), SAME_FRAMES
        if self._ref is None or n == 0:
            return [False] * n
        if n == 1:  # live: one frame at a time
            if len(self._rows) < k - 1:
                return [False]
            last = np.array([*(self._rows[-j].values for j in range(k - 1, 0, -1)), values[0]], np.float64)
            med = np.partition(last, k // 2, axis=0)[k // 2]
            return [not bool((np.abs(med - self._ref) > SAME_M).any())]
        before = [self._rows[-j].values for j in range(min(k - 1, len(self._rows)), 0, -1)]
        X = np.concatenate([np.array(before, np.float64).reshape(len(before), values.shape[1]),
                            np.asarray(values, np.float64)])
        out = [False] * n
        if len(X) < k:
            return out
        runs = np.lib.stride_tricks.sliding_window_view(X, k, axis=0)  # (windows, pairs, k)
        med = np.partition(runs, k // 2, axis=2)[..., k // 2]
        ok = ~(np.abs(med - self._ref) > SAME_M).any(axis=1)  # NaN (a missing range) compares False
        first = k - 1 - len(before)  # the frame the first window ends at
        for j, v in enumerate(ok.tolist()):
            if j + first >= 0:
                out[j + first] = v
        return out

    def step(self, t: float, features: npt.NDArray[np.float32], raw: float, values: npt.NDArray[np.float32],
             need: float, label: int, confidence: float, taking: bool, anchor: float, same: bool) -> float | None:
        """One prediction: its features, raw anchored column and frame's ranges, the calibration
        that reads it standby (``frame_needs``), its label and confidence calibrated as the
        arming stood before it, whether the anchor is still being taken, the anchor now, and
        whether it is the arming's standby again (``same_runs``). Returns a new anchor, or None
        to keep it; ``bias`` may have changed (calibrate the row with it)."""
        self._rows.append(_Row(t, features, raw, values, need))
        if self.armed and same:
            self._recalibrate(need)
        if not self.armed:
            self._waiting(t, anchor)
        if self.anchored:
            narrow = self._narrowed(t, raw, taking, anchor)
            if narrow is not None:
                return narrow
        if self._until is not None:
            return self._decide(t, anchor, "operator") if t >= self._until - 1e-9 and not taking else None
        if not self.armed:
            if not self.auto or taking or not self._window_full(t):
                return None
            if self._retry:
                self._retry -= 1
                return None
            self._retry = ARM_RETRY_FRAMES - 1  # a window that did not arm: look again a few frames on
            return self._decide(t, anchor, "auto")
        return self._check_stretch(t, label == self.standby and confidence >= self.min_confidence, anchor)

    def _waiting(self, t: float, anchor: float) -> None:
        self._since = t if self._since is None else self._since
        if t - self._since >= self._warn_at - 1e-9:
            self.events.append(ArmEvent("waiting", t, anchor, waited_s=t - self._since))
            self._warn_at += WAITING_WARN_S

    def _narrowed(self, t: float, raw: float, taking: bool, anchor: float) -> float | None:
        if taking or raw >= anchor - NARROW_M:
            self._narrow = 0
            return None
        self._narrow_widest = raw if not self._narrow else max(self._narrow_widest, raw)
        self._narrow += 1
        if self._narrow < self.narrow_frames:
            return None
        self._narrow = 0
        self._rows.clear()  # the rows before were read on the old anchor
        self.reanchors += 1
        self.events.append(ArmEvent("reanchored", t, anchor, self._narrow_widest, "narrow"))
        if self._until is not None:
            self._refuse(t, "the ankles moved far closer than where the arming began: stand still in standby "
                            "and arm again")
        self._disarm(t, "the ankles were held far closer than the stance anchor: the anchor is taken from "
                        "them, and the wearer is armed anew on it")
        return self._narrow_widest

    def _window_full(self, t: float) -> bool:
        rows = self._rows
        return len(rows) == self.frames and rows[-1].t - rows[0].t <= ARM_S * 1.25

    def _decide(self, t: float, anchor: float, how: str) -> float | None:
        """Arm on the window's rows, or (the operator's) refuse with the reason. Returns a new
        anchor when the window's standby lies far from the one it was read on."""
        self._until = None
        rows = [r for r in self._rows if r.t > t - ARM_S - 1e-9]
        operator = how == "operator"
        if len(rows) < MIN_FRAMES_SHARE * self.frames:
            if operator:
                self._refuse(t, f"only {len(rows)} of {self.frames} frames in the {ARM_S:g} s: are the nodes on "
                                "the body and ranging? Arm again")
            return None
        span = steadiness(np.array([r.values for r in rows], np.float32))
        if span > STEADY_M:
            if operator:
                self._refuse(t, f"the ranges were not steady (half the pairs moved more than {span:.2f} m): "
                                "stand still in standby and arm again")
            return None
        cap = OPERATOR_BIAS_MAX if operator else AUTO_BIAS_MAX
        need, logp = self._fit(rows, anchor)
        moved = None
        if need <= cap and self.anchored:
            # The window's standby, calibrated, far from the anchor it was read on: the anchor
            # is theirs, and the window is read again on it.
            standby = np.argmax(logp + np.where(np.arange(logp.shape[1]) == self.standby, need, 0.0), axis=1)
            least = min(r.raw for r, c in zip(rows, standby.tolist(), strict=True) if c == self.standby)
            if abs(least - anchor) > REANCHOR_M:
                moved = least
                need, logp = self._fit(rows, least)
        if need > cap:
            if operator:
                counts = np.bincount(np.argmax(logp, axis=1), minlength=logp.shape[1])
                counts[self.standby] = -1
                most = self.classes[int(counts.argmax())]
                self._refuse(t, f"the model does not read this wearer's standby as standby, even calibrated (it "
                                f"reads {most} most): enroll the wearer (`uwbposed enroll`)")
            return None
        if moved is not None:
            self.reanchors += 1
            self.events.append(ArmEvent("reanchored", t, anchor, moved, "standby"))
        logp_final = logp
        self.armed, self.how = True, how
        self.bias = 0.0 if need == 0 else round(need + BIAS_MARGIN, 3)
        self.refusal = None
        self._standby_rows.clear()
        self._count, self._cool = 0, self.frames - 1
        self._ref = np.nanmedian(np.array([r.values for r in rows], np.float64), axis=0)
        self._cal.clear()
        self._cal.extend(frame_needs(logp_final, self.standby).tolist())
        self._told = self.bias
        self.events.append(ArmEvent("armed", t, anchor if moved is None else moved, how=how, bias=self.bias))
        return moved

    def _fit(self, rows: Sequence[_Row], anchor: float) -> tuple[float, npt.NDArray[np.float64]]:
        """The least calibration that reads ``rows`` standby on ``anchor``, and their
        log-probabilities."""
        F = np.array([r.features for r in rows], np.float32)
        if self.anchored and math.isfinite(anchor):
            F[:, self.column] = (self.scale * (np.array([r.raw for r in rows]) - anchor)).astype(np.float32)
        logp = log_probs(self.predict(F))
        return least_bias(logp, self.standby), logp

    def _recalibrate(self, need: float) -> None:
        """While armed, a frame that is the arming's standby again (``same_runs``: by its ranges,
        not by the model's reading) joins the calibration, which rises to what they all need; it
        never comes down (a stretch that reads well says nothing of those that do not)."""
        self._cal.append(need)
        if need + BIAS_MARGIN <= self.bias:
            return  # a frame this calibration already reads standby cannot raise it
        need = float(np.quantile(np.fromiter(self._cal, np.float64, len(self._cal)), ARM_SHARE, method="higher"))
        cap = OPERATOR_BIAS_MAX if self.how == "operator" else AUTO_BIAS_MAX
        bias = round(need + BIAS_MARGIN, 3) if need > 0 else 0.0
        if bias > self.bias and need <= cap:
            self.bias = bias
            if bias >= self._told + CALIBRATION_TELL:
                self._told = bias
                self.events.append(ArmEvent("calibrated", self._rows[-1].t, math.nan, bias=bias))

    def _check_stretch(self, t: float, ok: bool, anchor: float) -> float | None:
        """While armed: a recognised standby stretch far from the anchor moves it."""
        rows = self._standby_rows
        if len(rows) == self.frames:
            self._count -= rows[0]
        rows.append(ok)
        self._count += ok
        if self._cool:
            self._cool -= 1
            return None
        if len(rows) < self.frames or self._count < self._need:
            return None
        self._cool = self.frames - 1
        if not self.anchored:
            return None
        recent = list(self._rows)[-len(rows):]
        least = min(r.raw for r, s in zip(recent, rows, strict=False) if s)
        if abs(least - anchor) <= REANCHOR_M:
            return None
        self.reanchors += 1
        self.events.append(ArmEvent("reanchored", t, anchor, least, "standby"))
        return least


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
