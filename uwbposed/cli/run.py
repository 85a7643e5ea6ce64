"""``uwbposed run``: the daemon; ``uwbposed check-config``: validate a config, print the effective one."""

from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from uwbposed.cli.common import load_config, setup_logs
from uwbposed.exits import EX_CONFIG

if TYPE_CHECKING:
    from uwbposed.service import Service


def add_commands(sub: Any) -> None:
    p = sub.add_parser("run", help="run the daemon from a config")
    p.add_argument("--config", required=True, type=Path)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("check-config", help="validate a config and print the effective one")
    p.add_argument("--config", required=True, type=Path)
    p.set_defaults(func=cmd_check_config)


def _service(cfg: Any) -> Service:
    """The service of ``cfg`` (nothing opened yet), or exit 78 naming what the config cannot do."""
    from uwbposed.model import ModelError
    from uwbposed.service import Service

    try:
        service = Service(cfg)
    except ModelError as e:
        print(f"config error: model: {e}", file=sys.stderr)
        raise SystemExit(EX_CONFIG) from None
    if (refusal := service.replay_refusal()) is not None:
        print(f"config error: source.replay.speed: {refusal}", file=sys.stderr)
        raise SystemExit(EX_CONFIG)
    return service


def cmd_check_config(args: argparse.Namespace) -> int:
    import yaml

    cfg = load_config(args.config)
    _service(cfg)  # the model contract and the replay checks, without opening anything
    print(yaml.safe_dump(cfg.effective(), sort_keys=False), end="")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from uwbposed.components.notify import notify_component

    cfg = load_config(args.config)
    setup_logs(args, cfg.root.log.format, cfg.root.log.level)
    service = _service(cfg)  # everything is checked here; nothing is opened before run()
    # systemd notify (a no-op unless started by systemd), then the operator's control socket.
    service.components.append(notify_component)
    if cfg.root.control.enabled:
        from uwbposed.components.control import control_component

        service.components.append(control_component)
    if cfg.root.ui is not None:
        from uwbposed.components.ui import ui_component

        service.components.append(ui_component)
    return asyncio.run(service.run())
