"""Our model in ONNX: agreement with scikit-learn on a held-out wearer, and per-frame latency.

    .venv/bin/python benchmarks/ours_onnx_latency.py [--cache /tmp/ds_body.npz] [--holdout person1]

Fits ``fit_ours`` on every wearer but one, converts it with skl2onnx, and runs onnxruntime on
one frame at a time with one thread and sequential execution, as the daemon does. Also times
``FeatureStream.push`` (the per-frame feature cost) and scikit-learn's ``predict`` for one frame.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import numpy.typing as npt

from uwbposed.features import FeaturePipeline
from uwbposed.training.dataset import Dataset
from uwbposed.training.ours import fit_ours

REPEATS = 5000
WARMUP = 200


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, default=Path("/tmp/ds_body.npz"))
    parser.add_argument("--holdout", default="person1")
    args = parser.parse_args()

    import onnxruntime as ort
    from skl2onnx import to_onnx

    ds = Dataset.load(args.cache)
    train, test = ds.subset(ds.wearer != args.holdout), ds.subset(ds.wearer == args.holdout)
    spec, est = fit_ours(train, 0)
    pipe = FeaturePipeline(spec)
    feats, keep = pipe.transform(test.X, test.t, test.segment)
    onx = to_onnx(
        est, feats[:1], options={id(est[-1]): {"zipmap": False}}, target_opset={"": 17, "ai.onnx.ml": 3}
    )
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    sess = ort.InferenceSession(onx.SerializeToString(), opts, providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name
    labels, probs = sess.run(None, {name: feats})
    sk_labels = est.predict(feats)
    print(f"held-out {args.holdout}: accuracy {(sk_labels == test.y[keep]).mean():.3f}, "
          f"onnx/sklearn label agreement {(labels == sk_labels).mean():.4f}, "
          f"max |prob diff| {np.abs(probs - est.predict_proba(feats)).max():.2e}, "
          f"model {len(onx.SerializeToString())} bytes")

    def timed(fn: Callable[[int], object], n: int) -> npt.NDArray[np.float64]:
        out = np.empty(n)
        for i in range(n):
            start = time.perf_counter()
            fn(i)
            out[i] = time.perf_counter() - start
        return out[WARMUP:] * 1e6

    rows = [feats[i % len(feats)][None] for i in range(REPEATS)]
    ort_us = timed(lambda i: sess.run(None, {name: rows[i]}), REPEATS)
    sk_us = timed(lambda i: est.predict(rows[i]), 2000)
    stream = pipe.stream()
    push_us = timed(lambda i: stream.push(float(test.t[i]), test.X[i]), len(test.X))
    for what, us in [("onnxruntime run, 1 frame", ort_us), ("sklearn predict, 1 frame", sk_us),
                     ("FeatureStream.push", push_us)]:
        print(f"{what:28s} median {np.median(us):7.1f} us  p99 {np.percentile(us, 99):7.1f} us")


if __name__ == "__main__":
    main()
