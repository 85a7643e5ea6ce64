"""Whole-chain figures of arming: a stream that starts in any posture, a wearer whose standby the
model misreads, and the operator's arming.

    .venv/bin/python benchmarks/stance_start.py [--data ../shared/datasets/uwb-posture]
        [--cache /tmp/ds_body.npz] [--no-arming] [--start forward,backward,...]
        [--misread takeoff:0.6] [--arm-at 1]

Leave one wearer out, each fold refitted with the shipped choice (``ours.Choice()``) and exported
to ONNX as ``uwbposed evaluate`` does. The left-out wearer's logs are the evaluation's
(``chain.logs``: 3 shuffled orders of 18 postures x 12 s, standby first), with 12 s of the start
posture put before them: the daemon started while the wearer holds it. Each log goes through the
offline chain (the real ``ModelStream`` with its arming, ``Debouncer``, the runner's rule), scored
as the evaluation scores it: posture-state accuracy from 1.5 s into each posture (the start
segment included), frame accuracy from 1 s in, the median time from a change of posture to the
state, spurious takeoff/land (and of them, those sent while the wearer stood in standby: a drone
launched or landed at rest), wrong postures entered (a robot moved the wrong way), segments
never entered (of 57 per wearer), and when the wearer was first armed (s from the first frame).

``--misread toward:fraction`` adds rows on a wearer the recordings do not have: the left-out
wearer's standby moved part of the way to their ``toward`` posture (``chain.misread_standby``),
as far as makes their fold's model read ``fraction`` of its frames as ``toward``; once started
in standby with automatic arming, once armed by the operator ``--arm-at`` s after the first
frame (automatic arming off). ``--no-arming`` runs the same models with no gate at all. Reads
the dataset (never needed by the tests); about 3 min.
"""

from __future__ import annotations

import argparse
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from chain_gates import load  # this folder's (run as a script)

from uwbposed.model import PostureModel
from uwbposed.posture import PostureConfig
from uwbposed.training import chain, models, ours
from uwbposed.training.dataset import Dataset
from uwbposed.training.evaluate import export_model
from uwbposed.types import Frame, Prediction


def run(model: PostureModel, frames: Sequence[Frame], no_arming: bool, arm_at: float | None
        ) -> tuple[list[Prediction | None], float | None]:
    """The stream's predictions, and when the wearer was first armed (s after the first frame)."""
    stream = model.stream(auto_arm=arm_at is None)
    if no_arming:
        stream.arming = None
    t0 = frames[0].t
    if arm_at is None:
        preds = stream.push_many(frames)
    else:
        k = next(i for i, f in enumerate(frames) if f.t >= t0 + arm_at)
        preds = stream.push_many(frames[:k])
        stream.arm()
        preds += stream.push_many(frames[k:])
    armed = None if stream.arming is None else next(
        (e.t - t0 for e in stream.arming.events if e.kind == "armed"), None)
    return preds, armed


def row(name: str, ds: Dataset, fold: dict[str, PostureModel], start: str, a: argparse.Namespace,
        arm_at: float | None = None) -> None:
    cfg = PostureConfig()
    acc, frame_acc, lat, armed_after = [], [], [], []
    spurious = wrong = missed = at_rest = 0
    for w in ds.wearers:
        logs = chain.logs(ds, w)
        if start != "standby":
            used: dict[str, int] = {}
            logs = [chain.build_log(ds, w, [start, *chain.posture_orders(
                list(ds.classes), chain.REPEATS, np.random.default_rng((0, i)))], order=i, used=used)
                for i in range(len(logs))]
        scores = []
        for lg in logs:
            frames = lg.frames()
            preds, armed = run(fold[w], frames, a.no_arming, arm_at)
            armed_after.append(np.inf if armed is None else armed)
            chained = chain.offline(lg, fold[w], cfg, frames, preds)
            scores.append(chain.score(lg, chained))
            truth = lg.truth([t for t, _ in chained.commands])
            at_rest += sum(c in chain.COSTLY and held == "standby"
                           for (_, c), held in zip(chained.commands, truth, strict=True))
        s = chain.summarise(logs, scores)
        acc.append(s["state_accuracy"])
        frame_acc.append(s["frame_accuracy"])
        lat.append(s["state_latency_median_s"] or np.nan)
        spurious += s["spurious_costly"]
        wrong += s["wrong_entries"]
        missed += s["segments_missed"]
    arm = "-" if a.no_arming else f"{np.median(armed_after):.1f} / {max(armed_after):.1f}"
    print(f"{name:24} | {' '.join(f'{x:.3f}' for x in acc)} | {np.mean(acc):.3f} / {min(acc):.3f}"
          f" | {np.mean(frame_acc):.3f} | {np.nanmedian(lat):.2f} | {spurious} ({at_rest}) | {wrong} | {missed}"
          f" | {arm}",
          flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path("../shared/datasets/uwb-posture"))
    ap.add_argument("--cache", type=Path, default=None, help="an .npz of the frames, made on first use")
    ap.add_argument("--no-arming", action="store_true", help="the models with no arming gate")
    ap.add_argument("--start", default="standby,up,down,takeoff,land,left,right,forward,backward",
                    help="the postures to start in (standby: the evaluation's own logs)")
    ap.add_argument("--misread", default="takeoff:0.5",
                    help="toward:fraction, a wearer whose standby reads as toward in that fraction of its "
                         "frames ('' for none)")
    ap.add_argument("--arm-at", type=float, default=1.0, help="the operator arms this many s after the start")
    a = ap.parse_args()
    ds = load(a.data, a.cache)
    with tempfile.TemporaryDirectory() as tmp:
        fold = {}
        for w in ds.wearers:
            train = ds.subset(ds.wearer != w)
            fitted = models.fit("ours", train, models.FitOptions(seed=0, params=ours.Choice().params()))
            fold[w] = export_model(fitted, train, Path(tmp) / f"ours-{w}.onnx", f"ours (fold without {w})")
        print(f"{'start':24} | state accuracy {' '.join(f'{w:>7}' for w in ds.wearers)} | mean / worst"
              " | frame accuracy | median change->state s | spurious takeoff/land (of them in standby)"
              " | wrong postures entered"
              " | segments never entered | armed after s (median / worst)")
        for start in a.start.split(","):
            row(start, ds, fold, start, a)
        if a.misread:
            toward, _, share = a.misread.partition(":")
            mis = ds  # each wearer's standby misread (each fold's model never saw the left-out one)
            for w in ds.wearers:
                share_w = chain.misread_share(fold[w], ds, w, toward, float(share or 0.5))
                mis = chain.misread_standby(mis, w, toward, share_w)
                print(f"# {w}: standby moved {share_w:.2f} of the way to {toward}", flush=True)
            row(f"misread standby ({a.misread})", mis, fold, "standby", a)
            if not a.no_arming:
                row(f"  ctl arm at {a.arm_at:g} s", mis, fold, "standby", a, arm_at=a.arm_at)


if __name__ == "__main__":
    main()
