"""The TIERS ToF listener's line format (University of Turku, dynamic-uwb-firmware).

One line per node pair after its reversed exchange::

    responder;sender;d_sr;d_rs;tdoa_sr;tdoa_rs      e.g.  3;2;1.55;1.55;0.00;0.00

two node ids, two one-way SS-TWR distances in metres, two TDoA differences. Everything else on
the port (start banner, ``RESET …`` lines, node 1's own output: its ``-`` while it waits for its
start byte, ``S`` when released, its cycle counter; cut lines, garbage bytes) is counted by
reason and skipped.

The sample is the mean of the two one-way distances, each within ``min_m``…``max_m`` (one alone
if only one is). But the firmware sends each one as centimetres in two bytes, ``(int)(d*100) %
256`` and ``(int)(d*100 / 256)``, so a small negative SS-TWR result (nodes very close) wraps:
−0.20 m arrives as 2.36 m, a plausible value. Its mean with the other direction's 0.10 m would be
a bogus 1.23 m, so two one-way distances more than ``max_one_way_diff_m`` apart are not
averaged: the line is skipped as ``one_way_mismatch`` (which of the two is right cannot be told
from the line alone, and the pair's previous sample holds meanwhile).
"""

from __future__ import annotations

import itertools
import re
from collections import Counter
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt
from pydantic import Field, model_validator

from uwbposed.sources.base import LineFormat, LineFormatConfig
from uwbposed.types import Line, LineBlock, RangeSample, SampleBlock, byte_rows

# Two integer ids, two decimal distances (signed: a negative SS-TWR result is a bad value, not
# a bad line), then two more fields. Matching first keeps exceptions off the common path.
_RANGE = re.compile(r"\s*(\d{1,9});(\d{1,9});(-?\d{1,6}(?:\.\d*)?);(-?\d{1,6}(?:\.\d*)?);[^;]*;[^;]*\s*")


# Distinct lines remembered (about 200 bytes each); the memo starts over when full. On a simulated
# 10-minute log 95 % of lines are hits at this size.
MEMO_LINES = 16384


class TiersConfig(LineFormatConfig):
    min_m: float = Field(0.05, ge=0.0, description="distances below this are bogus (m)")
    max_m: float = Field(20.0, gt=0.0, description="distances above this are bogus (m)")
    max_one_way_diff_m: float = Field(
        1.0, gt=0.0, description="a pair's two one-way distances further apart than this are not averaged (m)")

    @model_validator(mode="after")
    def _range_order(self) -> TiersConfig:
        if self.min_m >= self.max_m:
            raise ValueError(f"min_m ({self.min_m:g}) must be below max_m ({self.max_m:g})")
        return self


