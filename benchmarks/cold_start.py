"""What one call costs after the process slept, as the daemon does between two lines.

    .venv/bin/python benchmarks/cold_start.py

The live path runs once per frame, with 66 ms of sleep in between; on a busy or virtual
machine the caches are cold by then. This times the same calls hot and after a gap: one
onnxruntime run of the default model, the live frame's features and the whole one-frame model
stream step (features + run + Prediction), one small numpy matmul, a short pure-Python loop.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from uwbposed.features import FeaturePipeline
from uwbposed.model import DEFAULT_MODEL, PostureModel
from uwbposed.types import Frame


def spin(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def timed(fn: Callable[[], object], gap_s: float, n: int = 40,
          before: Callable[[], object] | None = None) -> tuple[float, float]:
    out = []
    for _ in range(n):
        if gap_s:
            time.sleep(gap_s)
        if before is not None:
            before()
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    p50, p90 = np.percentile(np.array(out) * 1e6, [50, 90])
    return float(p50), float(p90)


def main() -> None:
    model = PostureModel.load(DEFAULT_MODEL)
    x = (1.0 + np.random.default_rng(0).random((1, model.n_features))).astype(np.float32)  # one feature row
    w = np.ones((x.shape[1], 64), np.float32)
    n_pairs = len(model.info.pairs)

    def python_loop() -> None:
        s = 0
        for i in range(200):
            s += i

    stream = model.stream()
    window = (1.0 + np.random.default_rng(1).random((model.info.spec.window, n_pairs))).astype(np.float32)
    pipeline = FeaturePipeline(model.info.spec)
    frames = [Frame(1000.0 + i / 15.0, window[i % len(window)]) for i in range(100_000)]
    stream.push_many(frames[: model.info.spec.window])  # a full window: every push classifies
    counter = iter(range(model.info.spec.window, len(frames)))

    calls: list[tuple[str, Callable[[], object]]] = [
        ("onnxruntime predict, 1 frame", lambda: model.predict_features(x)),
        ("features of 1 window", lambda: pipeline.features_one(window)),
        ("model stream, 1 frame", lambda: stream.push_many([frames[next(counter)]])),
        ("numpy (1,10)@(10,64)", lambda: x @ w),
        ("python loop of 200", python_loop),
    ]
    print(f"{'call':<30}" + "".join(f"{f'after {g * 1e3:g} ms':>22}" for g in (0, 0.001, 0.01, 0.066)))
    for name, fn in calls:
        cells = [timed(fn, g) for g in (0.0, 0.001, 0.01, 0.066)]
        print(f"{name:<30}" + "".join(f"{f'{a:.1f} / {b:.1f} µs':>22}" for a, b in cells))
    print("(p50 / p90; 'after 0 ms' is back to back)")
    # Does anything short of running the same code warm it? (Why the paced read spins but does
    # not warm up: docs/performance.md.)
    predict = calls[0][1]
    print("onnxruntime predict after 66 ms of sleep, then:")
    for name, before in (("nothing", None), ("1 ms of spinning", lambda: spin(0.001)),
                         ("3 ms of spinning", lambda: spin(0.003)), ("one call of it (a warm-up)", predict)):
        a, b = timed(predict, 0.066, before=before)
        print(f"  {name:<28}{f'{a:.1f} / {b:.1f} µs':>22}")


if __name__ == "__main__":
    main()
