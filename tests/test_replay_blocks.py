"""A flat-out replay's block path gives what the line path gives, bit for bit.

    lines:  Uwblog.lines() -> LineFormat.parse_many -> FrameAssembler.push_all   (live, paced replay)
    blocks: Uwblog.blocks() -> LineFormat.parse_block -> FrameAssembler.push_block   (flat-out replay)

Checked stage by stage and end to end on generated .uwblog text (good records in order, the
usual damage among them, read in reads of any size and cut into blocks of any size), against
the reader as it was, and on simulated logs through the whole Service.
"""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.test_hot_path import _other, _range_line, reference_times
from uwbposed import replay, uwblog
from uwbposed.config import parse_config
from uwbposed.devtools.simulate import SimOptions, parse_script, simulate
from uwbposed.frames import FrameAssembler
from uwbposed.model import PostureModel
from uwbposed.pipeline import Pipeline
from uwbposed.service import Service
from uwbposed.sources import tiers
from uwbposed.sources.base import LineFormat
from uwbposed.sources.tiers import TiersFormat
from uwbposed.types import Frame, Line, LineBlock, RangeSample, SampleBlock, pairs_of
from uwbposed.uwblog import MAGIC, Uwblog, open_uwblog

_NODES = (2, 3, 4, 5, 6)


def original_records(text: str) -> tuple[list[Line], int]:
    """Uwblog._records as it was before the block reader (bf8c0a5), line by line, with the
    rules changed since: a time is ASCII digits only, and which records are damaged by their
    time is test_hot_path's reference_times. (Not test_hot_path's reference_records: that one
    checks a record's shape its own way.)"""
    out, bad = [], 0
    for raw in io.StringIO(text, newline="\n"):
        ts, tab, rest = raw.partition("\t")
        if tab and ts.isascii() and ts.replace(".", "", 1).isdecimal():
            out.append(Line(float(ts), rest.rstrip("\r\n")))
        elif not raw.startswith("#"):
            bad += 1
    kept = reference_times(out)
    return kept, bad + len(out) - len(kept)

# -- generated logs --------------------------------------------------------------------------

# Text after the time: mostly TIERS lines (which recur), sometimes a tab or a CR inside.
_text = st.one_of(
    st.sampled_from(["3;2;1.55;1.55;0.00;0.00", "2;4;2.20;2.21;0.00;0.00", "5;6;0.42;0.42;0.00;0.00",
                     "6;1;1.18;1.18;0.00;0.00", "-", "RESET 3 2, ori 3 des 2 pos 7", "3;2;1."]),
    _range_line.filter(lambda s: "\n" not in s and "\r" not in s),
    _other.filter(lambda s: "\n" not in s),
    st.sampled_from(["a\tb", "x\r", "", "\\xff\\xfe"]),
)
_good = st.tuples(st.just("good"), st.one_of(st.floats(0, 0.05), st.just(0.0), st.sampled_from([1 / 15, 0.4, 2.0])),
                  _text)
_damage = st.one_of(
    st.tuples(st.just("back"), st.floats(1e-6, 10.0), _text),  # a time that goes back
    st.tuples(st.just("moved"), st.sampled_from([0.3, 3000.0, -7200.0, 3600.5, 1e9, -1e9]), _text),  # one time moved
    st.tuples(st.just("jump"), st.sampled_from([3600.0, 3600.000001, 5000.0, 800.0]), _text),  # 3600 is allowed
    st.tuples(st.just("raw"), st.just(0.0), st.sampled_from(
        ["# note", "#", "", "\t3;2", "12\t", "1.2.3\tx", "-1.0\tx", "1e9\tx", "٣.٥\tx", "12.5 x", "\r", ".5\tx",
         "5.\tx", "²\tx", "1²\t3;2", "17.0\t3;2;1.55;1.55;0.00;0.00", "garbage"])),
    st.tuples(st.just("format"), st.sampled_from(["%.3f", "%.1f", "%.0f.", "%011.6f", "%.6f\r"]), _text),
)