class TiersFormat(LineFormat):
    Config = TiersConfig
    config: TiersConfig

    def __init__(self, config: LineFormatConfig | None = None) -> None:
        super().__init__(config)
        self._min = self.config.min_m
        self._max = self.config.max_m
        self._max_diff = self.config.max_one_way_diff_m
        # Text -> (a, b, metres) or the reason it is skipped. Distances come in whole cm and a
        # body holds still, so the same lines recur: most lines are parsed by one dict lookup.
        self._memo: dict[str, tuple[int, int, float] | str] = {}
        # parse_block's memo: text -> a code; by code, the answer as columns: the reason's number
        # in _reasons (-1: a sample), the sample's a, b and metres. Grown as needed.
        self._codes: dict[str, int] = {}
        self._reasons: list[str] = []
        self._reason = np.empty(0, dtype=np.intp)
        self._a = np.empty(0, dtype=np.int64)
        self._b = np.empty(0, dtype=np.int64)
        self._metres = np.empty(0, dtype=np.float64)
        self._shapes: dict[bytes, _Shape | None] = {}  # _raw_columns' layouts, by their template

    def parse(self, t: float, text: str) -> RangeSample | None:
        """:meth:`LineFormat.parse` (same counts, same answers), through the memo of parse_many."""
        samples = self.parse_many((tuple.__new__(Line, (t, text)),))
        return samples[0] if samples else None

    def parse_many(self, lines: Sequence[Line]) -> list[RangeSample]:
        """The chunk's samples, the memo in front of the regex: the hot path of a paced read, one
        loop, no call per line, the counters added once. Samples are built
        with tuple.__new__ (RangeSample's own __new__ is a Python-level function)."""
        memo, learn, skipped = self._memo, self._learn, self.skipped
        get, new = memo.get, tuple.__new__
        out: list[RangeSample] = []
        append = out.append
        for t, text in lines:
            hit = get(text)
            if hit is None:
                hit = learn(text)
            if hit.__class__ is str:
                skipped[hit] += 1
            else:
                append(new(RangeSample, (t, *hit)))
        self.lines += len(lines)
        self.samples += len(out)
        return out

    def parse_block(self, block: LineBlock) -> SampleBlock:
        """parse_many's samples and counts, as columns. A raw block (ASCII bytes, as the .uwblog
        reader gives them) is read by columns where its lines have the usual shape, no object
        per line (_parse_raw); a block of texts through a memo of codes: one dict lookup a line
        in C (map), then whole-array operations; new lines parsed all at once (_learn_block)."""
        if block.raw is not None:
            return self._parse_raw(block.t, *block.raw)
        codes = self._codes_of(block.texts)
        reason = self._reason[codes]
        is_sample = reason < 0
        skips = reason[~is_sample]
        if len(skips):
            for r, count in Counter(skips.tolist()).items():  # in the order they come (the Counter's order)
                self.skipped[self._reasons[r]] += count
        kept = codes[is_sample]
        self.lines += len(codes)
        self.samples += len(kept)
        return SampleBlock(block.t[is_sample], self._a[kept], self._b[kept], self._metres[kept])

    def _parse_raw(self, t: _Floats, data: bytes, starts: npt.NDArray[np.intp],
                   ends: npt.NDArray[np.intp]) -> SampleBlock:
        """parse_block of a raw block: the lines of a usual shape by columns (_raw_columns), then
        _parse_text's tests on whole arrays (_judge); the others through parse_many's memo one
        by one if they are few, else through the memo of codes. Then the samples and the skip
        reasons back in the lines' order."""
        n = len(starts)
        at, ca, cb, d1, d2, rest = _raw_columns(data, starts, ends, self._shapes)
        if len(self._shapes) > 256:
            self._shapes.clear()
        creason, ca, cb, cmetres = self._judge(ca, cb, d1, d2)
        skip_at = skip_reason = np.empty(0, dtype=np.intp)  # the lines skipped, and why (_reasons)
        if creason is not None:  # some are skipped
            is_sample = creason < 0
            skip_at, skip_reason = at[~is_sample], creason[~is_sample]
            at, ca, cb, cmetres = at[is_sample], ca[is_sample], cb[is_sample], cmetres[is_sample]
        if len(rest) > _FEW_OTHERS:  # many: the memo of codes, as for a block of texts
            text = data.decode("ascii")  # (ASCII: a character a byte, the same offsets)
            codes = self._codes_of(list(map(text.__getitem__, map(slice, starts[rest].tolist(), ends[rest].tolist()))))
            reason = self._reason[codes]
            is_sample = reason < 0
            skip_at = np.concatenate((skip_at, rest[~is_sample]))
            skip_reason = np.concatenate((skip_reason, reason[~is_sample]))
            kept = codes[is_sample]
            at = np.concatenate((at, rest[is_sample]))
            ca, cb = np.concatenate((ca, self._a[kept])), np.concatenate((cb, self._b[kept]))
            cmetres = np.concatenate((cmetres, self._metres[kept]))
        elif len(rest):  # a few: one by one, through parse_many's memo
            memo, learn, number = self._memo, self._learn, self._reason_number
            rest_at: list[int] = []
            found: list[tuple[int, int, float]] = []
            rest_skip_at: list[int] = []
            rest_skips: list[int] = []
            for i, j, k in zip(starts[rest].tolist(), ends[rest].tolist(), rest.tolist(), strict=True):
                text = data[i:j].decode("ascii")
                hit = memo.get(text)
                if hit is None:
                    hit = learn(text)
                if isinstance(hit, str):
                    rest_skip_at.append(k)
                    rest_skips.append(number(hit))
                else:
                    rest_at.append(k)
                    found.append(hit)
            if rest_skip_at:
                skip_at = np.concatenate((skip_at, rest_skip_at))
                skip_reason = np.concatenate((skip_reason, rest_skips))
            if found:
                sa, sb, sm = zip(*found, strict=True)
                at = np.concatenate((at, rest_at))
                ca, cb = np.concatenate((ca, sa)).astype(np.int64), np.concatenate((cb, sb)).astype(np.int64)
                cmetres = np.concatenate((cmetres, sm)).astype(np.float64)
        if len(skip_at):
            order = np.argsort(skip_at, kind="stable")
            for r, count in Counter(skip_reason[order].tolist()).items():  # in the order they come
                self.skipped[self._reasons[r]] += count
        if np.any(at[1:] < at[:-1]):  # back in the lines' order
            order = np.argsort(at, kind="stable")
            at, ca, cb, cmetres = at[order], ca[order], cb[order], cmetres[order]
        self.lines += n
        self.samples += len(at)
        # Every line a sample (at is 0..n-1): the block's own times, no copy.
        return SampleBlock(t if len(at) == n else t[at], ca, cb, cmetres)

    def _codes_of(self, texts: list[str]) -> npt.NDArray[np.intp]:
        """The memo's code of each text (new ones learnt)."""
        codes_of = self._codes
        if len(codes_of) >= MEMO_LINES:
            codes_of.clear()  # here only, so that a block's codes stay valid (it may go past, by a block)
        codes = np.fromiter(map(codes_of.get, texts, itertools.repeat(-1)), dtype=np.intp, count=len(texts))
        missing = np.flatnonzero(codes < 0)
        if len(missing):
            new = [texts[i] for i in missing.tolist()]
            self._learn_block(list(dict.fromkeys(new)))
            codes[missing] = list(map(codes_of.__getitem__, new))
        return codes

    def _judge(self, a: _Ints, b: _Ints, d1: _Floats, d2: _Floats) -> tuple[npt.NDArray[np.intp] | None, _Ints, _Ints,
                                                                            _Floats]:
        """_parse_text's tests (self pair, range, the two one-way distances' agreement, the mean
        of the two, a < b) on whole arrays, for lines that match the regex with these four
        numbers: the reason's number (-1: a sample; None: all are samples), a, b and metres."""
        lo, hi = self._min, self._max
        metres = (d1 + d2) * 0.5
        apart = np.abs(d1 - d2) > self._max_diff
        if not len(a) or (lo <= min(d1.min(), d2.min()) and max(d1.max(), d2.max()) <= hi
                          and not np.any(a == b) and not apart.any()):
            return None, np.minimum(a, b), np.maximum(a, b), metres
        ok1 = (lo <= d1) & (d1 <= hi)
        ok2 = (lo <= d2) & (d2 <= hi)
        number = self._reason_number
        reason = np.where(a == b, number("self_pair"),
                          np.where(~(ok1 | ok2), number("out_of_range"),
                                   np.where(apart, number("one_way_mismatch"), -1)))
        metres = np.where(ok1 & ok2, metres, np.where(ok1, d1, d2))
        return reason.astype(np.intp, copy=False), np.minimum(a, b), np.maximum(a, b), metres

    def _learn_block(self, texts: list[str]) -> None:
        """Give each of these texts (new, distinct) the next code, with _parse_text's answer in
        the columns: _parse_text's tests (self pair, range, the mean of the two, a < b) on whole
        arrays, over the four numbers the regex would capture, found by _usual_shape or else by
        the regex itself (map); _why_not for a text that does not match, as in _parse_text."""
        start = len(self._codes)
        stop = start + len(texts)
        if stop > len(self._reason):
            size = max(4096, 2 * stop)
            self._reason, self._a = np.resize(self._reason, size), np.resize(self._a, size)
            self._b, self._metres = np.resize(self._b, size), np.resize(self._metres, size)
        self._codes.update(zip(texts, range(start, stop), strict=True))
        at, a, b, d1, d2 = _usual_shape(texts)
        rest = np.ones(len(texts), dtype=bool)
        rest[at] = False
        others = np.flatnonzero(rest).tolist()
        found = list(map(_RANGE.fullmatch, [texts[i] for i in others]))
        number = self._reason_number
        for i, m in zip(others, found, strict=True):
            if m is None:
                self._reason[start + i] = number(_why_not(texts[i]))
        matched = [i for i, m in zip(others, found, strict=True) if m is not None]
        if matched:
            sa, sb, s1, s2 = zip(*(m.groups() for m in found if m is not None), strict=True)
            at = np.concatenate((at, matched))
            a = np.concatenate((a, list(map(int, sa)))).astype(np.int64)
            b = np.concatenate((b, list(map(int, sb)))).astype(np.int64)
            d1 = np.concatenate((d1, list(map(float, s1))))
            d2 = np.concatenate((d2, list(map(float, s2))))
        at += start
        reason, self._a[at], self._b[at], self._metres[at] = self._judge(a, b, d1, d2)
        self._reason[at] = -1 if reason is None else reason

    def _reason_number(self, reason: str) -> int:
        if reason not in self._reasons:
            self._reasons.append(reason)
        return self._reasons.index(reason)

    def _learn(self, text: str) -> tuple[int, int, float] | str:
        if len(self._memo) >= MEMO_LINES:
            self._memo.clear()
        hit = self._memo[text] = self._parse_text(text)
        return hit

    def _parse(self, t: float, text: str) -> RangeSample | str:
        found = self._parse_text(text)
        return found if isinstance(found, str) else RangeSample(t, *found)

    def _parse_text(self, text: str) -> tuple[int, int, float] | str:
        m = _RANGE.fullmatch(text)
        if m is None:
            return _why_not(text)
        sa, sb, s1, s2 = m.groups()
        a, b = int(sa), int(sb)
        if a == b:
            return "self_pair"
        lo, hi = self._min, self._max
        d1, d2 = float(s1), float(s2)
        ok1 = lo <= d1 <= hi
        ok2 = lo <= d2 <= hi
        if not (ok1 or ok2):
            return "out_of_range"
        if abs(d1 - d2) > self._max_diff:
            return "one_way_mismatch"  # one of them wrapped round (see the module docstring) or is bogus
        if ok1 and ok2:
            d = (d1 + d2) * 0.5
        elif ok1:
            d = d1
        else:
            d = d2
        return (b, a, d) if a > b else (a, b, d)


