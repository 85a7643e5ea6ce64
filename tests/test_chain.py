"""The whole chain as the yardstick: logs, the runner's rule, offline = Service, the scores.

Simulated wearers only (``uwbposed.devtools.simulate`` with each measured wearer's geometry): no ../shared.
"""

from __future__ import annotations

import asyncio
import itertools
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from uwbposed.clock import VirtualClock, settle
from uwbposed.devtools.simulate import Segment, SimOptions, simulate
from uwbposed.model import PostureModel
from uwbposed.posture import PostureConfig
from uwbposed.robots.console import ConsoleConfig, ConsoleRobot
from uwbposed.robots.runner import PostureMailbox, RobotRunner
from uwbposed.sources.tiers import TiersFormat
from uwbposed.training import chain, evaluate, models, ours
from uwbposed.training.bags import read_uwblog_recording
from uwbposed.training.dataset import BODY_NODES, Dataset, frames_dataset
from uwbposed.types import POSTURES, Posture
from uwbposed.uwblog import open_uwblog

SIM_WEARERS = ("person1", "person2", "person3")
RECORDING_S = 17.0  # a log's stretch (12 s) from 4 s in, and a little room


def sim_dataset(folder: Path, wearers: Sequence[str] = SIM_WEARERS, seconds: float = RECORDING_S) -> Dataset:
    """One recording per wearer and posture, each wearer with their own measured geometry."""
    folder.mkdir(parents=True, exist_ok=True)
    recs = []
    for wi, w in enumerate(wearers):
        for pi, posture in enumerate(POSTURES):
            path = folder / f"{w}-{posture}.uwblog"
            simulate([Segment(posture, seconds)], path,
                     SimOptions(seed=100 * wi + pi, body=w, body_scale=1.0 + 0.03 * wi, banner=False),
                     header={"label": posture, "wearer": w})
            recs.append(read_uwblog_recording(path))
            path.unlink()
    return frames_dataset(recs, BODY_NODES)


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    return sim_dataset(tmp_path_factory.mktemp("sim"))


@pytest.fixture(scope="module")
def fold_model(sim: Dataset, tmp_path_factory: pytest.TempPathFactory) -> PostureModel:
    """ours trained without person3, exported as the daemon loads it (threshold in its metadata)."""
    train = sim.subset(sim.wearer != "person3")
    fitted = models.fit("ours", train)
    assert fitted.min_confidence is not None
    return evaluate.export_model(fitted, train, tmp_path_factory.mktemp("m") / "fold.onnx", "ours (test fold)")


def test_logs_are_the_wearers_frames_in_shuffled_orders(sim: Dataset, tmp_path: Path) -> None:
    logs = chain.logs(sim, "person2", orders=3)
    assert len(logs) == 3
    orders = [[s.posture for s in lg.segments] for lg in logs]
    assert len({tuple(o) for o in orders}) == 3  # three different orders
    for o in orders:
        assert o[0] == "standby" and sorted(o) == sorted(list(POSTURES) * chain.REPEATS)
        assert all(a != b for a, b in itertools.pairwise(o))
    lg = logs[0]
    frames = lg.frames()
    # One frame a tick, the whole log (the last tick's closes with a later line, as live), each
    # segment its recording's own frames from skip_s on.
    assert len(frames) == round(lg.duration_s * sim.rate_hz) - 1
    for seg in lg.segments:
        rec = sim.subset(sim.segment == seg.recording)
        assert sim.classes[int(rec.y[0])] == seg.posture and seg.offset_s >= chain.SKIP_S
        got = np.array([f.values for f in frames if seg.start <= f.t < seg.end - 1e-9])
        lo = rec.t[0] + seg.offset_s
        want = rec.X[(rec.t >= lo - 1e-9) & (rec.t < lo + chain.SECONDS - 1e-9)]
        assert len(got) == len(want) - (seg is lg.segments[-1])
        np.testing.assert_array_equal(got, np.round(want[: len(got)].astype(np.float64), 4).astype(np.float32))
    assert lg.truth([lg.segments[3].start + 0.1]) == [lg.segments[3].posture]
    assert lg.truth([lg.segments[-1].end + 1]) == [None]
    # The log: the listener's lines and garbage; the parser makes the same samples of it.
    log = lg.write(tmp_path / "s.uwblog")
    fmt = TiersFormat()
    samples = [s for ln in open_uwblog(log).lines() if (s := fmt.parse(ln.t, ln.text)) is not None]
    assert sum(fmt.skipped.values()) > 0 and len(set(fmt.skipped)) >= 4
    assert samples == lg.samples()


