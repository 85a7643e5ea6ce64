"""The replay's hot path keeps its behaviour exactly while it is made fast.

Each optimised stage is checked against a plain reference implementation kept here: the TIERS
line parser, the .uwblog record reader and the frame assembler, on generated input (hypothesis)
and on a simulated log. Where the two differ on purpose, the reference states the rule: a .uwblog
time such as '²' (a digit to str.isdigit, not to float) or one in other scripts' digits is a bad
record, and which records are damaged by their time is decided by their neighbours
(reference_times), not by the one record before alone.
"""

from __future__ import annotations

import io
import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uwbposed.frames import FrameAssembler
from uwbposed.sources import tiers
from uwbposed.sources.tiers import TiersConfig, TiersFormat
from uwbposed.types import Frame, Line, RangeSample, pairs_of
from uwbposed.uwblog import Uwblog, open_uwblog

# -- the references ----------------------------------------------------------------------------

_RANGE = re.compile(r"\s*(\d{1,9});(\d{1,9});(-?\d{1,6}(?:\.\d*)?);(-?\d{1,6}(?:\.\d*)?);[^;]*;[^;]*\s*")


def reference_parse(text: str, lo: float = 0.05, hi: float = 20.0, diff: float = 1.0) -> RangeSample | str:
    m = _RANGE.fullmatch(text)
    if m is None:
        return reference_why_not(text)
    a, b = int(m[1]), int(m[2])
    if a == b:
        return "self_pair"
    d1, d2 = float(m[3]), float(m[4])
    ok1 = lo <= d1 <= hi
    ok2 = lo <= d2 <= hi
    if not (ok1 or ok2):
        return "out_of_range"
    if abs(d1 - d2) > diff:
        return "one_way_mismatch"
    if ok1 and ok2:
        d = (d1 + d2) * 0.5
    elif ok1:
        d = d1
    else:
        d = d2
    if a > b:
        a, b = b, a
    return RangeSample(1.0, a, b, d)


def reference_why_not(text: str) -> str:
    s = text.strip()
    if not s:
        return "empty"
    if re.fullmatch(r"-*S?|[0-9]+", s):  # node 1: '-' while it waits, 'S' released, its cycle counter
        return "waiting"
    if s.startswith("NODE_ID"):
        return "banner"
    if s.startswith("RESET"):
        return "reset"
    if "Ranging" in s or "Listener" in s:
        return "banner"
    fields = s.split(";")
    if len(fields) == 6:
        if any(f.strip().lower() in ("nan", "-nan", "inf", "-inf") for f in fields[2:4]):
            return "not_a_number"
        return "malformed"
    return "cut_line" if 1 < len(fields) < 6 else "garbage"


def reference_records(text: str) -> tuple[list[Line], int]:
    out, bad = [], 0
    for raw in io.StringIO(text, newline="\n"):
        if raw.startswith("#"):
            continue
        line = raw.rstrip("\r\n")
        tab = line.find("\t")
        ts = line[:tab] if tab > 0 else ""
        # isdigit() here let '²' through to float(), which raised; and a time is ASCII digits only.
        if tab < 0 or not (ts.isascii() and ts.replace(".", "", 1).isdigit()):
            bad += 1
            continue
        out.append(Line(float(ts), line[tab + 1 :]))
    kept = reference_times(out)
    return kept, bad + len(out) - len(kept)


def reference_times(records: list[Line]) -> list[Line]:
    """The records kept by their times, the rule written out on a whole list: a record is kept
    if it is in order after the last one kept (not before it, at most 3600 s after it; the first
    one not past 1e11) and one of the next two records does not contradict it (fall between the
    last one kept and it; with none kept yet, be anywhere but within 3600 s after it)."""
    kept: list[Line] = []
    for i, r in enumerate(records):
        last = kept[-1].t if kept else None
        if not (r.t <= 1e11 if last is None else last <= r.t <= last + 3600.0):
            continue
        later = [x.t for x in records[i + 1 : i + 3]]
        fits = [r.t <= x <= r.t + 3600.0 if last is None else not last <= x < r.t for x in later]
        if not later or any(fits):
            kept.append(r)
    return kept


