"""Our model: features and estimator for unseen wearers, chosen by the whole chain.

Design (``docs/model-research.md``):

- Features (feature set ``quantile_ranks``): the per-pair **40th percentile over a short window**
  (3-9 frames, 0.2-0.6 s at 15 Hz: a new posture shows in the features within a few frames)
  plus each pair's **rank among the ten pairs**. UWB ranges jump up, never down, when the body
  blocks the line of sight; a low quantile removes those jumps. The ranks describe the body's
  shape independently of its size and of any common offset.
- Optionally a **stance baseline** on the ankle pair (``FeatureSpec.baseline``): its quantile
  minus the least value of the stream's first ``STANCE_ANCHOR_S`` seconds, times
  ``STANCE_SCALE``. Forward and backward widen the ankle range by 0.2-0.4 m; wearers' stances
  differ by as much, so the widening from the wearer's own standby stance is what generalises.
  It assumes the stream starts with the wearer in standby (as the daemon and a log start).
- With the stance baseline, optionally a **stance veto** (``StanceVeto``): takeoff and land are
  impossible while the ankles are more than ``veto`` metres wider than in standby (their
  probability goes to the other postures). Both are held with the feet together; a body that
  holds a step forward like another wearer's land no longer lands the drone.
- A **hands veto** (``hands``): takeoff and land are impossible while the wrists are apart: the
  wrist-wrist range over the sum of the two wrist-belly ranges (a ratio, the same for every body
  size) above ``spread``, which is fitted on the training wearers' own takeoff and land frames
  (the highest of their ``SPREAD_PERCENTILE`` th percentiles, plus ``SPREAD_MARGIN``). Both are
  held with the hands together; a body that holds ``down`` with its hands nearer than others do
  no longer lands the drone.
- The gates are linear tests on the features: in ONNX one matrix product for all of them after
  the linear node, and one for their penalties (:func:`to_onnx`).
- Estimator (``build_ours``): centring, then a **strongly regularised multinomial logistic
  regression on ranges in metres** (no per-feature scaling), its logits divided by a
  **temperature** fitted on inner leave-one-wearer-out folds, so its probabilities are those
  of a wearer it has not seen. In ONNX it is one small matrix product.
- The model's **own debouncer threshold** (``Fitted.min_confidence``, ONNX metadata
  ``uwbposed.min_confidence``).

All of it is chosen by **nested selection on the whole chain** (:func:`select`): with three or
more training wearers, each candidate (window, C, stance baseline or not, veto) is fitted on all but
one training wearer and that wearer's logs (``uwbposed.training.chain``) go through the
debouncer; the temperature is fitted on those held-out probabilities; then the candidate,
threshold and debouncer settings with the best :func:`utility` over the held-out wearers win,
and the winner is refitted on all training wearers. The held-out wearer of an outer fold never
influences a choice. With fewer wearers, or recordings too short for logs, the defaults below.
"""

from __future__ import annotations

import itertools
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from uwbposed.features import FeaturePipeline, FeatureSpec
from uwbposed.posture import PostureConfig

if TYPE_CHECKING:
    from uwbposed.training.chain import ChainLog, ChainScore
    from uwbposed.training.dataset import Dataset

