"""The debouncer: unit tests of k-of-n and hysteresis, and hypothesis properties."""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from uwbposed.posture import Debouncer, PostureConfig
from uwbposed.types import POSTURES, Prediction

DT = 1 / 15  # the frame rate
COSTLY = ("takeoff", "land")
CHEAP = tuple(p for p in POSTURES if p not in COSTLY)

Frame = tuple[float, str | None, float]  # (t, label or None for no prediction, confidence)


def run(cfg: PostureConfig, frames: Sequence[Frame]) -> list[str | None]:
    d = Debouncer(cfg)
    out = []
    for t, label, conf in frames:
        pred = Prediction(t, label, conf) if label is not None else None
        out.append(d.push(t, pred).state)
    return out


def frames_of(labels: Sequence[str | None], conf: float = 0.9, t0: float = 0.0) -> list[Frame]:
    return [(t0 + i * DT, label, conf) for i, label in enumerate(labels)]


# -- unit tests ------------------------------------------------------------------------------
def test_k_of_n_enters_on_the_kth_vote() -> None:
    cfg = PostureConfig(n=8, k=6, k_exit=3, hold_s=0.0)
    assert run(cfg, frames_of(["up"] * 6)) == [None] * 5 + ["up"]
    # Interleaved with other labels, six of the last eight still win.
    mixed = ["up", "up", "left", "up", "up", "down", "up", "up"]
    assert run(cfg, frames_of(mixed))[-1] == "up"
    assert run(cfg, frames_of(mixed[:-1]))[-1] is None


def test_hysteresis_keeps_the_state_down_to_k_exit() -> None:
    cfg = PostureConfig(n=8, k=6, k_exit=3, hold_s=0.2)
    states = run(cfg, frames_of(["up"] * 8 + ["left"] * 12))
    # After 5 "left": 3 "up" votes remain, still up; the 6th "left" drops it to unsure.
    assert states[8 + 4] == "up" and states[8 + 5] is None
    # "left" then needs its own hold_s (3 frames at 15 Hz) from when it reached k votes.
    assert states[8 + 5 + 2] is None and states[8 + 5 + 3] == "left"


def test_without_hold_a_posture_hands_over_directly() -> None:
    cfg = PostureConfig(n=8, k=6, k_exit=3, hold_s=0.0)
    states = run(cfg, frames_of(["up"] * 8 + ["left"] * 8))
    assert states[13] == "left" and None not in states[8:]


def test_takeoff_and_land_need_the_long_hold() -> None:
    cfg = PostureConfig(n=8, k=6, hold_s=0.2, long_hold_s=1.0)
    states = run(cfg, frames_of(["takeoff"] * 30))
    first = states.index("takeoff")
    # Votes reach k at frame 5 (t = 5 DT); entered one long hold later.
    assert first == 5 + 15
    states = run(cfg, frames_of(["up"] * 30))
    assert states.index("up") == 5 + 3


def test_low_confidence_and_missing_predictions_do_not_vote() -> None:
    cfg = PostureConfig(min_confidence=0.6, hold_s=0.0)
    assert set(run(cfg, frames_of(["up"] * 20, conf=0.59))) == {None}
    assert set(run(cfg, frames_of([None] * 20))) == {None}
    assert run(cfg, frames_of(["up"] * 20, conf=0.6))[-1] == "up"


def test_a_gap_in_the_frames_resets_to_unsure() -> None:
    cfg = PostureConfig(n=8, k=6, hold_s=0.0, gap_s=0.5)
    frames = frames_of(["up"] * 10)
    after_gap = [(frames[-1][0] + 0.6 + i * DT, "up", 0.9) for i in range(6)]
    states = run(cfg, frames + after_gap)
    assert states[9] == "up" and states[10:15] == [None] * 5 and states[15] == "up"


def test_config_rejects_impossible_votes() -> None:
    with pytest.raises(ValidationError, match=r"k \(9\) must not exceed n \(8\)"):
        PostureConfig(n=8, k=9)
    with pytest.raises(ValidationError, match=r"k_exit \(7\) must not exceed k \(6\)"):
        PostureConfig(n=8, k=6, k_exit=7)