def _log_text(t0: float, records: list[tuple[str, object, str]], final_newline: bool) -> str:
    """A .uwblog body: good records going forward from t0, with the given damage among them."""
    out, t = [], t0
    for kind, x, text in records:
        if kind == "good":
            t += float(x)  # type: ignore[arg-type]
            out.append(f"{t:.6f}\t{text}")
        elif kind == "back":
            out.append(f"{t - float(x):.6f}\t{text}")  # type: ignore[arg-type]
        elif kind == "moved":
            out.append(f"{max(t + float(x), 0.0):.6f}\t{text}")  # type: ignore[arg-type]
        elif kind == "jump":
            t += float(x)  # type: ignore[arg-type]
            out.append(f"{t:.6f}\t{text}")
        elif kind == "raw":
            out.append(text)
        else:
            fmt = str(x)
            out.append((fmt.replace("\r", "") % t) + "\t" + text + ("\r" if fmt.endswith("\r") else ""))
    return "\n".join(out) + ("\n" if final_newline and out else "")


_t0 = st.one_of(st.floats(1.7e9, 1.8e9), st.sampled_from([0.0, 999_999_999.9, 9_999_999_999.0, 5.0, 1e17]))
_records = st.lists(st.one_of(_good, _good, _good, _good, _damage), max_size=60)


def _lines_of(blocks: list[LineBlock]) -> list[Line]:
    return [Line(t, x) for b in blocks for t, x in zip(b.t.tolist(), b.texts, strict=True)]


def _blocks_of(text: str, size: int) -> tuple[list[LineBlock], int]:
    log = Uwblog(Path("<memory>"))
    blocks = list(uwblog._rechunk(log._blocks(io.StringIO(text, newline="\n")), size))
    return blocks, log.bad_records


@settings(max_examples=400, deadline=None)
@given(_t0, _records, st.booleans(), st.integers(1, 300), st.integers(1, 9))
def test_blocks_give_the_original_records(t0: float, records: list[tuple[str, object, str]], final_newline: bool,
                                           read: int, size: int) -> None:
    """Whatever the reads' size (where they cut lines), the blocks hold the old reader's
    records and bad_records, in blocks of `size`; so does lines()."""
    text = _log_text(t0, records, final_newline)
    want, bad = original_records(text)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(uwblog, "READ_CHARS", read)
        blocks, got_bad = _blocks_of(text, size)
        lines_log = Uwblog(Path("<memory>"))
        lines = list(lines_log._records(io.StringIO(text, newline="\n")))
    assert [len(b.texts) for b in blocks] == [len(b.t) for b in blocks]
    assert all(len(b.texts) == size for b in blocks[:-1]) and all(b.texts for b in blocks)
    assert all(b.t.dtype == np.float64 for b in blocks)
    assert _lines_of(blocks) == want and got_bad == bad
    assert lines == want and lines_log.bad_records == bad
    assert all(type(ln.t) is float for ln in lines)


@pytest.mark.parametrize("body", [
    "1750000000.000000\t3;2;1.55;1.55;0.00;0.00\n1750000000.004222\tRESET 3 2\n1750000000.004222\t\n",
    "12.5\ta\tb\n",  # a second tab
    "12.5\tx\r\n",  # a CR
    "12.5\tx\n13.25\ty\n",  # times of two widths
    "1750000000.000000\tx\n1749999999.000000\ty\n",  # back
    "1750000000.000000\tx\n1750003600.000001\ty\n",  # a jump
    "1750000000.000000\tx\n# note\n",
    "٣.٥\tx\n",
    "9007199254.740993\tx\n",  # 2**53 + 1 micro-seconds
    "9007199254.740991\tx\n",
    "0.1\tx\n0.2\ty\n",
    "5.\tx\n",
    ".5\tx\n",
])
def test_each_shape_of_read_gives_the_original_records(body: str) -> None:
    """Reads the fast path takes and reads it leaves to the record-by-record loop: the same."""
    want, bad = original_records(body)
    blocks, got_bad = _blocks_of(body, 1000)
    assert _lines_of(blocks) == want
    assert got_bad == bad


def _order_after(last: float | None) -> uwblog._TimeOrder:
    """A _TimeOrder that has kept a record at ``last`` (None: none yet) and holds nothing."""
    order = uwblog._TimeOrder(Uwblog(Path("<memory>")))
    if last is not None:
        list(order.push(LineBlock(np.array([last]), ["x"])))
        list(order._decide(order._held, final=True))
    return order


