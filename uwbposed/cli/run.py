"""``uwbposed run``: the daemon; ``uwbposed check-config``: validate a config, print the effective one."""

from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path
from typing import Any

from uwbposed.cli.common import load_config, setup_logs
from uwbposed.exits import EX_CONFIG


def add_commands(sub: Any) -> None:
    p = sub.add_parser("run", help="run the daemon from a config")
    p.add_argument("--config", required=True, type=Path)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("check-config", help="validate a config and print the effective one")
    p.add_argument("--config", required=True, type=Path)
    p.set_defaults(func=cmd_check_config)


def cmd_check_config(args: argparse.Namespace) -> int:
    import yaml

    from uwbposed.model import ModelError
    from uwbposed.service import Service

    cfg = load_config(args.config)
    try:
        Service(cfg)  # builds the model contract checks without opening anything
    except ModelError as e:
        print(f"config error: model: {e}", file=sys.stderr)
        return EX_CONFIG
    print(yaml.safe_dump(cfg.effective(), sort_keys=False), end="")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from uwbposed.components.notify import notify_component
    from uwbposed.model import ModelError
    from uwbposed.service import Service

    cfg = load_config(args.config)
    setup_logs(args, cfg.root.log.format, cfg.root.log.level)
    try:
        service = Service(cfg)  # everything is checked here; nothing is opened before run()
    except ModelError as e:
        print(f"config error: model: {e}", file=sys.stderr)
        return EX_CONFIG
    # Descriptors for the source, the robots and the operator however many clients come (the
    # control socket and the live view also stop accepting before the limit: components/listen.py).
    from uwbposed.components.listen import raise_fd_limit

    raise_fd_limit()
    # systemd notify (a no-op unless started by systemd), then the operator's control socket.
    service.components.append(notify_component)
    if cfg.root.control.enabled:
        from uwbposed.components.control import control_component

        service.components.append(control_component)
    if cfg.root.ui is not None:
        from uwbposed.components.ui import ui_component

        service.components.append(ui_component)
    return asyncio.run(service.run())