_Ints = npt.NDArray[np.int64]
_Floats = npt.NDArray[np.float64]
_DIGIT, _SEMI, _DOT = ord("0"), ord(";"), ord(".")


class _Shape(NamedTuple):
    """The columns of one usual line's layout (its digits as '0'), for lines of its length: a
    line fits if each byte minus ``lo`` is at most ``span`` (a digit where it has a digit, its
    '.' and first five ';' where it has them, anything but a ';' elsewhere: uint8 arithmetic
    wraps round), ``lo`` and ``span`` one line's worth; the digits of the four
    numbers are in columns ``digits``, their integers ``(line[digits] - '0') @ scale`` (float32
    when no number has more than 7 digits: below 2**24, exact too), and ``tens`` the
    10**decimals of the two distances."""

    width: int
    lo: npt.NDArray[np.uint8]
    span: npt.NDArray[np.uint8]
    digits: npt.NDArray[np.intp]
    scale: _Floats  # (len(digits), 4)
    scale32: npt.NDArray[np.float32] | None  # the same, if small enough
    tens: tuple[float, float]


def _shape_of(layout: str) -> _Shape | None:
    """The _Shape of lines laid out as ``layout`` (a line with its ASCII digits made '0'), if it
    is the usual ``0;0;0.00;0.00;…;…`` (ASCII digits, no sign, no space, at most 15 digits in a
    distance: N < 10**15); else None. A line that fits it matches the regex, with its four
    groups the digits in the same columns; each distance is N / 10**decimals with N its digits'
    integer, exact (N < 2**53, and every partial sum of digit * 10**k an integer below N, in any
    order), so the one rounding of the division is float()'s."""
    semis = [i for i, c in enumerate(layout) if c == ";"]
    if not (layout.isascii() and len(semis) == 5 and _RANGE.fullmatch(layout) and layout[0].isdigit()
            and "-" not in layout[: semis[3]] and semis[2] - semis[1] <= 16 and semis[3] - semis[2] <= 16):
        return None
    template = np.frombuffer(layout.encode("ascii"), dtype=np.uint8)
    column = np.arange(len(layout))
    head = column <= semis[3]  # the four numbers and the four ';' after them
    is_digit = head & (template == _DIGIT)
    literal = (head & ~is_digit) | (column == semis[4])  # its '.' and ';'
    lo = np.where(is_digit, _DIGIT, np.where(literal, template, _SEMI + 1)).astype(np.uint8)
    span = np.where(is_digit, 9, np.where(literal, 0, 254)).astype(np.uint8)
    digits = np.flatnonzero(is_digit)
    scale = np.zeros((len(digits), 4), dtype=np.float64)
    tens = [1.0, 1.0]
    for j, (start, stop) in enumerate(zip([0, *(s + 1 for s in semis[:3])], semis[:4], strict=True)):
        mine = np.flatnonzero((start <= digits) & (digits < stop))
        scale[mine, j] = [float(10**k) for k in range(len(mine) - 1, -1, -1)]
        dot = layout.find(".", start, stop)
        if j >= 2 and dot >= 0:
            tens[j - 2] = float(10 ** (stop - dot - 1))
    small = scale.max() < 1e7  # every number below 10**7 < 2**24
    return _Shape(len(layout), lo, span, digits, scale, scale.astype(np.float32) if small else None,
                  (tens[0], tens[1]))


