"""Held-out wearers flying the stand-in Tello: takeoff and land once each, in their own segments,
and the debouncer sweep.

For each held-out wearer: a leave-one-wearer-out model (``uwbposed.training.train`` on the other
three wearers' frames), a .uwblog made of that wearer's own recordings (one recording per
posture, cut to ``--seconds`` and put one after the other in a scripted order, TIERS lines, by
``uwbposed.training.chain``'s log builder, the one ``uwbposed evaluate`` replays), and
a replay of it through the daemon's ``Service`` at ``--speed`` (1 = real time) to a
``StandInTello`` on 127.0.0.1. Then, offline on the same predictions (the runner sends a command
on the very frame the posture state changes, so this gives the same command times), a sweep of
debouncer settings: latency from a posture change to its command vs wrong commands.

With ``--enroll-seconds N`` each held-out wearer is also enrolled on top of that model, the way
``uwbposed enroll`` does it (``enroll_from_files``: labelled .uwblog recordings in, an exported
ONNX file out, loaded back with ``PostureModel.load``). The enrollment recordings are the first
N s of each of the wearer's posture recordings. The replay log then starts each recording at
least ``--enroll-gap`` s after that slice (``--skip`` must be >= N + gap), so no frame is in both.
The same log is replayed to the zero-shot and to the enrolled model; the tables compare them.

Replays run one after the other (one wearer, one variant at a time), so each has the machine
to itself.

    .venv/bin/python benchmarks/tello_replay.py --data ../shared/datasets/uwb-posture \
        --cache /tmp/ds_body.npz --out reports/tello_replay
    .venv/bin/python benchmarks/tello_replay.py --data ../shared/datasets/uwb-posture \
        --cache /tmp/ds_body.npz --out reports/tello_replay_enrolled --seconds 6 --enroll-seconds 3

Reads the dataset, so it is a benchmark, never a test. Prints tables; writes ``results.json``.
"""

from __future__ import annotations

import argparse
import asyncio
import bisect
import io
import itertools
import json
import statistics
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from uwbposed.config import parse_config
from uwbposed.devtools.simulate import truth_at
from uwbposed.devtools.standins import StandInTello, free_udp_port
from uwbposed.frames import DEFAULT_RATE_HZ, DEFAULT_STALE_S, FrameAssembler
from uwbposed.logs import setup_logging
from uwbposed.model import PostureModel
from uwbposed.posture import Debouncer, PostureConfig
from uwbposed.service import Service
from uwbposed.sources.tiers import TiersFormat
from uwbposed.training import chain
from uwbposed.training.bags import read_bag
from uwbposed.training.dataset import Dataset, normalise_label
from uwbposed.types import Prediction
from uwbposed.uwblog import UwblogWriter, open_uwblog

SCRIPT = ("standby", "takeoff", "standby", "up", "down", "left", "right", "forward", "backward", "standby",
          "land", "standby")
SETTLE_S = 1.5  # accuracy is counted from 1.5 s into each posture
TELLO_SPEED = 40
COMMAND_OF = {  # the Tello's default mapping, as SDK text
    "takeoff": "takeoff", "land": "land", "up": f"rc 0 0 {TELLO_SPEED} 0", "down": f"rc 0 0 -{TELLO_SPEED} 0",
    "left": f"rc -{TELLO_SPEED} 0 0 0", "right": f"rc {TELLO_SPEED} 0 0 0", "forward": f"rc 0 {TELLO_SPEED} 0 0",
    "backward": f"rc 0 -{TELLO_SPEED} 0 0",
}


