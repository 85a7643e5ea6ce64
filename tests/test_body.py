"""The nodes on a body: frames no body gives are not read, and putting the nodes on starts anew.

Real parts: the bundled ONNX model (and copies of it with other body floors), frames of the
recorded bodies' own median ranges, and nodes "on a table": every range under 0.3 m.
"""

from __future__ import annotations

import asyncio
import io
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from structlog.testing import capture_logs

from tests.test_stance import RATE, _frames, _ranges, bundled
from uwbposed.config import parse_config
from uwbposed.devtools.simulate import SimOptions, parse_script, simulate
from uwbposed.model import DEFAULT_MODEL, ModelError, PostureModel
from uwbposed.service import Service
from uwbposed.stance import BODY_FLOOR_MIN_M, OFF_BODY_S, body_floors
from uwbposed.types import Frame, Prediction
from uwbposed.uwblog import UwblogWriter, open_uwblog


def _with_meta(src: Path, dst: Path, **meta: str | None) -> Path:
    """A copy of the model ``src`` with ``uwbposed.<key>`` metadata set (None: removed)."""
    import onnx

    m = onnx.load(str(src))
    props = {p.key: p.value for p in m.metadata_props}
    for k, v in meta.items():
        props.pop(f"uwbposed.{k}", None)
        if v is not None:
            props[f"uwbposed.{k}"] = v
    del m.metadata_props[:]
    for k, v in props.items():
        e = m.metadata_props.add()
        e.key, e.value = k, v
    onnx.save(m, str(dst))
    return dst


def _table(t0: float, seconds: float, seed: int = 1) -> list[Frame]:
    """Nodes lying together: every range 0.1-0.3 m."""
    rng = np.random.default_rng(seed)
    return [Frame(t0 + i / RATE, rng.uniform(0.1, 0.3, 10).astype(np.float32)) for i in range(round(seconds * RATE))]


def _shift(frames: list[Frame], t0: float) -> list[Frame]:
    return [Frame(t0 + f.t, f.values) for f in frames]


def test_floors_are_half_the_least_training_range_and_none_for_pairs_that_come_close() -> None:
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(1.0, 2.0, 5000), rng.uniform(0.1, 1.0, 5000)]).astype(np.float32)
    floors = body_floors(X)
    assert floors[0] == pytest.approx(0.5 * np.quantile(X[:, 0], 0.001), abs=1e-3) and floors[0] > 0.49
    assert floors[1] == 0.0  # half of 0.1 m is under BODY_FLOOR_MIN_M: no floor
    assert BODY_FLOOR_MIN_M == 0.3


@pytest.mark.parametrize("glitches", [1, 3])
def test_a_few_glitched_ranges_in_an_enrollment_do_not_take_a_floor_away(glitches: int) -> None:
    """Nine postures of 3 s are 405 frames, where the 0.1th percentile is the least range: a
    glitch or three (a range the firmware got wrong) must not be the floor."""
    rng = np.random.default_rng(1)
    X = rng.uniform(1.0, 2.0, (405, 2)).astype(np.float32)
    X[rng.choice(405, glitches, replace=False), 0] = 0.05
    clean = body_floors(X[X[:, 0] > 0.5])
    floors = body_floors(X)
    assert floors[0] > 0.49 and floors[0] == pytest.approx(clean[0], abs=0.02)
    assert floors[1] == pytest.approx(clean[1], abs=0.02)
    X[rng.choice(405, 40, replace=False), 0] = 0.05  # 40 frames: ranges this wearer's body gives
    assert body_floors(X)[0] == 0.0


@bundled
def test_the_bundled_model_knows_a_body_and_every_recorded_body_is_one() -> None:
    floors = PostureModel.load(DEFAULT_MODEL).info.body_floor
    assert floors is not None and sum(f > 0 for f in floors) >= 4
    for body in ("person1", "person2", "person3", "person4"):
        for posture, ranges in _ranges(body).items():
            assert all(r >= 1.5 * f for r, f in zip(ranges.tolist(), floors, strict=True)), (body, posture)


