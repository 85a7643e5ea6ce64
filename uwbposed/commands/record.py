"""``uwbposed record``: the serial stream into a .uwblog, with a live count of lines and pairs."""

from __future__ import annotations

import argparse
import asyncio
import sys
from typing import TextIO

from uwbposed import outputs
from uwbposed.clock import WallClock
from uwbposed.config import ConfigError, serial_options
from uwbposed.exits import EX_CANTCREAT, EX_IOERR, EX_USAGE, report
from uwbposed.outputs import OutputError
from uwbposed.signals import on_stop_signals
from uwbposed.sources.serial import SerialSource, SourceLost
from uwbposed.types import check_class_name, check_wearer_name
from uwbposed.uwblog import UwblogWriter, header_problem

REDRAW_S = 0.25  # the live count's redraw period: readable, and no terminal output at the line rate


async def open_serial(args: argparse.Namespace, out: TextIO) -> tuple[SerialSource, WallClock] | int:
    """The serial port of a command line's options (``uwbposed.cli.common.add_serial_args``),
    opened, and the clock it reads on; or the exit code, the error printed on ``out``."""
    try:
        cfg = serial_options(args)
    except ConfigError as e:
        return report(e, out)
    clock = WallClock()
    port = SerialSource(cfg, clock, settings_from="cli")
    try:
        await port.open()
    except SourceLost as e:
        return report(e, out)
    return port, clock


async def record(args: argparse.Namespace, out: TextIO | None = None) -> int:
    out = out or sys.stderr  # (looked up now: the one of the call, not of the import)
    header = {"port": args.port}
    if getattr(args, "format", None):
        header["format"] = args.format  # how replay, train and enroll read the lines again
    if args.gate_port:
        header["gate"] = args.gate_port
    if args.label:
        header["label"] = args.label
    if args.wearer:
        header["wearer"] = args.wearer
    for key, value in header.items():  # before anything is opened
        problem = header_problem(key, value)
        if problem is None and key in ("label", "wearer"):
            try:  # what train and enroll will take
                (check_class_name if key == "label" else check_wearer_name)(value)
            except ValueError as e:
                problem = str(e)
        if problem is not None:
            print(f"error: --{key}: {problem}", file=out)
            return EX_USAGE
    try:
        outputs.check(args.output, getattr(args, "force", False))
    except OutputError as e:
        print(f"error: --output {e}", file=out)
        return EX_CANTCREAT
    opened = await open_serial(args, out)
    if isinstance(opened, int):
        return opened
    port, clock = opened
    try:
        writer = UwblogWriter(args.output, header, force=getattr(args, "force", False))
    except OutputError as e:
        await port.close()
        print(f"error: --output {e}", file=out)
        return EX_CANTCREAT
    except OSError as e:
        await port.close()
        print(f"error: --output {args.output}: {e.strerror or e}", file=out)
        return EX_CANTCREAT
    fmt = port.config.line_format()
    pairs: dict[tuple[int, int], int] = {}
    stop = asyncio.Event()
    start = clock.now()
    end = start + args.duration if args.duration else None
    rc = 0
    with writer as w, on_stop_signals(stop.set):

        def draw() -> None:
            print(f"\r{clock.now() - start:6.1f} s  lines {w.lines}  pairs {len(pairs)}  "
                  f"skipped {sum(fmt.skipped.values())}", end="", file=out, flush=True)

        async def pump() -> None:
            drawn = float("-inf")
            async for lines in port.chunks():
                for line in lines:
                    w.write(line.t, line.text)
                    s = fmt.parse(line.t, line.text)
                    if s is not None:
                        pairs[(s.a, s.b)] = pairs.get((s.a, s.b), 0) + 1
                w.flush()
                if clock.now() - drawn >= REDRAW_S:
                    drawn = clock.now()
                    draw()

        task = asyncio.create_task(pump())
        stopper = asyncio.create_task(stop.wait())
        timeout = None if end is None else max(0.0, end - clock.now())
        await asyncio.wait({task, stopper}, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
        for t in (task, stopper):
            t.cancel()
        results = await asyncio.gather(task, stopper, return_exceptions=True)
        draw()  # the final count
        if isinstance(results[0], SourceLost | OSError):
            # The port went away, or writing the file failed (disk full): say so, exit non-zero;
            # what was written so far is kept.
            error = results[0]
            where = "" if isinstance(error, SourceLost) else f"--output {args.output}: "
            print(f"\nerror: {where}{error.strerror or error}", file=out)
            rc = EX_IOERR
        await port.close()
        gate = f"; gate {port.gate.name}: {port.gate.stats.releases} cycles released" if port.gate else ""
        print(f"\nwrote {args.output}: {w.lines} lines, pairs {sorted(pairs)}{gate}", file=out)
    return rc