def _takes_the_fast_path(text: str, last: float | None) -> bool:
    """Whether a read of whole lines is turned into columns and kept whole without a decision
    record by record (the records of the read but its last one kept)."""
    records = uwblog._fast_records(text)
    if records is None:
        return False
    order = _order_after(last)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(order, "_decide", lambda *a, **k: iter(()))
        kept = list(order.push(records))
    return sum(map(len, kept)) == len(records) - 1


def test_the_common_read_takes_the_fast_path() -> None:
    good = "".join(f"{1750000000 + i / 16:.6f}\t{i % 3};4;1.{i % 100:02d};1.55;0.00;0.00\n" for i in range(500))
    fast = uwblog._fast_records(good)
    assert fast is not None and len(fast.texts) == 500
    assert _takes_the_fast_path(good, None)
    assert _takes_the_fast_path(good, 1750000000.0 - 3600.0)
    assert not _takes_the_fast_path(good, 1750000000.0 - 3600.001)  # the first record jumps
    assert not _takes_the_fast_path(good, 1750000000.1)  # the first record goes back
    assert not _takes_the_fast_path(good.replace("1750000010.000000", "1750003000.000000"), None)  # one moved ahead
    assert uwblog._fast_records(good.replace("1.55", "1\t55", 1)) is None


def test_a_file_s_blocks_are_its_lines(demo_log: Path) -> None:
    lines = list(open_uwblog(demo_log).lines())
    log = open_uwblog(demo_log)
    blocks = list(log.blocks(2048))
    assert _lines_of(blocks) == lines
    assert len(blocks) == math.ceil(len(lines) / 2048) and log.bad_records == 0


# -- parse_block -------------------------------------------------------------------------------

_texts = st.lists(st.one_of(_range_line, _other, st.sampled_from(["3;2;1.55;1.55;0.00;0.00", "-0.00;3;1;1;0;0",
                                                                  "2;3;-0.00;-0.00;0;0", "3;2;2.36;0.10;0;0"])),
                  max_size=40)


def _same_samples(got: SampleBlock, want: SampleBlock) -> None:
    for g, w in zip(got, want, strict=True):
        assert g.dtype == w.dtype and g.shape == w.shape
        assert g.tobytes() == w.tobytes()  # bit for bit: -0.0 stays -0.0


@settings(max_examples=200, deadline=None)
@given(_texts, st.lists(st.integers(0, 12), max_size=8), st.sampled_from([tiers.MEMO_LINES, 3, 1]),
       st.sampled_from([(0.05, 20.0, 1.0), (0.0, 1.5, 0.02)]))
def test_parse_block_gives_parse_many_s_samples_and_counts(texts: list[str], cuts: list[int], memo: int,
                                                           limits: tuple[float, float, float]) -> None:
    """Over any chunks (parse_many and parse_block sharing one memo, which may start over),
    repeats included: the same samples as columns, the same counts in the same order."""
    lines = [Line(1e9 + t / 7, text) for t, text in enumerate(texts * 3)]
    lo, hi, diff = limits
    cfg = tiers.TiersConfig(min_m=lo, max_m=hi, max_one_way_diff_m=diff)
    one, blk = TiersFormat(cfg), TiersFormat(cfg)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(tiers, "MEMO_LINES", memo)
        i = 0
        for j, cut in enumerate([*cuts, len(lines)]):
            chunk = lines[i : i + cut]
            i += cut
            want = SampleBlock.of(one.parse_many(chunk))
            if j % 3 == 2:  # now and then the line path on the block path's memo
                got = SampleBlock.of(blk.parse_many(chunk))
            else:
                got = blk.parse_block(LineBlock(np.array([ln.t for ln in chunk], dtype=np.float64),
                                                [ln.text for ln in chunk]))
            _same_samples(got, want)
    assert (blk.lines, blk.samples) == (one.lines, one.samples)
    assert list(blk.skipped.items()) == list(one.skipped.items())


_TEMPLATES = ["3;2;1.55;1.55;0.00;0.00", "12;3;10.5;9.99;x;y", "1;6;1.;2.;;", "3;2;0.05;20.00;0.00;0.00",
              "4;4;1.00;1.00;0;0", "2;3;25.00;0.01;0;0", "2;3;1.555555555555555;1.5;0;0", "2;3;5;6;0;0 ",
              "123456789;3;123456.75;0.5;-1;-2", "2;3;1.5555555555555555;1.5;0;0"]


