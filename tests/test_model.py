"""The ONNX runtime model: real models trained here on synthetic frames, and the bundled one."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from uwbposed.features import FeaturePipeline
from uwbposed.model import DEFAULT_MODEL, ModelError, PostureModel, check_nodes
from uwbposed.training import export, models, ours
from uwbposed.training.dataset import BODY_NODES, Dataset
from uwbposed.training.train import train
from uwbposed.types import POSTURES, Frame, pairs_of

RATE = 15.0


def synthetic_dataset(
    wearers: tuple[str, ...] = ("w1", "w2"), frames: int = 40, nodes: tuple[int, ...] = BODY_NODES, seed: int = 0
) -> Dataset:
    """Frames of every posture around a per-class centre, one recording per wearer and posture,
    each wearer slightly scaled (a different body)."""
    rng = np.random.default_rng(seed)
    n_pairs = len(pairs_of(nodes))
    centres = rng.uniform(0.3, 2.5, (len(POSTURES), n_pairs))
    xs, ys, ts, ws, segs = [], [], [], [], []
    seg = 0
    for wi, w in enumerate(wearers):
        scale = 1.0 + 0.03 * wi
        for c in range(len(POSTURES)):
            xs.append(centres[c] * scale + rng.normal(0, 0.03, (frames, n_pairs)))
            ys.append(np.full(frames, c))
            ts.append(1000.0 * seg + np.arange(frames) / RATE)
            ws.append(np.full(frames, w))
            segs.append(np.full(frames, seg))
            seg += 1
    return Dataset(
        np.concatenate(xs).astype(np.float32),
        np.concatenate(ys).astype(np.int64),
        np.concatenate(ts),
        np.concatenate(ws),
        np.concatenate(segs).astype(np.int64),
        POSTURES,
        tuple(nodes),
        RATE,
    )


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Dataset]:
    ds = synthetic_dataset()
    path = tmp_path_factory.mktemp("model") / "m.onnx"
    train(ds, "svm-paper", path, source="tests: synthetic", log=lambda _s: None)
    return path, ds


def test_metadata_round_trip(trained: tuple[Path, Dataset]) -> None:
    path, _ds = trained
    info = PostureModel.load(path).info
    assert info.path == path
    assert info.classes == POSTURES
    assert info.nodes == BODY_NODES and info.pairs == pairs_of(BODY_NODES)
    assert info.spec.n_pairs == 10
    meta = info.metadata
    assert json.loads(meta["uwbposed.training_wearers"]) == ["w1", "w2"]
    assert meta["uwbposed.source"] == "tests: synthetic"
    assert meta["uwbposed.feature_version"] == str(info.spec.version)
    assert meta["uwbposed.estimator"].startswith("svm-paper:")
    lowo = json.loads(meta["uwbposed.lowo"])
    assert set(lowo["fold_accuracy"]) == {"w1", "w2"} and 0 <= lowo["mean_accuracy"] <= 1
    assert "uwbposed.created" in meta
    card = json.loads(path.with_suffix(".json").read_text())
    assert card["training_wearers"] == ["w1", "w2"] and card["lowo"] == lowo
    assert "Intended use" in path.with_suffix(".md").read_text()


def test_a_model_carries_its_own_threshold(tmp_path: Path) -> None:
    """``uwbposed.min_confidence`` in the metadata: ModelInfo.min_confidence, which the Service's
    debouncer uses when the config sets none, and a config value overrides; a bad one is refused."""
    import onnx

    from uwbposed.config import parse_config
    from uwbposed.service import Service

    ds = synthetic_dataset(seed=4)
    fitted = models.fit("ours", ds)
    F, _ = models.features(ds, fitted.spec)
    onx = export.to_onnx(fitted.estimator, F.shape[1])
    meta = export.contract_metadata(ds.classes, ds.nodes, fitted.spec, wearers=["w1"], source="t", estimator="ours",
                                    min_confidence=0.37)
    export.set_metadata(onx, meta)
    path = export.save(onx, tmp_path / "t.onnx")
    model = PostureModel.load(path)
    assert model.info.min_confidence == 0.37
    log = tmp_path / "empty.uwblog"
    log.write_text("# uwbposed-log 1\n1750000000.000000\t-\n")
    for posture, want in (({}, 0.37), ({"min_confidence": 0.8}, 0.8)):
        cfg = parse_config({"source": {"replay": str(log)}, "posture": posture,
                            "robots": [{"name": "c", "type": "console"}]})
        assert Service(cfg, model=model).pipeline.debouncer.config.min_confidence == want
    bare = export.to_onnx(fitted.estimator, F.shape[1])
    export.set_metadata(bare, {k: v for k, v in meta.items() if k != "uwbposed.min_confidence"})
    assert PostureModel.load(export.save(bare, tmp_path / "bare.onnx")).info.min_confidence is None
    for bad in ("1.5", "nan", "high"):
        m = onnx.load(str(path))
        for p in m.metadata_props:
            if p.key == "uwbposed.min_confidence":
                p.value = bad
        onnx.save(m, str(tmp_path / "bad.onnx"))
        with pytest.raises(ModelError, match="min_confidence must be a number"):
            PostureModel.load(tmp_path / "bad.onnx")


def test_push_many_equals_push(trained: tuple[Path, Dataset]) -> None:
    path, ds = trained
    model = PostureModel.load(path)
    # A gap in the middle restarts any feature window, in both paths alike.
    times = np.concatenate([np.arange(30) / RATE, 100 + np.arange(30) / RATE])
    frames = [Frame(float(t), ds.X[(i * 7) % len(ds.X)]) for i, t in enumerate(times)]
    one, many = model.stream(), model.stream()
    singles = [one.push(f) for f in frames]
    batched = many.push_many(frames[:17]) + many.push_many(frames[17:])
    assert singles == batched
    got = [p for p in singles if p is not None]
    assert got and all(p.label in POSTURES and 0.0 <= p.confidence <= 1.0 for p in got)
    many.reset()
    assert many.push_many([]) == []


def test_onnxruntime_matches_sklearn(tmp_path: Path) -> None:
    ds = synthetic_dataset(seed=3)
    fitted = models.fit("svm-paper", ds, models.FitOptions(probabilities=True))
    F, _y = models.features(ds, fitted.spec)
    onx = export.to_onnx(fitted.estimator, F.shape[1])
    export.set_metadata(
        onx,
        export.contract_metadata(ds.classes, ds.nodes, fitted.spec, wearers=ds.wearers, source="t", estimator="svm"),
    )
    model = PostureModel.load(export.save(onx, tmp_path / "svm.onnx"))
    noisy = F + np.random.default_rng(0).normal(0, 0.05, F.shape).astype(np.float32)
    labels, probs = model.predict_features(noisy)
    assert np.mean(labels == fitted.estimator.predict(noisy)) >= 0.999
    assert probs.shape == (len(F), len(POSTURES))
    assert np.allclose(probs.sum(axis=1), 1.0, atol=1e-4)
    assert model.predict_features(F[:0])[0].shape == (0,)


def test_missing_and_corrupt_files(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="model file not found"):
        PostureModel.load(tmp_path / "nope.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x08\x07garbage" * 10)
    with pytest.raises(ModelError, match="not a loadable ONNX model"):
        PostureModel.load(bad)


def test_onnx_without_contract_is_refused(tmp_path: Path) -> None:
    ds = synthetic_dataset()
    fitted = models.fit("svm-paper", ds)
    onx = export.to_onnx(fitted.estimator, 10)
    path = export.save(onx, tmp_path / "plain.onnx")
    with pytest.raises(ModelError, match=r"not a uwbposed model \(metadata uwbposed.classes"):
        PostureModel.load(path)
    # Wrong feature count for its spec: the contract does not fit the graph.
    meta = export.contract_metadata(ds.classes, (2, 3, 4), models.raw_spec(3), wearers=[], source="t", estimator="t")
    export.set_metadata(onx, meta)
    export.save(onx, path, force=True)
    with pytest.raises(ModelError, match="takes 10 features but its feature spec makes 3"):
        PostureModel.load(path)


def test_wrong_nodes_are_named(trained: tuple[Path, Dataset]) -> None:
    info = PostureModel.load(trained[0]).info
    check_nodes(info, [1, 2, 3, 4, 5, 6])
    with pytest.raises(ModelError, match=r"needs nodes 2,3,4,5,6 but node\(s\) 5,6 are not configured"):
        check_nodes(info, [2, 3, 4])


def test_frame_of_wrong_width_is_refused(trained: tuple[Path, Dataset]) -> None:
    stream = PostureModel.load(trained[0]).stream()
    with pytest.raises(ModelError, match="frame has 3 values, the model expects 10 pairs"):
        stream.push(Frame(0.0, np.ones(3, np.float32)))


@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no bundled models/default.onnx")
def test_bundled_default_model() -> None:
    model = PostureModel.load()
    info = model.info
    assert info.path == DEFAULT_MODEL
    assert info.classes == POSTURES
    assert info.nodes == (2, 3, 4, 5, 6) and info.pairs == pairs_of((2, 3, 4, 5, 6))
    assert json.loads(info.metadata["uwbposed.training_wearers"]) == ["person1", "person2", "person3", "person4"]
    assert "salmasalimii/UWB-based-posture-recognition" in info.metadata["uwbposed.source"]
    lowo = json.loads(info.metadata["uwbposed.lowo"])
    assert len(lowo["fold_accuracy"]) == 4
    assert DEFAULT_MODEL.with_suffix(".md").is_file()
    labels, probs = model.predict_features(np.zeros((2, FeaturePipeline(info.spec).n_features), np.float32))
    assert labels.shape == (2,) and probs.shape == (2, len(POSTURES))
    # a shape nobody holds in standby: until a standby confirms the stance, no prediction
    stream = model.stream()
    preds = [stream.push(Frame(i / RATE, np.full(10, 1.0, np.float32))) for i in range(info.spec.window + 2)]
    assert preds[-1] is None or preds[-1].label == "standby"


@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no bundled models/default.onnx")
@pytest.mark.parametrize("body", ["person1", "person2", "person3", "person4"])
def test_bundled_model_never_lands_with_the_hands_apart(body: str) -> None:
    """Each recorded body's own land (its median ranges, after 3 s of its standby for the stance
    anchor) reads as land through the bundled ONNX model; the same land with the wrists apart
    (wrist-wrist over the two wrist-belly ranges at 1.2: `down`'s shape, hands near the belly)
    is never takeoff or land once the window holds it."""
    from uwbposed.devtools.simulate import geometry

    g = geometry()
    cols = [g["pairs"].index(f"{a}-{b}") for a, b in pairs_of((2, 3, 4, 5, 6))]

    def ranges(posture: str) -> npt.NDArray[np.float32]:
        return np.asarray(g["postures"][posture]["wearer_medians"][body], np.float32)[cols]

    model = PostureModel.load()
    stream = model.stream()
    t = 0.0
    for _ in range(int(3 * RATE)):
        stream.push(Frame(t, ranges("standby")))
        t += 1 / RATE
    land = ranges("land")
    labels = []
    for _ in range(int(2 * RATE)):
        pred = stream.push(Frame(t, land))
        t += 1 / RATE
        labels.append(pred.label if pred else None)
    assert labels[-1] == "land"
    pairs = pairs_of((2, 3, 4, 5, 6))
    wrists, belly = pairs.index((2, 3)), [pairs.index(p) for p in ((2, 6), (3, 6))]
    apart = land.copy()
    apart[wrists] = 1.2 * (land[belly[0]] + land[belly[1]])
    after = []
    for _ in range(int(2 * RATE)):
        pred = stream.push(Frame(t, apart))
        t += 1 / RATE
        after.append(pred.label if pred else None)
    held = after[model.info.spec.window:]  # the window holds the new shape only
    assert None not in held and not {"takeoff", "land"} & set(held), after


def test_ours_exports_as_one_folded_linear_node_with_sklearns_answers(tmp_path: Path) -> None:
    """StandardScaler + LogisticRegression goes to ONNX as one LinearClassifier (scaling folded
    in, the softmax's L1 renormalisation dropped): scikit-learn's labels and probabilities."""
    ds = synthetic_dataset(seed=4)
    fitted = models.fit("ours", ds, models.FitOptions(params={**ours.Choice().params(), "veto": None,
                                                                  "hands": False}))
    F, _y = models.features(ds, fitted.spec)
    onx = export.to_onnx(fitted.estimator, F.shape[1])
    assert [n.op_type for n in onx.graph.node] == ["LinearClassifier"]
    sess = export.session(onx)
    noisy = (F + np.random.default_rng(1).normal(0, 0.05, F.shape)).astype(np.float32)
    labels, probs = sess.run(None, {export.INPUT_NAME: noisy})
    assert np.mean(labels == fitted.estimator.predict(noisy)) >= 0.999
    np.testing.assert_allclose(probs, fitted.estimator.predict_proba(noisy), atol=1e-5)


def test_ours_stance_veto_stops_takeoff_and_land_in_onnx_too() -> None:
    """With the stance veto, takeoff and land get no probability on rows whose stance feature is
    over the threshold, the other rows keep the linear model's; ONNX gives scikit-learn's answers."""
    ds = synthetic_dataset(seed=4)
    fitted = models.fit("ours", ds, models.FitOptions(params={**ours.Choice().params(), "veto": 0.15,
                                                                  "hands": False}))
    est = fitted.estimator
    assert isinstance(est, ours.StanceVeto) and [g.name for g in est.gates] == ["stance"]
    column = est.gates[0].num
    assert column == ds.pairs.index((4, 5))
    F, _y = models.features(ds, fitted.spec)
    rows = np.repeat(F[:40], 2, axis=0)
    rows[1::2, column] = ours.STANCE_SCALE * 0.3  # 0.3 m wider than standby: a step
    rows[0::2, column] = ours.STANCE_SCALE * 0.05
    vetoed = [ds.classes.index(c) for c in ours.VETOED]
    p = est.predict_proba(rows)
    assert p[1::2][:, vetoed].max() < 1e-12 and set(est.predict(rows[1::2]).tolist()).isdisjoint(vetoed)
    np.testing.assert_allclose(p[0::2], est.estimator.predict_proba(rows[0::2]), rtol=1e-6, atol=1e-9)
    onx = export.to_onnx(est, F.shape[1])
    assert next(n.op_type for n in onx.graph.node) == "LinearClassifier"
    labels, probs = export.session(onx).run(None, {export.INPUT_NAME: rows})
    assert labels.dtype == np.int64 and np.array_equal(labels, est.predict(rows))
    np.testing.assert_allclose(probs, p, atol=1e-5)


def test_ours_hands_veto_stops_takeoff_and_land_while_the_wrists_are_apart_in_onnx_too() -> None:
    """The hands veto's threshold lies above every training wearer's own takeoff and land (their
    99th percentile of wrist-wrist over the wrist-belly sum, plus a margin). Rows over it lose
    takeoff and land, with the stance veto or alone; rows under both keep the linear model's
    answer; a zero wrist-belly range gives no NaN; ONNX gives the same labels and probabilities."""
    ds = synthetic_dataset(seed=4)
    fitted = models.fit("ours", ds, models.FitOptions(params={**ours.Choice().params(), "veto": 0.15,
                                                                  "hands": True}))
    est = fitted.estimator
    assert isinstance(est, ours.StanceVeto)
    hands, stance = est.gate("hands"), est.gate("stance")
    assert hands is not None and stance is not None
    a, (b, c) = hands.num, hands.den
    assert (a, b, c) == tuple(ds.pairs.index(p) for p in ours.SPREAD_PAIRS)
    F, y = models.features(ds, fitted.spec)
    ratio = ours.spread_ratio(F, (a, b, c))
    codes = [ds.classes.index(p) for p in ours.VETOED]
    manoeuvres = np.isin(y, codes)
    assert manoeuvres.any() and hands.threshold > float(np.percentile(ratio[manoeuvres], 99))
    assert fitted.params["spread"] == pytest.approx(hands.threshold) and fitted.params["hands"]
    thr = hands.threshold
    rows = np.repeat(F[:40], 4, axis=0)
    den = rows[:, b] + rows[:, c]
    rows[:, a] = np.where(np.arange(len(rows)) % 2 == 1, (thr + 0.3) * den, (thr - 0.3) * den).clip(0.0)
    rows[:, stance.num] = np.where(np.arange(len(rows)) % 4 >= 2, ours.STANCE_SCALE * 0.3, ours.STANCE_SCALE * 0.05)
    rows[3, b] = rows[3, c] = 0.0  # a zero range: the floor, no NaN
    kept = np.arange(len(rows)) % 4 == 0  # hands together, feet together
    p = est.predict_proba(rows)
    assert np.isfinite(p).all()
    assert p[~kept][:, codes].max() < 1e-12 and set(est.predict(rows[~kept]).tolist()).isdisjoint(codes)
    np.testing.assert_allclose(p[kept], est.estimator.predict_proba(rows[kept]), rtol=1e-5, atol=1e-9)
    onx = export.to_onnx(est, F.shape[1])
    assert [n.op_type for n in onx.graph.node] == ["LinearClassifier", "MatMul", "Add", "Greater", "Cast", "MatMul",
                                                   "Add", "Softmax", "ArgMax"]
    labels, probs = export.session(onx).run(None, {export.INPUT_NAME: rows})
    assert np.array_equal(labels, est.predict(rows))
    np.testing.assert_allclose(probs, p, atol=1e-5)


def test_other_graphs_are_not_folded() -> None:
    ds = synthetic_dataset(seed=4)
    fitted = models.fit("svm-paper", ds)
    onx = export.to_onnx(fitted.estimator, 10)
    assert export.fold_scaler_into_linear(onx) is onx


@pytest.mark.parametrize("which", ["trained", "default"])
def test_predict_features_gives_the_public_runs_answers(which: str, trained: tuple[Path, Dataset]) -> None:
    """predict_features calls the binding's run with a kept RunOptions: the same labels
    and the same probability bits as onnxruntime's public run, one row or many, any input layout."""
    model = PostureModel.load(trained[0] if which == "trained" else DEFAULT_MODEL)
    assert model._outputs_as_returned  # skl2onnx's outputs come back as they are
    rng = np.random.default_rng(3)
    F = rng.normal(size=(40, model.n_features)).astype(np.float32)
    sess = model._session
    names = [o.name for o in sess.get_outputs()][:2]
    want_labels, want_probs = sess.run(names, {sess.get_inputs()[0].name: F})
    labels, probs = model.predict_features(F)
    assert labels.dtype == np.int64 and probs.dtype == np.float32 and probs.shape == (40, len(model.info.classes))
    np.testing.assert_array_equal(labels, want_labels)
    np.testing.assert_array_equal(probs, want_probs)
    for i in (0, 17):
        one_labels, one_probs = model.predict_features(F[i : i + 1])
        np.testing.assert_array_equal(one_labels, want_labels[i : i + 1])
        np.testing.assert_allclose(one_probs, want_probs[i : i + 1], rtol=0, atol=1e-6)
    # Not float32, not contiguous: converted, same answers.
    np.testing.assert_array_equal(model.predict_features(F.astype(np.float64)[::1])[0], want_labels)
    np.testing.assert_array_equal(model.predict_features(np.asfortranarray(F))[0], want_labels)
    with pytest.raises(ModelError, match="expected features of shape"):
        model.predict_features(F[:, :3])
