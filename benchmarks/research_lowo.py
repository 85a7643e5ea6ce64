"""Leave-one-wearer-out figures of docs/model-research.md: the paper's three baselines and ours.

    .venv/bin/python benchmarks/research_lowo.py [--data ../shared/datasets/uwb-posture]
        [--cache /tmp/ds_body.npz] [--skip-baselines] [--skip-nested]

Reads the dataset (never needed by the tests). Prints one Markdown table row per model with
every fold's accuracy. "nested" rows choose inside each outer fold by an inner leave-one-wearer-out over
the training wearers only, so the held-out wearer never influences a choice: the median
features' (window, C, per-feature scaling) and the quantile ranks' (feature set median or
quantile_ranks; window; C), and ours' own (window, C, stance baseline, temperature, threshold,
debouncer on the whole chain, ``uwbposed.training.ours.select``). "ours (fixed)" is the shipped
design. Frame accuracy on the recordings (a stance baseline is the wearer's own); the whole
chain's figures are ``uwbposed evaluate``'s.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from uwbposed.features import FeaturePipeline, FeatureSpec
from uwbposed.training import ours
from uwbposed.training.bags import iter_dataset_dir
from uwbposed.training.dataset import Dataset, frames_dataset
from uwbposed.training.ours import build_ours, fit_ours

NESTED_WINDOWS = (15, 30)
NESTED_SCALED = (False, True)
NESTED_CS = (0.003, 0.03, 0.1, 0.3)
NESTED2_SETS = ("median", "quantile_ranks")
NESTED2_WINDOWS = (30, 45)
NESTED2_CS = (0.03, 0.1, 0.3)


def load(data: Path, cache: Path) -> Dataset:
    if cache.exists():
        return Dataset.load(cache)
    ds = frames_dataset(iter_dataset_dir(data))
    ds.save(cache)
    return ds


def fit_median_lr(
    ds: Dataset, window: int, c: float, scaled: bool = False, name: str = "median"
) -> tuple[FeatureSpec, Any]:
    """Our design with other choices: feature set, window, C, per-feature scaling (ours has none)."""
    spec = FeatureSpec(name=name, n_pairs=ds.X.shape[1], window=window)
    feats, keep = FeaturePipeline(spec).transform(ds.X, ds.t, ds.segment)
    est = build_ours(0).set_params(logisticregression__C=c, standardscaler__with_std=scaled)
    return spec, est.fit(feats, ds.y[keep])


def accuracy(ds: Dataset, spec: FeatureSpec, est: Any) -> float:
    feats, keep = ours.features(ds, spec)  # a stance baseline: the wearer's own (what a stream comes to)
    return float((est.predict(feats) == ds.y[keep]).mean())


def lowo(ds: Dataset, fit: Callable[[Dataset], tuple[FeatureSpec, Any]]) -> npt.NDArray[np.float64]:
    folds = [accuracy(ds.subset(ds.wearer == w), *fit(ds.subset(ds.wearer != w))) for w in ds.wearers]
    return np.array(folds)


def fit_nested(ds: Dataset) -> tuple[FeatureSpec, Any]:
    """Choose (window, C, scaling) by inner leave-one-wearer-out on ds alone, then fit on all of ds."""
    grid = list(itertools.product(NESTED_WINDOWS, NESTED_CS, NESTED_SCALED))
    scores = [lowo(ds, functools.partial(fit_median_lr, window=w, c=c, scaled=s)).mean() for w, c, s in grid]
    window, c, scaled = grid[int(np.argmax(scores))]
    print(f"    inner choice on {','.join(ds.wearers)}: window {window}, C {c}, scaled {scaled}", flush=True)
    return fit_median_lr(ds, window, c, scaled)


def fit_nested2(ds: Dataset) -> tuple[FeatureSpec, Any]:
    """Choose (feature set, window, C) by inner leave-one-wearer-out on ds alone, then fit on all of ds."""
    grid = list(itertools.product(NESTED2_SETS, NESTED2_WINDOWS, NESTED2_CS))
    scores = [lowo(ds, functools.partial(fit_median_lr, name=n, window=w, c=c)).mean() for n, w, c in grid]
    name, window, c = grid[int(np.argmax(scores))]
    print(f"    inner choice on {','.join(ds.wearers)}: {name}, window {window}, C {c}", flush=True)
    return fit_median_lr(ds, window, c, name=name)


def fit_raw(make: Callable[[], Any]) -> Callable[[Dataset], tuple[FeatureSpec, Any]]:
    def fit(ds: Dataset) -> tuple[FeatureSpec, Any]:
        spec = FeatureSpec(name="raw", n_pairs=ds.X.shape[1])
        return spec, make().fit(ds.X, ds.y)

    return fit


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("../shared/datasets/uwb-posture"))
    parser.add_argument("--cache", type=Path, default=Path("/tmp/ds_body.npz"))
    parser.add_argument("--skip-baselines", action="store_true")
    parser.add_argument("--skip-nested", action="store_true")
    parser.add_argument("--only-nested2", action="store_true", help="the fixed row and the nested quantile ranks")
    args = parser.parse_args()

    from sklearn.neighbors import KNeighborsClassifier
    from sklearn.neural_network import MLPClassifier
    from sklearn.svm import SVC

    ds = load(args.data, args.cache)
    models: list[tuple[str, Callable[[Dataset], tuple[FeatureSpec, Any]]]] = []
    if not (args.skip_baselines or args.only_nested2):
        models += [
            ("KNN k=2 Manhattan, raw", fit_raw(lambda: KNeighborsClassifier(2, metric="manhattan"))),
            ("SVM RBF C=1 gamma=0.1, raw", fit_raw(lambda: SVC(C=1, gamma=0.1))),
            ("MLP (100,), raw", fit_raw(lambda: MLPClassifier((100,), max_iter=1000, random_state=0))),
        ]
    models.append(("ours (fixed): fit_ours with the shipped choice",
                   lambda d: fit_ours(d, 0, params=ours.Choice().params())[:2]))
    if not (args.skip_nested or args.only_nested2):
        models.append(("ours (nested on the whole chain): fit_ours", lambda d: fit_ours(d, 0)[:2]))
    if not args.only_nested2:
        models.append(("median 30, C 0.1", functools.partial(fit_median_lr, window=30, c=0.1)))
    if not (args.skip_nested or args.only_nested2):
        models.append(("median nested (window, C, scaling by inner LOWO)", fit_nested))
    if not args.skip_nested:
        models.append(("quantile ranks nested (feature set, window, C by inner LOWO)", fit_nested2))
    print(f"| model | {' | '.join(ds.wearers)} | mean | worst |\n|---|{'---|' * (len(ds.wearers) + 2)}")
    for name, fit in models:
        start = time.perf_counter()
        accs = lowo(ds, fit)
        folds = " | ".join(f"{a:.3f}" for a in accs)
        took = time.perf_counter() - start
        print(f"| {name} | {folds} | {accs.mean():.3f} | {accs.min():.3f} |  ({took:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
