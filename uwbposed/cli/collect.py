"""``uwbposed collect``: a guided recording of a vocabulary of one's own (:mod:`uwbposed.commands.collect`)."""

from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path
from typing import Any

from uwbposed.cli.common import add_serial_args, examples
from uwbposed.exits import EX_USAGE
from uwbposed.frames import DEFAULT_RATE_HZ


def add_commands(sub: Any) -> None:
    from uwbposed.cli.train import _nodes
    from uwbposed.training.dataset import BODY_NODES

    p = sub.add_parser(
        "collect", help="record your own postures, guided, one labelled .uwblog per posture and take",
        description="Walk the wearer through each posture in turn (a prompt, a countdown, a progress bar of the "
                    "complete frames, re-record on request) and write one labelled recording per posture and "
                    "take, <output>/<wearer>/<posture>-<n>.uwblog; collecting again adds takes. Then train on "
                    "the folder (uwbposed train --data OUTPUT) and map the new classes in a config "
                    "(docs/vocabulary.md). Any names will do: lower-case letters, digits and _.",
        epilog=examples("uwbposed collect --postures standby,climb,land --seconds 5 --takes 3 --port /dev/ttyACM0 "
                        "--gate-port /dev/ttyACM1 --wearer ann --output rec/",
                        "uwbposed train --data rec/ --output models/mine.onnx"))
    p.add_argument("--postures", required=True, help="comma-separated posture names, in the order to record them")
    p.add_argument("--seconds", type=float, default=5.0, help="seconds of each take")
    p.add_argument("--takes", type=int, default=1, help="rounds through the postures (each posture this many takes)")
    p.add_argument("--countdown", type=float, default=2.0, help="countdown before each take (s)")
    p.add_argument("--wearer", required=True, help="who wears the nodes (# wearer: header, and their folder)")
    p.add_argument("--output", required=True, type=Path, help="the folder of recordings (made if missing)")
    body = ",".join(map(str, BODY_NODES))
    p.add_argument("--nodes", type=_nodes, default=BODY_NODES,
                   help=f"the worn node ids whose pairs make a complete frame (default {body})")
    p.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ, help="frame rate of the frame count (Hz)")
    add_serial_args(p, required=True)
    p.set_defaults(func=cmd_collect)


def cmd_collect(args: argparse.Namespace) -> int:
    if not 0.5 <= args.seconds <= 600:
        print("error: --seconds must be between 0.5 and 600", file=sys.stderr)
        return EX_USAGE
    if not 1 <= args.takes <= 100:
        print("error: --takes must be between 1 and 100", file=sys.stderr)
        return EX_USAGE
    from uwbposed.commands.collect import collect

    try:
        return asyncio.run(collect(args, sys.stdin, sys.stdout))
    except KeyboardInterrupt:
        print("\ninterrupted; collection aborted (recordings kept so far stay on disk)", file=sys.stderr)
        return 130
