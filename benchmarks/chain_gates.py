"""Whole-chain figures of ours with and without the hands veto, per wearer (docs/model-research.md).

    .venv/bin/python benchmarks/chain_gates.py [--data ../shared/datasets/uwb-posture]
        [--cache /tmp/ds_body.npz] [--no-hands] [--fixed [--temperature T] [--threshold P]
        [--long-hold S] [--n N] [--k K]]

Leave one wearer out. Nested (the default): per outer fold ``ours.select`` on the three training
wearers (inner logs, its whole grid), the fold refitted with that choice and the debouncer it
chose, then the left-out wearer's logs (``chain.logs``: 3 shuffled orders of 18 postures x 12 s)
through the offline chain (scikit-learn probabilities, ``Debouncer``, the runner's rule).
``--fixed``: every fold refitted with one given choice and the default debouncer, no selection.
Prints per wearer the posture-state accuracy, spurious takeoff/land (and what was held when they
were sent), segments never entered, median latencies and the most frequent wrong states.
Reads the dataset (never needed by the tests); about 2 min nested, 30 s fixed, on 2 cores.
"""

from __future__ import annotations

import argparse
import time
from collections import Counter
from pathlib import Path

import numpy as np

from uwbposed.posture import PostureConfig
from uwbposed.training import chain, ours
from uwbposed.training.bags import iter_dataset_dir
from uwbposed.training.dataset import Dataset, frames_dataset
from uwbposed.types import Prediction


def load(data: Path, cache: Path | None) -> Dataset:
    if cache is not None and cache.exists():
        return Dataset.load(cache)
    ds = frames_dataset(iter_dataset_dir(data))
    if cache is not None:
        ds.save(cache)
    return ds


def held(ds: Dataset, wearer: str) -> ours._Held:
    lg = chain.logs(ds, wearer)
    frames = [s.frames() for s in lg]
    return ours._Held(lg, frames, [np.array([f.values for f in fr], np.float32) for fr in frames],
                      [np.array([f.t for f in fr], np.float64) for fr in frames])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path("../shared/datasets/uwb-posture"))
    ap.add_argument("--cache", type=Path, default=None, help="an .npz of the frames, made on first use")
    ap.add_argument("--no-hands", action="store_true", help="without the hands veto")
    ap.add_argument("--fixed", action="store_true", help="one choice for every fold, no selection")
    ap.add_argument("--temperature", type=float, default=ours.OURS_TEMPERATURE)
    ap.add_argument("--threshold", type=float, default=ours.OURS_MIN_CONFIDENCE)
    ap.add_argument("--long-hold", type=float, default=PostureConfig().long_hold_s)
    ap.add_argument("--n", type=int, default=PostureConfig().n, help="--fixed: the debouncer's window")
    ap.add_argument("--k", type=int, default=PostureConfig().k, help="--fixed: the debouncer's votes to enter")
    a = ap.parse_args()
    if a.no_hands:
        ours.HANDS = (False,)
    ds = load(a.data, a.cache)
    classes = list(ds.classes)
    t0 = time.perf_counter()
    acc, spurious, missed = [], 0, 0
    for w in ds.wearers:
        train = ds.subset(ds.wearer != w)
        if a.fixed:
            choice = ours.Choice(temperature=a.temperature, min_confidence=a.threshold, hands=not a.no_hands)
            cfg = PostureConfig(n=a.n, k=a.k, long_hold_s=a.long_hold, min_confidence=a.threshold)
        else:
            choice = ours.select(train)
            cfg = PostureConfig(**choice.posture, min_confidence=choice.min_confidence)
        spec, est = ours._fit(train, choice, 0)
        h = held(ds, w)
        h.logp[0] = [(np.asarray(est.predict_log_proba(F), np.float64), keep)
                     for F, keep in (ours.log_features(spec, X, t) for X, t in zip(h.X, h.t, strict=True))]
        s = chain.summarise(h.logs, ours.chain_scores(h, 0, 1.0, cfg, classes))
        wrong: Counter[tuple[str, str | None]] = Counter()
        sent: Counter[tuple[str | None, str]] = Counter()
        for lg, fr, t, (logp, keep) in zip(h.logs, h.frames, h.t, h.logp[0], strict=True):
            preds: list[Prediction | None] = [None] * len(fr)
            lab = logp.argmax(axis=1)
            for i, j, lp in zip(keep.tolist(), lab.tolist(), logp.max(axis=1).tolist(), strict=True):
                preds[i] = Prediction(float(t[i]), classes[j], float(np.exp(lp)))
            states = chain.debounce(fr, preds, cfg)
            for st, truth, since in zip(states, lg.truth(t.tolist()), lg.since_change(t.tolist()), strict=True):
                if truth is not None and since >= chain.SETTLE_S and st != truth:
                    wrong[(truth, st)] += 1
            cmds = chain.changes(chain.runner_commands(float(lg.t[0]), t.tolist(), states))
            for (_, c), truth in zip(cmds, lg.truth([tc for tc, _ in cmds]), strict=True):
                if c in chain.COSTLY and truth != c:
                    sent[(truth, c)] += 1
        acc.append(s["state_accuracy"])
        spurious += s["spurious_costly"]
        missed += s["segments_missed"]
        gates = getattr(est, "gates", ())
        print(f"{w}: state {s['state_accuracy']:.3f}, spurious takeoff/land {s['spurious_costly']}"
              f" ({', '.join(f'{c} in {t} x{n}' for (t, c), n in sent.items()) or 'none'}),"
              f" segments never entered {s['segments_missed']}, median change -> state: moves"
              f" {s['move_latency_median_s']} s, takeoff/land {s['costly_latency_median_s']} s;"
              f" gates {[(g.name, round(g.threshold, 3)) for g in gates]}; C {choice.c}, window {choice.window},"
              f" T {choice.temperature}, threshold {choice.min_confidence}, debouncer n {cfg.n} k {cfg.k}"
              f" k_exit {cfg.k_exit} hold {cfg.hold_s} takeoff/land {cfg.long_hold_s}")
        print("   wrong states (truth -> state: settled frames): "
              + ", ".join(f"{t} -> {st}: {n}" for (t, st), n in wrong.most_common(5)))
    print(f"{'fixed' if a.fixed else 'nested'}, hands veto {'off' if a.no_hands else 'on'}: state "
          f"{' '.join(f'{x:.3f}' for x in acc)} (mean {np.mean(acc):.3f}, worst {min(acc):.3f}), spurious "
          f"takeoff/land {spurious}, segments never entered {missed} ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
