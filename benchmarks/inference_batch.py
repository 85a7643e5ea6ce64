"""ModelStream.push_many per frame, against the floor of one onnxruntime call per chunk.

    .venv/bin/python benchmarks/inference_batch.py [--model models/default.onnx]

Shows where the per-frame time of batch classification goes (the feature stream's per-frame
window, the Prediction objects) for the model and feature owners; prints µs per frame (CPU).
"""

from __future__ import annotations

import argparse
import time
import timeit
from pathlib import Path

import numpy as np

from uwbposed.features import FeaturePipeline
from uwbposed.model import DEFAULT_MODEL, PostureModel
from uwbposed.types import Frame, Prediction


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    ap.add_argument("--chunk", type=int, default=128, help="frames per call (a replay chunk of 2048 lines)")
    args = ap.parse_args()
    model = PostureModel.load(args.model)
    rng = np.random.default_rng(0)
    n_pairs = len(model.info.pairs)
    frames = [Frame(i / 15.0, (1.0 + rng.random(n_pairs)).astype(np.float32)) for i in range(args.chunk)]
    sess = model._session
    inp, outs = sess.get_inputs()[0].name, [o.name for o in sess.get_outputs()][:2]
    classes = model.info.classes
    window = model.info.spec.window

    def push_many() -> object:
        return model.stream().push_many(frames)

    def features_only() -> object:
        fs = FeaturePipeline(model.info.spec).stream()
        return [fs.push(f.t, f.values) for f in frames]

    def floor() -> list[Prediction]:
        # What one chunk needs at least with window 1: one stack, one run, one pass over the rows.
        F = np.stack([f.values for f in frames])
        labels, probs = sess.run(outs, {inp: F})
        conf = probs[np.arange(len(F)), labels].tolist()
        return [Prediction(f.t, classes[k], c) for f, k, c in zip(frames, labels.tolist(), conf, strict=True)]

    if window == 1:
        got, want = push_many(), floor()
        assert [(p.t, p.label) for p in got if p] == [(p.t, p.label) for p in want]
    n = len(frames)
    floor_name = "floor: stack + 1 run + Predictions" if window == 1 else "model part only (1 run + Predictions)"
    for name, fn in [("ModelStream.push_many", push_many), ("  of which the feature stream", features_only),
                     (floor_name, floor)]:
        dt = min(timeit.repeat(fn, number=20, repeat=7, timer=time.process_time)) / 20
        print(f"{name:38s} {dt / n * 1e6:6.2f} µs/frame")


if __name__ == "__main__":
    main()