# -- the log -------------------------------------------------------------------------------
def build_log(cache: Path, wearer: str, path: Path, seconds: float, skip_s: float) -> list[dict[str, Any]]:
    """The wearer's recordings in SCRIPT order as one .uwblog, by the log builder that
    ``uwbposed evaluate`` replays (``uwbposed.training.chain``: each stretch the recording's own
    frames, as the listener's lines with non-range lines mixed in); return the truth segments."""
    lg = chain.build_log(load_cache(cache), wearer, SCRIPT, seconds=seconds, skip_s=skip_s)
    lg.write(path)
    return [{"posture": g.posture, "start": g.start, "end": g.end} for g in lg.segments]


def load_cache(cache: Path, data: Path | None = None) -> Dataset:
    """The body frames of the dataset (made from the bags and saved at ``cache`` if not there)."""
    if not cache.is_file():
        if data is None:
            raise SystemExit(f"{cache}: no frames cache; give --data to make it")
        from uwbposed.training.bags import iter_dataset_dir
        from uwbposed.training.dataset import frames_dataset

        frames_dataset(iter_dataset_dir(data)).save(cache)
    return Dataset.load(cache)


def write_enrollment(data: Path, wearer: str, folder: Path, seconds: float) -> list[Path]:
    """The first ``seconds`` of each of the wearer's recordings as labelled .uwblog files, as
    ``uwbposed record --label`` writes them (the input of ``uwbposed enroll``)."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for f in sorted((data / wearer).iterdir()):
        if not (f / "metadata.yaml").is_file():
            continue
        posture = normalise_label(f.name)
        rec = read_bag(f)
        path = folder / f"{posture}.uwblog"
        header = {"label": posture, "wearer": wearer, "start": f"{rec[0].t:.6f}",
                  "made": f"benchmarks/tello_replay.py: first {seconds:g} s of {wearer}/{f.name}"}
        with UwblogWriter(path, header) as w:
            for s in rec:
                if s.t < rec[0].t + seconds:
                    w.write(s.t, f"{s.b};{s.a};{s.metres:.2f};{s.metres:.2f};0.00;0.00")
        paths.append(path)
    return paths


def enrolled_model(base: Path, recordings: list[Path], wearer: str, path: Path) -> Path:
    """Exactly ``uwbposed enroll --base BASE --output PATH --wearer WEARER RECORDING...``."""
    from uwbposed.commands.enroll import enroll_from_files

    out = io.StringIO()
    rc = enroll_from_files(base, recordings, path, wearer, out)
    for line in out.getvalue().splitlines():
        print(f"  [{wearer}] enroll: {line}", file=sys.stderr)
    if rc != 0:
        raise SystemExit(f"enrolling {wearer} failed (exit {rc})")
    return path


# -- the model -----------------------------------------------------------------------------
def lowo_model(cache: Path, wearer: str, path: Path, kind: str, reuse: bool) -> Path:
    if reuse and path.is_file():
        return path
    from uwbposed.training.train import train

    ds = Dataset.load(cache)
    rest = ds.subset(ds.wearer != wearer)
    train(rest, kind, path, source=f"uwb-posture minus {wearer} (benchmarks/tello_replay.py)", lowo=False,
          log=lambda msg: print(f"  [{wearer}] {msg}", file=sys.stderr))
    return path


def predictions(log: Path, model: PostureModel) -> list[tuple[float, Prediction | None]]:
    """Every frame's prediction, made as the daemon makes it."""
    fmt = TiersFormat()
    asm = FrameAssembler(model.info.nodes, DEFAULT_RATE_HZ, DEFAULT_STALE_S)
    frames = []
    for line in open_uwblog(log).lines():
        s = fmt.parse(line.t, line.text)
        if s is not None:
            frames.extend(asm.push(s))
    preds = model.stream().push_many(frames)
    return [(f.t, p) for f, p in zip(frames, preds, strict=True)]


# -- scoring -------------------------------------------------------------------------------
@dataclass
class Score:
    accuracy: float  # posture state == truth, from SETTLE_S into each segment
    latencies: dict[int, float]  # segment index -> time from its start to entering its posture
    missed: list[int]  # segments whose posture was never entered within them
    wrong: int  # postures entered that the wearer was not showing (each is a command)
    wrong_costly: int  # ... of them takeoff or land
    costly_ok: bool  # takeoff and land entered exactly once each, in their segments