@st.composite
def _shaped_texts(draw: st.DrawFn) -> list[str]:
    """Lines of one shape with other digits, some changed in one or two places."""
    template = draw(st.sampled_from(_TEMPLATES))
    out = []
    for _ in range(draw(st.integers(16, 60))):
        chars = [str(draw(st.integers(0, 9))) if c.isdigit() else c for c in template]
        for _ in range(draw(st.sampled_from([0, 0, 0, 1, 2]))):
            chars[draw(st.integers(0, len(chars) - 1))] = draw(st.sampled_from(list("0123456789;.- a٣\t")))
        out.append("".join(chars))
    return out


@settings(max_examples=300, deadline=None)
@given(_shaped_texts(), st.sampled_from([(0.05, 20.0, 1.0), (0.0, 1.5, 0.02)]))
def test_new_lines_of_one_shape_parse_as_the_regex_parses_them(texts: list[str],
                                                               limits: tuple[float, float, float]) -> None:
    """A block's new lines learnt at once (the usual shape's columns, the regex for the rest)."""
    lines = [Line(float(i), text) for i, text in enumerate(texts)]
    lo, hi, diff = limits
    cfg = tiers.TiersConfig(min_m=lo, max_m=hi, max_one_way_diff_m=diff)
    one, blk = TiersFormat(cfg), TiersFormat(cfg)
    want = SampleBlock.of(one.parse_many(lines))
    _same_samples(blk.parse_block(LineBlock(np.arange(len(texts), dtype=np.float64), texts)), want)
    assert list(blk.skipped.items()) == list(one.skipped.items()) and blk.samples == one.samples


def test_the_usual_shape_is_found() -> None:
    texts = [f"{i % 5 + 2};{i % 3 + 1};{i % 7}.{i % 100:02d};1.55;0.00;0.00" for i in range(100)]
    texts[7] = "3;2;1.55;1.5x;0.00;0.00"
    at, a, b, d1, d2 = tiers._usual_shape(texts)
    assert len(at) == 99 and 7 not in at.tolist()
    assert (a[:3].tolist(), b[:3].tolist(), d1[:3].tolist()) == ([2, 3, 4], [1, 2, 3], [0.0, 1.01, 2.02])
    assert d2.tolist() == [1.55] * 99


class _Plain(LineFormat):
    """A plugin format with only _parse: the default parse_block."""

    def _parse(self, t: float, text: str) -> RangeSample | str:
        a, _, rest = text.partition(" ")
        return RangeSample(t - 1.0, 2, 3, float(rest)) if a == "r" else "other"


def test_a_plugin_format_s_parse_block_is_its_parse_many() -> None:
    lines = [Line(float(i), text) for i, text in enumerate(["r 1.5", "x", "r -0.0", "r 2"])]
    one, blk = _Plain(), _Plain()
    got = blk.parse_block(LineBlock(np.array([ln.t for ln in lines]), [ln.text for ln in lines]))
    want = one.parse_many(lines)
    _same_samples(got, SampleBlock.of(want))
    assert got.samples() == want and blk.stats() == one.stats()
    _same_samples(blk.parse_block(LineBlock(np.empty(0), [])), SampleBlock.of([]))


# -- push_block --------------------------------------------------------------------------------

_pair = st.sampled_from([*pairs_of(_NODES), (1, 2), (1, 6), (3, 2), (4, 4), (2, 10**12)])
_step = st.one_of(st.floats(0, 0.05), st.floats(0, 0.4),
                  st.sampled_from([0.0, 1 / 15, 2.0, 800.0, 2000.0, -0.01, -1.0]))
_metres = st.one_of(st.floats(0, 10), st.sampled_from([-0.0, 1e-45, 3.4e38, 1.0000001]))
_calls = st.sampled_from(["block", "block", "block", "all", "advance"])


@settings(max_examples=400, deadline=None)
@given(st.one_of(st.floats(1.7e9, 1.8e9), st.sampled_from([0.0, 1e15, -5.0])),
       st.lists(st.tuples(_step, _pair, _metres), max_size=120), st.lists(st.tuples(st.integers(0, 40), _calls),
                                                                          max_size=8), st.booleans())
