"""The feature pipeline: streaming equals batch, windows restart at gaps and recordings, our model fits."""

from __future__ import annotations

import itertools

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uwbposed.features import FEATURE_SETS, ONE_WINDOW, FeaturePipeline, FeatureSpec
from uwbposed.training.dataset import Dataset
from uwbposed.training.ours import OURS_WINDOW, build_ours, fit_ours, ours_spec, stance_column
from uwbposed.types import POSTURES

RATE_HZ = 15.0
N_PAIRS = 10
WINDOW = 30  # a window long enough for outliers at several places in it


def frames_with_breaks(seed: int = 0) -> tuple[
    npt.NDArray[np.float32], npt.NDArray[np.float64], npt.NDArray[np.int64]
]:
    """Three recordings of positive-outlier ranges, the second with a gap in the middle."""
    rng = np.random.default_rng(seed)
    lengths = (40, 50, 30)
    X = (1.0 + rng.uniform(0, 0.3, size=(sum(lengths), N_PAIRS))).astype(np.float32)
    X[rng.random(X.shape) < 0.05] += 1.5  # body-blocking jumps
    t_parts, seg_parts = [], []
    for i, n in enumerate(lengths):
        t = 100.0 * i + np.arange(n) / RATE_HZ
        if i == 1:
            t[25:] += 1.0  # a one-second gap: the link dropped
        t_parts.append(t)
        seg_parts.append(np.full(n, i, np.int64))
    return X, np.concatenate(t_parts), np.concatenate(seg_parts)


def stream_features(
    pipe: FeaturePipeline, X: npt.NDArray[np.float32], t: npt.NDArray[np.float64],
    segment: npt.NDArray[np.int64],
) -> tuple[list[npt.NDArray[np.float32]], list[int]]:
    rows, idx = [], []
    stream = pipe.stream()
    for i in range(len(X)):
        if i > 0 and segment[i] != segment[i - 1]:
            stream.reset()  # a new recording is a new stream
        f = stream.push(float(t[i]), X[i])
        if f is not None:
            rows.append(f)
            idx.append(i)
    return rows, idx


@pytest.mark.parametrize("name", sorted(FEATURE_SETS))
@pytest.mark.parametrize("window", [1, 5, 15])
def test_streaming_equals_batch(name: str, window: int) -> None:
    X, t, seg = frames_with_breaks()
    pipe = FeaturePipeline(FeatureSpec(name=name, n_pairs=N_PAIRS, window=window))
    batch, keep = pipe.transform(X, t, seg)
    rows, idx = stream_features(pipe, X, t, seg)
    assert idx == keep.tolist()
    assert batch.dtype == np.float32
    assert batch.shape == (len(keep), pipe.n_features)
    np.testing.assert_array_equal(np.stack(rows), batch)


def test_windows_restart_at_gaps_and_segments() -> None:
    X, t, seg = frames_with_breaks()
    pipe = FeaturePipeline(FeatureSpec(name="median", n_pairs=N_PAIRS, window=15))
    windows, keep = pipe.windows(X, t, seg)
    # Runs: [0, 40), [40, 65), [65, 90) after the gap, [90, 120): each loses its first 14 frames.
    expected = [i for start, end in [(0, 40), (40, 65), (65, 90), (90, 120)] for i in range(start + 14, end)]
    assert keep.tolist() == expected
    np.testing.assert_array_equal(windows[:, -1, :], X[keep])
    np.testing.assert_array_equal(windows[0], X[0:15])


@pytest.mark.parametrize("name", ["median", "quantile_ranks"])
def test_median_and_quantile_remove_one_sided_outliers(name: str) -> None:
    X = np.full((WINDOW, N_PAIRS), 1.0, np.float32)
    X[3] += 2.0
    X[9, 4] += 3.0
    spec = FeatureSpec(name=name, n_pairs=N_PAIRS, window=WINDOW)
    feats, _ = FeaturePipeline(spec).transform(X, np.arange(WINDOW) / RATE_HZ)
    np.testing.assert_array_equal(feats[:, :N_PAIRS], np.ones((1, N_PAIRS), np.float32))


