"""The whole chain as the yardstick: a wearer's recordings replayed as one log, through the
daemon's frame assembler, model, debouncer and robot runner, scored on what the user feels.

A *log* is one wearer's recordings cut into stretches and put one after the other, each
posture ``repeats`` times in a shuffled order (no posture twice in a row, standby first), as
the TIERS listener would print them: ten range lines per 15 Hz frame, with the non-range lines
a real port carries mixed in. :func:`logs` builds them from a :class:`Dataset` (the frames
of the recordings, made by the daemon's ``FrameAssembler``), so the same frames come out again.

Two ways to run a log through the chain, with the same states and commands:

- :func:`service_replay`: the real ``Service`` replaying the log's ``.uwblog`` flat out
  (``uwbposed replay --speed 0 --jsonl``) to a console robot with the Tello's fail-safe
  (``stall_action: land``): every part of the daemon, lines to commands.
- :func:`offline`: its deterministic parts without the event loop, for sweeps: the same
  ``FrameAssembler``, ``ModelStream.push_many`` and ``Debouncer``; the runner's commands follow
  from the states (a command goes out on the frame where the state changes; the fail-safe's
  land after ``unsure_s + stall_action_after_s`` of unsure). ``tests/test_chain.py`` checks that
  the two give the same states and commands.

Figures (:func:`score`), per log and pooled per wearer (:func:`summarise`):

- *state accuracy*: the debounced state equals the truth, on frames from ``SETTLE_S`` (1.5 s)
  into each posture to its end; unsure (None) counts as wrong (the robot does nothing);
- *frame accuracy*: the classifier's label equals the truth, from 1 s into each posture;
- *latency*: from a posture change to the first frame in the right state, and to the first
  command of that posture's action (standby's command is the same as unsure's, so it has none);
- *never entered*: segments, and postures, whose state never came while they were shown;
- *spurious takeoff/land*: takeoff or land commands (posture or fail-safe) outside their own
  posture; *wrong entries*: any posture state entered while another posture was shown.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import itertools
import json
import statistics
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from uwbposed.frames import DEFAULT_STALE_S, FrameAssembler
from uwbposed.model import PostureModel
from uwbposed.posture import Debouncer, PostureConfig
from uwbposed.training.dataset import Dataset
from uwbposed.types import Frame, Prediction, RangeSample
from uwbposed.uwblog import UwblogWriter

SECONDS = 12.0
"""Length of each posture in a log (12 s: long enough to enter, hold and leave each posture)."""
REPEATS = 2
"""Each posture this many times per log (18 segments for nine postures)."""
ORDERS = 3
"""Logs per wearer, each its own shuffled order and its own stretches of the recordings."""
SKIP_S = 4.0
"""Stretches start this far into each recording: after an enrollment slice of 3 s and a 1 s gap,
so one log serves the zero-shot and the enrolled model alike."""
SETTLE_S = 1.5
FRAME_SETTLE_S = 1.0
MIN_SECONDS = 3.0
"""The shortest posture a log may have (with shorter recordings the chain is not run)."""
COSTLY = ("takeoff", "land")
START = 1_750_000_000.0
GOLDEN = 0.6180339887498949

# The console robot's mapping (uwbposed.robots.console): posture -> action; standby and unsure hold.
SAFE_ACTION = "hold"
ROBOT = {"name": "robot", "type": "console", "stall_action": "land", "stream": "stderr"}
"""The robot of a log's replay: console, with the Tello's fail-safe (land after 10 s of stall)."""
GARBAGE = (
    "RESET 1 2, ori 1 des 2 pos 3",
    "-",
    "3;2;1.5",
    "DWM1001 TIERS ToF listener v1.2",
    "2;6;nan;nan;0.00;0.00",
    "\\x00\\x17\\xff;;",
    "4;5;-0.12;-0.12;0.00;0.00",
)
"""Lines a real port carries besides ranges (banner, RESET, node 1's ``-``, a cut line, NaN,
garbage bytes, a negative range): every one is counted and skipped by the parser."""
GARBAGE_EVERY = 40  # about one non-range line in this many


def action_of(posture: str | None) -> str:
    return SAFE_ACTION if posture is None or posture == "standby" else posture


@dataclass(frozen=True)
class Segment:
    posture: str
    start: float
    end: float
    recording: int  # the dataset segment the stretch came from
    offset_s: float  # where in that recording it starts


@dataclass
class ChainLog:
    """One replayable log: range samples on the 15 Hz grid and the truth segments."""

    wearer: str
    order: int
    segments: list[Segment]
    t: npt.NDArray[np.float64]  # per sample
    a: npt.NDArray[np.int64]
    b: npt.NDArray[np.int64]
    metres: npt.NDArray[np.float64]
    nodes: tuple[int, ...]
    rate_hz: float
    seed: int = 0

    @property
    def duration_s(self) -> float:
        return self.segments[-1].end - self.segments[0].start

    def samples(self) -> list[RangeSample]:
        return [RangeSample(t, a, b, m) for t, a, b, m in
                zip(self.t.tolist(), self.a.tolist(), self.b.tolist(), self.metres.tolist(), strict=True)]

    def frames(self, stale_s: float = DEFAULT_STALE_S) -> list[Frame]:
        """The frames the daemon's assembler makes of the log's samples."""
        return list(FrameAssembler(self.nodes, self.rate_hz, stale_s).push_many(self.samples()))

    def truth(self, times: Sequence[float]) -> list[str | None]:
        starts = np.array([s.start for s in self.segments])
        idx = np.searchsorted(starts, np.asarray(times, np.float64), side="right") - 1
        end = self.segments[-1].end
        return [self.segments[i].posture if i >= 0 and t < end else None
                for i, t in zip(idx.tolist(), times, strict=True)]

    def since_change(self, times: Sequence[float]) -> npt.NDArray[np.float64]:
        """Seconds since the start of the segment each time falls in (nan outside)."""
        starts = np.array([s.start for s in self.segments])
        tt = np.asarray(times, np.float64)
        idx = np.searchsorted(starts, tt, side="right") - 1
        out = np.where(idx >= 0, tt - starts[np.maximum(idx, 0)], np.nan)
        out[tt >= self.segments[-1].end] = np.nan
        return out

    def write(self, path: str | Path, garbage: bool = True) -> Path:
        """The log as the listener's lines in a .uwblog (TIERS format)."""
        rng = np.random.default_rng((self.seed, self.order, 7))
        junk = rng.random(len(self.t)) < (1.0 / GARBAGE_EVERY if garbage else 0.0)
        which = rng.integers(0, len(GARBAGE), len(self.t))
        header = {"wearer": self.wearer, "order": str(self.order),
                  "script": ",".join(f"{s.posture}:{s.end - s.start:g}" for s in self.segments),
                  "start": f"{self.segments[0].start:.6f}", "made": "uwbposed.training.chain"}
        p = Path(path)
        whole_cm = np.abs(self.metres * 100 - np.round(self.metres * 100)) < 1e-6
        texts = [f"{m:.2f}" if c else f"{m:.4f}" for m, c in zip(self.metres.tolist(), whole_cm.tolist(), strict=True)]
        with UwblogWriter(p, header, force=True) as w:  # (an evaluation's own working folder)
            for t, a, b, m, j, k in zip(self.t.tolist(), self.a.tolist(), self.b.tolist(), texts,
                                        junk.tolist(), which.tolist(), strict=True):
                if j:
                    w.write(t, GARBAGE[k])
                # The listener prints responder;sender;d_sr;d_rs;tdoa_sr;tdoa_rs.
                w.write(t, f"{b};{a};{m};{m};0.00;0.00")
        return p