OURS_WINDOW = 3
"""Frames in the quantile window (0.2 s at 15 Hz) when no selection is made."""
OURS_C = 0.1
"""Inverse regularisation strength of the logistic regression when no selection is made."""
OURS_MIN_CONFIDENCE = 0.3
OURS_TEMPERATURE = 0.746
OURS_VETO: float | None = 0.15
"""Window 3, C 0.1, stance baseline, veto 0.15 m, hands veto, temperature 0.746 and threshold 0.3: what
:func:`select` chose on the four wearers of the dataset (the bundled model's choice), used when
no selection can be made (too few wearers, short recordings) or as the fixed choice (``params``)."""
STANCE_PAIR = (4, 5)
STANCE_SCALE = 4.0
"""The stance feature in metres times this: a weight the L2 penalty (per metre) lets it have."""
STANCE_ANCHOR_S = 3.0
"""The stance baseline is the least ankle feature of the stream's first 3 s: the wearer in standby."""
STANCE_PERCENTILE = 2.0
"""Training: a wearer's stance baseline is this percentile of their ankle feature over their
standby recording: what the least of a stream's first 3 s (45 rows of standby) comes to."""
VETOED = ("takeoff", "land")
"""The postures the stance and hands vetoes stop: the manoeuvres, held with feet and hands together."""
SPREAD_PAIRS = ((2, 3), (2, 6), (3, 6))
"""The hands veto's ranges: wrist-wrist, over the sum of wrist-belly (left, right)."""
SPREAD_PERCENTILE = 99.0
SPREAD_MARGIN = 0.05
"""The hands veto's threshold: the highest training wearer's 99th percentile of the ratio over
their takeoff and land frames, plus 0.05: no training wearer's manoeuvre is stopped by it."""
SPREAD_FLOOR = 0.05
"""The least wrist-belly sum the fitted ratio divides by (m): no ratio blows up on a bad range.
(The gate itself tests wrist-wrist > threshold x the sum: no division at all.)"""
VETO_PENALTY = 50.0
"""Subtracted from a vetoed posture's logit: its probability becomes nil (e^-50)."""

WINDOWS = (3, 5, 9)
CS = (0.1, 0.3)
STANCE = (True, False)
VETOES: tuple[float | None, ...] = (None, 0.15, 0.2)
"""Stance vetoes tried with the stance baseline (m wider than standby; None: no veto). Forward and
backward widen the ankles by 0.2-0.4 m; takeoff and land by under 0.1 m."""
HANDS: tuple[bool, ...] = (True,)
"""The hands veto's settings the selection tries: on only (its threshold is fitted, not chosen:
chosen per fold, no veto won where no training wearer's mistakes showed it; see
docs/model-research.md)."""
THRESHOLDS = (0.3, 0.4, 0.5, 0.6)
TEMPERATURES = tuple(float(x) for x in np.round(np.geomspace(0.2, 2.0, 15), 3))
REFERENCE_POSTURE = PostureConfig(n=8, k=6, k_exit=3, hold_s=0.0, long_hold_s=0.8)
"""The debouncer the candidates are compared with, before the debouncer's own selection."""
POSTURE_GRID = tuple(
    PostureConfig(n=n, k=k, k_exit=ke, hold_s=h, long_hold_s=lh)
    for (n, k), ke, h, lh in itertools.product(((6, 4), (8, 5), (8, 6), (10, 6)), (2, 3), (0.0, 0.1), (0.6, 0.7, 0.8))
)
"""Debouncer settings tried. k at most 6 frames (0.4 s at 15 Hz) and takeoff/land's hold at most
0.8 s: the latency targets (a move within 0.4 s, takeoff/land within 1.2 s of the change) bound
the grid; selection picks the most accurate and safe setting inside it."""
INNER_ORDERS = 2
MIN_SELECTION_WEARERS = 3
SELECTION_TOLERANCE = 0.01
"""Candidates whose robust utility is within this of the best count as equal (a wearer's figures
move in steps of about 0.02 when one posture flips): among them the most regularised model wins,
and the safest debouncer (fewest spurious takeoff/land), then the fastest."""
MOVE_LATENCY_WEIGHT = 0.1
COSTLY_LATENCY_WEIGHT = 0.1
"""The utility's cost per second of median latency over the targets (a move 0.4 s, takeoff/land 1.2 s)."""


@dataclass
class Choice:
    window: int = OURS_WINDOW
    c: float = OURS_C
    stance: bool = True
    temperature: float = OURS_TEMPERATURE
    min_confidence: float = OURS_MIN_CONFIDENCE
    posture: dict[str, Any] = field(default_factory=lambda: REFERENCE_POSTURE.model_dump(exclude={"min_confidence"}))
    inner: dict[str, Any] = field(default_factory=dict)  # the selection's figures
    veto: float | None = OURS_VETO  # with the stance baseline only
    hands: bool = True
    spread: float | None = None  # the hands veto's threshold: fitted when None

    def params(self) -> dict[str, Any]:
        return {"window": self.window, "C": self.c, "stance": self.stance, "veto": self.veto,
                "hands": self.hands, "spread": self.spread, "temperature": self.temperature,
                "min_confidence": self.min_confidence, "posture": dict(self.posture)}

    @classmethod
    def from_params(cls, p: dict[str, Any]) -> Choice:
        veto = p.get("veto", OURS_VETO)
        spread = p.get("spread")
        return cls(int(p.get("window", OURS_WINDOW)), float(p.get("C", OURS_C)), bool(p.get("stance", True)),
                   float(p.get("temperature", OURS_TEMPERATURE)),
                   float(p.get("min_confidence", OURS_MIN_CONFIDENCE)),
                   dict(p.get("posture") or REFERENCE_POSTURE.model_dump(exclude={"min_confidence"})),
                   veto=None if veto is None else float(veto), hands=bool(p.get("hands", True)),
                   spread=None if spread is None else float(spread))



