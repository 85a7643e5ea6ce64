"""`uwbposed train`: fit on every given wearer, export ONNX, check it, write the model card."""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from uwbposed import outputs
from uwbposed.exits import DataError
from uwbposed.frames import DEFAULT_RATE_HZ
from uwbposed.stance import body_floors
from uwbposed.training import evaluate, export, models
from uwbposed.training.bags import iter_dataset_dir, read_uwblog_recording
from uwbposed.training.dataset import BODY_NODES, Dataset, frames_dataset

PAPER_REPO = "salmasalimii/UWB-based-posture-recognition"
MIN_AGREEMENT = 0.999
# Frames with this much uniform noise (m) are new to the final model: a held-out check of it.
CHECK_NOISE_M = 0.05


class TrainError(DataError):
    """Training could not produce a trustworthy model (message says why)."""


def load_data(
    path: str | Path, nodes: Sequence[int] | None = None, rate_hz: float = DEFAULT_RATE_HZ,
    fmt: str | None = None,
) -> tuple[Dataset, str]:
    """A dataset from a cached .npz, a folder of bags (<wearer>/<posture>/), or labelled .uwblog
    files (a file or a folder of them, read in ``fmt``: read_uwblog_recording). Also a one-line
    description of the source."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such file or folder")
    if p.suffix == ".npz":
        ds = Dataset.load(p)
        if nodes is not None and tuple(sorted(nodes)) != ds.nodes:
            missing = set(nodes) - set(ds.nodes)
            if missing:
                raise ValueError(f"{p}: has nodes {ds.nodes}, not {','.join(map(str, sorted(missing)))}")
            ds = ds.select_nodes(nodes)
        return ds, f"frames cache {p.name}"
    node_set = tuple(nodes) if nodes is not None else BODY_NODES
    if p.is_dir() and any(p.glob("*/*/metadata.yaml")):
        ds = frames_dataset(iter_dataset_dir(p), node_set, rate_hz)
        source = f"ROS 2 bags in {p.name}/"
        if p.name in ("uwb-posture", PAPER_REPO.split("/")[1]):  # its usual name, or a clone's
            source = f"uwb-posture dataset (GitHub {PAPER_REPO}), {len(ds.wearers)} wearers"
        return ds, source
    files = sorted(p.rglob("*.uwblog")) if p.is_dir() else [p]
    if not files:
        raise FileNotFoundError(f"{p}: no <wearer>/<posture>/ bags and no .uwblog files found")
    ds = frames_dataset([read_uwblog_recording(f, fmt=fmt) for f in files], node_set, rate_hz)
    return ds, f"{len(files)} labelled .uwblog recording(s) in {p.name}"


@dataclass
class TrainResult:
    path: Path
    card: dict[str, Any]
    lowo: dict[str, Any] = field(default_factory=dict)


def train(
    ds: Dataset,
    name: str,
    output: str | Path,
    *,
    source: str,
    seed: int = 0,
    lowo: bool = True,
    quick: bool = False,
    log: Callable[[str], None] = print,
    force: bool = False,
) -> TrainResult:
    """Fit ``name`` on all of ``ds``, export and verify the ONNX, write it with its model card
    (``force``: replace them; else OutputError, before any fit, if one is there)."""
    from uwbposed.training.report import card_paths

    for p in (Path(output), *card_paths(Path(output))):
        outputs.check(p, force)
    ds = evaluate.present_classes(ds)
    kind = models.get(name)
    if not kind.shippable:
        log(f"warning: {name} in ONNX keeps every training frame and takes milliseconds per frame")
    wearers = ds.wearers
    opt = models.FitOptions(seed=seed, quick=quick, probabilities=True, n_jobs=2)
    lowo_summary: dict[str, Any] = {}
    checks: dict[str, float] = {}
    if lowo and len(wearers) >= 2:
        folds = []
        for w in wearers:
            res, fitted, F = evaluate.fit_fold(name, ds, w, opt)
            folds.append(res)
            log(f"leave out {w}: accuracy {res.accuracy:.3f} (balanced {res.balanced_accuracy:.3f})")
        # The last fold's model, exported the same way, on frames of a wearer it never saw.
        onx_fold = export.to_onnx(fitted.estimator, F.shape[1])
        checks["held_out_wearer"] = export.agreement(fitted.estimator, onx_fold, F)
        s = evaluate.summarise(folds, ds.classes)
        lowo_summary = {
            "fold_accuracy": s["fold_accuracy"],
            "mean_accuracy": s["mean_accuracy"],
            "worst_accuracy": s["worst_accuracy"],
            "mean_balanced_accuracy": s["mean_balanced_accuracy"],
            "per_class": s.get("per_class", {}),
        }
        log(f"leave-one-wearer-out: mean {s['mean_accuracy']:.3f}, worst {s['worst_accuracy']:.3f}")
    t0 = time.perf_counter()
    final = models.fit(name, ds, opt)
    fit_s = time.perf_counter() - t0
    F_all, _ = models.features(ds, final.spec)
    onx = export.to_onnx(final.estimator, F_all.shape[1])
    rng = np.random.default_rng(seed)
    noisy = evaluate.add_noise(ds, CHECK_NOISE_M, rng)
    F_noisy, _ = models.features(noisy, final.spec)
    checks["training_frames"] = export.agreement(final.estimator, onx, F_all)
    checks["unseen_noisy_frames"] = export.agreement(final.estimator, onx, F_noisy)
    bad = {k: v for k, v in checks.items() if v < MIN_AGREEMENT}
    if bad:
        raise TrainError(
            "onnxruntime and scikit-learn disagree: "
            + ", ".join(f"{k} {v:.4%}" for k, v in bad.items())
            + f" (need {MIN_AGREEMENT:.1%}); model not written"
        )
    estimator_desc = f"{name}: {_describe(final.estimator)}"
    meta = export.contract_metadata(
        ds.classes,
        ds.nodes,
        final.spec,
        wearers=wearers,
        source=source,
        estimator=estimator_desc,
        lowo=lowo_summary,
        min_confidence=final.min_confidence,
        body_floor=body_floors(ds.X),
    )
    export.set_metadata(onx, meta)
    path = export.save(onx, output, force=force)
    latency = _latency(path, F_all)
    card = {
        "model": path.name,
        "estimator": estimator_desc,
        "params": {k: v for k, v in final.params.items()},
        "source": source,
        "paper": "Salimi et al., Benchmarking ML Approaches to UWB-Based Range-Only Posture "
        f"Recognition for Human Robot-Interaction (data: GitHub {PAPER_REPO})",
        "training_wearers": wearers,
        "frames": len(ds.X),
        "training_rows": len(F_all),
        "classes": list(ds.classes),
        "nodes": list(ds.nodes),
        "pairs": [list(p) for p in ds.pairs],
        "feature_spec": json.loads(final.spec.to_json()),
        "min_confidence": final.min_confidence,
        "lowo": lowo_summary,
        "onnx_agreement": {k: round(v, 5) for k, v in checks.items()},
        "latency_us": latency,
        "fit_s": round(fit_s, 2),
        "created": meta["uwbposed.created"],
        "host": f"{platform.machine()} {platform.python_implementation()} {platform.python_version()}",
        "size_bytes": path.stat().st_size,
    }
    from uwbposed.training.report import write_model_card

    write_model_card(path, card, force=force)
    log(
        f"wrote {path} ({card['size_bytes']} bytes) and its model card; onnx agreement "
        + ", ".join(f"{k} {v:.4%}" for k, v in checks.items())
    )
    return TrainResult(path, card, lowo_summary)


def _describe(estimator: Any) -> str:
    """Step names with their main hyperparameters, e.g. ``StandardScaler -> LogisticRegression(C=0.1)``."""
    from sklearn.pipeline import Pipeline

    from uwbposed.training.ours import STANCE_SCALE, StanceVeto

    if isinstance(estimator, StanceVeto):
        tests = []
        for g in estimator.gates:
            if g.name == "stance":
                tests.append(f"stance {g.threshold / STANCE_SCALE:.3g} m")
            elif g.name == "hands":
                tests.append(f"hands {g.threshold:.3g}")
            else:
                tests.append(f"{g.name} {g.threshold:.3g}")
        return f"{_describe(estimator.estimator)} -> gates({', '.join(tests)})"
    steps = [s for _, s in estimator.steps] if isinstance(estimator, Pipeline) else [estimator]
    keys = ("C", "gamma", "n_neighbors", "metric", "hidden_layer_sizes", "kernel")
    parts = []
    for step in steps:
        params = step.get_params(deep=False) if hasattr(step, "get_params") else {}
        shown = ", ".join(f"{k}={params[k]}" for k in keys if k in params)
        parts.append(f"{type(step).__name__}({shown})" if shown else type(step).__name__)
    return " -> ".join(parts)


def _latency(path: Path, F: np.ndarray[Any, np.dtype[np.float32]], n: int = 500) -> dict[str, float]:
    """onnxruntime time per single frame (the daemon's case), as the model file runs."""
    from uwbposed.model import PostureModel

    model = PostureModel.load(path)
    idx = np.linspace(0, len(F) - 1, min(n, len(F))).astype(int)
    us = []
    for i in idx:
        x = F[i : i + 1]
        t0 = time.perf_counter()
        model.predict_features(x)
        us.append((time.perf_counter() - t0) * 1e6)
    a = np.asarray(us)
    return {
        "frames": len(a),
        "median": round(float(np.median(a)), 1),
        "p99": round(float(np.percentile(a, 99)), 1),
    }