def score(times: Sequence[float], states: Sequence[str | None], truth: list[dict[str, Any]]) -> Score:
    settled = right = 0
    for t, s in zip(times, states, strict=True):
        want = truth_at(truth, t)
        seg = next((g for g in truth if g["start"] <= t < g["end"]), None)
        if want is not None and seg is not None and t >= seg["start"] + SETTLE_S:
            settled += 1
            right += s == want
    entries = [(t, s) for i, (t, s) in enumerate(zip(times, states, strict=True))
               if s is not None and (i == 0 or states[i - 1] != s)]
    latencies: dict[int, float] = {}
    missed: list[int] = []
    for i, seg in enumerate(truth):
        hit = [t for t, s in entries if s == seg["posture"] and seg["start"] <= t < seg["end"]]
        if hit:
            latencies[i] = hit[0] - seg["start"]
        elif not (i > 0 and truth[i - 1]["posture"] == seg["posture"]):
            missed.append(i)
    wrong = [(t, s) for t, s in entries if s != truth_at(truth, t)]
    costly = {p: [t for t, s in entries if s == p] for p in ("takeoff", "land")}
    costly_ok = all(
        len(ts) == 1 and any(g["posture"] == p and g["start"] <= ts[0] < g["end"] for g in truth)
        for p, ts in costly.items()
    )
    return Score(right / settled if settled else float("nan"), latencies, missed, len(wrong),
                 sum(s in ("takeoff", "land") for _, s in wrong), costly_ok)


def debounce(preds: list[tuple[float, Prediction | None]], cfg: PostureConfig) -> list[str | None]:
    d = Debouncer(cfg)
    return [d.push(t, p).state for t, p in preds]


def pct(xs: Sequence[float], q: float) -> float:
    return float(np.percentile(xs, q)) if xs else float("nan")


