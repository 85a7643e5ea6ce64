"""Arming: robots wait for the wearer's standby, its calibration, and a wrong stance anchor taken anew.

Real parts: the bundled ONNX model, frames of each recorded body's own median ranges, and a
simulated .uwblog replayed through the Service to a console robot.
"""

from __future__ import annotations

import asyncio
import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
from structlog.testing import capture_logs

from uwbposed.config import parse_config
from uwbposed.devtools.simulate import SimOptions, geometry, parse_script, simulate
from uwbposed.model import DEFAULT_MODEL, PostureModel
from uwbposed.service import Service
from uwbposed.stance import (
    ARM_S,
    AUTO_BIAS_MAX,
    BIAS_MARGIN,
    NARROW_M,
    REANCHOR_M,
    Arming,
    calibrate,
    least_bias,
    log_probs,
)
from uwbposed.types import Frame, Prediction, pairs_of

RATE = 15.0
bundled = pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no bundled models/default.onnx")


def _arming(probs: dict[str, float] | None = None) -> Arming:
    """An Arming over three classes whose model reads every row with ``probs``."""
    classes = ("standby", "takeoff", "land")
    p = np.array([[probs.get(c, 0.0) for c in classes]] if probs else [[0.8, 0.1, 0.1]], np.float32)
    return Arming.for_rate(RATE, classes, 0.5, lambda F: np.repeat(p, len(F), axis=0), 0, 1.0)


def _steps(a: Arming, n: int, *, t0: float = 0.0, raw: float = 0.40, anchor: float = 0.40, taking: bool = False,
           values: npt.NDArray[np.float32] | None = None, label: int = 0) -> list[float | None]:
    v = np.full(10, 1.0, np.float32) if values is None else values
    return [a.step(t0 + i / RATE, np.zeros(3, np.float32), raw, v, 0.0 if label == 0 else 2.9, label, 0.9, taking,
                   anchor, False) for i in range(n)]


def test_arming_on_a_steady_standby_and_its_calibration() -> None:
    """Three steady seconds after the anchor is taken arm the wearer: with no calibration where
    standby already reads right, and with the least standby shift (plus the margin) where the
    model reads it as takeoff; never on unsteady ranges, never past the automatic cap."""
    a = _arming()
    assert a.frames == 45 and a.narrow_frames == 15
    _steps(a, 44, taking=True)
    assert not a.armed  # the anchor is still being taken
    _steps(a, 1, t0=44 / RATE)
    assert a.armed and a.how == "auto" and a.bias == 0.0 and [e.kind for e in a.events] == ["armed"]
    # read as takeoff (0.6 against standby 0.3): armed with log(0.6/0.3) + margin
    b = _arming({"standby": 0.3, "takeoff": 0.6, "land": 0.1})
    _steps(b, 45)
    assert b.armed and b.bias == pytest.approx(math.log(2) + BIAS_MARGIN, abs=1e-3)
    # far down the model's classes: not a standby the automatic arming may take
    c = _arming({"standby": 0.01, "takeoff": 0.98, "land": 0.01})
    _steps(c, 200)
    assert not c.armed and math.log(98) > AUTO_BIAS_MAX
    # ranges that move (half the pairs by 0.5 m): no arming however standby reads
    d = _arming()
    rng = np.random.default_rng(0)
    for i in range(100):
        d.step(i / RATE, np.zeros(3, np.float32), 0.4, (1 + 0.5 * rng.random(10)).astype(np.float32),
               0.0, 0, 0.9, False, 0.4, False)
    assert not d.armed


def test_calibration_never_makes_another_class_more_likely() -> None:
    rng = np.random.default_rng(1)
    p = rng.dirichlet(np.ones(9), 200).astype(np.float32)
    for bias in (0.0, 0.5, 3.0):
        q = calibrate(p, 0, bias)
        assert np.all(q[:, 1:] <= p[:, 1:] + 1e-7) and q.sum(axis=1) == pytest.approx(1.0, abs=1e-5)
    assert least_bias(log_probs(p), 0) >= 0.0
    # the least bias does what it says: ARM_SHARE of the rows read standby once added
    b = least_bias(log_probs(p), 0)
    assert np.mean(np.argmax(calibrate(p, 0, b), axis=1) == 0) >= 0.95


