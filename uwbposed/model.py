"""The classifier at run time: an ONNX model that carries its own contract.

(Minimal version; the full runtime lands with the training work.)
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from uwbposed.features import FeaturePipeline, FeatureSpec, FeatureStream
from uwbposed.types import Frame, Prediction, pairs_of

DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "models" / "default.onnx"


class ModelError(Exception):
    pass


@dataclass(frozen=True)
class ModelInfo:
    path: Path
    classes: tuple[str, ...]
    nodes: tuple[int, ...]
    pairs: tuple[tuple[int, int], ...]
    spec: FeatureSpec
    metadata: dict[str, str]


class PostureModel:
    def __init__(self, info: ModelInfo, session: object) -> None:
        self.info = info
        self._session = session
        self.pipeline = FeaturePipeline(info.spec)

    @classmethod
    def load(cls, path: str | Path | None = None) -> PostureModel:
        import onnxruntime as ort

        p = Path(path) if path is not None else DEFAULT_MODEL
        if not p.is_file():
            raise ModelError(f"model file {p} does not exist")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        try:
            sess = ort.InferenceSession(str(p), opts, providers=["CPUExecutionProvider"])
            meta = dict(sess.get_modelmeta().custom_metadata_map)
            classes = tuple(json.loads(meta["uwbposed.classes"]))
            nodes = tuple(int(n) for n in json.loads(meta["uwbposed.nodes"]))
            spec = FeatureSpec.from_json(meta["uwbposed.feature_spec"])
        except KeyError as e:
            raise ModelError(f"{p}: not a uwbposed model (metadata {e} missing)") from None
        except Exception as e:  # noqa: BLE001 - onnxruntime raises its own types for corrupt files
            raise ModelError(f"{p}: cannot load the model: {e}") from None
        return cls(ModelInfo(p, classes, nodes, pairs_of(nodes), spec, meta), sess)

    def predict_features(self, F: npt.NDArray[np.float32]) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float32]]:
        sess = self._session
        inp = sess.get_inputs()[0].name  # type: ignore[attr-defined]
        label, proba = sess.run(None, {inp: F.astype(np.float32)})  # type: ignore[attr-defined]
        return np.asarray(label, np.int64), np.asarray(proba, np.float32)

    def stream(self) -> ModelStream:
        return ModelStream(self)


class ModelStream:
    def __init__(self, model: PostureModel) -> None:
        self.model = model
        self._features: FeatureStream = model.pipeline.stream()

    def reset(self) -> None:
        self._features.reset()

    def push(self, frame: Frame) -> Prediction | None:
        return self.push_many([frame])[0]

    def push_many(self, frames: Sequence[Frame]) -> list[Prediction | None]:
        feats = [self._features.push(f.t, f.values) for f in frames]
        rows = [i for i, f in enumerate(feats) if f is not None]
        out: list[Prediction | None] = [None] * len(frames)
        if not rows:
            return out
        F = np.stack([feats[i] for i in rows])  # type: ignore[misc]
        _, proba = self.model.predict_features(F)
        best = proba.argmax(axis=1)
        classes = self.model.info.classes
        for j, i in enumerate(rows):
            out[i] = Prediction(frames[i].t, classes[int(best[j])], float(proba[j, best[j]]))
        return out


def check_nodes(info: ModelInfo, available: Sequence[int]) -> None:
    missing = sorted(set(info.nodes) - set(available))
    if missing:
        names = ", ".join(map(str, missing))
        raise ModelError(f"model {info.path.name} needs node(s) {names}, which the source does not supply")


def check_classes(info: ModelInfo, mapped: set[str]) -> None:
    unknown = sorted(mapped - set(info.classes))
    if unknown:
        names = ", ".join(unknown)
        raise ModelError(f"the mapping uses posture(s) {names} that model {info.path.name} cannot recognise")