class ReferenceAssembler:
    def __init__(self, nodes: tuple[int, ...], rate_hz: float = 15.0, stale_s: float = 0.3) -> None:
        self.pairs = pairs_of(nodes)
        self.rate_hz, self.stale_s = rate_hz, stale_s
        self._index = {p: i for i, p in enumerate(self.pairs)}
        self._period = 1.0 / rate_hz
        self._values = np.zeros(len(self.pairs), dtype=np.float32)
        self._times = np.full(len(self.pairs), -math.inf)
        self._next_k: int | None = None
        self.frames = self.incomplete = self.ignored = 0

    def push(self, sample: RangeSample) -> list[Frame]:
        idx = self._index.get((sample.a, sample.b))
        if idx is None:
            self.ignored += 1
            return []
        out: list[Frame] = []
        t = sample.t
        if self._next_k is None:
            self._next_k = math.floor(t * self.rate_hz) + 1
        else:
            k = self._next_k
            last_k = math.ceil(t * self.rate_hz) - 1
            if last_k >= k:
                if last_k - k > 10_000:
                    skipped = last_k - k - 10_000
                    self.incomplete += skipped
                    k += skipped
                oldest_ok = self._times.min()
                while k <= last_k:
                    tick = k * self._period
                    if tick - oldest_ok <= self.stale_s:
                        out.append(Frame(tick, self._values.copy()))
                        self.frames += 1
                    else:
                        self.incomplete += 1
                    k += 1
                self._next_k = k
        if t >= self._times[idx]:  # on purpose: an older sample never replaces a newer one
            self._values[idx] = sample.metres
            self._times[idx] = t
        return out


# -- generated input -----------------------------------------------------------------------------

_num = st.one_of(
    st.floats(-5, 30, allow_nan=False).map(lambda d: f"{d:.2f}"),
    st.sampled_from(["1.", ".5", "-0.00", "0.05", "20.00", "20.01", "nan", "-inf", "1234567.1", "٣.٥", "1e2", ""]),
    st.text("0123456789.-", max_size=9),
)
_id = st.one_of(st.integers(0, 12).map(str), st.sampled_from(["", "01", "1234567890", "٣", " 3", "x"]))
_ws = st.sampled_from(["", " ", "\t", "\u2003", "\r", "  "])
_range_line = st.builds(
    lambda w1, a, b, d1, d2, f5, f6, w2: f"{w1}{a};{b};{d1};{d2};{f5};{f6}{w2}",
    _ws, _id, _id, _num, _num, st.text(max_size=4).filter(lambda s: ";" not in s),
    st.text(max_size=4).filter(lambda s: ";" not in s), _ws,
)
_other = st.one_of(
    st.text(max_size=40),
    st.sampled_from(["-", "---", "RESET 3 2, ori 3 des 2 pos 7", "Singled Sided Two Way Ranging Listener Example",
                     "3;2;1.", "\\xff\\xfe", "3;2;1.55;1.55;0.00", "3;2;1.55;1.55;0.00;0.00;9", "---S", "S", "-S-",
                     "S-", "17", "٣", "NODE_ID 1", "3;2;2.36;0.10;0.00;0.00"]),
)


@settings(max_examples=600, deadline=None)
@given(st.one_of(_range_line, _other), st.sampled_from([(0.05, 20.0, 1.0), (0.0, 1.5, 0.05)]))
def test_parser_matches_the_reference(text: str, limits: tuple[float, float, float]) -> None:
    lo, hi, diff = limits
    fmt = TiersFormat(TiersConfig(min_m=lo, max_m=hi, max_one_way_diff_m=diff))
    got = fmt.parse(1.0, text)
    want = reference_parse(text, lo, hi, diff)
    if isinstance(want, str):
        assert got is None and dict(fmt.skipped) == {want: 1}
    else:
        assert got == want and fmt.samples == 1


