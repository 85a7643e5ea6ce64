"""SIGTERM -> exit of a real ``uwbposed run`` whose robots are both failing: a stand-in Tello that
refuses SDK mode (``error`` to ``command``) and a ``zenoh`` robot whose router is unreachable
(a closed port on 127.0.0.1). Shutdown retries each robot's connect once within the shutdown's
one budget; the exit must still come within 2 s of the signal.

    .venv/bin/python benchmarks/shutdown_refusing.py --runs 5

Prints each run's SIGTERM -> exit time and the robots' shutdown events, and a JSON summary last.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

from uwbposed.devtools.standins import StandInTello

PTY = {"bytesize": 8, "parity": "N", "stopbits": 1}  # Linux ptys refuse 7 data bits


def closed_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port  # closed again on return: connects to it are refused


async def one_run(tmp: Path, wait_s: float) -> dict[str, Any]:
    async with StandInTello(answers={"command": "error"}) as drone:
        master, slave = os.openpty()
        link = tmp / "uwb"
        link.symlink_to(os.ttyname(slave))
        cfg: dict[str, Any] = {
            "source": {"serial": {"port": str(link), **PTY}},
            "control": {"enabled": False},
            "robots": [
                {"name": "drone", "type": "tello", "local_port": 0, "host": "127.0.0.1", "port": drone.port,
                 "state_port": None},
                {"name": "postures", "type": "zenoh", "connect": [f"tcp/127.0.0.1:{closed_tcp_port()}"]},
            ],
        }
        (tmp / "c.yaml").write_text(yaml.safe_dump(cfg))
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "uwbposed", "--log-format", "json", "run", "--config", str(tmp / "c.yaml"),
            stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE)
        try:
            await asyncio.sleep(wait_s)  # both robots fail their connects and retry meanwhile
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            _, err = await asyncio.wait_for(proc.communicate(), 15)
            exit_s = time.monotonic() - t0
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
            os.close(master)
            os.close(slave)
    events = [json.loads(x) for x in err.decode().splitlines() if x.startswith("{")]
    shutdown = [f"{e.get('robot', e.get('task', ''))}: {e['event']} {e.get('error', '')}".strip() for e in events
                if e["event"].startswith(("robot_shutdown", "shutdown_"))]
    return {"exit_s": exit_s, "rc": proc.returncode, "shutdown": shutdown}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--wait", type=float, default=3.0, help="seconds from start to SIGTERM")
    args = ap.parse_args(argv)
    results = []
    for i in range(args.runs):
        with tempfile.TemporaryDirectory() as d:
            r = asyncio.run(one_run(Path(d), args.wait))
        results.append(r)
        print(f"run {i + 1}: SIGTERM->exit {r['exit_s'] * 1000:.0f} ms rc {r['rc']}", file=sys.stderr)
        for line in r["shutdown"]:
            print(f"    {line}", file=sys.stderr)
    times = [r["exit_s"] * 1000 for r in results]
    print(json.dumps({"sigterm_exit_ms": [round(t) for t in times], "median_ms": round(statistics.median(times)),
                      "max_ms": round(max(times)), "exit_codes": [r["rc"] for r in results]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