def _bad_rows(bad: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_] | None:
    """Which rows of a (rows, width) matrix have a True: None if none has (one pass over the
    whole matrix for the usual answer, not one reduction a row)."""
    flat = bad.reshape(-1)
    if not flat.any():
        return None
    rows = np.zeros(len(bad), dtype=bool)
    rows[np.flatnonzero(flat) // bad.shape[1]] = True
    return rows


def _fit(shape: _Shape, m: npt.NDArray[np.uint8]) -> tuple[npt.NDArray[np.bool_] | None, _Ints, _Ints, _Floats,
                                                            _Floats]:
    """Which rows of ``m`` (lines of the shape's width as bytes, C-contiguous) do not fit the
    shape (None: they all fit), and the four numbers of those that do, as int() and float() give
    them."""
    bad = _bad_rows(np.subtract(m, shape.lo) > shape.span)  # (lo and span one line's, broadcast)
    fits = m[:, shape.digits] if bad is None else m[:, shape.digits][~bad]
    ones = fits - np.uint8(_DIGIT)
    numbers: npt.NDArray[np.floating[Any]] = (
        ones.astype(np.float32) @ shape.scale32 if shape.scale32 is not None else ones.astype(np.float64) @ shape.scale
    )
    a, b = numbers[:, 0].astype(np.int64), numbers[:, 1].astype(np.int64)
    # (A float32 integer is exact in a float64: one rounding, the division's.)
    d1 = np.divide(numbers[:, 2], shape.tens[0], dtype=np.float64)
    d2 = np.divide(numbers[:, 3], shape.tens[1], dtype=np.float64)
    return bad, a, b, d1, d2


_LAYOUT = bytes.maketrans(b"0123456789", b"0000000000")
_MIN_ROWS = 8  # fewer lines of a length than this: the memo is cheaper than the columns
_FEW_OTHERS = 64  # a raw block's other lines up to this many go one by one, more through the codes
_MAX_LAYOUTS = 16  # tried in a block's lines of one length (ids and distances of several widths)


def _raw_columns(data: bytes, starts: npt.NDArray[np.intp], ends: npt.NDArray[np.intp],
                 shapes: dict[bytes, _Shape | None]) -> tuple[npt.NDArray[np.intp], _Ints, _Ints, _Floats, _Floats,
                                                               npt.NDArray[np.intp]]:
    """The lines of a raw block (ASCII ``data[starts[i]:ends[i]]``) that have a usual shape, by
    columns: their positions, and the four numbers the regex would capture in them; and the
    positions of the others. Lines are grouped by length, each group taken out of the bytes as a
    (lines, length) matrix at once; in a group, the first line not yet placed gives a layout
    (``shapes`` remembers each layout's _Shape), and the lines that fit it are read; up to
    _MAX_LAYOUTS layouts are tried while _MIN_ROWS lines are left, the lines left over are the
    others."""
    lengths = ends - starts
    clipped = np.minimum(lengths, 256)  # (256: too long to be usual)
    counts = np.bincount(clipped, minlength=257)
    big = counts >= _MIN_ROWS
    big[:9] = big[256] = False  # (at least "0;0;0;0;;")
    widths = np.flatnonzero(big).tolist()
    placed: list[tuple[npt.NDArray[np.intp], _Ints, _Ints, _Floats, _Floats]] = []
    others: list[npt.NDArray[np.intp]] = []
    if len(widths) == 1 and counts[widths[0]] == len(lengths):
        groups = [(widths[0], np.arange(len(lengths)))]
    else:
        is_big = big[clipped]
        others.append(np.flatnonzero(~is_big))
        groups = [(width, np.flatnonzero(lengths == width) if len(widths) > 1 else np.flatnonzero(is_big))
                  for width in widths]
    for width, rows in groups:
        m = byte_rows(data, starts[rows] if len(rows) < len(starts) else starts, width)
        for _ in range(_MAX_LAYOUTS):
            layout = m[0].tobytes().translate(_LAYOUT)
            if layout not in shapes:
                shapes[layout] = _shape_of(layout.decode("ascii"))
            shape = shapes[layout]
            if shape is None:  # nor is any line of the same layout
                layouts = np.where(m - np.uint8(_DIGIT) <= 9, np.uint8(_DIGIT), m)
                bad = _bad_rows(layouts != np.frombuffer(layout, dtype=np.uint8))
                others.append(rows if bad is None else rows[~bad])
            else:
                bad, a, b, d1, d2 = _fit(shape, m)
                placed.append((rows if bad is None else rows[~bad], a, b, d1, d2))
            if bad is None:
                rows = rows[:0]
                break
            rows, m = rows[bad], m[bad]
            if len(rows) < _MIN_ROWS:
                break
        others.append(rows)
    empty = np.empty(0, dtype=np.intp)
    rest = np.concatenate(others) if others else empty  # (in any order: each line is on its own)
    if not placed:
        return empty, empty.astype(np.int64), empty.astype(np.int64), empty.astype(np.float64), \
            empty.astype(np.float64), rest
    if len(placed) == 1:
        return (*placed[0], rest)
    at, a, b, d1, d2 = (np.concatenate(column) for column in zip(*placed, strict=True))
    return at, a, b, d1, d2, rest


def _usual_shape(texts: list[str]) -> tuple[npt.NDArray[np.intp], _Ints, _Ints, _Floats, _Floats]:
    """The lines of the most common length that have the shape of its first one, when that one
    is the usual ``3;2;1.55;1.56;…;…`` (see _shape_of): their positions in ``texts``, and the
    four numbers the regex would capture in them, as int() and float() give them. Lines of any
    other shape: not here (the regex)."""
    empty = np.empty(0, dtype=np.intp)
    none = (empty, empty.astype(np.int64), empty.astype(np.int64), empty.astype(np.float64), empty.astype(np.float64))
    if len(texts) < 16:
        return none
    lengths = np.fromiter(map(len, texts), dtype=np.intp, count=len(texts))
    width = int(np.bincount(lengths).argmax())
    rows = np.flatnonzero(lengths == width)
    same = [texts[i] for i in rows.tolist()]
    joined = "".join(same)
    if not joined.isascii():
        return none
    m = np.frombuffer(joined.encode("ascii"), dtype=np.uint8).reshape(len(same), width)
    shape = _shape_of(m[0].tobytes().translate(_LAYOUT).decode("ascii"))
    if shape is None:
        return none
    bad, a, b, d1, d2 = _fit(shape, m)
    return rows if bad is None else rows[~bad], a, b, d1, d2


def _why_not(text: str) -> str:
    s = text.strip()
    if not s:
        return "empty"
    if s.lstrip("-") in ("", "S") or (s.isascii() and s.isdigit()):
        # Node 1's own output (its port, or one shared with the listener): '-' every 100 ms while
        # it waits for its start byte (no newline, so they run together), 'S' when it gets one,
        # and its cycle counter at the end of every cycle.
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

