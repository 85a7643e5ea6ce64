"""Where the live path's time goes, in one process: pty write -> ... -> stand-in Tello.

    .venv/bin/python benchmarks/live_breakdown.py [--level info] [--trials 60]

The daemon's Service (pty source read paced at 15 Hz, tello robot, n=k=1 and no hold as in
``uwbposed bench``) runs in this process with a few stages wrapped to stamp the first time they
see the frame that changes the posture: the paced read, the pipeline's feed, the model stream, the
onnxruntime call, the mailbox, the Tello send, the stand-in's arrival. As in the bench, each frame's
lines are written just before its tick; prints the time from that tick (the frame complete) to
each stage, p50 and p90.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from uwbposed.config import parse_config
from uwbposed.devtools import bench
from uwbposed.devtools.standins import StandInTello
from uwbposed.logs import setup_logging
from uwbposed.model import DEFAULT_MODEL, ModelStream, PostureModel
from uwbposed.pipeline import Pipeline
from uwbposed.robots import tello
from uwbposed.robots.runner import PostureMailbox
from uwbposed.service import Service
from uwbposed.sources.serial import SerialLines

marks: dict[str, float] = {}


def stamp(name: str, fn: Callable[..., Any], when: Callable[..., bool] = lambda *a: True) -> Callable[..., Any]:
    def wrapped(*args: Any) -> Any:
        if when(*args):
            marks.setdefault(name, time.monotonic())
        return fn(*args)
    return wrapped


def install() -> None:
    feed = Pipeline.feed

    async def stamped_feed(self: Pipeline, lines: Any, read_until: float | None = None) -> None:
        marks.setdefault("feed", time.monotonic())
        await feed(self, lines, read_until)

    Pipeline.feed = stamped_feed  # type: ignore[method-assign]
    SerialLines._read_available = stamp("read", SerialLines._read_available)  # type: ignore[method-assign]
    ModelStream.push_many = stamp("model stream", ModelStream.push_many, lambda s, f: bool(f))  # type: ignore[method-assign]
    PostureModel.predict_features = stamp("onnxruntime", PostureModel.predict_features)  # type: ignore[method-assign]
    PostureMailbox.put = stamp("mailbox", PostureMailbox.put,  # type: ignore[method-assign]
                               lambda mb, p, now: mb.posture is None or mb.posture.state != p.state)
    tello.TelloRobot._send = stamp("tello send", tello.TelloRobot._send)  # type: ignore[method-assign]


async def run(trials: int) -> None:
    x, y = "left", "right"
    lines = {p: bench._posture_lines(p) for p in (x, y, "standby")}
    master, slave = os.openpty()
    async with StandInTello() as drone:
        cfg = parse_config({
            "source": {"serial": {"port": os.ttyname(slave), "bytesize": 8, "parity": "N", "stopbits": 1}},
            "posture": {"n": 1, "k": 1, "k_exit": 1, "min_confidence": 0.0, "hold_s": 0.0, "long_hold_s": 0.0},
            "robots": [{"name": "drone", "type": "tello", "local_port": 0, "host": "127.0.0.1", "port": drone.port,
                        "state_port": None}],
        })
        svc = Service(cfg, model=PostureModel.load(DEFAULT_MODEL))
        task = asyncio.create_task(svc.run())
        for _ in range(400):  # the robot's first datagram: the daemon is up
            if drone.received:
                break
            await asyncio.sleep(0.05)
        for _ in range(round(bench.STANCE_SETTLE_S * 15)):  # standby first: the robots wait for one
            await bench._next_tick()
            os.write(master, "".join(s + "\r\n" for s in lines["standby"]).encode())
        cmd: dict[str, str] = {}
        window = bench._feature_window(DEFAULT_MODEL)
        for p in (x, y):
            for _ in range(window + 6):  # a full feature window of it, then a few setpoints
                await bench._next_tick()
                os.write(master, "".join(s + "\r\n" for s in lines[p]).encode())
            cmd[p] = drone.received[-1].text
        rows = []
        current = x
        period, offset = 1.0 / 15.0, time.time() - time.monotonic()
        stages = ("read", "feed", "model stream", "onnxruntime", "mailbox", "tello send")
        for _ in range(trials):
            seen, got, tick = len(drone.received), None, 0.0
            for _ in range(60):  # frames of the new posture until its command (a 2 s window: ~1 s)
                await bench._next_tick(margin=-bench.WRITE_LEAD_S)
                marks.clear()
                wrote = time.monotonic()
                os.write(master, "".join(s + "\r\n" for s in lines[current]).encode())
                tick = (math.floor((wrote + offset) / period) + 1) * period - offset
                got = await bench._arrival(drone, seen, cmd[current], period - bench.WRITE_LEAD_S + 0.02)
                if got is not None:
                    break
            if got is not None and all(k in marks for k in stages):
                arrived = bench._arrived_unix(got, offset) - offset  # the kernel's receive stamp
                rows.append([marks[k] - tick for k in stages] + [arrived - tick, got.t - tick])
            current = y if current == x else x
        svc.stop_event.set()
        await task
    os.close(master)
    os.close(slave)
    if not rows:
        raise SystemExit("no posture change was timed")
    names = ("-> paced read", "-> Pipeline.feed", "-> ModelStream.push_many", "-> onnxruntime run", "-> mailbox.put",
             "-> TelloRobot._send", "-> arrival at stand-in", "-> stand-in handles it")
    a = np.array(rows) * 1e6
    print(f"{len(a)} changes; load average {os.getloadavg()[0]:.1f}; µs from the frame's tick (its lines "
          f"written {bench.WRITE_LEAD_S * 1e3:g} ms before)")
    for name, col in zip(names, a.T, strict=True):
        print(f"{name:28s} p50 {np.percentile(col, 50):7.0f}   p90 {np.percentile(col, 90):7.0f}"
              f"   max {col.max():7.0f}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--level", default="info", choices=("debug", "info", "warning", "error"))
    ap.add_argument("--trials", type=int, default=20)
    args = ap.parse_args()
    setup_logging("json", args.level)
    install()
    asyncio.run(run(args.trials))


if __name__ == "__main__":
    main()