def test_push_block_gives_push_all_s_frames_stats_and_state(
    t0: float, steps: list[tuple[float, tuple[int, int], float]], chunks: list[tuple[int, str]], in_order: bool
) -> None:
    """Any cut of the samples, each chunk pushed as a block, by push_all, or followed by a live
    advance(): the same frames, stats and state as push_all alone. Times in order or going back
    (push_block's fallback), long gaps (skipped ticks), pairs outside the nodes, -0.0 and float32
    rounding."""
    samples, t = [], t0
    for dt, (a, b), d in steps:
        t += abs(dt) if in_order else dt
        samples.append(RangeSample(t, a, b, d))
    ref, new = FrameAssembler(_NODES), FrameAssembler(_NODES)
    want: list[Frame] = []
    got: list[Frame] = []
    i = 0
    for cut, how in [*chunks, (len(samples), "block")]:
        chunk = samples[i : i + cut]
        i += cut
        want += ref.push_all(chunk)
        got += new.push_all(chunk) if how == "all" else new.push_block(SampleBlock.of(chunk))
        if how == "advance" and chunk:
            want += ref.advance(chunk[-1].t + 0.5)
            got += new.advance(chunk[-1].t + 0.5)
        assert new.stats == ref.stats and new.next_tick == ref.next_tick
    _same_frames(got, want)
    assert new._next_k == ref._next_k and type(new._next_k) is type(ref._next_k)
    values, times = new.last_samples()
    assert values.tobytes() == ref.last_samples()[0].tobytes() and np.array_equal(times, ref.last_samples()[1])
    assert all(type(x) is float for x in new._times)


def _same_frames(got: list[Frame], want: list[Frame]) -> None:
    assert [f.t for f in got] == [f.t for f in want]
    assert all(type(f.t) is float for f in got)
    for g, w in zip(got, want, strict=True):
        assert type(g) is Frame and g.values.dtype == np.float32 and g.values.shape == w.values.shape
        assert g.values.tobytes() == w.values.tobytes()


# -- end to end ---------------------------------------------------------------------------------

@settings(max_examples=200, deadline=None)
@given(_t0, _records, st.integers(1, 200), st.integers(1, 40))
def test_a_generated_log_gives_the_same_frames_and_counts_by_both_paths(
    t0: float, records: list[tuple[str, object, str]], read: int, size: int
) -> None:
    text = _log_text(1.7e9 + t0 % 1e8, records, True)
    lines, bad = original_records(text)
    fmt1, asm1 = TiersFormat(), FrameAssembler(_NODES)
    want = [f for i in range(0, len(lines), size) for f in asm1.push_all(fmt1.parse_many(lines[i : i + size]))]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(uwblog, "READ_CHARS", read)
        blocks, got_bad = _blocks_of(text, size)
    fmt2, asm2 = TiersFormat(), FrameAssembler(_NODES)
    got = [f for b in blocks for f in asm2.push_block(fmt2.parse_block(b))]
    _same_frames(got, want)
    assert got_bad == bad and asm2.stats == asm1.stats
    assert (fmt2.lines, fmt2.samples, list(fmt2.skipped.items())) == (fmt1.lines, fmt1.samples,
                                                                      list(fmt1.skipped.items()))


async def _replay(log: Path, model: Path | None, by_lines: bool, monkeypatch: pytest.MonkeyPatch) -> tuple[str, dict]:
    if by_lines:  # the block path's chunks, each through feed(): what a flat-out replay did before
        async def feed_lines(self: Pipeline, block: LineBlock) -> None:
            await self.feed([Line(t, x) for t, x in zip(block.t.tolist(), block.texts, strict=True)])

        monkeypatch.setattr(Pipeline, "feed_block", feed_lines)
    cfg = parse_config({"source": {"replay": str(log)}, "robots": [{"name": "c", "type": "console"}]})
    out = io.StringIO()
    svc = Service(cfg, jsonl=out, model=PostureModel.load(model) if model else None, use_model=model is not None)
    assert await svc.run() == 0
    monkeypatch.undo()
    return out.getvalue(), svc.counters()


