"""The feature pipeline between frames and the classifier, shared by training and serving.

A model file names its pipeline (``spec``, JSON in the ONNX metadata); the daemon rebuilds the
same pipeline from it. Streaming (one frame at a time, the daemon) and batch (a whole sequence,
training and replay) give identical features.

A pipeline may use temporal context (the last ``window`` frames). The window restarts at a gap
in the frames (more than ``gap_factor`` frame periods) and at a new recording (segment).

Feature sets (``FeatureSpec.name``), each a function of the (m, window, n_pairs) windows:

- ``raw``: the newest frame as it is (the paper's input).
- ``median``: the per-pair median over the window. UWB ranges have one-sided positive outliers
  (the body blocking the line of sight); a median over about a second removes them without the
  lag of a longer mean.
- ``median_min``: ``median`` followed by the per-pair minimum over the window (the least
  blocked range seen), 2 x n_pairs features.
- ``quantile_ranks``: the per-pair 40th percentile over the window (like the median, but nearer
  the unblocked range, since blocking only ever lengthens a range), followed by each pair's rank
  among the pairs in that frame, scaled to [0, 1]. The ranks are the body's shape with its size
  and any common offset taken out (invariant to every increasing transform of the ranges), which
  is part of what differs between wearers. 2 x n_pairs features.

A *baseline* (``FeatureSpec.baseline``, column indices) makes those feature columns relative to
the wearer: column ``c`` becomes ``baseline_scale * (f_c - b_c)``, where ``b_c`` is the least
value of ``f_c`` seen so far in the stream, rising by at most ``baseline_leak`` per second
(``b_i = min(f_i, b_{i-1} + leak * (t_i - t_{i-1}))``, computed as ``min_j (f_j - leak t_j) +
leak t_i``). For the ankle pair this is the wearer's own stance: with the feet together its
range is the least it gets, and stepping forward or back widens it by 0.2-0.4 m, while stances
differ by as much between wearers. UWB ranges are only ever lengthened by the body, so the least
value is the trustworthy one. With ``baseline_s`` > 0 the baseline is *anchored*: only the rows
of the run's first ``baseline_s`` seconds (from its first frame) lower it, then it stays (the
daemon starts with the wearer in standby: the anchor is the wearer's own standby stance, and a
posture held narrower later, or a long session, does not move it). The baseline is state of the
stream: it restarts at a new segment (batch) and at ``reset()`` (a reconnected source,
streaming), not at short gaps, and it uses only the past. Training may give it instead
(``transform(..., baseline=)``: a wearer's own least value, which is what a stream's comes to).
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from numpy.lib.stride_tricks import sliding_window_view

FEATURE_VERSION = 1
Array = npt.NDArray[np.float32]


def _raw(windows: Array) -> Array:
    return windows[:, -1, :]


def _median(windows: Array) -> Array:
    return np.median(windows, axis=1)


def _median_min(windows: Array) -> Array:
    return np.concatenate([np.median(windows, axis=1), windows.min(axis=1)], axis=1)


QUANTILE = 0.4
"""The quantile of ``quantile_ranks``: below the median, where blocked frames are rarer."""


def _quantile(windows: Array, q: float) -> Array:
    """Per-pair quantile over the window, numpy's default (linear) interpolation.

    One sort and a weighted sum: a third of ``np.quantile``'s cost on one small window, and the
    same arithmetic per row in batch and in streaming. The sort runs on a copy with the window
    axis last (contiguous): a fifth faster than sorting along the strided axis 1.
    """
    ordered = np.array(windows.transpose(0, 2, 1), order="C")  # always a copy: sorted in place
    ordered.sort(axis=-1)
    pos = q * (windows.shape[1] - 1)
    lo = int(np.floor(pos))
    hi = min(lo + 1, windows.shape[1] - 1)
    frac = np.float32(pos - lo)
    result: Array = ordered[:, :, lo] + frac * (ordered[:, :, hi] - ordered[:, :, lo])
    return result


def _ranks(rows: Array) -> Array:
    """Each value's rank within its row, 0 (smallest) .. 1 (largest); ties by column order."""
    order = np.argsort(rows, axis=1, kind="stable")
    ranks = np.argsort(order, axis=1, kind="stable")
    scaled: Array = (ranks / max(rows.shape[1] - 1, 1)).astype(np.float32)
    return scaled


