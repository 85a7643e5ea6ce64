"""The TIERS ToF listener's line format (University of Turku, dynamic-uwb-firmware).

One line per node pair after its reversed exchange::

    responder;sender;d_sr;d_rs;tdoa_sr;tdoa_rs      e.g.  3;2;1.55;1.55;0.00;0.00

two node ids, two one-way SS-TWR distances in metres, two TDoA differences. Everything else on
the port (start banner, ``RESET …`` lines, node 1's ``-`` while it waits for its start byte,
cut lines, garbage bytes) is counted by reason and skipped.
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from pydantic import Field

from uwbposed.sources.base import LineFormat, LineFormatConfig
from uwbposed.types import Line, LineBlock, RangeSample, SampleBlock

# Two integer ids, two decimal distances (signed: a negative SS-TWR result is a bad value, not
# a bad line), then two more fields. Matching first keeps exceptions off the common path.
_RANGE = re.compile(r"\s*(\d{1,9});(\d{1,9});(-?\d{1,6}(?:\.\d*)?);(-?\d{1,6}(?:\.\d*)?);[^;]*;[^;]*\s*")


# Distinct lines remembered (about 200 bytes each); the memo starts over when full. On a simulated
# 10-minute log 95 % of lines are hits at this size.
MEMO_LINES = 16384


class TiersConfig(LineFormatConfig):
    min_m: float = Field(0.05, ge=0.0, description="distances below this are bogus (m)")
    max_m: float = Field(20.0, gt=0.0, description="distances above this are bogus (m)")


class TiersFormat(LineFormat):
    Config = TiersConfig
    config: TiersConfig

    def __init__(self, config: LineFormatConfig | None = None) -> None:
        super().__init__(config)
        self._min = self.config.min_m
        self._max = self.config.max_m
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
        """parse_many's samples and counts, as columns, through a memo of codes: one dict lookup
        a line in C (map), then whole-array operations; new lines parsed all at once (_learn_block)."""
        texts, codes_of = block.texts, self._codes
        if len(codes_of) >= MEMO_LINES:
            codes_of.clear()  # here only, so that a block's codes stay valid (it may go past, by a block)
        codes = np.fromiter(map(codes_of.get, texts, itertools.repeat(-1)), dtype=np.intp, count=len(texts))
        missing = np.flatnonzero(codes < 0)
        if len(missing):
            new = [texts[i] for i in missing.tolist()]
            self._learn_block(list(dict.fromkeys(new)))
            codes[missing] = list(map(codes_of.__getitem__, new))
        reason = self._reason[codes]
        is_sample = reason < 0
        skips = reason[~is_sample]
        if len(skips):
            counts = np.bincount(skips)
            found, first = np.unique(skips, return_index=True)
            for r in found[np.argsort(first)].tolist():  # in the order they come (the Counter's order)
                self.skipped[self._reasons[r]] += int(counts[r])
        kept = codes[is_sample]
        self.lines += len(texts)
        self.samples += len(kept)
        return SampleBlock(block.t[is_sample], self._a[kept], self._b[kept], self._metres[kept])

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
        lo, hi = self._min, self._max
        ok1 = (lo <= d1) & (d1 <= hi)
        ok2 = (lo <= d2) & (d2 <= hi)
        at += start
        self._reason[at] = np.where(a == b, number("self_pair"), np.where(ok1 | ok2, -1, number("out_of_range")))
        self._a[at], self._b[at] = np.minimum(a, b), np.maximum(a, b)
        self._metres[at] = np.where(ok1 & ok2, (d1 + d2) * 0.5, np.where(ok1, d1, d2))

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
        if ok1 and ok2:
            d = (d1 + d2) * 0.5
        elif ok1:
            d = d1
        elif ok2:
            d = d2
        else:
            return "out_of_range"
        return (b, a, d) if a > b else (a, b, d)


_Ints = npt.NDArray[np.int64]
_Floats = npt.NDArray[np.float64]
_DIGIT, _SEMI, _DOT = ord("0"), ord(";"), ord(".")


def _usual_shape(texts: list[str]) -> tuple[npt.NDArray[np.intp], _Ints, _Ints, _Floats, _Floats]:
    """The lines of the most common length that have the shape of its first one, when that one
    is the usual ``3;2;1.55;1.56;…;…`` (ASCII digits, no sign, no space): their positions in
    ``texts``, and the four numbers the regex would capture in them, as int() and float() give
    them. A line of that shape (digits where it has digits, its '.' and the first four ';' where
    it has them, no other ';' but the fifth) matches the regex with the same four groups; each
    distance is N / 10**decimals with N its digits' integer, exact (N < 2**53), so the one
    rounding of the division is float()'s. Lines of any other shape: not here (the regex)."""
    empty = np.empty(0, dtype=np.intp)
    none = (empty, empty.astype(np.int64), empty.astype(np.int64), empty.astype(np.float64), empty.astype(np.float64))
    if len(texts) < 16:
        return none
    lengths = np.fromiter(map(len, texts), dtype=np.intp, count=len(texts))
    width = int(np.bincount(lengths).argmax())
    rows = np.flatnonzero(lengths == width)
    same = [texts[i] for i in rows.tolist()]
    joined = "".join(same)
    first = same[0]
    semis = [i for i, c in enumerate(first) if c == ";"]
    if not (joined.isascii() and len(semis) == 5 and _RANGE.fullmatch(first) and first[0].isdigit()
            and "-" not in first[: semis[3]] and semis[2] - semis[1] <= 16 and semis[3] - semis[2] <= 16):
        return none  # (at most 15 digits in a distance: N < 10**15)
    m = np.frombuffer(joined.encode("ascii"), dtype=np.uint8).reshape(len(same), width)
    template = m[0]
    digits = m - np.uint8(_DIGIT)  # anything but a digit wraps round to > 9
    column = np.arange(width)
    head = column <= semis[3]  # the four numbers and the four ';' after them
    is_digit = head & (digits[0] <= 9)
    literal = (head & ~is_digit) | (column == semis[4])  # its '.' and ';' where it has them
    ok = np.all(np.where(is_digit, digits <= 9, np.where(literal, m == template, m != _SEMI)), axis=1)
    digits, rows = digits[ok], rows[ok]

    def number(lo: int, hi: int) -> tuple[_Floats, int]:
        """The digits in [lo, hi) as an integer (float64, exact), and how many follow the '.'."""
        cols = [c for c in range(lo, hi) if is_digit[c]]
        dot = first.find(".", lo, hi)
        scale = np.array([float(10**k) for k in range(len(cols) - 1, -1, -1)])
        return digits[:, cols].astype(np.float64) @ scale, 0 if dot < 0 else hi - dot - 1

    (a, _), (b, _) = number(0, semis[0]), number(semis[0] + 1, semis[1])
    (n1, e1), (n2, e2) = number(semis[1] + 1, semis[2]), number(semis[2] + 1, semis[3])
    return rows, a.astype(np.int64), b.astype(np.int64), n1 / float(10**e1), n2 / float(10**e2)


def _why_not(text: str) -> str:
    s = text.strip()
    if not s:
        return "empty"
    if set(s) <= {"-"}:
        return "waiting"  # node 1 prints '-' every 100 ms until it gets its start byte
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