def ours_spec(n_pairs: int, window: int = OURS_WINDOW, stance_column: int | None = None) -> FeatureSpec:
    """The feature spec; ``stance_column``: the ankle pair's column, to give it a stance baseline."""
    if stance_column is None:
        return FeatureSpec(name="quantile_ranks", n_pairs=n_pairs, window=window)
    return FeatureSpec(name="quantile_ranks", n_pairs=n_pairs, window=window, baseline=(stance_column,),
                       baseline_scale=STANCE_SCALE, baseline_s=STANCE_ANCHOR_S)


def stance_column(pairs: Sequence[tuple[int, int]]) -> int | None:
    return list(pairs).index(STANCE_PAIR) if STANCE_PAIR in pairs else None


def spread_columns(pairs: Sequence[tuple[int, int]]) -> tuple[int, int, int] | None:
    """The hands veto's feature columns (wrist-wrist, wrist-belly, wrist-belly: the quantiles come
    first, in pair order), or None without those pairs."""
    if not all(p in pairs for p in SPREAD_PAIRS):
        return None
    a, b, c = (list(pairs).index(p) for p in SPREAD_PAIRS)
    return a, b, c



def spec_for(ds: Dataset, choice: Choice) -> FeatureSpec:
    return ours_spec(len(ds.pairs), choice.window, stance_column(ds.pairs) if choice.stance else None)


def build_ours(seed: int = 0, c: float = OURS_C) -> Any:
    """A fresh, unfitted estimator for ``ours_spec`` features (a scikit-learn Pipeline)."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    # Centring only, no scaling: the penalty then acts on weights per metre, which keeps the model
    # from leaning on the pairs that barely vary (the ankle pair), whose small differences are
    # mostly one wearer's stance, not the posture. Centring changes nothing but the solver's speed.
    # The rank features are unitless in [0, 1]: a step of one rank (1/9) moves its feature as much
    # as 11 cm moves a range, so the same penalty suits both.
    return make_pipeline(StandardScaler(with_std=False), LogisticRegression(C=c, max_iter=5000, random_state=seed))


def wearer_baseline(ds: Dataset, spec: FeatureSpec) -> npt.NDArray[np.float64] | None:
    """Per frame, its wearer's stance baseline (``STANCE_PERCENTILE`` of their baseline columns
    over their standby frames if the baseline is anchored and they have some, else over all
    their frames): the baseline a stream of that wearer comes to. None without one."""
    if not spec.baseline:
        return None
    pipe = FeaturePipeline(spec)
    raw, keep = pipe.raw_transform(ds.X, ds.t, ds.segment)
    out = np.zeros((len(ds.X), len(spec.baseline)))
    cols = list(spec.baseline)
    standby = ds.y[keep] == ds.classes.index("standby") if "standby" in ds.classes else np.zeros(len(keep), bool)
    for w in ds.wearers:
        m = ds.wearer[keep] == w
        if spec.baseline_s and (m & standby).any():
            m &= standby
        if m.any():
            out[ds.wearer == w] = np.percentile(raw[m][:, cols].astype(np.float64), STANCE_PERCENTILE, axis=0)
    return out


def features(ds: Dataset, spec: FeatureSpec) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.intp]]:
    """Training (and recording-level test) features: a stance baseline is the wearer's own."""
    return FeaturePipeline(spec).transform(ds.X, ds.t, ds.segment, wearer_baseline(ds, spec))