def test_quantile_ranks_is_a_low_quantile_and_the_pairs_order() -> None:
    rng = np.random.default_rng(1)
    X = rng.uniform(0.3, 3.0, size=(OURS_WINDOW, N_PAIRS)).astype(np.float32)
    t = np.arange(OURS_WINDOW) / RATE_HZ
    spec = ours_spec(N_PAIRS)
    assert spec.name == "quantile_ranks"
    feats, _ = FeaturePipeline(spec).transform(X, t)
    assert feats.shape == (1, 2 * N_PAIRS)
    quantile = np.quantile(X, 0.4, axis=0)
    np.testing.assert_allclose(feats[0, :N_PAIRS], quantile, rtol=1e-6)
    expected_ranks = np.argsort(np.argsort(quantile)) / (N_PAIRS - 1)
    np.testing.assert_allclose(feats[0, N_PAIRS:], expected_ranks, rtol=1e-6)
    # The ranks do not change with the body's size or a common offset of every range.
    bigger, _ = FeaturePipeline(spec).transform(1.2 * X + 0.3, t)
    np.testing.assert_array_equal(bigger[0, N_PAIRS:], feats[0, N_PAIRS:])


def test_features_are_deterministic_and_spec_round_trips() -> None:
    X, t, seg = frames_with_breaks()
    spec = ours_spec(N_PAIRS)
    again = FeatureSpec.from_json(spec.to_json())
    assert again == spec
    a, _ = FeaturePipeline(spec).transform(X, t, seg)
    b, _ = FeaturePipeline(again).transform(X, t, seg)
    np.testing.assert_array_equal(a, b)


def test_raw_is_the_newest_frame() -> None:
    X, t, seg = frames_with_breaks()
    feats, keep = FeaturePipeline(FeatureSpec(name="raw", n_pairs=N_PAIRS)).transform(X, t, seg)
    np.testing.assert_array_equal(feats, X)
    assert keep.tolist() == list(range(len(X)))


def test_bad_input_is_refused_clearly() -> None:
    with pytest.raises(ValueError, match="unknown feature set 'nope'"):
        FeaturePipeline(FeatureSpec(name="nope"))
    pipe = FeaturePipeline(ours_spec(N_PAIRS))
    with pytest.raises(ValueError, match="expects 10"):
        pipe.stream().push(0.0, np.ones(6, np.float32))
    with pytest.raises(ValueError, match="do not match"):
        pipe.transform(np.ones((20, 6), np.float32), np.arange(20) / RATE_HZ)
    with pytest.raises(ValueError, match="20 frames but 19 times"):
        pipe.transform(np.ones((20, N_PAIRS), np.float32), np.arange(19) / RATE_HZ)


