"""What a daemon puts on Zenoh for its wearer, and how another daemon reads it back.

Keys, per wearer (the config's top-level ``wearer``, one chunk of a key)::

    uwbposed/<wearer>/posture        JSON, at each posture change and as a heartbeat at rate_hz
    uwbposed/<wearer>/ranges         binary, one message per frame (below)
    uwbposed/<wearer>/alive/<sid>    a liveliness token, there while the publishing session is

**posture** (UTF-8 JSON, at most ``MAX_POSTURE_BYTES``)::

    {"t": 1765689600.12, "posture": "forward", "confidence": 0.97, "wearer": "w1", "hold": null}

``t`` (always a number) is the publisher's clock at the latest posture (log time in a replay); it
never goes backwards within one session. ``posture`` is a class of the publisher's model (any
name :func:`uwbposed.types.check_class_name` takes: the nine of the bundled model, or a user's
own), or null while the publisher is unsure, its input is stale, or its operator holds the
robots; what a class does is up to the receiver's mapping (a class it does not map holds). ``confidence`` is
in [0, 1], or null before the first posture. ``hold`` is the publisher's operator override
(``"hover"`` or ``"land"``, until resume; null without one): a follower holds its robots the same
way. Other keys are ignored (room to grow). An integer of more than ``MAX_DIGITS`` digits, or a
number beyond a float's range, is refused as ``huge_number``.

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

**The envelope** (a Zenoh attachment on every posture and ranges message; ``ENVELOPE_BYTES``)::

    offset  size  field
    0       1     version, 1
    1       8     sid: the publishing session's id, random at each open
    9       8     started, float64: the publisher's wall clock when that session opened
    17      8     seq, uint64: 1, 2, ... per key within the session
    25      8     sent, float64: the publisher's wall clock at this message
    33      32    HMAC-SHA256 under the wearer's key over the key expression, bytes 0..32 and the payload

With a key (``key_file``), the publisher seals every message and the liveliness token's last
chunk is ``<sid hex>.<tag hex>``, the tag an HMAC of the wearer and the sid; a follower with the
key takes nothing that does not open (:func:`open_envelope`). Without one the envelope is left
out and the token's last chunk is the sid alone. A key file holds 32 or more random bytes as hex
(:func:`make_key`), readable by its owner alone (:func:`load_key` refuses it otherwise).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import os
import secrets
import stat
import struct
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal, NamedTuple, TypeGuard

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, Field

from uwbposed.types import check_class_name
from uwbposed.zenoh_session import check_chunk

PREFIX = "uwbposed"
ALIVE_ANY = f"{PREFIX}/*/alive/**"  # every wearer's token (``**`` is zero or more chunks)
MAX_POSTURE_BYTES = 1024
MAX_DIGITS = 20  # an integer in a posture message longer than this is no time or confidence
HOLDS = ("hover", "land")
RANGES_VERSION = 1
MAX_PAIRS = 120  # 16 nodes
MAX_RANGES_BYTES = 10 + 6 * MAX_PAIRS
MAX_RANGE_M = 1000.0  # a distance past this is not a body's
_HEADER = struct.Struct("<BBd")

Stream = Literal["posture", "ranges", "alive"]
Hold = Literal["hover", "land"]


class BadMessage(ValueError):
    """A received message that is refused; ``reason`` is a short snake_case word, for counting."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def wearer_key(wearer: str, stream: Stream) -> str:
    """``uwbposed/<wearer>/<stream>``; ValueError if the wearer's name cannot be a key chunk."""
    return f"{PREFIX}/{check_chunk(wearer, 'wearer')}/{stream}"


def alive_wearer(key: str) -> str | None:
    """The wearer of an ``uwbposed/<wearer>/alive[/<sid>]`` token's key, else None."""
    parts = key.split("/")
    if 3 <= len(parts) <= 4 and parts[0] == PREFIX and parts[2] == "alive":
        return parts[1]
    return None


def alive_chunk(key: str) -> str | None:
    """The last chunk of an ``uwbposed/<wearer>/alive/<chunk>`` token's key (None without one)."""
    parts = key.split("/")
    return parts[3] if len(parts) == 4 else None


MAX_TOKENS = 512  # wearers' tokens a session keeps track of; more are counted, not kept
MAX_LISTED = 32  # wearers a status lists; more are counted