@settings(max_examples=100, deadline=None)
@given(st.lists(st.one_of(_range_line, _other), max_size=30))
def test_parser_memo_gives_the_same_answers_again(texts: list[str]) -> None:
    fmt = TiersFormat()
    for t, text in enumerate(texts * 3):  # every text comes back: the memo answers the repeats
        want = reference_parse(text)
        got = fmt.parse(float(t), text)
        assert got == (want._replace(t=float(t)) if isinstance(want, RangeSample) else None)
    assert fmt.lines == 3 * len(texts)
    assert fmt.samples + sum(fmt.skipped.values()) == fmt.lines


@settings(max_examples=100, deadline=None)
@given(st.lists(st.one_of(_range_line, _other), max_size=30), st.integers(1, 7))
def test_parse_many_gives_parse_s_samples_and_counts(texts: list[str], cut: int) -> None:
    """The chunk parser (replay, paced reads) against parse() line by line, repeats included
    (memo hits), over chunks of several sizes."""
    lines = [Line(float(t), text) for t, text in enumerate(texts * 2)]
    one, many = TiersFormat(), TiersFormat()
    want = [s for t, text in lines if (s := one.parse(t, text)) is not None]
    got = [s for i in range(0, len(lines), cut) for s in many.parse_many(lines[i : i + cut])]
    assert got == want and all(type(s) is RangeSample for s in got)
    assert (many.lines, many.samples, many.skipped) == (one.lines, one.samples, one.skipped)