def synthetic_dataset(seed: int = 0) -> Dataset:
    """Three wearers x three postures, each posture a distinct range pattern plus outliers."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(0.4, 2.5, size=(3, N_PAIRS))
    xs, ys, ts, ws, segs = [], [], [], [], []
    for w in range(3):
        body = rng.uniform(0.9, 1.1)
        for c in range(3):
            n = 60
            X = centres[c] * body + rng.normal(0, 0.03, size=(n, N_PAIRS))
            X[rng.random(X.shape) < 0.03] += 1.0
            xs.append(X)
            ys.append(np.full(n, c))
            ts.append(np.arange(n) / RATE_HZ)
            ws.append(np.full(n, f"person{w}"))
            segs.append(np.full(n, 3 * w + c))
    return Dataset(
        np.concatenate(xs).astype(np.float32), np.concatenate(ys).astype(np.int64), np.concatenate(ts),
        np.concatenate(ws), np.concatenate(segs).astype(np.int64), POSTURES, (2, 3, 4, 5, 6), RATE_HZ,
    )


def test_fit_ours_learns_a_synthetic_task() -> None:
    ds = synthetic_dataset()
    spec, est, choice = fit_ours(ds, seed=0)  # recordings too short for replayed logs: the defaults
    assert choice.inner == {} and spec == ours_spec(N_PAIRS, OURS_WINDOW, stance_column(ds.pairs))
    assert spec.baseline == (ds.pairs.index((4, 5)),)
    from uwbposed.training.ours import features

    feats, keep = features(ds, spec)
    assert (est.predict(feats) == ds.y[keep]).mean() > 0.95
    _, est2, _ = fit_ours(ds, seed=0)
    np.testing.assert_array_equal(est.predict_proba(feats), est2.predict_proba(feats))


def test_fit_ours_refuses_too_little_data() -> None:
    ds = synthetic_dataset()
    with pytest.raises(ValueError, match="at least two postures"):
        fit_ours(ds.subset(ds.y == 0))
    with pytest.raises(ValueError, match=f"no run of {OURS_WINDOW}"):
        fit_ours(ds.subset(np.arange(len(ds.y)) % (OURS_WINDOW - 1) == 0))


def test_build_ours_is_a_fresh_estimator() -> None:
    assert not hasattr(build_ours(0), "classes_")


@pytest.mark.parametrize("name", ["raw", "median", "quantile_ranks"])
def test_stream_push_many_equals_push_one_by_one(name: str) -> None:
    """Chunks of any size, across gaps and chunk boundaries, give push()'s features exactly."""
    rng = np.random.default_rng(5)
    n = 200
    X = rng.uniform(0.3, 3.0, (n, 10)).astype(np.float32)
    t = np.arange(n) / 15.0
    t[80:] += 1.0  # a gap: the window starts over
    spec = FeatureSpec(name=name, n_pairs=10, window=1 if name == "raw" else 7)
    one = FeaturePipeline(spec).stream()
    expected = [(i, f) for i in range(n) if (f := one.push(float(t[i]), X[i])) is not None]
    many = FeaturePipeline(spec).stream()
    got: list[tuple[int, np.ndarray]] = []
    i = 0
    for size in itertools.cycle([1, 3, 0, 17, 2, 50]):
        if i >= n:
            break
        F, keep = many.push_many(list(t[i : i + size]), X[i : i + size])
        got.extend((i + k, F[j]) for j, k in enumerate(keep))
        i += size
    assert [k for k, _ in got] == [k for k, _ in expected]
    for (_, a), (_, b) in zip(got, expected, strict=True):
        assert np.array_equal(a, b)


@given(steps=st.lists(st.sampled_from([1 / 15, 0.1, 0.1 + 1e-12, 0.0999999, 0.3, 2.0]), min_size=1, max_size=120),
       sizes=st.lists(st.integers(0, 40), min_size=1, max_size=8).filter(any), window=st.integers(1, 9))
@settings(max_examples=200, deadline=None)
def test_stream_push_many_windows_restart_at_gaps_as_push_does(steps: list[float], sizes: list[int],
                                                              window: int) -> None:
    """Frame steps at and around the gap limit (1.5 frame periods: 0.1 s), chunked any way: the
    same frames get features, with the same values, as push() one by one."""
    t = 1750000000.0 + np.cumsum(steps)
    X = np.random.default_rng(len(steps)).uniform(0.3, 3.0, (len(t), 4)).astype(np.float32)
    spec = FeatureSpec(name="quantile_ranks", n_pairs=4, window=window)
    one = FeaturePipeline(spec).stream()
    expected = [(i, f) for i in range(len(t)) if (f := one.push(float(t[i]), X[i])) is not None]
    many = FeaturePipeline(spec).stream()
    got: list[tuple[int, np.ndarray]] = []
    i = 0
    for size in itertools.cycle(sizes):
        if i >= len(t):
            break
        F, keep = many.push_many([float(x) for x in t[i : i + size]], X[i : i + size])
        got.extend((i + k, F[j]) for j, k in enumerate(keep))
        i += size
    assert [k for k, _ in got] == [k for k, _ in expected]
    assert all(np.array_equal(a, b) for (_, a), (_, b) in zip(got, expected, strict=True))


@pytest.mark.parametrize("name", sorted(ONE_WINDOW))
@given(window=st.integers(1, 40), n_pairs=st.integers(1, 12), data=st.data())
@settings(max_examples=150, deadline=None)
def test_one_window_path_gives_the_batch_bits(name: str, window: int, n_pairs: int, data: st.DataObject) -> None:
    """The daemon's one-window features (one frame per tick) equal the batch function's bit for
    bit, ties (equal ranges, common in whole-cm data) included."""
    values = data.draw(st.lists(st.sampled_from([0.5, 1.0, 1.01, 2.25, 3.0]) | st.floats(0.25, 20.0, width=32),
                                min_size=window * n_pairs, max_size=window * n_pairs))
    w = np.asarray(values, np.float32).reshape(window, n_pairs)
    pipe = FeaturePipeline(FeatureSpec(name=name, n_pairs=n_pairs, window=window))
    one = pipe.features_one(w)
    batch = FEATURE_SETS[name](w[None])[0]
    assert one.dtype == np.float32 and one.shape == batch.shape
    assert one.tobytes() == batch.astype(np.float32).tobytes()


