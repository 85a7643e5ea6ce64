"""``uwbposed replay``: a ``.uwblog`` through the daemon's pipeline, at any speed."""

from __future__ import annotations

import argparse
import asyncio
import errno
import json
import os
import sys
from pathlib import Path
from typing import Any

from uwbposed.cli.common import (
    SPEED_DEFAULT,
    examples,
    load_config,
    real_rate_robots,
    replay_speed,
    setup_logs,
    speed,
    stdout_closed,
)
from uwbposed.exits import EX_CANTCREAT, EX_IOERR, EX_NOINPUT, EX_UNAVAILABLE, EX_USAGE


def add_commands(sub: Any) -> None:
    p = sub.add_parser("replay", help="run a .uwblog through the daemon's pipeline",
                       description="Replay a recording through the daemon's pipeline (model, debouncer, robots) "
                                   "on its own clock: --speed 0 and --speed 1 send the same commands at the same "
                                   "log times. A summary goes to stderr at the end.",
                       epilog=examples("uwbposed replay rec.uwblog --jsonl - | head",
                                       "uwbposed replay rec.uwblog --config robots.yaml --speed 1",
                                       "uwbposed replay rec.uwblog --no-model --jsonl frames.jsonl",
                                       "uwbposed replay rec.uwblog --ui"))
    p.add_argument("log", type=Path, help="the .uwblog to replay")
    p.add_argument("--config", type=Path, default=None,
                   help="robots, model and debouncer from this config; it needs no source: (the recording is "
                        "the source) (default: no robots, the bundled model)")
    p.add_argument("--model", type=Path, default=None, help="ONNX model (default: the config's, else the bundled one)")
    p.add_argument("--no-model", action="store_true", help="frames only, no classifier")
    p.add_argument("--format", default=None, metavar="FORMAT",
                   help="the recording's line format: a uwbposed.sources plugin's name, or '{name: NAME, option: "
                        "value}' (default: the recording's # format: header, else the config's source format, "
                        "else tiers)")
    p.add_argument("--speed", type=speed, default=None,
                   help=f"1 = real time, 0 = as fast as possible (default: {SPEED_DEFAULT})")
    p.add_argument("--jsonl", default=None, metavar="FILE",
                   help="write frames and commands as JSON lines to FILE, or - for stdout (default: off)")
    p.add_argument("--ui", nargs="?", const="", default=None, metavar="HOST:PORT",
                   help="serve the live view while replaying (default: --config's ui.listen, else 127.0.0.1:8080; "
                        "a non-loopback address needs ui.token in --config); it stays up after the end until Ctrl-C")
    p.set_defaults(func=cmd_replay)


def cmd_replay(args: argparse.Namespace) -> int:
    from uwbposed.config import ConfigError, OptionsError, RefusedRun, format_option, parse_config
    from uwbposed.model import PostureModel
    from uwbposed.service import Service
    from uwbposed.uwblog import UwblogError, open_uwblog

    try:
        header = open_uwblog(args.log).header  # a file that is no .uwblog: UwblogError
    except OSError as e:
        print(f"error: {args.log}: cannot read the recording: {e.strerror or e}", file=sys.stderr)
        return EX_NOINPUT
    cfg = load_config(args.config, replay=args.log) if args.config else parse_config({}, replay=args.log)
    spec = args.format or header.get("format")
    src = cfg.root.source.serial or cfg.root.source.replay
    if spec is not None and src is not None:  # the recording's own format, over the config's
        try:
            src.format = format_option(spec)
            src.format_spec("--format")
        except ConfigError as e:
            if args.format:
                raise OptionsError(e.errors) from None
            raise UwblogError(f"{args.log}: # format: {e.errors[0].removeprefix('--format: ')}") from None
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
            return EX_USAGE
    speed = replay_speed(args.speed, cfg, ui=ui_cfg is not None)
    setup_logs(args, cfg.root.log.format, "warning")
    if args.speed is None and speed > 0 and (real := real_rate_robots(cfg)):
        print(f"note: replaying in real time: {', '.join(real)} takes commands only at their real rate "
              "(--speed to choose)", file=sys.stderr)
    try:
        out = sys.stdout if args.jsonl == "-" else (open(args.jsonl, "w", encoding="utf-8") if args.jsonl else None)  # noqa: SIM115
    except OSError as e:
        print(f"error: --jsonl {args.jsonl}: {e.strerror or e}", file=sys.stderr)
        return EX_CANTCREAT
    try:  # a model that does not load (ModelError), a mapping of a class it lacks (ConfigError)
        model = None if args.no_model else PostureModel.load(args.model or cfg.root.model)
        service = Service(cfg, replay=args.log, speed=speed, jsonl=out, model=model, use_model=not args.no_model)
        refusal = service.replay_refusal()
        if refusal is not None:
            raise RefusedRun([refusal])
    except BaseException:
        if out is not None and out is not sys.stdout:
            out.close()
        raise
    try:
        if ui_cfg is not None:
            from uwbposed.components.ui.server import replay_with_ui

            try:
                rc = asyncio.run(replay_with_ui(service, ui_cfg))
            except OSError as e:
                if e.errno not in (errno.EADDRINUSE, errno.EADDRNOTAVAIL, errno.EACCES):
                    raise
                print(f"error: --ui {ui_cfg.listen}: cannot listen ({os.strerror(e.errno)})", file=sys.stderr)
                return EX_UNAVAILABLE
        else:
            rc = asyncio.run(service.run())
    finally:
        if out is not None and out is not sys.stdout:
            try:
                out.close()
            except OSError as e:  # the last lines, flushed at close
                if service.jsonl is not None and service.jsonl.error is None:
                    service.jsonl.error = e
    if service.jsonl is not None and service.jsonl.closed:
        return stdout_closed()
    s = service.status()
    summary = {k: s[k] for k in ("lines", "samples", "frames", "incomplete_frames", "skipped", "commands")}
    if service.model is not None:
        summary["postures_entered"] = dict(service.pipeline.postures)
    print(json.dumps({"summary": summary}), file=sys.stderr)
    if service.jsonl is not None and service.jsonl.error is not None:
        print(f"error: --jsonl {args.jsonl}: {service.jsonl.error.strerror or service.jsonl.error}", file=sys.stderr)
        return EX_IOERR
    return rc
