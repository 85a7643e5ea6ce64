"""Range sources: a line format turns received lines into range samples.

A source plugin is registered in the entry-point group ``uwbposed.sources`` and names a class
that implements :class:`LineFormat`. The transports (live serial port, .uwblog replay) are the
core's; a plugin only knows its line format.
"""

from __future__ import annotations

import itertools
from abc import ABC, abstractmethod
from collections import Counter
from collections.abc import Sequence
from typing import ClassVar

from pydantic import BaseModel, ConfigDict

from uwbposed.types import Line, LineBlock, RangeSample, SampleBlock


class LineFormatConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class LineFormat(ABC):
    """Parses one line at a time. Never raises on bad input: it counts it and returns None."""

    Config: ClassVar[type[LineFormatConfig]] = LineFormatConfig

    def __init__(self, config: LineFormatConfig | None = None) -> None:
        self.config = config if config is not None else self.Config()
        self.lines = 0
        self.samples = 0
        self.skipped: Counter[str] = Counter()

    def parse(self, t: float, text: str) -> RangeSample | None:
        self.lines += 1
        result = self._parse(t, text)
        if isinstance(result, str):
            self.skipped[result] += 1
            return None
        self.samples += 1
        return result

    def parse_many(self, lines: Sequence[Line]) -> list[RangeSample]:
        """The samples of a chunk of lines, in order (bad ones counted and left out): ``parse``
        line by line; a format may do it faster, with the same answers and counts."""
        parse = self.parse
        return [s for t, text in lines if (s := parse(t, text)) is not None]

    def parse_block(self, block: LineBlock) -> SampleBlock:
        """parse_many over a block of lines as columns (a flat-out replay), with its samples as
        columns: the same samples, the same counts. A format may do it faster."""
        lines = list(map(tuple.__new__, itertools.repeat(Line), zip(block.t.tolist(), block.texts, strict=True)))
        return SampleBlock.of(self.parse_many(lines))

    @abstractmethod
    def _parse(self, t: float, text: str) -> RangeSample | str:
        """Return a sample, or the reason (a short snake_case word) why the line is skipped."""

    def stats(self) -> dict[str, object]:
        return {"lines": self.lines, "samples": self.samples, "skipped": dict(self.skipped)}
