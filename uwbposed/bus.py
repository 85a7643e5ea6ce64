"""What a daemon puts on Zenoh for its wearer, and how another daemon reads it back.

Keys, per wearer (the config's top-level ``wearer``, one chunk of a key)::

    uwbposed/<wearer>/posture   JSON, at each posture change and as a heartbeat at rate_hz
    uwbposed/<wearer>/ranges    binary, one message per frame (below)
    uwbposed/<wearer>/alive     a liveliness token, there while the publishing session is

**posture** (UTF-8 JSON, at most ``MAX_POSTURE_BYTES``)::

    {"t": 1765689600.12, "posture": "forward", "confidence": 0.97, "wearer": "w1"}

``t`` (always a number) is the publisher's clock at the latest posture (log time in a replay); it
never goes backwards within one session. ``posture`` is a class of the publisher's model (any
name :func:`uwbposed.types.check_class_name` takes: the nine of the bundled model, or a user's
own), or null while the publisher is unsure, its input is stale, or its operator holds the
robots; what a class does is up to the receiver's mapping (a class it does not map holds). ``confidence`` is
in [0, 1], or null before the first posture. Other keys are ignored (room to grow).

**ranges** (little-endian; 10 + 6 n bytes, 70 for the ten pairs of five nodes)::

    offset  size  field
    0       1     version, 1
    1       1     n, the number of pairs (1..MAX_PAIRS)
    2       8     t, float64: the frame's time (unix s; log time in a replay)
    10      2n    the pairs: n x (uint8 a, uint8 b), a < b, in the publisher's pair order
    10+2n   4n    the distances: n x float32, metres, in the pairs' order

Frames fall on the publisher's grid ``k / rate_hz`` of its clock. :func:`decode_ranges` and
:func:`decode_posture` check everything (a message is untrusted input) and raise
:class:`BadMessage` with a short reason, which a receiver counts.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Sequence
from typing import Literal, NamedTuple, TypeGuard

import numpy as np
import numpy.typing as npt

from uwbposed.types import check_class_name
from uwbposed.zenoh_session import check_chunk

PREFIX = "uwbposed"
ALIVE_ANY = f"{PREFIX}/*/alive"  # every wearer's token
MAX_POSTURE_BYTES = 1024
RANGES_VERSION = 1
MAX_PAIRS = 120  # 16 nodes
MAX_RANGES_BYTES = 10 + 6 * MAX_PAIRS
MAX_RANGE_M = 1000.0  # a distance past this is not a body's
_HEADER = struct.Struct("<BBd")

Stream = Literal["posture", "ranges", "alive"]


class BadMessage(ValueError):
    """A received message that is refused; ``reason`` is a short snake_case word, for counting."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def wearer_key(wearer: str, stream: Stream) -> str:
    """``uwbposed/<wearer>/<stream>``; ValueError if the wearer's name cannot be a key chunk."""
    return f"{PREFIX}/{check_chunk(wearer, 'wearer')}/{stream}"


def alive_wearer(key: str) -> str | None:
    """The wearer of an ``uwbposed/<wearer>/alive`` token's key, else None."""
    parts = key.split("/")
    return parts[1] if len(parts) == 3 and parts[0] == PREFIX and parts[2] == "alive" else None


# -- posture ---------------------------------------------------------------------------------------

class RemotePosture(NamedTuple):
    t: float
    posture: str | None
    confidence: float | None
    wearer: str | None


def encode_posture(t: float, posture: str | None, confidence: float | None, wearer: str | None) -> str:
    return json.dumps({"t": round(t, 6), "posture": posture,
                       "confidence": round(confidence, 4) if confidence is not None else None, "wearer": wearer})


def decode_posture(payload: bytes) -> RemotePosture:
    if len(payload) > MAX_POSTURE_BYTES:
        raise BadMessage("too_large", f"{len(payload)} bytes")
    try:
        d = json.loads(payload.decode("utf-8"))
    except ValueError:  # UnicodeDecodeError too (nesting within MAX_POSTURE_BYTES stays shallow)
        raise BadMessage("not_json") from None
    if not isinstance(d, dict):
        raise BadMessage("not_an_object")
    t, posture, confidence, wearer = d.get("t"), d.get("posture"), d.get("confidence"), d.get("wearer")
    if not _number(t) or not math.isfinite(t):
        raise BadMessage("bad_time", repr(t))
    if posture is not None:
        try:
            check_class_name(posture)
        except ValueError:
            raise BadMessage("unknown_posture", repr(posture)[:40]) from None  # not a class name
    if confidence is not None and (not _number(confidence) or not 0.0 <= confidence <= 1.0):
        raise BadMessage("bad_confidence", repr(confidence)[:40])
    if wearer is not None and not isinstance(wearer, str):
        raise BadMessage("bad_wearer", repr(wearer)[:40])
    return RemotePosture(float(t), posture, float(confidence) if confidence is not None else None, wearer)


def _number(x: object) -> TypeGuard[float]:
    return isinstance(x, int | float) and not isinstance(x, bool)


# -- ranges ----------------------------------------------------------------------------------------

class RangesEncoder:
    """Frames over one pair order to ranges messages (the pairs' bytes made once)."""

    def __init__(self, pairs: Sequence[tuple[int, int]]) -> None:
        if not 1 <= len(pairs) <= MAX_PAIRS:
            raise ValueError(f"{len(pairs)} pairs: a ranges message carries 1 to {MAX_PAIRS}")
        if not all(0 <= a < b <= 255 for a, b in pairs):
            raise ValueError("a ranges message carries node ids 0..255, each pair (a, b) with a < b")
        self.n = len(pairs)
        self._pairs = bytes(x for pair in pairs for x in pair)

    def encode(self, t: float, values: npt.NDArray[np.float32]) -> bytes:
        return _HEADER.pack(RANGES_VERSION, self.n, t) + self._pairs + values.astype("<f4", copy=False).tobytes()


class Ranges(NamedTuple):
    t: float
    pairs: tuple[tuple[int, int], ...]
    values: npt.NDArray[np.float32]


def decode_ranges(payload: bytes) -> Ranges:
    if len(payload) < _HEADER.size:
        raise BadMessage("truncated", f"{len(payload)} bytes")
    version, n, t = _HEADER.unpack_from(payload)
    if version != RANGES_VERSION:
        raise BadMessage("unknown_version", str(version))
    if not 1 <= n <= MAX_PAIRS or len(payload) != _HEADER.size + 6 * n:
        raise BadMessage("bad_length", f"{len(payload)} bytes for {n} pairs")
    if not math.isfinite(t):
        raise BadMessage("bad_time", repr(t))
    ids = payload[_HEADER.size:_HEADER.size + 2 * n]
    pairs = tuple((ids[i], ids[i + 1]) for i in range(0, 2 * n, 2))
    if not all(a < b for a, b in pairs) or len(set(pairs)) != n:
        raise BadMessage("bad_pairs")
    values = np.frombuffer(payload, dtype="<f4", count=n, offset=_HEADER.size + 2 * n).astype(np.float32)
    if not (np.all(np.isfinite(values)) and np.all(values >= 0.0) and np.all(values <= MAX_RANGE_M)):
        raise BadMessage("bad_distance")
    return Ranges(float(t), pairs, values)