@bundled
def test_nodes_on_a_table_are_not_read_and_putting_them_on_takes_the_stance_there() -> None:
    stream = PostureModel.load(DEFAULT_MODEL).stream()
    assert stream.body is not None and stream.arming is not None
    table = _table(0.0, 5.0)
    worn, truth = _frames("person2", [("standby", 8.0), ("forward", 4.0), ("land", 4.0)])
    worn = _shift(worn, 5.0)
    out = [stream.push(f) for f in table]
    assert out == [None] * len(table)  # no posture from a table
    assert stream.body_state() == {"on_body": False, "off_frames": len(table)}
    assert [e.kind for e in stream.body.events] == ["off"]
    assert stream.body.events[0].t == pytest.approx(OFF_BODY_S - 1 / RATE)
    stance = stream.stance()
    assert stance is not None and stance["anchor_m"] is None  # nothing of the table was taken
    out = [stream.push(f) for f in worn]
    assert [e.kind for e in stream.body.events] == ["off", "on"]
    stance = stream.stance()
    assert stance is not None and stream.arming.armed
    assert abs(stance["anchor_m"] - float(_ranges("person2")["standby"][7])) < 0.05  # 4-5: the ankles
    got = [p.label if p else None for p in out]
    held = {posture: [g for g, w in zip(got, truth, strict=True) if w == posture][-30:] for posture in set(truth)}
    assert all(g == posture for posture, gs in held.items() for g in gs), held


@bundled
def test_a_short_glitch_is_skipped_without_starting_anew() -> None:
    stream = PostureModel.load(DEFAULT_MODEL).stream()
    frames, _ = _frames("person3", [("standby", 8.0)])
    for f in frames[:90]:
        stream.push(f)
    anchor = stream.stance()
    glitch = [Frame(f.t, np.full(10, 0.2, np.float32)) for f in frames[90:95]]
    assert [stream.push(f) for f in glitch] == [None] * 5
    rest = [stream.push(f) for f in frames[95:]]
    assert stream.body is not None and stream.body.events == [] and stream.body.on_body
    assert stream.stance() == anchor  # the same anchor, still confirmed
    assert rest[-1] is not None and rest[-1].label == "standby"


@bundled
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_push_and_push_many_agree_as_the_nodes_come_off_and_on(seed: int) -> None:
    model = PostureModel.load(DEFAULT_MODEL)
    a, _ = _frames("person1", [("standby", 6.0), ("up", 3.0)], seed)
    b, _ = _frames("person1", [("standby", 6.0), ("left", 3.0)], seed + 1)
    frames = [*_table(0.0, 2.0), *_shift(a, 2.0), *_table(11.0, 0.3, seed), *_table(11.3 + 1 / RATE, 2.0, seed),
              *_shift(b, 14.0)]
    one = model.stream()
    expect = [one.push(f) for f in frames]
    many = model.stream()
    rng = np.random.default_rng(seed)
    got: list[Prediction | None] = []
    i = 0
    while i < len(frames):
        n = int(rng.integers(1, 40))
        got += many.push_many(frames[i : i + n])
        i += n
    # (onnxruntime's batch and one-row kernels may differ in the last bits of a probability)
    assert [(p.t, p.label) if p else None for p in got] == [(p.t, p.label) if p else None for p in expect]
    assert [p.confidence if p else 0.0 for p in got] == pytest.approx([p.confidence if p else 0.0 for p in expect],
                                                                      abs=1e-6)
    assert one.body is not None and many.body is not None
    assert [(e.kind, e.t) for e in many.body.events] == [(e.kind, e.t) for e in one.body.events]
    assert [e.kind for e in one.body.events] == ["off", "on", "off", "on"]
    assert sum(p is not None for p in expect) > 100


def test_body_floors_in_a_model_are_checked_and_named(tmp_path: Path, tiny_model: Path) -> None:
    good = _with_meta(tiny_model, tmp_path / "good.onnx", body_floor_m=json.dumps([0.0] * 4 + [0.5] * 6))
    model = PostureModel.load(good)
    assert model.info.body_floor == (0.0,) * 4 + (0.5,) * 6 and model.stream().body is not None
    assert PostureModel.load(tiny_model).stream().body is None  # a model without floors: no check
    for bad in ("[0.5]", '"x"', json.dumps([-1.0] * 10), json.dumps([0.5] * 9 + [None])):
        path = _with_meta(tiny_model, tmp_path / "bad.onnx", body_floor_m=bad)
        with pytest.raises(ModelError, match=r"body_floor_m: want a list of 10 ranges"):
            PostureModel.load(path)


