"""``uwbposed bench``: the speed figures of the daemon, measured side by side on this machine.

Everything it needs it makes itself (simulated logs, a pseudo-terminal, a stand-in Tello on
127.0.0.1), so it runs on a fresh clone. It measures

- inference: onnxruntime one frame at a time on the default model, and the same model family
  in scikit-learn (fitted here on simulated frames) the paper's way, ``predict`` on one frame;
- replay: the whole pipeline (parse, assemble, classify, debounce, dispatch to a console robot
  writing to /dev/null) flat out on a simulated 5-minute log;
- live: a ``uwbposed run`` daemon in a subprocess reading a pty, driving a Tello backend pointed at
  a stand-in drone: latency from the line that completes a posture change to the new command's
  datagram, and the daemon's CPU and RSS at the real line rate;
- over Zenoh: the same posture changes, read by daemon A (a pty, the ``zenoh`` stream), taken over
  Zenoh on 127.0.0.1 by daemon B (``source: zenoh``), which drives the stand-in drone.

``--json`` prints one JSON object as the last line. See docs/performance.md for what each
figure means and how the live latency is designed.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import platform
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import numpy.typing as npt

from uwbposed.features import FeaturePipeline
from uwbposed.types import POSTURES, Frame

if TYPE_CHECKING:
    from uwbposed.devtools.standins import Received, StandInTello

# The targets on a 2-core machine: figure -> (limit, "max" | "min").
TARGETS: dict[str, tuple[float, str]] = {
    "inference_us_p50": (20.0, "max"),
    "onnx_vs_sklearn_speedup": (20.0, "min"),
    "frames_per_s": (20_000.0, "min"),
    "line_to_command_ms_p99": (2.0, "max"),
    "cpu_percent": (2.0, "max"),
    "rss_mb": (120.0, "max"),
}

REPLAY_SCRIPT_S = 300.0  # the replay benchmark's simulated log (quick: 60 s)
LIVE_TRIALS = 120  # at most this many posture changes timed on the live path
LIVE_TRIALS_S = 12.0  # within about this long (quick: 3 s); the default model's 2 s window flips in ~1.2 s
CHANGE_WAIT_S = 0.02  # after a completing line, wait this long for a command before the next lines
LIVE_CPU_S = 6.0  # seconds of real-rate input for the CPU figure (quick: 3)
ZENOH_TRIALS_S = 10.0  # the Zenoh path's trials (quick: 2 s), about as many as the live path's
DAEMON_START_TIMEOUT_S = 20.0
TICK_MARGIN_S = 0.010  # write this long after a frame tick, well clear of the boundary
STANCE_SETTLE_S = 4.0  # standby first: the stance anchor's 3 s and the model's confirmation of it
WRITE_LEAD_S = 0.003  # a timed trial writes its frame's lines this long before the tick


def run_bench(model_path: Path | None, *, quick: bool, workdir: Path,
              progress: Callable[[str], None] = lambda _msg: None) -> dict[str, Any]:
    """All figures, as one flat dict (the ``--json`` object)."""
    from uwbposed.model import DEFAULT_MODEL

    started = time.perf_counter()
    # The machine may be shared: say how busy it was (figures under load are pessimistic).
    result: dict[str, Any] = {"quick": quick, **_machine(), "load_average_start": round(os.getloadavg()[0], 2)}

    progress("fitting the scikit-learn model on simulated frames")
    sim = simulated_frames(workdir)
    model_path = (model_path or DEFAULT_MODEL).resolve()  # the daemon resolves paths from its config
    family = family_of(model_path)
    F, y = features_of(model_path, sim)
    estimator = fit_sklearn(family, F, y)
    result["model"] = str(model_path)
    result["model_family"] = family.describe()

    progress("inference, one frame at a time")
    result |= bench_inference(model_path, estimator, sim, quick=quick)

    progress("replay throughput")
    result |= bench_replay(model_path, workdir, quick=quick)

    progress("live path: pty -> daemon -> stand-in Tello")
    result |= asyncio.run(bench_live(model_path, workdir, quick=quick))

    progress("over Zenoh: pty -> daemon A -> Zenoh -> daemon B -> stand-in Tello")
    result |= asyncio.run(bench_zenoh(model_path, workdir, quick=quick))

    result["targets"] = {k: {"limit": lim, "kind": kind, "met": _met(result.get(k), lim, kind)}
                         for k, (lim, kind) in TARGETS.items()}
    result["load_average_end"] = round(os.getloadavg()[0], 2)
    result["bench_s"] = round(time.perf_counter() - started, 1)
    return result


def _met(value: Any, limit: float, kind: str) -> bool | None:
    if not isinstance(value, int | float):
        return None
    return bool(value <= limit) if kind == "max" else bool(value >= limit)


def _machine() -> dict[str, Any]:
    import onnxruntime
    import sklearn

    return {"python": platform.python_version(), "cpus": os.cpu_count(), "machine": platform.machine(),
            "onnxruntime": onnxruntime.__version__, "sklearn": sklearn.__version__}


def _pct(samples_ns: Sequence[int] | npt.NDArray[np.int64], q: float, scale: float) -> float:
    return float(np.percentile(np.asarray(samples_ns, dtype=np.float64), q)) / scale


# -- models ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Family:
    """A model family and architecture, read off an ONNX graph, to fit the same in scikit-learn."""

    kind: Literal["mlp", "svm", "knn", "forest", "linear"]
    hidden: tuple[int, ...] = ()
    activation: str = "relu"
    scaled: bool = False  # a StandardScaler in front
    kernel: str = "rbf"
    neighbours: int = 5
    trees: int = 100
    note: str = ""

    def describe(self) -> str:
        front = "StandardScaler+" if self.scaled else ""
        body = {
            "mlp": f"MLP{self.hidden} {self.activation}",
            "svm": f"SVC(kernel={self.kernel})",
            "knn": f"KNN(k={self.neighbours})",
            "forest": f"RandomForest({self.trees})",
            "linear": "LogisticRegression",
        }[self.kind]
        return front + body + (f" ({self.note})" if self.note else "")


def family_of(path: Path) -> Family:
    """The model family of a skl2onnx-exported classifier, from its graph."""
    import onnx
    from onnx import numpy_helper

    proto = onnx.load(str(path))
    g = proto.graph
    ops = [n.op_type for n in g.node]
    # A scaler folded into the classifier at export (training/export.py) is still the trained
    # pipeline's first step: its estimator, in the metadata, says so.
    estimator = next((p.value for p in proto.metadata_props if p.key == "uwbposed.estimator"), "")
    scaled = "Scaler" in ops or "StandardScaler" in estimator
    if "SVMClassifier" in ops:
        node = g.node[ops.index("SVMClassifier")]
        kernel = next((a.s.decode().lower() for a in node.attribute if a.name == "kernel_type"), "rbf")
        return Family("svm", scaled=scaled, kernel=kernel)
    if "TreeEnsembleClassifier" in ops:
        node = g.node[ops.index("TreeEnsembleClassifier")]
        ids = next((list(a.ints) for a in node.attribute if a.name == "nodes_treeids"), [])
        return Family("forest", scaled=scaled, trees=max(1, len(set(ids))))
    if "TopK" in ops:
        inits = {i.name: numpy_helper.to_array(i) for i in g.initializer}
        node = g.node[ops.index("TopK")]
        k = inits.get(node.input[1]) if len(node.input) > 1 else None
        return Family("knn", scaled=scaled, neighbours=int(np.asarray(k).ravel()[0]) if k is not None else 5)
    if "LinearClassifier" in ops:
        return Family("linear", scaled=scaled)
    if "MatMul" in ops or "Gemm" in ops:
        dims = {i.name: tuple(i.dims) for i in g.initializer}
        widths = [dims[n.input[1]][-1] for n in g.node if n.op_type in ("MatMul", "Gemm") and n.input[1] in dims]
        act = {"Relu": "relu", "Tanh": "tanh", "Sigmoid": "logistic"}
        activation = next((act[o] for o in ops if o in act), "identity")
        return Family("mlp", hidden=tuple(int(w) for w in widths[:-1]), activation=activation, scaled=scaled)
    return Family("mlp", hidden=(100,), scaled=True, note="graph not recognised; the paper's MLP")


@dataclass
class SimFrames:
    """Simulated frames of every posture, over the body nodes, and their features."""

    frames: list[Frame]
    X: npt.NDArray[np.float32]  # frame values (n, n_pairs)
    y: npt.NDArray[np.int64]
    t: npt.NDArray[np.float64]
    segment: npt.NDArray[np.int64]
    nodes: tuple[int, ...]
    classes: tuple[str, ...] = POSTURES


def simulated_frames(workdir: Path, seconds: float = 3.0) -> SimFrames:
    from uwbposed.devtools.simulate import Segment, SimOptions, simulate
    from uwbposed.sources.tiers import TiersFormat
    from uwbposed.training.dataset import BODY_NODES, Recording, frames_dataset
    from uwbposed.uwblog import open_uwblog

    recs = []
    for i, posture in enumerate(POSTURES):
        for j, scale in enumerate((0.95, 1.05)):
            log = workdir / f"fit-{posture}-{j}.uwblog"
            simulate([Segment(posture, seconds)], log, SimOptions(seed=1000 + 10 * i + j, body_scale=scale,
                                                                  banner=False))
            fmt = TiersFormat()
            samples = [s for ln in open_uwblog(log).lines() if (s := fmt.parse(ln.t, ln.text)) is not None]
            recs.append(Recording("sim", posture, samples, str(log)))
            log.unlink()
    ds = frames_dataset(recs, BODY_NODES)
    frames = [Frame(float(t), x) for t, x in zip(ds.t, ds.X, strict=True)]
    return SimFrames(frames, ds.X, ds.y, ds.t, ds.segment, ds.nodes, ds.classes)


def features_of(model_path: Path, sim: SimFrames) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int64]]:
    """The model's own features of the simulated frames (its feature pipeline, in batch), and labels."""
    from uwbposed.model import PostureModel

    model = PostureModel.load(model_path)
    F, keep = FeaturePipeline(model.info.spec).transform(sim.X, sim.t, sim.segment)
    return F, sim.y[keep]