def test_the_operator_arms_refuses_with_a_reason_and_disarms() -> None:
    """``arm`` takes the next three seconds (a new anchor from them): armed at their end if steady;
    refused, with the reason, when the ranges move or too few frames come; ``disarm`` and narrow
    ankles take the arming back."""
    a = _arming({"standby": 0.2, "takeoff": 0.7, "land": 0.1})
    a.auto = False
    _steps(a, 100)
    assert not a.armed  # no automatic arming
    a.request()
    assert a.pending and a.begin(100 / RATE)
    _steps(a, 46, t0=100 / RATE)
    assert a.armed and a.how == "operator" and a.bias == pytest.approx(math.log(3.5) + BIAS_MARGIN, abs=1e-3)
    a.disarm(10.0, "the operator disarmed")
    assert not a.armed and a.bias == 0.0 and a.events[-1].kind == "disarmed"
    a.request()
    assert a.begin(200 / RATE)
    _steps(a, 10, t0=200 / RATE)
    _steps(a, 1, t0=203.1 / RATE + ARM_S)  # a gap: few frames came
    assert not a.armed and a.events[-1].kind == "refused" and "frames" in (a.refusal or "")
    a.request()
    a.begin(400 / RATE)
    rng = np.random.default_rng(0)
    for i in range(46):
        a.step(400 / RATE + i / RATE, np.zeros(3, np.float32), 0.4, (1 + 0.5 * rng.random(10)).astype(np.float32),
               0.0, 0, 0.9, False, 0.4, False)
    assert not a.armed and "not steady" in (a.refusal or "")
    # armed, then ankles held 0.2 m inside the anchor for a second: disarmed, the anchor moved
    b = _arming()
    _steps(b, 45)
    assert b.armed
    out = _steps(b, 15, t0=3.0, raw=0.40 - NARROW_M - 0.05, anchor=0.40)
    assert out[-1] == pytest.approx(0.40 - NARROW_M - 0.05) and not b.armed
    assert [e.kind for e in b.events][-2:] == ["reanchored", "disarmed"]
    assert REANCHOR_M < NARROW_M


def _ranges(body: str) -> dict[str, npt.NDArray[np.float32]]:
    g = geometry()
    cols = [g["pairs"].index(f"{a}-{b}") for a, b in pairs_of((2, 3, 4, 5, 6))]
    return {p: np.asarray(v["wearer_medians"][body], np.float32)[cols] for p, v in g["postures"].items()}


def _frames(body: str, script: list[tuple[str, float]], seed: int = 0) -> tuple[list[Frame], list[str]]:
    rng = np.random.default_rng(seed)
    ranges = _ranges(body)
    frames, truth = [], []
    t = 0.0
    for posture, seconds in script:
        for _ in range(round(seconds * RATE)):
            frames.append(Frame(t, (ranges[posture] + rng.normal(0, 0.01, 10)).astype(np.float32)))
            truth.append(posture)
            t += 1 / RATE
    return frames, truth


def _majority(labels: list[str | None]) -> str | None:
    return max(set(labels), key=labels.count)