def _fit(ds: Dataset, choice: Choice, seed: int) -> tuple[FeatureSpec, Any]:
    spec = spec_for(ds, choice)
    F, keep = features(ds, spec)
    if len(keep) == 0:
        raise ValueError(f"no run of {spec.window} consecutive frames in this dataset to train on")
    y = ds.y[keep]
    if len(np.unique(y)) < 2:
        raise ValueError("training needs frames of at least two postures")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # convergence chatter on tiny data
        est = build_ours(seed, choice.c).fit(F, y)
    temper(est, choice.temperature)
    if choice.hands and choice.spread is None:
        choice.spread = hands_threshold(ds, spec, F, keep)
        choice.hands = choice.spread is not None  # no wrist or belly pairs, or no takeoff and land
    return spec, vetoed(est, spec, ds.classes, choice.veto, choice.spread if choice.hands else None, ds.pairs)


def spread_ratio(F: npt.NDArray[np.float32], cols: tuple[int, int, int]) -> npt.NDArray[np.float32]:
    """The hands veto's ratio per feature row: wrist-wrist over the sum of the wrist-belly ranges."""
    a, b, c = cols
    F = np.asarray(F, np.float32)
    den = np.maximum(F[:, b] + F[:, c], np.float32(SPREAD_FLOOR))
    out: npt.NDArray[np.float32] = (F[:, a] / den).astype(np.float32)
    return out


def hands_threshold(ds: Dataset, spec: FeatureSpec, F: npt.NDArray[np.float32],
                    keep: npt.NDArray[np.intp]) -> float | None:
    """The hands veto's threshold from training rows ``F`` (``ds``'s frames ``keep``): the highest
    wearer's ``SPREAD_PERCENTILE`` of the ratio over their takeoff and land rows, plus
    ``SPREAD_MARGIN``. None without those pairs or those postures."""
    cols = spread_columns(ds.pairs)
    codes = [ds.classes.index(c) for c in VETOED if c in ds.classes]
    if cols is None or not codes or spec.name != "quantile_ranks":
        return None
    r = spread_ratio(F, cols)
    manoeuvre = np.isin(ds.y[keep], codes)
    per = [float(np.percentile(r[manoeuvre & (ds.wearer[keep] == w)], SPREAD_PERCENTILE))
           for w in ds.wearers if (manoeuvre & (ds.wearer[keep] == w)).any()]
    return round(max(per) + SPREAD_MARGIN, 3) if per else None


def temper(est: Any, temperature: float) -> None:
    """Divide the logistic regression's logits by ``temperature`` (its coefficients and
    intercepts): the same labels, probabilities of the calibrated confidence."""
    lr = est[-1]
    lr.coef_ = lr.coef_ / temperature
    lr.intercept_ = lr.intercept_ / temperature


@dataclass(frozen=True)
class Gate:
    """Postures ``classes`` (indices into the estimator's ``classes_``) are impossible while
    feature column ``num`` is over ``threshold`` times the sum of columns ``den`` (with no
    ``den``: over ``threshold`` itself). A linear test, ``F @ weights + bias > 0``: one matrix
    product serves every gate, in numpy and in ONNX."""

    name: str
    classes: tuple[int, ...]
    num: int
    den: tuple[int, ...] = ()
    threshold: float = 0.0

    def weights(self, n_features: int) -> tuple[npt.NDArray[np.float32], float]:
        w = np.zeros(n_features, np.float32)
        w[self.num] = 1.0
        for d in self.den:
            w[d] -= np.float32(self.threshold)
        return w, 0.0 if self.den else -float(self.threshold)