def fit_sklearn(family: Family, X: npt.NDArray[np.float32], y: npt.NDArray[np.int64]) -> Any:
    """The same family and architecture in scikit-learn, fitted on simulated frames' features.

    Its predict time does not depend on how well it converged (an MLP's cost is its layer sizes),
    so the fit is kept short; a SVM or KNN is fitted fully (their cost grows with the data, which
    is smaller here than the real training set: their figure is a lower bound).
    """
    from sklearn.ensemble import RandomForestClassifier
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.linear_model import LogisticRegression
    from sklearn.neighbors import KNeighborsClassifier
    from sklearn.neural_network import MLPClassifier
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVC

    clf: Any
    if family.kind == "mlp":
        clf = MLPClassifier(family.hidden, activation=family.activation, max_iter=60, random_state=0)
    elif family.kind == "svm":
        clf = SVC(kernel=family.kernel, probability=False)
    elif family.kind == "knn":
        clf = KNeighborsClassifier(family.neighbours)
    elif family.kind == "forest":
        clf = RandomForestClassifier(family.trees, random_state=0)
    else:
        clf = LogisticRegression(max_iter=500)
    est = make_pipeline(StandardScaler(), clf) if family.scaled else clf
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        est.fit(X, y)
    return est


# -- inference -------------------------------------------------------------------------------