# -- properties ------------------------------------------------------------------------------
@st.composite
def majority_configs(draw: st.DrawFn) -> PostureConfig:
    """Configs whose entry vote is a majority of the window (2k >= n), as the defaults are."""
    n = draw(st.integers(1, 20))
    k = draw(st.integers((n + 1) // 2, n))
    return PostureConfig(
        n=n, k=k, k_exit=draw(st.integers(0, k)),
        min_confidence=draw(st.sampled_from([0.0, 0.5, 0.6, 0.8])),
        hold_s=draw(st.sampled_from([0.0, 0.1, 0.2, 0.5])),
        long_hold_s=draw(st.sampled_from([0.5, 1.0, 1.5])),
        gap_s=0.5,
    )


def configs() -> st.SearchStrategy[PostureConfig]:
    return st.builds(
        lambda n, k_frac, exit_frac, conf, hold, long_hold: PostureConfig(
            n=n, k=max(1, round(n * k_frac)), k_exit=round(max(1, round(n * k_frac)) * exit_frac),
            min_confidence=conf, hold_s=hold, long_hold_s=long_hold),
        st.integers(1, 20), st.floats(0.05, 1.0), st.floats(0.0, 1.0), st.sampled_from([0.0, 0.6, 0.9]),
        st.sampled_from([0.0, 0.2, 0.4]), st.sampled_from([0.5, 1.0, 2.0]),
    )


labels = st.sampled_from((*POSTURES, None))
confidences = st.floats(0.0, 1.0)


@st.composite
def timed(draw: st.DrawFn, items: Sequence[tuple[str | None, float]]) -> list[Frame]:
    """Frames at 15 Hz with, now and then, a gap longer than gap_s."""
    t, out = 0.0, []
    for label, conf in items:
        t += DT if draw(st.integers(0, 30)) else draw(st.floats(0.4, 1.5))
        out.append((t, label, conf))
    return out


@st.composite
def bursty(draw: st.DrawFn, long_hold_s: float, n: int) -> list[Frame]:
    """A label flickering into takeoff/land: bursts shorter than long_hold_s, between runs of at
    least n frames of other (possibly unsure) predictions."""
    max_burst = max(0, int(long_hold_s / DT - 1e-9))  # bursts last less than long_hold_s
    items: list[tuple[str | None, float]] = []
    for _ in range(draw(st.integers(1, 8))):
        for _ in range(draw(st.integers(n, n + 20))):
            items.append((draw(st.sampled_from((*CHEAP, None))), draw(confidences)))
        costly = draw(st.sampled_from(COSTLY))
        items += [(costly, draw(st.floats(0.5, 1.0))) for _ in range(draw(st.integers(0, max_burst)))]
    return [(i * DT, lab, c) for i, (lab, c) in enumerate(items)]


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), cfg=majority_configs())
def test_bursts_shorter_than_the_long_hold_never_take_off_or_land(data: st.DataObject, cfg: PostureConfig) -> None:
    frames = data.draw(bursty(cfg.long_hold_s, cfg.n))
    assert not set(run(cfg, frames)) & set(COSTLY)


@st.composite
def interleaved(draw: st.DrawFn, n: int, k: int) -> list[Frame]:
    """A label flickering between takeoff/land and others, frame by frame, never winning k of
    any n consecutive frames (the classifier torn between two postures)."""
    recent: deque[str | None] = deque(maxlen=n - 1)
    items: list[Frame] = []
    for i in range(draw(st.integers(0, 200))):
        label = draw(labels)
        if label in COSTLY and recent.count(label) >= k - 1:
            label = draw(st.sampled_from((*CHEAP, None)))
        recent.append(label)
        items.append((i * DT, label, draw(confidences)))
    return items


@settings(max_examples=80, deadline=None)
@given(data=st.data(), cfg=configs())
def test_interleaved_flicker_never_takes_off_or_lands(data: st.DataObject, cfg: PostureConfig) -> None:
    frames = data.draw(interleaved(cfg.n, cfg.k))
    assert not set(run(cfg, frames)) & set(COSTLY)


@settings(max_examples=100, deadline=None)
@given(data=st.data(), cfg=configs())
def test_unsure_when_the_window_holds_no_confident_vote(data: st.DataObject, cfg: PostureConfig) -> None:
    items = data.draw(st.lists(st.tuples(labels, st.floats(0.0, 1.0)), max_size=150))
    frames = data.draw(timed(items))
    states = run(cfg, frames)
    confident = [lab is not None and c >= cfg.min_confidence for _, lab, c in frames]
    for i, state in enumerate(states):
        if not any(confident[max(0, i - cfg.n + 1): i + 1]):
            assert state is None, (i, state)
    # Everything below the threshold: never anything but unsure.
    low = [(t, lab, min(c, cfg.min_confidence - 1e-6)) for t, lab, c in frames]
    if cfg.min_confidence > 0:
        assert set(run(cfg, low)) <= {None}


