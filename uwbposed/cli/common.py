"""What every command of the ``uwbposed`` command line shares: the parser (help with defaults
and examples, the global options accepted after the command too), logging, the config loader
that prints each error by field, the serial port options, and the check for an extra."""

from __future__ import annotations

import argparse
import importlib.util
import os
import shlex
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path
from typing import Any, get_args

from uwbposed.exits import EX_UNAVAILABLE, report

DATA_HELP = ("The paper's recordings (ROS 2 bags, a folder a wearer): git clone "
             "https://github.com/salmasalimii/UWB-based-posture-recognition, then --data "
             "UWB-based-posture-recognition (docs/data.md).")

EX_PIPE = 141  # what a shell reports for a command ended by SIGPIPE (128 + 13)

# What each extra of the package brings, by the modules a command imports from it.
EXTRAS: dict[str, tuple[str, ...]] = {"train": ("sklearn", "skl2onnx", "onnx", "matplotlib", "tqdm")}


class HelpFormatter(argparse.HelpFormatter):
    """Descriptions wrapped line by line, indented lines (examples, config snippets) as written;
    every option's default after its help, unless the help already says what the default is (or
    there is none to say)."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        return "\n".join(indent + line if not line or line[0].isspace()
                         else textwrap.fill(line, width, initial_indent=indent, subsequent_indent=indent)
                         for line in text.splitlines())

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if ("default" in text or default is None or default is False or default == "" or default is argparse.SUPPRESS
                or not action.option_strings
                or isinstance(action, argparse._VersionAction | argparse._HelpAction)):
            return text
        return f"{text} (default: %(default)s)"


class Parser(argparse.ArgumentParser):
    """Every parser of the command line: the help formatter above, and the global options, so
    ``uwbposed run --config F --log-level warning`` means the same as with them before ``run``.
    Their default is SUPPRESS everywhere, so a command's parser never resets what was given
    before the command."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)
        g = self.add_argument_group("logging")
        g.add_argument("--log-format", choices=("auto", "json", "console"), default=argparse.SUPPRESS,
                       help="log lines as JSON or for people (default: the config's log.format; auto = JSON "
                            "under systemd, else console)")
        g.add_argument("--log-level", choices=("debug", "info", "warning", "error"), default=argparse.SUPPRESS,
                       help="the least important log line shown (default: the config's log.level, else the "
                            "command's own)")


def add_force(p: argparse.ArgumentParser, what: str = "the output") -> None:
    """``--force``: replace an output file that is there (uwbposed.outputs; never through a link)."""
    p.add_argument("--force", action="store_true",
                   help=f"replace {what} if it is there (default: refuse; a link there is replaced, never followed)")


def examples(*lines: str) -> str:
    """A command's help epilog: ``examples:`` and one command line each."""
    return "examples:\n" + "\n".join(f"  {line}" for line in lines)


def setup_logs(args: argparse.Namespace, fmt: str = "auto", level: str = "info") -> None:
    """Logging as the command line asks, else the command's (or its config's) defaults."""
    from uwbposed.logs import setup_logging

    setup_logging(getattr(args, "log_format", None) or fmt, getattr(args, "log_level", None) or level)


def require_extra(extra: str, command: str) -> None:
    """Exit 69 with one line naming the extra to install if a module of it is missing."""
    missing = [m for m in EXTRAS[extra] if importlib.util.find_spec(m) is None]
    if missing:
        print(f"error: `uwbposed {command}` needs the {extra} extra ({', '.join(missing)} not installed): "
              f"pip install 'uwbposed[{extra}]'", file=sys.stderr)
        raise SystemExit(EX_UNAVAILABLE)


def load_config(path: Path, replay: Path | None = None) -> Any:
    """The validated config, or every error printed as ``config error: field: message`` and exit 78.
    ``replay``: the recording is the source, so the config needs no ``source:``."""
    from uwbposed.config import ConfigError
    from uwbposed.config import load_config as load

    try:
        return load(path, replay=replay)
    except ConfigError as e:
        raise SystemExit(report(e)) from None


