"""A fitted scikit-learn estimator to an ONNX file that carries the model's contract."""

from __future__ import annotations

import json
import time
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from uwbposed import outputs
from uwbposed.features import FEATURE_VERSION, FeatureSpec
from uwbposed.model import META_PREFIX
from uwbposed.types import pairs_of

INPUT_NAME = "features"
TARGET_OPSET = {"": 17, "ai.onnx.ml": 3}


def to_onnx(estimator: Any, n_features: int) -> Any:
    """The estimator as an onnx.ModelProto: float32 input (n, n_features); label and
    probabilities outputs (no ZipMap)."""
    from skl2onnx import to_onnx as skl_to_onnx
    from skl2onnx.common.data_types import FloatTensorType

    from uwbposed.training import ours

    # ours may bring its own converter (custom transformers need one registered); it is given
    # this function for the parts it wraps.
    custom = getattr(ours, "to_onnx", None)
    if callable(custom) and getattr(ours, "owns", lambda _e: False)(estimator):
        return custom(estimator, n_features, to_onnx)
    with warnings.catch_warnings():
        # skl2onnx reads SVC.probA_/probB_, which scikit-learn >= 1.9 flags as deprecated.
        warnings.simplefilter("ignore", FutureWarning)
        onx = skl_to_onnx(
            estimator,
            initial_types=[(INPUT_NAME, FloatTensorType([None, n_features]))],
            options={"zipmap": False},
            target_opset=TARGET_OPSET,
        )
    return fold_scaler_into_linear(onx)


def fold_scaler_into_linear(onx: Any) -> Any:
    """Scaler -> LinearClassifier(SOFTMAX) -> Normalizer(L1), as skl2onnx writes a standard-scaled
    logistic regression, as one LinearClassifier: the scaling folded into its coefficients
    (W' = W diag(s), b' = b - W' o) and the L1 normalisation of a softmax (a no-op up to
    rounding) dropped. The same labels; one onnxruntime node instead of three, 20 % off every
    call. Any other graph is returned as it is."""
    import copy

    nodes = list(onx.graph.node)
    if [n.op_type for n in nodes] != ["Scaler", "LinearClassifier", "Normalizer"]:
        return onx
    scaler, linear, norm = nodes
    a_s = {a.name: a for a in scaler.attribute}
    a_l = {a.name: a for a in linear.attribute}
    a_n = {a.name: a for a in norm.attribute}
    if (a_l.get("post_transform") is None or a_l["post_transform"].s != b"SOFTMAX" or a_n["norm"].s != b"L1"
            or linear.input[0] != scaler.output[0] or norm.input[0] != linear.output[1]
            or set(a_s) != {"offset", "scale"}):
        return onx
    intercepts = np.asarray(a_l["intercepts"].floats, np.float64)
    coef = np.asarray(a_l["coefficients"].floats, np.float64).reshape(len(intercepts), -1)
    # A Scaler's offset and scale may be one value for every column.
    offset = np.broadcast_to(np.asarray(a_s["offset"].floats, np.float64), coef.shape[1:])
    scale = np.broadcast_to(np.asarray(a_s["scale"].floats, np.float64), coef.shape[1:])
    folded = coef * scale[None, :]
    intercepts = intercepts - folded @ offset
    out = copy.deepcopy(onx)
    one = copy.deepcopy(linear)
    one.input[0] = scaler.input[0]
    one.output[1] = norm.output[0]
    for a in one.attribute:
        if a.name == "coefficients":
            del a.floats[:]
            a.floats.extend(folded.ravel().tolist())
        elif a.name == "intercepts":
            del a.floats[:]
            a.floats.extend(intercepts.tolist())
    del out.graph.node[:]
    out.graph.node.append(one)
    return out


def contract_metadata(
    classes: tuple[str, ...],
    nodes: tuple[int, ...],
    spec: FeatureSpec,
    *,
    wearers: list[str],
    source: str,
    estimator: str,
    lowo: Mapping[str, Any] | None = None,
    min_confidence: float | None = None,
    body_floor: Sequence[float] | None = None,
) -> dict[str, str]:
    """The ``uwbposed.*`` metadata of a model (string values; JSON where structured).
    ``min_confidence``: the model's own debouncer threshold (``uwbposed.min_confidence``), which
    the daemon uses when its config leaves ``posture.min_confidence`` unset. ``body_floor``: per
    pair, the least range of a body (``stance.body_floors`` of the training frames)."""
    extra = {} if min_confidence is None else {META_PREFIX + "min_confidence": repr(float(min_confidence))}
    if body_floor is not None:
        extra[META_PREFIX + "body_floor_m"] = json.dumps([float(f) for f in body_floor])
    return extra | {
        META_PREFIX + "classes": json.dumps(list(classes)),
        META_PREFIX + "nodes": json.dumps(list(nodes)),
        META_PREFIX + "pairs": json.dumps([list(p) for p in pairs_of(nodes)]),
        META_PREFIX + "feature_spec": spec.to_json(),
        META_PREFIX + "feature_version": str(FEATURE_VERSION),
        META_PREFIX + "training_wearers": json.dumps(wearers),
        META_PREFIX + "source": source,
        META_PREFIX + "estimator": estimator,
        META_PREFIX + "lowo": json.dumps(dict(lowo or {}), sort_keys=True),
        META_PREFIX + "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def set_metadata(onx: Any, metadata: Mapping[str, str]) -> None:
    del onx.metadata_props[:]
    for k, v in metadata.items():
        entry = onx.metadata_props.add()
        entry.key, entry.value = k, v
    onx.producer_name = "uwbposed"


def session(onx: Any) -> Any:
    """An onnxruntime session of an in-memory model, configured as the daemon configures it."""
    import onnxruntime as ort

    from uwbposed.model import _session_options

    return ort.InferenceSession(onx.SerializeToString(), _session_options(), providers=["CPUExecutionProvider"])


def onnx_predict(sess: Any, F: npt.NDArray[np.float32]) -> npt.NDArray[np.int64]:
    labels = sess.run([sess.get_outputs()[0].name], {sess.get_inputs()[0].name: F.astype(np.float32)})[0]
    return np.asarray(labels, np.int64).reshape(-1)


def agreement(estimator: Any, onx: Any, F: npt.NDArray[np.float32]) -> float:
    """Fraction of rows where onnxruntime and scikit-learn predict the same label."""
    if len(F) == 0:
        return 1.0
    ref = np.asarray(estimator.predict(F)).reshape(-1)
    got = onnx_predict(session(onx), F)
    return float(np.mean(ref == got))


def save(onx: Any, path: str | Path, *, force: bool = False) -> Path:
    """The model written whole or not at all (uwbposed.outputs: never through a link, nor over
    an existing file without ``force``), its folder made if missing."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    return outputs.write_bytes(p, onx.SerializeToString(), force=force)
