"""The ``uwbposed`` command."""

from __future__ import annotations

import argparse
import asyncio
import importlib
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

# Modules that add their own subcommands: `add_commands(subparsers)`.
COMMAND_MODULES = (
    "uwbposed.training.cli",
    "uwbposed.bench",
    "uwbposed.enroll",
    "uwbposed.control",
)


def add_serial_args(p: argparse.ArgumentParser, required: bool,
                    port_help: str = "serial device (e.g. /dev/ttyACM0)") -> None:
    """The serial port options of ``record`` and ``enroll``, with the config's defaults and choices
    (``SerialConfig``), so a command line and a config file mean the same port settings."""
    from typing import get_args

    from uwbposed.config import STOPBITS, SerialConfig

    f = SerialConfig.model_fields
    p.add_argument("--port", required=required, default=None, help=port_help)
    p.add_argument("--baudrate", type=int, default=f["baudrate"].default)
    p.add_argument("--bytesize", type=int, default=f["bytesize"].default, choices=get_args(f["bytesize"].annotation))
    p.add_argument("--parity", default=f["parity"].default, choices=get_args(f["parity"].annotation))
    p.add_argument("--stopbits", type=float, default=f["stopbits"].default, choices=STOPBITS)
    p.add_argument("--start-byte", default=f["start_byte"].default, help=f["start_byte"].description)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="uwbposed", description="Robots controlled by body postures over UWB.")
    ap.add_argument("--log-format", choices=("auto", "json", "console"), default=None)
    ap.add_argument("--log-level", choices=("debug", "info", "warning", "error"), default=None)
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("run", help="run the daemon from a config")
    p.add_argument("--config", required=True, type=Path)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("check-config", help="validate a config and print the effective one")
    p.add_argument("--config", required=True, type=Path)
    p.set_defaults(func=cmd_check_config)

    p = sub.add_parser("replay", help="run a .uwblog through the daemon's pipeline")
    p.add_argument("log", type=Path)
    p.add_argument("--config", type=Path, default=None)
    p.add_argument("--model", type=Path, default=None, help="ONNX model (default: the config's, else the bundled one)")
    p.add_argument("--no-model", action="store_true", help="frames only, no classifier")
    p.add_argument("--speed", type=float, default=None,
                   help="1 = real time, 0 = as fast as possible (default 0; 1 with --ui)")
    p.add_argument("--jsonl", default=None, help="write frames and commands as JSON lines to FILE or -")
    p.add_argument("--ui", nargs="?", const="", default=None, metavar="HOST:PORT",
                   help="serve the live view while replaying (default: --config's ui.listen, else 127.0.0.1:8080; "
                        "a non-loopback address needs ui.token in --config); it stays up after the end until Ctrl-C")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("record", help="record the serial stream to a .uwblog")
    add_serial_args(p, required=True)
    p.add_argument("--label", default=None, help="the posture held while recording")
    p.add_argument("--wearer", default=None)
    p.add_argument("--duration", type=float, default=None, help="seconds (default: until Ctrl-C)")
    p.add_argument("--output", required=True, type=Path)
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("simulate", help="write a simulated .uwblog for a posture script")
    p.add_argument("script", help='e.g. "standby:4,takeoff:3,up:4,land:3"')
    p.add_argument("--output", required=True, type=Path)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--wearer", default=None, help="use one measured wearer's geometry (person1..person4)")
    p.add_argument("--body-scale", type=float, default=1.0)
    p.add_argument("--garbage", type=float, default=0.005, help="fraction of garbage lines")
    p.add_argument("--dropout", type=float, default=0.02, help="fraction of missing exchanges")
    p.add_argument("--outliers", type=float, default=0.01, help="fraction of outlier distances")
    p.add_argument("--link-drops", type=float, default=0.0, help="short link drop-outs per second")
    p.set_defaults(func=cmd_simulate)

    for name in COMMAND_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name != name:
                raise
            continue
        mod.add_commands(sub)
    return ap


def _setup_logs(args: argparse.Namespace, fmt: str = "auto", level: str = "info") -> None:
    from uwbposed.logs import setup_logging

    setup_logging(args.log_format or fmt, args.log_level or level)


def _load_config(path: Path) -> Any:
    from uwbposed.config import EX_CONFIG, ConfigError, load_config

    try:
        return load_config(path)
    except ConfigError as e:
        for err in e.errors:
            print(f"config error: {err}", file=sys.stderr)
        raise SystemExit(EX_CONFIG) from None


