"""CPU of reading a pty at the live line rate: the daemon's serial source vs a bare reader.

    .venv/bin/python benchmarks/serial_read_cpu.py [--seconds 8]

A child process reads the pty (mode ``paced``: ``SerialLines.chunks()`` paced at 15 Hz, as the
daemon does; ``serial``: the same at every arrival, as ``record`` does; ``bare``: ``loop.add_reader``
+ ``os.read``, split into lines) while this process writes one TIERS line every 4.2 ms (18 per
76 ms cycle, each pair at ~13 Hz). Prints the child's CPU as % of one core: what reading costs
before any parsing.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import subprocess
import sys
import time

from uwbposed.devtools.bench import _cpu_ns

LINE = b"3;2;1.55;1.55;0.00;0.00\r\n"


async def child(mode: str, port: str) -> None:
    if mode in ("serial", "paced"):
        from uwbposed.clock import WallClock
        from uwbposed.config import SerialConfig
        from uwbposed.sources.serial import SerialLines

        src = SerialLines(SerialConfig(port=port, bytesize=8, parity="N", stopbits=1, stall_timeout_s=30), WallClock(),
                          pace_hz=15.0 if mode == "paced" else None)
        await src.open()
        print("ready", flush=True)
        async for _lines in src.chunks():
            pass
    else:
        import termios
        import tty

        fd = os.open(port, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY)
        tty.setraw(fd, termios.TCSANOW)
        loop = asyncio.get_running_loop()
        buf = b""
        done = loop.create_future()

        def readable() -> None:
            nonlocal buf
            buf += os.read(fd, 4096)
            *_lines, buf = buf.split(b"\n")

        loop.add_reader(fd, readable)
        print("ready", flush=True)
        await done


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--child", nargs=2, metavar=("MODE", "PORT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        asyncio.run(child(*args.child))
        return
    for mode in ("paced", "serial", "bare", "paced", "serial", "bare"):
        master, slave = os.openpty()
        proc = subprocess.Popen([sys.executable, __file__, "--child", mode, os.ttyname(slave)], stdout=subprocess.PIPE)
        assert proc.stdout is not None
        proc.stdout.readline()
        time.sleep(0.3)
        c0, w0 = _cpu_ns(proc.pid), time.perf_counter()
        n, next_t = 0, w0
        while next_t - w0 < args.seconds:
            os.write(master, LINE)
            n += 1
            next_t += 0.076 / 18
            time.sleep(max(0.0, next_t - time.perf_counter()))
        wall = time.perf_counter() - w0
        cpu = (_cpu_ns(proc.pid) - c0) / (wall * 1e9) * 100
        print(f"{mode:7s} {n / wall:5.0f} lines/s  CPU {cpu:5.2f} % of a core  (load {os.getloadavg()[0]:.1f})")
        proc.terminate()
        proc.wait()
        os.close(master)
        os.close(slave)


if __name__ == "__main__":
    main()