def _time_interleaved(fns: dict[str, tuple[Callable[[int], object], int]], rounds: int = 10,
                      warmup: int = 200) -> dict[str, npt.NDArray[np.int64]]:
    """``{name: (fn, n)}`` -> each fn's n call times, taken in ``rounds`` interleaved slices: this
    machine's speed drifts by up to 2x within minutes, and figures that are compared (onnxruntime
    vs scikit-learn, predict vs the floor) must see the same drift."""
    for fn, n in fns.values():
        for i in range(min(warmup, max(1, n // 20))):
            fn(i)
    parts: dict[str, list[npt.NDArray[np.int64]]] = {name: [] for name in fns}
    for r in range(rounds):
        for name, (fn, n) in fns.items():
            k = n // rounds + (1 if r < n % rounds else 0)
            parts[name].append(_time_calls(fn, k, warmup=0))
    return {name: np.concatenate(p) for name, p in parts.items()}


def _time_calls(fn: Callable[[int], object], n: int, warmup: int = 200) -> npt.NDArray[np.int64]:
    for i in range(warmup):
        fn(i)
    out = np.empty(n, np.int64)
    clock = time.perf_counter_ns
    for i in range(n):
        t0 = clock()
        fn(i)
        out[i] = clock() - t0
    return out


def _identity_session(n: int) -> Any:
    """An onnxruntime session of one Identity node, set up as the daemon's: what a run costs on
    this machine before any model arithmetic (a yardstick between machines)."""
    import onnxruntime as ort
    from onnx import TensorProto, helper

    from uwbposed.model import _session_options

    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "floor",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [None, n])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [None, n])])
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    return ort.InferenceSession(proto.SerializeToString(), _session_options(), providers=["CPUExecutionProvider"])


