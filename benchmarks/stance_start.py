"""Whole-chain figures when the stream starts in another posture than standby (the stance watch).

    .venv/bin/python benchmarks/stance_start.py [--data ../shared/datasets/uwb-posture]
        [--cache /tmp/ds_body.npz] [--no-watch] [--start forward,backward,...]

Leave one wearer out, each fold refitted with the shipped choice (``ours.Choice()``) and exported
to ONNX as ``uwbposed evaluate`` does. The left-out wearer's logs are the evaluation's
(``chain.logs``: 3 shuffled orders of 18 postures x 12 s, standby first), with 12 s of the start
posture put before them: the daemon started while the wearer holds it, so the stance anchor is
taken there. Each log goes through the offline chain (the real ``ModelStream`` with its stance
watch, ``Debouncer``, the runner's rule), scored as the evaluation scores it: posture-state
accuracy from 1.5 s into each posture (the start segment included), spurious takeoff/land, wrong
postures entered (a robot moved the wrong way), segments never entered (of 57 per wearer).
``--no-watch`` runs the same models without the watch, as the daemon was before it. Reads the
dataset (never needed by the tests); about 1 min.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
from chain_gates import load  # this folder's (run as a script)

from uwbposed.posture import PostureConfig
from uwbposed.training import chain, models, ours
from uwbposed.training.evaluate import export_model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path("../shared/datasets/uwb-posture"))
    ap.add_argument("--cache", type=Path, default=None, help="an .npz of the frames, made on first use")
    ap.add_argument("--no-watch", action="store_true", help="the models without the stance watch")
    ap.add_argument("--start", default="standby,up,down,takeoff,land,left,right,forward,backward",
                    help="the postures to start in (standby: the evaluation's own logs)")
    a = ap.parse_args()
    ds = load(a.data, a.cache)
    classes = list(ds.classes)
    cfg = PostureConfig()
    with tempfile.TemporaryDirectory() as tmp:
        fold = {}
        for w in ds.wearers:
            train = ds.subset(ds.wearer != w)
            fitted = models.fit("ours", train, models.FitOptions(seed=0, params=ours.Choice().params()))
            fold[w] = export_model(fitted, train, Path(tmp) / f"ours-{w}.onnx", f"ours (fold without {w})")
        print(f"{'start':9} | state accuracy {' '.join(f'{w:>7}' for w in ds.wearers)} | mean / worst"
              " | spurious takeoff/land | wrong postures entered | segments never entered")
        for start in a.start.split(","):
            acc, spurious, wrong, missed = [], 0, 0, 0
            for w in ds.wearers:
                logs = chain.logs(ds, w)
                if start != "standby":
                    used: dict[str, int] = {}
                    logs = [chain.build_log(ds, w, [start, *chain.posture_orders(
                        classes, chain.REPEATS, np.random.default_rng((0, i)))], order=i, used=used)
                        for i in range(len(logs))]
                scores = []
                for lg in logs:
                    frames = lg.frames()
                    stream = fold[w].stream()
                    if a.no_watch:
                        stream.watch = None
                    scores.append(chain.score(lg, chain.offline(lg, fold[w], cfg, frames, stream.push_many(frames))))
                s = chain.summarise(logs, scores)
                acc.append(s["state_accuracy"])
                spurious += s["spurious_costly"]
                wrong += s["wrong_entries"]
                missed += s["segments_missed"]
            print(f"{start:9} | {' '.join(f'{x:7.3f}' for x in acc)} | {np.mean(acc):.3f} / {min(acc):.3f}"
                  f" | {spurious} | {wrong} | {missed}", flush=True)


if __name__ == "__main__":
    main()