@bundled
@pytest.mark.parametrize("body", ["person1", "person2", "person3", "person4"])
def test_a_stream_started_in_forward_waits_for_standby_then_reads_forward_as_forward(body: str) -> None:
    """The daemon started while the wearer holds forward: the anchor is taken on forward's wide
    stance. Nothing but standby comes out until the model recognises standby; that standby moves
    the anchor to the wearer's own; then land, forward and takeoff read as themselves (anchored
    on forward, this forward reads as feet together, which the model takes for land)."""
    model = PostureModel.load()
    stream = model.stream()
    script = [("forward", 4), ("standby", 4), ("land", 3), ("forward", 3), ("takeoff", 3)]
    frames, truth = _frames(body, script)
    preds = [stream.push(f) for f in frames]
    assert stream.arming is not None
    events = [e for e in stream.arming.events if e.kind != "reanchored" or e.because == "narrow"]
    assert [e.kind for e in events] == ["reanchored", "armed"], events
    wide, own = events[0].anchor, events[0].to
    assert own is not None and wide - own > REANCHOR_M  # narrower: the wearer's standby
    armed_at = events[1].t
    before = {p.label for f, p in zip(frames, preds, strict=True) if p is not None and f.t < armed_at}
    assert before <= {"standby"}
    stance = stream.stance()
    assert stance is not None and stance["anchor_m"] == pytest.approx(events[1].anchor, abs=0.001)
    assert abs(events[1].anchor - own) <= 0.1
    window, start = model.info.spec.window, 0
    for posture, seconds in script:
        n = round(seconds * RATE)
        if start > truth.index("land") - 1:  # after the standby
            seg = [p.label if p else None for p in preds[start + window : start + n]]
            assert _majority(seg) == posture, (posture, seg)
        start += n


@bundled
def test_push_and_push_many_agree_through_a_reanchor() -> None:
    """In chunks of any size (a replay) or frame by frame (live): the same predictions, the same
    watch events and the same stance, though the anchor moves inside a chunk."""
    model = PostureModel.load()
    script = [("backward", 4), ("standby", 4), ("land", 2), ("forward", 3), ("standby", 4), ("up", 2)]
    frames, _ = _frames("person2", script, seed=3)
    one = model.stream()
    single = [one.push(f) for f in frames]
    rng = np.random.default_rng(7)
    for _ in range(3):
        many = model.stream()
        out: list[Prediction | None] = []
        i = 0
        while i < len(frames):
            n = int(rng.integers(1, 80))
            out.extend(many.push_many(frames[i : i + n]))
            i += n
        # (onnxruntime's batches may differ from a single row in a confidence's last bits)
        assert [(p.t, p.label) if p else None for p in out] == [(p.t, p.label) if p else None for p in single]
        assert [p.confidence if p else 0.0 for p in out] == pytest.approx(
            [p.confidence if p else 0.0 for p in single], abs=1e-5)
        assert many.arming is not None and one.arming is not None
        assert many.arming.events == one.arming.events and many.stance() == one.stance()
        assert many.arming_state() == one.arming_state()
    assert [e.kind for e in one.arming.events][:2] == ["reanchored", "armed"]


@bundled
def test_a_reset_disarms_and_the_operator_arms_on_the_next_seconds() -> None:
    """A reconnected source (reset) disarms: only standby comes out until the wearer is armed
    again; the operator's arming (``arm``, as ``ctl arm``) takes the anchor from the next seconds."""
    model = PostureModel.load()
    stream = model.stream()
    frames, _ = _frames("person4", [("standby", 5)])
    stream.push_many(frames)
    assert stream.arming_state()["armed"]  # type: ignore[index]
    stream.reset(5.0, "the source reconnected")
    assert not stream.arming_state()["armed"]  # type: ignore[index]
    land, _ = _frames("person4", [("land", 3)])
    assert all(p is None for p in stream.push_many([Frame(f.t + 10, f.values) for f in land]))
    stream = model.stream(auto_arm=False)
    stream.push_many(frames)
    assert not stream.arming_state()["armed"]  # type: ignore[index]
    assert stream.arm() and stream.arming_state()["pending"]  # type: ignore[index]
    later, _ = _frames("person4", [("standby", 4)])
    stream.push_many([Frame(f.t + 20, f.values) for f in later])
    state = stream.arming_state()
    assert state is not None and state["armed"] and state["how"] == "operator"


def _commands(out: io.StringIO) -> list[tuple[float, str]]:
    return [(r["t"], r["command"]) for r in map(json.loads, out.getvalue().splitlines()) if "command" in r]