# -- the real-speed replay to the stand-in -------------------------------------------------
async def fly(log: Path, model_path: Path, truth: list[dict[str, Any]], speed: float,
              posture: PostureConfig) -> dict[str, Any]:
    state_port = free_udp_port()
    async with StandInTello(state_port=state_port, battery=76) as drone:
        cfg = parse_config({
            "source": {"replay": str(log)}, "posture": posture.model_dump(),
            "robots": [{"name": "tello", "type": "tello", "local_port": 0, "host": drone.host, "port": drone.port,
                        "state_port": state_port, "speed": TELLO_SPEED}],
        })
        out = io.StringIO()
        svc = Service(cfg, jsonl=out, model=PostureModel.load(model_path), speed=speed)
        frame_wall: dict[float, float] = {}

        def note_wall(f: Any, p: Any, s: Any) -> None:
            frame_wall.setdefault(round(f.t, 6), time.monotonic())

        svc.pipeline.listeners.append(note_wall)
        t0 = time.monotonic()
        await svc.run()
        wall_s = time.monotonic() - t0
        status = svc.status()["robots"]["tello"]
        received = list(drone.received)
    rows = [json.loads(x) for x in out.getvalue().splitlines()]
    frames = [r for r in rows if "posture" in r]
    sent = [r for r in rows if r.get("robot") == "tello"]
    assert [r["command"] for r in sent] == [r.text for r in received], "jsonl and stand-in disagree"
    sc = score([r["t"] for r in frames], [r["posture"] for r in frames], truth)
    # Log time -> wall time of the replay: the least-delayed frame gives the offset.
    offset = min(w - t for t, w in frame_wall.items())
    frame_times = sorted(frame_wall)

    def wall_of_frame(t: float) -> float:
        # The frame at (or just before) a command's log time: the one whose posture it acted on.
        i = max(0, bisect.bisect_right(frame_times, round(t, 6)) - 1)
        return frame_wall[frame_times[i]]

    per_segment = []
    for i, seg in enumerate(truth):
        want = COMMAND_OF.get(seg["posture"])
        if want is None:
            continue
        j = next((k for k, r in enumerate(sent) if r["command"] == want and r["t"] >= seg["start"]), None)
        if j is None or sent[j]["t"] >= seg["end"]:
            per_segment.append({"segment": i, "posture": seg["posture"], "command": want, "missed": True})
            continue
        arrival = received[j].t
        per_segment.append({
            "segment": i, "posture": seg["posture"], "command": want, "missed": False,
            "latency_s": round(sent[j]["t"] - seg["start"], 4),  # log time: debouncing
            "delivery_ms": round((arrival - wall_of_frame(sent[j]["t"])) * 1e3, 3),  # frame -> datagram
            "end_to_end_s": round(arrival - (seg["start"] + offset), 4),  # wall: change -> datagram at drone
        })
    gaps = [b - a for a, b in itertools.pairwise([r["t"] for r in sent])]
    texts = [r.text for r in received]
    take = [r["t"] for r in sent if r["command"] == "takeoff"]
    land = [r["t"] for r in sent if r["command"] == "land"]

    def seg_of(t: float) -> str | None:
        return truth_at(truth, t)

    frame_t = [r["t"] for r in frames]

    def cause(t: float, command: str) -> str:
        # Sent because the posture state was takeoff/land, or by the runner's fail-safe
        # (stall_action after a stall or a long unsure spell).
        i = bisect.bisect_right(frame_t, t) - 1
        return "posture" if i >= 0 and frames[i]["posture"] == command else "fail-safe"

    return {
        "wall_s": round(wall_s, 1),
        "takeoff_sent": texts.count("takeoff"), "land_sent": texts.count("land"),
        "takeoff_segment": [seg_of(t) for t in take], "land_segment": [seg_of(t) for t in land],
        "takeoff_cause": [cause(t, "takeoff") for t in take], "land_cause": [cause(t, "land") for t in land],
        "accuracy_settled": round(sc.accuracy, 4), "wrong_postures_entered": sc.wrong,
        "wrong_costly": sc.wrong_costly,
        "max_gap_s": round(max(gaps), 3) if gaps else None, "datagrams": len(texts),
        "rc_in_range": all(all(-100 <= int(v) <= 100 for v in x.split()[1:]) for x in texts if x.startswith("rc")),
        "errors": status["errors"], "battery": status.get("battery"), "state_packets": status.get("state_packets"),
        "segments": per_segment, "jsonl_postures": [r["posture"] for r in frames],
    }


# -- the sweep -----------------------------------------------------------------------------
def sweep_configs() -> list[PostureConfig]:
    out = []
    for n, kf, hold, long_hold, conf in itertools.product(
        (4, 8, 12, 16), (0.5, 0.75, 0.9), (0.0, 0.2, 0.4), (0.5, 1.0, 1.5), (0.4, 0.5, 0.6, 0.8)
    ):
        k = max(1, round(n * kf))
        out.append(PostureConfig(n=n, k=k, k_exit=max(1, round(k / 2)), hold_s=hold, long_hold_s=long_hold,
                                 min_confidence=conf))
    return out


def label(cfg: PostureConfig) -> str:
    return (f"n={cfg.n:<2} k={cfg.k:<2} k_exit={cfg.k_exit:<2} hold={cfg.hold_s:<3} long={cfg.long_hold_s:<3} "
            f"conf={cfg.min_confidence}")


