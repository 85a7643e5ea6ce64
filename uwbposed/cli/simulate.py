"""``uwbposed simulate``: a simulated listener log for a posture script, a labelled recording,
or a whole enrollment set."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from uwbposed.cli.common import add_force, examples
from uwbposed.exits import EX_CANTCREAT, EX_USAGE


def add_commands(sub: Any) -> None:
    p = sub.add_parser(
        "simulate", help="write a simulated .uwblog for a posture script, or a simulated enrollment set",
        description="Write what a listener would print for a wearer going through the postures of SCRIPT "
                    "(posture:seconds,...), from body geometry measured on real recordings; no recorded "
                    "sample is used. With --label, a labelled recording of one posture (as `uwbposed record "
                    "--label` writes), under its own name or one of yours; with --enrollment, one labelled "
                    "recording per posture into a folder, which `uwbposed enroll` takes.",
        epilog=examples('uwbposed simulate "standby:4,takeoff:3,up:4,land:3" --output demo.uwblog',
                        "uwbposed simulate up:3 --label up --wearer zoe --body person2 --output rec/up.uwblog",
                        "uwbposed simulate up:3 --label climb --wearer zoe --output rec/climb.uwblog",
                        "uwbposed simulate --enrollment 3 --wearer zoe --body person2 --output rec/",
                        "uwbposed enroll --output zoe.onnx rec/*.uwblog"))
    p.add_argument("script", nargs="?", default=None,
                   help='posture:seconds, comma-separated, e.g. "standby:4,takeoff:3,up:4,land:3" (not with '
                        "--enrollment)")
    p.add_argument("--output", required=True, type=Path,
                   help="the .uwblog to write; with --enrollment, the folder (made if missing)")
    p.add_argument("--label", default=None, metavar="POSTURE",
                   help="write a labelled recording (# label: header) of SCRIPT's one posture: its name, or a "
                        "class of your own that its geometry stands in for (up:5 --label climb) (default: none)")
    p.add_argument("--enrollment", type=float, default=None, metavar="SECONDS",
                   help="one labelled recording of SECONDS per posture, <output>/<posture>.uwblog (default: off)")
    p.add_argument("--wearer", default=None,
                   help="the wearer's name in the header (# wearer:), as `record` and `enroll` mean it "
                        "(default: none)")
    p.add_argument("--body", default=None, metavar="NAME",
                   help="the body geometry of this measured wearer, person1 to person4 (default: the median "
                        "of all)")
    p.add_argument("--body-scale", type=float, default=1.0, help="scale every distance (a taller or smaller body)")
    p.add_argument("--seed", type=int, default=0, help="random seed: the same seed writes the same file")
    p.add_argument("--garbage", type=float, default=0.005, help="fraction of garbage lines")
    p.add_argument("--dropout", type=float, default=0.02, help="fraction of missing exchanges")
    p.add_argument("--outliers", type=float, default=0.01, help="fraction of outlier distances")
    p.add_argument("--link-drops", type=float, default=0.0, help="short link drop-outs per second")
    add_force(p, "the .uwblog (with --enrollment, the folder's recordings)")
    p.set_defaults(func=cmd_simulate)


def _error(msg: str, rc: int = EX_USAGE) -> int:
    print(f"error: {msg}", file=sys.stderr)
    return rc


def cmd_simulate(args: argparse.Namespace) -> int:
    from uwbposed.devtools.simulate import SimOptions, bodies, parse_script, simulate, simulate_enrollment
    from uwbposed.outputs import OutputError
    from uwbposed.types import check_class_name, check_wearer_name

    if args.wearer is not None:
        try:
            check_wearer_name(args.wearer)
        except ValueError as e:
            return _error(f"--wearer: {e}")
    if args.body is not None and args.body not in bodies():
        return _error(f"--body {args.body}: the measured bodies are {', '.join(bodies())}")
    opts = SimOptions(seed=args.seed, body=args.body, body_scale=args.body_scale, garbage_rate=args.garbage,
                      dropout_rate=args.dropout, outlier_rate=args.outliers, link_drop_rate=args.link_drops)
    if args.enrollment is not None:
        if args.script is not None or args.label is not None:
            return _error("--enrollment writes every posture: give no SCRIPT and no --label")
        if not 0 < args.enrollment <= 3600:
            return _error("--enrollment must be seconds in (0, 3600]")
        try:
            paths = simulate_enrollment(args.output, args.enrollment, opts, args.wearer, force=args.force)
        except OutputError as e:
            return _error(f"--output {e}", EX_CANTCREAT)
        except OSError as e:
            return _error(f"cannot write into {args.output}: {e.strerror or e}", EX_CANTCREAT)
        who = f" of {args.wearer}" if args.wearer else ""
        print(f"wrote {len(paths)} labelled recordings{who}, {args.enrollment:g} s each, into {args.output}")
        return 0
    if args.script is None:
        return _error("give a SCRIPT (e.g. standby:4,up:3), or --enrollment SECONDS")
    try:
        segs = parse_script(args.script)
    except ValueError as e:
        return _error(f"script: {e}")
    header = {"wearer": args.wearer} if args.wearer else {}
    if args.label is not None:
        try:
            check_class_name(args.label)
        except ValueError as e:
            return _error(f"--label: {e}")
        held = sorted({s.posture for s in segs})
        if len(held) > 1:
            return _error(f"--label {args.label}: a labelled recording holds one posture; the script has "
                          f"{', '.join(held)}")
        header["label"] = args.label
    try:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        info = simulate(segs, args.output, opts, header, force=args.force)
    except OutputError as e:
        return _error(f"--output {e}", EX_CANTCREAT)
    except OSError as e:
        return _error(f"cannot write {args.output}: {e.strerror or e}", EX_CANTCREAT)
    dur = info["end"] - info["start"]
    print(f"wrote {args.output}: {info['lines']} lines, {dur:.1f} s, {len(segs)} segments")
    return 0
