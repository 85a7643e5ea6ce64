"""``uwbposed enroll``: adapt a posture model to a new wearer, from recordings or a guided session
(:mod:`uwbposed.commands.enroll`); ``uwbposed evaluate-enrollment``: zero-shot against enrolled."""

from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path
from typing import Any

from uwbposed.cli.common import DATA_HELP, add_force, add_serial_args, examples, recorded_command, require_extra
from uwbposed.exits import EX_CANTCREAT, EX_DATAERR, EX_NOINPUT, EX_USAGE
from uwbposed.outputs import OutputError, check
from uwbposed.types import check_wearer_name


def cmd_enroll(args: argparse.Namespace) -> int:
    require_extra("train", "enroll")
    if args.wearer is not None:
        try:
            check_wearer_name(args.wearer)
        except ValueError as e:
            print(f"error: --wearer: {e}", file=sys.stderr)
            return EX_USAGE
    try:
        check(args.output, args.force)  # before a session or a fit
    except OutputError as e:
        print(f"error: --output {e}", file=sys.stderr)
        return EX_CANTCREAT
    if args.port is not None:
        if args.recordings:
            print("error: give either --port (guided session) or recordings, not both", file=sys.stderr)
            return EX_USAGE
        if not args.wearer:
            print("error: the guided session needs --wearer NAME", file=sys.stderr)
            return EX_USAGE
        if not 0.5 <= args.seconds <= 60:
            print("error: --seconds must be between 0.5 and 60", file=sys.stderr)
            return EX_USAGE
        try:
            from uwbposed.commands.enroll import guided

            return asyncio.run(guided(args, sys.stdin, sys.stdout))
        except KeyboardInterrupt:
            print("\ninterrupted; enrollment aborted", file=sys.stderr)
            return 130
    if not args.recordings:
        print(
            "error: give the wearer's recordings (one .uwblog per posture), or --port for a guided session",
            file=sys.stderr,
        )
        return EX_USAGE
    from uwbposed.commands.enroll import enroll_from_files

    return enroll_from_files(args.base, args.recordings, args.output, args.wearer, sys.stderr, args.format,
                             accept_poor=args.accept_poor, force=args.force)


def cmd_evaluate_enrollment(args: argparse.Namespace) -> int:
    require_extra("train", "evaluate-enrollment")
    from uwbposed.training.enrollment import experiment, write_report
    from uwbposed.training.train import load_data

    try:
        budgets = [float(x) for x in args.budgets.split(",") if x.strip()]
    except ValueError:
        print(f"error: --budgets wants seconds like 1,2,3,5, not {args.budgets!r}", file=sys.stderr)
        return EX_USAGE
    if not budgets or min(budgets) <= 0:
        print("error: --budgets must be positive seconds", file=sys.stderr)
        return EX_USAGE
    try:
        ds, _ = load_data(args.data)
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EX_NOINPUT
    if len(ds.wearers) < 2:
        print(f"error: the experiment needs at least two wearers; {args.data} has {len(ds.wearers)}", file=sys.stderr)
        return EX_DATAERR
    alts = [a for a in args.alternatives.split(",") if a] if args.alternatives else []
    try:
        res = experiment(
            ds,
            budgets=budgets,
            gap_s=args.gap,
            base_model=args.base_model,
            alternatives=alts,
            seed=args.seed,
            log=lambda s: print(s, file=sys.stderr),
        )
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return EX_USAGE
    command = recorded_command()
    try:
        md = write_report(res, args.output, command, force=args.force)
    except OSError as e:
        print(f"error: {e if isinstance(e, OutputError) else f'{args.output}: {e.strerror or e}'}", file=sys.stderr)
        return EX_CANTCREAT
    print(md.read_text(), end="")
    print(f"wrote {md} and {md.with_suffix('.json')}", file=sys.stderr)
    return 0


def add_commands(sub: Any) -> None:
    p = sub.add_parser(
        "enroll", help="adapt a model to a new wearer (from recordings, or a guided session)",
        description="Fit the wearer's own classifier in the base model's contract (nodes, rate), its classes the "
                    "recordings' labels, from labelled recordings (one or more per posture), or from a guided "
                    "session on the live port that records each posture of the base model in turn. Needs the "
                    "train extra.",
        epilog=examples("uwbposed enroll --output models/alice.onnx rec/*.uwblog",
                        "uwbposed enroll --port /dev/ttyACM0 --wearer alice --output models/alice.onnx",
                        "uwbposed simulate --enrollment 3 --wearer zoe --output rec/ && "
                        "uwbposed enroll --output zoe.onnx rec/*.uwblog"))
    p.add_argument(
        "recordings",
        nargs="*",
        type=Path,
        metavar="RECORDING",
        help="labelled .uwblog files of the wearer, one per posture",
    )
    p.add_argument("--base", type=Path, default=None, help="the model to adapt (default: the bundled one)")
    p.add_argument("--output", required=True, type=Path, help="the wearer's model (.onnx)")
    p.add_argument("--wearer", default=None, help="the wearer's name (default: the recordings' wearer header)")
    p.add_argument("--accept-poor", action="store_true",
                   help="write the model even when its self-check mistakes the wearer's postures (accuracy "
                        "below 0.85, or two postures it cannot tell apart); without it such a model is refused "
                        "and the postures to record again are named")
    p.add_argument("--seconds", type=float, default=3.0, help="guided session: seconds per posture")
    p.add_argument("--countdown", type=float, default=2.0,
                   help="guided session: countdown before each posture, time to move into it (s)")
    add_serial_args(p, required=False, port_help="guided session on this serial device (e.g. /dev/ttyACM0)")
    add_force(p, "the model")
    p.set_defaults(func=cmd_enroll)

    p = sub.add_parser(
        "evaluate-enrollment", help="measure enrollment: zero-shot vs enrolled, per wearer",
        description="Leave one wearer out: the base model trained on the others, the held-out wearer enrolled "
                    "with the first seconds of each posture, both tested on the same later frames. Writes "
                    "enrollment.md and enrollment.json. Needs the train extra. " + DATA_HELP,
        epilog=examples("uwbposed evaluate-enrollment --data UWB-based-posture-recognition --output "
                        "models/evaluation"))
    p.add_argument("--data", required=True, type=Path, help="dataset folder, .npz cache or .uwblog files")
    p.add_argument("--output", required=True, type=Path, help="report folder (enrollment.md, enrollment.json)")
    p.add_argument("--budgets", default="1,2,3,5", help="enrollment seconds per posture")
    p.add_argument("--gap", type=float, default=1.0, help="seconds between enrollment and test frames")
    p.add_argument("--base-model", default="ours", help="registry name of the zero-shot base model")
    p.add_argument("--alternatives", default="", help="also measure these methods (comma-separated)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the base model and the trees")
    add_force(p, "a report in the folder")
    p.set_defaults(func=cmd_evaluate_enrollment)
