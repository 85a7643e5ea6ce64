"""Our model: the feature pipeline and estimator that generalise best to unseen wearers.

Design (chosen by leave-one-wearer-out research, see ``docs/model-research.md``):

- Features (``ours_spec``): the per-pair **median over the last 30 frames** (2 s at 15 Hz).
  UWB ranges jump up, never down, when the body blocks the line of sight; the median removes
  those jumps. The window is causal and restarts at gaps and new recordings (``FeaturePipeline``).
- Estimator (``build_ours``): centring, then a **strongly regularised multinomial logistic
  regression on ranges in metres** (C = 0.1, no per-feature scaling). With only three or four
  training wearers a flexible model learns each wearer's body; a nearly linear, shrunk one learns
  the postures. In ONNX it is a subtraction and one small matrix product (a few us per frame).
- No augmentation: offset and noise augmentation made unseen wearers worse (see the research notes).

How to train: ``spec, est = fit_ours(ds, seed)``, which is exactly::

    spec = ours_spec(ds.X.shape[1])
    features, keep = FeaturePipeline(spec).transform(ds.X, ds.t, ds.segment)
    est = build_ours(seed).fit(features, ds.y[keep])

How to predict: ``features, keep = FeaturePipeline(spec).transform(X, t, segment)`` then
``est.predict(features)`` (labels for rows ``keep``; the first 29 frames of every run have no
prediction). Live: ``stream = FeaturePipeline(spec).stream()``; ``f = stream.push(t, values)``
gives ``None`` until the window is full, then the feature row for ``est`` or its ONNX export.
ONNX export: the final step is ``est[-1]`` (a ``LogisticRegression``); pass
``options={id(est[-1]): {"zipmap": False}}`` to skl2onnx (outputs ``label``, ``probabilities``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from uwbposed.features import FeaturePipeline, FeatureSpec

if TYPE_CHECKING:
    from uwbposed.training.dataset import Dataset

OURS_WINDOW = 30
"""Frames in the median window (2 s at 15 Hz): a new posture shows after about 1 s."""
OURS_C = 0.1
"""Inverse regularisation strength of the logistic regression."""


def ours_spec(n_pairs: int) -> FeatureSpec:
    return FeatureSpec(name="median", n_pairs=n_pairs, window=OURS_WINDOW)


def build_ours(seed: int = 0) -> Any:
    """A fresh, unfitted estimator for ``ours_spec`` features (a scikit-learn Pipeline)."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    # Centring only, no scaling: the penalty then acts on weights per metre, which keeps the model
    # from leaning on the pairs that barely vary (the ankle pair), whose small differences are
    # mostly one wearer's stance, not the posture. Centring changes nothing but the solver's speed.
    return make_pipeline(
        StandardScaler(with_std=False), LogisticRegression(C=OURS_C, max_iter=5000, random_state=seed)
    )


def fit_ours(ds: Dataset, seed: int = 0) -> tuple[FeatureSpec, Any]:
    """Features and fit on every frame of ``ds``: the spec and the fitted estimator."""
    spec = ours_spec(ds.X.shape[1])
    features, keep = FeaturePipeline(spec).transform(ds.X, ds.t, ds.segment)
    if len(keep) == 0:
        raise ValueError(f"no run of {spec.window} consecutive frames in this dataset to train on")
    y = ds.y[keep]
    if len(np.unique(y)) < 2:
        raise ValueError("training needs frames of at least two postures")
    return spec, build_ours(seed).fit(features, y)
