"""Our model: the feature pipeline and estimator that generalise best to unseen wearers.

Design (chosen by leave-one-wearer-out research, see ``docs/model-research.md``):

- Features (``ours_spec``): the per-pair **median over the last 15 frames** (1 s at 15 Hz).
  UWB ranges jump up, never down, when the body blocks the line of sight; the median removes
  those jumps. The window is causal and restarts at gaps and new recordings (``FeaturePipeline``).
- Estimator (``build_ours``): standardisation then a **strongly regularised multinomial
  logistic regression** (C = 0.003). With only three or four training wearers, a flexible model
  learns each wearer's body; a nearly linear, heavily shrunk one learns the postures. It is also
  tiny in ONNX (a scaler and one matrix product, a few microseconds per frame).
- Training-time augmentation (``augment_windows``): copies of each training window with one
  Gaussian offset per pair and window (sigma 0.2 m), standing in for other bodies and other
  strap positions. Applied to training data only, never at prediction.

How to train (this is all ``fit_ours`` does)::

    spec = ours_spec(ds.X.shape[1])
    pipe = FeaturePipeline(spec)
    windows, keep = pipe.windows(ds.X, ds.t, ds.segment)   # (m, 15, n_pairs), rows of ds
    windows, y = augment_windows(windows, ds.y[keep], seed)
    est = build_ours(seed).fit(pipe.features(windows), y)

or simply ``spec, est = fit_ours(ds, seed)``. Training without augmentation is
``build_ours(seed).fit(*FeaturePipeline(spec).transform(X, t, segment) ...)`` as for any model;
it is about 0.005 lower in mean LOWO accuracy.

How to predict: ``F, keep = FeaturePipeline(spec).transform(X, t, segment)`` then
``est.predict(F)`` (labels for rows ``keep``; the first 14 frames of every run have no
prediction). Live: ``stream = FeaturePipeline(spec).stream()``; ``f = stream.push(t, values)``
gives ``None`` until the window is full, then the feature row for ``est`` / its ONNX export.
ONNX export: the final step is ``est[-1]`` (a ``LogisticRegression``); pass
``options={id(est[-1]): {"zipmap": False}}`` to skl2onnx.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from uwbposed.features import FeaturePipeline, FeatureSpec

if TYPE_CHECKING:
    from uwbposed.training.dataset import Dataset

OURS_WINDOW = 15
"""Frames in the median window (1 s at 15 Hz)."""
OURS_C = 0.003
"""Inverse regularisation strength of the logistic regression."""
AUG_COPIES = 3
"""Augmented copies of each training window (besides the original)."""
AUG_OFFSET_SIGMA_M = 0.2
"""Standard deviation of the per-pair, per-window offset added to augmented copies (metres)."""


def ours_spec(n_pairs: int) -> FeatureSpec:
    return FeatureSpec(name="median", n_pairs=n_pairs, window=OURS_WINDOW)


def build_ours(seed: int = 0) -> Any:
    """A fresh, unfitted estimator for ``ours_spec`` features (a scikit-learn Pipeline)."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    return make_pipeline(StandardScaler(), LogisticRegression(C=OURS_C, max_iter=5000, random_state=seed))


def augment_windows(
    windows: npt.NDArray[np.float32],
    y: npt.NDArray[np.int64],
    seed: int = 0,
    copies: int = AUG_COPIES,
    offset_sigma_m: float = AUG_OFFSET_SIGMA_M,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int64]]:
    """The windows followed by ``copies`` offset copies: training data only.

    Every copy of a window gets one offset per pair, the same for all its frames: a wearer whose
    straps sit a little differently, or whose limbs are a little longer, shifts a pair's range
    for the whole posture, not frame by frame.
    """
    if windows.ndim != 3 or len(windows) != len(y):
        raise ValueError(f"expected (m, window, n_pairs) windows and m labels, got {windows.shape} {y.shape}")
    rng = np.random.default_rng(seed)
    m, _, n_pairs = windows.shape
    offsets = rng.normal(0.0, offset_sigma_m, size=(copies, m, 1, n_pairs)).astype(np.float32)
    shifted = windows[None] + offsets
    # A range is never below zero; keep copies physically possible.
    np.maximum(shifted, 0.0, out=shifted)
    out = np.concatenate([windows[None], shifted]).reshape(-1, *windows.shape[1:])
    return out.astype(np.float32, copy=False), np.tile(y, copies + 1)


def fit_ours(ds: Dataset, seed: int = 0, augment: bool = True) -> tuple[FeatureSpec, Any]:
    """Features, augmentation and fit on every frame of ``ds``: the spec and the fitted estimator."""
    spec = ours_spec(ds.X.shape[1])
    pipe = FeaturePipeline(spec)
    windows, keep = pipe.windows(ds.X, ds.t, ds.segment)
    if len(keep) == 0:
        raise ValueError(f"no run of {spec.window} consecutive frames in this dataset to train on")
    y = ds.y[keep]
    if len(np.unique(y)) < 2:
        raise ValueError("training needs frames of at least two postures")
    if augment:
        windows, y = augment_windows(windows, y, seed)
    est = build_ours(seed)
    est.fit(pipe.features(windows), y)
    return spec, est