class WearersSeen:
    """The wearers whose liveliness tokens a session sees, at most ``MAX_TOKENS`` tokens kept:
    a flood of tokens costs bounded memory and a bounded status."""

    def __init__(self) -> None:
        self._tokens: dict[str, str] = {}  # token key -> wearer
        self.untracked = 0  # tokens beyond the cap, not yet gone

    def update(self, key: str, alive: bool) -> None:
        wearer = alive_wearer(key)
        if wearer is None:
            return
        if not alive:
            if self._tokens.pop(key, None) is None and self.untracked:
                self.untracked -= 1
        elif key not in self._tokens:
            if len(self._tokens) < MAX_TOKENS:
                self._tokens[key] = wearer
            else:
                self.untracked += 1

    def clear(self) -> None:
        self._tokens.clear()
        self.untracked = 0

    def wearers(self) -> set[str]:
        return set(self._tokens.values())

    def status(self) -> dict[str, Any]:
        return listed(self.wearers(), self.untracked)


def listed(wearers: set[str], untracked: int = 0) -> dict[str, Any]:
    """``wearers_seen`` (sorted, at most ``MAX_LISTED``) and ``wearers_unlisted``: the wearers
    left out plus the tokens nobody kept track of."""
    names = sorted(wearers)
    return {"wearers_seen": names[:MAX_LISTED], "wearers_unlisted": max(0, len(names) - MAX_LISTED) + untracked}


# -- posture ---------------------------------------------------------------------------------------

class RemotePosture(NamedTuple):
    t: float
    posture: str | None
    confidence: float | None
    wearer: str | None
    hold: Hold | None = None


def encode_posture(t: float, posture: str | None, confidence: float | None, wearer: str | None,
                   hold: Hold | None = None) -> str:
    return json.dumps({"t": round(t, 6), "posture": posture,
                       "confidence": round(confidence, 4) if confidence is not None else None, "wearer": wearer,
                       "hold": hold})


def _bounded_int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_DIGITS:
        raise BadMessage("huge_number", f"an integer of {len(text.lstrip('-'))} digits")
    return int(text)


def _bounded_float(text: str) -> float:
    x = float(text)
    if not math.isfinite(x):
        raise BadMessage("huge_number", text[:40])
    return x


def decode_posture(payload: bytes) -> RemotePosture:
    if len(payload) > MAX_POSTURE_BYTES:
        raise BadMessage("too_large", f"{len(payload)} bytes")
    try:
        d = json.loads(payload.decode("utf-8"), parse_int=_bounded_int, parse_float=_bounded_float)
    except BadMessage:
        raise
    except ValueError:  # UnicodeDecodeError too (nesting within MAX_POSTURE_BYTES stays shallow)
        raise BadMessage("not_json") from None
    if not isinstance(d, dict):
        raise BadMessage("not_an_object")
    t, posture, confidence, wearer = d.get("t"), d.get("posture"), d.get("confidence"), d.get("wearer")
    hold = d.get("hold")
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
    if hold is not None and hold not in HOLDS:
        raise BadMessage("bad_hold", repr(hold)[:40])
    return RemotePosture(float(t), posture, float(confidence) if confidence is not None else None, wearer,
                         "land" if hold == "land" else "hover" if hold == "hover" else None)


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


# -- the envelope ----------------------------------------------------------------------------------

ENVELOPE_VERSION = 1
_ENVELOPE = struct.Struct("<B8sdQd")
MAC_BYTES = 32
ENVELOPE_BYTES = _ENVELOPE.size + MAC_BYTES
KEY_MIN_BYTES = 32
_DOMAIN = b"uwbposed-bus/1\0"
_TOKEN_DOMAIN = b"uwbposed-alive/1\0"
TAG_BYTES = 16


class Envelope(NamedTuple):
    sid: bytes
    started: float
    seq: int
    sent: float


def _mac(secret: bytes, key_expr: str, head: bytes, payload: bytes) -> bytes:
    k = key_expr.encode()
    return hmac.new(secret, _DOMAIN + struct.pack("<H", len(k)) + k + head + payload, hashlib.sha256).digest()


