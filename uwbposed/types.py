"""The plain, immutable objects that travel along the data path.

serial bytes -> lines -> RangeSample -> Frame -> Prediction -> Posture -> commands
"""

from __future__ import annotations

import itertools
import re
import unicodedata
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

POSTURES: tuple[str, ...] = (
    "standby",
    "up",
    "down",
    "takeoff",
    "land",
    "left",
    "right",
    "forward",
    "backward",
)
"""The nine postures of the paper, in its class order: the bundled model's classes and the
vocabulary of the built-in mappings. A model trained on other recordings has the classes their
labels name (:func:`check_class_name`); nothing requires these nine."""

MAX_CLASS_NAME = 32
_CLASS_NAME = re.compile(r"[a-z][a-z0-9_]*")
RESERVED_CLASS_NAMES = frozenset({"unsure", "none", "null"})
"""Names a class may not take: what the posture stream and the live view say while unsure."""


def check_class_name(name: object) -> str:
    """A posture class's name (a recording's label, a model's class, a mapping's key): lower-case
    letters, digits and ``_``, starting with a letter, at most ``MAX_CLASS_NAME`` characters, and
    not one of ``RESERVED_CLASS_NAMES``. Returns it; ValueError saying what is wrong."""
    if not isinstance(name, str):
        raise ValueError(f"a posture name is text, not {type(name).__name__}")
    shown = repr(name) if len(name) <= MAX_CLASS_NAME else repr(name[:MAX_CLASS_NAME]) + "..."
    if len(name) > MAX_CLASS_NAME:
        raise ValueError(f"posture name {shown} is longer than {MAX_CLASS_NAME} characters")
    if not _CLASS_NAME.fullmatch(name):
        raise ValueError(f"posture name {shown} must be lower-case letters, digits and _, starting with a letter "
                         "(e.g. climb, yaw_left)")
    if name in RESERVED_CLASS_NAMES:
        raise ValueError(f"posture name {shown} is reserved (it means no posture)")
    return name


MAX_WEARER_NAME = 64


def check_wearer_name(name: object) -> str:
    """A wearer's name, wherever one is given (the config's ``wearer:``, ``--wearer`` of record,
    simulate, enroll and collect, a recording's ``# wearer:`` header): letters of any script,
    digits, ``_``, ``.`` and ``-``, starting with a letter or digit, at most ``MAX_WEARER_NAME``
    characters, since it names a folder, a Zenoh key's chunk and a header line. Returns it;
    ValueError saying what is wrong, in one line."""
    if not isinstance(name, str):
        raise ValueError(f"a wearer's name is text, not {type(name).__name__}")
    shown = repr(name) if len(name) <= MAX_WEARER_NAME else repr(name[:MAX_WEARER_NAME]) + "..."
    if not name:
        raise ValueError("a wearer's name must not be empty")
    if len(name) > MAX_WEARER_NAME:
        raise ValueError(f"wearer {shown} is longer than {MAX_WEARER_NAME} characters")
    if any(unicodedata.category(c)[0] in "CZ" and c != " " for c in name):
        raise ValueError(f"wearer {shown} holds a control character or a line break")
    if not (name[0].isalnum() and all(c.isalnum() or c in "_.-" for c in name)):
        raise ValueError(f"wearer {shown} must be letters, digits, '_', '.' and '-', starting with a letter or "
                         "digit (it names a folder and a Zenoh key)")
    return name


class Line(NamedTuple):
    """One line as received on the serial port, with its host receive time (unix s)."""

    t: float
    text: str


class RangeSample(NamedTuple):
    """One distance between two nodes. ``a < b`` always."""

    t: float
    a: int
    b: int
    metres: float


_Offsets = npt.NDArray[np.intp]


