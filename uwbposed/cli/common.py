"""What every command of the ``uwbposed`` command line shares: logging, the config
loader that prints each error by field, and the serial port options."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, get_args

from uwbposed.exits import EX_CONFIG


def setup_logs(args: argparse.Namespace, fmt: str = "auto", level: str = "info") -> None:
    """Logging as the command line asks, else the command's (or its config's) defaults."""
    from uwbposed.logs import setup_logging

    setup_logging(args.log_format or fmt, args.log_level or level)


def load_config(path: Path) -> Any:
    """The validated config, or every error printed as ``config error: field: message`` and exit 78."""
    from uwbposed.config import ConfigError
    from uwbposed.config import load_config as load

    try:
        return load(path)
    except ConfigError as e:
        for err in e.errors:
            print(f"config error: {err}", file=sys.stderr)
        raise SystemExit(EX_CONFIG) from None


def add_serial_args(p: argparse.ArgumentParser, required: bool,
                    port_help: str = "serial device (e.g. /dev/ttyACM0)") -> None:
    """The serial port options of ``record`` and ``enroll``, with the config's defaults and choices
    (``SerialConfig``), so a command line and a config file mean the same port settings."""
    from uwbposed.config import STOPBITS, SerialConfig

    f = SerialConfig.model_fields
    p.add_argument("--port", required=required, default=None, help=port_help)
    p.add_argument("--baudrate", type=int, default=f["baudrate"].default)
    p.add_argument("--bytesize", type=int, default=f["bytesize"].default, choices=get_args(f["bytesize"].annotation))
    p.add_argument("--parity", default=f["parity"].default, choices=get_args(f["parity"].annotation))
    p.add_argument("--stopbits", type=float, default=f["stopbits"].default, choices=STOPBITS)
    p.add_argument("--gate-port", default=None,
                   help="node 1's serial device, fed 's' before every ranging cycle (the TIERS ToF firmware); "
                        "its line settings are the ones above")