@pytest.mark.parametrize("options", [SimOptions(seed=2), SimOptions(seed=5, link_drop_rate=0.4, garbage_rate=0.05)])
async def test_a_flat_out_replay_gives_the_line_path_s_output(tmp_path: Path, tiny_model: Path, options: SimOptions,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """The whole Service, frames and commands at their log times in --jsonl, and the counters."""
    log = tmp_path / "sim.uwblog"
    simulate(parse_script("standby:3,takeoff:3,up:3,left:2,land:3,standby:2"), log, options)
    for model in (tiny_model, None):
        want = await _replay(log, model, True, monkeypatch)
        got = await _replay(log, model, False, monkeypatch)
        assert got[0] == want[0] and json.dumps(got[1]) == json.dumps(want[1])
        assert sum(1 for r in map(json.loads, got[0].splitlines()) if "command" in r) > 10


async def test_replay_blocks_are_replay_lines_chunks(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The same chunks (so the same clock steps), bad records left out and counted."""
    log = tmp_path / "damaged.uwblog"
    body = "".join(f"{1750000000 + i / 16:.6f}\t3;2;1.{i % 90:02d};1.55;0.00;0.00\n" for i in range(1000))
    body = body.replace("1750000030.000000", "1750000030.0000x0").replace("1750000040.000000", "1700000040.000000")
    log.write_text(MAGIC + "\n# k: v\n" + body, encoding="utf-8")
    monkeypatch.setattr(replay, "REPLAY_CHUNK_LINES", 100)
    lines = [c async for c in replay.replay_lines(log, 0.0)]
    blocks = [c async for c in replay.replay_blocks(log)]
    assert [[Line(t, x) for t, x in zip(b.t.tolist(), b.texts, strict=True)] for b in blocks] == lines
    assert sum(map(len, lines)) == 998


# -- the boundaries, where a generated case rarely falls --------------------------------------

def _exact_jump() -> tuple[str, str]:
    """Two times as the writer prints them, the second exactly MAX_JUMP_S after the first."""
    for i in range(1000):
        a = f"{1750000000 + i * 0.000137:.6f}"
        b = f"{float(a) + 3600.0:.6f}"
        if float(b) == float(a) + 3600.0:
            return a, b
    raise AssertionError("no exact jump found")


def test_boundaries_of_the_fast_reader() -> None:
    a, b = _exact_jump()
    over = f"{float(b) + 1e-6:.6f}"
    for body in (f"{a}\tx\n{a}\ty\n{a}\tz\n", f"{a}\tx\n{b}\ty\n{b}\tz\n", f"{a}\tx\n{over}\ty\n{over}\tz\n"):
        want, bad = original_records(body)
        assert _takes_the_fast_path(body, None) == (bad == 0)
        assert _lines_of(_blocks_of(body, 9)[0]) == want
    # Across two reads: the first record of a read against the last of the one before.
    assert _takes_the_fast_path(f"{a}\tx\n{a}\ty\n", float(a))  # the same time again
    assert _takes_the_fast_path(f"{b}\tx\n{b}\ty\n", float(a))  # exactly MAX_JUMP_S on
    assert not _takes_the_fast_path(f"{over}\tx\n{over}\ty\n", float(a))


def test_boundaries_of_push_block() -> None:
    nodes, stale = (2, 3), 0.25  # a tick minus it is exact: the test below can sit on the boundary
    # A sample at the same time as the pair's last one, in the next block: it replaces it.
    for push in ("block", "all"):
        asm = FrameAssembler(nodes, stale_s=stale)
        asm.push_block(SampleBlock.of([RangeSample(100.0, 2, 3, 1.0)]))
        if push == "block":
            asm.push_block(SampleBlock.of([RangeSample(100.0, 2, 3, 2.0)]))
        else:
            asm.push_all([RangeSample(100.0, 2, 3, 2.0)])
        frames = asm.push_block(SampleBlock.of([RangeSample(100.2, 2, 3, 3.0)]))
        assert [f.values.tolist() for f in frames] == [[2.0], [2.0]]  # ticks 100.067 and 100.133
    # A tick exactly stale_s after the oldest value is complete; one just over it is not.
    tick = 1500 * (1 / 15)
    oldest = tick - stale
    assert tick - oldest == stale and tick - np.nextafter(oldest, -math.inf) > stale
    for t_old, n_frames in ((oldest, 1), (float(np.nextafter(oldest, -math.inf)), 0)):
        samples = [RangeSample(t_old, 2, 3, 1.0), RangeSample(tick + 0.01, 2, 3, 1.0)]
        ref, new = FrameAssembler(nodes, stale_s=stale), FrameAssembler(nodes, stale_s=stale)
        want, got = ref.push_all(samples), new.push_block(SampleBlock.of(samples))
        _same_frames(got, want)
        assert len([f for f in got if f.t == tick]) == n_frames and new.stats == ref.stats
