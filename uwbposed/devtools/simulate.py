"""A simulated DWM1001 listener: .uwblog files for a scripted posture sequence.

The geometry per posture (the median and within-wearer spread of every pair's distance) was
measured on the recordings of the paper's dataset (``uwbposed/data/sim_geometry.json``); no
recorded sample is used. On top of it: a slow body sway, 1 cm quantisation, one-sided positive
outliers (the body blocking the line of sight), missing exchanges, short link drop-outs, and the
non-range lines a real port carries (banner, RESET, node 1's ``-``, cut lines, garbage bytes).

Timing follows the TIERS firmware: a 76 ms cycle of 18 exchanges in which pairs (4,5), (2,3)
and (1,6) come twice, so each pair arrives at about 13 Hz.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from uwbposed import outputs
from uwbposed.types import POSTURES
from uwbposed.uwblog import UwblogWriter

CYCLE_S = 0.076
_DOUBLE = {(4, 5), (2, 3), (1, 6)}
_TRANSITION_S = 0.6


@cache
def geometry() -> dict[str, Any]:
    text = resources.files("uwbposed").joinpath("data/sim_geometry.json").read_text(encoding="utf-8")
    data: dict[str, Any] = json.loads(text)
    return data


@dataclass(frozen=True)
class Segment:
    posture: str
    seconds: float


def parse_script(script: str) -> list[Segment]:
    """``"standby:4,takeoff:3,up:4"`` -> segments. Raises ValueError naming the bad item."""
    out = []
    for item in script.split(","):
        name, sep, secs = item.strip().partition(":")
        if not sep:
            raise ValueError(f"{item!r}: write posture:seconds, e.g. up:4")
        if name not in POSTURES:
            raise ValueError(f"{name!r} is not a posture; postures are {', '.join(POSTURES)}")
        try:
            s = float(secs)
        except ValueError:
            raise ValueError(f"{item!r}: {secs!r} is not a number of seconds") from None
        if not 0 < s <= 3600:
            raise ValueError(f"{item!r}: seconds must be in (0, 3600]")
        out.append(Segment(name, s))
    if not out:
        raise ValueError("empty script")
    return out


@dataclass
class SimOptions:
    seed: int = 0
    start: float = 1_750_000_000.0
    body_scale: float = 1.0
    body: str | None = None  # one measured wearer's medians (person1..person4) instead of the pooled ones
    noise_m: float = 0.02
    outlier_rate: float = 0.01
    dropout_rate: float = 0.02
    garbage_rate: float = 0.005
    link_drop_rate: float = 0.0  # per second: a short silence of all pairs (0.4-1.2 s)
    banner: bool = True
    # (posture, share): this body's standby lies share of the way to its posture, a wearer whose
    # standby the model may read as that posture (``chain.misread_standby`` on recordings)
    standby_toward: tuple[str, float] | None = None


def _cycle(pairs: list[tuple[int, int]]) -> list[tuple[int, int]]:
    seq = []
    for p in pairs:
        seq.append(p)
    for p in pairs:
        if p in _DOUBLE:
            seq.append(p)
    return seq


def simulate(segments: list[Segment], output: str | Path, options: SimOptions | None = None,
             header: dict[str, str] | None = None, *, force: bool = False) -> dict[str, Any]:
    """Write the .uwblog (``force``: over one already there, else OutputError); return a
    summary (lines, per-posture truth intervals)."""
    o = options or SimOptions()
    rng = np.random.default_rng(o.seed)
    g = geometry()
    pairs = [tuple(int(x) for x in p.split("-")) for p in g["pairs"]]
    pairs2: list[tuple[int, int]] = [(a, b) for a, b in pairs]
    idx = {p: i for i, p in enumerate(pairs2)}
    order = _cycle(pairs2)
    dt = CYCLE_S / len(order)

    def centre(posture: str) -> np.ndarray:
        p = g["postures"][posture]
        med = p["wearer_medians"][o.body] if o.body else p["median"]
        out: np.ndarray = np.asarray(med, float) * o.body_scale
        if posture == "standby" and o.standby_toward is not None:
            toward, share = o.standby_toward
            out = out + share * (centre(toward) - out)
        return out

    spread = {k: np.asarray(v["within_wearer_std"], float) for k, v in g["postures"].items()}
    truth = []
    t = o.start
    hdr = {"simulated": "uwbposed simulate", "seed": str(o.seed), **(header or {})}
    hdr["script"] = ",".join(f"{s.posture}:{s.seconds:g}" for s in segments)
    hdr["start"] = f"{o.start + (0.3 if o.banner else 0.0):.6f}"  # where the first segment starts
    n_lines = 0
    with UwblogWriter(output, hdr, force=force) as w:
        if o.banner:
            w.write(t, "Singled Sided Two Way Ranging Listener Example")
            for _ in range(3):
                t += 0.1
                w.write(t, "-")
        prev = centre(segments[0].posture)
        sway = np.zeros(len(pairs2))
        silent_until = -1.0
        for seg in segments:
            target = centre(seg.posture)
            seg_start, seg_end = t, t + seg.seconds
            truth.append({"posture": seg.posture, "start": round(seg_start, 6), "end": round(seg_end, 6)})
            while t < seg_end:
                # Move from the previous posture to this one over the first moments of the segment.
                a = min(1.0, (t - seg_start) / _TRANSITION_S)
                base = prev + (target - prev) * a
                sway = 0.97 * sway + rng.normal(0, 0.25, len(pairs2)) * spread[seg.posture] * 0.35
                if o.link_drop_rate and t > silent_until and rng.random() < o.link_drop_rate * CYCLE_S:
                    silent_until = t + rng.uniform(0.4, 1.2)
                for p in order:
                    t += dt
                    if t < silent_until:
                        continue
                    if rng.random() < o.garbage_rate:
                        w.write(t, _garbage(rng, p))
                        n_lines += 1
                    if rng.random() < o.dropout_rate:
                        continue
                    i = idx[p]
                    d = base[i] + sway[i] + rng.normal(0, o.noise_m)
                    if rng.random() < o.outlier_rate:
                        d += rng.uniform(0.3, 1.5)
                    d = max(0.0, round(d, 2))
                    d2 = d if rng.random() > 0.1 else max(0.0, round(d + rng.choice([-0.01, 0.01]), 2))
                    # The listener prints the responder first; either order appears on the port.
                    r, s = (p[1], p[0]) if rng.random() < 0.5 else p
                    w.write(t, f"{r};{s};{d:.2f};{d2:.2f};0.00;0.00")
                    n_lines += 1
            prev = target
    return {"lines": n_lines, "truth": truth, "start": o.start, "end": t}


def bodies() -> list[str]:
    """The measured wearers whose geometry ``SimOptions.body`` can take."""
    return sorted(next(iter(geometry()["postures"].values()))["wearer_medians"])


def simulate_enrollment(folder: str | Path, seconds: float, options: SimOptions | None = None,
                        wearer: str | None = None, postures: tuple[str, ...] = POSTURES, *,
                        force: bool = False) -> list[Path]:
    """One labelled recording per posture, ``<folder>/<posture>.uwblog``, as ``uwbposed record
    --label`` writes them (``uwbposed enroll`` takes the folder's files): one after the other in
    time, each with its own seed."""
    o = options or SimOptions()
    out = Path(folder)
    for posture in postures:  # every file refused before any is written
        outputs.check(out / f"{posture}.uwblog", force)
    out.mkdir(parents=True, exist_ok=True)
    paths, start = [], o.start
    for i, posture in enumerate(postures):
        path = out / f"{posture}.uwblog"
        header = {"label": posture, **({"wearer": wearer} if wearer else {})}
        info = simulate([Segment(posture, seconds)], path, replace(o, seed=o.seed + i, start=start), header,
                        force=force)
        start = info["end"] + 1.0
        paths.append(path)
    return paths


def _garbage(rng: np.random.Generator, p: tuple[int, int]) -> str:
    kind = rng.integers(4)
    if kind == 0:
        return f"RESET {p[0]} {p[1]}, ori {p[0]} des {p[1]} pos {int(rng.integers(18))}"
    if kind == 1:
        return f"{p[1]};{p[0]};1."  # a cut line
    if kind == 2:
        return "".join(chr(int(c)) for c in rng.integers(0x21, 0x7E, int(rng.integers(1, 12))))
    return "\\xff\\xfe\\x9a"  # undecodable bytes, as backslashreplace writes them


def truth_at(truth: list[dict[str, Any]], t: float) -> str | None:
    for seg in truth:
        if seg["start"] <= t < seg["end"]:
            return str(seg["posture"])
    return None


def truth_from_header(header: dict[str, str]) -> list[dict[str, Any]]:
    """Rebuild the truth intervals of a simulated log from its header (script and start)."""
    start = float(header.get("start", "nan"))
    segs = parse_script(header["script"])
    out, t = [], start
    for s in segs:
        out.append({"posture": s.posture, "start": t, "end": t + s.seconds})
        t += s.seconds
    return out
