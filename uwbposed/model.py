"""The posture classifier at run time: an ONNX file that carries its own contract.

The model's metadata names its classes, nodes, pair order and feature pipeline, so the daemon
builds the matching frame assembler and feature stream from the file alone. Only ONNX is ever
loaded here (no pickle): a model file cannot run code on the host.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import threading
import time
import weakref
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from uwbposed.exits import EX_CONFIG, EX_NOINPUT, UwbposedError
from uwbposed.features import FeaturePipeline, FeatureSpec
from uwbposed.onnxgraph import refusal
from uwbposed.posture import DEFAULT_MIN_CONFIDENCE
from uwbposed.stance import STANDBY, Arming, BodyCheck, calibrate, frame_needs
from uwbposed.types import MAX_NODES, NODE_ID_MAX, Frame, Prediction, check_class_name, pairs_of

_F32 = np.dtype(np.float32)
_I64 = np.dtype(np.int64)



def _bundled_models() -> Path:
    """The folder of the bundled model: ``uwbposed/models/`` in an installed wheel (setup.py maps
    the repository's ``models/`` there), else the repository's ``models/`` (a checkout, or an
    editable install of one)."""
    installed = Path(str(resources.files("uwbposed").joinpath("models")))
    return installed if installed.is_dir() else Path(__file__).resolve().parent.parent / "models"


DEFAULT_MODEL: Path = _bundled_models() / "default.onnx"

META_PREFIX = "uwbposed."
# Metadata keys every uwbposed model must carry; the rest are provenance.
REQUIRED_KEYS = ("classes", "nodes", "pairs", "feature_spec")


class ModelError(UwbposedError):
    """A model file that is corrupt or incompatible. The message is one clear sentence. A model
    the daemon cannot run is a configuration error wherever it is named (restarting cannot fix
    it)."""

    exit_code = EX_CONFIG
    prefix = "error: model"


class ModelNotFound(ModelError):
    """A model file that is not there."""

    exit_code = EX_NOINPUT


class ModelTimeout(ModelError):
    """A run of the model took past its deadline: it was told to stop and is not run again."""


MAX_MODEL_BYTES = 256 << 20  # a model file past this is refused before it is read
# The deadline of one run of the model: this, and PER_ROW_S for each row of the batch. The
# bundled model takes 13 µs a frame on a 2-vCPU VM (a Pi some ten times that): a run past it is a
# graph that runs as long as it likes, not a slow machine. The event loop waits for a run (it is
# not awaited: the model's stream is not shared across threads), so this is also the longest a
# hung model holds the loop: no longer than the default stall_s, the fail-safe of a silent source.
RUN_DEADLINE_S = 0.5
PER_ROW_S = 0.002
CHECK_DEADLINE_S = 10.0  # the run at load, on two rows of zeros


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
    sha256: str | None = None  # of the file, once loaded (PostureModel.load)
    body_floor: tuple[float, ...] | None = None
    """Per pair, the least range a body gives (``uwbposed.body_floor_m``, metres; 0: none); a frame
    under one is not a body's (``stance.BodyCheck``). None: the model carries none."""


# The feature spec's fields a sound model has: (JSON type, least, greatest). A window of over a
# minute of frames, or a rate the config would refuse, is a crafted file.
MAX_WINDOW = 1000
_SPEC_FIELDS: dict[str, tuple[type, float, float]] = {
    "name": (str, 0, 0),
    "version": (int, 0, 2**31),
    "n_pairs": (int, 1, MAX_NODES * (MAX_NODES - 1) // 2),
    "window": (int, 1, MAX_WINDOW),
    "rate_hz": (float, 0.0, 200.0),  # (numbers: above the least, as frames.rate_hz)
    "gap_factor": (float, 1.0, 100.0),  # (a gap is more than one frame period)
}
# ... and those it may have: the stance baseline (features.FeatureSpec), absent from older specs.
_SPEC_OPTIONAL: dict[str, tuple[type, float, float]] = {
    "baseline_scale": (float, 0.0, 1000.0),
    "baseline_leak": (float, -1.0, 1000.0),  # (0, no leak, is in range)
    "baseline_s": (float, -1.0, 3600.0),  # (0, a running baseline, is in range)
}
MAX_BASELINE_COLUMNS = 1000
MAX_BODY_FLOOR_M = 10.0


def _json(path: Path, meta: dict[str, str], key: str) -> Any:
    try:
        return json.loads(meta[META_PREFIX + key])
    except (ValueError, RecursionError) as exc:
        raise ModelError(f"{path}: metadata {META_PREFIX}{key} is not JSON ({exc})") from None


def _is_int(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _node_ids(path: Path, value: Any, key: str) -> list[int]:
    if not isinstance(value, list) or not all(_is_int(n) and 0 <= n <= NODE_ID_MAX for n in value):
        raise ModelError(f"{path}: metadata {META_PREFIX}{key}: want a list of node ids 0..{NODE_ID_MAX}, "
                         f"not {json.dumps(value)[:80]}")
    return value


def _feature_spec(path: Path, value: Any) -> FeatureSpec:
    where = f"{path}: metadata {META_PREFIX}feature_spec"
    allowed = {*_SPEC_FIELDS, *_SPEC_OPTIONAL, "baseline"}
    if not isinstance(value, dict) or not set(_SPEC_FIELDS) <= set(value) <= allowed:
        raise ModelError(f"{where}: want an object of {', '.join(_SPEC_FIELDS)} (and optionally "
                         f"baseline, {', '.join(_SPEC_OPTIONAL)}), not {json.dumps(value)[:80]}")
    columns = value.get("baseline", [])
    if not (isinstance(columns, list) and len(columns) <= MAX_BASELINE_COLUMNS
            and all(_is_int(c) and 0 <= c < MAX_BASELINE_COLUMNS for c in columns)):
        raise ModelError(f"{where}: baseline must be a list of feature columns, not {json.dumps(columns)[:40]}")
    for name, (kind, lo, hi) in (_SPEC_FIELDS | _SPEC_OPTIONAL).items():
        if name not in value:
            continue
        x = value[name]
        if kind is str:
            ok, want = isinstance(x, str), "a string"
        elif kind is int:
            ok, want = _is_int(x) and lo <= x <= hi, f"an integer from {lo:g} to {hi:g}"
        else:  # (a JSON integer is a number too; inf and nan are never in range)
            ok, want = (_is_int(x) or isinstance(x, float)) and lo < x <= hi, f"a number above {lo:g}, at most {hi:g}"
        if not ok:
            raise ModelError(f"{where}: {name} must be {want}, not {json.dumps(x)[:40]}")
    return FeatureSpec(**{**value, "baseline": tuple(columns)})


def parse_metadata(path: Path, meta: dict[str, str]) -> ModelInfo:
    """The model's contract from its ``uwbposed.*`` metadata; ModelError, naming the key and
    field, if it is not sound (any type or size a crafted file may give)."""
    missing = [k for k in REQUIRED_KEYS if META_PREFIX + k not in meta]
    if missing:
        raise ModelError(
            f"{path}: not a uwbposed model (metadata {', '.join(META_PREFIX + k for k in missing)} missing)"
        )
    classes = _json(path, meta, "classes")
    if not isinstance(classes, list) or not all(isinstance(c, str) for c in classes):
        raise ModelError(f"{path}: metadata {META_PREFIX}classes: want a list of names, not {json.dumps(classes)[:80]}")
    nodes = tuple(_node_ids(path, _json(path, meta, "nodes"), "nodes"))
    if not 2 <= len(set(nodes)) == len(nodes) <= MAX_NODES:
        raise ModelError(f"{path}: metadata {META_PREFIX}nodes: want 2 to {MAX_NODES} distinct node ids, not {nodes}")
    raw_pairs = _json(path, meta, "pairs")
    if not isinstance(raw_pairs, list) or not all(isinstance(p, list) and len(p) == 2 for p in raw_pairs):
        raise ModelError(f"{path}: metadata {META_PREFIX}pairs: want a list of [a, b] pairs")
    pairs = tuple((a, b) for a, b in (_node_ids(path, p, "pairs") for p in raw_pairs))
    spec = _feature_spec(path, _json(path, meta, "feature_spec"))
    if not classes:
        raise ModelError(f"{path}: the model names no classes")
    try:
        for c in classes:
            check_class_name(c)
    except ValueError as exc:
        raise ModelError(f"{path}: {META_PREFIX}classes: {exc}") from None
    if len(set(classes)) != len(classes):
        raise ModelError(f"{path}: {META_PREFIX}classes names a class twice ({', '.join(classes)})")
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
    floor: tuple[float, ...] | None = None
    if META_PREFIX + "body_floor_m" in meta:
        value = _json(path, meta, "body_floor_m")
        if not (isinstance(value, list) and len(value) == len(pairs)
                and all((_is_int(x) or isinstance(x, float)) and 0 <= x <= MAX_BODY_FLOOR_M for x in value)):
            raise ModelError(f"{path}: metadata {META_PREFIX}body_floor_m: want a list of {len(pairs)} ranges "
                             f"from 0 to {MAX_BODY_FLOOR_M:g} m (one per pair), not {json.dumps(value)[:80]}")
        floor = tuple(float(x) for x in value)
    return ModelInfo(path, tuple(classes), nodes, pairs, spec, dict(meta), threshold, body_floor=floor)


def _first_line(exc: BaseException) -> str:
    """An exception's message in one line of at most 200 characters (onnxruntime's span many)."""
    text = str(exc).strip()
    return (text.splitlines()[0] if text else type(exc).__name__)[:200]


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
    of 30 x 1000 interleaved calls on a 2-vCPU Xeon VM). Our input name is read off
    the session at load. ``_sess`` is onnxruntime's binding object (so named since 1.0); without
    it, the public run, which takes the same arguments (through DeadlineRun, which watches it).
    """
    run = getattr(getattr(session, "_sess", None), "run", None)
    return run if callable(run) else session.run


class DeadlineRun:
    """onnxruntime's run in the caller's thread, watched for a deadline.

    A watchdog thread looks at the run under way every WATCH_S; one past its deadline is told to
    stop (``RunOptions.terminate``, which onnxruntime checks between nodes and in every step of a
    Scan's body, and which makes the run raise), the model is marked hung and every later call
    raises ModelTimeout at once. onnxruntime releases the GIL while it runs, so the watchdog runs
    meanwhile. A run costs its caller two clock reads (a run handed to a thread of its own cost
    35-90 µs more, 4 times the run itself). The loop is held for the deadline, once; a graph
    whose runs could last longer is refused at load (``uwbposed.onnxgraph``). The watchdog ends
    when the model is dropped, and after IDLE_S without a run (the next run starts it again)."""

    WATCH_S = 0.05
    IDLE_S = 1.0

    def __init__(self, run: Any, path: Path) -> None:
        self._run = run
        self._path = path
        self.hung: str | None = None
        self._since = 0.0  # when the run under way began (monotonic; 0: none)
        self._last = 0.0  # when the last run began
        self._deadline_s = 0.0
        self._options: Any = None
        self._lock = threading.Lock()  # guards the watchdog's start against its end
        self._watching = False
        self._pid = -1

    def __call__(self, outputs: Any, feed: Any, options: Any, deadline_s: float) -> Any:
        if self.hung is not None:
            raise ModelTimeout(self.hung)
        if not self._watching or self._pid != os.getpid():
            self._watch()
        self._options, self._deadline_s = options, deadline_s
        self._last = self._since = time.monotonic()
        try:
            return self._run(outputs, feed, options)
        except Exception:
            if self.hung is not None:
                raise ModelTimeout(self.hung) from None
            raise
        finally:
            self._since = 0.0

    def _watch(self) -> None:
        with self._lock:
            if self._watching and self._pid == os.getpid():
                return
            self._watching, self._pid = True, os.getpid()
            me = weakref.ref(self)  # the watchdog must not keep the model alive
            threading.Thread(target=DeadlineRun._watchdog, args=(me,), name=f"deadline:{self._path.name}",
                             daemon=True).start()

    @staticmethod
    def _watchdog(me: weakref.ref[DeadlineRun]) -> None:
        while True:
            time.sleep(DeadlineRun.WATCH_S)
            run = me()
            if run is None:
                return
            now = time.monotonic()
            since = run._since
            if since and now - since > run._deadline_s and run.hung is None and run._since == since:
                run._options.terminate = True
                run.hung = (f"{run._path}: a run of the model took over {run._deadline_s:g} s (the deadline); "
                            "it was stopped, and the model is not run again")
            if not since and now - run._last > DeadlineRun.IDLE_S:
                with run._lock:
                    run._watching = False
                return
            del run


def read_model_bytes(p: Path) -> bytes:
    """The bytes of a model file, at most MAX_MODEL_BYTES (ModelError naming the file)."""
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as exc:
        raise ModelError(f"{p}: cannot read the model ({exc.strerror or exc})") from None
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        if not (st.st_mode & 0o170000 == 0o100000):
            raise ModelError(f"{p}: model file not found (not a regular file)")
        if st.st_size > MAX_MODEL_BYTES:
            raise ModelError(f"{p}: {st.st_size} bytes; a model file may have at most {MAX_MODEL_BYTES} bytes")
        try:
            data = f.read(MAX_MODEL_BYTES + 1)
        except OSError as exc:
            raise ModelError(f"{p}: cannot read the model ({exc.strerror or exc})") from None
    if len(data) > MAX_MODEL_BYTES:
        raise ModelError(f"{p}: a model file may have at most {MAX_MODEL_BYTES} bytes")
    return data


def check_graph(path: Path, data: bytes) -> None:
    """ModelError naming the op and its node if the graph holds an op the project's exporters do
    not write (control flow, above all: see uwbposed.onnxgraph)."""
    why = refusal(data)
    if why is not None:
        raise ModelError(f"{path}: {why}")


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
        prob_shape = session.get_outputs()[1].shape
        if len(prob_shape) == 2 and isinstance(prob_shape[1], int) and prob_shape[1] != self._n_classes:
            raise ModelError(f"{info.path}: the model outputs {prob_shape[1]} class probabilities "
                             f"but names {self._n_classes} classes")
        shape = session.get_inputs()[0].shape
        got = shape[1] if len(shape) == 2 else None
        if isinstance(got, int) and got != self._n_features:
            raise ModelError(f"{info.path}: the model takes {got} features "
                             f"but its feature spec makes {self._n_features}")
        self._run = DeadlineRun(binding_run(session), info.path)
        self._run_options = ort.RunOptions()
        self._run_options.log_severity_level = 4  # a failed run is our own one-line error, not onnxruntime's
        self._outputs_as_returned = self._check_outputs()

    @classmethod
    def load(cls, path: str | Path | None = None) -> PostureModel:
        import onnxruntime as ort

        p = Path(path) if path is not None else DEFAULT_MODEL
        if not p.is_file():
            raise ModelNotFound(f"{p}: model file not found")
        # The bytes checked are the bytes run: read once, the graph checked, the session made of them.
        data = read_model_bytes(p)
        check_graph(p, data)
        try:
            session = ort.InferenceSession(data, _session_options(), providers=["CPUExecutionProvider"])
        except Exception as exc:  # noqa: BLE001 - onnxruntime raises several private types
            raise ModelError(f"{p}: not a loadable ONNX model ({_first_line(exc)})") from None
        info = parse_metadata(p, dict(session.get_modelmeta().custom_metadata_map))
        info = dataclasses.replace(info, sha256=hashlib.sha256(data).hexdigest())
        return cls(session, info)

    @property
    def n_features(self) -> int:
        return self._pipeline.n_features

    def stream(self, *, auto_arm: bool = True) -> ModelStream:
        return ModelStream(self, auto=auto_arm)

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
        labels, probs = self._run(self._outputs, {self._input: F}, self._run_options, RUN_DEADLINE_S + n * PER_ROW_S)
        if not self._outputs_as_returned:
            labels = np.asarray(labels, np.int64).reshape(-1)
            probs = np.asarray(probs, np.float32).reshape(n, self._n_classes)
        return labels, probs

    def _check_outputs(self) -> bool:
        """Run the model once, on two rows of zeros: ModelError if it fails or what it returns
        is not labels and probabilities of the model's classes (a graph can be loadable and
        still fail on every input: found at load, not by the daemon's first frame). Returns
        whether its outputs already are int64 (n,) labels and float32 (n, classes)
        probabilities (skl2onnx's, zipmap off): then predict_features returns them as they come."""
        import onnxruntime as ort

        zeros = np.zeros((2, self._n_features), np.float32)
        quiet = ort.RunOptions()
        quiet.log_severity_level = 4  # fatal only: a failure is this method's one-line ModelError
        try:
            labels, probs = self._run(self._outputs, {self._input: zeros}, quiet, CHECK_DEADLINE_S)
        except ModelTimeout:
            raise ModelTimeout(f"{self.info.path}: the model took over {CHECK_DEADLINE_S:g} s on a test input "
                               "of two rows (a graph that runs as long as it likes)") from None
        except Exception as exc:  # noqa: BLE001 - onnxruntime raises several private types
            raise ModelError(f"{self.info.path}: the model fails on a test input ({_first_line(exc)})") from None
        as_returned = bool(isinstance(labels, np.ndarray) and labels.dtype == _I64 and labels.shape == (2,)
                           and isinstance(probs, np.ndarray) and probs.dtype == _F32
                           and probs.shape == (2, self._n_classes))
        try:
            labels = np.asarray(labels, np.int64).reshape(2)
            np.asarray(probs, np.float32).reshape(2, self._n_classes)
        except (TypeError, ValueError) as exc:
            raise ModelError(f"{self.info.path}: the model's outputs are not labels and probabilities of its "
                             f"{self._n_classes} classes ({_first_line(exc)})") from None
        if not np.all((labels >= 0) & (labels < self._n_classes)):
            raise ModelError(f"{self.info.path}: the model outputs label {labels.tolist()} "
                             f"for {self._n_classes} classes")
        return as_returned

    def prediction(self, t: float, label: int, probs: npt.NDArray[np.float32]) -> Prediction:
        # Confidence is the probability of the predicted class, which is the maximum class
        # probability for every estimator we ship (their label is the argmax).
        return Prediction(t, self.info.classes[label], float(probs[label]))


class ModelStream:
    """The model applied to one live stream of frames (its own feature window). A model with a
    standby class and an anchored stance baseline gets an :class:`~uwbposed.stance.Arming`: until
    the wearer is armed on their standby, only standby predictions come out (the others are None,
    as while the window fills); once armed, the predictions carry the calibration fitted on the
    arming seconds, and (a model with an anchored stance baseline) a wrong anchor is taken anew.
    ``auto``: automatic arming (else only :meth:`arm`)."""

    def __init__(self, model: PostureModel, *, auto: bool = True) -> None:
        self.model = model
        spec = model.info.spec
        self._features = FeaturePipeline(spec).stream()
        self._n_pairs = len(model.info.pairs)
        classes = model.info.classes
        self._anchored = spec.baseline_s > 0 and not spec.baseline_leak and len(spec.baseline) == 1
        # Armed on the wearer's standby: a model with an anchored stance (the bundled one, ours);
        # the paper's families read no stance and are not gated.
        self._standby = classes.index(STANDBY) if STANDBY in classes and self._anchored else -1
        self._threshold = DEFAULT_MIN_CONFIDENCE if model.info.min_confidence is None else model.info.min_confidence
        self._auto = auto
        self.arming = self._new_arming() if self._standby >= 0 else None
        floor = model.info.body_floor
        self.body = (BodyCheck.for_rate(floor, [f"{a}-{b}" for a, b in model.info.pairs], spec.rate_hz)
                     if floor and any(floor) else None)

    def _new_arming(self) -> Arming:
        spec = self.model.info.spec
        return Arming.for_rate(spec.rate_hz, self.model.info.classes, self._threshold, self._probabilities,
                               spec.baseline[0] if self._anchored else 0, spec.baseline_scale,
                               auto=self._auto, anchored=self._anchored)

    def _probabilities(self, F: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        return self.model.predict_features(F)[1]

    def reset(self, t: float | None = None, reason: str = "the stream starts anew") -> None:
        """A new stream (the source reconnected, the nodes were put on): the anchor, the arming
        and its calibration start over."""
        self._features.reset()
        if self.arming is not None:
            arming = self.arming
            if t is not None:
                arming.abandon(t, reason)
            self.arming = self._new_arming()
            self.arming.events = arming.events  # what the service has not read yet
            self.arming.reanchors = arming.reanchors

    def arm(self) -> bool:
        """The operator: the wearer stands in standby now; the next seconds arm them (their
        outcome is an ``armed`` or ``refused`` event). False: the model has no standby class."""
        if self.arming is None:
            return False
        self.arming.request()
        return True

    def disarm(self, t: float, reason: str) -> bool:
        if self.arming is None:
            return False
        self.arming.disarm(t, reason)
        return True

    def reanchor(self) -> bool:
        """Take the stance baseline anew from the next frames: the operator's arming (False: the
        model has no stance baseline)."""
        if self._features.baseline_state() is None:
            return False
        if self.arming is not None:
            self.arming.request()
        else:
            self._features.reanchor()
        return True

    def stance(self) -> dict[str, Any] | None:
        """The stance baseline now, in metres (``baseline_state``), or None without one, and how
        often the arming moved it."""
        state = self._features.baseline_state()
        if state is None:
            return None
        values = state.pop("values")
        state["anchor_m"] = None if values is None else round(values[0], 3)
        if self.arming is not None:
            state["reanchors"] = self.arming.reanchors
        return state

    def arming_state(self) -> dict[str, Any] | None:
        """Whether the wearer is armed, how, the calibration, an operator's arming under way and
        the last refusal; None for a model without a standby class (nothing gates it)."""
        a = self.arming
        if a is None:
            return None
        return {"armed": a.armed, "how": a.how, "auto": a.auto, "pending": a.pending,
                "calibration": {STANDBY: a.bias} if a.armed else None, "refusal": a.refusal}

    def body_state(self) -> dict[str, Any] | None:
        """Whether the frames are a body's (the model's body floors), and how many were not; None
        for a model without floors."""
        if self.body is None:
            return None
        return {"on_body": self.body.on_body, "off_frames": self.body.off_frames}

    def _gated(self, features: npt.NDArray[np.float32],
               probs: npt.NDArray[np.float32], ts: Sequence[float], values: npt.NDArray[np.float32]
               ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float32], list[bool]]:
        """The arming's steps over a batch of rows, in order: each row calibrated, a new anchor
        re-reading the rows after it. Also returns which rows came while armed (of the others,
        only standby is a prediction). What does not depend on the arming's state (each row's
        need, its run of ranges, its calibrated reading) is computed for the whole batch, and
        again for the rows after one where the state changed."""
        arming = self.arming
        assert arming is not None
        n = len(ts)
        if self._anchored:
            raw, taking = self._features.last_raw[:, 0].tolist(), self._features.last_taking.tolist()
        else:
            raw, taking = [math.nan] * n, [False] * n
        anchor = self._features.anchor() if self._anchored else math.inf
        spec = self.model.info.spec
        standby = self._standby
        armed = [False] * n
        with np.errstate(divide="ignore"):
            needs = frame_needs(np.log(probs.astype(np.float64)), standby).tolist()
        same = arming.same_runs(values)
        bias, ref = arming.bias, arming.reference
        cal = calibrate(probs, standby, bias) if bias else probs
        best = np.argmax(cal, axis=1)
        read, sure = best.tolist(), cal[np.arange(n), best].tolist()
        for i, t in enumerate(ts):
            new = arming.step(t, features[i], raw[i], values[i], needs[i], read[i], sure[i], taking[i], anchor,
                              same[i])
            armed[i] = arming.armed
            if new is not None:
                anchor = new
                self._features.set_anchor([new])
                if i + 1 < n:
                    rest = features[i + 1 :].copy()
                    rest[:, spec.baseline[0]] = (spec.baseline_scale * (np.asarray(raw[i + 1 :]) - new)
                                                 ).astype(np.float32)
                    more_probs = self.model.predict_features(rest)[1]
                    features = np.concatenate([features[: i + 1], rest])
                    probs = np.concatenate([probs[: i + 1], more_probs])
                    with np.errstate(divide="ignore"):
                        needs[i + 1 :] = frame_needs(np.log(more_probs.astype(np.float64)), standby).tolist()
            if arming.reference is not ref:
                ref = arming.reference
                same[i + 1 :] = arming.same_runs(values[i + 1 :])
            if arming.bias != bias or new is not None:
                bias = arming.bias
                tail = calibrate(probs[i:], standby, bias) if bias else probs[i:]
                cal = np.concatenate([cal[:i], tail]) if i else tail
                best = np.argmax(tail, axis=1)
                read[i:], sure[i:] = best.tolist(), tail[np.arange(n - i), best].tolist()
        return np.argmax(cal, axis=1), cal, armed

    def _check_width(self, frame: Frame) -> None:
        if len(frame.values) != self._n_pairs:
            raise ModelError(
                f"{self.model.info.path}: frame has {len(frame.values)} values, the model expects {self._n_pairs} pairs"
            )

    def _feature(self, frame: Frame) -> npt.NDArray[np.float32] | None:
        self._check_width(frame)
        arming = self.arming
        if arming is not None and arming.pending and arming.begin(frame.t) and self._anchored:
            self._features.reanchor()  # the operator's arming takes the anchor from this frame on
        return self._features.push(frame.t, frame.values)

    def push(self, frame: Frame) -> Prediction | None:
        """The prediction for this frame, or None while the feature window fills (and for a
        frame that is not a body's: it is not taken into the window)."""
        if self.body is not None:
            self._check_width(frame)
            on, anew = self.body.step(frame.t, frame.values)
            if not on:
                return None
            if anew:
                self.reset(frame.t, "the nodes were put on")  # the stance is taken from here
        return self._push(frame)

    def _push(self, frame: Frame) -> Prediction | None:
        f = self._feature(frame)
        if f is None:
            return None
        labels, probs = self.model.predict_features(f[None, :])
        if self.arming is not None:
            values = np.asarray(frame.values, np.float32)[None, :]
            labels, probs, armed = self._gated(f[None, :], probs, (frame.t,), values)
            if not armed[0] and labels[0] != self._standby:
                return None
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
        if rows.ndim != 2 or rows.shape[1] != self._n_pairs:
            raise ModelError(
                f"{self.model.info.path}: frame has {rows.shape[-1]} values, the model expects {self._n_pairs} pairs"
            )
        body = self.body
        if body is None or (body.on_body and bool(body.mask(rows).all())):
            if body is not None:
                body.clear_run()
            return self._push_many(frames, rows)
        # Frames off the body: step through them as push() does, and take each run of body
        # frames (in which nothing starts anew) as one chunk.
        start = 0
        for i, frame in enumerate(frames):
            on, anew = body.step(frame.t, frame.values)
            if anew or not on:
                if i > start:
                    out[start:i] = self._push_many(frames[start:i], rows[start:i])
                if anew:
                    self.reset(frame.t, "the nodes were put on")
                start = i if on else i + 1
        if start < len(frames):
            out[start:] = self._push_many(frames[start:], rows[start:])
        return out

    def _push_many(self, frames: Sequence[Frame], rows: npt.NDArray[np.float32]) -> list[Prediction | None]:
        if len(frames) == 1:
            return [self._push(frames[0])]
        if self.arming is not None and self.arming.pending:
            # The operator's arming starts at the first frame (a new anchor from it): that one alone.
            return [self._push(frames[0]), *self._push_many(frames[1:], rows[1:])]
        out: list[Prediction | None] = [None] * len(frames)
        features, where = self._features.push_many([f.t for f in frames], rows)
        if where:
            labels, probs = self.model.predict_features(features)
            armed: list[bool] | None = None
            if self.arming is not None:
                labels, probs, armed = self._gated(features, probs, [frames[i].t for i in where],
                                                   rows[where])
            # prediction() for each, in whole-array steps: the same floats (float32 -> Python
            # float either way), no numpy scalar per frame.
            confidence = probs[np.arange(len(where)), labels].tolist()
            classes, new = self.model.info.classes, tuple.__new__
            for i, label, c in zip(where, labels.tolist(), confidence, strict=True):
                out[i] = new(Prediction, (frames[i].t, classes[label], c))
            if armed is not None:
                for j, ok in enumerate(armed):  # disarmed: standby or nothing
                    if not ok and labels[j] != self._standby:
                        out[where[j]] = None
        return out


def file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _meta_json(info: ModelInfo, key: str) -> Any:
    """A JSON metadata value of the model, or None if it has none (or an unreadable one)."""
    text = info.metadata.get(META_PREFIX + key)
    if not text:
        return None
    try:
        return json.loads(text)
    except ValueError:
        return None


def describe(info: ModelInfo) -> dict[str, Any]:
    """What a loaded model is, for people (``uwbposed model info``, the daemon's start-up log and
    status): its file, contract and provenance, from its metadata alone."""
    spec = info.spec
    out: dict[str, Any] = {
        "path": str(info.path),
        "bytes": info.path.stat().st_size if info.path.is_file() else None,
        "sha256": info.sha256,
        "classes": list(info.classes),
        "nodes": list(info.nodes),
        "pairs": [f"{a}-{b}" for a, b in info.pairs],
        "features": {"name": spec.name, "version": spec.version, "window_frames": spec.window,
                     "window_s": round(spec.window / spec.rate_hz, 3), "rate_hz": spec.rate_hz,
                     "n_features": FeaturePipeline(spec).n_features},
        "body_floor_m": dict(zip([f"{a}-{b}" for a, b in info.pairs], info.body_floor, strict=True))
        if info.body_floor else None,
        "estimator": info.metadata.get(META_PREFIX + "estimator"),
        "created": info.metadata.get(META_PREFIX + "created"),
        "training_wearers": _meta_json(info, "training_wearers"),
        "source": info.metadata.get(META_PREFIX + "source"),
        "wearer": info.metadata.get(META_PREFIX + "wearer"),  # set by `uwbposed enroll`
        "leave_one_wearer_out": _meta_json(info, "lowo") or None,
        "enrollment": _meta_json(info, "enrollment"),
        # the model card `uwbposed train` writes beside the file, if it is there
        "card": str(card) if (card := info.path.with_suffix(".md")).is_file() else None,
    }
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


def resolve_wearer(configured: str | None, info: ModelInfo | None) -> tuple[str | None, str | None]:
    """The wearer the daemon reports (config ``wearer:``, else the model's ``uwbposed.wearer``),
    and a warning when the config names someone other than the person the model was enrolled
    for (a per-wearer model on the wrong body is the zero-shot case again)."""
    if info is None:
        return configured, None
    enrolled = info.metadata.get("uwbposed.wearer")
    wearer = configured or enrolled
    if configured and enrolled and configured != enrolled:
        return wearer, (
            f"config wearer {configured!r} but model {info.path.name} is enrolled for {enrolled!r}; "
            f"enroll {configured} (uwbposed enroll) or point model: at their file"
        )
    return wearer, None