def summarise(per_wearer: dict[str, Score], truth: list[dict[str, Any]]) -> dict[str, Any]:
    lat = [v for s in per_wearer.values() for i, v in s.latencies.items() if truth[i]["posture"] != "standby"]
    costly_lat = [v for s in per_wearer.values() for i, v in s.latencies.items()
                  if truth[i]["posture"] in ("takeoff", "land")]
    return {
        "latency_median_s": round(statistics.median(lat), 3) if lat else None,
        "latency_p95_s": round(pct(lat, 95), 3),
        "costly_latency_median_s": round(statistics.median(costly_lat), 3) if costly_lat else None,
        "missed": sum(len(s.missed) for s in per_wearer.values()),
        "wrong": sum(s.wrong for s in per_wearer.values()),
        "wrong_costly": sum(s.wrong_costly for s in per_wearer.values()),
        "costly_ok": sum(s.costly_ok for s in per_wearer.values()),
        "accuracy": {w: round(s.accuracy, 3) for w, s in per_wearer.items()},
        "accuracy_mean": round(float(np.mean([s.accuracy for s in per_wearer.values()])), 3),
    }


@dataclass
class Prepared:
    wearers: list[str]
    logs: dict[str, Path]
    truths: dict[str, list[dict[str, Any]]]
    variants: dict[str, dict[str, Path]]  # "zero-shot" / "enrolled N s" -> wearer -> model file


def prepare(args: argparse.Namespace) -> Prepared:
    """Logs, leave-one-wearer-out models (cached in --out) and, with --enroll-seconds, the
    wearers' enrolled models."""
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    wearers = args.wearers or sorted(p.name for p in args.data.iterdir() if p.is_dir())
    load_cache(args.cache, args.data)
    p = Prepared(wearers, {}, {}, {"zero-shot": {}})
    enrolled = f"enrolled {args.enroll_seconds:g} s" if args.enroll_seconds else None
    if enrolled:
        p.variants[enrolled] = {}
    for w in wearers:
        p.logs[w] = out / f"{w}.uwblog"
        p.truths[w] = build_log(args.cache, w, p.logs[w], args.seconds, args.skip)
        base = lowo_model(args.cache, w, out / f"lowo-{args.model}-{w}.onnx", args.model, args.reuse_models)
        p.variants["zero-shot"][w] = base
        if enrolled:
            recs = write_enrollment(args.data, w, out / f"enroll-{w}", args.enroll_seconds)
            p.variants[enrolled][w] = enrolled_model(
                base, recs, w, out / f"enrolled-{args.model}-{w}-{args.enroll_seconds:g}s.onnx")
    return p


def flight_row(f: dict[str, Any]) -> dict[str, Any]:
    """One wearer's replay: takeoffs and lands in and out of their segments, accuracy, latency."""
    segs = [s for s in f["segments"] if not s["missed"]]
    lat = [s["latency_s"] for s in segs]
    e2e = [s["end_to_end_s"] for s in segs]
    dl = [s["delivery_ms"] for s in segs]
    right = (f["takeoff_segment"] == ["takeoff"] and f["land_segment"] == ["land"]
             and f["takeoff_cause"] == ["posture"] and f["land_cause"] == ["posture"])
    return {
        "right": right, "takeoff_sent": f["takeoff_sent"], "land_sent": f["land_sent"],
        "fail_safe": f["takeoff_cause"].count("fail-safe") + f["land_cause"].count("fail-safe"),
        "accuracy": f["accuracy_settled"], "wrong": f["wrong_postures_entered"],
        "wrong_costly": f["wrong_costly"],
        "latency_median_s": statistics.median(lat) if lat else float("nan"), "latency_p95_s": pct(lat, 95),
        "end_to_end_median_s": statistics.median(e2e) if e2e else float("nan"), "end_to_end_p95_s": pct(e2e, 95),
        "delivery_median_ms": statistics.median(dl) if dl else float("nan"),
        "missed": len(f["segments"]) - len(segs), "max_gap_s": f["max_gap_s"],
    }


