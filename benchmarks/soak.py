"""Soak: hours of simulated log replayed flat out through every backend; memory and tasks flat?

One ``Service`` in this process replays a long simulated .uwblog (a 10-minute script of every
posture, with garbage, dropouts, outliers and link drop-outs, repeated with shifted times) at
``--speed 0`` through the bundled model to

- a console robot (printing to /dev/null),
- a Tello backend driving the project's stand-in drone on 127.0.0.1 (``uwbposed.devtools.standins``),
- a ``zenoh`` posture publisher (a Zenoh peer listening on 127.0.0.1) and a ``turtlebot4``
  backend connected to it (real Zenoh sessions, scouting off),

whichever of them are installed. Every ``--sample-min`` minutes of log time it records the
process's RSS, the number of asyncio tasks, threads and open file descriptors. Flat means: no
growth after the first samples (warm-up: caches, the ONNX arena, Zenoh's buffers).

    .venv/bin/python benchmarks/soak.py --hours 3

Prints a table and a JSON summary as the last line. Not a test: it takes minutes.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import json
import os
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from uwbposed.config import parse_config
from uwbposed.devtools.simulate import SimOptions, parse_script, simulate
from uwbposed.logs import setup_logging
from uwbposed.model import PostureModel
from uwbposed.service import Service
from uwbposed.uwblog import UwblogWriter, open_uwblog

SCRIPT = ("standby:30,takeoff:10,standby:20,up:30,forward:40,left:30,right:30,backward:40,down:30,"
          "standby:60,land:10,standby:40,up:20,down:20,standby:30,takeoff:10,land:10,standby:30,"
          "left:40,right:40,standby:30")  # 10 minutes


@dataclass
class Sample:
    log_h: float
    wall_s: float
    rss_mb: float
    tasks: int
    threads: int
    fds: int
    lines: int
    frames: int
    commands: int


def _proc_status() -> tuple[float, int]:
    rss_kb, threads = 0, 0
    with open("/proc/self/status", encoding="ascii") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                rss_kb = int(line.split()[1])
            elif line.startswith("Threads:"):
                threads = int(line.split()[1])
    return rss_kb / 1024, threads


def make_long_log(path: Path, hours: float, seed: int) -> int:
    """A ``hours`` long .uwblog: the 10-minute script simulated once, repeated with shifted times."""
    with tempfile.TemporaryDirectory() as d:
        base = Path(d) / "base.uwblog"
        simulate(parse_script(SCRIPT), base, SimOptions(seed=seed, link_drop_rate=0.01))
        lines = [(ln.t, ln.text) for ln in open_uwblog(base).lines()]
    span = lines[-1][0] - lines[0][0] + 0.076
    reps = max(1, round(hours * 3600 / span))
    n = 0
    with UwblogWriter(path, {"wearer": "sim", "source": "benchmarks/soak.py"}) as w:
        for r in range(reps):
            for t, text in lines:
                w.write(t + r * span, text)
                n += 1
    return n


def robots_available(zenoh_port: int) -> list[dict[str, Any]]:
    """The backends installed here, with configs pointing at 127.0.0.1 only."""
    from uwbposed import plugins

    out: list[dict[str, Any]] = [{"name": "console", "type": "console"}]
    have = plugins.available(plugins.ROBOTS)
    fast = {"reconnect_min_s": 0.05, "reconnect_max_s": 0.5}
    if "tello" in have:
        out.append({"name": "tello", "type": "tello", "local_port": 0, "host": "127.0.0.1", "port": 0,
                    "state_port": None, **fast})
    if "zenoh" in have:
        try:
            import zenoh  # noqa: F401
        except ImportError:
            pass
        else:
            endpoint = f"tcp/127.0.0.1:{zenoh_port}"
            out.append({"name": "zenoh", "type": "zenoh", "mode": "peer", "listen": [endpoint],
                        "require_peer": False, "wearer": "sim", **fast})
            if "turtlebot4" in have:
                out.append({"name": "tb4", "type": "turtlebot4", "mode": "peer", "connect": [endpoint],
                            "namespace": "robot1", **fast})
    return out


async def soak(log: Path, sample_min: float, model: Path | None) -> tuple[list[Sample], dict[str, Any]]:
    from uwbposed.devtools.standins import StandInTello, free_udp_port

    robots = robots_available(free_udp_port())
    drone: StandInTello | None = None
    if any(r["type"] == "tello" for r in robots):
        drone = await StandInTello().start()
        for r in robots:
            if r["type"] == "tello":
                r["port"] = drone.port
    cfg = parse_config({"source": {"replay": str(log)}, "robots": robots,
                        "log": {"stats_interval_s": 3600}})
    svc = Service(cfg, model=PostureModel.load(model), speed=0.0)
    samples: list[Sample] = []
    t0_wall = time.monotonic()
    t0_log: float | None = None
    next_sample = 0.0
    drone_datagrams = 0

    def sample(t: float) -> None:
        nonlocal drone_datagrams
        rss, threads = _proc_status()
        samples.append(Sample(
            log_h=round((t - (t0_log or t)) / 3600, 3), wall_s=round(time.monotonic() - t0_wall, 1),
            rss_mb=round(rss, 1), tasks=len(asyncio.all_tasks()), threads=threads,
            fds=len(os.listdir("/proc/self/fd")), lines=svc.pipeline.fmt.lines,
            frames=svc.pipeline.assembler.stats.frames, commands=sum(svc.commands.values())))
        if drone is not None:
            # The stand-in keeps every datagram; that list is the benchmark's, not the daemon's.
            drone_datagrams += len(drone.received)
            drone.received.clear()

    def on_frame(frame: Any, pred: Any, posture: Any) -> None:
        nonlocal t0_log, next_sample
        if t0_log is None:
            t0_log = frame.t
        if frame.t - t0_log >= next_sample:
            sample(frame.t)
            next_sample += sample_min * 60

    svc.pipeline.listeners.append(on_frame)
    try:
        rc = await svc.run()
    finally:
        if drone is not None:
            await drone.stop()
    gc.collect()
    sample(svc.clock.now())
    status = svc.status()
    extra = {"rc": rc, "robots": {n: {k: v for k, v in r.items() if k in ("connected", "errors", "last_error")}
                                  for n, r in status["robots"].items()},
             "commands": status["commands"], "drone_datagrams": drone_datagrams,
             "skipped": status["skipped"], "incomplete_frames": status["incomplete_frames"]}
    return samples, extra


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hours", type=float, default=3.0, help="hours of log time to replay")
    ap.add_argument("--sample-min", type=float, default=10.0, help="a sample every this many log minutes")
    ap.add_argument("--model", type=Path, default=None, help="ONNX model (default: the bundled one)")
    ap.add_argument("--log", type=Path, default=None, help="replay this .uwblog instead of simulating one")
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args(argv)
    setup_logging("console", "error")
    with tempfile.TemporaryDirectory() as d:
        log = args.log
        if log is None:
            log = Path(d) / "soak.uwblog"
            t = time.monotonic()
            n = make_long_log(log, args.hours, args.seed)
            print(f"simulated {n} lines ({args.hours:g} h) in {time.monotonic() - t:.1f} s", file=sys.stderr)
        with open(os.devnull, "w") as devnull, contextlib.redirect_stdout(devnull):  # the console robot
            samples, extra = asyncio.run(soak(log, args.sample_min, args.model))
    print(f"{'log h':>6} {'wall s':>7} {'RSS MB':>7} {'tasks':>5} {'thr':>4} {'fds':>4} {'lines':>9} "
          f"{'frames':>8} {'cmds':>8}")
    for s in samples:
        print(f"{s.log_h:6.2f} {s.wall_s:7.1f} {s.rss_mb:7.1f} {s.tasks:5d} {s.threads:4d} {s.fds:4d} "
              f"{s.lines:9d} {s.frames:8d} {s.commands:8d}")
    warm = samples[min(2, len(samples) - 1):-1] or samples  # after warm-up, before the shutdown sample
    rss = [s.rss_mb for s in warm]
    span_h = max(1e-9, warm[-1].log_h - warm[0].log_h)
    summary = {
        "hours": samples[-1].log_h, "wall_s": samples[-1].wall_s,
        "lines_per_s": round(samples[-1].lines / max(1e-9, samples[-1].wall_s)),
        "rss_mb_first": samples[0].rss_mb, "rss_mb_after_warmup": rss[0], "rss_mb_max": max(rss),
        "rss_mb_last": rss[-1], "rss_growth_mb_per_log_h": round((rss[-1] - rss[0]) / span_h, 2),
        "tasks_min": min(s.tasks for s in warm), "tasks_max": max(s.tasks for s in warm),
        "threads_min": min(s.threads for s in warm), "threads_max": max(s.threads for s in warm),
        "fds_min": min(s.fds for s in warm), "fds_max": max(s.fds for s in warm),
        **extra, "samples": [asdict(s) for s in samples],
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
