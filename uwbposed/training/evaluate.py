"""Leave-one-wearer-out evaluation: the paper's benchmark, noise and node ablations, latency.

Every figure is measured on wearers the model never saw: each fold trains on all wearers but
one and tests on that one. Tuning (KNN's k, SVM's C and gamma) happens inside the training
wearers only (see :mod:`uwbposed.training.models`).
"""

from __future__ import annotations

import itertools
import statistics
import sys
import tempfile
import time
import warnings
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from uwbposed.model import PostureModel
from uwbposed.training import models
from uwbposed.training.dataset import Dataset

NOISE_MODES = ("train", "test", "both")
NOISE_LEVELS_CM: tuple[int, ...] = (0, 5, 10, 20, 30)
NOISE_LEVELS_CM_QUICK: tuple[int, ...] = (0, 10, 30)
# The noise and ablation runs fit many models; they train on one block of frames in EXP_STRIDE
# (15 Hz frames of a held posture are near duplicates) with the hyperparameters the main run chose.
EXP_STRIDE = 3
EXP_STRIDE_QUICK = 6
EXP_BLOCK = 30  # frames (2 s at 15 Hz)
LATENCY_FRAMES = 300
LATENCY_FRAMES_QUICK = 100
N_JOBS = 2


@dataclass
class FoldResult:
    wearer: str
    accuracy: float
    balanced_accuracy: float
    n: int
    fit_s: float
    params: dict[str, Any] = field(default_factory=dict)
    y_true: list[int] = field(default_factory=list)
    y_pred: list[int] = field(default_factory=list)


def present_classes(ds: Dataset) -> Dataset:
    """The dataset with only the postures it has frames of (a model can only learn those)."""
    present = sorted(set(ds.y.tolist()))
    if present == list(range(len(ds.classes))):
        return ds
    remap = np.full(len(ds.classes), -1, np.int64)
    remap[present] = np.arange(len(present))
    classes = tuple(ds.classes[i] for i in present)
    return Dataset(ds.X, remap[ds.y], ds.t, ds.wearer, ds.segment, classes, ds.nodes, ds.rate_hz)


def add_noise(ds: Dataset, level_m: float, rng: np.random.Generator) -> Dataset:
    """The same frames with uniform noise in [-level, +level] metres on every distance."""
    if level_m <= 0:
        return ds
    noisy = ds.X + rng.uniform(-level_m, level_m, ds.X.shape).astype(np.float32)
    return Dataset(noisy, ds.y, ds.t, ds.wearer, ds.segment, ds.classes, ds.nodes, ds.rate_hz)