class StanceVeto:
    """A fitted ``build_ours`` pipeline with gates (:class:`Gate`): while a gate's test holds, its
    postures lose ``VETO_PENALTY`` off their logits. The stance gate stops takeoff and land while
    the stance feature says the ankles are wider than in standby, the hands gate while the wrists
    are apart. In ONNX, after the linear node, one matrix product for all the gates' tests and
    one for their penalties (:func:`to_onnx`)."""

    def __init__(self, estimator: Any, gates: Sequence[Gate]) -> None:
        self.estimator = estimator
        self.gates = tuple(gates)
        self.classes_ = estimator.classes_

    def gate(self, name: str) -> Gate | None:
        return next((g for g in self.gates if g.name == name), None)

    def matrices(self, n_features: int) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32],
                                                   npt.NDArray[np.float32]]:
        """The gates' weights (features x gates), biases (gates) and penalties (gates x classes)."""
        W = np.zeros((n_features, len(self.gates)), np.float32)
        b = np.zeros(len(self.gates), np.float32)
        P = np.zeros((len(self.gates), len(self.classes_)), np.float32)
        for k, g in enumerate(self.gates):
            W[:, k], b[k] = g.weights(n_features)
            P[k, list(g.classes)] = -VETO_PENALTY
        return W, b, P

    def barred(self, F: npt.NDArray[np.float32]) -> npt.NDArray[np.bool_]:
        """Per row and gate: does the gate's test hold (float32, as in ONNX)? Every column enters
        the product (times 0 for most): the features must be finite, as the parser's bounded
        ranges make them; a NaN would lift every gate of its row (and spoil the logits too)."""
        F = np.asarray(F, np.float32)
        W, b, _ = self.matrices(F.shape[1])
        out: npt.NDArray[np.bool_] = (F @ W + b) > np.float32(0.0)
        return out

    def decision_function(self, F: npt.NDArray[np.float32]) -> npt.NDArray[np.float64]:
        z = np.asarray(self.estimator.decision_function(F), np.float64)
        _, _, P = self.matrices(np.asarray(F).shape[1])
        out: npt.NDArray[np.float64] = z + self.barred(F).astype(np.float64) @ P.astype(np.float64)
        return out

    def predict_log_proba(self, F: npt.NDArray[np.float32]) -> npt.NDArray[np.float64]:
        z = self.decision_function(F)
        z -= z.max(axis=1, keepdims=True)
        out: npt.NDArray[np.float64] = z - np.log(np.exp(z).sum(axis=1, keepdims=True))
        return out

    def predict_proba(self, F: npt.NDArray[np.float32]) -> npt.NDArray[np.float64]:
        out: npt.NDArray[np.float64] = np.exp(self.predict_log_proba(F))
        return out

    def predict(self, F: npt.NDArray[np.float32]) -> npt.NDArray[Any]:
        out: npt.NDArray[Any] = self.classes_[self.decision_function(F).argmax(axis=1)]
        return out


def vetoed(est: Any, spec: FeatureSpec, classes: Sequence[str], veto: float | None,
           spread: float | None = None, pairs: Sequence[tuple[int, int]] = ()) -> Any:
    """``est`` with its gates: the stance veto at ``veto`` metres (with a stance baseline) and the
    hands veto at ratio ``spread`` (with the wrist and belly pairs among ``pairs``); as it is
    without either."""
    index = {c: i for i, c in enumerate(est.classes_.tolist())}
    idx = tuple(index[classes.index(c)] for c in VETOED if c in classes and classes.index(c) in index)
    gates: list[Gate] = []
    ours_features = spec.name == "quantile_ranks"
    if veto is not None and spec.baseline and idx:
        gates.append(Gate("stance", idx, spec.baseline[0], (), STANCE_SCALE * veto))
    cols = spread_columns(pairs)
    if spread is not None and cols is not None and ours_features and idx:
        gates.append(Gate("hands", idx, cols[0], (cols[1], cols[2]), spread))
    return StanceVeto(est, gates) if gates else est


def owns(estimator: Any) -> bool:
    """The estimators :func:`to_onnx` converts (``export.to_onnx`` asks)."""
    return isinstance(estimator, StanceVeto)


