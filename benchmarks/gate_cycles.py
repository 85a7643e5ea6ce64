"""The ToF gate against the stand-in of both boards: how fast the cycles come through it.

Node 1 (``StandInToF``, on a pty) releases one cycle of simulated listener lines only after it
reads an ``s``; the gate (``SerialSource`` with ``gate``) feeds it. Prints the cycles released,
the time a cycle (the simulated cycles are ~76 ms of lines: a gate that made node 1 wait would
add its 100 ms waits), node 1's waits and resets, the gate's counters, and the bytes left
unread in node 1's UART.

    .venv/bin/python benchmarks/gate_cycles.py --cycles 100
"""

from __future__ import annotations

import argparse
import asyncio
import json
import tempfile
import time
from pathlib import Path

from uwbposed.clock import WallClock
from uwbposed.config import SerialConfig
from uwbposed.devtools.simulate import CYCLE_S, SimOptions, parse_script, simulate
from uwbposed.devtools.standins import StandInToF
from uwbposed.sources.serial import SerialSource
from uwbposed.uwblog import open_uwblog


def cycles_of(path: Path) -> list[list[tuple[float, str]]]:
    lines = list(open_uwblog(path).lines())
    out: dict[int, list[tuple[float, str]]] = {}
    for ln in lines:
        k = int((ln.t - lines[0].t) // CYCLE_S)
        out.setdefault(k, []).append((ln.t - lines[0].t - k * CYCLE_S, ln.text))
    return [out[k] for k in sorted(out)]


async def run(n: int, tmp: Path) -> dict[str, object]:
    simulate(parse_script(f"standby:{n * CYCLE_S + 2:.1f}"), tmp / "sim.uwblog", SimOptions(seed=1))
    tof = StandInToF(tmp / "uwb", tmp / "node1", cycles_of(tmp / "sim.uwblog"))
    node1 = asyncio.create_task(tof.run())
    cfg = SerialConfig.model_validate({"port": str(tmp / "uwb"), "bytesize": 8, "parity": "N", "stopbits": 1,
                                       "gate": {"port": str(tmp / "node1")}})
    source = SerialSource(cfg, WallClock())
    t0 = time.monotonic()
    await source.open()
    lines = 0
    try:
        async for chunk in source.chunks():
            lines += len(chunk)
            if tof.released >= n:
                break
        took = time.monotonic() - t0
        assert source.gate is not None
        stats = source.gate.status()
        pending = tof.node1.pending()
    finally:
        await source.close()
        node1.cancel()
        await asyncio.gather(node1, return_exceptions=True)
        tof.close()
    return {"cycles": tof.released, "seconds": round(took, 3), "ms_per_cycle": round(took / tof.released * 1000, 1),
            "lines": lines, "node1_waits": tof.waits, "node1_resets": tof.resets, "gate": stats,
            "unread_in_node1": pending}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycles", type=int, default=100)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        print(json.dumps(asyncio.run(run(args.cycles, Path(d)))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