def bench_inference(model_path: Path, estimator: Any, sim: SimFrames, *, quick: bool) -> dict[str, Any]:
    """One frame at a time, as the daemon classifies: onnxruntime vs scikit-learn ``predict``."""
    import onnxruntime as ort

    from uwbposed.model import PostureModel, binding_run

    model = PostureModel.load(model_path)
    F, _ = features_of(model_path, sim)
    rows = [np.ascontiguousarray(F[i : i + 1]) for i in range(len(F))]
    n_ort = 4000 if quick else 10000
    n_skl = 300 if quick else 500

    def predict(i: int) -> object:
        return model.predict_features(rows[i % len(rows)])

    sess: Any = model._session  # onnxruntime's public run, for comparison
    inp = sess.get_inputs()[0].name
    outs = [o.name for o in sess.get_outputs()]

    def session_run(i: int) -> object:
        return sess.run(outs, {inp: rows[i % len(rows)]})

    stream = model.stream()
    frames = sim.frames

    def push(i: int) -> object:
        return stream.push(frames[i % len(frames)])

    def sk_predict(i: int) -> object:
        return estimator.predict(rows[i % len(rows)])

    floor = _identity_session(rows[0].shape[1])  # the machine's floor for any one-frame run
    floor_call, floor_options = binding_run(floor), ort.RunOptions()  # called as predict_features calls

    def floor_run(i: int) -> object:
        return floor_call(["y"], {"x": rows[i % len(rows)]}, floor_options)

    timed = _time_interleaved({"ort": (predict, n_ort), "run": (session_run, n_ort), "floor": (floor_run, n_ort // 2),
                               "push": (push, n_ort), "skl": (sk_predict, n_skl)})
    ort_ns, run_ns, floor_ns, push_ns, skl_ns = (timed[k] for k in ("ort", "run", "floor", "push", "skl"))

    # Batch: one push_many over a replay-sized chunk, per frame; and the same labels as one by one.
    chunk = frames[:128]  # about the frames of one replay chunk of 2048 lines
    batch_ns = float("inf")
    for _ in range(20):
        stream_b = model.stream()
        t0 = time.perf_counter_ns()
        batch = stream_b.push_many(chunk)
        batch_ns = min(batch_ns, (time.perf_counter_ns() - t0) / len(chunk))
    single = model.stream()
    one_by_one = [single.push(f) for f in chunk]
    # Exact equality holds for the MLP; a linear model's batched GEMM can differ in the last bits
    # of the confidence (labels equal), which the second figure shows.
    same = batch == one_by_one
    same_labels = [p.label if p else None for p in batch] == [p.label if p else None for p in one_by_one]
    conf_diff = max((abs(a.confidence - b.confidence) for a, b in zip(batch, one_by_one, strict=True) if a and b),
                    default=0.0)

    inf_p50 = _pct(ort_ns, 50, 1e3)
    skl_p50 = _pct(skl_ns, 50, 1e3)
    return {
        "inference_us_p50": round(inf_p50, 2),
        "inference_us_p99": round(_pct(ort_ns, 99, 1e3), 2),
        "inference_what": "PostureModel.predict_features on one row of features (model only, features excluded)",
        "session_run_us_p50": round(_pct(run_ns, 50, 1e3), 2),
        "ort_floor_us_p50": round(_pct(floor_ns, 50, 1e3), 2),
        "stream_push_us_p50": round(_pct(push_ns, 50, 1e3), 2),
        "stream_push_us_p99": round(_pct(push_ns, 99, 1e3), 2),
        "batch_us_per_frame": round(batch_ns / 1e3, 3),
        "batch_equals_single": same,
        "batch_labels_equal_single": same_labels,
        "batch_max_confidence_diff": conf_diff,
        "sklearn_us_p50": round(skl_p50, 2),
        "sklearn_us_p99": round(_pct(skl_ns, 99, 1e3), 2),
        "onnx_vs_sklearn_speedup": round(skl_p50 / inf_p50, 1),
    }


# -- replay -------------------------------------------------------------------------------------

def replay_script(seconds: float) -> str:
    """Every posture in turn, takeoff and land included, for about ``seconds``."""
    cycle = [("standby", 20), ("takeoff", 10), ("up", 15), ("forward", 15), ("left", 15), ("right", 15),
             ("backward", 15), ("down", 15), ("land", 10)]
    period = sum(s for _, s in cycle)
    reps = max(1, round(seconds / period))
    return ",".join(f"{p}:{s}" for p, s in cycle * reps)


def bench_replay(model_path: Path, workdir: Path, *, quick: bool) -> dict[str, Any]:
    from uwbposed.devtools.simulate import SimOptions, parse_script, simulate

    log = workdir / "replay.uwblog"
    info = simulate(parse_script(replay_script(60.0 if quick else REPLAY_SCRIPT_S)), log, SimOptions(seed=7))
    # The console robot prints each new command: to /dev/null, as a daemon's journal would cost.
    with open(os.devnull, "w", encoding="utf-8") as null, contextlib.redirect_stdout(null):
        runs = [asyncio.run(_replay_once(model_path, log)) for _ in range(1 if quick else 2)]
    # The best of the runs, as timeit does: other work on the machine only ever adds time.
    best = min(runs, key=lambda r: r["seconds"])
    return {
        "frames_per_s": round(best["frames"] / best["seconds"]),
        "frames_per_cpu_s": round(best["frames"] / best["cpu_seconds"]),
        "lines_per_s": round(best["lines"] / best["seconds"]),
        "replay_s": round(best["seconds"], 3),
        "replay_log_s": round(info["end"] - info["start"], 1),
        "replay_frames": best["frames"],
        "replay_lines": best["lines"],
        "replay_commands": best["commands"],
    }


async def _replay_once(model_path: Path, log: Path) -> dict[str, Any]:
    from uwbposed.config import parse_config
    from uwbposed.model import PostureModel
    from uwbposed.service import Service

    cfg = parse_config({"source": {"replay": str(log)}, "robots": [{"name": "console", "type": "console"}]})
    svc = Service(cfg, model=PostureModel.load(model_path))
    t0, c0 = time.perf_counter(), time.process_time()
    await svc.run()
    seconds, cpu_seconds = time.perf_counter() - t0, time.process_time() - c0
    s = svc.status()
    return {"seconds": seconds, "cpu_seconds": cpu_seconds, "frames": s["frames"], "lines": s["lines"],
            "commands": sum(s["commands"].values())}


# -- live -----------------------------------------------------------------------------------------

def _posture_lines(posture: str) -> list[str]:
    """One line per pair at the posture's median geometry (the simulator's numbers, no noise)."""
    from uwbposed.devtools.simulate import geometry

    g = geometry()
    med = g["postures"][posture]["median"]
    body: list[str] = []
    node1: list[str] = []
    for name, d in zip(g["pairs"], med, strict=True):
        a, b = name.split("-")
        # Node 1's pairs are not in the body model: the assembler ignores them without looking
        # at their time, so they cannot complete a frame. Body pairs first, the trigger among them.
        (node1 if a == "1" else body).append(f"{b};{a};{d:.2f};{d:.2f};0.00;0.00")
    return body + node1


def _choose_postures(model_path: Path) -> tuple[str, str]:
    """Two postures the model tells apart on their median frames, each mapped to its own command."""
    from uwbposed.model import PostureModel

    model = PostureModel.load(model_path)
    pairs = model.info.pairs
    from uwbposed.devtools.simulate import geometry

    g = geometry()
    index = {tuple(int(x) for x in p.split("-")): i for i, p in enumerate(g["pairs"])}
    for a, b in (("left", "right"), ("up", "down"), ("forward", "backward")):
        labels = []
        for posture in (a, b):
            med = g["postures"][posture]["median"]
            x = np.array([[med[index[p]] for p in pairs]], np.float32)
            window = np.repeat(x[:, None, :], model.info.spec.window, axis=1)
            _, proba = model.predict_features(FeaturePipeline(model.info.spec).features(window))
            labels.append(model.info.classes[int(proba.argmax())])
        if labels == [a, b]:
            return a, b
    raise RuntimeError("the model confuses left/right, up/down and forward/backward on clean frames")


def _tello(udp_port: int) -> dict[str, Any]:
    return {"name": "drone", "type": "tello", "local_port": 0, "host": "127.0.0.1", "port": udp_port,
            "state_port": None, "rate_hz": 10.0}


def _daemon_config(path: Path, port: str, model_path: Path, robot: dict[str, Any], **root: Any) -> None:
    import yaml

    cfg = {
        # A pty takes 8N1 only (termios refuses 7O2 on it); the daemon's code path is the same.
        "source": {"serial": {"port": port, "bytesize": 8, "parity": "N", "stopbits": 1, "stall_timeout_s": 30.0}},
        "model": str(model_path),
        # One frame is enough to enter a posture: the latency measured is the pipeline's, not the
        # debouncer's hold (which adds about k/15 s + hold_s by design).
        "posture": {"n": 1, "k": 1, "k_exit": 1, "min_confidence": 0.0, "hold_s": 0.0, "long_hold_s": 0.0},
        "robots": [robot],
        # The defaults of a daemon under systemd: JSON lines, INFO (one line per posture change).
        "log": {"format": "json", "level": "info", "stats_interval_s": 3600.0},
        # Its own control socket: a daemon the user runs by hand holds the default one.
        "control": {"socket": str(path.parent / f"{path.stem}-ctl" / "control.sock")},
        **root,
    }
    path.write_text(yaml.safe_dump(cfg), encoding="utf-8")


def _cpu_ns(pid: int) -> int:
    """CPU time of every thread of a process, in ns (schedstat: finer than utime's 10 ms ticks)."""
    total = 0
    for task in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(OSError):
            total += int((task / "schedstat").read_text().split()[0])
    return total


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


async def _next_tick(period: float = 1.0 / 15.0, margin: float = TICK_MARGIN_S) -> None:
    """Sleep until ``margin`` after the next tick of the daemon's frame grid (k / 15 Hz of unix time)."""
    now = time.time()
    k = int(now / period) + 1
    await asyncio.sleep(max(0.0, k * period + margin - now))


async def bench_live(model_path: Path, workdir: Path, *, quick: bool) -> dict[str, Any]:
    from uwbposed.devtools.standins import StandInTello

    x, y = _choose_postures(model_path)
    lines = {p: _posture_lines(p) for p in (x, y, "standby")}
    master, slave = os.openpty()
    config = workdir / "daemon.yaml"
    err_path = workdir / "daemon.stderr"
    async with StandInTello() as drone:
        _daemon_config(config, os.ttyname(slave), model_path, _tello(drone.port))
        proc = await _daemon(config, err_path)
        try:
            result = await _drive(proc, master, drone, lines, x, y, LIVE_TRIALS_S if not quick else 3.0,
                                  _feature_window(model_path))
            result |= await _cpu_at_rate(proc, master, lines["standby"], 3.0 if quick else LIVE_CPU_S)
            return result | {"live_postures": f"{x}<->{y}"}
        except (TimeoutError, RuntimeError) as e:
            tail = err_path.read_text(errors="replace")[-2000:]
            raise RuntimeError(f"live benchmark failed: {e}; daemon stderr:\n{tail}") from None
        finally:
            await _end(proc)
            os.close(master)
            os.close(slave)


async def bench_zenoh(model_path: Path, workdir: Path, *, quick: bool) -> dict[str, Any]:
    """bench_live's trials with two daemons: A reads the pty and publishes its wearer on Zenoh (a
    listening peer), B takes A's postures (a client of A) and drives the stand-in drone."""
    from uwbposed.devtools.standins import StandInTello, free_port

    x, y = _choose_postures(model_path)
    lines = {p: _posture_lines(p) for p in (x, y, "standby")}
    master, slave = os.openpty()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    a_cfg, b_cfg = workdir / "zenoh-a.yaml", workdir / "zenoh-b.yaml"
    a_err, b_err = workdir / "zenoh-a.stderr", workdir / "zenoh-b.stderr"
    # Two daemons of one user: the default control socket is one path, so neither serves one.
    no_control = {"control": {"enabled": False}}
    _daemon_config(a_cfg, os.ttyname(slave), model_path, {"name": "bus", "type": "zenoh", "mode": "peer",
                                                           "listen": [endpoint], "require_peer": False},
                   wearer="bench", **no_control)
    procs: list[asyncio.subprocess.Process] = []
    async with StandInTello() as drone:
        b = {"source": {"zenoh": {"connect": [endpoint], "wearer": "bench", "take": "posture",
                                  "reconnect_min_s": 0.1, "reconnect_max_s": 0.5}},
             "robots": [_tello(drone.port)], "log": {"format": "json", "level": "info"}, **no_control}
        import yaml

        b_cfg.write_text(yaml.safe_dump(b), encoding="utf-8")
        try:
            procs.append(await _daemon(a_cfg, a_err))
            await _logged(procs[0], a_err, "zenoh_open")
            procs.append(await _daemon(b_cfg, b_err))
            await _logged(procs[1], b_err, "remote_wearer_alive")
            result = await _drive(procs[0], master, drone, lines, x, y, 2.0 if quick else ZENOH_TRIALS_S,
                                  _feature_window(model_path))
            for proc in procs:
                if proc.returncode is not None:
                    raise RuntimeError(f"a daemon exited with {proc.returncode}")
        except (TimeoutError, RuntimeError) as e:
            tails = "\n".join(f"{p.name}:\n" + p.read_text(errors="replace")[-1500:] for p in (a_err, b_err)
                              if p.exists())
            raise RuntimeError(f"zenoh benchmark failed: {e}; daemons' stderr:\n{tails}") from None
        finally:
            for proc in procs:
                await _end(proc)
            os.close(master)
            os.close(slave)
    keep = ("line_to_command_ms_p50", "line_to_command_ms_p99", "line_to_command_ms_max", "live_trials", "live_lost")
    return {f"zenoh_{k}": result[k] for k in keep}




async def _daemon(config: Path, err_path: Path) -> asyncio.subprocess.Process:
    """``uwbposed run`` on a config, its stderr (the JSON log) into ``err_path``."""
    with err_path.open("wb") as err:
        return await asyncio.create_subprocess_exec(
            sys.executable, "-m", "uwbposed", "run", "--config", str(config),
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err)


async def _logged(proc: asyncio.subprocess.Process, err_path: Path, event: str) -> None:
    """Until the daemon has logged ``event`` (its JSON log)."""
    deadline = time.monotonic() + DAEMON_START_TIMEOUT_S
    needle = f'"event": "{event}"'
    while needle not in await asyncio.to_thread(err_path.read_text, errors="replace"):
        if proc.returncode is not None:
            raise RuntimeError(f"daemon exited with {proc.returncode}")
        if time.monotonic() > deadline:
            raise TimeoutError(f"the daemon did not log {event}")
        await asyncio.sleep(0.05)


async def _end(proc: asyncio.subprocess.Process) -> None:
    with contextlib.suppress(ProcessLookupError):
        proc.terminate()
    try:
        await asyncio.wait_for(proc.wait(), 5.0)
    except TimeoutError:
        proc.kill()
        await proc.wait()


def _feature_window(model_path: Path) -> int:
    from uwbposed.model import PostureModel

    return PostureModel.load(model_path).info.spec.window


def _write(master: int, text: Sequence[str]) -> None:
    os.write(master, "".join(s + "\r\n" for s in text).encode("ascii"))


async def _drive(proc: asyncio.subprocess.Process, master: int, drone: StandInTello, lines: dict[str, list[str]],
                 x: str, y: str, budget_s: float, window: int) -> dict[str, Any]:
    def write(text: Sequence[str]) -> None:
        _write(master, text)

    # Ready when the robot's first datagram (``command``) arrives.
    deadline = time.monotonic() + DAEMON_START_TIMEOUT_S
    while not drone.received:
        if proc.returncode is not None:
            raise RuntimeError(f"daemon exited with {proc.returncode}")
        if time.monotonic() > deadline:
            raise TimeoutError("daemon did not start")
        await asyncio.sleep(0.05)
    await asyncio.sleep(0.3)  # the serial source opens concurrently with the robot
    # The wearer stands in standby first, as the daemon asks: the model's stance anchor is taken,
    # and confirmed, from it (until then the robots wait: uwbposed.stance).
    for _ in range(round(STANCE_SETTLE_S * 15)):
        await _next_tick()
        write(lines["standby"])

    async def settle_on(posture: str, other: str | None = None) -> str:
        """Feed ``posture`` until its command streams (a full feature window of it, then a few
        setpoints; after ``other``'s command, as soon as a new one streams): that command's text."""
        before = len(drone.received)
        texts: list[str] = []
        for _ in range(window + 6):
            await _next_tick()
            write(lines[posture])
            texts = [r.text for r in drone.received[before:]]
            if other is not None and len(texts) >= 3 and len(set(texts[-3:])) == 1 and texts[-1] != other:
                break
        if len(texts) < 3 or len(set(texts[-3:])) != 1:
            raise RuntimeError(f"no steady command for {posture}: {texts[-5:]}")
        return texts[-1]

    first = await settle_on(x)
    cmd = {x: first, y: await settle_on(y, other=first)}
    if cmd[x] == cmd[y]:
        raise RuntimeError(f"{x} and {y} give the same command {cmd[x]!r}")

    # The daemon reads the port once per frame, just after the frame's tick T (paced reading,
    # sources/serial.py), and a frame holds each pair's latest line up to T. So a trial writes a
    # whole frame of lines of one posture WRITE_LEAD_S before a tick, then waits; once that
    # posture's command arrives, the next trial writes the other posture. With a window of w
    # frames the command comes when the window feature flips (about w/2 frames for a median);
    # n=k=1 and hold 0, so the frame that flips the model's answer changes the posture.
    # line_to_command: from the frame's completion (its tick T: its last line was written
    # before T, and nothing later is in it) to the setpoint's arrival -- the daemon's own delay.
    # write_to_command adds the lead: from the write of the frame's last line.
    latencies: list[float] = []
    from_write: list[float] = []
    handled: list[float] = []  # to when the stand-in's loop handled the datagram (its wake-up included)
    kernel_stamps = 0
    lost = 0
    max_ticks = (window + 4) * 3  # no change within this many frames: the trial is lost
    offset = time.time() - time.monotonic()  # unix time (the frame grid, kernel stamps) to monotonic
    period = 1.0 / 15.0
    writing = x  # the posture of the lines written
    want, seen, ticks = cmd[writing], len(drone.received), 0
    start = time.monotonic()
    while len(latencies) < LIVE_TRIALS and time.monotonic() - start < budget_s:
        await _next_tick(margin=-WRITE_LEAD_S)
        wrote = time.monotonic()
        write(lines[writing])
        tick = (math.floor((wrote + offset) / period) + 1) * period - offset  # the tick after the write
        got = await _arrival(drone, seen, want, period - WRITE_LEAD_S + CHANGE_WAIT_S)
        ticks += 1
        if got is not None:
            # The frame that changed is the one of the tick after the write: the only frame
            # these lines are in (no line is written until the command arrives).
            arrived = _arrived_unix(got, offset) - offset  # on the monotonic clock, as tick and wrote
            latencies.append(arrived - tick)
            from_write.append(arrived - wrote)
            handled.append(got.t - tick)
            kernel_stamps += got.t_kernel is not None
        elif ticks < max_ticks:
            continue
        else:
            lost += 1
        writing = y if writing == x else x
        want, seen, ticks = cmd[writing], len(drone.received), 0

    if not latencies:
        raise RuntimeError("no posture change reached the stand-in")
    ms, wms, hms = (np.asarray(v) * 1e3 for v in (latencies, from_write, handled))
    return {
        "line_to_command_ms_p50": round(float(np.percentile(ms, 50)), 3),
        "line_to_command_ms_p99": round(float(np.percentile(ms, 99)), 3),
        "line_to_command_ms_max": round(float(ms.max()), 3),
        "write_to_command_ms_p50": round(float(np.percentile(wms, 50)), 3),
        "write_to_command_ms_p99": round(float(np.percentile(wms, 99)), 3),
        "line_to_handled_ms_p50": round(float(np.percentile(hms, 50)), 3),
        "line_to_handled_ms_p99": round(float(np.percentile(hms, 99)), 3),
        "arrival_stamp": "kernel" if kernel_stamps == len(latencies) else "stand-in",
        "live_trials": len(latencies),
        "live_lost": lost,
    }


async def _cpu_at_rate(proc: asyncio.subprocess.Process, master: int, lines: list[str],
                       seconds: float) -> dict[str, Any]:
    """CPU and RSS at the real rate: each pair at ~13 Hz, one line per exchange (18 per 76 ms)."""
    cycle = _tiers_cycle(lines)
    dt = 0.076 / len(cycle)
    start_cpu, start_wall = _cpu_ns(proc.pid), time.perf_counter()
    next_t = start_wall
    rss = 0.0
    n = 0
    while next_t - start_wall < seconds:
        _write(master, cycle[n % len(cycle)])
        n += 1
        next_t += dt
        await asyncio.sleep(max(0.0, next_t - time.perf_counter()))
        if n % 500 == 0:
            rss = max(rss, _rss_mb(proc.pid))
    wall = time.perf_counter() - start_wall
    cpu = (_cpu_ns(proc.pid) - start_cpu) / (wall * 1e9) * 100.0
    rss = max(rss, _rss_mb(proc.pid))
    if proc.returncode is not None:
        raise RuntimeError(f"daemon exited with {proc.returncode}")
    return {"cpu_percent": round(cpu, 2), "cpu_lines_per_s": round(n / wall), "rss_mb": round(rss, 1)}


def _tiers_cycle(lines: list[str]) -> list[list[str]]:
    """The firmware's cycle: every pair once, then (4,5), (2,3), (1,6) again; one write per line."""
    again = {"5;4", "3;2", "6;1"}
    return [[s] for s in lines] + [[s] for s in lines if s[:3] in again]


async def _arrival(drone: StandInTello, start: int, text: str, within_s: float) -> Received | None:
    """The first datagram ``text`` the stand-in received after index ``start``."""
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        for r in drone.received[start:]:
            if r.text == text:
                return r
        # Polling costs no accuracy: each datagram carries its own arrival stamps.
        await asyncio.sleep(0.001)
    return None


def _arrived_unix(r: Received, offset: float) -> float:
    """When the datagram arrived, in unix time: the kernel's receive stamp where there is one
    (Linux), else when the stand-in handled it (which adds its own wake-up)."""
    return r.t_kernel if r.t_kernel is not None else r.t + offset


# -- output ---------------------------------------------------------------------------------------

ROWS: tuple[tuple[str, str, str], ...] = (
    ("inference_us_p50", "onnxruntime predict, 1 frame, p50", "µs"),
    ("inference_us_p99", "onnxruntime predict, 1 frame, p99", "µs"),
    ("session_run_us_p50", "onnxruntime's public session.run, p50", "µs"),
    ("ort_floor_us_p50", "  an Identity graph's run (this machine's floor)", "µs"),
    ("stream_push_us_p50", "ModelStream.push (features+model), p50", "µs"),
    ("batch_us_per_frame", "ModelStream.push_many, per frame", "µs"),
    ("sklearn_us_p50", "scikit-learn predict, 1 frame, p50", "µs"),
    ("onnx_vs_sklearn_speedup", "speed-up onnxruntime vs sklearn", "x"),
    ("frames_per_s", "replay pipeline, flat out", "frames/s"),
    ("frames_per_cpu_s", "replay pipeline, per CPU second", "frames/s"),
    ("lines_per_s", "replay pipeline, flat out", "lines/s"),
    ("line_to_command_ms_p50", "live frame complete -> datagram, p50", "ms"),
    ("line_to_command_ms_p99", "live frame complete -> datagram, p99", "ms"),
    ("write_to_command_ms_p50", "  the same from the last line's write, p50", "ms"),
    ("line_to_handled_ms_p99", "  to the stand-in's handling (its wake-up), p99", "ms"),
    ("zenoh_line_to_command_ms_p50", "A's frame complete -> B's datagram, p50", "ms"),
    ("zenoh_line_to_command_ms_p99", "A's frame complete -> B's datagram, p99", "ms"),
    ("cpu_percent", "daemon CPU at the live rate", "% core"),
    ("rss_mb", "daemon RSS while running", "MB"),
)


def format_table(r: dict[str, Any]) -> str:
    out = [f"uwbposed bench{' --quick' if r.get('quick') else ''}: model {r.get('model_family')} "
           f"(python {r.get('python')}, onnxruntime {r.get('onnxruntime')}, {r.get('cpus')} cpus)", ""]
    out.append(f"{'figure':<42} {'value':>12}  {'unit':<9} target")
    for key, label, unit in ROWS:
        if key not in r:
            continue
        value = r[key]
        shown = f"{value:,.0f}" if isinstance(value, int | float) and abs(value) >= 1000 else f"{value}"
        target = ""
        if key in TARGETS:
            lim, kind = TARGETS[key]
            met = _met(value, lim, kind)
            target = f"{'<=' if kind == 'max' else '>='} {lim:g} {'ok' if met else 'MISSED'}"
        out.append(f"{label:<42} {shown:>12}  {unit:<9} {target}")
    out.append("")
    out.append(f"live: {r.get('live_trials')} posture changes ({r.get('live_postures')}), lost "
               f"{r.get('live_lost')}; over Zenoh (A and B on 127.0.0.1): {r.get('zenoh_live_trials')}, lost "
               f"{r.get('zenoh_live_lost')}; replay {r.get('replay_frames')} frames "
               f"in {r.get('replay_s')} s; batch == one by one: {r.get('batch_equals_single')}; "
               f"load average {r.get('load_average_start')} -> {r.get('load_average_end')}; "
               f"bench took {r.get('bench_s')} s")
    return "\n".join(out)


def _iter_keys() -> Iterator[str]:
    """Every key the ``--json`` object always has (the test checks them)."""
    yield from (k for k, _, _ in ROWS)
    yield from ("model", "model_family", "inference_what", "live_trials", "live_lost", "zenoh_live_trials",
                "zenoh_live_lost", "targets", "bench_s")


REQUIRED_KEYS: tuple[str, ...] = tuple(_iter_keys())