class LineBlock:
    """Lines as columns, ``Line(t[i], texts[i])`` for each i: a flat-out replay's chunk without
    one object per line.

    Made from its texts, ``LineBlock(t, texts)``; or, as the .uwblog reader makes it, from ASCII
    bytes, ``LineBlock(t, raw=(data, starts, ends))``: the text of line i is
    ``data[starts[i]:ends[i]]``, the lines in order in ``data`` (none ends after the next
    starts), and ``texts`` are made from them only if asked for (a format that reads ``raw``
    needs no object per line)."""

    __slots__ = ("_texts", "raw", "t")

    def __init__(self, t: npt.NDArray[np.float64], texts: list[str] | None = None, *,
                 raw: tuple[bytes, _Offsets, _Offsets] | None = None) -> None:
        if (texts is None) == (raw is None):
            raise ValueError("a LineBlock is made from its texts or from raw bytes, one of the two")
        self.t = t
        self._texts = texts
        self.raw = raw

    @property
    def texts(self) -> list[str]:
        if self._texts is None:
            assert self.raw is not None
            data, starts, ends = self.raw
            text = data.decode("ascii")  # ASCII: a character a byte, the same offsets
            self._texts = list(map(text.__getitem__, map(slice, starts.tolist(), ends.tolist())))
        return self._texts

    def __len__(self) -> int:
        return len(self.t)

    def part(self, start: int, stop: int) -> LineBlock:
        """Lines [start, stop) (raw ones share the bytes)."""
        if self.raw is None:
            return LineBlock(self.t[start:stop], self.texts[start:stop])
        data, starts, ends = self.raw
        return LineBlock(self.t[start:stop], raw=(data, starts[start:stop], ends[start:stop]))

    @staticmethod
    def join(blocks: Sequence[LineBlock]) -> LineBlock:
        """The lines of these blocks, one after the other: raw if they all are, else as texts."""
        if len(blocks) == 1:
            return blocks[0]
        t = np.concatenate([b.t for b in blocks]) if blocks else np.empty(0, dtype=np.float64)
        if not blocks or any(b.raw is None for b in blocks):
            return LineBlock(t, list(itertools.chain.from_iterable(b.texts for b in blocks)))
        pieces: list[bytes] = []
        firsts: list[_Offsets] = []
        lasts: list[_Offsets] = []
        at = 0
        for b in blocks:
            assert b.raw is not None
            data, starts, ends = b.raw
            if not len(starts):
                continue
            lo, hi = int(starts[0]), int(ends[-1])  # a block's lines lie in order in its bytes
            pieces.append(data[lo:hi] if (lo, hi) != (0, len(data)) else data)
            firsts.append(starts + (at - lo))
            lasts.append(ends + (at - lo))
            at += hi - lo
        empty = np.empty(0, dtype=np.intp)
        return LineBlock(t, raw=(b"".join(pieces), np.concatenate(firsts) if firsts else empty,
                                 np.concatenate(lasts) if lasts else empty))


def byte_rows(data: bytes, starts: _Offsets, width: int) -> npt.NDArray[np.uint8]:
    """The ``width`` bytes of ``data`` from each of ``starts`` (each at most len(data) - width),
    as a (len(starts), width) matrix: one copy, a row an item of a ``width``-byte type."""
    if width <= 0:
        return np.zeros((len(starts), 0), dtype=np.uint8)
    items = np.ndarray((len(data) - width + 1,), dtype=np.dtype((np.void, width)), buffer=data, strides=(1,))
    return items[starts].view(np.uint8).reshape(len(starts), width)


class SampleBlock(NamedTuple):
    """Range samples as columns, ``RangeSample(t[i], a[i], b[i], metres[i])`` for each i."""

    t: npt.NDArray[np.float64]
    a: npt.NDArray[np.int64]
    b: npt.NDArray[np.int64]
    metres: npt.NDArray[np.float64]

    @classmethod
    def of(cls, samples: Sequence[RangeSample]) -> SampleBlock:
        """The columns of a list of samples (node ids must fit in an int64)."""
        t, a, b, metres = zip(*samples, strict=True) if samples else ((), (), (), ())
        return cls(np.array(t, dtype=np.float64), np.array(a, dtype=np.int64), np.array(b, dtype=np.int64),
                   np.array(metres, dtype=np.float64))

    def samples(self) -> list[RangeSample]:
        """The samples one by one (Python floats and ints, as a line format makes them)."""
        cols = (self.t.tolist(), self.a.tolist(), self.b.tolist(), self.metres.tolist())
        return list(map(tuple.__new__, itertools.repeat(RangeSample), zip(*cols, strict=True)))


class Frame(NamedTuple):
    """One vector of the latest distance of every pair, at time ``t`` on the samples' clock.

    ``values[i]`` is the distance in metres of ``pairs[i]`` of the assembler that made it.
    """

    t: float
    values: npt.NDArray[np.float32]


class Prediction(NamedTuple):
    """The classifier's answer for one frame."""

    t: float
    label: str
    confidence: float


class Posture(NamedTuple):
    """The debounced posture state. ``state`` is None while unsure."""

    t: float
    state: str | None
    label: str | None
    confidence: float


NODE_ID_MAX = 65535
"""The largest node id a config or a model may name (a UWB short address is 16 bits; the TIERS
firmware numbers its nodes from 1)."""
MAX_NODES = 64
"""The most nodes a config or a model may name (2,016 pairs)."""


def pairs_of(nodes: tuple[int, ...] | list[int]) -> tuple[tuple[int, int], ...]:
    """The documented pair order: sorted node ids, then lexicographic (a, b) with a < b.

    For nodes 2,3,4,5,6: (2,3) (2,4) (2,5) (2,6) (3,4) (3,5) (3,6) (4,5) (4,6) (5,6).
    """
    ns = sorted(set(nodes))
    return tuple((a, b) for i, a in enumerate(ns) for b in ns[i + 1 :])
