"""A line format as a separate package: one pair's range a line, as comma-separated values.

    source:
      serial:
        port: /dev/uwb-listener
        format: {name: csv, unit: cm}

A line is ``a,b,distance`` (``2,3,155`` with ``unit: cm``; ``2,3,1.55`` in metres): two node
ids and the distance between them, as a listener of your own firmware might print it. Other
columns after the third are ignored (an RSSI, a quality figure). A header line (``a,b,m``) and
anything else that is not a sample is counted by reason and skipped, never raised: ``empty``,
``header``, ``malformed``, ``not_a_number``, ``self_pair``, ``out_of_range``.

docs/formats.md walks through this file: it is the worked example of a format plugin.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from uwbposed.sources.base import LineFormat, LineFormatConfig
from uwbposed.types import NODE_ID_MAX, RangeSample

__all__ = ["CsvConfig", "CsvRanges"]

UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}


class CsvConfig(LineFormatConfig):
    delimiter: Literal[",", ";", "\t", " "] = Field(",", description="what separates the columns")
    unit: Literal["m", "cm", "mm"] = Field("m", description="the distance column's unit")
    min_m: float = Field(0.05, ge=0.0, description="distances below this are bogus (m)")
    max_m: float = Field(20.0, gt=0.0, le=1000.0, description="distances above this are bogus (m)")

    @model_validator(mode="after")
    def _range_order(self) -> CsvConfig:
        if self.min_m >= self.max_m:
            raise ValueError(f"min_m ({self.min_m:g}) must be below max_m ({self.max_m:g})")
        return self


class CsvRanges(LineFormat):
    Config = CsvConfig
    config: CsvConfig

    def __init__(self, config: LineFormatConfig | None = None) -> None:
        super().__init__(config)
        self._scale = UNITS[self.config.unit]

    def _parse(self, t: float, text: str) -> RangeSample | str:
        text = text.strip()
        if not text:
            return "empty"
        cols = text.split(self.config.delimiter) if self.config.delimiter != " " else text.split()
        if len(cols) < 3:
            return "malformed"
        a, b, d = (c.strip() for c in cols[:3])
        if not (a.isdigit() and b.isdigit()):
            return "header" if a.isalpha() else "malformed"
        if len(a) > 9 or len(b) > 9 or int(a) > NODE_ID_MAX or int(b) > NODE_ID_MAX:
            return "malformed"
        try:
            metres = float(d) * self._scale
        except ValueError:
            return "not_a_number"
        ia, ib = int(a), int(b)
        if ia == ib:
            return "self_pair"
        if not self.config.min_m <= metres <= self.config.max_m:  # nan and inf fail too
            return "out_of_range"
        return RangeSample(t, min(ia, ib), max(ia, ib), metres)
