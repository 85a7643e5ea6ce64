"""``uwbposed demo`` (``make demo``): the bundled recording through the bundled model to robots."""

from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path
from typing import Any

from uwbposed.cli.common import examples, setup_logs, speed
from uwbposed.exits import EX_NOINPUT


def add_commands(sub: Any) -> None:
    p = sub.add_parser("demo", help="replay the bundled simulated recording through the bundled model to robots",
                       description="Replay the bundled simulated recording through the bundled model to the "
                                   "console robot and to a stand-in Tello on 127.0.0.1 that the demo starts; a "
                                   "line per posture change and per new command, then a summary.",
                       epilog=examples("uwbposed demo", "uwbposed demo --speed 1"))
    p.add_argument("--speed", type=speed, default=0.0, help="1 = real time, 0 = as fast as possible (default 0)")
    p.add_argument("--log", type=Path, default=None, help="another .uwblog (default: the bundled one)")
    p.set_defaults(func=cmd_demo)


def cmd_demo(args: argparse.Namespace) -> int:
    from uwbposed.commands.demo import demo_log, run_demo
    from uwbposed.model import DEFAULT_MODEL

    setup_logs(args, "console", "error")  # the demo prints its own lines; the log's end is a stall warning
    if not DEFAULT_MODEL.is_file():
        print(f"no default model at {DEFAULT_MODEL}; run `make model` first", file=sys.stderr)
        return EX_NOINPUT
    log = args.log or demo_log()
    from uwbposed.uwblog import UwblogError, open_uwblog

    try:
        open_uwblog(log)
    except OSError as e:
        print(f"error: {log}: cannot read the recording: {e.strerror or e}", file=sys.stderr)
        return EX_NOINPUT
    except UwblogError as e:
        print(f"error: {e}", file=sys.stderr)
        return EX_NOINPUT
    return asyncio.run(run_demo(args.speed, log))
