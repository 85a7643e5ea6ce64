"""The plain, immutable objects that travel along the data path.

serial bytes -> lines -> RangeSample -> Frame -> Prediction -> Posture -> commands
"""

from __future__ import annotations

import itertools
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
"""The nine postures, in the paper's class order."""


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


class LineBlock(NamedTuple):
    """Lines as two columns, ``Line(t[i], texts[i])`` for each i: a flat-out replay's chunk
    without one object per line."""

    t: npt.NDArray[np.float64]
    texts: list[str]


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


def pairs_of(nodes: tuple[int, ...] | list[int]) -> tuple[tuple[int, int], ...]:
    """The documented pair order: sorted node ids, then lexicographic (a, b) with a < b.

    For nodes 2,3,4,5,6: (2,3) (2,4) (2,5) (2,6) (3,4) (3,5) (3,6) (4,5) (4,6) (5,6).
    """
    ns = sorted(set(nodes))
    return tuple((a, b) for i, a in enumerate(ns) for b in ns[i + 1 :])
