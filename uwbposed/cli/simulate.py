"""``uwbposed simulate``: a simulated listener log for a posture script."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from uwbposed.exits import EX_USAGE


def add_commands(sub: Any) -> None:
    p = sub.add_parser("simulate", help="write a simulated .uwblog for a posture script")
    p.add_argument("script", help='e.g. "standby:4,takeoff:3,up:4,land:3"')
    p.add_argument("--output", required=True, type=Path)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--wearer", default=None, help="use one measured wearer's geometry (person1..person4)")
    p.add_argument("--body-scale", type=float, default=1.0)
    p.add_argument("--garbage", type=float, default=0.005, help="fraction of garbage lines")
    p.add_argument("--dropout", type=float, default=0.02, help="fraction of missing exchanges")
    p.add_argument("--outliers", type=float, default=0.01, help="fraction of outlier distances")
    p.add_argument("--link-drops", type=float, default=0.0, help="short link drop-outs per second")
    p.set_defaults(func=cmd_simulate)


def cmd_simulate(args: argparse.Namespace) -> int:
    from uwbposed.devtools.simulate import SimOptions, parse_script, simulate

    try:
        segs = parse_script(args.script)
    except ValueError as e:
        print(f"error: script: {e}", file=sys.stderr)
        return EX_USAGE
    opts = SimOptions(seed=args.seed, wearer=args.wearer, body_scale=args.body_scale, garbage_rate=args.garbage,
                      dropout_rate=args.dropout, outlier_rate=args.outliers, link_drop_rate=args.link_drops)
    info = simulate(segs, args.output, opts)
    dur = info["end"] - info["start"]
    print(f"wrote {args.output}: {info['lines']} lines, {dur:.1f} s, {len(segs)} segments")
    return 0