def test_parser_memo_starts_over_when_full(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(tiers, "MEMO_LINES", 4)
    fmt = TiersFormat()
    texts = [f"3;2;1.{i:02d};1.{i:02d};0.00;0.00" for i in range(10)] + ["RESET 1 2", "3;2;"]
    for text in texts * 2:
        assert len(fmt._memo) <= 4
        want = reference_parse(text)
        assert fmt.parse(1.0, text) == (want if isinstance(want, RangeSample) else None)
    assert dict(fmt.skipped) == {"reset": 2, "cut_line": 2}


_record = st.one_of(
    st.builds(lambda t, txt, end: f"{t:.6f}\t{txt}{end}", st.floats(0, 2e9, allow_nan=False),
              st.text(max_size=20).filter(lambda s: "\n" not in s), st.sampled_from(["", "\r"])),
    st.sampled_from(["# note", "#", "", "\t3;2", "12\t", "1.2.3\tx", "-1.0\tx", "1e9\tx", "٣.٥\tx", "12.5 x",
                     "\r", ".5\tx", "5.\tx", "²\tx", "1²\t3;2"]),
    st.text(max_size=20).filter(lambda s: "\n" not in s),
)


@settings(max_examples=300, deadline=None)
@given(st.lists(_record, max_size=12), st.booleans())
def test_uwblog_records_match_the_reference(records: list[str], final_newline: bool) -> None:
    text = "\n".join(records) + ("\n" if final_newline and records else "")
    log = Uwblog(Path("<memory>"))
    got = list(log._records(io.StringIO(text, newline="\n")))
    want, bad = reference_records(text)
    assert got == want
    assert log.bad_records == bad


_NODES = (2, 3, 4, 5, 6)
_pair = st.sampled_from([*pairs_of(_NODES), (1, 2), (1, 6)])
_step = st.one_of(st.floats(0, 0.05), st.floats(0, 0.4), st.sampled_from([0.0, 1 / 15, 2.0, 800.0, -0.01, -1.0]))


@settings(max_examples=300, deadline=None)
@given(st.floats(1.7e9, 1.8e9), st.lists(st.tuples(_step, _pair, st.floats(0, 10)), max_size=80))
def test_assembler_matches_the_reference(t0: float, steps: list[tuple[float, tuple[int, int], float]]) -> None:
    new, ref = FrameAssembler(_NODES), ReferenceAssembler(_NODES)
    t = t0
    for dt, (a, b), d in steps:
        t += dt
        s = RangeSample(t, a, b, d)
        _same_frames(new.push(s), ref.push(s))
    assert (new.stats.frames, new.stats.incomplete, new.stats.ignored_samples) == (
        ref.frames, ref.incomplete, ref.ignored)
    values, times = new.last_samples()
    assert values.dtype == np.float32 and np.array_equal(values, ref._values)
    assert times.dtype == np.float64 and np.array_equal(times, ref._times)


@settings(max_examples=200, deadline=None)
@given(st.floats(1.7e9, 1.8e9), st.lists(st.tuples(_step, _pair, st.floats(0, 10)), max_size=60), _step)
def test_advance_emits_at_once_what_the_next_sample_would(
    t0: float, steps: list[tuple[float, tuple[int, int], float]], last: float
) -> None:
    """A live source that has read everything up to t may close the frames before t without
    waiting for a line after them: the same frames (and counts) as that next line would give."""
    early, late = FrameAssembler(_NODES), FrameAssembler(_NODES)
    t = t0
    got: list[Frame] = []
    want: list[Frame] = []
    for dt, (a, b), d in steps:
        t += dt
        s = RangeSample(t, a, b, d)
        got += early.push(s)
        want += late.push(s)
    t_end = t + abs(last)
    got += early.advance(t_end)
    want += late.push(RangeSample(t_end, *_NODES[:2], 1.0))
    _same_frames(got, want)
    assert (early.stats.frames, early.stats.incomplete) == (late.stats.frames, late.stats.incomplete)
    assert early.advance(t_end) == []  # nothing twice


def _same_frames(got: list[Frame], want: list[Frame]) -> None:
    assert [f.t for f in got] == [f.t for f in want]
    for g, w in zip(got, want, strict=True):
        assert g.values.dtype == w.values.dtype and np.array_equal(g.values, w.values)


def test_a_simulated_log_goes_through_every_stage_as_before(demo_log: Path) -> None:
    text = demo_log.read_text(encoding="utf-8")
    want_lines, want_bad = reference_records(text.split("\n", 1)[1])
    log = open_uwblog(demo_log)
    lines = list(log.lines())
    assert lines == [ln for ln in want_lines] and log.bad_records == want_bad
    fmt = TiersFormat()
    new, ref = FrameAssembler(_NODES), ReferenceAssembler(_NODES)
    n_frames = 0
    for ln in lines:
        s = fmt.parse(ln.t, ln.text)
        want = reference_parse(ln.text)
        assert (s if s is not None else None) == (want._replace(t=ln.t) if isinstance(want, RangeSample) else None)
        if s is not None:
            got_frames = new.push(s)
            _same_frames(got_frames, ref.push(s))
            n_frames += len(got_frames)
    assert n_frames > 500


async def test_flat_out_replay_chunks_every_line_in_order(demo_log: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from uwbposed import replay

    monkeypatch.setattr(replay, "REPLAY_CHUNK_LINES", 100)
    chunks = [c async for c in replay.replay_lines(demo_log, 0.0)]
    assert [ln for c in chunks for ln in c] == list(open_uwblog(demo_log).lines())
    assert all(len(c) == 100 for c in chunks[:-1]) and 0 < len(chunks[-1]) <= 100


@settings(max_examples=200, deadline=None)
@given(st.floats(1.7e9, 1.8e9), st.lists(st.tuples(_step, _pair, st.floats(0, 10)), max_size=80), st.integers(1, 9))
def test_push_all_gives_push_s_frames(t0: float, steps: list[tuple[float, tuple[int, int], float]], cut: int) -> None:
    samples, t = [], t0
    for dt, (a, b), d in steps:
        t += dt
        samples.append(RangeSample(t, a, b, d))
    one, many = FrameAssembler(_NODES), FrameAssembler(_NODES)
    want = [f for s in samples for f in one.push(s)]
    got = [f for i in range(0, len(samples), cut) for f in many.push_all(samples[i : i + cut])]
    _same_frames(got, want)
    assert many.stats == one.stats
    assert np.array_equal(many.last_samples()[1], one.last_samples()[1])