BASELINE_SPEC = FeatureSpec(name="quantile_ranks", n_pairs=N_PAIRS, window=3, baseline=(7,), baseline_scale=4.0,
                            baseline_leak=0.01)


def test_baseline_is_the_least_value_so_far_with_its_leak() -> None:
    """Column c becomes scale * (f_c - b_c), b the least f_c so far rising at most leak per second;
    the ranks and the other columns are those of the raw features."""
    X, t, seg = frames_with_breaks()
    pipe = FeaturePipeline(BASELINE_SPEC)
    raw, keep = pipe.raw_transform(X, t, seg)
    got, keep2 = pipe.transform(X, t, seg)
    assert np.array_equal(keep, keep2)
    others = [c for c in range(pipe.n_features) if c != 7]
    assert np.array_equal(got[:, others], raw[:, others])
    for s in np.unique(seg[keep]):
        m = seg[keep] == s
        f, tt = raw[m, 7].astype(np.float64), t[keep][m]
        b, expected = f[0], []
        for i in range(len(f)):
            if i:
                b = min(f[i], b + 0.01 * (tt[i] - tt[i - 1]))
            expected.append(4.0 * (f[i] - b))
        np.testing.assert_allclose(got[m, 7], expected, atol=1e-5)
        assert got[m, 7].min() >= -1e-6
    # Given baselines instead of the running one: a wearer's own.
    given = np.full((len(X), 1), 0.5)
    fixed, _ = pipe.transform(X, t, seg, given)
    np.testing.assert_allclose(fixed[:, 7], 4.0 * (raw[:, 7] - 0.5), rtol=1e-6)


ANCHORED_SPEC = FeatureSpec(name="quantile_ranks", n_pairs=N_PAIRS, window=3, baseline=(7,), baseline_scale=4.0,
                            baseline_s=3.0)


def test_anchored_baseline_is_the_least_value_of_the_first_seconds() -> None:
    """With baseline_s, only the rows of each run's first baseline_s seconds (from its first
    frame, not its first full window) lower the baseline; a run whose first window comes later
    takes that row's value."""
    X, t, seg = frames_with_breaks()
    pipe = FeaturePipeline(ANCHORED_SPEC)
    raw, keep = pipe.raw_transform(X, t, seg)
    got, _ = pipe.transform(X, t, seg)
    for s in np.unique(seg[keep]):
        m = seg[keep] == s
        f, tt = raw[m, 7].astype(np.float64), t[keep][m]
        start = t[seg == s][0]
        early = tt - start <= 3.0
        early[0] = True
        b = np.minimum.accumulate(np.where(early, f, np.inf))
        np.testing.assert_allclose(got[m, 7], 4.0 * (f - b), atol=1e-5)
    assert FeatureSpec.from_json(ANCHORED_SPEC.to_json()) == ANCHORED_SPEC
    assert '"baseline_s"' not in BASELINE_SPEC.to_json()


@pytest.mark.parametrize("spec", [BASELINE_SPEC, ANCHORED_SPEC], ids=["running", "anchored"])
@given(steps=st.lists(st.sampled_from([1 / 15, 0.1, 0.3, 2.0]), min_size=1, max_size=120),
       sizes=st.lists(st.integers(0, 40), min_size=1, max_size=8).filter(any))
