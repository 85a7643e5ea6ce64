"""The posture classifier at run time: an ONNX file that carries its own contract.

The model's metadata names its classes, nodes, pair order and feature pipeline, so the daemon
builds the matching frame assembler and feature stream from the file alone. Only ONNX is ever
loaded here (no pickle): a model file cannot run code on the host.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from uwbposed.features import FeaturePipeline, FeatureSpec
from uwbposed.types import Frame, Prediction, pairs_of

_F32 = np.dtype(np.float32)
_I64 = np.dtype(np.int64)

DEFAULT_MODEL: Path = Path(__file__).resolve().parent.parent / "models" / "default.onnx"

META_PREFIX = "uwbposed."
# Metadata keys every uwbposed model must carry; the rest are provenance.
REQUIRED_KEYS = ("classes", "nodes", "pairs", "feature_spec")


class ModelError(Exception):
    """A model file that is missing, corrupt or incompatible. The message is one clear sentence."""


@dataclass(frozen=True)
class ModelInfo:
    path: Path
    classes: tuple[str, ...]
    nodes: tuple[int, ...]
    pairs: tuple[tuple[int, int], ...]
    spec: FeatureSpec
    metadata: dict[str, str]
    min_confidence: float | None = None
    """The model's own debouncer threshold (``uwbposed.min_confidence``), used when the config
    leaves ``posture.min_confidence`` unset; None: the model carries none."""


def parse_metadata(path: Path, meta: dict[str, str]) -> ModelInfo:
    """The model's contract from its ``uwbposed.*`` metadata; ModelError if it is not sound."""
    missing = [k for k in REQUIRED_KEYS if META_PREFIX + k not in meta]
    if missing:
        raise ModelError(
            f"{path}: not a uwbposed model (metadata {', '.join(META_PREFIX + k for k in missing)} missing)"
        )
    try:
        classes = tuple(str(c) for c in json.loads(meta[META_PREFIX + "classes"]))
        nodes = tuple(int(n) for n in json.loads(meta[META_PREFIX + "nodes"]))
        pairs = tuple((int(a), int(b)) for a, b in json.loads(meta[META_PREFIX + "pairs"]))
        spec = FeatureSpec.from_json(meta[META_PREFIX + "feature_spec"])
    except (ValueError, TypeError) as exc:
        raise ModelError(f"{path}: unreadable uwbposed metadata ({exc})") from None
    if not classes:
        raise ModelError(f"{path}: the model names no classes")
    if pairs != pairs_of(nodes):
        raise ModelError(f"{path}: pair order {pairs} does not match nodes {nodes} (expected sorted pairs)")
    if spec.n_pairs != len(pairs):
        raise ModelError(f"{path}: feature spec expects {spec.n_pairs} pairs but the model has {len(pairs)}")
    try:
        FeaturePipeline(spec)
    except ValueError as exc:
        raise ModelError(f"{path}: {exc}") from None
    threshold: float | None = None
    if META_PREFIX + "min_confidence" in meta:
        try:
            threshold = float(meta[META_PREFIX + "min_confidence"])
        except ValueError:
            threshold = float("nan")
        if not 0.0 <= threshold <= 1.0:
            raise ModelError(f"{path}: {META_PREFIX}min_confidence must be a number in [0, 1], "
                             f"not {meta[META_PREFIX + 'min_confidence']!r}")
    return ModelInfo(path, classes, nodes, pairs, spec, dict(meta), threshold)


def _session_options() -> Any:
    import onnxruntime as ort

    # One frame at a time on a small host: threads only add wake-up latency.
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    return so


def binding_run(session: Any) -> Any:
    """The session's run without its Python wrapper: ``run(outputs, feed, run_options)``.

    The public ``InferenceSession.run`` checks the input names in Python and, given no
    RunOptions, has the binding make one per call: 20.1 µs for one frame of the default model,
    where the binding's own ``run`` with one RunOptions kept for every call takes 13.0 µs (median
    of 30 x 1000 interleaved calls on session 3's machine; issue 8). Our input name is read off
    the session at load. ``_sess`` is onnxruntime's binding object (so named since 1.0); without
    it, the public run, which takes the same arguments.
    """
    run = getattr(getattr(session, "_sess", None), "run", None)
    return run if callable(run) else session.run


