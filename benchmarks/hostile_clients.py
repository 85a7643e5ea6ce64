"""Hostile clients against a real daemon: does the operator keep control, do the robots keep streaming?

A real ``uwbposed run`` subprocess, started with a lowered descriptor limit (``--nofile``, soft and
hard: it cannot raise it), reads a pseudo-terminal fed with a simulated wearer holding ``up`` and
flies the stand-in Tello on 127.0.0.1 (``rc 0 0 40 0`` about 10 times a second), with its live view
on 127.0.0.1 and its control socket. Then, one after the other:

- baseline: the gaps between the drone's setpoints, and the operator's ``hover`` (the request
  ``uwbposed ctl`` sends) until the first ``rc 0 0 0 0`` reaches the drone;
- flood: ``--idle`` TCP connections to the live view's port that never send anything: the
  daemon's open descriptors after 2 s and after 12 s (a connection held is one descriptor; the
  kernel completes handshakes the daemon never accepted, so the client's side cannot tell),
  ``hover`` during the flood (and how many ``rc 0 0 40 0`` the drone got after it was sent), the
  daemon's log lines per 10 s, and the refusals the view counted;
- burst: ``--viewers`` event streams (``GET /api/events``) opened at once: how many got their
  ``hello``, and the longest gap between setpoints meanwhile;
- churn: ``--churn`` viewers reconnecting non-stop (open, read ``hello``, close): reconnects a
  second, the daemon's CPU, ``hover`` latency and setpoint gaps meanwhile.

    .venv/bin/python benchmarks/hostile_clients.py [--nofile 1024] [--idle 1100] [--viewers 500]
    .venv/bin/python benchmarks/hostile_clients.py --source-tree /tmp/old   # another version's daemon
    .venv/bin/python benchmarks/hostile_clients.py --nofile 4096 --max-connections 1024  # all 500 served

Prints a table and a JSON summary as the last line.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import http.client
import itertools
import json
import os
import resource
import socket
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from service_latency import HOVER, PTY, Pty, eventually, feed, script_lines

from uwbposed.components.control import request
from uwbposed.devtools import bench
from uwbposed.devtools.standins import StandInTello, free_port

MOVING = "rc 0 0 40 0"


def get_status(port: int) -> dict[str, Any]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    try:
        conn.request("GET", "/api/status")
        status: dict[str, Any] = json.loads(conn.getresponse().read())
        return status
    finally:
        conn.close()


def setpoint_gaps_ms(drone: StandInTello, since: float, until: float) -> float:
    """The longest gap between consecutive rc datagrams at the drone within [since, until]."""
    ts = [r.t for r in drone.received if r.text.startswith("rc ") and since <= r.t <= until]
    return round(max((b - a for a, b in itertools.pairwise(ts)), default=float("nan")) * 1000, 1)


async def hover(drone: StandInTello, sock: Path) -> dict[str, Any]:
    """The operator's hover: the request's round trip, the first rc 0 0 0 0 after it, and the
    moving setpoints the drone got after it was sent; then resume, and wait for motion again."""
    n = len(drone.received)
    t0 = time.monotonic()
    try:
        answer = await asyncio.to_thread(request, sock, "hover", 10.0)
        error = None if answer.get("ok") else str(answer)
    except OSError as e:
        error = f"{type(e).__name__}: {e}"
    t1 = time.monotonic()
    with contextlib.suppress(TimeoutError):
        await eventually(lambda: any(r.text == HOVER for r in drone.received[n:]), 5)
    first = next((r for r in drone.received[n:] if r.text == HOVER), None)
    moving_after = sum(1 for r in drone.received[n:] if r.text == MOVING and r.t > t0)
    out = {"request_ms": round((t1 - t0) * 1000, 1), "error": error,
           "hover_at_drone_ms": round((first.t - t0) * 1000, 1) if first else None,
           "moving_after_hover": moving_after}
    with contextlib.suppress(OSError):
        await asyncio.to_thread(request, sock, "resume", 10.0)
    with contextlib.suppress(TimeoutError):
        await eventually(lambda: drone.received[-1].text == MOVING, 10)
    return out


async def open_idle(port: int, n: int) -> list[socket.socket]:
    out = []
    loop = asyncio.get_running_loop()
    for _ in range(n):
        s = socket.socket()
        s.setblocking(False)
        try:
            await asyncio.wait_for(loop.sock_connect(s, ("127.0.0.1", port)), 2.0)
        except (OSError, TimeoutError):
            s.close()
            continue
        out.append(s)
    return out


async def viewer(port: int, hello_seen: list[int], stop: asyncio.Event | None = None) -> None:
    """An event stream: connect, ask, read until the hello; hold it open until ``stop`` (or close at once)."""
    try:
        reader, writer = await asyncio.wait_for(asyncio.open_connection("127.0.0.1", port), 5)
    except (OSError, TimeoutError):
        return
    try:
        writer.write(f"GET /api/events HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode())
        buf = b""
        async with asyncio.timeout(10):
            while b"event: hello" not in buf or not buf.split(b"event: hello", 1)[1].count(b"\n\n"):
                chunk = await reader.read(65536)
                if not chunk:
                    return
                buf += chunk
        hello_seen[0] += 1
        if stop is not None:
            await stop.wait()
    except (OSError, TimeoutError):
        pass
    finally:
        writer.close()
        with contextlib.suppress(OSError):
            await writer.wait_closed()


def log_lines(path: Path) -> int:
    return path.read_bytes().count(b"\n")


async def run(args: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))  # this process holds the flood
    port = free_port()
    async with StandInTello() as drone:
        link = tmp / "uwb"
        pty = Pty(link)
        sock = tmp / "ctl" / "control.sock"
        cfg: dict[str, Any] = {
            "source": {"serial": {"port": str(link), **PTY}},
            "control": {"socket": str(sock)},
            "ui": {"listen": f"127.0.0.1:{port}"},
            "robots": [{"name": "drone", "type": "tello", "local_port": 0, "host": "127.0.0.1", "port": drone.port,
                        "state_port": None}],
            "log": {"format": "json", "level": "info", "stats_interval_s": 3600.0},
        }
        if args.max_connections is not None:
            cfg["ui"]["max_connections"] = args.max_connections
        (tmp / "c.yaml").write_text(yaml.safe_dump(cfg))
        env = dict(os.environ)
        if args.source_tree:
            env["PYTHONPATH"] = str(args.source_tree)

        def limit() -> None:
            resource.setrlimit(resource.RLIMIT_NOFILE, (args.nofile, args.nofile))

        err_path = tmp / "daemon.stderr"
        with err_path.open("wb") as err:
            proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "uwbposed", "run", "--config", str(tmp / "c.yaml"), env=env, cwd=tmp,
                preexec_fn=limit, stdout=asyncio.subprocess.DEVNULL, stderr=err)
        stop_feed = asyncio.Event()
        feeder: asyncio.Task[None] | None = None
        out: dict[str, Any] = {"nofile": args.nofile}
        try:
            await eventually(lambda: drone.commands("command") and sock.exists(), 30)
            feeder = asyncio.create_task(feed(pty, script_lines("standby:6,takeoff:3,up:900"), stop_feed))
            await eventually(lambda: MOVING in drone.commands("rc"), 30)
            await asyncio.sleep(1.0)

            t = time.monotonic()
            await asyncio.sleep(3.0)
            out["baseline"] = {"setpoint_gap_max_ms": setpoint_gaps_ms(drone, t, time.monotonic()),
                               "fds": len(os.listdir(f"/proc/{proc.pid}/fd")), "hover": await hover(drone, sock)}

            lines0, t0 = log_lines(err_path), time.monotonic()
            idle = await open_idle(port, args.idle)
            await asyncio.sleep(2.0)
            flood: dict[str, Any] = {"connected": len(idle), "fds_2s": len(os.listdir(f"/proc/{proc.pid}/fd"))}
            flood["hover"] = await hover(drone, sock)
            await asyncio.sleep(max(0.0, t0 + 12.0 - time.monotonic()))
            flood["fds_12s"] = len(os.listdir(f"/proc/{proc.pid}/fd"))
            flood["log_lines_per_10s"] = round((log_lines(err_path) - lines0) / (time.monotonic() - t0) * 10)
            for s in idle:
                s.close()
            await asyncio.sleep(2.0)
            with contextlib.suppress(OSError, TimeoutError, ValueError):
                flood["refused"] = (await asyncio.to_thread(get_status, port))["ui"].get("refused")
            out["flood"] = flood

            seen = [0]
            stop = asyncio.Event()
            t = time.monotonic()
            viewers = [asyncio.create_task(viewer(port, seen, stop)) for _ in range(args.viewers)]
            await asyncio.sleep(4.0)
            out["burst"] = {"viewers": args.viewers, "got_hello": seen[0],
                            "setpoint_gap_max_ms": setpoint_gaps_ms(drone, t, time.monotonic())}
            stop.set()
            await asyncio.gather(*viewers)
            await asyncio.sleep(2.0)

            seen = [0]
            done = asyncio.Event()

            async def churn() -> None:
                while not done.is_set():
                    await viewer(port, seen)

            cpu0, t = bench._cpu_ns(proc.pid), time.monotonic()
            churners = [asyncio.create_task(churn()) for _ in range(args.churn)]
            await asyncio.sleep(1.0)
            hovers = [await hover(drone, sock) for _ in range(3)]
            await asyncio.sleep(1.0)
            elapsed = time.monotonic() - t
            out["churn"] = {"reconnects_per_s": round(seen[0] / elapsed, 1),
                            "daemon_cpu_percent": round((bench._cpu_ns(proc.pid) - cpu0) / elapsed / 1e7, 1),
                            "hover_request_ms": [h["request_ms"] for h in hovers],
                            "hover_at_drone_ms": [h["hover_at_drone_ms"] for h in hovers],
                            "setpoint_gap_max_ms": setpoint_gaps_ms(drone, t, time.monotonic())}
            done.set()
            await asyncio.gather(*churners)
        finally:
            stop_feed.set()
            if feeder is not None:
                feeder.cancel()
                await asyncio.gather(feeder, return_exceptions=True)
            if proc.returncode is None:
                proc.terminate()
                try:
                    await asyncio.wait_for(proc.wait(), 10)
                except TimeoutError:
                    proc.kill()
                    await proc.wait()
            pty.close()
            resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
        out["exit_code"] = proc.returncode
        events = [json.loads(x).get("event") for x in err_path.read_text(errors="replace").splitlines()
                  if x.startswith("{")]
        out["refusal_log_events"] = events.count("connections_refused")
        return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--nofile", type=int, default=1024, help="the daemon's descriptor limit, soft and hard")
    ap.add_argument("--idle", type=int, default=1100, help="idle connections of the flood")
    ap.add_argument("--viewers", type=int, default=500, help="event streams opened at once")
    ap.add_argument("--churn", type=int, default=8, help="viewers reconnecting non-stop")
    ap.add_argument("--max-connections", type=int, default=None,
                    help="the view's ui.max_connections (default: the daemon's own)")
    ap.add_argument("--source-tree", type=Path, default=None, help="run the daemon from this source tree")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        r = asyncio.run(run(args, Path(d)))
    b, f, u, c = r["baseline"], r["flood"], r["burst"], r["churn"]
    print(f"baseline: setpoint gap max {b['setpoint_gap_max_ms']} ms; hover request {b['hover']['request_ms']} ms, "
          f"at the drone {b['hover']['hover_at_drone_ms']} ms; daemon fds {b['fds']}")
    print(f"flood of {f['connected']} idle connections (limit {r['nofile']}): daemon fds {f['fds_2s']} after 2 s, "
          f"{f['fds_12s']} after 12 s; refused {f.get('refused')}; hover request {f['hover']['request_ms']} ms "
          f"({f['hover']['error'] or 'ok'}), at the drone {f['hover']['hover_at_drone_ms']} ms, "
          f"{f['hover']['moving_after_hover']} x {MOVING!r} after it; log lines per 10 s {f['log_lines_per_10s']}")
    print(f"burst of {u['viewers']} viewers: {u['got_hello']} got their hello; setpoint gap max "
          f"{u['setpoint_gap_max_ms']} ms")
    print(f"churn of {args.churn} reconnecting viewers: {c['reconnects_per_s']} reconnects/s, daemon CPU "
          f"{c['daemon_cpu_percent']} %; hover request {c['hover_request_ms']} ms, at the drone "
          f"{c['hover_at_drone_ms']} ms; setpoint gap max {c['setpoint_gap_max_ms']} ms")
    print(f"refusal log events {r['refusal_log_events']}; exit {r['exit_code']}")
    print(json.dumps(r))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
