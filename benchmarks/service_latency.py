"""The service's safety figures, end to end: override latency, stall-to-hover, SIGTERM-to-exit.

A real ``uwbposed run`` subprocess reads a pseudo-terminal fed with simulated TIERS lines in
real time and flies the project's stand-in Tello on 127.0.0.1 (``uwbposed.devtools.standins``). Measured
at the stand-in, on its arrival times:

- override: the operator's ``hover`` over the control socket (the same request ``uwbposed ctl``
  sends) -> the first ``rc 0 0 0 0`` datagram, while the wearer holds ``up``; ``--overrides``
  times, each followed by ``resume`` and motion again;
- stall: the last line written to the pty -> the first hover datagram after it (the robot's
  ``stall_s`` is 0.5 s; the runner ticks at ``rate_hz``);
- shutdown: SIGTERM -> the process has exited (and its last datagram, which must be safe).

    .venv/bin/python benchmarks/service_latency.py --overrides 20 --runs 3

Also times the ``uwbposed ctl status`` command itself (a Python start-up). Prints a line per run
and a JSON summary as the last line; ``--markdown`` prints the table of docs/service.md instead of
the JSON.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

from uwbposed.components.control import request
from uwbposed.devtools.simulate import SimOptions, parse_script, simulate
from uwbposed.devtools.standins import StandInTello
from uwbposed.uwblog import open_uwblog

HOVER = "rc 0 0 0 0"
PTY = {"bytesize": 8, "parity": "N", "stopbits": 1}  # Linux ptys refuse 7 data bits


class Pty:
    def __init__(self, link: Path) -> None:
        self.master, self._slave = os.openpty()
        os.set_blocking(self.master, False)
        link.symlink_to(os.ttyname(self._slave))
        self.last_write = 0.0

    def write(self, data: bytes) -> None:
        try:
            os.write(self.master, data)
        except BlockingIOError:
            return  # nobody reading: dropped, as on a real port
        self.last_write = time.monotonic()

    def close(self) -> None:
        os.close(self.master)
        os.close(self._slave)


def script_lines(script: str) -> list[tuple[float, bytes]]:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "s.uwblog"
        simulate(parse_script(script), p, SimOptions(seed=11))
        lines = list(open_uwblog(p).lines())
    return [(ln.t - lines[0].t, ln.text.encode() + b"\r\n") for ln in lines]


async def feed(pty: Pty, lines: list[tuple[float, bytes]], stop: asyncio.Event) -> None:
    start = asyncio.get_running_loop().time()
    for t, data in lines:
        if stop.is_set():
            return
        delay = start + t - asyncio.get_running_loop().time()
        if delay > 0:
            await asyncio.sleep(delay)
        pty.write(data)


async def eventually(cond: Any, timeout_s: float) -> None:
    for _ in range(int(timeout_s / 0.002)):
        if cond():
            return
        await asyncio.sleep(0.002)
    raise TimeoutError(f"not true after {timeout_s} s")


async def one_run(model: Path | None, overrides: int, tmp: Path) -> dict[str, Any]:
    async with StandInTello() as drone:
        link = tmp / "uwb"
        link.unlink(missing_ok=True)
        pty = Pty(link)
        sock = tmp / "ctl.sock"
        cfg: dict[str, Any] = {
            "source": {"serial": {"port": str(link), **PTY}},
            "control": {"socket": str(sock)},
            "robots": [{"name": "drone", "type": "tello", "local_port": 0, "host": "127.0.0.1", "port": drone.port,
                        "state_port": None}],
            "log": {"level": "warning"},
        }
        if model is not None:
            cfg["model"] = str(model)
        (tmp / "c.yaml").write_text(yaml.safe_dump(cfg))
        proc = await asyncio.create_subprocess_exec(sys.executable, "-m", "uwbposed", "run", "--config",
                                                    str(tmp / "c.yaml"), stdout=asyncio.subprocess.DEVNULL,
                                                    stderr=asyncio.subprocess.DEVNULL)
        stop_feed = asyncio.Event()
        feeder: asyncio.Task[None] | None = None
        try:
            await eventually(lambda: drone.commands("command") and sock.exists(), 30)
            feeder = asyncio.create_task(feed(pty, script_lines("standby:6,takeoff:3,up:600"), stop_feed))
            moving = f"rc 0 0 {40} 0"
            await eventually(lambda: moving in drone.commands("rc"), 30)
            lat: list[float] = []
            for _ in range(overrides):
                await eventually(lambda: drone.received[-1].text == moving, 10)
                n = len(drone.received)
                t0 = time.monotonic()
                await asyncio.to_thread(request, sock, "hover")
                await eventually(lambda n=n: any(r.text == HOVER for r in drone.received[n:]), 2)
                first = next(r for r in drone.received[n:] if r.text == HOVER)
                lat.append(first.t - t0)
                await asyncio.sleep(0.3)
                await asyncio.to_thread(request, sock, "resume")
            await eventually(lambda: drone.received[-1].text == moving, 10)
            stop_feed.set()
            await feeder
            n = len(drone.received)
            await eventually(lambda: any(r.text == HOVER for r in drone.received[n:]), 3)
            stall = next(r for r in drone.received[n:] if r.text == HOVER).t - pty.last_write
            await asyncio.sleep(0.3)
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            rc = await asyncio.wait_for(proc.wait(), 10)
            exit_s = time.monotonic() - t0
        finally:
            stop_feed.set()
            if feeder is not None:
                feeder.cancel()
                await asyncio.gather(feeder, return_exceptions=True)
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
            pty.close()
        return {"override_s": lat, "stall_to_hover_s": stall, "sigterm_exit_s": exit_s, "rc": rc,
                "last_datagram": drone.received[-1].text}


def ctl_cli_time(n: int = 5) -> float:
    """Wall time of `uwbposed ctl status` against no daemon (its Python start-up and imports)."""
    import subprocess

    times = []
    for _ in range(n):
        t = time.monotonic()
        subprocess.run([sys.executable, "-m", "uwbposed", "ctl", "status", "--socket", "/nonexistent.sock"],
                       capture_output=True, check=False)
        times.append(time.monotonic() - t)
    return statistics.median(times)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--overrides", type=int, default=10, help="hover/resume cycles per run")
    ap.add_argument("--model", type=Path, default=None, help="ONNX model (default: the bundled one)")
    ap.add_argument("--markdown", action="store_true", help="print the figures as docs/service.md's table")
    args = ap.parse_args(argv)
    results = []
    for i in range(args.runs):
        with tempfile.TemporaryDirectory() as d:
            r = asyncio.run(one_run(args.model, args.overrides, Path(d)))
        results.append(r)
        ov = r["override_s"]
        print(f"run {i + 1}: override median {statistics.median(ov) * 1000:.1f} ms max {max(ov) * 1000:.1f} ms; "
              f"stall->hover {r['stall_to_hover_s'] * 1000:.0f} ms; SIGTERM->exit {r['sigterm_exit_s'] * 1000:.0f} ms "
              f"rc {r['rc']}; last datagram {r['last_datagram']!r}", file=sys.stderr)
    ov = sorted(x for r in results for x in r["override_s"])
    summary = {
        "override_ms": {"n": len(ov), "median": round(statistics.median(ov) * 1000, 2),
                        "p95": round(ov[int(0.95 * (len(ov) - 1))] * 1000, 2), "max": round(ov[-1] * 1000, 2)},
        "stall_to_hover_ms": [round(r["stall_to_hover_s"] * 1000) for r in results],
        "sigterm_exit_ms": [round(r["sigterm_exit_s"] * 1000) for r in results],
        "exit_codes": [r["rc"] for r in results], "last_datagrams": [r["last_datagram"] for r in results],
        "ctl_cli_s": round(ctl_cli_time(), 3),
    }
    print(markdown(summary) if args.markdown else json.dumps(summary))
    return 0


def _span(values: list[int]) -> str:
    return f"{min(values)}–{max(values)}" if min(values) != max(values) else str(values[0])


def markdown(summary: dict[str, Any]) -> str:
    """The summary as docs/service.md's table of the service's safety figures."""
    ov, runs = summary["override_ms"], len(summary["exit_codes"])
    codes = ", ".join(sorted({str(c) for c in summary["exit_codes"]}))
    last = ", ".join(sorted({f"`{d}`" for d in summary["last_datagrams"]}))
    rows = [
        (f"operator `hover` → the drone's `rc 0 0 0 0` ({ov['n']} requests)",
         f"median {ov['median']:.1f} ms, p95 {ov['p95']:.1f} ms, max {ov['max']:.1f} ms"),
        (f"last line written → hover datagram ({runs} runs)", f"{_span(summary['stall_to_hover_ms'])} ms"),
        (f"SIGTERM → process exited ({runs} runs)", f"{_span(summary['sigterm_exit_ms'])} ms, exit {codes}, "
                                                   f"last datagram {last}"),
        ("`uwbposed ctl status` (its Python start-up)", f"{summary['ctl_cli_s']:.2f} s"),
    ]
    return "\n".join(["| figure | value |", "|---|---|", *(f"| {a} | {b} |" for a, b in rows)])


if __name__ == "__main__":
    raise SystemExit(main())