@settings(max_examples=50, deadline=None)
@given(data=st.data(), cfg=configs())
def test_entering_a_posture_takes_at_least_its_hold(data: st.DataObject, cfg: PostureConfig) -> None:
    # Runs of one label, so postures do get entered.
    items: list[tuple[str | None, float]] = []
    for label, length in data.draw(st.lists(st.tuples(labels, st.integers(1, 40)), max_size=12)):
        items += [(label, data.draw(st.sampled_from([0.3, 0.7, 0.95]))) for _ in range(length)]
    frames = data.draw(timed(items))
    states = run(cfg, frames)
    # A reference window: the votes each frame sees, reset by gaps as the debouncer does.
    window: deque[str | None] = deque(maxlen=cfg.n)
    winning_since: dict[str, float] = {}
    last_t: float | None = None
    prev: str | None = None
    for (t, label, conf), state in zip(frames, states, strict=True):
        if last_t is not None and t - last_t > cfg.gap_s:
            window.clear()
            winning_since.clear()
        last_t = t
        window.append(label if label is not None and conf >= cfg.min_confidence else None)
        for p in POSTURES:
            if window.count(p) >= cfg.k:
                winning_since.setdefault(p, t)
            else:
                winning_since.pop(p, None)
        if state is not None and state != prev:
            hold = cfg.long_hold_s if state in cfg.long_hold else cfg.hold_s
            assert state in winning_since, (t, state)
            assert t - winning_since[state] >= hold - 1e-6, (t, state, winning_since[state])
        prev = state


@settings(max_examples=50, deadline=None)
@given(data=st.data(), cfg=configs())
def test_deterministic(data: st.DataObject, cfg: PostureConfig) -> None:
    items = data.draw(st.lists(st.tuples(labels, st.floats(0.0, 1.0)), max_size=150))
    frames = data.draw(timed(items))
    assert run(cfg, frames) == run(cfg, frames)
    d1, d2 = Debouncer(cfg), Debouncer(cfg)
    for t, label, conf in frames:
        pred = Prediction(t, label, conf) if label is not None else None
        assert d1.push(t, pred) == d2.push(t, pred)
    assert d1.changes == d2.changes


def test_two_short_bursts_with_the_state_winning_between_them_never_add_up() -> None:
    """Found by hypothesis: a takeoff burst, the old state winning again, a second burst; the
    candidate's hold must start over instead of counting from the first burst."""
    cfg = PostureConfig(n=7, k=4, k_exit=0, min_confidence=0.0, hold_s=0.0, long_hold_s=0.5)
    labels = ["standby"] * 12 + ["takeoff"] * 4 + ["standby"] * 7 + ["takeoff"] * 4
    frames = [(i * DT, lab, 1.0 if lab == "takeoff" else 0.0) for i, lab in enumerate(labels)]
    assert "takeoff" not in run(cfg, frames)


def test_the_threshold_is_the_models_unless_the_config_sets_one() -> None:
    """min_confidence unset (the default): the model's own threshold, else 0.6; a config value wins."""
    from uwbposed.posture import DEFAULT_MIN_CONFIDENCE

    assert PostureConfig().min_confidence is None
    assert Debouncer().config.min_confidence == DEFAULT_MIN_CONFIDENCE == 0.6
    assert Debouncer(PostureConfig(), 0.35).config.min_confidence == 0.35
    assert Debouncer(PostureConfig(min_confidence=0.8), 0.35).config.min_confidence == 0.8
    assert Debouncer(PostureConfig(min_confidence=0.0), 0.35).config.min_confidence == 0.0
    frames = frames_of(["up"] * 20, conf=0.5)
    assert run(PostureConfig(hold_s=0.0), frames)[-1] is None  # 0.6: these do not vote
    low, high = Debouncer(PostureConfig(hold_s=0.0), 0.4), Debouncer(PostureConfig(hold_s=0.0), 0.6)
    assert [low.push(t, Prediction(t, lab, c)).state for t, lab, c in frames if lab][-1] == "up"
    assert {high.push(t, Prediction(t, lab, c)).state for t, lab, c in frames if lab} == {None}