def to_onnx(estimator: StanceVeto, n_features: int, convert: Callable[[Any, int], Any]) -> Any:
    """The gated pipeline as ONNX (``convert``: ``export.to_onnx``, for the pipeline): its one
    linear node's logits; the gates' tests (MatMul, Add, Greater, Cast) and their penalties
    (MatMul) added to the logits; then Softmax (the probabilities) and ArgMax (the label)."""
    from onnx import TensorProto, helper, numpy_helper

    onx = convert(estimator.estimator, n_features)
    graph = onx.graph
    nodes = list(graph.node)
    if [n.op_type for n in nodes] != ["LinearClassifier"]:
        raise ValueError(f"the gates need one linear node, not {[n.op_type for n in nodes]}")
    if not estimator.gates:
        raise ValueError("a gated model needs at least one gate")
    linear = nodes[0]
    labels = next(a for a in linear.attribute if a.name == "classlabels_ints").ints
    if list(labels) != list(range(len(labels))):
        raise ValueError("the gates need the classes as 0..n-1")
    for a in linear.attribute:
        if a.name == "post_transform":
            a.s = b"NONE"
    label_out, prob_out = linear.output
    linear.output[0], linear.output[1] = "linear_label", "logits"
    W, b, P = estimator.matrices(n_features)
    graph.initializer.extend([
        numpy_helper.from_array(W, "gate_weights"), numpy_helper.from_array(b, "gate_bias"),
        numpy_helper.from_array(np.array(0.0, np.float32), "gate_zero"), numpy_helper.from_array(P, "gate_penalty"),
    ])
    graph.node.extend([
        helper.make_node("MatMul", [linear.input[0], "gate_weights"], ["gate_product"]),
        helper.make_node("Add", ["gate_product", "gate_bias"], ["gate_value"]),
        helper.make_node("Greater", ["gate_value", "gate_zero"], ["gate_on"]),
        helper.make_node("Cast", ["gate_on"], ["gate_onf"], to=TensorProto.FLOAT),
        helper.make_node("MatMul", ["gate_onf", "gate_penalty"], ["gate_cost"]),
        helper.make_node("Add", ["logits", "gate_cost"], ["gated_logits"]),
        helper.make_node("Softmax", ["gated_logits"], [prob_out], axis=1),
        helper.make_node("ArgMax", ["gated_logits"], [label_out], axis=1, keepdims=0),
    ])
    return onx


def fit_ours(ds: Dataset, seed: int = 0, params: dict[str, Any] | None = None,
             quick: bool = False) -> tuple[FeatureSpec, Any, Choice]:
    """Choose (nested, :func:`select`; or ``params`` as given) and fit on every frame of ``ds``:
    the spec, the fitted estimator and the choice."""
    choice = Choice.from_params(params) if params is not None else select(ds, seed, quick)
    if choice.stance and stance_column(ds.pairs) is None:
        choice.stance = False
    if not choice.stance:
        choice.veto = None
    if spread_columns(ds.pairs) is None:
        choice.hands, choice.spread = False, None
    spec, est = _fit(ds, choice, seed)
    return spec, est, choice


# ---- selection on the whole chain ------------------------------------------------------------


def utility(summary: dict[str, Any], logs_n: int) -> float:
    """One wearer's chain figures as one number, what the user feels: the state right, minus a
    spurious takeoff/land (the costly mistake: 0.05 each per log), minus postures shown and
    never entered (0.02 per missed segment per log), minus wrong postures entered, each a
    command the wearer did not give (0.002 each per log), minus latency over the targets (a
    move 0.4 s, takeoff/land 1.2 s from the change: 0.1 per second over)."""
    per = max(logs_n, 1)
    move = summary["move_latency_median_s"] if summary["move_latency_median_s"] is not None else 5.0
    costly = summary["costly_latency_median_s"] if summary["costly_latency_median_s"] is not None else 5.0
    return float(summary["state_accuracy"]
                 - 0.05 * summary["spurious_costly"] / per
                 - 0.02 * summary["segments_missed"] / per
                 - 0.002 * summary["wrong_entries"] / per
                 - MOVE_LATENCY_WEIGHT * max(0.0, move - 0.4)
                 - COSTLY_LATENCY_WEIGHT * max(0.0, costly - 1.2))


def robust(values: Sequence[float]) -> float:
    """Across held-out wearers: half the mean and half the worst (one bad wearer counts)."""
    return 0.5 * float(np.mean(values)) + 0.5 * float(np.min(values))


@dataclass
class _Held:
    """One inner held-out wearer: logs, frames and, per candidate, log-probabilities."""

    logs: list[ChainLog]
    frames: list[Any]
    X: list[npt.NDArray[np.float32]]
    t: list[npt.NDArray[np.float64]]
    logp: dict[int, list[tuple[npt.NDArray[np.float64], npt.NDArray[np.intp]]]] = field(default_factory=dict)