def shortest_recording_s(ds: Dataset) -> float:
    """The shortest recording's length (s): logs need ``skip_s + seconds`` of each."""
    out = np.inf
    for seg in np.unique(ds.segment).tolist():
        t = ds.t[ds.segment == seg]
        out = min(out, float(t[-1] - t[0]) + 1.0 / ds.rate_hz)
    return float(out)


def posture_orders(postures: Sequence[str], repeats: int, rng: np.random.Generator) -> list[str]:
    """Each posture ``repeats`` times, shuffled, never the same twice in a row, standby first."""
    first = "standby" if "standby" in postures else postures[0]
    pool = [p for p in postures for _ in range(repeats)]
    pool.remove(first)
    for _ in range(1000):
        order = [first, *rng.permutation(pool).tolist()]
        if all(x != y for x, y in itertools.pairwise(order)):
            return [str(p) for p in order]
    raise ValueError("cannot order these postures without a repeat")


def _recordings(ds: Dataset, wearer: str) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    m = ds.wearer == wearer
    for s in np.unique(ds.segment[m]).tolist():
        out.setdefault(ds.classes[int(ds.y[ds.segment == s][0])], []).append(int(s))
    return out


def build_log(ds: Dataset, wearer: str, script: Sequence[str], *, seconds: float = SECONDS,
                  skip_s: float = SKIP_S, order: int = 0, seed: int = 0, start: float = START,
                  used: dict[str, int] | None = None) -> ChainLog:
    """The wearer's recordings in ``script`` order, ``seconds`` each, every stretch at least
    ``skip_s`` into its recording. A posture used again takes another stretch of its recording
    (spread by the golden ratio over the room there is; ``used`` counts uses across logs)."""
    recs = _recordings(ds, wearer)
    missing = sorted(set(script) - set(recs))
    if missing:
        raise ValueError(f"{wearer} has no recording of {', '.join(missing)}")
    used = {} if used is None else used
    rate = ds.rate_hz
    period = 1.0 / rate
    per_seg = round(seconds * rate)
    k = round(start * rate)
    segments: list[Segment] = []
    ts: list[npt.NDArray[np.float64]] = []
    vals: list[npt.NDArray[np.float32]] = []
    for posture in script:
        n_used = used.get(posture, 0)
        used[posture] = n_used + 1
        choices = recs[posture]
        rec = choices[n_used % len(choices)]
        m = ds.segment == rec
        t, X = ds.t[m], ds.X[m]
        room = max(0.0, float(t[-1] - t[0]) - skip_s - seconds)
        offset = skip_s + room * ((n_used // len(choices) * GOLDEN + 0.5 * (seed % 2)) % 1.0)
        lo = t[0] + offset
        sel = (t >= lo - 1e-9) & (t < lo + seconds - 1e-9)
        ticks = k + np.round((t[sel] - lo) * rate).astype(np.int64)
        keep = ticks < k + per_seg
        ts.append(ticks[keep].astype(np.float64) * period)
        vals.append(X[sel][keep])
        segments.append(Segment(posture, k * period, (k + per_seg) * period, rec, round(float(offset), 3)))
        k += per_seg
    frame_t = np.concatenate(ts)
    V = np.concatenate(vals)
    pairs = ds.pairs
    n_pairs = len(pairs)
    # Ten samples per frame, in the last 50 ms before its tick (the frame holds the latest of each).
    lead = (n_pairs - np.arange(n_pairs)) * 0.005
    st = np.asarray(np.round((frame_t[:, None] - lead[None, :]).ravel(), 6), np.float64)
    a = np.tile(np.array([p[0] for p in pairs], np.int64), len(frame_t))
    b = np.tile(np.array([p[1] for p in pairs], np.int64), len(frame_t))
    # Whole centimetres as the listener prints them; finer (simulated mean of two one-way ranges) to 0.1 mm.
    metres = np.round(V.astype(np.float64).ravel(), 4)
    return ChainLog(wearer, order, segments, st, a, b, metres, ds.nodes, rate, seed)


def logs(ds: Dataset, wearer: str, *, orders: int = ORDERS, repeats: int = REPEATS,
             seconds: float = SECONDS, skip_s: float = SKIP_S, seed: int = 0) -> list[ChainLog]:
    """``orders`` shuffled logs of the wearer (each posture ``repeats`` times, standby first)."""
    postures = [c for c in ds.classes if c in _recordings(ds, wearer)]
    used: dict[str, int] = {}
    out = []
    for i in range(orders):
        rng = np.random.default_rng((seed, i))
        script = posture_orders(postures, repeats, rng)
        out.append(build_log(ds, wearer, script, seconds=seconds, skip_s=skip_s, order=i, seed=seed,
                                 used=used))
    return out


def misread_standby(ds: Dataset, wearer: str, toward: str = "takeoff", share: float = 0.6) -> Dataset:
    """The dataset with ``wearer``'s standby frames moved ``share`` of the way from their standby's
    median ranges to their ``toward`` median, pair by pair: a body whose standby the model reads
    as ``toward`` (a wearer none of the recordings has). Every other frame is as recorded."""
    X = ds.X.copy()
    mine = ds.wearer == wearer
    stand, other = ds.classes.index("standby"), ds.classes.index(toward)
    rows = mine & (ds.y == stand)
    shift = share * (np.nanmedian(ds.X[mine & (ds.y == other)], axis=0) - np.nanmedian(ds.X[rows], axis=0))
    X[rows] = (X[rows] + shift).astype(X.dtype)
    return Dataset(X, ds.y, ds.t, ds.wearer, ds.segment, ds.classes, ds.nodes, ds.rate_hz)


MISREAD_TOWARD = "takeoff"
MISREAD_FRACTION = 0.5


def misread_share(model: PostureModel, ds: Dataset, wearer: str, toward: str = MISREAD_TOWARD,
                  fraction: float = MISREAD_FRACTION, steps: int = 8) -> float:
    """The share for :func:`misread_standby` (bisected) that makes ``model``, with no arming,
    read ``fraction`` of the wearer's standby frames in their logs as ``toward``."""
    def misread(share: float) -> float:
        hits = total = 0
        for lg in logs(misread_standby(ds, wearer, toward, share), wearer):
            frames = lg.frames()
            stream = model.stream()
            stream.arming = None
            for p, t in zip(stream.push_many(frames), lg.truth([f.t for f in frames]), strict=True):
                if t == "standby" and p is not None:
                    total += 1
                    hits += p.label == toward
        return hits / max(total, 1)

    lo, hi = 0.0, 1.0
    for _ in range(steps):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if misread(mid) < fraction else (lo, mid)
    return round((lo + hi) / 2, 3)


# ---- running the chain -----------------------------------------------------------------------


@dataclass
class ChainRun:
    """One log through the chain: per frame, its time, label, confidence and state; the
    robot's commands as (time, action) at each change of action."""

    t: list[float]
    label: list[str | None]
    confidence: list[float | None]
    state: list[str | None]
    commands: list[tuple[float, str]]


def predict(model: PostureModel, frames: Sequence[Frame]) -> list[Prediction | None]:
    """Every frame's prediction, as the daemon's replay makes them (one stream, chunks of frames)."""
    return model.stream().push_many(list(frames))


def debounce(frames: Sequence[Frame], preds: Sequence[Prediction | None], cfg: PostureConfig,
             model_min_confidence: float | None = None) -> list[str | None]:
    d = Debouncer(cfg, model_min_confidence)
    return [d.push(f.t, p).state for f, p in zip(frames, preds, strict=True)]


def runner_commands(start: float, times: Sequence[float], states: Sequence[str | None], *,
                    unsure_s: float = 2.0, stall_action_after_s: float = 10.0,
                    rate_hz: float = 10.0) -> list[tuple[float, str]]:
    """The console robot's commands (``RobotRunner`` with ``ROBOT``'s config) for these states,
    every frame fresh, the replay's clock starting at ``start``: what the runner does, step for
    step. It looks at ``start``, at every change of state (on that frame) and at each re-send
    (1/``rate_hz`` after the last); a new action goes out at once, a takeoff or land once (the
    safe action streams after it); after ``unsure_s`` of unsure the fail-safe begins, and
    ``stall_action_after_s`` later it lands a robot that moved since its last land. Returns
    every command sent, re-sends included, up to the last frame."""
    period = 1.0 / rate_hz
    absent = object()
    posture: object = absent  # the mailbox: no posture yet
    current: str | None = None
    next_tick = start
    moved = False
    unsure_since: float | None = None
    stall_since: float | None = None
    out: list[tuple[float, str]] = []

    def desired(now: float) -> str:
        nonlocal unsure_since, stall_since
        if posture is not absent and posture is not None and stall_since is None:
            unsure_since = None
            return action_of(posture)  # type: ignore[arg-type]
        fresh = posture is not absent
        unsure = fresh and posture is None
        if not unsure:
            unsure_since = None
        elif unsure_since is None:
            unsure_since = now
        too_long = unsure_since is not None and now - unsure_since >= unsure_s
        if not fresh or too_long or (unsure and stall_since is not None):
            if stall_since is None:
                stall_since = now
            if moved and now - stall_since >= stall_action_after_s:
                return "land"
            return SAFE_ACTION
        stall_since = None
        return action_of(posture)  # type: ignore[arg-type]

    def look(now: float) -> None:
        nonlocal current, next_tick, moved
        action = desired(now)
        if action != current:
            landing = action == "land"
            if not landing and action != SAFE_ACTION:
                moved = True
            out.append((now, action))
            if landing:
                moved = False
            current = action
            next_tick = now + period
        elif now >= next_tick:
            out.append((now, action if action not in COSTLY else SAFE_ACTION))
            next_tick = max(next_tick + period, now)

    look(start)
    for t, s in zip(times, states, strict=True):
        while next_tick <= t:
            look(next_tick)
        changed = posture is absent or posture != s
        posture = s
        if changed:
            look(t)
    return out


def offline(log: ChainLog, model: PostureModel, cfg: PostureConfig,
            frames: Sequence[Frame] | None = None,
            preds: Sequence[Prediction | None] | None = None) -> ChainRun:
    """The log through the chain's deterministic parts (assembler, model, debouncer, the
    runner's rule), as :func:`service_replay` runs it through the daemon."""
    fr = log.frames() if frames is None else frames
    pr = predict(model, fr) if preds is None else preds
    states = debounce(fr, pr, cfg, model.info.min_confidence)
    times = [f.t for f in fr]
    commands = runner_commands(float(log.t[0]), times, states)
    return ChainRun(times, [p.label if p else None for p in pr], [p.confidence if p else None for p in pr],
                    states, changes(commands))


def changes(commands: Sequence[tuple[float, str]]) -> list[tuple[float, str]]:
    """The commands where the action changes (a re-send of the same action dropped)."""
    out: list[tuple[float, str]] = []
    for t, c in commands:
        if not out or out[-1][1] != c:
            out.append((t, c))
    return out


async def service_replay_async(log: Path, model: PostureModel, cfg: PostureConfig) -> ChainRun:
    import logging

    import structlog

    from uwbposed.config import parse_config
    from uwbposed.service import Service

    config = parse_config({"source": {"replay": str(log)}, "posture": cfg.model_dump(), "robots": [dict(ROBOT)]})
    out = io.StringIO()
    svc = Service(config, jsonl=out, model=model, speed=0.0)
    # The daemon logs each posture and fail-safe; dozens of replays would bury the evaluation's
    # output: errors only while it replays, then the logging as it was.
    before = structlog.get_config()
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.ERROR))
    try:
        with contextlib.redirect_stderr(io.StringIO()):  # the console robot's own lines
            await svc.run()
    finally:
        structlog.configure(**before)
    rows = [json.loads(x) for x in out.getvalue().splitlines()]
    frames = [r for r in rows if "posture" in r]
    last = float(frames[-1]["t"]) if frames else float("-inf")
    # Up to the last frame: after it the replay's tail (the stall, the shutdown) follows.
    cmds = [(float(r["t"]), str(r["command"])) for r in rows if "command" in r and float(r["t"]) <= last + 1e-6]
    return ChainRun([float(r["t"]) for r in frames], [r["label"] for r in frames],
                    [r["confidence"] for r in frames], [r["posture"] for r in frames], changes(cmds))


