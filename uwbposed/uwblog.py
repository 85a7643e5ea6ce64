"""The ``.uwblog`` recording format.

::

    # uwbposed-log 1
    # label: up
    # wearer: alice
    1712659891.945345<TAB>3;2;1.55;1.55;0.00;0.00
    ...

The first line names the format and its version. Then optional ``# key: value`` header lines.
Then one line per serial line received: the unix receive time in seconds with six decimals, a
tab, and the line as received without CR/LF, decoded as UTF-8 with ``errors='backslashreplace'``.
A reader skips (and counts) lines that do not have this shape, so a truncated or damaged file
loses only its damaged lines.
"""

from __future__ import annotations

import io
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

from uwbposed.types import Line

MAGIC = "# uwbposed-log 1"
MAX_JUMP_S = 3600.0  # a record this far ahead of the one before is damaged, not a pause


class UwblogError(ValueError):
    """The file is not a .uwblog at all (its first line is not the magic line)."""


def decode_line(raw: bytes) -> str:
    """A serial line as bytes, CR/LF stripped, as it goes into a .uwblog."""
    return raw.rstrip(b"\r\n").decode("utf-8", errors="backslashreplace")


class UwblogWriter:
    def __init__(self, path: str | Path, header: dict[str, str] | None = None) -> None:
        self.path = Path(path)
        self._f: TextIO = self.path.open("w", encoding="utf-8", newline="\n")
        self.lines = 0
        self._f.write(MAGIC + "\n")
        for k, v in (header or {}).items():
            if "\n" in k or "\n" in v or ":" in k:
                raise ValueError(f"bad header entry {k!r}: {v!r}")
            self._f.write(f"# {k}: {v}\n")

    def write(self, t: float, text: str) -> None:
        # A line may never span two records: escape what would break the framing.
        if "\n" in text or "\r" in text:
            text = text.replace("\r", "\\r").replace("\n", "\\n")
        self._f.write(f"{t:.6f}\t{text}\n")
        self.lines += 1

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> UwblogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class Uwblog:
    """A parsed header, and the lines read lazily from the file."""

    path: Path
    header: dict[str, str] = field(default_factory=dict)
    bad_records: int = 0

    def lines(self) -> Iterator[Line]:
        with self.path.open("r", encoding="utf-8", errors="backslashreplace", newline="\n") as f:
            _read_header(f, self.path)
            yield from self._records(f)

    def _records(self, f: TextIO) -> Iterator[Line]:
        lo, hi = -math.inf, math.inf  # where the next record's time may fall
        for raw in f:
            ts, tab, text = raw.partition("\t")
            # The time is decimal digits with one '.'; checking keeps exceptions off the common
            # path. (isdecimal, not isdigit: float() refuses digits such as '²'.)
            if tab and ts.replace(".", "", 1).isdecimal():
                t = float(ts)
                # Records are written in time order: one that goes back, or jumps more than
                # MAX_JUMP_S ahead, is damage (it would drag the replay's clock with it).
                if not lo <= t <= hi:
                    self.bad_records += 1
                    continue
                lo, hi = t, t + MAX_JUMP_S
                # tuple.__new__: Line's own __new__ is a Python-level function, a third of this loop.
                yield tuple.__new__(Line, (t, text.rstrip("\r\n")))
            elif not raw.startswith("#"):
                self.bad_records += 1


def _read_header(f: TextIO, path: Path) -> dict[str, str]:
    first = f.readline().rstrip("\r\n")
    if first != MAGIC:
        raise UwblogError(f"{path}: not a .uwblog file (first line is {first[:40]!r}, want {MAGIC!r})")
    header: dict[str, str] = {}
    while True:
        pos = f.tell()
        raw = f.readline()
        if not raw.startswith("# "):
            f.seek(pos)
            return header
        key, sep, value = raw[2:].rstrip("\r\n").partition(":")
        if sep:
            header[key.strip()] = value.strip()


def open_uwblog(path: str | Path) -> Uwblog:
    """Read the header of a .uwblog (raises UwblogError if it is not one)."""
    p = Path(path)
    with p.open("r", encoding="utf-8", errors="backslashreplace", newline="\n") as f:
        header = _read_header(f, p)
    return Uwblog(p, header)


def read_text(text: str) -> list[Line]:
    """Parse a whole .uwblog held in memory (tests, small fixtures)."""
    f = io.StringIO(text)
    _read_header(f, Path("<memory>"))
    return list(Uwblog(Path("<memory>"))._records(f))
