"""Wearer enrollment: a few seconds of each posture of a new wearer make that wearer's own model.

The method, chosen by measurement (``uwbposed evaluate-enrollment``, docs/enrollment.md):

- **A model of the wearer's own frames only**: extremely randomised trees (``ExtraTrees``) on the
  enrollment frames, through the base model's contract (nodes, pair order, frame rate), on raw
  frames (:func:`enrollment_spec`), with the recordings' labels as its classes
  (:func:`enrolled_classes`). Within one wearer the nine postures are far apart; between
  wearers they overlap, so the base model's training data does not help once the wearer's own
  frames are there (retraining on base + weighted wearer frames measured worse), and the
  method needs nothing but the recordings and the base ONNX file: it runs on a Pi with only
  the shipped artefacts.
- Trees, because a line-of-sight outlier moves one distance far off: a split on the other
  distances still holds, where distance-based models (KNN, LDA, an MLP) are pulled away.
- **Sharpened votes**: the fraction of trees voting for a class is a poor confidence on a few
  hundred frames (a posture classified right 99 % of the time often gets 50-60 % of the votes,
  under the debouncer's ``min_confidence``). The exported probabilities are ``v**2 / sum(v**2)``
  of the votes ``v``: same argmax, so the label never changes; the debouncer sees a usable
  confidence.

The exported model carries the base model's contract keys, plus ``uwbposed.wearer`` and
``uwbposed.enrollment`` (JSON: method, base model, seconds and frames per posture, a self-check
accuracy, the compute time).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from uwbposed import outputs
from uwbposed.exits import DataError
from uwbposed.features import FeaturePipeline, FeatureSpec
from uwbposed.model import META_PREFIX, ModelInfo, PostureModel
from uwbposed.posture import Debouncer, PostureConfig
from uwbposed.training.dataset import Dataset, Recording, frames_dataset
from uwbposed.types import Prediction

METHOD = "wearer-trees"
N_TREES = 100
MIN_SAMPLES_LEAF = 1
SHARPEN_POWER = 2.0
MIN_CONFIDENCE = 0.5
"""The enrolled model's own debouncer threshold (metadata ``uwbposed.min_confidence``) on its
sharpened votes; chosen on the whole chain (``uwbposed evaluate``, docs/enrollment.md)."""
# Below this many complete frames a posture is not enrolled (about 0.7 s at 15 Hz).
MIN_FRAMES_PER_POSTURE = 10
MIN_ONNX_AGREEMENT = 0.999
MIN_SELF_CHECK = 0.85
"""A self-check accuracy below this is a model that mistakes the wearer's postures: not written
unless asked for (`evaluate-enrollment`: the dataset's wearers, enrolled from 2 s a posture,
score 0.97-1.00 on their later frames)."""
CONFUSED = 0.25
"""A posture whose self-check frames are taken for one other posture this often is not told apart
from it."""
DEFAULT_BUDGETS_S: tuple[float, ...] = (1.0, 2.0, 3.0, 5.0)
DEFAULT_GAP_S = 1.0

Array = npt.NDArray[np.float32]


class EnrollError(DataError, ValueError):
    """Recordings that cannot enroll a wearer on this model. The message names them."""


class PoorEnrollment(EnrollError):
    """The enrolled model mistakes the wearer's own postures (its self-check): ``redo`` names the
    postures to record again, the worst first."""

    def __init__(self, message: str, redo: Sequence[str]) -> None:
        super().__init__(message)
        self.redo = tuple(redo)


def poor_self_check(figures: dict[str, Any]) -> PoorEnrollment | None:
    """Why a model of these figures must not be written, or None: a self-check accuracy below
    MIN_SELF_CHECK, or two postures it cannot tell apart (CONFUSED)."""
    accuracy = figures.get("self_check_accuracy")
    if accuracy is None:
        return None
    confused = figures.get("self_check_confused", [])
    if accuracy >= MIN_SELF_CHECK and not confused:
        return None
    lines = [f"the enrolled model mistakes the wearer's postures (self-check accuracy {accuracy:.3f}, "
             f"{MIN_SELF_CHECK:g} wanted); model not written"]
    said: set[frozenset[str]] = set()
    for a, b, share in confused:
        if frozenset((a, b)) not in said:
            said.add(frozenset((a, b)))
            lines.append(f"  {a} and {b} cannot be told apart ({share:.0%} of {a}'s frames taken for {b})")
    recall = figures.get("self_check_recall", {})
    redo = list(dict.fromkeys(p for a, b, _ in confused for p in (a, b)))
    redo += [c for c, r in sorted(recall.items(), key=lambda kv: kv[1]) if r < MIN_SELF_CHECK and c not in redo]
    redo.sort(key=lambda c: recall.get(c, 0.0))
    return PoorEnrollment("\n".join(lines), redo)


# ---- checking the recordings -------------------------------------------------------------------


def enrolled_classes(info: ModelInfo, recordings: Sequence[Recording]) -> tuple[str, ...]:
    """The enrolled model's classes: the recordings' labels, those of the base model in its order
    first (the method learns the wearer's own frames only: a label the base lacks is a class
    too, and a base class without a recording is not one of the enrolled model's)."""
    labels = {r.label for r in recordings}
    return (*(c for c in info.classes if c in labels), *sorted(labels - set(info.classes)))


def check_recordings(info: ModelInfo, recordings: Sequence[Recording]) -> None:
    """Refuse recordings whose nodes do not fit the model, or fewer than two postures."""
    if not recordings:
        raise EnrollError("no recordings given")
    problems: list[str] = []
    for rec in recordings:
        seen = {(s.a, s.b) for s in rec.samples}
        missing_pairs = [p for p in info.pairs if p not in seen]
        if missing_pairs:
            seen_nodes = {n for p in seen for n in p}
            missing_nodes = sorted(set(info.nodes) - seen_nodes)
            what = (
                f"node(s) {_ids(missing_nodes)} never ranged"
                if missing_nodes
                else "pair(s) " + " ".join(f"{a}-{b}" for a, b in missing_pairs) + " never ranged"
            )
            problems.append(f"{rec.source}: {what}; the model needs nodes {_ids(info.nodes)}")
    labels = enrolled_classes(info, recordings)
    if len(labels) < 2:
        problems.append(f"recordings of one posture only ({', '.join(labels)}); a model tells two or more apart")
    if problems:
        raise EnrollError("cannot enroll:\n  " + "\n  ".join(problems))


def enrollment_frames(info: ModelInfo, recordings: Sequence[Recording]) -> Dataset:
    """The checked recordings as frames over the model's nodes, classed by their labels
    (:func:`enrolled_classes`); every posture must have enough."""
    check_recordings(info, recordings)
    try:
        ds = frames_dataset(recordings, info.nodes, info.spec.rate_hz, classes=enrolled_classes(info, recordings))
    except ValueError as e:
        raise EnrollError(f"cannot enroll: {e}") from None
    _, keep = FeaturePipeline(enrollment_spec(info)).transform(ds.X, ds.t, ds.segment)
    counts = np.bincount(ds.y[keep], minlength=len(ds.classes))
    short = [f"{c} ({int(counts[i])})" for i, c in enumerate(ds.classes) if counts[i] < MIN_FRAMES_PER_POSTURE]
    if short:
        raise EnrollError(
            f"cannot enroll: too few complete frames for posture(s) {', '.join(short)}; "
            f"need at least {MIN_FRAMES_PER_POSTURE} each (record longer, check the nodes' link)"
        )
    return ds


def enrollment_spec(info: ModelInfo) -> FeatureSpec:
    """The enrolled model's features: the newest frame as it is (window 1), on the base model's
    frame rate. Measured: within one wearer raw frames classify as well as the base model's
    windowed medians (which help across wearers), with no window lag and nothing lost at the
    start of each short enrollment recording."""
    return FeatureSpec(
        name="raw", n_pairs=len(info.pairs), window=1, rate_hz=info.spec.rate_hz, gap_factor=info.spec.gap_factor
    )


# ---- the method --------------------------------------------------------------------------------


def fit_wearer_trees(F: Array, y: npt.NDArray[np.int64], seed: int = 0) -> Any:
    from sklearn.ensemble import ExtraTreesClassifier

    return ExtraTreesClassifier(N_TREES, min_samples_leaf=MIN_SAMPLES_LEAF, random_state=seed, n_jobs=1).fit(F, y)


def sharpen(votes: npt.NDArray[np.floating[Any]], power: float = SHARPEN_POWER) -> Array:
    """``v**p / sum(v**p)`` per row: the exported model's probabilities."""
    q = np.power(np.asarray(votes, np.float64), power)
    out: Array = (q / q.sum(axis=1, keepdims=True)).astype(np.float32)
    return out


def sharpened_onnx(estimator: Any, n_features: int, power: float = SHARPEN_POWER) -> Any:
    """The estimator as ONNX with its probabilities output replaced by :func:`sharpen` of it."""
    from onnx import helper, numpy_helper

    from uwbposed.training import export

    onx = export.to_onnx(estimator, n_features)
    g = onx.graph
    out_name = g.output[1].name
    votes = out_name + "_votes"
    for node in g.node:
        for i, o in enumerate(node.output):
            if o == out_name:
                node.output[i] = votes
    g.initializer.extend(
        [
            numpy_helper.from_array(np.array(power, np.float32), name="sharpen_power"),
            numpy_helper.from_array(np.array([1], np.int64), name="sharpen_axes"),
        ]
    )
    g.node.extend(
        [
            helper.make_node("Pow", [votes, "sharpen_power"], ["sharpen_pow"], name="SharpenPow"),
            helper.make_node(
                "ReduceSum", ["sharpen_pow", "sharpen_axes"], ["sharpen_sum"], keepdims=1, name="SharpenSum"
            ),
            helper.make_node("Div", ["sharpen_pow", "sharpen_sum"], [out_name], name="SharpenDiv"),
        ]
    )
    return onx


@dataclass
class Adapted:
    """An enrolled model in memory, and the figures that go into its metadata."""

    onnx: Any
    spec: FeatureSpec
    figures: dict[str, Any] = field(default_factory=dict)


def adapt(info: ModelInfo, ds: Dataset, seed: int = 0, self_check: bool = True) -> Adapted:
    """Fit the wearer's model on the enrollment frames ``ds`` and export it (in memory).

    The features are :func:`enrollment_spec`: same nodes, pairs and frame rate as the base model.
    """
    t0 = time.perf_counter()
    spec = enrollment_spec(info)
    F, keep = FeaturePipeline(spec).transform(ds.X, ds.t, ds.segment)
    y = ds.y[keep]
    est = fit_wearer_trees(F, y, seed)
    onx = sharpened_onnx(est, F.shape[1])
    agreement = _onnx_agreement(est, onx, F)
    if agreement < MIN_ONNX_AGREEMENT:
        raise EnrollError(
            f"onnxruntime and scikit-learn disagree on {1 - agreement:.2%} of the frames; model not written"
        )
    figures: dict[str, Any] = {
        "method": METHOD,
        "estimator": f"ExtraTreesClassifier(n_estimators={N_TREES}, min_samples_leaf={MIN_SAMPLES_LEAF}), "
        f"votes sharpened v**{SHARPEN_POWER:g}",
        "frames": {c: int(np.sum(y == i)) for i, c in enumerate(ds.classes)},
        "seconds": {c: round(_seconds(ds, i), 2) for i, c in enumerate(ds.classes)},
        "onnx_agreement": round(agreement, 5),
    }
    if self_check:
        check = _self_check(ds, spec, seed)
        figures["self_check_accuracy"] = check.accuracy if check is not None else None
        if check is not None:
            figures["self_check_recall"] = check.recall
            figures["self_check_confused"] = check.confused
    figures["compute_s"] = round(time.perf_counter() - t0, 3)
    return Adapted(onx, spec, figures)


def _seconds(ds: Dataset, label: int) -> float:
    total = 0.0
    for s in np.unique(ds.segment[ds.y == label]):
        t = ds.t[ds.segment == s]
        total += float(t[-1] - t[0]) + 1.0 / ds.rate_hz
    return total


@dataclass
class SelfCheck:
    accuracy: float
    recall: dict[str, float]  # posture -> the fraction of its frames recognised
    confused: list[tuple[str, str, float]]  # (posture, taken for, fraction of its frames), CONFUSED or more


def _self_check(ds: Dataset, spec: FeatureSpec, seed: int) -> SelfCheck | None:
    """Accuracy on the last third of every recording of a model fitted on the first two thirds
    (the time split, so near-duplicate neighbouring frames cannot flatter it), each posture's
    recall, and the postures taken for another."""
    first = np.zeros(len(ds.X), bool)
    last = np.zeros(len(ds.X), bool)
    for s in np.unique(ds.segment):
        m = ds.segment == s
        t = ds.t[m]
        cut = t[0] + (t[-1] - t[0]) * 2 / 3
        first |= m & (ds.t < cut)
        last |= m & (ds.t >= cut)
    pipe = FeaturePipeline(spec)
    a, b = ds.subset(first), ds.subset(last)
    Fa, ka = pipe.transform(a.X, a.t, a.segment)
    Fb, kb = pipe.transform(b.X, b.t, b.segment)
    if len(set(a.y[ka].tolist())) < len(ds.classes) or len(Fb) == 0:
        return None
    pred = fit_wearer_trees(Fa, a.y[ka], seed).predict(Fb)
    truth = b.y[kb]
    recall: dict[str, float] = {}
    confused: list[tuple[str, str, float]] = []
    for i, c in enumerate(ds.classes):
        mine = pred[truth == i]
        if not len(mine):
            continue
        recall[c] = round(float(np.mean(mine == i)), 4)
        for j, other in enumerate(ds.classes):
            share = float(np.mean(mine == j))
            if j != i and share >= CONFUSED:
                confused.append((c, other, round(share, 4)))
    confused.sort(key=lambda x: -x[2])
    return SelfCheck(round(float(np.mean(pred == truth)), 4), recall, confused)


def _onnx_agreement(est: Any, onx: Any, F: Array) -> float:
    from uwbposed.training import export

    if len(F) == 0:
        return 1.0
    sess = export.session(onx)
    names = [o.name for o in sess.get_outputs()]
    labels, probs = sess.run(names[:2], {sess.get_inputs()[0].name: F.astype(np.float32)})
    ref = sharpen(est.predict_proba(F))
    same_label = np.asarray(labels).reshape(-1) == est.predict(F)
    same_probs = np.all(np.abs(np.asarray(probs) - ref) < 1e-4, axis=1)
    return float(np.mean(same_label & same_probs))


# ---- enrolling: base model + recordings -> wearer's model file ---------------------------------


@dataclass
class EnrollResult:
    path: Path
    wearer: str
    figures: dict[str, Any]
    wall_s: float
    classes: tuple[str, ...] = ()  # the enrolled model's
    base_classes: tuple[str, ...] = ()


def enrollment_metadata(
    info: ModelInfo, spec: FeatureSpec, wearer: str, figures: dict[str, Any], sources: list[str],
    classes: Sequence[str] | None = None, X: npt.NDArray[np.float32] | None = None,
) -> dict[str, str]:
    """The base model's metadata with the enrollment on top: its contract (nodes, pairs, rate),
    the enrolled ``classes`` (default: the base model's), its body floors lowered to the
    wearer's own frames ``X``."""
    from uwbposed.stance import body_floors
    from uwbposed.training import export

    floor = info.body_floor
    if floor is not None and X is not None and len(X):
        own = body_floors(X)
        floor = tuple(min(a, b) for a, b in zip(floor, own, strict=True))
    base = info.metadata
    meta = export.contract_metadata(
        info.classes if classes is None else tuple(classes),
        info.nodes,
        spec,
        wearers=[wearer],
        source=f"enrollment of {wearer}: {len(sources)} recording(s)",
        estimator=f"{METHOD}: {figures['estimator']}",
        lowo={},
        min_confidence=MIN_CONFIDENCE,
        body_floor=floor,
    )
    enrollment = dict(figures)
    enrollment["base_model"] = {
        "file": info.path.name,
        "estimator": base.get(META_PREFIX + "estimator", ""),
        "created": base.get(META_PREFIX + "created", ""),
        "training_wearers": json.loads(base.get(META_PREFIX + "training_wearers", "[]")),
    }
    enrollment["recordings"] = sources
    meta[META_PREFIX + "wearer"] = wearer
    meta[META_PREFIX + "enrollment"] = json.dumps(enrollment, sort_keys=True)
    return meta


def enroll(
    base: str | Path | None,
    recordings: Sequence[Recording],
    output: str | Path,
    wearer: str,
    seed: int = 0,
    accept_poor: bool = False,
    *,
    force: bool = False,
) -> EnrollResult:
    """Check the recordings against the base model, adapt, export ``output`` with its metadata.
    PoorEnrollment, nothing written, if the self-check finds it mistakes the wearer's postures
    (unless ``accept_poor``)."""
    from uwbposed.training import export

    t0 = time.perf_counter()
    info = PostureModel.load(base).info
    ds = enrollment_frames(info, recordings)
    adapted = adapt(info, ds, seed)
    if not accept_poor and (poor := poor_self_check(adapted.figures)) is not None:
        raise poor
    meta = enrollment_metadata(info, adapted.spec, wearer, adapted.figures, [Path(r.source).name for r in recordings],
                               ds.classes, X=ds.X)
    export.set_metadata(adapted.onnx, meta)
    path = export.save(adapted.onnx, output, force=force)
    PostureModel.load(path)  # what the daemon will do: refuse to report success on a bad file
    return EnrollResult(path, wearer, adapted.figures, round(time.perf_counter() - t0, 3), ds.classes, info.classes)


# ---- the experiment ----------------------------------------------------------------------------


def debounced_accuracy(
    classes: Sequence[str],
    t: npt.NDArray[np.float64],
    segment: npt.NDArray[np.int64],
    y: npt.NDArray[np.int64],
    probs: Array,
    config: PostureConfig | None = None,
    model_min_confidence: float | None = None,
) -> tuple[float, float]:
    """Each recording through a fresh Debouncer (the model's own threshold unless the config
    sets one): accuracy of the state where it is not None, and the fraction of frames where it
    is None (unsure: robots hold still)."""
    right = decided = unsure = 0
    for s in np.unique(segment):
        rows = np.nonzero(segment == s)[0]
        deb = Debouncer(config or PostureConfig(), model_min_confidence)
        best = probs[rows].argmax(axis=1)
        for r, b in zip(rows, best, strict=True):
            state = deb.push(float(t[r]), Prediction(float(t[r]), classes[int(b)], float(probs[r, b]))).state
            if state is None:
                unsure += 1
            else:
                decided += 1
                right += state == classes[int(y[r])]
    accuracy = right / decided if decided else float("nan")
    return accuracy, (unsure / len(y) if len(y) else float("nan"))


def split_wearer(
    ds: Dataset, wearer: str, budget_s: float, test_from_s: float
) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
    """Enrollment frames (the first ``budget_s`` of every recording of the wearer) and test
    frames (from ``test_from_s`` after each recording's first frame to its end)."""
    enrol = np.zeros(len(ds.X), bool)
    test = np.zeros(len(ds.X), bool)
    for s in np.unique(ds.segment[ds.wearer == wearer]):
        m = ds.segment == s
        t0 = ds.t[m].min()
        enrol |= m & (ds.t < t0 + budget_s)
        test |= m & (ds.t >= t0 + test_from_s)
    return enrol, test


Scorer = Callable[[Dataset, Dataset, Dataset, int], tuple[Array, npt.NDArray[np.intp]] | None]
"""(base training set, enrollment set, test set, seed) -> probabilities of the test frames that
have features, and the indices of those frames; None if the method cannot fit on this budget
(a feature window longer than the enrollment recordings)."""


def _features(ds: Dataset, spec: FeatureSpec) -> tuple[Array, npt.NDArray[np.intp]]:
    """A recording's features; a feature baseline (the base model's stance) is the wearer's own
    over all their frames, what a stream of theirs comes to (see ``models.features``)."""
    from uwbposed.training.ours import wearer_baseline

    return FeaturePipeline(spec).transform(ds.X, ds.t, ds.segment, wearer_baseline(ds, spec))


def _alt_wearer(build: Callable[[], Any], power: float = 1.0, base_features: bool = False) -> Callable[..., Scorer]:
    """A model of the wearer's frames only (``base_features``: on the base model's pipeline)."""

    def make(base_spec: FeatureSpec, enrol_spec: FeatureSpec, base_model: str) -> Scorer:
        spec = base_spec if base_features else enrol_spec

        def score(
            _base: Dataset, enrol: Dataset, test: Dataset, seed: int
        ) -> tuple[Array, npt.NDArray[np.intp]] | None:
            F, k = _features(enrol, spec)
            if len(set(enrol.y[k].tolist())) < len(enrol.classes):
                return None
            est = build().fit(F, enrol.y[k])
            Ft, kt = _features(test, spec)
            return sharpen(est.predict_proba(Ft), power), kt

        return score

    return make


def _alt_retrain(base_spec: FeatureSpec, enrol_spec: FeatureSpec, base_model: str) -> Scorer:
    """The base model refitted on its training frames plus the wearer's, the wearer's replicated
    to weigh as much as all the others (the registry's fits take no sample weights)."""

    def score(base: Dataset, enrol: Dataset, test: Dataset, seed: int) -> tuple[Array, npt.NDArray[np.intp]] | None:
        from uwbposed.training import models

        rep = max(1, round(len(base.X) / max(len(enrol.X), 1)))
        first = int(base.segment.max()) + 1
        parts = [base] + [
            Dataset(
                enrol.X,
                enrol.y,
                enrol.t,
                enrol.wearer,
                enrol.segment + first * (i + 1),
                enrol.classes,
                enrol.nodes,
                enrol.rate_hz,
            )
            for i in range(rep)
        ]
        both = Dataset(
            np.concatenate([d.X for d in parts]),
            np.concatenate([d.y for d in parts]),
            np.concatenate([d.t for d in parts]),
            np.concatenate([d.wearer for d in parts]),
            np.concatenate([d.segment for d in parts]),
            base.classes,
            base.nodes,
            base.rate_hz,
        )
        fitted = models.fit(base_model, both, models.FitOptions(seed=seed, probabilities=True))
        Ft, kt = _features(test, fitted.spec)
        return np.asarray(fitted.estimator.predict_proba(Ft), np.float32), kt

    return score


def _alternatives() -> dict[str, Callable[..., Scorer]]:
    from sklearn.discriminant_analysis import LinearDiscriminantAnalysis
    from sklearn.ensemble import ExtraTreesClassifier
    from sklearn.neighbors import KNeighborsClassifier
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    def trees() -> Any:
        return ExtraTreesClassifier(N_TREES, min_samples_leaf=MIN_SAMPLES_LEAF, random_state=0)

    return {
        "wearer-trees-unsharpened": _alt_wearer(trees),
        "wearer-trees-base-features": _alt_wearer(trees, SHARPEN_POWER, base_features=True),
        "wearer-lda": _alt_wearer(LinearDiscriminantAnalysis),
        "wearer-knn5": _alt_wearer(lambda: make_pipeline(StandardScaler(), KNeighborsClassifier(5))),
        "retrain-weighted": _alt_retrain,
    }


def experiment(
    ds: Dataset,
    *,
    budgets: Sequence[float] = DEFAULT_BUDGETS_S,
    gap_s: float = DEFAULT_GAP_S,
    base_model: str = "ours",
    alternatives: Sequence[str] = (),
    seed: int = 0,
    workdir: str | Path | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Leave one wearer out: the base model fitted on the other wearers (zero-shot), then enrolled
    with the first ``budget`` seconds of each of the wearer's recordings, all tested on the same
    frames: from ``max(budgets) + gap_s`` after each recording's start to its end. The enrolled
    model is exported and run through onnxruntime, as ``uwbposed enroll`` does."""
    import tempfile
    import warnings

    from uwbposed.training import export, models

    budgets = sorted(float(b) for b in budgets)
    test_from = budgets[-1] + gap_s
    alts = _alternatives()
    unknown = [a for a in alternatives if a not in alts]
    if unknown:
        raise ValueError(f"unknown alternative(s) {', '.join(unknown)}; choose from {', '.join(alts)}")
    tmp = tempfile.TemporaryDirectory() if workdir is None else None
    folder = Path(workdir if workdir is not None else tmp.name)  # type: ignore[union-attr]
    results: dict[str, Any] = {
        "meta": {
            "budgets_s": budgets,
            "gap_s": gap_s,
            "test_from_s": test_from,
            "base_model": base_model,
            "method": METHOD,
            "posture_config": PostureConfig().model_dump(),
            "wearers": ds.wearers,
            "frames": len(ds.X),
        },
        "wearers": {},
    }
    try:
        for w in ds.wearers:
            base_ds = ds.subset(ds.wearer != w)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                fitted = models.fit(base_model, base_ds, models.FitOptions(seed=seed, probabilities=True))
            _, test_mask = split_wearer(ds, w, 0.0, test_from)
            test = ds.subset(test_mask)
            Ft, kt = _features(test, fitted.spec)
            P0 = np.asarray(fitted.estimator.predict_proba(Ft), np.float32)
            row: dict[str, Any] = {"test_frames": len(kt),
                                   "zero_shot": _scores(test, kt, P0, fitted.min_confidence)}
            log(
                f"{w}: zero-shot frame {row['zero_shot']['frame_accuracy']:.3f} "
                f"debounced {row['zero_shot']['debounced_accuracy']:.3f}"
            )
            onx = export.to_onnx(fitted.estimator, Ft.shape[1])
            export.set_metadata(
                onx,
                export.contract_metadata(
                    ds.classes,
                    ds.nodes,
                    fitted.spec,
                    wearers=base_ds.wearers,
                    source="enrollment experiment",
                    estimator=base_model,
                ),
            )
            base_path = export.save(onx, folder / f"base-without-{w}.onnx", force=True)
            info = PostureModel.load(base_path).info
            row["enrolled"] = {}
            row["alternatives"] = {a: {} for a in alternatives}
            for b in budgets:
                enrol_mask, _ = split_wearer(ds, w, b, test_from)
                enrol = ds.subset(enrol_mask)
                t0 = time.perf_counter()
                adapted = adapt(info, enrol, seed, self_check=False)
                export.set_metadata(adapted.onnx, enrollment_metadata(info, adapted.spec, w, adapted.figures, [],
                                                                         X=enrol.X))
                path = export.save(adapted.onnx, folder / f"{w}-{b:g}s.onnx", force=True)
                wall = time.perf_counter() - t0
                model = PostureModel.load(path)
                Fe, ke = _features(test, model.info.spec)
                _, P = model.predict_features(Fe)
                sc = _scores(test, ke, P, model.info.min_confidence) | {
                    "enroll_frames": len(enrol.X),
                    "adapt_export_s": round(wall, 3),
                    "model_bytes": path.stat().st_size,
                }
                row["enrolled"][f"{b:g}"] = sc
                log(
                    f"{w}: enrolled {b:g} s/posture: frame {sc['frame_accuracy']:.3f} "
                    f"debounced {sc['debounced_accuracy']:.3f} unsure {sc['unsure_fraction']:.3f} "
                    f"({wall:.2f} s adapt+export)"
                )
                for a in alternatives:
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        got = alts[a](fitted.spec, adapted.spec, base_model)(base_ds, enrol, test, seed)
                    row["alternatives"][a][f"{b:g}"] = None if got is None else _scores(test, got[1], got[0],
                                                                                         MIN_CONFIDENCE)
            results["wearers"][w] = row
    finally:
        if tmp is not None:
            tmp.cleanup()
    results["summary"] = summarise(results)
    return results


def _scores(test: Dataset, keep: npt.NDArray[np.intp], probs: Array,
            min_confidence: float | None) -> dict[str, float]:
    y = test.y[keep]
    deb, unsure = debounced_accuracy(test.classes, test.t[keep], test.segment[keep], y, probs, None, min_confidence)
    return {
        "frame_accuracy": round(float(np.mean(probs.argmax(axis=1) == y)), 4),
        "debounced_accuracy": round(deb, 4),
        "unsure_fraction": round(unsure, 4),
    }


def summarise(results: dict[str, Any]) -> dict[str, Any]:
    """Per budget: worst frame and debounced accuracy over the wearers, and the worst time."""
    out: dict[str, Any] = {}
    rows = results["wearers"].values()
    for b in results["meta"]["budgets_s"]:
        key = f"{b:g}"
        e = [r["enrolled"][key] for r in rows]
        out[key] = {
            "worst_frame_accuracy": min(x["frame_accuracy"] for x in e),
            "worst_debounced_accuracy": min(x["debounced_accuracy"] for x in e),
            "max_unsure_fraction": max(x["unsure_fraction"] for x in e),
            "max_adapt_export_s": max(x["adapt_export_s"] for x in e),
        }
    z = [r["zero_shot"] for r in rows]
    out["zero_shot"] = {
        "worst_frame_accuracy": min(x["frame_accuracy"] for x in z),
        "worst_debounced_accuracy": min(x["debounced_accuracy"] for x in z),
    }
    return out


def report_markdown(results: dict[str, Any], command: str = "") -> str:
    meta = results["meta"]
    budgets = [f"{b:g}" for b in meta["budgets_s"]]
    lines = [
        "# Wearer enrollment: zero-shot vs enrolled",
        "",
        f"Leave one wearer out: the base model (`{meta['base_model']}`) is trained on the other wearers; "
        f"the held-out wearer is enrolled with the first {', '.join(budgets)} s of each posture "
        f"(method `{meta['method']}`, exported to ONNX and run by onnxruntime) and everything is tested "
        f"on the same frames: from {meta['test_from_s']:g} s after each recording's start to its end "
        f"(at least {meta['gap_s']:g} s after the largest enrollment budget; windows never span the gap).",
        "Debounced: each test recording through `Debouncer(PostureConfig())` (the default debouncer, with "
        "each model's own threshold: its `uwbposed.min_confidence`), the state compared with the truth where "
        "it is not None; *unsure* is the fraction of frames where it is None. The whole chain (logs of "
        "shuffled postures through the daemon) is in `report.md`.",
        "",
    ]
    if command:
        lines += [f"Command: `{command}`", ""]
    head = (
        "| wearer | test frames | zero-shot | "
        + " | ".join(f"{b} s: frame / debounced / unsure" for b in budgets)
        + " |"
    )
    lines += [head, "|---" * (3 + len(budgets)) + "|"]
    for w, r in results["wearers"].items():
        z = r["zero_shot"]
        cells = [_cell(z)] + [_cell(r["enrolled"][b]) for b in budgets]
        lines.append(f"| {w} | {r['test_frames']} | " + " | ".join(cells) + " |")
    lines += ["", "Each cell: frame accuracy / debounced posture accuracy / unsure fraction."]
    lines += ["", "Compute (adapt + export + write, wall time, this machine), worst over the wearers:", ""]
    lines += [
        "| s per posture | enrollment frames (mean) | adapt+export s (max) | model bytes (max) |",
        "|---|---|---|---|",
    ]
    for b in budgets:
        e = [r["enrolled"][b] for r in results["wearers"].values()]
        lines.append(
            f"| {b} | {np.mean([x['enroll_frames'] for x in e]):.0f} | "
            f"{max(x['adapt_export_s'] for x in e):.2f} | {max(x['model_bytes'] for x in e)} |"
        )
    alts = sorted({a for r in results["wearers"].values() for a in r.get("alternatives", {})})
    if alts:
        lines += ["", "Alternatives (scikit-learn, same splits): frame / debounced / unsure", ""]
        lines += [
            "| method | s | " + " | ".join(results["wearers"]) + " |",
            "|---|---" + "|---" * len(results["wearers"]) + "|",
        ]
        for a in alts:
            for b in budgets:
                cells = [_cell(r["alternatives"][a][b]) for r in results["wearers"].values()]
                lines.append(f"| {a} | {b} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _cell(x: dict[str, float] | None) -> str:
    if x is None:
        return "n/a"
    return f"{x['frame_accuracy']:.3f} / {x['debounced_accuracy']:.3f} / {x['unsure_fraction']:.3f}"


def write_report(results: dict[str, Any], out_dir: str | Path, command: str = "", *, force: bool = False) -> Path:
    """``enrollment.json`` and ``enrollment.md`` in ``out_dir`` (``force``: replace them; else
    OutputError before either is written)."""
    out = Path(out_dir)
    for name in ("enrollment.json", "enrollment.md"):
        outputs.check(out / name, force)
    out.mkdir(parents=True, exist_ok=True)
    outputs.write_text(out / "enrollment.json", json.dumps(results, indent=2, sort_keys=True) + "\n", force=force)
    return outputs.write_text(out / "enrollment.md", report_markdown(results, command), force=force)


def _ids(xs: Sequence[int]) -> str:
    return ",".join(str(x) for x in sorted(xs))