def service_replay(chain_log: ChainLog, model: PostureModel, cfg: PostureConfig, workdir: str | Path) -> ChainRun:
    """The log's .uwblog through the real ``Service``, flat out, to the console robot."""
    path = chain_log.write(Path(workdir) / f"{chain_log.wearer}-{chain_log.order}.uwblog")
    return asyncio.run(service_replay_async(path, model, cfg))


# ---- scoring -----------------------------------------------------------------------------------


@dataclass
class ChainScore:
    state_accuracy: float
    frame_accuracy: float
    settled_frames: int
    state_latency: dict[int, float] = field(default_factory=dict)  # segment -> s
    command_latency: dict[int, float] = field(default_factory=dict)
    missed: list[int] = field(default_factory=list)  # segments whose state never came
    wrong_entries: int = 0
    spurious_costly: int = 0
    unsure_fraction: float = 0.0


def score(log: ChainLog, run: ChainRun) -> ChainScore:
    times = run.t
    truth = log.truth(times)
    since = log.since_change(times)
    settled = since >= SETTLE_S - 1e-9
    right = np.array([s == w for s, w in zip(run.state, truth, strict=True)])
    framed = since >= FRAME_SETTLE_S - 1e-9
    label_ok = np.array([lab == w for lab, w in zip(run.label, truth, strict=True)])
    segs = log.segments
    starts = np.array([s.start for s in segs])
    seg_of = np.searchsorted(starts, np.asarray(times), side="right") - 1
    st_lat: dict[int, float] = {}
    prev: str | None = None
    wrong = 0
    for i, (t, s) in enumerate(zip(times, run.state, strict=True)):
        j = int(seg_of[i])
        if s is not None and s != prev and truth[i] is not None and s != truth[i]:
            wrong += 1
        if j >= 0 and truth[i] is not None and s == segs[j].posture and j not in st_lat:
            st_lat[j] = t - segs[j].start
        prev = s
    cmd_lat: dict[int, float] = {}
    spurious = 0
    cmd_truth = log.truth([t for t, _ in run.commands])
    for (t, c), w in zip(run.commands, cmd_truth, strict=True):
        if c in COSTLY and w != c:
            spurious += 1
        j = int(np.searchsorted(starts, t, side="right") - 1)
        if j >= 0 and w is not None and c == action_of(segs[j].posture) and c != SAFE_ACTION and j not in cmd_lat:
            cmd_lat[j] = t - segs[j].start
    missed = [j for j in range(len(segs)) if j not in st_lat]
    n_settled = int(settled.sum())
    return ChainScore(
        float(right[settled].mean()) if n_settled else float("nan"),
        float(label_ok[framed].mean()) if framed.any() else float("nan"),
        n_settled, st_lat, cmd_lat, missed, wrong, spurious,
        float(np.mean([s is None for s in run.state])) if run.state else float("nan"),
    )