class PostureModel:
    """A loaded ONNX posture classifier. Use :meth:`load`."""

    def __init__(self, session: Any, info: ModelInfo) -> None:
        import onnxruntime as ort

        self._session = session
        self.info = info
        self._pipeline = FeaturePipeline(info.spec)
        self._input = session.get_inputs()[0].name
        outputs = [o.name for o in session.get_outputs()]
        if len(outputs) < 2:
            raise ModelError(f"{info.path}: the model has no probabilities output (outputs: {outputs})")
        # skl2onnx classifiers: first output the label, second the probabilities.
        self._outputs = outputs[:2]
        self._n_classes = len(info.classes)
        self._n_features = self._pipeline.n_features
        self._run = binding_run(session)
        self._run_options = ort.RunOptions()
        self._outputs_as_returned = self._check_outputs()

    @classmethod
    def load(cls, path: str | Path | None = None) -> PostureModel:
        import onnxruntime as ort

        p = Path(path) if path is not None else DEFAULT_MODEL
        if not p.is_file():
            raise ModelError(f"{p}: model file not found")
        try:
            session = ort.InferenceSession(str(p), _session_options(), providers=["CPUExecutionProvider"])
        except Exception as exc:  # noqa: BLE001 - onnxruntime raises several private types
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ModelError(f"{p}: not a loadable ONNX model ({first[:200]})") from None
        info = parse_metadata(p, dict(session.get_modelmeta().custom_metadata_map))
        model = cls(session, info)
        prob_shape = session.get_outputs()[1].shape
        if len(prob_shape) == 2 and isinstance(prob_shape[1], int) and prob_shape[1] != len(info.classes):
            raise ModelError(
                f"{p}: the model outputs {prob_shape[1]} class probabilities but names {len(info.classes)} classes"
            )
        want = model._pipeline.n_features
        shape = session.get_inputs()[0].shape
        got = shape[1] if len(shape) == 2 else None
        if isinstance(got, int) and got != want:
            raise ModelError(f"{p}: the model takes {got} features but its feature spec makes {want}")
        return model

    @property
    def n_features(self) -> int:
        return self._pipeline.n_features

    def stream(self) -> ModelStream:
        return ModelStream(self)

    def predict_features(self, F: npt.NDArray[np.float32]) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float32]]:
        """Class indices and probabilities (n, n_classes) of a batch of feature rows, in one run."""
        if type(F) is not np.ndarray or F.dtype is not _F32 or not F.flags.c_contiguous:
            F = np.ascontiguousarray(F, dtype=np.float32)
        shape = F.shape
        if len(shape) != 2 or shape[1] != self._n_features:
            raise ModelError(f"{self.info.path}: expected features of shape (n, {self.n_features}), got {shape}")
        n = shape[0]
        if n == 0:
            return np.zeros(0, np.int64), np.zeros((0, self._n_classes), np.float32)
        labels, probs = self._run(self._outputs, {self._input: F}, self._run_options)
        if not self._outputs_as_returned:
            labels = np.asarray(labels, np.int64).reshape(-1)
            probs = np.asarray(probs, np.float32).reshape(n, self._n_classes)
        return labels, probs

    def _check_outputs(self) -> bool:
        """Whether the session's outputs already are int64 (n,) labels and float32 (n, classes)
        probabilities (skl2onnx's, zipmap off): then predict_features returns them as they come."""
        zeros = np.zeros((2, self._n_features), np.float32)
        try:
            labels, probs = self._run(self._outputs, {self._input: zeros}, self._run_options)
        except Exception:  # noqa: BLE001 - a model that cannot run is reported by its first real call
            return False
        return bool(isinstance(labels, np.ndarray) and labels.dtype == _I64 and labels.shape == (2,)
                    and isinstance(probs, np.ndarray) and probs.dtype == _F32 and probs.shape == (2, self._n_classes))

    def prediction(self, t: float, label: int, probs: npt.NDArray[np.float32]) -> Prediction:
        # Confidence is the probability of the predicted class, which is the maximum class
        # probability for every estimator we ship (their label is the argmax).
        return Prediction(t, self.info.classes[label], float(probs[label]))


class ModelStream:
    """The model applied to one live stream of frames (its own feature window)."""

    def __init__(self, model: PostureModel) -> None:
        self.model = model
        self._features = FeaturePipeline(model.info.spec).stream()
        self._n_pairs = len(model.info.pairs)

    def reset(self) -> None:
        self._features.reset()

    def _feature(self, frame: Frame) -> npt.NDArray[np.float32] | None:
        if len(frame.values) != self._n_pairs:
            raise ModelError(
                f"{self.model.info.path}: frame has {len(frame.values)} values, the model expects {self._n_pairs} pairs"
            )
        return self._features.push(frame.t, frame.values)

    def push(self, frame: Frame) -> Prediction | None:
        """The prediction for this frame, or None while the feature window fills."""
        f = self._feature(frame)
        if f is None:
            return None
        labels, probs = self.model.predict_features(f[None, :])
        return self.model.prediction(frame.t, int(labels[0]), probs[0])

    def push_many(self, frames: Sequence[Frame]) -> list[Prediction | None]:
        """Same results as push() one by one, with one feature computation and one onnxruntime
        call for the whole chunk."""
        if len(frames) == 1:
            return [self.push(frames[0])]  # live: one frame per tick, the leaner path
        out: list[Prediction | None] = [None] * len(frames)
        if not frames:
            return out
        # np.array, not np.stack: the same (n, pairs) array in a third of the time (np.stack is
        # Python code around a call per row); frames of unequal lengths raise ValueError in both.
        rows = np.array([f.values for f in frames], dtype=np.float32)
        if rows.shape[1] != self._n_pairs:
            raise ModelError(
                f"{self.model.info.path}: frame has {rows.shape[1]} values, the model expects {self._n_pairs} pairs"
            )
        features, where = self._features.push_many([f.t for f in frames], rows)
        if where:
            labels, probs = self.model.predict_features(features)
            # prediction() for each, in whole-array steps: the same floats (float32 -> Python
            # float either way), no numpy scalar per frame.
            confidence = probs[np.arange(len(where)), labels].tolist()
            classes, new = self.model.info.classes, tuple.__new__
            for i, label, c in zip(where, labels.tolist(), confidence, strict=True):
                out[i] = new(Prediction, (frames[i].t, classes[label], c))
        return out


def _ids(xs: Iterable[int]) -> str:
    return ",".join(str(x) for x in sorted(xs))


def check_nodes(info: ModelInfo, available_nodes: Iterable[int]) -> None:
    """Refuse a model that needs nodes the configuration cannot supply, naming them."""
    missing = set(info.nodes) - set(available_nodes)
    if missing:
        raise ModelError(
            f"model {info.path.name} needs nodes {_ids(info.nodes)} but node(s) {_ids(missing)} are not configured"
        )


def check_classes(info: ModelInfo, mapped_postures: Iterable[str]) -> None:
    """Refuse a posture mapping that names postures this model can never output."""
    unknown = sorted(set(mapped_postures) - set(info.classes))
    if unknown:
        raise ModelError(
            f"model {info.path.name} cannot recognise posture(s) {', '.join(unknown)} "
            f"(it knows {', '.join(info.classes)})"
        )