def test_offline_chain_equals_the_service_replay(sim: Dataset, fold_model: PostureModel, tmp_path: Path) -> None:
    """The daemon (lines -> parser -> assembler -> ONNX -> debouncer -> runner -> console robot)
    and the chain's deterministic parts offline give the same labels, states and commands."""
    lg = chain.logs(sim, "person3", orders=1)[0]
    for cfg in (PostureConfig(), PostureConfig(n=4, k=2, k_exit=1, hold_s=0.0, long_hold_s=0.3, min_confidence=0.9)):
        off = chain.offline(lg, fold_model, cfg)
        svc = chain.service_replay(lg, fold_model, cfg, tmp_path)
        assert len(svc.t) == len(off.t) > 0
        assert chain.same(off, svc)
        assert any(c not in (chain.SAFE_ACTION,) for _, c in svc.commands)
    sc = chain.score(lg, svc)
    assert 0 <= sc.state_accuracy <= 1 and sc.settled_frames > 0


def test_the_model_threshold_is_the_chains_when_the_config_sets_none(sim: Dataset, fold_model: PostureModel) -> None:
    lg = chain.logs(sim, "person3", orders=1)[0]
    thr = fold_model.info.min_confidence
    assert thr is not None
    a = chain.offline(lg, fold_model, PostureConfig())
    b = chain.offline(lg, fold_model, PostureConfig(min_confidence=thr))
    c = chain.offline(lg, fold_model, PostureConfig(min_confidence=1.0))
    assert a.state == b.state and a.state != c.state and set(c.state) == {None}


async def _real_runner(start: float, times: Sequence[float], states: Sequence[str | None]) -> list[tuple[float, str]]:
    """The real RobotRunner on a replay clock, fed as the Pipeline feeds it."""
    clock = VirtualClock(start)
    sent: list[tuple[float, str]] = []
    robot = ConsoleRobot(ConsoleConfig(**{k: v for k, v in chain.ROBOT.items() if k != "type"}),
                         lambda c: sent.append((clock.now(), c)))
    mb = PostureMailbox()
    runner = RobotRunner(robot, clock, mb)
    task = asyncio.create_task(runner.run())
    await runner.first_attempt.wait()
    prev: object = object()
    for t, s in zip(times, states, strict=True):
        if not clock.advance_nowait(t):
            await clock.advance(t)
        mb.put(Posture(t, s, s, 0.9), clock.now())
        if s != prev:
            await settle()
        prev = s
    mb.stop()
    await task
    last = times[-1] if times else start
    return [(t, c) for t, c in sent if t <= last + 1e-9]


@given(runs=st.lists(st.tuples(st.sampled_from([None, "standby", "up", "takeoff", "land", "left"]),
                               st.integers(1, 260)), min_size=1, max_size=12))
@settings(max_examples=60, deadline=None)
@example(runs=[("up", 20), (None, 250), ("left", 10), (None, 200), ("land", 30), (None, 220)])
def test_the_runners_rule_is_the_runner(runs: list[tuple[str | None, int]]) -> None:
    """chain.runner_commands gives the real runner's commands, re-sends, unsure spells past the
    fail-safe (2 s) and its land (10 s later) included."""
    start = 1_750_000_000.0
    times, states = [], []
    k = round(start * 15) + 1
    for s, n in runs:
        for _ in range(n):
            times.append(k / 15)
            states.append(s)
            k += 1
    for s in ("up",):  # make sure a move comes before a long unsure spell in some runs
        if runs[0][0] is None and len(runs) > 1:
            states[0] = s
    got = chain.runner_commands(start, times, states)
    real = asyncio.run(_real_runner(start, times, states))
    assert [(round(t, 6), c) for t, c in got] == [(round(t, 6), c) for t, c in real]


