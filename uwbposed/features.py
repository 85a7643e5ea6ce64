"""The feature pipeline between frames and the classifier, shared by training and serving.

A model file names its pipeline (``spec``, JSON in the ONNX metadata); the daemon rebuilds the
same pipeline from it. Streaming (one frame at a time, the daemon) and batch (a whole sequence,
training and replay) give identical features.

A pipeline may use temporal context (the last ``window`` frames). The window restarts at a gap
in the frames (more than ``gap_factor`` frame periods) and at a new recording (segment).
"""

from __future__ import annotations

import json
from collections import deque
from dataclasses import asdict, dataclass

import numpy as np
import numpy.typing as npt

FEATURE_VERSION = 1
Array = npt.NDArray[np.float32]


@dataclass(frozen=True)
class FeatureSpec:
    name: str = "raw"
    version: int = FEATURE_VERSION
    n_pairs: int = 10
    window: int = 1
    rate_hz: float = 15.0
    gap_factor: float = 1.5

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> FeatureSpec:
        return cls(**json.loads(text))


class FeatureStream:
    """Per-stream state: the recent frames."""

    def __init__(self, pipeline: FeaturePipeline) -> None:
        self.pipeline = pipeline
        self._buf: deque[Array] = deque(maxlen=pipeline.spec.window)
        self._last_t: float | None = None
        self._max_step = pipeline.spec.gap_factor / pipeline.spec.rate_hz

    def reset(self) -> None:
        self._buf.clear()
        self._last_t = None

    def push(self, t: float, values: Array) -> Array | None:
        if self._last_t is not None and t - self._last_t > self._max_step:
            self._buf.clear()
        self._last_t = t
        self._buf.append(values)
        if len(self._buf) < self.pipeline.spec.window:
            return None
        out: Array = self.pipeline.features(np.stack(self._buf)[None, :, :])[0]
        return out


class FeaturePipeline:
    def __init__(self, spec: FeatureSpec) -> None:
        if spec.version != FEATURE_VERSION:
            raise ValueError(f"feature pipeline version {spec.version} is not supported (this is {FEATURE_VERSION})")
        self.spec = spec

    @property
    def n_features(self) -> int:
        return int(self.features(np.ones((1, self.spec.window, self.spec.n_pairs), np.float32)).shape[1])

    def features(self, windows: Array) -> Array:
        """(m, window, n_pairs) -> (m, n_features). The one place features are computed."""
        return np.ascontiguousarray(windows[:, -1, :], dtype=np.float32)

    def stream(self) -> FeatureStream:
        return FeatureStream(self)

    def transform(
        self,
        X: Array,
        t: npt.NDArray[np.float64],
        segment: npt.NDArray[np.int64] | None = None,
    ) -> tuple[Array, npt.NDArray[np.intp]]:
        """Features of every frame that has a full window; also the indices of those frames."""
        n, w = len(X), self.spec.window
        if n == 0:
            return np.zeros((0, self.n_features), np.float32), np.zeros(0, np.intp)
        seg = np.zeros(n, np.int64) if segment is None else segment
        brk = np.ones(n, bool)
        brk[1:] = (np.diff(t) > self.spec.gap_factor / self.spec.rate_hz) | (np.diff(seg) != 0)
        run_start = np.maximum.accumulate(np.where(brk, np.arange(n), 0))
        keep = np.nonzero(np.arange(n) - run_start >= w - 1)[0]
        if len(keep) == 0:
            return np.zeros((0, self.n_features), np.float32), keep
        idx = keep[:, None] + np.arange(-w + 1, 1)[None, :]
        return self.features(X[idx]), keep