def block_stride(ds: Dataset, stride: int, block: int = EXP_BLOCK) -> Dataset:
    """One block of ``block`` consecutive frames in every ``stride`` blocks of each recording.

    Consecutive frames stay consecutive, so windowed feature pipelines still see runs of
    frames (the dropped blocks are gaps, where their windows restart).
    """
    if stride <= 1:
        return ds
    n = len(ds.X)
    idx = np.arange(n)
    new_run = np.ones(n, bool)
    new_run[1:] = np.diff(ds.segment) != 0
    pos = idx - np.maximum.accumulate(np.where(new_run, idx, 0))
    return ds.subset((pos // block) % stride == 0)


def fit_fold(
    name: str,
    ds: Dataset,
    wearer: str,
    opt: models.FitOptions,
    *,
    noise_m: float = 0.0,
    noise_mode: str = "train",
    stride: int = 1,
    noise_seed: Sequence[int] = (0,),
    keep_predictions: bool = True,
) -> tuple[FoldResult, models.Fitted, npt.NDArray[np.float32]]:
    """Train on every wearer but ``wearer``, test on ``wearer``. Also the fitted model and the
    held-out features (for ONNX checks)."""
    from sklearn.metrics import accuracy_score, balanced_accuracy_score

    rng = np.random.default_rng(list(noise_seed))
    test_mask = ds.wearer == wearer
    train, test = ds.subset(~test_mask), ds.subset(test_mask)
    if noise_mode in ("train", "both"):
        train = add_noise(train, noise_m, rng)
    if noise_mode in ("test", "both"):
        test = add_noise(test, noise_m, rng)
    # Blocks several windows long, so a windowed model keeps most of its training rows.
    train = block_stride(train, stride, max(EXP_BLOCK, 4 * models.window_of(name, len(ds.pairs))))
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # convergence chatter would garble the progress bar
        fitted = models.fit(name, train, opt)
    fit_s = time.perf_counter() - t0
    F, y = models.features(test, fitted.spec)
    pred = np.asarray(fitted.estimator.predict(F)).astype(np.int64) if len(F) else np.zeros(0, np.int64)
    res = FoldResult(
        wearer,
        float(accuracy_score(y, pred)) if len(y) else float("nan"),
        float(balanced_accuracy_score(y, pred)) if len(y) else float("nan"),
        len(y),
        round(fit_s, 3),
        fitted.params | ({"tuning": fitted.tuning} if fitted.tuning else {}),
        y.tolist() if keep_predictions else [],
        pred.tolist() if keep_predictions else [],
    )
    return res, fitted, F


def summarise(folds: Sequence[FoldResult], classes: Sequence[str]) -> dict[str, Any]:
    """Fold figures, their mean and worst, and pooled per-class figures and confusion matrix."""
    from sklearn.metrics import confusion_matrix, f1_score, recall_score

    y = np.concatenate([np.asarray(f.y_true, np.int64) for f in folds]) if folds else np.zeros(0, np.int64)
    p = np.concatenate([np.asarray(f.y_pred, np.int64) for f in folds]) if folds else np.zeros(0, np.int64)
    labels = list(range(len(classes)))
    accs = [f.accuracy for f in folds]
    out: dict[str, Any] = {
        "folds": [{k: v for k, v in asdict(f).items() if k not in ("y_true", "y_pred")} for f in folds],
        "fold_accuracy": {f.wearer: round(f.accuracy, 4) for f in folds},
        "mean_accuracy": round(float(np.mean(accs)), 4) if accs else None,
        "worst_accuracy": round(float(np.min(accs)), 4) if accs else None,
        "mean_balanced_accuracy": round(float(np.mean([f.balanced_accuracy for f in folds])), 4) if folds else None,
    }
    if len(y):
        f1 = f1_score(y, p, labels=labels, average=None, zero_division=0)
        rec = recall_score(y, p, labels=labels, average=None, zero_division=0)
        out["pooled_accuracy"] = round(float(np.mean(y == p)), 4)
        out["per_class"] = {
            c: {"f1": round(float(f1[i]), 4), "recall": round(float(rec[i]), 4)} for i, c in enumerate(classes)
        }
        out["confusion"] = confusion_matrix(y, p, labels=labels).tolist()
    return out


def common_params(folds: Sequence[FoldResult]) -> dict[str, Any]:
    """The hyperparameters most folds chose, ties to the earliest fold (noise and ablation runs)."""
    keyed = Counter(
        tuple(sorted((k, v) for k, v in f.params.items() if k != "tuning" and not isinstance(v, list | dict)))
        for f in folds
    )
    if not keyed:
        return {}
    return dict(keyed.most_common(1)[0][0])


# ---- latency ---------------------------------------------------------------------------------


def _percentiles(us: Sequence[float]) -> dict[str, float]:
    a = np.asarray(us)
    return {
        "median": round(float(np.median(a)), 2),
        "p90": round(float(np.percentile(a, 90)), 2),
        "p99": round(float(np.percentile(a, 99)), 2),
        "mean": round(float(np.mean(a)), 2),
    }


def measure_latency(fitted: models.Fitted, F: npt.NDArray[np.float32], ds: Dataset, n_frames: int) -> dict[str, Any]:
    """Per-frame latency in microseconds: scikit-learn predict of one row, onnxruntime run of one
    row, and the daemon's path (ModelStream.push: features + onnxruntime)."""
    from uwbposed.model import PostureModel
    from uwbposed.training import export
    from uwbposed.types import Frame

    rows = F[: max(1, n_frames)]
    sk: list[float] = []
    for i in range(len(rows)):
        x = rows[i : i + 1]
        t0 = time.perf_counter()
        fitted.estimator.predict(x)
        sk.append((time.perf_counter() - t0) * 1e6)
    onx = export.to_onnx(fitted.estimator, F.shape[1])
    agreement = export.agreement(fitted.estimator, onx, F)
    export.set_metadata(
        onx,
        export.contract_metadata(
            ds.classes, ds.nodes, fitted.spec, wearers=[], source="evaluate", estimator="latency probe"
        ),
    )
    with tempfile.TemporaryDirectory() as tmp:
        path = export.save(onx, Path(tmp) / "probe.onnx", force=True)
        model = PostureModel.load(path)
        ort: list[float] = []
        for i in range(len(rows)):
            x = rows[i : i + 1]
            t0 = time.perf_counter()
            model.predict_features(x)
            ort.append((time.perf_counter() - t0) * 1e6)
        stream = model.stream()
        period = 1.0 / ds.rate_hz
        frames = [Frame(i * period, ds.X[i]) for i in range(len(rows) + fitted.spec.window)]
        st: list[float] = []
        for i, fr in enumerate(frames):
            t0 = time.perf_counter()
            stream.push(fr)
            # once the window is full: a frame the model runs on (its stance watch may still
            # hold the prediction back, which costs the same)
            if i >= fitted.spec.window - 1:
                st.append((time.perf_counter() - t0) * 1e6)
    return {
        "frames": len(rows),
        "onnx_agreement": round(agreement, 5),
        "sklearn_us": _percentiles(sk),
        "onnx_us": _percentiles(ort),
        "stream_us": _percentiles(st),
        "samples_us": {"sklearn": [round(v, 1) for v in sk], "onnx": [round(v, 1) for v in ort]},
    }


# ---- the whole evaluation -------------------------------------------------------------------


CHAIN_SKIP = ("svm", "svm-paper")
"""Left out of the whole chain: an SVM's probabilities need Platt scaling, five fits more."""


@dataclass(frozen=True)
class EvalConfig:
    models: tuple[str, ...] = ("knn", "svm", "mlp", "ours")
    quick: bool = False
    paper_config: bool = False
    seed: int = 0
    noise: bool = True
    ablation: bool = True
    latency: bool = True
    n_jobs: int = N_JOBS
    chain: bool = True
    chain_orders: int = 3

    @property
    def chain_models(self) -> list[str]:
        return [m for m in self.main_models if m not in CHAIN_SKIP]

    @property
    def noise_levels_cm(self) -> tuple[int, ...]:
        return NOISE_LEVELS_CM_QUICK if self.quick else NOISE_LEVELS_CM

    @property
    def main_models(self) -> list[str]:
        """The models of the main table: ours and the tuned ones, then the paper's settings."""
        extra = [m for m in models.PAPER_MODELS if m not in self.models] if self.paper_config else []
        return [*self.models, *extra]

    @property
    def exp_stride(self) -> int:
        return EXP_STRIDE_QUICK if self.quick else EXP_STRIDE


def node_subsets(nodes: Sequence[int], size: int) -> list[tuple[int, ...]]:
    return [tuple(c) for c in itertools.combinations(sorted(nodes), size)]


def _run_tasks(tasks: list[tuple[Any, Callable[[], Any]]], n_jobs: int, bar: Any) -> Iterator[tuple[Any, Any]]:
    """Run (key, thunk) tasks, in parallel processes if n_jobs > 1, updating the bar per task."""
    if n_jobs <= 1 or len(tasks) <= 1:
        for key, fn in tasks:
            yield key, fn()
            bar.update(1)
        return
    from joblib import Parallel, delayed  # type: ignore[import-untyped]

    def call(key: Any, fn: Callable[[], Any]) -> tuple[Any, Any]:
        return key, fn()

    par = Parallel(n_jobs=n_jobs, return_as="generator_unordered")
    for key, value in par(delayed(call)(k, f) for k, f in tasks):
        bar.update(1)
        yield key, value


class _Fold:
    """A picklable thunk for one fold (joblib ships it to a worker process)."""

    def __init__(self, name: str, ds: Dataset, wearer: str, opt: models.FitOptions, **kw: Any) -> None:
        self.name, self.ds, self.wearer, self.opt, self.kw = name, ds, wearer, opt, kw

    def __call__(self) -> tuple[FoldResult, models.Fitted | None, npt.NDArray[np.float32] | None]:
        res, fitted, F = fit_fold(self.name, self.ds, self.wearer, self.opt, **self.kw)
        if self.kw.get("keep_predictions", True):
            return res, fitted, F
        return res, None, None


def evaluate(ds: Dataset, cfg: EvalConfig, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Every figure of the report, as one JSON-able dict."""
    from tqdm import tqdm

    for name in cfg.models:
        models.get(name)
    ds = present_classes(ds)
    wearers = ds.wearers
    if len(wearers) < 2:
        raise ValueError("leave-one-wearer-out needs recordings of at least two wearers")
    main_models = cfg.main_models
    exp_models = list(cfg.models)
    levels = list(cfg.noise_levels_cm)
    noise_cfgs = [("train", 0)] + [(mode, lv) for lv in levels if lv > 0 for mode in NOISE_MODES]
    sizes = [s for s in (5, 4, 3, 2) if s <= len(ds.nodes)]
    subsets = {s: node_subsets(ds.nodes, s) for s in sizes}
    # The full node set is the noise run's 0 cm point; the other subsets are extra fits.
    n_ablation = sum(len(v) for s, v in subsets.items() if s != len(ds.nodes))
    total = len(main_models) * len(wearers)
    if cfg.noise or cfg.ablation:
        total += (
            len(exp_models)
            * len(wearers)
            * ((len(noise_cfgs) if cfg.noise else 1) + (n_ablation if cfg.ablation else 0))
        )
    if cfg.latency:
        total += len(main_models)
    if cfg.chain:
        total += (len(cfg.chain_models) + 1) * len(wearers)
    bar = tqdm(total=total, desc="evaluate", unit="fit", file=sys.stderr, dynamic_ncols=True)
    started = time.time()
    results: dict[str, Any] = {
        "meta": {
            "frames": len(ds.X),
            "wearers": wearers,
            "frames_per_wearer": {w: int(np.sum(ds.wearer == w)) for w in wearers},
            "classes": list(ds.classes),
            "nodes": list(ds.nodes),
            "pairs": [list(p) for p in ds.pairs],
            "rate_hz": ds.rate_hz,
            "quick": cfg.quick,
            "paper_config": cfg.paper_config,
            "seed": cfg.seed,
            "models": {m: models.get(m).description for m in main_models},
            "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started)),
        }
    }

    # 1. Leave one wearer out, every model, all frames.
    opt = models.FitOptions(seed=cfg.seed, quick=cfg.quick)
    tasks: list[tuple[Any, Callable[[], Any]]] = [((m, w), _Fold(m, ds, w, opt)) for m in main_models for w in wearers]
    folds: dict[str, dict[str, FoldResult]] = {m: {} for m in main_models}
    last_fit: dict[str, tuple[models.Fitted, npt.NDArray[np.float32]]] = {}
    fits: dict[str, dict[str, models.Fitted]] = {m: {} for m in main_models}
    for (m, w), (res, fitted, F) in _run_tasks(tasks, cfg.n_jobs, bar):
        folds[m][w] = res
        fits[m][w] = fitted
        if w == wearers[-1]:
            last_fit[m] = (fitted, F)
        bar.set_postfix_str(f"{m} {w} {res.accuracy:.3f}")
    results["lowo"] = {
        m: {"description": models.get(m).description} | summarise([folds[m][w] for w in wearers], ds.classes)
        for m in main_models
    }
    params = {m: common_params(list(folds[m].values())) for m in exp_models}
    if log:
        log("lowo: " + ", ".join(f"{m} {results['lowo'][m]['mean_accuracy']}" for m in main_models))

    # 2 and 3. Noise and node-count ablations, with the main run's hyperparameters.
    if cfg.noise or cfg.ablation:
        stride = cfg.exp_stride
        tasks = []
        mode_idx = {m: i for i, m in enumerate(NOISE_MODES)}
        for m in exp_models:
            eopt = models.FitOptions(seed=cfg.seed, quick=cfg.quick, params=params[m] or None)
            for mode, lv in noise_cfgs if cfg.noise else [("train", 0)]:
                for wi, w in enumerate(wearers):
                    seed = (cfg.seed, lv, mode_idx[mode], wi)
                    tasks.append(
                        (
                            (m, "noise", mode, lv, w),
                            _Fold(
                                m,
                                ds,
                                w,
                                eopt,
                                noise_m=lv / 100.0,
                                noise_mode=mode,
                                stride=stride,
                                noise_seed=seed,
                                keep_predictions=False,
                            ),
                        )
                    )
            if cfg.ablation:
                for s in sizes:
                    if s == len(ds.nodes):
                        continue
                    for sub in subsets[s]:
                        sds = ds.select_nodes(sub)
                        for w in wearers:
                            tasks.append(
                                (
                                    (m, "ablation", sub, 0, w),
                                    _Fold(
                                        m,
                                        sds,
                                        w,
                                        eopt,
                                        stride=stride,
                                        keep_predictions=False,
                                    ),
                                )
                            )
        exp: dict[tuple[Any, ...], dict[str, float]] = {}
        fit_s: Counter[str] = Counter()
        for key, (res, _, _) in _run_tasks(tasks, cfg.n_jobs, bar):
            exp.setdefault(key[:4], {})[key[4]] = res.accuracy
            fit_s[key[0]] += res.fit_s
        results["experiment_setup"] = {
            "train_stride": stride,
            "params": params,
            "note": f"training on one block of consecutive frames in {stride} (blocks of {EXP_BLOCK} frames, "
            "4 feature windows for windowed models) with the main run's hyperparameters",
            "fit_s_total": {m: round(v, 1) for m, v in fit_s.items()},
        }
        full = tuple(ds.nodes)
        if cfg.noise:
            noise: dict[str, Any] = {"levels_cm": levels, "modes": list(NOISE_MODES), "results": {}}
            for m in exp_models:
                per_mode: dict[str, Any] = {}
                for mode in NOISE_MODES:
                    per_level: dict[str, Any] = {}
                    for lv in levels:
                        key = (m, "noise", "train" if lv == 0 else mode, lv)
                        accs = exp.get(key, {})
                        per_level[str(lv)] = {
                            "folds": {w: round(a, 4) for w, a in accs.items()},
                            "mean": round(statistics.fmean(accs.values()), 4) if accs else None,
                        }
                    per_mode[mode] = per_level
                noise["results"][m] = per_mode
            results["noise"] = noise
        if cfg.ablation:
            abl: dict[str, Any] = {}
            for m in exp_models:
                per_size: dict[str, Any] = {}
                for s in sizes:
                    subs: dict[str, Any] = {}
                    for sub in subsets[s]:
                        key = (m, "noise", "train", 0) if sub == full else (m, "ablation", sub, 0)
                        accs = exp.get(key, {})
                        subs[",".join(map(str, sub))] = {
                            "folds": {w: round(a, 4) for w, a in accs.items()},
                            "mean": round(statistics.fmean(accs.values()), 4) if accs else None,
                        }
                    means = [v["mean"] for v in subs.values() if v["mean"] is not None]
                    per_size[str(s)] = {
                        "mean": round(statistics.fmean(means), 4) if means else None,
                        "subsets": subs,
                    }
                abl[m] = per_size
            results["ablation"] = abl

    # 4. Latency per frame, on the last fold's model and its held-out frames.
    if cfg.latency:
        n_frames = LATENCY_FRAMES_QUICK if cfg.quick else LATENCY_FRAMES
        lat: dict[str, Any] = {}
        for m in main_models:
            fitted, F = last_fit[m]
            # skl2onnx's KNN graph takes milliseconds per frame: fewer frames keep this short.
            n = n_frames // 3 if m.startswith("knn") else n_frames
            lat[m] = measure_latency(fitted, F, ds, n)
            results["lowo"][m]["onnx_agreement"] = lat[m]["onnx_agreement"]
            bar.update(1)
        results["latency"] = lat
    # 5. The whole chain: each fold's model, exported, on its left-out wearer's logs.
    if cfg.chain:
        results["chain"] = chain_evaluation(ds, fits, cfg, bar)
    bar.close()
    results["meta"]["duration_s"] = round(time.time() - started, 1)
    return results


MISREAD_ROW = "ours, fixed, standby misread as takeoff"


def chain_evaluation(ds: Dataset, fits: dict[str, dict[str, models.Fitted]], cfg: EvalConfig,
                     bar: Any = None) -> dict[str, Any]:
    """Every chain model's fold on its left-out wearer's logs through the real Service (and
    offline, which must agree), with the default debouncer (``PostureConfig()``: the model's own
    threshold, 0.6 for a model without one). Ours twice: *fixed*, the fold refitted with the
    shipped choice (``ours.Choice()``) and the default debouncer; *nested*, the fold as it chose
    itself (window, C, stance, temperature, threshold) with its own debouncer. And each wearer
    enrolled (``uwbposed enroll``'s method on the first ``enroll_s`` of each recording), with the
    default debouncer and with the ours fold's nested one."""
    from uwbposed.posture import PostureConfig
    from uwbposed.training import chain, ours

    ccfg = chain.ChainConfig(orders=cfg.chain_orders, seed=cfg.seed)
    shortest = chain.shortest_recording_s(ds)
    if shortest < ccfg.skip_s + ccfg.seconds:
        seconds = shortest - ccfg.skip_s
        if seconds < chain.MIN_SECONDS:
            return {"skipped": f"recordings of {shortest:.1f} s: logs need {ccfg.skip_s + chain.MIN_SECONDS:g} s "
                    "of each"}
        ccfg = chain.ChainConfig(orders=cfg.chain_orders, seed=cfg.seed, seconds=seconds)
    wearers = ds.wearers
    names = [m for m in cfg.chain_models if m in fits]
    defaults = PostureConfig()
    out: dict[str, Any] = {
        "setup": {
            "orders": ccfg.orders, "repeats": ccfg.repeats, "seconds": ccfg.seconds, "skip_s": ccfg.skip_s,
            "enroll_s": ccfg.enroll_s, "settle_s": chain.SETTLE_S, "frame_settle_s": chain.FRAME_SETTLE_S,
            "robot": chain.ROBOT, "default_posture": defaults.model_dump(), "seed": ccfg.seed,
            "fixed_choice": ours.Choice().params(),
        },
        "models": {}, "enrolled": {}, "differing": {},
    }

    def note(name: str, w: str, run: chain.WearerRun) -> None:
        if run.frames_differing is not None:
            out["differing"].setdefault(name, {})[w] = {"frames": run.frames_differing,
                                                        "commands": run.commands_differing}

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        logs = {w: chain.logs(ds, w, orders=ccfg.orders, repeats=ccfg.repeats, seconds=ccfg.seconds,
                              skip_s=ccfg.skip_s, seed=ccfg.seed) for w in wearers}
        bases: dict[str, Any] = {}
        for m in names:
            variants: dict[str, Any] = {}
            for w in wearers:
                train = ds.subset(ds.wearer != w)
                fitted = fits[m][w]
                posture = fitted.params.get("posture") if isinstance(fitted.params, dict) else None
                if m == "ours":
                    fixed = models.fit("ours", train, models.FitOptions(seed=cfg.seed, params=ours.Choice().params()))
                    fmodel = export_model(fixed, train, folder / f"ours-fixed-{w}.onnx",
                                                f"ours, fixed choice (fold without {w})")
                    run = chain.run_logs(fmodel, logs[w], defaults, folder, ccfg.service)
                    note("ours, fixed", w, run)
                    variants.setdefault("ours, fixed", {"runs": {}, "min_confidence": {}})
                    variants["ours, fixed"]["runs"][w] = run.summary
                    variants["ours, fixed"]["min_confidence"][w] = fmodel.info.min_confidence
                    # A wearer none of the recordings has: this one's standby moved toward their
                    # takeoff until the fold reads half of it so (arming and its calibration).
                    share = chain.misread_share(fmodel, ds, w)
                    mlogs = chain.logs(chain.misread_standby(ds, w, chain.MISREAD_TOWARD, share), w,
                                       orders=ccfg.orders, repeats=ccfg.repeats, seconds=ccfg.seconds,
                                       skip_s=ccfg.skip_s, seed=ccfg.seed)
                    run = chain.run_logs(fmodel, mlogs, defaults, folder, ccfg.service)
                    note(MISREAD_ROW, w, run)
                    v = variants.setdefault(MISREAD_ROW, {"runs": {}, "min_confidence": {}, "share": {}})
                    v["runs"][w] = run.summary
                    v["min_confidence"][w] = fmodel.info.min_confidence
                    v["share"][w] = share
                    model = export_model(fitted, train, folder / f"{m}-{w}.onnx", f"{m} (fold without {w})")
                    nested = PostureConfig(**posture) if posture else defaults
                    run = chain.run_logs(model, logs[w], nested, folder, ccfg.service)
                    note("ours, nested", w, run)
                    v = variants.setdefault("ours, nested", {"runs": {}, "min_confidence": {}, "posture": {}})
                    v["runs"][w] = run.summary
                    v["min_confidence"][w] = model.info.min_confidence
                    v["posture"][w] = nested.model_dump()
                    bases[w] = (model, nested)
                else:
                    model = export_model(fitted, train, folder / f"{m}-{w}.onnx", f"{m} (fold without {w})")
                    run = chain.run_logs(model, logs[w], defaults, folder, ccfg.service)
                    note(m, w, run)
                    v = variants.setdefault(f"{m}, defaults", {"runs": {}, "min_confidence": {}})
                    v["runs"][w] = run.summary
                    v["min_confidence"][w] = model.info.min_confidence
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix_str(f"chain {m} {w} {run.summary['state_accuracy']:.3f}")
            out["models"].update(variants)
        for w in wearers:
            if w not in bases:
                continue
            base, nested_cfg = bases[w]
            enrolled = enrolled_model(base, ds, w, ccfg.enroll_s, folder / f"enrolled-{w}.onnx", cfg.seed)
            row: dict[str, Any] = {"min_confidence": enrolled.info.min_confidence}
            for name, pc in (("defaults", defaults), ("nested", nested_cfg)):
                run = chain.run_logs(enrolled, logs[w], pc, folder, ccfg.service)
                note(f"enrolled, {name}", w, run)
                row[name] = run.summary
            out["enrolled"][w] = row
            if bar is not None:
                bar.update(1)
    out["service_matches_offline"] = all(d["frames"] == 0 and d["commands"] == 0
                                         for per in out["differing"].values() for d in per.values())
    return out


def export_model(fitted: Any, train: Dataset, path: Path, estimator: str) -> PostureModel:
    """A fitted registry model (a fold's) as the ONNX file the daemon would load."""
    from uwbposed.features import FeaturePipeline
    from uwbposed.stance import body_floors
    from uwbposed.training import export

    onx = export.to_onnx(fitted.estimator, FeaturePipeline(fitted.spec).n_features)
    export.set_metadata(onx, export.contract_metadata(
        train.classes, train.nodes, fitted.spec, wearers=train.wearers, source="uwbposed evaluate (fold)",
        estimator=estimator, min_confidence=fitted.min_confidence, body_floor=body_floors(train.X)))
    return PostureModel.load(export.save(onx, path, force=True))


def enrolled_model(base: PostureModel, ds: Dataset, wearer: str, seconds: float, path: Path,
                   seed: int = 0) -> PostureModel:
    """``uwbposed enroll``'s model of the wearer from the first ``seconds`` of each of their
    recordings (adapt, export with the enrollment metadata, load the file)."""
    from uwbposed.training import enrollment, export

    enrol_mask, _ = enrollment.split_wearer(ds, wearer, seconds, seconds)
    enrol = ds.subset(enrol_mask)
    adapted = enrollment.adapt(base.info, enrol, seed, self_check=False)
    export.set_metadata(adapted.onnx, enrollment.enrollment_metadata(base.info, adapted.spec, wearer,
                                                                     adapted.figures, []))
    return PostureModel.load(export.save(adapted.onnx, path, force=True))
