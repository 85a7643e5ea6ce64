"""``uwbposed bus-key FILE``: a new wearer's key for the posture bus (:func:`uwbposed.bus.make_key`)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from uwbposed.cli.common import examples
from uwbposed.exits import EX_CANTCREAT, EX_OK


def add_commands(sub: Any) -> None:
    p = sub.add_parser(
        "bus-key", help="make a wearer's key for the Zenoh posture bus (key_file), readable by its owner alone",
        description="Write 32 random bytes as hex to FILE, created owner-only (mode 600); an existing file is "
                    "left alone. Give the same file to the wearer's daemon (its zenoh robot's key_file) and to "
                    "every daemon following the wearer (source.zenoh.key_file), owned by the user each runs as.",
        epilog=examples("uwbposed bus-key /etc/uwbposed/w1.key",
                        "scp -p /etc/uwbposed/w1.key base-station:/etc/uwbposed/w1.key"))
    p.add_argument("file", type=Path, metavar="FILE", help="the key file to create")
    p.set_defaults(func=cmd_bus_key)


def cmd_bus_key(args: argparse.Namespace) -> int:
    from uwbposed.bus import make_key

    path: Path = args.file
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as e:
        print(f"error: cannot create {path}: {e.strerror or e}", file=sys.stderr)
        return EX_CANTCREAT
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write(make_key())
    print(f"wrote a new key to {path} (mode 600)")
    return EX_OK