def test_fail_safe_land_is_counted_as_spurious() -> None:
    start = 1_750_000_000.0
    times = [start + i / 15 for i in range(15 * 20)]
    states: list[str | None] = ["up"] * 30 + [None] * (len(times) - 30)
    cmds = chain.changes(chain.runner_commands(start, times, states))
    assert [c for _, c in cmds] == ["hold", "up", "hold", "land", "hold"]
    t_land = next(t for t, c in cmds if c == "land")
    assert 12.0 <= t_land - times[30] <= 12.2  # unsure 2 s, then 10 s of stall
    real = chain.changes(asyncio.run(_real_runner(start, times, states)))
    assert [(round(t, 6), c) for t, c in real] == [(round(t, 6), c) for t, c in cmds]
    lg = chain.ChainLog("w", 0, [chain.Segment("up", start, start + 20.0, 0, 0.0)], np.array([start]),
                         np.zeros(1, np.int64), np.zeros(1, np.int64), np.zeros(1), BODY_NODES, 15.0)
    run = chain.ChainRun(times, ["up"] * len(times), [0.9] * len(times), states, cmds)
    sc = chain.score(lg, run)
    assert sc.spurious_costly == 1 and sc.command_latency == {0: 0.0} and sc.state_latency == {0: 0.0}
    assert sc.missed == [] and sc.wrong_entries == 0
    # From 1.5 s in (frame 23 on): 'up' up to frame 29, then unsure.
    assert sc.state_accuracy == pytest.approx(7 / (len(times) - 23), abs=1e-9)


def test_evaluate_runs_the_whole_chain(sim: Dataset, tmp_path: Path) -> None:
    from uwbposed.training import evaluate, report

    cfg = evaluate.EvalConfig(models=("ours", "mlp"), noise=False, ablation=False, latency=False, n_jobs=1,
                              chain_orders=1)
    results = evaluate.evaluate(sim, cfg)
    ch = results["chain"]
    assert ch["service_matches_offline"] is True
    assert set(ch["models"]) == {"ours, fixed", "ours, nested", "mlp, defaults", evaluate.MISREAD_ROW}
    assert set(ch["enrolled"]) == set(SIM_WEARERS)
    for w in SIM_WEARERS:
        r = ch["models"]["ours, fixed"]["runs"][w]
        assert 0 <= r["state_accuracy"] <= 1 and r["segments"] == 18
        assert ch["models"]["ours, fixed"]["min_confidence"][w] == ours.OURS_MIN_CONFIDENCE
        assert ch["enrolled"][w]["min_confidence"] is not None
        assert ch["models"]["mlp, defaults"]["min_confidence"][w] is None  # no threshold of its own: 0.6
        assert ch["differing"]["ours, nested"][w] == {"frames": 0, "commands": 0}
        # the wearer whose standby the fold reads half as takeoff: moved part of the way there
        assert 0 < ch["models"][evaluate.MISREAD_ROW]["share"][w] < 1
        assert ch["models"][evaluate.MISREAD_ROW]["runs"][w]["segments"] == 18
    results["meta"]["command"] = "uwbposed evaluate (test)"
    text = report.write_report(results, tmp_path / "rep").read_text()
    assert "## The whole chain" in text and "| ours, fixed | person1 |" in text
    json.dumps(results)


def test_ours_selects_on_the_whole_chain(sim: Dataset) -> None:
    """Nested choice on simulated wearers: from the grids, the temperature fitted on untempered
    inner fits, the final fit's probabilities those logits divided by it."""
    import dataclasses

    choice = ours.select(sim, quick=True)
    assert (choice.window, choice.c) == (ours.OURS_WINDOW, ours.OURS_C)
    assert choice.temperature in ours.TEMPERATURES and choice.min_confidence in ours.THRESHOLDS
    grid = [p.model_dump(exclude={"min_confidence"}) for p in ours.POSTURE_GRID]
    assert PostureConfig(**choice.posture).model_dump(exclude={"min_confidence"}) in grid
    assert choice.inner["wearers"] == list(SIM_WEARERS)
    assert len(choice.inner["candidates"]) == (len(ours.VETOES) + 1) * len(ours.HANDS) * 4
    spec, est = ours._fit(sim, choice, 0)
    _, raw = ours._fit(sim, dataclasses.replace(choice, temperature=1.0), 0)
    F, _ = ours.features(sim, spec)
    z = raw.decision_function(F) / choice.temperature
    p = np.exp(z - z.max(axis=1, keepdims=True))
    np.testing.assert_allclose(est.predict_proba(F), p / p.sum(axis=1, keepdims=True), rtol=1e-4, atol=1e-7)
