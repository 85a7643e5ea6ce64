"""Test helpers: a tiny real model made from simulated data."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def train_tiny_model(path: Path, seed: int = 0) -> Path:
    """Train a small MLP on simulated frames of every posture and export it to ONNX with the
    metadata contract the daemon reads (classes, nodes, feature spec)."""
    import onnx
    from skl2onnx import to_onnx
    from sklearn.neural_network import MLPClassifier
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    from uwbposed.features import FeatureSpec
    from uwbposed.simulate import Segment, SimOptions, simulate
    from uwbposed.sources.tiers import TiersFormat
    from uwbposed.training.dataset import BODY_NODES, Recording, frames_dataset
    from uwbposed.types import POSTURES
    from uwbposed.uwblog import open_uwblog

    recs = []
    for i, posture in enumerate(POSTURES):
        for scale in (0.96, 1.04):
            log = path.parent / f"train-{posture}-{scale}.uwblog"
            simulate([Segment(posture, 5.0)], log, SimOptions(seed=seed * 100 + i, body_scale=scale, banner=False))
            fmt = TiersFormat()
            samples = [s for ln in open_uwblog(log).lines() if (s := fmt.parse(ln.t, ln.text)) is not None]
            recs.append(Recording("sim", posture, samples, str(log)))
            log.unlink()
    ds = frames_dataset(recs, BODY_NODES)
    est = make_pipeline(StandardScaler(), MLPClassifier((32,), max_iter=400, random_state=seed))
    est.fit(ds.X, ds.y)
    model = to_onnx(est, ds.X[:1].astype(np.float32), options={id(est.steps[-1][1]): {"zipmap": False}})
    meta = {
        "uwbposed.classes": json.dumps(list(ds.classes)),
        "uwbposed.nodes": json.dumps(list(ds.nodes)),
        "uwbposed.pairs": json.dumps([list(p) for p in ds.pairs]),
        "uwbposed.feature_spec": FeatureSpec(n_pairs=len(ds.pairs)).to_json(),
        "uwbposed.feature_version": "1",
        "uwbposed.source": "tests: simulated",
    }
    for k, v in meta.items():
        prop = model.metadata_props.add()
        prop.key, prop.value = k, v
    onnx.save(model, str(path))
    return path