def report_variant(name: str, wearers: list[str], flights: dict[str, dict[str, Any]],
                   preds: dict[str, list[tuple[float, Prediction | None]]],
                   truths: dict[str, list[dict[str, Any]]], default: PostureConfig, speed: float) -> dict[str, Any]:
    """Print the replay table and the offline sweep of one variant; return its results."""
    results: dict[str, Any] = {"wearers": {}}
    truth = truths[wearers[0]]
    print(f"\n== {name}: replay at speed {speed:g} to the stand-in Tello, debouncer {label(default)}")
    print("(a takeoff/land marked * was sent by the fail-safe's stall_action, not by the posture)")
    print(f"{'wearer':8} {'takeoff':>7} {'land':>5} {'at right segment':>17} {'accuracy':>9} {'wrong':>6} "
          f"{'max gap':>8} {'latency med/p95 (s)':>20} {'e2e med (s)':>11} {'delivery med (ms)':>17}")
    for w in wearers:
        f = flights[w]
        offline = debounce(preds[w], default)
        f["offline_matches_service"] = offline == f.pop("jsonl_postures")
        r = flight_row(f)
        print(f"{w:8} {f['takeoff_sent']:>7} {f['land_sent']:>4}{'*' * r['fail_safe'] or ' ':1} {r['right']!s:>17} "
              f"{r['accuracy']:>9.3f} {r['wrong']:>6} {f['max_gap_s']:>8} "
              f"{r['latency_median_s']:>9.3f} / {r['latency_p95_s']:<8.3f} "
              f"{r['end_to_end_median_s']:>11.3f} {r['delivery_median_ms']:>17.3f}")
        results["wearers"][w] = f | {"row": r}
    segs = [s for w in wearers for s in flights[w]["segments"] if not s["missed"]]
    all_lat = [s["latency_s"] for s in segs]
    all_e2e = [s["end_to_end_s"] for s in segs]
    all_dl = [s["delivery_ms"] for s in segs]
    n_segments = sum(len(flights[w]["segments"]) for w in wearers)
    results["flight_summary"] = {
        "latency_median_s": statistics.median(all_lat) if all_lat else None, "latency_p95_s": pct(all_lat, 95),
        "end_to_end_median_s": statistics.median(all_e2e) if all_e2e else None,
        "end_to_end_p95_s": pct(all_e2e, 95),
        "delivery_median_ms": statistics.median(all_dl) if all_dl else None, "delivery_p95_ms": pct(all_dl, 95),
        "missed_segments": n_segments - len(segs), "segments": n_segments,
    }
    fs = results["flight_summary"]
    print(f"all: posture change -> command (log time) median {fs['latency_median_s']} s, p95 "
          f"{fs['latency_p95_s']:.3f} s; end to end at the drone median {fs['end_to_end_median_s']} s, "
          f"p95 {fs['end_to_end_p95_s']:.3f} s; frame -> datagram median {fs['delivery_median_ms']} ms, "
          f"p95 {fs['delivery_p95_ms']:.2f} ms; {fs['missed_segments']} of {n_segments} move segments got no command")

    # The sweep, offline on the same predictions.
    rows = []
    for cfg in sweep_configs():
        per = {w: score([t for t, _ in preds[w]], debounce(preds[w], cfg), truths[w]) for w in wearers}
        rows.append((cfg, summarise(per, truth)))
    results["sweep"] = [{"config": c.model_dump(), **s} for c, s in rows]
    base = summarise({w: score([t for t, _ in preds[w]], debounce(preds[w], default), truths[w])
                      for w in wearers}, truth)
    results["default_offline"] = base

    def show(title: str, items: list[tuple[PostureConfig, dict[str, Any]]]) -> None:
        print(f"\n== {name}: {title}")
        print(f"{'config':52} {'lat med':>7} {'lat p95':>7} {'to/land':>7} {'missed':>6} {'wrong':>5} "
              f"{'wrong to/land':>13} {'exact once':>10} {'accuracy mean':>13}  per wearer")
        for c, s in items:
            print(f"{label(c):52} {s['latency_median_s']!s:>7} {s['latency_p95_s']:>7} "
                  f"{s['costly_latency_median_s']!s:>7} {s['missed']:>6} {s['wrong']:>5} {s['wrong_costly']:>13} "
                  f"{s['costly_ok']:>6}/{len(wearers)} {s['accuracy_mean']:>13}  "
                  + " ".join(f"{v:.3f}" for v in s["accuracy"].values()))

    show("the replay's debouncer", [(default, base)])
    one_at_a_time = []
    for field, values in (("n", (4, 12, 16)), ("hold_s", (0.0, 0.4)), ("long_hold_s", (0.5, 1.5)),
                          ("min_confidence", (0.4, 0.5, 0.8))):
        for v in values:
            upd: dict[str, Any] = {field: v}
            if field == "n":
                upd |= {"k": max(1, round(v * 0.75)), "k_exit": max(1, round(v * 0.75 / 2))}
            c = default.model_copy(update=upd)
            per = {w: score([t for t, _ in preds[w]], debounce(preds[w], c), truths[w]) for w in wearers}
            one_at_a_time.append((c, summarise(per, truth)))
    show("one setting at a time from the replay's", one_at_a_time)
    results["one_at_a_time"] = [{"config": c.model_dump(), **s} for c, s in one_at_a_time]
    safe = [(c, s) for c, s in rows if s["wrong_costly"] == 0 and s["costly_ok"] == len(wearers)]
    safe.sort(key=lambda cs: (cs[1]["wrong"] + cs[1]["missed"], cs[1]["latency_median_s"] or 99))
    show("sweep: no wrong takeoff/land, takeoff+land exactly once for every wearer; fewest wrong+missed first",
         safe[:12])
    pareto: list[tuple[PostureConfig, dict[str, Any]]] = []
    for c, s in sorted(rows, key=lambda cs: cs[1]["latency_median_s"] or 99):
        if s["missed"] > base["missed"] + 2:
            continue
        if not pareto or s["wrong"] < pareto[-1][1]["wrong"]:
            pareto.append((c, s))
    show("sweep: latency vs wrong commands (Pareto front; missed segments at most default + 2)", pareto)
    return results