def _pct(xs: Sequence[float], q: float) -> float | None:
    return round(float(np.percentile(xs, q)), 3) if xs else None


def _median(xs: Sequence[float]) -> float | None:
    return round(float(statistics.median(xs)), 3) if xs else None


def summarise(logs_: Sequence[ChainLog], scores: Sequence[ChainScore]) -> dict[str, Any]:
    """One wearer's figures over their logs (frame-weighted accuracies, pooled latencies)."""
    n = sum(s.settled_frames for s in scores)
    acc = sum(s.state_accuracy * s.settled_frames for s in scores) / n if n else float("nan")
    fr = float(np.mean([s.frame_accuracy for s in scores]))
    moves: list[float] = []
    costly: list[float] = []
    cmd_moves: list[float] = []
    cmd_costly: list[float] = []
    entered: dict[str, bool] = {}
    missed = 0
    for lg, sc in zip(logs_, scores, strict=True):
        for j, seg in enumerate(lg.segments):
            entered.setdefault(seg.posture, False)
            if j in sc.state_latency:
                entered[seg.posture] = True
                (costly if seg.posture in COSTLY else moves).append(sc.state_latency[j])
            if j in sc.command_latency:
                (cmd_costly if seg.posture in COSTLY else cmd_moves).append(sc.command_latency[j])
        missed += len(sc.missed)
    all_state = moves + costly
    all_cmd = cmd_moves + cmd_costly
    return {
        "state_accuracy": round(acc, 4),
        "frame_accuracy": round(fr, 4),
        "state_latency_median_s": _median(all_state), "state_latency_p95_s": _pct(all_state, 95),
        "move_latency_median_s": _median(moves), "move_latency_p95_s": _pct(moves, 95),
        "costly_latency_median_s": _median(costly), "costly_latency_p95_s": _pct(costly, 95),
        "command_latency_median_s": _median(all_cmd), "command_latency_p95_s": _pct(all_cmd, 95),
        "command_move_latency_median_s": _median(cmd_moves),
        "command_costly_latency_median_s": _median(cmd_costly),
        "segments": sum(len(s.segments) for s in logs_),
        "segments_missed": missed,
        "never_entered": sorted(p for p, e in entered.items() if not e),
        "wrong_entries": sum(s.wrong_entries for s in scores),
        "spurious_costly": sum(s.spurious_costly for s in scores),
        "unsure_fraction": round(float(np.mean([s.unsure_fraction for s in scores])), 4),
    }


