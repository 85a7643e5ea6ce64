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
A reader skips (and counts) lines that do not have this shape (the time is ASCII digits and one
'.'), and records whose time does not fit their neighbours' (see _TimeOrder), so a truncated or
damaged file loses only its damaged lines.

A reader's memory and time per step are bounded, whatever the file holds: it reads READ_BYTES
at a time; a line of over MAX_RECORD_BYTES (a run of NUL bytes after a power cut, a file that is
not a recording, a sparse file's hole) is skipped as it is read, never held whole, and counted
as one bad record; and :meth:`Uwblog.block_reads` and :meth:`Uwblog.line_reads` give something
(None, or an empty list) after every read, so an event loop gives way between reads even where
gigabytes hold no record. The header is read a line of at most MAX_RECORD_BYTES at a time, at
most MAX_HEADER_LINES lines.
"""

from __future__ import annotations

import io
import itertools
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, BinaryIO, TextIO

import numpy as np
import numpy.typing as npt

from uwbposed import outputs
from uwbposed.exits import DataError
from uwbposed.types import Line, LineBlock, byte_rows

_Offsets = npt.NDArray[np.intp]

MAGIC = "# uwbposed-log 1"
MAX_JUMP_S = 3600.0  # a record further ahead of the one before is damaged, not a pause
MAX_TIME_S = 1e11  # a record time past this (the year 5138) is damaged (and keeps time * rate finite)
READ_CHARS = 1 << 18  # the read of a reader of text in memory (read_text, tests)
READ_BYTES = 1 << 18  # a reader's read of a file: some 6000 lines, checked and split at once
# A longer line is damage: a serial line is cut at 512 bytes (sources/serial.py), which with its
# time, escapes and invalid bytes written as \xNN is under 2,100 bytes in a record.
MAX_RECORD_BYTES = 4096
MAX_HEADER_LINES = 1000


class UwblogError(DataError, ValueError):
    """The file is not a .uwblog at all (its first line is not the magic line)."""


def decode_line(raw: bytes) -> str:
    """A serial line as bytes, CR/LF stripped, as it goes into a .uwblog."""
    return raw.rstrip(b"\r\n").decode("utf-8", errors="backslashreplace")


def header_problem(key: str, value: str) -> str | None:
    """Why ``# key: value`` cannot be a header line that reads back as itself (None: it can)."""
    for what, text in (("key", key), ("value", value)):
        if "\n" in text or "\r" in text:
            return f"the {what} {text!r} holds a line break"
        try:
            text.encode("utf-8")
        except UnicodeEncodeError:
            return f"the {what} {text!r} is not UTF-8 text"
    return f"the key {key!r} holds a ':'" if ":" in key else None


class UwblogWriter:
    """Writes a .uwblog. A write or flush that fails (a full disk) raises OSError once, to its
    caller: closing afterwards drops what could not be written instead of raising it again."""

    def __init__(self, path: str | Path, header: dict[str, str] | None = None, *, force: bool = False) -> None:
        """``force``: replace a file already at ``path`` (else OutputError); made as
        uwbposed.outputs makes every output, never through a link, and in place at once."""
        header = header or {}
        for k, v in header.items():  # before the file is made: a bad header leaves no partial file
            problem = header_problem(k, v)
            if problem is not None:
                raise ValueError(f"bad header entry {k!r}: {problem}")
        self.path = Path(path)
        self._f: IO[str] = outputs.writing(self.path, force=force)
        self._failed = False
        self.lines = 0
        try:  # flushed: a full disk is found now, not at the first flush of records
            self._f.write(MAGIC + "\n" + "".join(f"# {k}: {v}\n" for k, v in header.items()))
            self._f.flush()
        except OSError:
            self._failed = True
            self.close()
            raise

    def write(self, t: float, text: str) -> None:
        # A line may never span two records: escape what would break the framing.
        if "\n" in text or "\r" in text:
            text = text.replace("\r", "\\r").replace("\n", "\\n")
        try:
            self._f.write(f"{t:.6f}\t{text}\n")
        except OSError:
            self._failed = True
            raise
        self.lines += 1

    def flush(self) -> None:
        try:
            self._f.flush()
        except OSError:
            self._failed = True
            raise

    def close(self) -> None:
        try:
            self._f.close()
        except OSError:
            if not self._failed:
                raise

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
        for block in self._file_reads():
            if block is not None:
                yield from _lines(block)

    def line_reads(self) -> Iterator[list[Line]]:
        """The records of :meth:`lines`, a list for each read of the file (empty where a read
        gave none): a caller may give way between reads."""
        for block in self._file_reads():
            yield [] if block is None else list(_lines(block))

    def blocks(self, size: int) -> Iterator[LineBlock]:
        """The records of :meth:`lines` as LineBlocks of ``size`` lines (the last one shorter):
        the same records, the same bad_records. Most blocks are raw (ASCII bytes and offsets,
        no object per line; see _byte_blocks)."""
        return (b for b in self.block_reads(size) if b is not None)

    def block_reads(self, size: int) -> Iterator[LineBlock | None]:
        """:meth:`blocks`, with None after each read of the file that completed no block."""
        return _rechunk(self._file_reads(), size)

    def _file_reads(self) -> Iterator[LineBlock | None]:
        with self.path.open("rb") as f:
            _skip_header(f, self.path)
            yield from self._byte_blocks(f.read, READ_BYTES)

    def _records(self, f: TextIO) -> Iterator[Line]:
        """The records of text after the header (a file's lines() reads its bytes)."""
        for block in self._blocks(f):
            yield from _lines(block)

    def _blocks(self, f: TextIO) -> Iterator[LineBlock]:
        """The records of text after the header, read READ_CHARS at a time, as the file's
        bytes are read (each read encoded)."""
        def read(n: int) -> bytes:
            return f.read(n).encode("utf-8", "surrogatepass")

        return (b for b in self._byte_blocks(read, READ_CHARS) if b is not None)

    def _byte_blocks(self, read: Callable[[int], bytes], size: int) -> Iterator[LineBlock | None]:
        """The records after the header, ``size`` bytes at a time: a read of ASCII bytes whose
        every line is a record of the usual shape (_fast_columns) is a raw block, its texts left
        in the bytes, and turned into columns by whole-array operations; any other read is
        decoded (a '\n' ends any UTF-8 sequence, so decoding each read on its own gives the
        text of the whole file) and goes line by line (_parsed_records, the one definition of a
        record's shape). Then _TimeOrder keeps the records whose times fit their neighbours'.
        None after a read that gave no record."""
        order = _TimeOrder(self)
        for lines in _whole_lines(read, size, self._too_long):
            given = False
            if lines:
                for block in order.push(self._byte_records_of(lines)):
                    given = True
                    yield block
            if not given:
                yield None
        yield from order.end()

    def _too_long(self) -> None:
        self.bad_records += 1

    def _byte_records_of(self, raw: bytes) -> LineBlock:
        raw = self._without_long_lines(raw)
        if not raw:
            return LineBlock(np.empty(0, dtype=np.float64), [])
        if not raw.isascii():
            return self._records_of(raw.decode("utf-8", errors="backslashreplace"))
        fast = None if b"\r" in raw else _fast_columns(raw)
        if fast is None:
            return self._parsed_records(raw.decode("ascii"))
        t, tabs, ends = fast
        return LineBlock(t, raw=(raw, tabs + 1, ends))

    def _without_long_lines(self, raw: bytes) -> bytes:
        """Whole lines of a read without those of over MAX_RECORD_BYTES (each counted bad)."""
        if len(raw) <= MAX_RECORD_BYTES:
            return raw
        ends = np.flatnonzero(np.frombuffer(raw, dtype=np.uint8) == 10)
        lengths = np.diff(ends, prepend=-1) - 1
        long = np.flatnonzero(lengths > MAX_RECORD_BYTES)
        if not len(long):
            return raw
        self.bad_records += len(long)
        keep, start = [], 0
        for i in long.tolist():
            line_start = int(ends[i - 1]) + 1 if i else 0
            keep.append(raw[start:line_start])
            start = int(ends[i]) + 1
        keep.append(raw[start:])
        return b"".join(keep)

    def _records_of(self, text: str) -> LineBlock:
        fast = _fast_records(text)
        return fast if fast is not None else self._parsed_records(text)

    def _parsed_records(self, text: str) -> LineBlock:
        """The records of whole lines, one by one, in file order; lines of any other shape are
        counted in bad_records (a comment line is not a record, and not bad)."""
        times: list[float] = []
        texts: list[str] = []
        for raw in text.split("\n")[:-1]:
            ts, tab, line = raw.partition("\t")
            # The time is ASCII digits with one '.' (str.isdigit alone takes other scripts'
            # digits, which float() reads too); checking keeps exceptions off the common path.
            if tab and ts.isascii() and ts.replace(".", "", 1).isdigit():
                times.append(float(ts))
                texts.append(line.rstrip("\r\n"))
            elif not raw.startswith("#"):
                self.bad_records += 1
        return LineBlock(np.array(times, dtype=np.float64), texts)


def _in_order(last: float | None, t: float) -> bool:
    """Whether a record at ``t`` may follow the last record kept (at ``last``; None: none yet)."""
    return t <= MAX_TIME_S if last is None else last <= t <= last + MAX_JUMP_S


def _leaves_in_place(last: float | None, t: float, later: float) -> bool:
    """Whether a later record at ``later`` leaves one at ``t`` in place: it does not fall
    between the last record kept and ``t`` (then ``t`` is too late for it, or ``later`` is
    damaged itself); with nothing kept yet, it is in order within MAX_JUMP_S after ``t``."""
    return t <= later <= t + MAX_JUMP_S if last is None else not last <= later < t


class _TimeOrder:
    """Which records a reader keeps, by their times. Records are written in time order, so a
    time that does not fit its neighbours is damage (it would drag the replay's clock with it):
    a record is kept if it is in order after the last one kept (not before it, at most
    MAX_JUMP_S after it; the first one not past MAX_TIME_S) and one of the next two records
    leaves it in place (_leaves_in_place). So one damaged record costs itself only: a time moved
    far ahead is dropped and not the records after it that seem to go back; a first time moved
    far back is dropped and not every record after it that seems to jump.

    Causal, with a delay: each record is decided once the next (rarely the one after) is read,
    so the last one or two of each read wait for the next read (``held``)."""

    def __init__(self, log: Uwblog) -> None:
        self._log = log
        self._last: float | None = None  # the time of the last record kept
        self._held = LineBlock(np.empty(0, dtype=np.float64), [])  # read, not decided yet (0-2 records)

    def push(self, records: LineBlock) -> Iterator[LineBlock]:
        """The records kept of those held and these (the next records of the file)."""
        n, held = len(records), self._held
        if not n:
            return
        # The common case by whole-array operations: every record in order within MAX_JUMP_S
        # of the one before. Then each is left in place by the next: all are kept but the last.
        t = records.t if not len(held) else np.concatenate((held.t, records.t))
        if (len(held) <= 1 and _in_order(self._last, float(t[0]))
                and np.all(t[1:] >= t[:-1]) and np.all(t[1:] <= t[:-1] + MAX_JUMP_S)):
            if len(held):
                yield held
            if n > 1:
                yield records.part(0, n - 1)
            if len(t) > 1:
                self._last = float(t[-2])
            self._held = records.part(n - 1, n)
            return
        yield from self._decide(LineBlock.join([held, records]) if len(held) else records, final=False)

    def end(self) -> Iterator[LineBlock]:
        """The records kept of those still held at the end of the file."""
        yield from self._decide(self._held, final=True)

    def _decide(self, block: LineBlock, final: bool) -> Iterator[LineBlock]:
        ts = block.t.tolist()
        keep: list[bool] = []
        last, i, n = self._last, 0, len(ts)
        while i < n:
            t = ts[i]
            if not _in_order(last, t):
                kept = False
            elif i + 1 == n:
                if not final:
                    break
                kept = True
            elif _leaves_in_place(last, t, ts[i + 1]):
                kept = True
            elif i + 2 == n:
                if not final:
                    break
                kept = False
            else:
                kept = _leaves_in_place(last, t, ts[i + 2])
            keep.append(kept)
            if kept:
                last = t
            i += 1
        self._last = last
        self._log.bad_records += keep.count(False)
        self._held = block.part(i, n)
        if any(keep):
            yield _kept(block, keep)


def _kept(block: LineBlock, keep: list[bool]) -> LineBlock:
    """The lines of the block whose flag in ``keep`` (one for each of its first lines) is set."""
    mask = np.array(keep, dtype=bool)
    t = block.t[: len(keep)][mask]
    if block.raw is None:
        return LineBlock(t, list(itertools.compress(block.texts, keep)))
    data, starts, ends = block.raw
    return LineBlock(t, raw=(data, starts[: len(keep)][mask], ends[: len(keep)][mask]))


def _lines(block: LineBlock) -> Iterator[Line]:
    # tuple.__new__: Line's own __new__ is a Python-level function.
    return map(tuple.__new__, itertools.repeat(Line), zip(block.t.tolist(), block.texts, strict=True))


def _whole_lines(read: Callable[[int], bytes], size: int, too_long: Callable[[], None]) -> Iterator[bytes]:
    """A file's contents in reads of ``size``, each cut after its last newline, the rest carried
    to the next; the last line is given its newline if it lacks one. One piece for every read
    (empty where the read ended no line). A line that grows past MAX_RECORD_BYTES across reads
    is dropped as it is read (``too_long`` is called once for it) and the rest of it skipped up
    to its newline: memory stays within a read and MAX_RECORD_BYTES, however long the line."""
    held: list[bytes] = []  # the start of a line that has not ended yet
    held_n = 0
    skipping = False  # within a line already dropped
    while data := read(size):
        if skipping:
            first = data.find(b"\n")
            if first < 0:
                yield b""
                continue
            skipping, data = False, data[first + 1 :]
        cut = data.rfind(b"\n") + 1
        if not cut:
            held.append(data)
            held_n += len(data)
            if held_n > MAX_RECORD_BYTES:
                held, held_n, skipping = [], 0, True
                too_long()
            yield b""
            continue
        if held and held_n + data.find(b"\n") > MAX_RECORD_BYTES:  # the held line ends here, too long
            too_long()
            first = data.find(b"\n") + 1
            held, data, cut = [], data[first:], cut - first
        held.append(data[:cut])
        yield b"".join(held)
        held, held_n = ([data[cut:]], len(data) - cut) if cut < len(data) else ([], 0)
        if held_n > MAX_RECORD_BYTES:  # a read's tail already too long to be a record
            held, held_n, skipping = [], 0, True
            too_long()
    if held:  # the file's last line, without its newline
        held.append(b"\n")
        yield b"".join(held)


def _fast_records(text: str) -> LineBlock | None:
    """The records of whole lines by whole-array operations, if every line is a record of the
    usual shape (see _fast_columns) and there is no '\r'. Then the answer is _parsed_records'
    (with no bad line); else None."""
    if "\r" in text:
        return None
    fast = _fast_columns(text.encode("utf-8", "surrogatepass"))
    if fast is None:
        return None
    # One tab a line: the texts are every other piece (the last piece is after the last '\n').
    return LineBlock(fast[0], text.replace("\n", "\t").split("\t")[1::2])


def _fast_columns(raw: bytes) -> tuple[npt.NDArray[np.float64], _Offsets, _Offsets] | None:
    """The times of whole lines of UTF-8 (ending in '\n', none with a '\r') and where each
    line's tab and '\n' are, if every line is a record of the usual shape: exactly one tab,
    before it a time of the same width on every line (ASCII digits and one '.' in the same
    place); else None.

    Each time is read as N / 10**decimals with N the integer of its digits: N below 2**53 is
    exact in a float64 (every partial sum of digit * 10**k is an integer below N), and so the
    one rounding of the division gives float(time) exactly (float() rounds correctly too)."""
    buf = np.frombuffer(raw, dtype=np.uint8)
    ends = np.flatnonzero(buf == 10)  # '\n' and '\t' are never inside a UTF-8 character
    tabs = np.flatnonzero(buf == 9)
    n = len(ends)
    if len(tabs) != n:
        return None
    starts = np.empty(n, dtype=np.intp)
    starts[0] = 0
    starts[1:] = ends[:-1] + 1
    width = int(tabs[0])  # of the time: the first line's
    dot = raw.find(b".", 0, width)
    # One tab on every line, at `width` (n tabs, each in its own line).
    if dot < 0 or not (np.all(tabs - starts == width) and np.all(tabs < ends)):
        return None
    fields = byte_rows(raw, starts, width)  # (n, width)
    decimals = width - 1 - dot
    # (Over 24 characters, N < 2**53 only with leading zeros: left to _parsed_records.)
    if width < 2 or width > 24 or decimals > 22 or not np.all(fields[:, dot] == ord(".")):
        return None
    digits = fields - np.uint8(ord("0"))  # anything below '0' wraps round to > 9
    digits[:, dot] = 0
    if digits.max() > 9:
        return None
    scale = np.zeros(width, dtype=np.float64)  # 10**k for the digit k places from the right, 0 at the '.'
    scale[np.arange(width) != dot] = [float(10**k) for k in range(width - 2, -1, -1)]
    whole = digits.astype(np.float64) @ scale
    if not np.all(whole < 2.0**53):
        return None
    t = whole / float(10**decimals)
    return t, tabs, ends


def _rechunk(blocks: Iterable[LineBlock | None], size: int) -> Iterator[LineBlock | None]:
    """The same lines in blocks of ``size`` lines (the last one shorter, none empty). Each is a
    part of one block when it can be (a raw block's parts are raw: they share its bytes); only
    one that straddles two or more is joined. A None in is a None out (a read that gave none)."""
    pending: list[LineBlock] = []  # the lines of the next block, fewer than size
    count = 0
    for block in blocks:
        if block is None:
            yield None
            continue
        start = 0
        if count:
            need = size - count
            if len(block) < need:
                pending.append(block)
                count += len(block)
                continue
            yield LineBlock.join([*pending, block.part(0, need)])
            pending, count, start = [], 0, need
        whole = start + (len(block) - start) // size * size
        for i in range(start, whole, size):
            yield block.part(i, i + size)
        if whole < len(block):
            pending, count = [block.part(whole, len(block))], len(block) - whole
    if count:
        yield LineBlock.join(pending)


def _read_header(f: TextIO, path: Path) -> dict[str, str]:
    first = f.readline(len(MAGIC) + 2).rstrip("\r\n")
    if first != MAGIC:
        raise UwblogError(f"{path}: not a .uwblog file (first line is {first[:40]!r}, want {MAGIC!r})")
    header: dict[str, str] = {}
    for _ in range(MAX_HEADER_LINES):
        pos = f.tell()
        raw = f.readline(MAX_RECORD_BYTES + 1)
        if not raw.startswith("# ") or not raw.endswith("\n"):  # (a longer one is a bad record)
            f.seek(pos)
            break
        key, sep, value = raw[2:].rstrip("\r\n").partition(":")
        if sep:
            header[key.strip()] = value.strip()
    return header


def _skip_header(f: BinaryIO, path: Path) -> None:
    """_read_header for a file read as bytes: the same test of the first line, the same lines
    skipped."""
    first = f.readline(len(MAGIC) + 2).decode("utf-8", errors="backslashreplace").rstrip("\r\n")
    if first != MAGIC:
        raise UwblogError(f"{path}: not a .uwblog file (first line is {first[:40]!r}, want {MAGIC!r})")
    for _ in range(MAX_HEADER_LINES):
        pos = f.tell()
        raw = f.readline(MAX_RECORD_BYTES + 1)
        if not raw.startswith(b"# ") or not raw.endswith(b"\n"):
            f.seek(pos)
            return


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