def _quantile_ranks(windows: Array) -> Array:
    q = _quantile(windows, QUANTILE)
    return np.concatenate([q, _ranks(q)], axis=1)


def _quantile_ranks_one(window: int, n_pairs: int) -> Callable[[Array], Array]:
    """``_quantile_ranks`` of one (window, n_pairs) window, with the same float32 arithmetic
    (so the same bits) in a third of the numpy calls: the live daemon's one frame per tick, where
    each numpy call is paid cold (docs/performance.md)."""
    pos = QUANTILE * (window - 1)
    lo = int(np.floor(pos))
    hi = min(lo + 1, window - 1)
    frac = np.float32(pos - lo)
    # _ranks' values, rank r -> r / (n - 1) computed in float64 then cast, as there
    rank_value = (np.arange(n_pairs) / max(n_pairs - 1, 1)).astype(np.float32)

    def one(w: Array) -> Array:
        ordered = np.sort(w, axis=0)
        out = np.empty(2 * n_pairs, np.float32)
        q = out[:n_pairs]
        np.subtract(ordered[hi], ordered[lo], out=q)
        np.multiply(q, frac, out=q)
        np.add(q, ordered[lo], out=q)  # ordered[lo] + frac * (ordered[hi] - ordered[lo])
        out[n_pairs:][np.argsort(q, kind="stable")] = rank_value
        return out

    return one


ONE_WINDOW: dict[str, Callable[[int, int], Callable[[Array], Array]]] = {
    "quantile_ranks": _quantile_ranks_one,
}
"""Feature-set name -> a maker of a faster function of one (window, n_pairs) window giving the
same (n_features,) row as the set's own function (tested bit for bit)."""


FEATURE_SETS: dict[str, Callable[[Array], Array]] = {
    "raw": _raw,
    "median": _median,
    "median_min": _median_min,
    "quantile_ranks": _quantile_ranks,
}
"""Feature-set name -> function of (m, window, n_pairs) windows giving (m, n_features)."""