def add_serial_args(p: argparse.ArgumentParser, required: bool,
                    port_help: str = "serial device (e.g. /dev/ttyACM0)") -> None:
    """The serial port options of ``record`` and ``enroll``, with the config's defaults and choices
    (``SerialConfig``), so a command line and a config file mean the same port settings."""
    from uwbposed.config import STOPBITS, SerialConfig

    f = SerialConfig.model_fields
    p.add_argument("--port", required=required, default=None, help=port_help)
    p.add_argument("--baudrate", type=int, default=f["baudrate"].default, help="bits per second")
    p.add_argument("--bytesize", type=int, default=f["bytesize"].default, choices=get_args(f["bytesize"].annotation),
                   help="data bits (TIERS's host code opens the boards 7O2; a Linux pty only does 8N1)")
    p.add_argument("--parity", default=f["parity"].default, choices=get_args(f["parity"].annotation),
                   help="N none, E even, O odd, M mark, S space")
    p.add_argument("--stopbits", type=float, default=f["stopbits"].default, choices=STOPBITS, help="stop bits")
    p.add_argument("--format", default=None, metavar="FORMAT",
                   help="the listener's line format: a uwbposed.sources plugin's name, or "
                        "'{name: NAME, option: value}' (default: tiers); written in each recording's header")
    p.add_argument("--gate-port", default=None,
                   help="node 1's serial device, fed 's' before every ranging cycle (the TIERS ToF firmware); "
                        "its line settings are the ones above (default: none)")


def recorded_command(argv: list[str] | None = None) -> str:
    """The command line (default: this process's) as a model card or report records it: the
    ``--data`` folder as ``DATA``, since it is a path of the machine that made them (the card's
    source line names the recordings; docs/data.md says where to get them)."""
    args = list(sys.argv[1:] if argv is None else argv)
    for i, a in enumerate(args):
        if a == "--data" and i + 1 < len(args):
            args[i + 1] = "DATA"
        elif a.startswith("--data="):
            args[i] = "--data=DATA"
    return "uwbposed " + " ".join("DATA" if a == "DATA" else shlex.quote(a) for a in args)


def stdout_closed() -> int:
    """The reader of our stdout went away (``| head``): stop quietly, as a Unix tool does.
    Later writes, and the interpreter's flush at exit, go to /dev/null instead of raising."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)
    return EX_PIPE


def number(low: float, high: float, what: str, *, above_low: bool = False) -> Callable[[str], float]:
    """An argparse type: a finite number from ``low`` (or above it) to ``high``; ``what`` says
    what it means in the error."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"wants a number ({what}), not {text!r}") from None
        if not (low < value if above_low else low <= value) or not value <= high:  # nan fails both
            raise argparse.ArgumentTypeError(
                f"must be {'above' if above_low else 'from'} {low:g} {'and up' if above_low else ''} to "
                f"{high:g} ({what}), not {text}".replace("  ", " "))
        return value

    return parse


speed = number(0.0, 1000.0, "1 = real time, 0 = flat out")
rate_hz = number(0.0, 200.0, "Hz", above_low=True)
SPEED_DEFAULT = "1 with a network robot (tello, turtlebot4, zenoh) or the live view, else 0"


def real_rate_robots(cfg: Any) -> list[str]:
    """The robots of ``cfg`` that take commands only at their real rate (REAL_RATE: the network
    backends), as ``'name' (type)``: a replay faster than real time would send them bursts."""
    return [f"{rcfg.name!r} ({rcfg.type})" for cls, rcfg in cfg.robots if cls.REAL_RATE]


def replay_speed(given: float | None, cfg: Any, ui: bool = False) -> float:
    """A replay's speed (SPEED_DEFAULT): the one given; else real time with a robot that takes
    commands only at their real rate or with the live view, else flat out."""
    if given is not None:
        return given
    return 1.0 if ui or real_rate_robots(cfg) else 0.0
