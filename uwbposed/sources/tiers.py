"""The TIERS ToF listener's line format (University of Turku, dynamic-uwb-firmware).

One line per node pair after its reversed exchange::

    responder;sender;d_sr;d_rs;tdoa_sr;tdoa_rs      e.g.  3;2;1.55;1.55;0.00;0.00

two node ids, two one-way SS-TWR distances in metres, two TDoA differences. Everything else on
the port (start banner, ``RESET …`` lines, node 1's ``-`` while it waits for its start byte,
cut lines, garbage bytes) is counted by reason and skipped.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

from pydantic import Field

from uwbposed.sources.base import LineFormat, LineFormatConfig
from uwbposed.types import Line, RangeSample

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

    def parse(self, t: float, text: str) -> RangeSample | None:
        """:meth:`LineFormat.parse` (same counts, same answers), through the memo of parse_many."""
        samples = self.parse_many((tuple.__new__(Line, (t, text)),))
        return samples[0] if samples else None

    def parse_many(self, lines: Sequence[Line]) -> list[RangeSample]:
        """The chunk's samples, the memo in front of the regex: the hot path of a replay and of
        a paced read, one loop, no call per line, the counters added once. Samples are built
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