@dataclass(frozen=True)
class FeatureSpec:
    name: str = "raw"
    version: int = FEATURE_VERSION
    n_pairs: int = 10
    window: int = 1
    rate_hz: float = 15.0
    gap_factor: float = 1.5
    baseline: tuple[int, ...] = ()  # feature columns made relative to their running least value
    baseline_scale: float = 1.0
    baseline_leak: float = 0.0  # how fast a baseline may rise (units per second)
    baseline_s: float = 0.0  # > 0: only the run's first baseline_s seconds set the baseline (anchored)

    def to_json(self) -> str:
        d = asdict(self)
        if not self.baseline:  # a spec without a baseline reads as it always did
            for k in ("baseline", "baseline_scale", "baseline_leak", "baseline_s"):
                del d[k]
        else:
            d["baseline"] = list(self.baseline)
            if not self.baseline_s:  # a running baseline reads as it always did
                del d["baseline_s"]
        return json.dumps(d, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> FeatureSpec:
        d = json.loads(text)
        if "baseline" in d:
            d["baseline"] = tuple(int(c) for c in d["baseline"])
        return cls(**d)


class FeatureStream:
    """Per-stream state: the recent frames.

    The frames live in a ring of twice the window, each written at two places, so the last
    ``window`` frames are always one contiguous, ordered view: no copy per frame.
    """

    def __init__(self, pipeline: FeaturePipeline) -> None:
        self.pipeline = pipeline
        spec = pipeline.spec
        self._ring = np.zeros((2 * spec.window, spec.n_pairs), np.float32)
        self._next = 0  # slot of the next frame, in [0, window)
        self._count = 0  # frames in the current run, capped at window
        self._last_t: float | None = None
        self._max_step = spec.gap_factor / spec.rate_hz
        self._base = np.full(len(spec.baseline), np.inf)  # min of (f - leak t) so far
        self._cols = tuple(spec.baseline)
        self._t0: float | None = None  # the run's first frame (an anchored baseline's start)
        # The last push's (or push_many's) rows: their baseline columns before the baseline (raw
        # feature units), and whether each row counted to the baseline (an anchor being taken).
        self.last_raw = np.zeros((0, len(spec.baseline)), np.float64)
        self.last_taking = np.zeros(0, bool)

    def reset(self) -> None:
        self._count = 0
        self._last_t = None
        self.reanchor()

    def reanchor(self) -> None:
        """Take the baseline anew from the next frame on (an anchored one: from its first
        ``baseline_s`` seconds), keeping the window: the wearer stands in standby now."""
        self._base[:] = np.inf
        self._t0 = None

    def set_anchor(self, values: Sequence[float]) -> None:
        """Fix an anchored baseline at ``values`` (raw feature units, one per baseline column)
        from the next frame on, as if its first seconds had read them."""
        spec = self.pipeline.spec
        if not spec.baseline_s or spec.baseline_leak:
            raise ValueError("only an anchored baseline without a leak can be set")
        self._base = np.asarray(values, np.float64).reshape(len(self._cols)).copy()
        self._t0 = -math.inf  # taken: no later row counts to it

    def anchor(self) -> float:
        """The first baseline column's value now, exact (raw feature units; inf before any row)."""
        return float(self._base[0]) if len(self._base) else math.inf

    def baseline_state(self) -> dict[str, Any] | None:
        """The baseline now: its values (raw feature units; None until a row counted), and whether
        an anchored one is still being taken. None without a baseline."""
        spec = self.pipeline.spec
        if not self._cols:
            return None
        taking = bool(spec.baseline_s) and (self._t0 is None or self._last_t is None
                                            or self._last_t - self._t0 <= spec.baseline_s)
        values = None if math.isinf(float(self._base[0])) else [round(float(b), 4) for b in self._base]
        return {"values": values, "taking": taking, "anchor_s": spec.baseline_s}

    def push(self, t: float, values: Array) -> Array | None:
        """The feature row of the window ending at this frame, or None while the window fills."""
        spec = self.pipeline.spec
        row = np.asarray(values, dtype=np.float32).reshape(-1)
        if row.shape != (spec.n_pairs,):
            raise ValueError(f"frame of {row.shape[0]} values, the feature pipeline expects {spec.n_pairs}")
        if self._last_t is not None and t - self._last_t > self._max_step:
            self._count = 0
        self._last_t = t
        t0 = self._t0 = t if self._t0 is None else self._t0
        w, i = spec.window, self._next
        self._ring[i] = row
        self._ring[i + w] = row
        self._next = (i + 1) % w
        self._count = min(self._count + 1, w)
        if self._count < w:
            return None
        # Slots i+1 .. i+w hold the last w frames, oldest first.
        f = self.pipeline.features_one(self._ring[i + 1 : i + 1 + w])
        if self._cols:
            # apply_baseline for one row in Python floats (the same float64 steps, the same bits):
            # a live frame's numpy calls would cost 25 µs here.
            lt = spec.baseline_leak * t
            base, scale = self._base, spec.baseline_scale
            # the same test as apply_baseline's
            # (the columns are set together: an empty baseline is inf in its first)
            counts = not spec.baseline_s or t - t0 <= spec.baseline_s or float(base[0]) == math.inf
            raws = []
            for j, c in enumerate(self._cols):
                raw = float(f[c])
                raws.append(raw)
                least = min(float(base[j]), raw - lt) if counts else float(base[j])
                base[j] = least
                f[c] = scale * (raw - (least + lt))
            self.last_raw = np.array([raws], np.float64)
            self.last_taking = np.array([counts])
        return f

    def push_many(self, ts: Sequence[float], rows: Array) -> tuple[Array, list[int]]:
        """``push`` for a chunk of frames at once, with one feature computation for all their
        windows (replay): the feature rows, and the indices of the frames that have one."""
        spec = self.pipeline.spec
        w, n = spec.window, len(ts)
        if n == 0:
            return np.zeros((0, self.pipeline.n_features), np.float32), []
        rows = np.asarray(rows, dtype=np.float32).reshape(n, spec.n_pairs)
        if self._t0 is None:
            self._t0 = float(ts[0])
        # The current run's last w-1 frames, oldest first, then the new ones.
        h = min(self._count, w - 1)
        start = (self._next - h) % w
        X = np.concatenate([self._ring[start : start + h], rows]) if h else rows
        count, last_t, keep = self._count, self._last_t, []
        for j, t in enumerate(ts):
            if last_t is not None and t - last_t > self._max_step:
                count = 0
            last_t = t
            count = min(count + 1, w)
            if count == w:
                keep.append(j)
        if keep:
            first = keep[0] + h - w + 1  # where the first kept frame's window starts in X
            if keep[-1] - keep[0] + 1 == len(keep):
                # One run (no gap in the chunk): the windows are consecutive slices of X, taken
                # as a view (no gather): half the features' time on a replay's chunk.
                windows = sliding_window_view(X, w, axis=0)[first : first + len(keep)].transpose(0, 2, 1)
            else:
                windows = X[(np.asarray(keep) + h)[:, None] + np.arange(-w + 1, 1)[None, :]]
            features = self.pipeline.features(windows)
            if len(self._base):
                self.last_raw = features[:, self._cols].astype(np.float64)
                self._base, _, self.last_taking = self.pipeline.apply_baseline(
                    features, np.asarray(ts, np.float64)[keep], self._base, t0=self._t0)
        else:
            features = np.zeros((0, self.pipeline.n_features), np.float32)
            self.last_raw, self.last_taking = self.last_raw[:0], self.last_taking[:0]
        # Leave the ring as push() would have: the run's last `count` frames end at slot w-1.
        tail = X[len(X) - min(count, len(X)) :]
        self._ring[w - len(tail) : w] = tail
        self._ring[2 * w - len(tail) :] = tail
        self._next, self._count, self._last_t = 0, count, last_t
        return features, keep


class FeaturePipeline:
    def __init__(self, spec: FeatureSpec) -> None:
        if spec.version != FEATURE_VERSION:
            raise ValueError(
                f"feature pipeline version {spec.version} is not supported (this is {FEATURE_VERSION})"
            )
        if spec.name not in FEATURE_SETS:
            raise ValueError(f"unknown feature set {spec.name!r}; expected one of {', '.join(FEATURE_SETS)}")
        if spec.window < 1 or spec.n_pairs < 1:
            raise ValueError(f"feature window ({spec.window}) and n_pairs ({spec.n_pairs}) must be >= 1")
        self.spec = spec
        self._fn = FEATURE_SETS[spec.name]
        maker = ONE_WINDOW.get(spec.name)
        self._one = maker(spec.window, spec.n_pairs) if maker is not None else None
        self._n_features = int(self.features(np.ones((1, spec.window, spec.n_pairs), np.float32)).shape[1])
        bad = [c for c in spec.baseline if not 0 <= c < self._n_features]
        if bad or len(set(spec.baseline)) != len(spec.baseline) or spec.baseline_leak < 0 or spec.baseline_s < 0:
            raise ValueError(f"feature baseline columns {list(spec.baseline)} must be distinct columns of the "
                             f"{self._n_features} features, its leak ({spec.baseline_leak}) and anchor "
                             f"({spec.baseline_s} s) >= 0")
        self._cols = np.array(spec.baseline, np.intp)

    @property
    def n_features(self) -> int:
        return self._n_features

    def features(self, windows: Array) -> Array:
        """(m, window, n_pairs) -> (m, n_features). The one place features are computed."""
        if windows.ndim != 3 or windows.shape[1:] != (self.spec.window, self.spec.n_pairs):
            raise ValueError(
                f"windows of shape {windows.shape} do not match (m, {self.spec.window}, {self.spec.n_pairs})"
            )
        # A fresh array: a feature may be a view of the windows, which the stream reuses.
        return np.array(self._fn(np.asarray(windows, dtype=np.float32)), dtype=np.float32, order="C")

    def features_one(self, window: Array) -> Array:
        """One (window, n_pairs) window -> its (n_features,) row: ``features`` of one window."""
        if self._one is None:
            row: Array = self.features(window[None])[0]
            return row
        if window.shape != (self.spec.window, self.spec.n_pairs):
            raise ValueError(f"a window of shape {window.shape} does not match "
                             f"({self.spec.window}, {self.spec.n_pairs})")
        return self._one(np.asarray(window, dtype=np.float32))

    def stream(self) -> FeatureStream:
        return FeatureStream(self)

    def apply_baseline(self, F: Array, t: npt.NDArray[np.float64], base: npt.NDArray[np.float64],
                       given: npt.NDArray[np.float64] | None = None, t0: float | None = None
                       ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
        """Make the baseline columns of rows ``F`` (times ``t``, one run, in order) relative, in
        place. ``base``: the run's ``min (f - leak t)`` before these rows (inf at its start).
        ``given``: (rows, columns) baselines to use instead of the running one. ``t0``: the run's
        first frame (an anchored baseline counts rows up to ``baseline_s`` after it, and the
        run's first row). Returns the running state after the rows, the baselines used and
        which rows counted to them."""
        spec, cols = self.spec, self._cols
        leak = spec.baseline_leak
        raw = F[:, cols].astype(np.float64)
        lt = leak * t[:, None]
        counts = np.ones(len(t), bool)
        if spec.baseline_s:
            counts = t - (t[0] if t0 is None else t0) <= spec.baseline_s
            if len(t) and np.isinf(base).all():
                counts[0] = True  # the first row always sets it
        vals = np.where(counts[:, None], raw - lt, np.inf)
        running = np.minimum.accumulate(np.concatenate([base[None, :], vals]), axis=0)[1:]
        used = running + lt if given is None else np.asarray(given, np.float64).reshape(raw.shape)
        F[:, cols] = (spec.baseline_scale * (raw - used)).astype(np.float32)
        return (running[-1] if len(running) else base), used, counts

    def windows(
        self,
        X: Array,
        t: npt.NDArray[np.float64],
        segment: npt.NDArray[np.int64] | None = None,
    ) -> tuple[Array, npt.NDArray[np.intp]]:
        """The (m, window, n_pairs) window ending at every frame that has a full one; their indices.

        A window never spans a gap (more than ``gap_factor`` frame periods) or two segments.
        """
        n, w = len(X), self.spec.window
        if X.ndim != 2 or X.shape[1] != self.spec.n_pairs:
            raise ValueError(f"frames of shape {X.shape} do not match (n, {self.spec.n_pairs})")
        if len(t) != n or (segment is not None and len(segment) != n):
            n_seg = "" if segment is None else f", {len(segment)} segments"
            raise ValueError(f"{n} frames but {len(t)} times{n_seg}")
        empty = np.zeros((0, w, self.spec.n_pairs), np.float32), np.zeros(0, np.intp)
        if n == 0:
            return empty
        seg = np.zeros(n, np.int64) if segment is None else segment
        brk = np.ones(n, bool)
        brk[1:] = (np.diff(t) > self.spec.gap_factor / self.spec.rate_hz) | (np.diff(seg) != 0)
        run_start = np.maximum.accumulate(np.where(brk, np.arange(n), 0))
        keep = np.nonzero(np.arange(n) - run_start >= w - 1)[0]
        if len(keep) == 0:
            return empty
        idx = keep[:, None] + np.arange(-w + 1, 1)[None, :]
        return np.asarray(X, dtype=np.float32)[idx], keep

    def transform(
        self,
        X: Array,
        t: npt.NDArray[np.float64],
        segment: npt.NDArray[np.int64] | None = None,
        baseline: npt.NDArray[np.float64] | None = None,
    ) -> tuple[Array, npt.NDArray[np.intp]]:
        """Features of every frame that has a full window; also the indices of those frames.

        With a baseline in the spec, each segment's baselines run from its first row, as a
        stream's do from its start; ``baseline`` (n frames, baseline columns) gives them instead.
        """
        windows, keep = self.windows(X, t, segment)
        if len(keep) == 0:
            return np.zeros((0, self.n_features), np.float32), keep
        F = self.features(windows)
        if len(self._cols):
            seg = np.zeros(len(X), np.int64) if segment is None else segment
            tt = np.asarray(t, np.float64)
            sk, tk = seg[keep], tt[keep]
            # each segment's first frame: where its run starts
            first = np.maximum.accumulate(np.where(np.r_[True, np.diff(seg) != 0], np.arange(len(seg)), 0))
            cuts = np.r_[0, np.nonzero(np.diff(sk))[0] + 1, len(keep)]
            start = np.full(len(self._cols), np.inf)
            for lo, hi in itertools.pairwise(cuts.tolist()):
                part = F[lo:hi]
                self.apply_baseline(part, tk[lo:hi], start.copy(),
                                    None if baseline is None else np.asarray(baseline)[keep[lo:hi]],
                                    t0=float(tt[first[keep[lo]]]))
                F[lo:hi] = part
        return F, keep

    def raw_transform(
        self,
        X: Array,
        t: npt.NDArray[np.float64],
        segment: npt.NDArray[np.int64] | None = None,
    ) -> tuple[Array, npt.NDArray[np.intp]]:
        """``transform`` before any baseline: the columns a baseline is taken of, as they are."""
        windows, keep = self.windows(X, t, segment)
        if len(keep) == 0:
            return np.zeros((0, self.n_features), np.float32), keep
        return self.features(windows), keep
