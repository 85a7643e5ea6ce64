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
        # The memo. Distances come in whole cm and a body holds still, so the same lines recur:
        # most lines are parsed by one dict lookup. Text -> a code; code -> (a, b, metres) or the
        # reason the line is skipped, as a list (parse_many) and as columns (parse_block).
        self._memo: dict[str, int] = {}
        self._hits: list[tuple[int, int, float] | str] = []
        self._reason_number: dict[str, int] = {}
        self._reasons: list[str] = []  # by number
        self._columns = 0  # codes below this are in the columns
        self._reason = np.empty(0, dtype=np.intp)  # code -> reason number, -1 for a sample
        self._a = np.empty(0, dtype=np.int64)
        self._b = np.empty(0, dtype=np.int64)
        self._metres = np.empty(0, dtype=np.float64)

    def parse(self, t: float, text: str) -> RangeSample | None:
        """:meth:`LineFormat.parse` (same counts, same answers), through the memo of parse_many."""
        samples = self.parse_many((tuple.__new__(Line, (t, text)),))
        return samples[0] if samples else None

    def parse_many(self, lines: Sequence[Line]) -> list[RangeSample]:
        """The chunk's samples, the memo in front of the regex: the hot path of a paced read, one
        loop, no call per line, the counters added once. Samples are built with tuple.__new__
        (RangeSample's own __new__ is a Python-level function)."""
        get, hits, learn, skipped = self._memo.get, self._hits, self._learn, self.skipped
        new = tuple.__new__
        out: list[RangeSample] = []
        append = out.append
        for t, text in lines:
            code = get(text)
            hit = hits[learn(text) if code is None else code]
            if hit.__class__ is str:
                skipped[hit] += 1
            else:
                append(new(RangeSample, (t, *hit)))
        self.lines += len(lines)
        self.samples += len(out)
        return out

    def parse_block(self, block: LineBlock) -> SampleBlock:
        """parse_many's samples and counts, as columns, by the memo's codes: one dict lookup a
        line in C (map), then whole-array operations; the regex only for lines not seen yet."""
        texts, memo = block.texts, self._memo
        if len(memo) >= MEMO_LINES:
            self._forget()  # here only: the codes below must stay valid for the whole block
        codes = np.fromiter(map(memo.get, texts, itertools.repeat(-1)), dtype=np.intp, count=len(texts))
        missing = np.flatnonzero(codes < 0)
        if len(missing):
            new = [texts[i] for i in missing.tolist()]
            for text in set(new):
                self._add(text)
            codes[missing] = list(map(memo.__getitem__, new))
        self._update_columns()  # these, and any parse_many learnt since the last block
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

    def _learn(self, text: str) -> int:
        if len(self._memo) >= MEMO_LINES:
            self._forget()
        return self._add(text)

    def _add(self, text: str) -> int:
        """Parse a line not in the memo, and give it the next code."""
        code = self._memo[text] = len(self._hits)
        self._hits.append(self._parse_text(text))
        return code

    def _forget(self) -> None:
        """Start the memo over (in place: parse_many holds on to the list)."""
        self._memo.clear()
        self._hits.clear()
        self._columns = 0

    def _update_columns(self) -> None:
        """Write the codes added since the last call into the memo's columns."""
        start, stop = self._columns, len(self._hits)
        if start == stop:
            return
        if stop > len(self._reason):
            size = max(1024, 2 * stop)
            self._reason = np.resize(self._reason, size)
            self._a = np.resize(self._a, size)
            self._b = np.resize(self._b, size)
            self._metres = np.resize(self._metres, size)
        new = self._hits[start:]
        number = self._reason_number
        self._reason[start:stop] = [number.setdefault(h, len(number)) if h.__class__ is str else -1 for h in new]
        samples = [(code, *h) for code, h in enumerate(new, start) if h.__class__ is not str]
        if samples:
            code, a, b, metres = zip(*samples, strict=True)
            self._a[list(code)], self._b[list(code)], self._metres[list(code)] = a, b, metres
        self._reasons = list(number)
        self._columns = stop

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

