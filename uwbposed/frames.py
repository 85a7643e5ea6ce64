"""Frame assembly: range samples in, fixed-rate vectors over a chosen pair set out.

The one assembler used for training, evaluation, replay and the live daemon, so a model never
sees features built another way than the ones it was trained on.

Time is the samples' own: frames fall on the grid ``k / rate_hz`` of sample time (absolute, so
the same samples always give the same frames), and a frame at tick ``T`` holds, for every pair,
the latest sample with ``t <= T``. A frame is emitted only when every pair has a value no older
than ``stale_s``; otherwise it is counted as incomplete.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from uwbposed.types import Frame, RangeSample, SampleBlock, pairs_of

DEFAULT_RATE_HZ = 15.0
DEFAULT_STALE_S = 0.3
# A gap in the samples longer than this is skipped in one step instead of tick by tick.
_MAX_TICKS_PER_GAP = 10_000
_EXACT = 2.0**52  # push_block: tick numbers below this are exact in a float64


@dataclass
class FrameStats:
    frames: int = 0
    incomplete: int = 0
    ignored_samples: int = 0


@dataclass
class FrameAssembler:
    nodes: tuple[int, ...]
    rate_hz: float = DEFAULT_RATE_HZ
    stale_s: float = DEFAULT_STALE_S
    stats: FrameStats = field(default_factory=FrameStats)

    def __post_init__(self) -> None:
        if len(set(self.nodes)) < 2:
            raise ValueError("a frame needs at least two distinct nodes")
        if self.rate_hz <= 0 or self.stale_s <= 0:
            raise ValueError("rate_hz and stale_s must be positive")
        self.nodes = tuple(sorted(set(self.nodes)))
        self.pairs = pairs_of(self.nodes)
        self._index = {p: i for i, p in enumerate(self.pairs)}
        self._nodes_array = np.array(self.nodes, dtype=np.int64)
        self._pair_table = np.full((len(self.nodes), len(self.nodes)), -1, dtype=np.intp)  # by node positions
        for i, (a, b) in enumerate(self.pairs):
            self._pair_table[self.nodes.index(a), self.nodes.index(b)] = i
        # The same by node ids, while they are small (they are: TIERS firmware numbers its nodes).
        side = self.nodes[-1] + 1 if self.nodes[0] >= 0 and self.nodes[-1] < 256 else 0
        self._pair_by_ids = np.full((side, side), -1, dtype=np.intp)
        if side:
            for i, (a, b) in enumerate(self.pairs):
                self._pair_by_ids[a, b] = i
        self._period = 1.0 / self.rate_hz
        n = len(self.pairs)
        self._values = np.zeros(n, dtype=np.float32)
        # A list, not an array: one item read and written per sample is 3x cheaper on a list.
        self._times = [-math.inf] * n
        self._next_k: int | None = None  # index of the next tick on the grid

    @property
    def next_tick(self) -> float:
        """The time of the next frame not yet emitted (inf before the first sample)."""
        return math.inf if self._next_k is None else self._next_k / self.rate_hz

    def reset(self) -> None:
        """Forget all values (a new recording or a reconnected source)."""
        self._values[:] = 0.0
        self._times = [-math.inf] * len(self.pairs)
        self._next_k = None

    def last_samples(self) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float64]]:
        """Copies of every pair's latest distance and its sample time (-inf: none yet), in
        ``pairs`` order: what a live view shows, including pairs gone stale between frames."""
        return self._values.copy(), np.array(self._times, dtype=np.float64)

    def push(self, sample: RangeSample) -> list[Frame]:
        """Add one sample; return the frames whose ticks fall before it (usually 0 or 1)."""
        return self.push_all((sample,))

    def advance(self, t: float) -> list[Frame]:
        """No sample before ``t`` is still to come (a live source read up to ``t``): return the
        frames whose ticks fall before ``t``, without waiting for a later sample to show them."""
        out: list[Frame] = []
        if self._next_k is not None and t * self.rate_hz > self._next_k:
            self._ticks_until(t, out)
        return out

    def push_all(self, samples: Sequence[RangeSample]) -> list[Frame]:
        """Add samples in order; return the frames whose ticks fall before each (a chunk of a
        replay or a paced read in one loop, no call per sample)."""
        out: list[Frame] = []
        index, times, values = self._index.get, self._times, self._values
        rate, ignored = self.rate_hz, 0
        for t, a, b, metres in samples:
            idx = index((a, b))
            if idx is None:
                ignored += 1
                continue
            if self._next_k is None:
                self._next_k = math.floor(t * rate) + 1
            elif t * rate > self._next_k:  # a tick before t is due (ceil(x) - 1 >= k  <=>  x > k)
                self._ticks_until(t, out)
            if t >= times[idx]:  # an older sample never replaces a newer one
                values[idx] = metres
                times[idx] = t
        self.stats.ignored_samples += ignored
        return out

    def push_block(self, block: SampleBlock) -> list[Frame]:
        """push_all(block.samples()): the same frames, stats and state, by whole-array operations
        when the block's times are in order (a replay's always are), else by push_all itself.

        In order, the rules of push_all come out as columns. Sample i closes the ticks from the
        next one (the grid start, or the tick after the last closed) up to ceil(t_i * rate) - 1,
        after _MAX_TICKS_PER_GAP leading ones of a long gap are skipped, each tick's frame made of
        the state before sample i: every pair's latest sample among the earlier ones of the block
        that were not older than the pair's time at the block's start (t >= times[idx]), or that
        time and value. Ticks, their oldest-pair test and the float32 values are computed as
        push_all computes them, so frames are bit for bit the same."""
        n_pairs = len(self.pairs)
        pair = self._pair_of(block.a, block.b)
        known = pair >= 0
        if known.all():
            t, metres = block.t, block.metres.astype(np.float32)
        else:
            t, pair, metres = block.t[known], pair[known], block.metres[known].astype(np.float32)
        if not len(t):
            self.stats.ignored_samples += len(block.t)
            return []
        x = t * self.rate_hz
        start = self._next_k if self._next_k is not None else math.floor(x[0]) + 1  # the grid starts
        if not (np.all(t[1:] >= t[:-1]) and x[0] > -_EXACT and x[-1] < _EXACT and abs(start) < _EXACT):
            return self.push_all(block.samples())
        self.stats.ignored_samples += len(block.t) - len(t)
        # Ticks: sample i closes [first[i], ceil[i] - 1] (none if ceil[i] <= first[i]).
        ceil = np.ceil(x).astype(np.int64)
        first = np.maximum.accumulate(np.concatenate(([start], ceil[:-1])))
        closers = np.flatnonzero(ceil > first)
        count = ceil[closers] - first[closers]
        skip = np.maximum(count - 1 - _MAX_TICKS_PER_GAP, 0)
        count -= skip
        self.stats.incomplete += int(skip.sum())
        which = np.repeat(np.arange(len(closers)), count)  # the closing sample of each tick (its row)
        k = np.arange(len(which)) + np.repeat(first[closers] + skip - np.cumsum(count) + count, count)
        # State before each sample: every pair's latest accepted sample (its index), -1 for none.
        times_before = np.array(self._times)
        accepted = np.flatnonzero(t >= times_before[pair])
        latest = np.full((len(t) + 1, n_pairs), -1, dtype=np.int32 if len(t) < 2**31 else np.intp)
        latest[accepted + 1, pair[accepted]] = accepted
        np.maximum.accumulate(latest, axis=0, out=latest)
        before = latest[closers]
        times = np.where(before >= 0, t[before], times_before)
        values = np.where(before >= 0, metres[before], self._values)
        tick = k * self._period
        complete = tick - times.min(axis=1)[which] <= self.stale_s
        rows = values[which[complete]]
        frames = list(map(tuple.__new__, itertools.repeat(Frame), zip(tick[complete].tolist(), rows, strict=True)))
        self.stats.frames += len(frames)
        self.stats.incomplete += len(tick) - len(frames)
        # The state after the block.
        end = latest[-1]
        changed = np.flatnonzero(end >= 0)
        self._values[changed] = metres[end[changed]]
        for i, last in zip(changed.tolist(), t[end[changed]].tolist(), strict=True):
            self._times[i] = last
        self._next_k = max(int(first[-1]), int(ceil[-1]))
        return frames

    def _pair_of(self, a: npt.NDArray[np.int64], b: npt.NDArray[np.int64]) -> npt.NDArray[np.intp]:
        """Each (a, b)'s index in ``pairs``, -1 for a pair not there."""
        side = len(self._pair_by_ids)
        if len(a) and side and min(a.min(), b.min()) >= 0 and max(a.max(), b.max()) < side:
            return self._pair_by_ids[a, b]
        nodes = self._nodes_array
        ia = np.minimum(np.searchsorted(nodes, a), len(nodes) - 1)
        ib = np.minimum(np.searchsorted(nodes, b), len(nodes) - 1)
        pair = self._pair_table[ia, ib]
        pair[(nodes[ia] != a) | (nodes[ib] != b)] = -1
        return pair

    def push_many(self, samples: Iterable[RangeSample]) -> Iterator[Frame]:
        for s in samples:
            yield from self.push(s)

    def _ticks_until(self, t: float, out: list[Frame]) -> None:
        assert self._next_k is not None
        k = self._next_k
        last_k = math.ceil(t * self.rate_hz) - 1  # the last tick strictly before t
        if last_k < k:
            return
        if last_k - k > _MAX_TICKS_PER_GAP:
            # A long silence: every tick in it is incomplete; count them without looping.
            skipped = last_k - k - _MAX_TICKS_PER_GAP
            self.stats.incomplete += skipped
            k += skipped
        oldest_ok = min(self._times)
        while k <= last_k:
            tick = k * self._period
            if tick - oldest_ok <= self.stale_s:
                out.append(Frame(tick, self._values.copy()))
                self.stats.frames += 1
            else:
                self.stats.incomplete += 1
            k += 1
        self._next_k = k


def assemble(
    samples: Iterable[RangeSample],
    nodes: tuple[int, ...],
    rate_hz: float = DEFAULT_RATE_HZ,
    stale_s: float = DEFAULT_STALE_S,
) -> list[Frame]:
    """All frames of one sample stream (one recording)."""
    return list(FrameAssembler(nodes, rate_hz, stale_s).push_many(samples))