class Sealer:
    """One publishing session's envelopes: a fresh sid, and a sequence number per key."""

    def __init__(self, secret: bytes | None, clock: Callable[[], float] = time.time) -> None:
        self.secret = secret
        self.clock = clock
        self.sid = secrets.token_bytes(8)
        self.started = clock()
        self._seq: dict[str, int] = {}

    def seal(self, key_expr: str, payload: bytes) -> bytes | None:
        """The envelope for ``payload`` on ``key_expr``; None without a key."""
        if self.secret is None:
            return None
        seq = self._seq.get(key_expr, 0) + 1
        self._seq[key_expr] = seq
        head = _ENVELOPE.pack(ENVELOPE_VERSION, self.sid, self.started, seq, self.clock())
        return head + _mac(self.secret, key_expr, head, payload)

    def token_key(self, wearer: str) -> str:
        """``uwbposed/<wearer>/alive/<sid>[.<tag>]``: the session's liveliness token."""
        chunk = self.sid.hex()
        if self.secret is not None:
            chunk += "." + token_tag(self.secret, wearer, self.sid).hex()
        return f"{wearer_key(wearer, 'alive')}/{chunk}"


def token_tag(secret: bytes, wearer: str, sid: bytes) -> bytes:
    return hmac.new(secret, _TOKEN_DOMAIN + wearer.encode() + b"\0" + sid, hashlib.sha256).digest()[:TAG_BYTES]


def token_sid(secret: bytes | None, wearer: str, chunk: str | None) -> bytes:
    """The sid of a token's last chunk, checked against its tag under ``secret`` (with one);
    BadMessage (``bad_token``) for a chunk that is no sid or whose tag does not match."""
    sid_hex, _, tag_hex = (chunk or "").partition(".")
    try:
        sid, tag = bytes.fromhex(sid_hex), bytes.fromhex(tag_hex)
    except ValueError:
        raise BadMessage("bad_token", (chunk or "")[:40]) from None
    if len(sid) != 8 or (secret is not None and not hmac.compare_digest(tag, token_tag(secret, wearer, sid))):
        raise BadMessage("bad_token", (chunk or "")[:40])
    return sid


def open_envelope(secret: bytes, key_expr: str, payload: bytes, attachment: bytes | None) -> Envelope:
    """The envelope of a message, its MAC checked under ``secret``; BadMessage with the reason
    (``unauthenticated``: none; ``bad_envelope``: not one; ``bad_mac``: not sealed with this key)."""
    if attachment is None:
        raise BadMessage("unauthenticated")
    if len(attachment) != ENVELOPE_BYTES or attachment[0] != ENVELOPE_VERSION:
        raise BadMessage("bad_envelope", f"{len(attachment)} bytes")
    head, mac = attachment[:_ENVELOPE.size], attachment[_ENVELOPE.size:]
    if not hmac.compare_digest(mac, _mac(secret, key_expr, head, payload)):
        raise BadMessage("bad_mac")
    _, sid, started, seq, sent = _ENVELOPE.unpack(head)
    if not (math.isfinite(started) and math.isfinite(sent)):  # sealed by the key's holder: a bug, not a lie
        raise BadMessage("bad_envelope", "time not finite")
    return Envelope(sid, started, seq, sent)


class BusSecurity(BaseModel):
    """The posture bus's own settings, a ``zenoh`` robot's and a Zenoh source's."""

    key_file: Path | None = Field(
        None, description="the wearer's key (uwbposed bus-key FILE; owner-only): every message sealed with "
                          "it, and nothing taken that is not (relative to the config's folder)")
    insecure: bool = Field(False, description="allow an unauthenticated bus beyond loopback: anyone on it "
                                              "can drive the robots")


# -- key files -------------------------------------------------------------------------------------

def make_key() -> str:
    """A new wearer's key, as the text of its file (64 hex digits and a newline)."""
    return secrets.token_hex(KEY_MIN_BYTES) + "\n"


def load_key(path: Path) -> bytes:
    """The key in ``path``: ValueError (one line) if it cannot be read, is readable or writable
    by group or others, or is not 32 or more bytes as hex."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError as e:
        raise ValueError(f"cannot read the key file {path}: {e.strerror or e}") from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise ValueError(f"the key file {path} is not a regular file")
        if mode & 0o077:
            raise ValueError(f"the key file {path} is open to group or others (mode {stat.S_IMODE(mode):04o}): "
                             f"chmod 600 {path}")
        data = os.read(fd, 4096)
    finally:
        os.close(fd)
    try:
        key = bytes.fromhex(data.decode("ascii").strip())
    except (UnicodeDecodeError, ValueError):
        raise ValueError(f"the key file {path} holds no hex key (make one: uwbposed bus-key {path})") from None
    if len(key) < KEY_MIN_BYTES:
        raise ValueError(f"the key file {path} holds {len(key)} bytes: a key is {KEY_MIN_BYTES} or more "
                         f"(make one: uwbposed bus-key {path})")
    return key