def cmd_check_config(args: argparse.Namespace) -> int:
    import yaml

    from uwbposed.config import EX_CONFIG
    from uwbposed.model import ModelError
    from uwbposed.service import Service

    cfg = _load_config(args.config)
    try:
        Service(cfg)  # builds the model contract checks without opening anything
    except ModelError as e:
        print(f"config error: model: {e}", file=sys.stderr)
        return EX_CONFIG
    print(yaml.safe_dump(cfg.effective(), sort_keys=False), end="")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from uwbposed.config import EX_CONFIG
    from uwbposed.model import ModelError
    from uwbposed.service import Service

    cfg = _load_config(args.config)
    _setup_logs(args, cfg.root.log.format, cfg.root.log.level)
    try:
        service = Service(cfg)  # everything is checked here; nothing is opened before run()
    except ModelError as e:
        print(f"config error: model: {e}", file=sys.stderr)
        return EX_CONFIG
    from uwbposed.notify import notify_component

    # systemd notify (a no-op unless started by systemd), then the operator's control socket.
    service.components.append(notify_component)
    if cfg.root.control.enabled:
        from uwbposed.control import control_component

        service.components.append(control_component)
    if cfg.root.ui is not None:
        from uwbposed.ui import ui_component

        service.components.append(ui_component)
    return asyncio.run(service.run())


def cmd_replay(args: argparse.Namespace) -> int:
    from uwbposed.config import EX_CONFIG, parse_config
    from uwbposed.model import ModelError, PostureModel
    from uwbposed.service import Service
    from uwbposed.uwblog import UwblogError, open_uwblog

    try:
        open_uwblog(args.log)
    except (OSError, UwblogError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 66  # EX_NOINPUT
    cfg = _load_config(args.config) if args.config else parse_config({"source": {"replay": str(args.log.resolve())}})
    ui_cfg = None
    if args.ui is not None:
        from pydantic import ValidationError

        from uwbposed.config import UiConfig

        configured = cfg.root.ui or UiConfig()
        try:
            ui_cfg = UiConfig(listen=args.ui or configured.listen, token=configured.token)
        except ValidationError as e:
            for err in e.errors():
                print(f"error: --ui: {err['msg'].removeprefix('Value error, ')}", file=sys.stderr)
            return 64  # EX_USAGE
    speed = args.speed if args.speed is not None else (1.0 if ui_cfg is not None else 0.0)
    _setup_logs(args, cfg.root.log.format, "warning")
    out = sys.stdout if args.jsonl == "-" else (open(args.jsonl, "w", encoding="utf-8") if args.jsonl else None)  # noqa: SIM115
    try:
        model = None if args.no_model else PostureModel.load(args.model or cfg.root.model)
        service = Service(cfg, replay=args.log, speed=speed, jsonl=out, model=model, use_model=not args.no_model)
    except ModelError as e:
        print(f"error: model: {e}", file=sys.stderr)
        return EX_CONFIG
    try:
        if ui_cfg is not None:
            from uwbposed.ui.server import replay_with_ui

            rc = asyncio.run(replay_with_ui(service, ui_cfg))
        else:
            rc = asyncio.run(service.run())
    finally:
        if out is not None and out is not sys.stdout:
            out.close()
    s = service.status()
    summary = {k: s[k] for k in ("lines", "samples", "frames", "incomplete_frames", "skipped", "commands")}
    if service.model is not None:
        summary["postures_entered"] = dict(service.pipeline.postures)
    print(json.dumps({"summary": summary}), file=sys.stderr)
    return rc


def cmd_record(args: argparse.Namespace) -> int:
    from uwbposed.record import record

    _setup_logs(args, "console", "warning")
    return asyncio.run(record(args))


def cmd_simulate(args: argparse.Namespace) -> int:
    from uwbposed.simulate import SimOptions, parse_script, simulate

    try:
        segs = parse_script(args.script)
    except ValueError as e:
        print(f"error: script: {e}", file=sys.stderr)
        return 64
    opts = SimOptions(seed=args.seed, wearer=args.wearer, body_scale=args.body_scale, garbage_rate=args.garbage,
                      dropout_rate=args.dropout, outlier_rate=args.outliers, link_drop_rate=args.link_drops)
    info = simulate(segs, args.output, opts)
    dur = info["end"] - info["start"]
    print(f"wrote {args.output}: {info['lines']} lines, {dur:.1f} s, {len(segs)} segments")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    rc: int = args.func(args)
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
