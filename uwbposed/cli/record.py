"""``uwbposed record``: the serial stream to a ``.uwblog``."""

from __future__ import annotations

import argparse
import asyncio
from pathlib import Path
from typing import Any

from uwbposed.cli.common import add_force, add_serial_args, examples, setup_logs


def add_commands(sub: Any) -> None:
    p = sub.add_parser("record", help="record the serial stream to a .uwblog",
                       description="Record the listener's serial lines, each with its arrival time, to a .uwblog "
                                   "(replay, dataset import and enroll read it), with a live count of lines and "
                                   "pairs.",
                       epilog=examples("uwbposed record --port /dev/ttyACM0 --output session.uwblog",
                                       "uwbposed record --port /dev/ttyACM0 --label up --wearer alice --duration 5 "
                                       "--output rec/up.uwblog"))
    add_serial_args(p, required=True)
    p.add_argument("--label", default=None, help="the posture held while recording (# label: header; enroll "
                                                 "needs it) (default: none)")
    p.add_argument("--wearer", default=None, help="who wears the nodes (# wearer: header) (default: none)")
    p.add_argument("--duration", type=float, default=None, help="seconds (default: until Ctrl-C)")
    p.add_argument("--output", required=True, type=Path, help="the .uwblog to write")
    add_force(p, "the .uwblog")
    p.set_defaults(func=cmd_record)


def cmd_record(args: argparse.Namespace) -> int:
    from uwbposed.commands.record import record

    setup_logs(args, "console", "warning")
    return asyncio.run(record(args))