def log_features(spec: FeatureSpec, X: npt.NDArray[np.float32],
                     t: npt.NDArray[np.float64]) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.intp]]:
    """A log's features as the daemon's stream makes them (one run, running baseline)."""
    return FeaturePipeline(spec).transform(X, t)


def _softmax(logp: npt.NDArray[np.float64], temperature: float) -> npt.NDArray[np.float64]:
    z = logp / temperature
    z -= z.max(axis=1, keepdims=True)
    e = np.exp(z)
    out: npt.NDArray[np.float64] = e / e.sum(axis=1, keepdims=True)
    return out


def chain_scores(held: _Held, cand: int, temperature: float, cfg: PostureConfig,
                 classes: Sequence[str]) -> list[ChainScore]:
    """The candidate's probabilities through the debouncer and the runner's rule, per log."""
    from uwbposed.training import chain
    from uwbposed.types import Prediction

    out = []
    for lg, frames, t, (logp, keep) in zip(held.logs, held.frames, held.t, held.logp[cand], strict=True):
        P = _softmax(logp, temperature)
        lab = P.argmax(axis=1)
        conf = P[np.arange(len(P)), lab]
        preds: list[Prediction | None] = [None] * len(frames)
        for i, j, c in zip(keep.tolist(), lab.tolist(), conf.tolist(), strict=True):
            preds[i] = Prediction(float(t[i]), classes[j], float(c))
        states = chain.debounce(frames, preds, cfg)
        times = t.tolist()
        run = chain.ChainRun(times, [p.label if p else None for p in preds],
                             [p.confidence if p else None for p in preds], states,
                             chain.changes(chain.runner_commands(float(lg.t[0]), times, states)))
        out.append(chain.score(lg, run))
    return out


def _temperature(helds: Sequence[_Held], cand: int, classes: Sequence[str]) -> float:
    """The temperature of least log-loss on the held-out wearers' settled log frames."""
    rows, labels = [], []
    for h in helds:
        for lg, t, (logp, keep) in zip(h.logs, h.t, h.logp[cand], strict=True):
            since = lg.since_change(t[keep].tolist())
            truth = lg.truth(t[keep].tolist())
            ok = (since >= 1.0) & np.array([w is not None for w in truth])
            rows.append(logp[ok])
            labels.append(np.array([classes.index(w) for w, o in zip(truth, ok, strict=True) if o], np.intp))
    L = np.concatenate(rows)
    y = np.concatenate(labels)
    best, best_nll = OURS_TEMPERATURE, np.inf
    for temp in TEMPERATURES:
        P = _softmax(L, temp)
        nll = float(-np.mean(np.log(np.clip(P[np.arange(len(y)), y], 1e-12, 1.0))))
        if nll < best_nll:
            best, best_nll = temp, nll
    return best


def can_select(ds: Dataset) -> bool:
    """Enough wearers for inner folds, and recordings long enough for logs."""
    from uwbposed.training import chain

    if len(ds.wearers) < MIN_SELECTION_WEARERS:
        return False
    for s in np.unique(ds.segment).tolist():
        t = ds.t[ds.segment == s]
        if t[-1] - t[0] < chain.SKIP_S + chain.SECONDS:
            return False
    return True