def same(a: ChainRun, b: ChainRun) -> bool:
    """Two runs of one log agree: frame times, labels, states, and commands (to 1 µs)."""
    def r(x: float) -> float:
        return round(x, 6)

    return ([r(t) for t in a.t] == [r(t) for t in b.t] and a.label == b.label and a.state == b.state
            and [(r(t), c) for t, c in a.commands] == [(r(t), c) for t, c in b.commands])


# ---- the evaluation: every candidate, every left-out wearer ----------------------------------


@dataclass(frozen=True)
class ChainConfig:
    orders: int = ORDERS
    repeats: int = REPEATS
    seconds: float = SECONDS
    skip_s: float = SKIP_S
    enroll_s: float = 3.0
    service: bool = True  # every log through the real Service (and checked against offline)
    seed: int = 0


@dataclass
class WearerRun:
    summary: dict[str, Any]
    logs: int
    # Frames whose label or state, and commands that, differ between the Service and offline
    # (None: not replayed through the Service).
    frames_differing: int | None
    commands_differing: int | None

    @property
    def service_matches_offline(self) -> bool | None:
        if self.frames_differing is None:
            return None
        return self.frames_differing == 0 and self.commands_differing == 0


def differences(a: ChainRun, b: ChainRun) -> tuple[int, int]:
    """Frames whose label or state differ, and commands (to 1 µs) in one run and not the other."""
    from collections import Counter

    frames = sum(1 for x, y, u, v in zip(a.label, b.label, a.state, b.state, strict=False) if x != y or u != v)
    frames += abs(len(a.t) - len(b.t))
    ca = Counter((round(t, 6), c) for t, c in a.commands)
    cb = Counter((round(t, 6), c) for t, c in b.commands)
    return frames, sum(((ca - cb) + (cb - ca)).values())


def run_logs(model: PostureModel, logs_: Sequence[ChainLog], cfg: PostureConfig, workdir: Path,
             service: bool = True) -> WearerRun:
    """The logs through the chain; with ``service`` through the real Service (its figures) and
    offline as well, counting where they differ."""
    scores = []
    frames_diff: int | None = 0 if service else None
    cmds_diff: int | None = 0 if service else None
    for lg in logs_:
        off = offline(lg, model, cfg)
        run = off
        if service:
            run = service_replay(lg, model, cfg, workdir)
            f, c = differences(off, run)
            frames_diff = (frames_diff or 0) + f
            cmds_diff = (cmds_diff or 0) + c
        scores.append(score(lg, run))
    return WearerRun(summarise(logs_, scores), len(logs_), frames_diff, cmds_diff)
