"""``uwbposed run``: the daemon; ``uwbposed check-config``: validate a config, print the effective one."""

from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from uwbposed.cli.common import SPEED_DEFAULT, examples, load_config, replay_speed, setup_logs, speed
from uwbposed.exits import EX_NOPERM, UsageError, exit_code

if TYPE_CHECKING:
    from uwbposed.service import Service


def add_commands(sub: Any) -> None:
    p = sub.add_parser("run", help="run the daemon from a config",
                       description="Read the listener's serial port (or a recording, source.replay), classify "
                                   "postures and drive the config's robots until SIGTERM or Ctrl-C.",
                       epilog=examples("uwbposed run --config /etc/uwbposed/config.yaml",
                                       "uwbposed run --config etc/demo.yaml --log-level warning"))
    p.add_argument("--config", required=True, type=Path, help="the YAML config (see etc/)")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("check-config", help="validate a config and print the effective one",
                       description="Validate a config without opening anything and print it as the daemon will "
                                   "run it: every default filled in, the model file it loads, each robot's "
                                   "mapping merged over its backend's defaults for the model's classes, the "
                                   "classes given the long hold, secrets masked. A mapping naming a class the "
                                   "model lacks is an error; a class no robot maps is warned about.",
                       epilog=examples("uwbposed check-config --config etc/tello.yaml",
                                       "uwbposed check-config --config robots.yaml --replay rec.uwblog",
                                       "uwbposed check-config --config robots.yaml --replay rec.uwblog --speed 0"))
    p.add_argument("--config", required=True, type=Path, help="the YAML config")
    p.add_argument("--replay", type=Path, default=None, metavar="LOG",
                   help="check it as `uwbposed replay LOG --config` would use it: LOG is the source if the "
                        "config names none")
    p.add_argument("--speed", type=speed, default=None,
                   help="the replay's speed as `replay --speed` takes it, 1 = real time, 0 = flat out (default: "
                        f"the config's source.replay.speed; with --replay, as `replay` picks it: {SPEED_DEFAULT})")
    p.set_defaults(func=cmd_check_config)


def _service(cfg: Any) -> Service:
    """The service of ``cfg`` (nothing opened yet); a UwbposedError names what the config cannot
    do (the model's, a mapping of a class it lacks, a replay it refuses)."""
    from uwbposed.config import RefusedRun
    from uwbposed.service import Service

    service = Service(cfg)
    if (refusal := service.replay_refusal()) is not None:
        raise RefusedRun([f"source.replay.speed: {refusal}"])
    return service


def cmd_check_config(args: argparse.Namespace) -> int:
    import yaml

    from uwbposed.model import resolve_wearer

    # Quiet logs: the effective config is the output, and what is wrong is said below in words.
    setup_logs(args, "console", "error")
    cfg = load_config(args.config, replay=args.replay)
    if args.speed is not None and cfg.root.source.replay is None:
        raise UsageError("--speed: the config's source is no replay; give --replay LOG to check one")
    if cfg.root.source.replay is not None and (args.speed is not None or args.replay is not None):
        # `replay LOG --config F` picks its speed by the robots; a config's own replay says its own.
        cfg.root.source.replay.speed = replay_speed(args.speed, cfg)
    service = _service(cfg)  # the model contract and the replay checks, without opening anything
    serial = cfg.root.source.serial
    for field, port in (("source.serial.port", serial and serial.port),
                        ("source.serial.gate.port", serial and serial.gate and serial.gate.port)):
        if port and port.startswith("/") and not Path(port).exists():
            print(f"warning: {field}: {port} is not present now; `run` waits for it (check the cable or the udev "
                  "rule, systemd/99-uwb-listener.rules)", file=sys.stderr)
    _, mismatch = resolve_wearer(cfg.root.wearer, service.model.info if service.model else None)
    if mismatch:
        print(f"warning: wearer: {mismatch}", file=sys.stderr)
    if unmapped := service.unmapped_classes():
        print(f"warning: no robot maps the model's class(es) {', '.join(unmapped)}: they hold every robot still "
              "(map them in a robot's mapping:)", file=sys.stderr)
    effective = cfg.effective(service.model.info if service.model else None, service.pipeline.debouncer.long_hold)
    print(yaml.safe_dump(effective, sort_keys=False), end="")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from uwbposed.components.notify import notify_component

    cfg = load_config(args.config)
    setup_logs(args, cfg.root.log.format, cfg.root.log.level)
    service = _service(cfg)  # everything is checked here; nothing is opened before run()
    if cfg.root.control.enabled:
        from uwbposed.components.control import ControlError, preflight

        try:
            preflight(cfg.root.control.socket)
        except (ControlError, OSError) as e:
            # A socket the operator cannot hold the robots through is no place to start from
            # (SocketRefused, UntrustedSocket: EX_NOPERM, which the unit does not restart on).
            print(f"error: control.socket: {e}; not starting: the operator could not hold the robots",
                  file=sys.stderr)
            return exit_code(e) if isinstance(e, ControlError) else EX_NOPERM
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
    from uwbposed.zenoh_session import exit_process

    return exit_process(asyncio.run(service.run()))  # no interpreter exit under zenoh: it can abort