def select(ds: Dataset, seed: int = 0, quick: bool = False) -> Choice:
    """Nested choice on ``ds``'s wearers alone (inner leave-one-wearer-out on the whole chain).
    ``quick``: the default window and C only (stance baseline or not)."""
    from uwbposed.training import chain

    if not can_select(ds):
        return Choice()
    grid = ((OURS_WINDOW,), (OURS_C,), STANCE) if quick else (WINDOWS, CS, STANCE)
    hands = HANDS if spread_columns(ds.pairs) is not None else (False,)
    cands = [Choice(w, c, s, veto=v, hands=h) for w, c, s in itertools.product(*grid)
             for v in (VETOES if s else (None,)) for h in hands]
    if stance_column(ds.pairs) is None:
        cands = [c for c in cands if not c.stance]
    classes = list(ds.classes)
    helds: dict[str, _Held] = {}
    for w in ds.wearers:
        lg = chain.logs(ds, w, orders=INNER_ORDERS, seed=seed)
        frames = [s.frames() for s in lg]
        h = _Held(lg, frames, [np.array([f.values for f in fr], np.float32) for fr in frames],
                  [np.array([f.t for f in fr], np.float64) for fr in frames])
        rest = ds.subset(ds.wearer != w)
        fits: dict[tuple[int, float, bool], tuple[FeatureSpec, Any, float | None]] = {}
        for i, cand in enumerate(cands):
            # Untempered (temperature 1): the temperature is fitted on these logits below.
            key = (cand.window, cand.c, cand.stance)
            if key not in fits:
                bare = Choice(cand.window, cand.c, cand.stance, temperature=1.0, veto=None, hands=False)
                spec, est = _fit(rest, bare, seed)
                F, keep = features(rest, spec)
                fits[key] = spec, est, hands_threshold(rest, spec, F, keep)
            spec, est, spread = fits[key]
            est = vetoed(est, spec, classes, cand.veto, spread if cand.hands else None, ds.pairs)
            per = []
            for X, t in zip(h.X, h.t, strict=True):
                F, keep = log_features(spec, X, t)
                # log-probabilities at temperature 1 (the fit's own): any temperature from them
                per.append((np.asarray(est.predict_log_proba(F), np.float64), keep))
            h.logp[i] = per
        helds[w] = h
    held = list(helds.values())
    table: list[dict[str, Any]] = []
    scored: list[tuple[float, int, float, float]] = []
    for i, cand in enumerate(cands):
        temp = _temperature(held, i, classes)
        for thr in THRESHOLDS:
            cfg = REFERENCE_POSTURE.model_copy(update={"min_confidence": thr})
            u = [utility(chain.summarise(h.logs, chain_scores(h, i, temp, cfg, classes)), len(h.logs))
                 for h in held]
            r = robust(u)
            table.append({"window": cand.window, "C": cand.c, "stance": cand.stance, "veto": cand.veto,
                          "hands": cand.hands, "temperature": temp,
                          "min_confidence": thr, "utility": {w: round(x, 4) for w, x in zip(helds, u, strict=True)},
                          "robust": round(r, 4)})
            scored.append((r, i, temp, thr))
    top = max(r for r, *_ in scored)
    # Within the tolerance of the best, the most regularised and the fastest: smaller C, shorter
    # window, the veto, a lower threshold (the order below), so noise among near-equal
    # candidates does not decide.
    _, i, temp, thr = min((x for x in scored if x[0] >= top - SELECTION_TOLERANCE),
                          key=lambda x: (cands[x[1]].c, cands[x[1]].window, cands[x[1]].veto is None, x[3], x[1]))
    posture_table = []
    pscored: list[tuple[float, int, PostureConfig]] = []  # robust utility, spurious takeoff/land, setting
    for cfg in POSTURE_GRID:
        cfg = cfg.model_copy(update={"min_confidence": thr})
        sums = [chain.summarise(h.logs, chain_scores(h, i, temp, cfg, classes)) for h in held]
        u = [utility(sm, len(h.logs)) for sm, h in zip(sums, held, strict=True)]
        r = robust(u)
        posture_table.append({"posture": cfg.model_dump(exclude={"min_confidence", "long_hold", "gap_s"}),
                              "robust": round(r, 4)})
        pscored.append((r, sum(int(sm["spurious_costly"]) for sm in sums), cfg))
    ptop = max(r for r, *_ in pscored)
    # Within the tolerance, the safest (fewest spurious takeoff/land), then the fastest: fewer
    # votes, a shorter takeoff/land hold, hold, window.
    best_p = min(((r, n, cfg) for r, n, cfg in pscored if r >= ptop - SELECTION_TOLERANCE),
                 key=lambda x: (x[1], x[2].k, x[2].long_hold_s, x[2].hold_s, x[2].n, x[2].k_exit))
    chosen = cands[i]
    return Choice(chosen.window, chosen.c, chosen.stance, temp, thr,
                  best_p[2].model_dump(exclude={"min_confidence"}),
                  {"wearers": list(helds), "candidates": table, "posture": posture_table,
                   "robust": round(best_p[0], 4)}, chosen.veto, chosen.hands)
