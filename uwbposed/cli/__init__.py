"""The ``uwbposed`` command line: argument parsing, one module per command, each a thin call
into the layers below (``uwbposed.commands``, ``uwbposed.training``, ``uwbposed.devtools``, the
service and its components)."""

from __future__ import annotations

import signal
import sys
from collections.abc import Sequence

from uwbposed import __version__
from uwbposed.cli import bench, buskey, collect, ctl, demo, enroll, model, record, replay, run, simulate, standin, train
from uwbposed.cli.common import Parser, examples, stdout_closed
from uwbposed.exits import EX_INTERRUPTED, UwbposedError, report

COMMAND_MODULES = (run, replay, record, collect, simulate, enroll, train, model, ctl, standin, bench, demo, buskey)


def build_parser() -> Parser:
    # No abbreviations at the top: its --log-format/--log-level would make a command's --log ambiguous.
    ap = Parser(prog="uwbposed", description="Robots controlled by body postures over UWB.", allow_abbrev=False,
                epilog=examples("uwbposed demo", "uwbposed replay rec.uwblog --jsonl - | head",
                                "uwbposed check-config --config etc/tello.yaml",
                                "uwbposed run --config /etc/uwbposed/config.yaml --log-level warning",
                                "uwbposed COMMAND --help"))
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMAND_MODULES:
        module.add_commands(sub)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line ``argv`` (default: the program's own, ``sys.argv``) and return its
    exit code. A refusal (a :class:`UwbposedError`) a command lets through is printed and exits
    with its class's code. A Ctrl-C no command handles (while loading; or a second one after the daemon has
    made its robots safe and stopped, while the command ends) is one line and exit 130, not a
    traceback. As the program itself (``argv`` None), Ctrl-C is then ignored: the interpreter's
    exit takes a tenth of a second, and a SIGINT in it killed the process (exit -2) or printed
    a traceback, with nothing left to stop."""
    args = build_parser().parse_args(argv)
    try:
        rc: int = args.func(args)
        sys.stdout.flush()
    except UwbposedError as e:  # every refusal: its lines, and its class's exit code (uwbposed.exits)
        rc = report(e)
    except BrokenPipeError:
        return stdout_closed()
    except KeyboardInterrupt:
        print("\ninterrupted", file=sys.stderr)
        rc = EX_INTERRUPTED
    if argv is None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    return rc

