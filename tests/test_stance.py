"""The stance watch: robots wait for a recognised standby, and a wrong stance anchor is taken anew.

Real parts: the bundled ONNX model, frames of each recorded body's own median ranges, and a
simulated .uwblog replayed through the Service to a console robot.
"""

from __future__ import annotations

import asyncio
import io
import json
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
from uwbposed.stance import NARROW_M, REANCHOR_M, StanceWatch
from uwbposed.types import Frame, Prediction, pairs_of

RATE = 15.0
bundled = pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no bundled models/default.onnx")


def test_watch_confirms_on_standby_and_moves_a_far_anchor() -> None:
    """Three seconds of standby (nine in ten frames, at the model's confidence) confirm the anchor
    once the anchor is taken; a standby whose least ankle range is far from the anchor moves it;
    ankles held far narrower move it without any standby; clear() keeps the confirmation."""
    w = StanceWatch.for_rate(RATE, 0.5)
    assert w.frames == 45 and w.narrow_frames == 15
    t = 0.0
    for _ in range(60):  # standby while the anchor is being taken: no check yet
        assert w.step(t, True, 0.9, 0.40, True, 0.40) is None
        t += 1 / RATE
    assert not w.confirmed
    # the first row after the anchor: the last 45 rows were standby, near the anchor
    assert w.step(t, True, 0.9, 0.42, False, 0.40) is None
    assert w.confirmed and [e.kind for e in w.events] == ["confirmed"]
    # a standby 0.1 m narrower than the anchor, for the next check (45 rows later)
    moved = [w.step(t + i / RATE, i % 10 != 0, 0.9, 0.30, False, 0.40) for i in range(1, 46)]
    assert moved[:-1] == [None] * 44 and moved[-1] == pytest.approx(0.30)
    assert w.reanchors == 1 and w.events[-1].kind == "reanchored" and w.events[-1].anchor == 0.40
    # low confidence does not count: no check fires on unsure standby
    w2 = StanceWatch.for_rate(RATE, 0.5)
    assert all(w2.step(i / RATE, True, 0.3, 0.40, False, 0.40) is None for i in range(100))
    assert not w2.confirmed
    # ankles held 0.2 m inside the anchor for a second move it to their widest, model or not
    w3 = StanceWatch.for_rate(RATE, 0.5)
    out = [w3.step(i / RATE, False, 0.9, 0.60 - NARROW_M - 0.05 + 0.001 * i, False, 0.60) for i in range(15)]
    assert out[:-1] == [None] * 14 and out[-1] == pytest.approx(0.60 - NARROW_M - 0.05 + 0.014)
    assert not w3.confirmed and w3.reanchors == 1
    w.clear()
    assert w.confirmed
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
    assert stream.watch is not None
    events = stream.watch.events
    assert [e.kind for e in events] == ["reanchored", "confirmed"], events
    wide, own = events[0].anchor, events[0].to
    assert own is not None and wide - own > REANCHOR_M  # narrower: the wearer's standby
    confirmed_at = events[1].t
    before = {p.label for f, p in zip(frames, preds, strict=True) if p is not None and f.t <= confirmed_at}
    assert before <= {"standby"}
    assert stream.stance() == {"taking": False, "anchor_s": 3.0, "anchor_m": pytest.approx(own, abs=0.001),
                               "confirmed": True, "reanchors": 1}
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
        assert many.watch is not None and one.watch is not None
        assert many.watch.events == one.watch.events and many.stance() == one.stance()
    assert [e.kind for e in one.watch.events][:2] == ["reanchored", "confirmed"]


@bundled
def test_reset_starts_the_watch_over_and_a_requested_stance_keeps_it() -> None:
    """A reconnected source (reset) needs a recognised standby again; `ctl stance` (reanchor)
    takes the anchor anew but keeps the confirmation: the operator vouched for it."""
    model = PostureModel.load()
    stream = model.stream()
    frames, _ = _frames("person4", [("standby", 5)])
    stream.push_many(frames)
    assert stream.stance()["confirmed"]  # type: ignore[index]
    stream.reanchor()
    assert stream.stance()["confirmed"]  # type: ignore[index]
    stream.reset()
    assert not stream.stance()["confirmed"]  # type: ignore[index]
    land, _ = _frames("person4", [("land", 3)])
    assert all(p is None for p in stream.push_many([Frame(f.t + 10, f.values) for f in land]))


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
    events = [e for e in logs if e["event"] in ("stance_reanchored", "stance_confirmed")]
    # moved (by the narrow ankles, then by the recognised standby, or at once), then confirmed
    assert {e["event"] for e in events[:-1]} == {"stance_reanchored"} and events[-1]["event"] == "stance_confirmed"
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
    waiting = [e for e in logs if e["event"] == "stance_unconfirmed"]
    assert [round(e["waited_s"]) for e in waiting] == [30, 60], waiting
    assert "ctl stance" in waiting[0]["detail"]
    assert svc.pipeline.stream is not None and svc.pipeline.stream.stance()["confirmed"] is False  # type: ignore[index]