@settings(max_examples=100, deadline=None)
def test_baseline_streaming_equals_batch_in_any_chunks(spec: FeatureSpec, steps: list[float],
                                                       sizes: list[int]) -> None:
    """push(), push_many() in any chunks and transform() give the same bits; gaps restart the
    window but not the baseline, reset() restarts both."""
    t = 1750000000.0 + np.cumsum(steps)
    X = np.random.default_rng(len(steps)).uniform(0.3, 3.0, (len(t), N_PAIRS)).astype(np.float32)
    pipe = FeaturePipeline(spec)
    one = pipe.stream()
    expected = [(i, f) for i in range(len(t)) if (f := one.push(float(t[i]), X[i])) is not None]
    many = pipe.stream()
    got: list[tuple[int, np.ndarray]] = []
    i = 0
    for size in itertools.cycle(sizes):
        if i >= len(t):
            break
        F, keep = many.push_many([float(x) for x in t[i : i + size]], X[i : i + size])
        got.extend((i + k, F[j]) for j, k in enumerate(keep))
        i += size
    batch, keep = pipe.transform(X, t)
    assert [k for k, _ in got] == [k for k, _ in expected] == keep.tolist()
    assert all(np.array_equal(a, b) for (_, a), (_, b) in zip(got, expected, strict=True))
    assert all(np.array_equal(a, batch[j]) for j, (_, a) in enumerate(expected))
    one.reset()
    first = next((f for i in range(len(t)) if (f := one.push(float(t[i]), X[i])) is not None), None)
    if first is not None:
        assert first[7] == 0.0  # a fresh baseline: the first value is its own least


def test_reanchor_takes_the_stance_anew_from_the_next_seconds_in_push_and_push_many() -> None:
    """A stream anchored while the wearer stood wide reads standby as narrower than its anchor;
    after reanchor() the next baseline_s seconds (the wearer in standby) set the anchor anew, the
    window kept. push() and push_many() agree; baseline_state() tells the anchor and whether it
    is being taken."""
    rate = 15.0
    wide, narrow = np.full(N_PAIRS, 1.0, np.float32), np.full(N_PAIRS, 1.0, np.float32)
    wide[7], narrow[7] = 0.7, 0.4  # the ankle pair: 0.3 m wider in the first seconds
    pipe = FeaturePipeline(ANCHORED_SPEC)
    streams = [pipe.stream(), pipe.stream()]
    t = 100.0
    frames = [(t + i / rate, wide) for i in range(int(4 * rate))] + [(t + 4 + i / rate, narrow) for i in range(30)]
    for one in streams:
        assert one.baseline_state() == {"values": None, "taking": True, "anchor_s": 3.0}
    outs: list[list[float]] = [[], []]
    for tt, row in frames:
        f = streams[0].push(tt, row)
        if f is not None:
            outs[0].append(float(f[7]))
    F, _ = streams[1].push_many([tt for tt, _ in frames], np.stack([r for _, r in frames]))
    outs[1] = [float(x) for x in F[:, 7]]
    assert outs[0] == outs[1] and outs[0][-1] == pytest.approx(4.0 * (0.4 - 0.7))
    for one in streams:
        assert one.baseline_state() == {"values": [pytest.approx(0.7)], "taking": False, "anchor_s": 3.0}
        one.reanchor()
        assert one.baseline_state() == {"values": None, "taking": True, "anchor_s": 3.0}
    later = [(frames[-1][0] + (i + 1) / rate, narrow) for i in range(int(4 * rate))]  # no gap
    got0 = [float(f[7]) for tt, row in later if (f := streams[0].push(tt, row)) is not None]
    F, keep = streams[1].push_many([tt for tt, _ in later], np.stack([r for _, r in later]))
    assert got0 == [float(x) for x in F[:, 7]] and len(keep) == len(later)  # the window was kept
    assert got0[-1] == pytest.approx(0.0)  # standby is the anchor again
    for one in streams:
        assert one.baseline_state() == {"values": [pytest.approx(0.4)], "taking": False, "anchor_s": 3.0}
    assert pipe.stream().baseline_state() is not None and FeaturePipeline(
        FeatureSpec(name="quantile_ranks", n_pairs=N_PAIRS, window=3)).stream().baseline_state() is None


def test_spec_without_a_baseline_reads_as_before() -> None:
    old = '{"gap_factor": 1.5, "n_pairs": 10, "name": "quantile_ranks", "rate_hz": 15.0, "version": 1, "window": 30}'
    spec = FeatureSpec.from_json(old)
    assert spec.baseline == () and spec.to_json() == old
    assert FeatureSpec.from_json(BASELINE_SPEC.to_json()) == BASELINE_SPEC
    with pytest.raises(ValueError, match="baseline columns"):
        FeaturePipeline(FeatureSpec(name="raw", n_pairs=N_PAIRS, baseline=(10,)))
