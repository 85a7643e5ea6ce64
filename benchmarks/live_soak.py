"""Live soak: a real ``uwbposed run`` reading a pty at the firmware's rate for minutes; flat?

    .venv/bin/python benchmarks/live_soak.py --minutes 20 [--replug-every 5]

The daemon reads a pseudo-terminal through a symlink (the udev name) paced at 15 Hz and drives
the stand-in Tello on 127.0.0.1, as under systemd (JSON logs, stats every minute). This process
writes TIERS lines at the real rate (18 per 76 ms, each pair at ~13 Hz) and, every
``--replug-every`` minutes, unplugs the pty for 2 s and plugs a new one (the daemon reconnects).
Every minute it samples the daemon's RSS, open fds, threads and CPU; at the end it compares the
frames the daemon made (its own ``stats`` log line) with 15 per second of input. Prints a table
and a JSON summary as the last line.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

from uwbposed.devtools import bench
from uwbposed.devtools.standins import StandInListener, StandInTello
from uwbposed.model import DEFAULT_MODEL


def sample(pid: int) -> dict[str, Any]:
    threads = len(list(Path(f"/proc/{pid}/task").iterdir()))
    fds = len(list(Path(f"/proc/{pid}/fd").iterdir()))
    return {"rss_mb": round(bench._rss_mb(pid), 1), "fds": fds, "threads": threads, "cpu_ns": bench._cpu_ns(pid)}


async def run(minutes: float, replug_every: float) -> dict[str, Any]:
    work = Path(tempfile.mkdtemp(prefix="uwbposed-live-soak-"))
    link = work / "uwb-listener"
    pty = StandInListener(link)
    cycle = bench._tiers_cycle(bench._posture_lines("standby"))
    async with StandInTello() as drone:
        cfg = work / "daemon.yaml"
        bench._daemon_config(cfg, str(link), DEFAULT_MODEL.resolve(), bench._tello(drone.port))
        c = yaml.safe_load(cfg.read_text())
        c["source"]["serial"].update({"stall_timeout_s": 2.0, "reconnect_min_s": 0.2, "reconnect_max_s": 1.0})
        c["log"]["stats_interval_s"] = 60.0
        cfg.write_text(yaml.safe_dump(c))
        err_path = work / "daemon.stderr"
        with err_path.open("wb") as err:
            proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "uwbposed", "run", "--config", str(cfg),
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err)
        # The daemon is up once its robot's first datagram arrives (the stand-in has no event).
        while not drone.received:  # noqa: ASYNC110
            await asyncio.sleep(0.05)
        rows: list[dict[str, Any]] = []
        start = time.perf_counter()
        next_t, n, fed_s = start, 0, 0.0
        next_sample, next_replug = start, start + replug_every * 60 if replug_every else float("inf")
        last = sample(proc.pid)
        last_t = start
        try:
            while next_t - start < minutes * 60:
                now = time.perf_counter()
                if now >= next_replug:
                    pty.unplug()
                    await asyncio.sleep(2.0)
                    pty.plug()
                    next_replug += replug_every * 60
                    next_t = time.perf_counter()
                    continue
                if now >= next_sample:
                    s = sample(proc.pid)
                    cpu = (s["cpu_ns"] - last["cpu_ns"]) / max(1e-9, (now - last_t)) / 1e7
                    rows.append({"minute": round((now - start) / 60, 1),
                                 **{k: s[k] for k in ("rss_mb", "fds", "threads")},
                                 "cpu_percent": round(cpu, 2) if rows else None})
                    last, last_t = s, now
                    next_sample += 60.0
                if pty.master is not None:
                    pty.write("".join(x + "\r\n" for x in cycle[n % len(cycle)]).encode())
                n += 1
                fed_s += 0.076 / len(cycle)
                next_t += 0.076 / len(cycle)
                await asyncio.sleep(max(0.0, next_t - time.perf_counter()))
            await asyncio.sleep(61.0)  # one more stats line, after the input stopped
        finally:
            with contextlib.suppress(ProcessLookupError):
                proc.terminate()
            rc = await proc.wait()
            pty.unplug()
    stats = [json.loads(x) for x in err_path.read_text().splitlines() if '"event": "stats"' in x]
    events = [json.loads(x)["event"] for x in err_path.read_text().splitlines() if x.startswith("{")]
    frames = stats[-1]["frames"] if stats else None
    incomplete = stats[-1]["incomplete_frames"] if stats else None
    return {"minutes": minutes, "lines_written": n, "input_s": round(fed_s, 1), "frames": frames,
            "frames_expected_about": round(fed_s * 15), "incomplete_frames": incomplete,
            "source_lost": events.count("source_lost"), "source_back": events.count("source_back"),
            "exit_code": rc, "samples": rows, "stderr": str(err_path)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=20.0)
    ap.add_argument("--replug-every", type=float, default=5.0, help="minutes between unplug/replug (0: never)")
    args = ap.parse_args()
    result = asyncio.run(run(args.minutes, args.replug_every))
    print(f"{'minute':>7} {'RSS MB':>8} {'fds':>5} {'threads':>8} {'CPU %':>7}")
    for r in result["samples"]:
        print(f"{r['minute']:7.1f} {r['rss_mb']:8.1f} {r['fds']:5d} {r['threads']:8d} {r['cpu_percent'] or '':>7}")
    print(f"frames {result['frames']} (about {result['frames_expected_about']} expected from "
          f"{result['input_s']} s of input; incomplete {result['incomplete_frames']}); "
          f"source lost/back {result['source_lost']}/{result['source_back']}; exit {result['exit_code']}")
    print(json.dumps({k: v for k, v in result.items() if k != "samples"} | {"samples": result["samples"]}))


if __name__ == "__main__":
    main()