async def _replay(tmp_path: Path, script: str, options: SimOptions
                  ) -> tuple[dict[str, Any], Service, io.StringIO, list[dict[str, Any]]]:
    """A simulated log of ``script`` through the whole daemon, flat out, to a console robot: the
    log's summary, the service, its JSONL and its log lines."""
    log = tmp_path / "replay.uwblog"
    info = simulate(parse_script(script), log, options)
    cfg = parse_config({"source": {"replay": {"file": str(log), "speed": 0}},
                        "robots": [{"name": "c", "type": "console"}]})
    out = io.StringIO()
    with capture_logs() as logs:
        svc = Service(cfg, jsonl=out, model=PostureModel.load())
        assert await asyncio.wait_for(svc.run(), 120) == 0
    return info, svc, out, logs


@bundled
async def test_the_service_started_in_forward_never_lands_it(tmp_path: Path) -> None:
    """The whole daemon on a replayed log that starts in forward: the robot holds until the
    wearer's standby is recognised (logged: the anchor moved, then confirmed), then flies the
    wearer's postures; its forward is never a land."""
    info, _, out, logs = await _replay(tmp_path, "forward:5,standby:5,forward:5,land:5,forward:5",
                                       SimOptions(seed=2, body="person3"))
    events = [e for e in logs if e["event"] in ("stance_reanchored", "armed")]
    # moved (by the narrow ankles, then by the recognised standby, or at once), then armed
    assert {e["event"] for e in events[:-1]} == {"stance_reanchored"} and events[-1]["event"] == "armed"
    assert events[-1]["anchor_m"] < events[0]["anchor_m"] - REANCHOR_M, events
    segments = info["truth"]
    standby_end = segments[1]["end"]
    cmds = _commands(out)
    moves_before = {c for t, c in cmds if t < segments[1]["start"]}
    assert moves_before <= {"hold"}, moves_before
    lands = [t for t, c in cmds if c == "land"]
    assert lands and all(segments[3]["start"] <= t < segments[3]["end"] + 1.0 for t in lands), (lands, segments)
    assert any(c == "forward" and t > standby_end for t, c in cmds)


@bundled
async def test_a_wearer_never_in_standby_holds_every_robot_and_is_told(tmp_path: Path) -> None:
    """No standby at all (the daemon started, and stayed, with the wearer in forward): every
    robot holds the whole time, and the log says every 30 s of frames what it waits for."""
    _, svc, out, logs = await _replay(tmp_path, "forward:70", SimOptions(seed=4, body="person2"))
    assert {c for _, c in _commands(out)} == {"hold"}
    waiting = [e for e in logs if e["event"] == "not_armed" and "waited_s" in e]
    assert [round(e["waited_s"]) for e in waiting] == [30, 60], waiting
    assert "ctl arm" in waiting[0]["detail"]
    assert svc.pipeline.stream is not None and svc.pipeline.stream.arming_state()["armed"] is False  # type: ignore[index]
    assert "ctl arm" in (svc.status()["robots"]["c"]["waiting"] or "")


@bundled
async def test_a_wearer_whose_standby_reads_as_takeoff_is_armed_and_never_launches(tmp_path: Path) -> None:
    """A simulated body whose standby lies half way to their takeoff (the bundled model reads
    four in ten of its frames as takeoff): armed within 8 s on the calibration, every standby
    holds the drone still, and the wearer's takeoff still takes off."""
    info, svc, out, logs = await _replay(
        tmp_path, "standby:12,takeoff:6,standby:8,left:6,standby:8,takeoff:6,standby:8",
        SimOptions(seed=1, body="person1", standby_toward=("takeoff", 0.5)))
    armed = [e for e in logs if e["event"] == "armed"]
    assert armed and armed[0]["t"] - info["start"] <= 8.0, armed
    assert armed[0]["calibration"] != "standby +0.00"
    segments = info["truth"]
    cmds = _commands(out)
    takeoffs = [t for t, c in cmds if c == "takeoff"]
    in_takeoff = [s for s in segments if s["posture"] == "takeoff"]
    assert takeoffs and all(any(s["start"] <= t < s["end"] + 1.0 for s in in_takeoff) for t in takeoffs), (
        takeoffs, segments)
    assert svc.status()["arming"]["calibration"]["standby"] > 0
