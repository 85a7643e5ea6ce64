"""The ``uwbposed`` command line: argument parsing, one module per command, each a thin call
into the layers below (``uwbposed.commands``, ``uwbposed.training``, ``uwbposed.devtools``, the
service and its components)."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from uwbposed.cli import bench, ctl, demo, enroll, record, replay, run, simulate, train

COMMAND_MODULES = (run, replay, record, simulate, enroll, train, ctl, bench, demo)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="uwbposed", description="Robots controlled by body postures over UWB.")
    ap.add_argument("--log-format", choices=("auto", "json", "console"), default=None)
    ap.add_argument("--log-level", choices=("debug", "info", "warning", "error"), default=None)
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMAND_MODULES:
        module.add_commands(sub)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    rc: int = args.func(args)
    return rc