def comparison_markdown(variants: dict[str, dict[str, Any]], wearers: list[str]) -> str:
    """The per-wearer table of every variant."""
    lines = ["| model | wearer | takeoff / land sent | right | state == truth ≥1.5 s in | "
             "change → command median / p95 (s) | "
             "at the drone median / p95 (s) | wrong postures entered (takeoff/land) | no command |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, v in variants.items():
        for i, w in enumerate(wearers):
            r = v["wearers"][w]["row"]
            stars = "*" * r["fail_safe"]
            lines.append(
                f"| {name if i == 0 else ''} | {w} | {r['takeoff_sent']} / {r['land_sent']}{stars} | "
                f"{'**yes**' if r['right'] else 'no'} | {r['accuracy']:.3f} | "
                f"{r['latency_median_s']:.3f} / {r['latency_p95_s']:.3f} | "
                f"{r['end_to_end_median_s']:.3f} / {r['end_to_end_p95_s']:.3f} | {r['wrong']} ({r['wrong_costly']}) | "
                f"{r['missed']} |")
        fs = v["flight_summary"]
        lines.append(f"| | all | | {sum(v['wearers'][w]['row']['right'] for w in wearers)} of {len(wearers)} | "
                     f"{min(v['wearers'][w]['row']['accuracy'] for w in wearers):.3f} (worst) | "
                     f"{fs['latency_median_s']:.3f} / {fs['latency_p95_s']:.3f} | "
                     f"{fs['end_to_end_median_s']:.3f} / {fs['end_to_end_p95_s']:.3f} | "
                     f"{sum(v['wearers'][w]['row']['wrong'] for w in wearers)} | "
                     f"{fs['missed_segments']} of {fs['segments']} |")
    return "\n".join(lines) + "\n"


async def main_async(args: argparse.Namespace, prep: Prepared) -> int:
    out: Path = args.out
    wearers, logs, truths = prep.wearers, prep.logs, prep.truths
    default = PostureConfig(**dict(kv.split("=", 1) for kv in args.posture))
    results: dict[str, Any] = {"command": " ".join(sys.argv), "seconds": args.seconds, "skip": args.skip,
                               "enroll_seconds": args.enroll_seconds, "enroll_gap": args.enroll_gap,
                               "speed": args.speed, "script": list(SCRIPT), "model": args.model,
                               "posture": default.model_dump(), "variants": {}}

    # The real-speed replays, one at a time (each its own Service and stand-in).
    flights: dict[str, dict[str, dict[str, Any]]] = {v: {} for v in prep.variants}
    for w in wearers:
        for v, models in prep.variants.items():
            print(f"replaying {w} to the {v} model at speed {args.speed:g} ...", file=sys.stderr, flush=True)
            flights[v][w] = await fly(logs[w], models[w], truths[w], args.speed, default)
    for v, models in prep.variants.items():
        preds = {w: predictions(logs[w], PostureModel.load(models[w])) for w in wearers}
        results["variants"][v] = report_variant(v, wearers, flights[v], preds, truths, default, args.speed)
        results["variants"][v]["models"] = {w: str(p) for w, p in models.items()}
    table = comparison_markdown(results["variants"], wearers)
    print(f"\n== per wearer, debouncer {label(default)}\n{table}")
    (out / "table.md").write_text(table)
    (out / "results.json").write_text(json.dumps(results, indent=1, default=str))
    print(f"wrote {out / 'results.json'} and {out / 'table.md'}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path("../shared/datasets/uwb-posture"))
    ap.add_argument("--cache", type=Path, default=Path("/tmp/ds_body.npz"), help="Dataset.save of the body frames")
    ap.add_argument("--out", type=Path, default=Path("reports/tello_replay"))
    ap.add_argument("--wearers", nargs="*", default=None)
    ap.add_argument("--model", default="ours", help="a model name of `uwbposed train` (default: ours)")
    ap.add_argument("--posture", action="append", default=[], metavar="KEY=VALUE",
                    help="debouncer setting for the replay (and the sweep's reference), e.g. min_confidence=0.5")
    ap.add_argument("--reuse-models", action="store_true", help="keep the base models of an earlier run in --out")
    ap.add_argument("--seconds", type=float, default=8.0, help="length of each posture in the log")
    ap.add_argument("--skip", type=float, default=5.0, help="skip this much of each recording's start")
    ap.add_argument("--enroll-seconds", type=float, default=None, metavar="N",
                    help="also enroll each wearer with the first N s of each posture recording and replay to that")
    ap.add_argument("--enroll-gap", type=float, default=1.0,
                    help="least time between the enrollment slice and the replayed part (default 1 s)")
    ap.add_argument("--speed", type=float, default=1.0, help="replay speed (1 = real time)")
    args = ap.parse_args()
    if not args.data.is_dir():
        print(f"{args.data}: no dataset here", file=sys.stderr)
        return 2
    if args.enroll_seconds is not None:
        if args.enroll_seconds <= 0:
            print("--enroll-seconds must be > 0", file=sys.stderr)
            return 2
        if args.skip < args.enroll_seconds + args.enroll_gap:
            # The log must not hold a frame the wearer's model was enrolled on.
            print(f"--skip {args.skip:g} must be at least --enroll-seconds + --enroll-gap "
                  f"({args.enroll_seconds + args.enroll_gap:g})", file=sys.stderr)
            return 2
    setup_logging("console", "warning")
    prep = prepare(args)
    return asyncio.run(main_async(args, prep))


if __name__ == "__main__":
    raise SystemExit(main())