def _log_of(tmp_path: Path, parts: list[tuple[str, str, int]]) -> tuple[Path, list[float]]:
    """A log of simulated parts, one after the other: (script, body, seed); body "table": the
    listener's lines with every range 0.2 m (nodes lying together). Also each part's start."""
    lines: list[tuple[float, str]] = []
    starts = []
    for i, (script, body, seed) in enumerate(parts):
        part = tmp_path / f"part{i}.uwblog"
        simulate(parse_script(script), part, SimOptions(seed=seed, banner=False,
                                                        **({} if body == "table" else {"body": body})))
        got = [(ln.t, ln.text) for ln in open_uwblog(part).lines()]
        if body == "table":
            got = [(t, re.sub(r"^(\d+;\d+);[-0-9.]+;[-0-9.]+;", r"\1;0.20;0.20;", x)) for t, x in got]
        shift = (lines[-1][0] + 1 / RATE - got[0][0]) if lines else 0.0
        starts.append(got[0][0] + shift)
        lines += [(t + shift, x) for t, x in got]
    log = tmp_path / "log.uwblog"
    with UwblogWriter(log) as w:
        for t, text in lines:
            w.write(t, text)
    return log, starts


async def _run(log: Path, **posture: int) -> tuple[Service, list[tuple[float, str]], list[dict[str, Any]]]:
    cfg = parse_config({"source": {"replay": {"file": str(log), "speed": 0}}, "posture": posture,
                        "robots": [{"name": "c", "type": "console"}]})
    out = io.StringIO()
    with capture_logs() as logs:
        svc = Service(cfg, jsonl=out, model=PostureModel.load())
        assert await asyncio.wait_for(svc.run(), 120) == 0
    cmds = [(r["t"], r["command"]) for r in map(json.loads, out.getvalue().splitlines()) if "command" in r]
    return svc, cmds, logs


@bundled
async def test_the_service_says_the_nodes_are_off_and_moves_no_robot_until_they_are_on(tmp_path: Path) -> None:
    """A log that starts with the nodes lying together, then a wearer: no posture while they lie
    there, the log says so, and once they are worn the stance is taken there and the robot
    follows the wearer."""
    log, starts = _log_of(tmp_path, [("standby:5", "table", 3), ("standby:6,forward:5", "person4", 4)])
    svc, cmds, logs = await _run(log)
    (off,) = [e for e in logs if e["event"] == "nodes_off_body"]
    (on,) = [e for e in logs if e["event"] == "nodes_on_body"]
    assert off["pairs"] and on["t"] > off["t"]
    assert {c for t, c in cmds if t < on["t"]} <= {"hold"}
    assert any(c == "forward" and t > starts[1] + 6.0 for t, c in cmds), cmds[-5:]
    body = svc.status()["body"]
    assert body["on_body"] is True and body["off_frames"] >= 4 * RATE


@bundled
def test_an_enrolled_model_keeps_the_floors_lowered_to_the_wearers_own_frames() -> None:
    """A wearer whose own postures bring a wrist near an ankle (a posture of their own): the
    enrolled model's floor for that pair comes down to their frames; the others stay."""
    from uwbposed.training.enrollment import enrollment_metadata

    info = PostureModel.load(DEFAULT_MODEL).info
    assert info.body_floor is not None
    X = np.tile(_ranges("person1")["standby"], (500, 1))
    X[:250, 1] = 0.6  # wrist 2 to ankle 4 at 0.6 m in half their frames
    meta = enrollment_metadata(info, info.spec, "ann", {"estimator": "x"}, [], X=X)
    floors = json.loads(meta["uwbposed.body_floor_m"])
    assert floors[1] == pytest.approx(0.3) and floors[1] < info.body_floor[1]
    assert [f for j, f in enumerate(floors) if j != 1] == [f for j, f in enumerate(info.body_floor) if j != 1]


@bundled
async def test_nodes_taken_off_mid_motion_hold_the_robot_whatever_the_debouncer_remembers(tmp_path: Path) -> None:
    """A long debouncer window (n 40) still holds votes for forward when the nodes come off: at the
    off event its votes are void and the robot holds, until the nodes are worn again."""
    log, starts = _log_of(tmp_path, [("standby:6,forward:4", "person2", 5), ("standby:2", "table", 6),
                                     ("standby:6", "person2", 7)])
    _, cmds, logs = await _run(log, n=40, k=6, k_exit=2)
    (off,) = [e for e in logs if e["event"] == "nodes_off_body"]
    (on,) = [e for e in logs if e["event"] == "nodes_on_body"]
    assert any(c == "forward" for t, c in cmds if t < starts[1])  # it was moving
    assert {c for t, c in cmds if off["t"] <= t < on["t"] + 1.0} == {"hold"}, cmds
