"""The registry of classifiers that `uwbposed train` and `uwbposed evaluate` know by name.

Each entry turns a training Dataset into a fitted estimator and the FeatureSpec it was fitted
on. Features always come from ``FeaturePipeline(spec).transform(ds.X, ds.t, ds.segment)`` (the
serving pipeline), labels from the kept frames.

- ``knn``, ``svm``, ``mlp``: the paper's three model families on raw frames, tuned on inner folds
  that leave one training wearer out (KNN: k by the elbow method; SVM: grid over C and gamma).
- ``knn-paper``, ``svm-paper``, ``mlp-paper``: exactly as the dataset README configures them.
- ``ours``: from :mod:`uwbposed.training.ours` (its choices nested on the whole chain; it
  carries its own debouncer threshold, ``Fitted.min_confidence``).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from uwbposed.features import FeaturePipeline, FeatureSpec
from uwbposed.training.dataset import Dataset

KNN_KS: tuple[int, ...] = (1, 2, 3, 4, 5, 7, 9, 12, 15, 20, 25, 31, 41)
SVM_GRID: dict[str, list[float]] = {"C": [1.0, 10.0, 100.0], "gamma": [0.03, 0.1, 0.3]}
SVM_GRID_QUICK: dict[str, list[float]] = {"C": [1.0, 10.0], "gamma": [0.1, 0.3]}
# Consecutive frames (15 Hz) of one held posture are near duplicates: inner tuning folds train
# on every INNER_STRIDE-th frame, which costs little accuracy and saves most of the time.
INNER_STRIDE = 3
INNER_STRIDE_QUICK = 6


@dataclass(frozen=True)
class FitOptions:
    seed: int = 0
    quick: bool = False
    # Hyperparameters to use as given (skips inner tuning), e.g. in the noise/ablation runs.
    params: dict[str, Any] | None = None
    # Calibrated probabilities for estimators that need extra work for them (SVM): only for a
    # model that ships, where the probability becomes the reported confidence.
    probabilities: bool = False
    # Worker processes for inner tuning (1 inside evaluate, whose folds already run in parallel).
    n_jobs: int = 1


@dataclass
class Fitted:
    spec: FeatureSpec
    estimator: Any
    params: dict[str, Any] = field(default_factory=dict)
    # Diagnostics of the tuning (the KNN elbow curve, the SVM grid), for the report.
    tuning: dict[str, Any] = field(default_factory=dict)
    # The model's own debouncer threshold (ONNX metadata uwbposed.min_confidence); None: none.
    min_confidence: float | None = None


@dataclass(frozen=True)
class ModelKind:
    name: str
    description: str
    fit: Callable[[Dataset, FitOptions], Fitted]
    # False when skl2onnx's graph is too slow to ship (KNN keeps all training frames).
    shippable: bool = True


def raw_spec(n_pairs: int) -> FeatureSpec:
    return FeatureSpec(name="raw", n_pairs=n_pairs, window=1)


def features(ds: Dataset, spec: FeatureSpec) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int64]]:
    """Serving-pipeline features of a dataset and the labels of the frames they belong to. A
    feature baseline (ours' stance) is each wearer's own over all their frames, what a stream
    of that wearer comes to (the recordings hold one posture each, so a running one would be
    that posture's)."""
    from uwbposed.training.ours import wearer_baseline

    F, keep = FeaturePipeline(spec).transform(ds.X, ds.t, ds.segment, wearer_baseline(ds, spec))
    return F, ds.y[keep]


def _groups(ds: Dataset, spec: FeatureSpec) -> npt.NDArray[np.str_]:
    _, keep = FeaturePipeline(spec).transform(ds.X, ds.t, ds.segment)
    return ds.wearer[keep]


# ---- KNN -------------------------------------------------------------------------------------


def knn_votes(
    neighbour_labels: npt.NDArray[np.int64], ks: Sequence[int], n_classes: int
) -> dict[int, npt.NDArray[np.int64]]:
    """Majority vote of the first k neighbours for every k, from one neighbour query.

    Ties go to the lowest class index, as scikit-learn's uniform-weight vote does.
    """
    onehot = np.eye(n_classes, dtype=np.int32)[neighbour_labels]  # (n, K, C)
    counts = np.cumsum(onehot, axis=1)
    return {k: counts[:, k - 1, :].argmax(axis=1) for k in ks}


def elbow(xs: Sequence[float], errors: Sequence[float]) -> int:
    """Index of the elbow of a falling error curve (the point furthest below the chord).

    If the error does not fall from the first to the last point, there is no elbow and the
    minimum is taken.
    """
    x = np.asarray(xs, float)
    e = np.asarray(errors, float)
    if len(x) < 3 or e[-1] >= e[0]:
        return int(np.argmin(e))
    xn = (x - x[0]) / (x[-1] - x[0])
    en = (e - e[-1]) / (e[0] - e[-1])
    # Distance below the chord from (0, 1) to (1, 0), i.e. below the line en = 1 - xn.
    below = (1.0 - xn) - en
    return int(np.argmax(below))


def _fit_knn(ds: Dataset, opt: FitOptions) -> Fitted:
    from sklearn.neighbors import KNeighborsClassifier

    spec = raw_spec(len(ds.pairs))
    F, y = features(ds, spec)
    tuning: dict[str, Any] = {}
    if opt.params is not None:
        k = int(opt.params["k"])
    else:
        groups = _groups(ds, spec)
        stride = INNER_STRIDE_QUICK if opt.quick else INNER_STRIDE
        ks = [k for k in KNN_KS if k <= max(1, len(F) // 2)]
        errs = np.zeros(len(ks))
        inner = sorted(set(groups.tolist()))
        for w in inner:
            te = groups == w
            tr_idx = np.nonzero(~te)[0][::stride]
            if len(tr_idx) < max(ks):
                continue
            nn = KNeighborsClassifier(n_neighbors=max(ks), metric="manhattan").fit(F[tr_idx], y[tr_idx])
            idx = nn.kneighbors(F[te], return_distance=False)
            votes = knn_votes(y[tr_idx][idx], ks, len(ds.classes))
            errs += np.array([np.mean(votes[k] != y[te]) for k in ks]) / len(inner)
        k = ks[elbow(ks, errs.tolist())] if len(inner) > 1 else 2
        tuning = {"ks": ks, "inner_error": errs.round(5).tolist(), "chosen_k": k}
    est = KNeighborsClassifier(n_neighbors=k, metric="manhattan").fit(F, y)
    return Fitted(spec, est, {"k": k}, tuning)


def _fit_knn_paper(ds: Dataset, opt: FitOptions) -> Fitted:
    from sklearn.neighbors import KNeighborsClassifier

    spec = raw_spec(len(ds.pairs))
    F, y = features(ds, spec)
    return Fitted(spec, KNeighborsClassifier(n_neighbors=2, metric="manhattan").fit(F, y), {"k": 2})


# ---- SVM -------------------------------------------------------------------------------------


def _svc(C: float, gamma: float, probability: bool = False, seed: int = 0) -> Any:
    from sklearn.svm import SVC

    # scikit-learn >= 1.9 warns whenever `probability` is passed at all, so pass it only if set.
    if probability:
        return SVC(kernel="rbf", C=C, gamma=gamma, probability=True, random_state=seed)
    return SVC(kernel="rbf", C=C, gamma=gamma)


def _fit_svc(F: npt.NDArray[np.float32], y: npt.NDArray[np.int64], C: float, gamma: float, opt: FitOptions) -> Any:
    # probability=True gives the calibrated probabilities the daemon reports as confidence;
    # scikit-learn >= 1.9 warns that it will go away (1.11), which does not concern us yet.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        return _svc(C, gamma, probability=opt.probabilities, seed=opt.seed).fit(F, y)


def _fit_svm(ds: Dataset, opt: FitOptions) -> Fitted:
    spec = raw_spec(len(ds.pairs))
    F, y = features(ds, spec)
    tuning: dict[str, Any] = {}
    if opt.params is not None:
        C, gamma = float(opt.params["C"]), float(opt.params["gamma"])
    else:
        C, gamma, tuning = _tune_svm(F, y, _groups(ds, spec), opt)
    return Fitted(spec, _fit_svc(F, y, C, gamma, opt), {"C": C, "gamma": gamma}, tuning)


def _tune_svm(
    F: npt.NDArray[np.float32], y: npt.NDArray[np.int64], groups: npt.NDArray[np.str_], opt: FitOptions
) -> tuple[float, float, dict[str, Any]]:
    from sklearn.model_selection import GridSearchCV, GroupKFold

    grid = SVM_GRID_QUICK if opt.quick else SVM_GRID
    n_groups = len(set(groups.tolist()))
    if n_groups < 2:
        return 1.0, 0.1, {}
    stride = INNER_STRIDE_QUICK if opt.quick else INNER_STRIDE
    sub = np.arange(0, len(F), stride)
    search = GridSearchCV(
        _svc(1.0, 0.1),
        {"C": grid["C"], "gamma": grid["gamma"]},
        cv=GroupKFold(n_splits=n_groups),
        scoring="accuracy",
        refit=False,
        n_jobs=opt.n_jobs,
    )
    search.fit(F[sub], y[sub], groups=groups[sub])
    best = search.best_params_
    tuning = {
        "grid": grid,
        "inner_accuracy": [
            {"C": p["C"], "gamma": p["gamma"], "accuracy": round(float(s), 5)}
            for p, s in zip(search.cv_results_["params"], search.cv_results_["mean_test_score"], strict=True)
        ],
    }
    return float(best["C"]), float(best["gamma"]), tuning


def _fit_svm_paper(ds: Dataset, opt: FitOptions) -> Fitted:
    spec = raw_spec(len(ds.pairs))
    F, y = features(ds, spec)
    return Fitted(spec, _fit_svc(F, y, 1.0, 0.1, opt), {"C": 1.0, "gamma": 0.1})


# ---- MLP -------------------------------------------------------------------------------------


def _fit_mlp(ds: Dataset, opt: FitOptions) -> Fitted:
    from sklearn.neural_network import MLPClassifier

    spec = raw_spec(len(ds.pairs))
    F, y = features(ds, spec)
    # The paper's (100,) network; early stopping on a held-out tenth ends the fit in a few
    # seconds instead of the ~20 s that 1000 fixed iterations take.
    est = MLPClassifier((100,), max_iter=1000, early_stopping=True, random_state=opt.seed).fit(F, y)
    return Fitted(spec, est, {"hidden": [100], "early_stopping": True})


def _fit_mlp_paper(ds: Dataset, opt: FitOptions) -> Fitted:
    from sklearn.neural_network import MLPClassifier

    spec = raw_spec(len(ds.pairs))
    F, y = features(ds, spec)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # ConvergenceWarning at max_iter is the paper's setting
        est = MLPClassifier((100,), max_iter=1000, random_state=opt.seed).fit(F, y)
    return Fitted(spec, est, {"hidden": [100], "max_iter": 1000})


# ---- ours ------------------------------------------------------------------------------------


def _fit_ours(ds: Dataset, opt: FitOptions) -> Fitted:
    from uwbposed.training import ours

    spec, est, choice = ours.fit_ours(ds, opt.seed, params=opt.params, quick=opt.quick)
    tuning = {"selection": choice.inner} if choice.inner else {}
    return Fitted(spec, est, choice.params(), tuning, min_confidence=choice.min_confidence)


REGISTRY: dict[str, ModelKind] = {
    k.name: k
    for k in (
        ModelKind("knn", "KNN, Manhattan, k by the elbow method (inner folds by wearer)", _fit_knn, False),
        ModelKind("svm", "SVM, RBF, C and gamma by grid search (inner folds by wearer)", _fit_svm),
        ModelKind("mlp", "MLP (100,), early stopping", _fit_mlp),
        ModelKind("ours", "ours (uwbposed.training.ours)", _fit_ours),
        ModelKind("knn-paper", "KNN k=2, Manhattan (paper)", _fit_knn_paper, False),
        ModelKind("svm-paper", "SVM RBF C=1 gamma=0.1 (paper)", _fit_svm_paper),
        ModelKind("mlp-paper", "MLP (100,), max_iter 1000 (paper)", _fit_mlp_paper),
    )
}
PAPER_MODELS = ("knn-paper", "svm-paper", "mlp-paper")


def window_of(name: str, n_pairs: int) -> int:
    """Frames of temporal context the named model's features use (before fitting it)."""
    if name == "ours":
        from uwbposed.training import ours

        return max(ours.WINDOWS)
    return 1


def get(name: str) -> ModelKind:
    try:
        return REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown model {name!r}; choose from {', '.join(REGISTRY)}") from None


def fit(name: str, ds: Dataset, opt: FitOptions | None = None) -> Fitted:
    """Fit the named model on every frame of ``ds``."""
    present = sorted(set(ds.y.tolist()))
    if len(present) < 2:
        raise ValueError("training needs frames of at least two postures")
    return get(name).fit(ds, opt or FitOptions())
