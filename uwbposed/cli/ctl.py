"""``uwbposed ctl arm|disarm|hover|land|resume|stance|status|ui-url``: the operator override, through the
daemon's control socket (:mod:`uwbposed.components.control`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from uwbposed.cli.common import examples, load_config
from uwbposed.components.control import (
    COMMANDS,
    REQUEST_TIMEOUT_S,
    ControlError,
    UntrustedSocket,
    client_path,
    request,
)
from uwbposed.exits import EX_NOPERM, EX_UNAVAILABLE, exit_code, report
from uwbposed.stance import ARM_S


def cmd_ctl(args: argparse.Namespace) -> int:
    socket_path = args.socket
    if socket_path is None and args.config is not None:
        socket_path = load_config(args.config).root.control.socket
    try:
        path = client_path(socket_path)
        # An arming answers once its seconds are read (or refused): wait for them.
        arming = args.action in ("arm", "stance")
        answer = request(path, args.action, REQUEST_TIMEOUT_S + (ARM_S + 4.0 if arming else 0.0))
    except UntrustedSocket as e:
        print(f"error: refusing to talk to this control socket: {e}; nothing was sent "
              "(set XDG_RUNTIME_DIR, or pass --socket PATH to the daemon's own)", file=sys.stderr)
        return exit_code(e)
    except ControlError as e:
        return report(e)
    except PermissionError:
        print(f"error: no permission to use {path}: run as the service user (sudo -u uwbposed) or root",
              file=sys.stderr)
        return EX_NOPERM
    except (OSError, ValueError) as e:
        print(f"error: cannot talk to the daemon on {path}: {e}", file=sys.stderr)
        return EX_UNAVAILABLE
    if not answer.get("ok"):
        print(f"error: {answer.get('error')}", file=sys.stderr)
        return 1
    if args.action == "status":
        print(json.dumps(answer["status"], indent=2))
    elif args.action == "ui-url":
        print(answer["url"])
    elif args.action in ("arm", "stance"):
        bias = answer["calibration"]["standby"]
        print(f"armed: the robots follow the wearer (calibration: standby {bias:+.2f})")
    elif args.action == "disarm":
        print("disarmed: the robots hold their safe state until the wearer is armed again")
    else:
        print(f"override: {answer['override'] or 'none (robots follow the wearer)'}")
    return 0


def add_commands(sub: Any) -> None:
    p = sub.add_parser("ctl", help="operator override: arm or disarm the wearer; hover, land or resume every "
                                   "robot; status; ui-url (the live view's URL with its token)",
                       description="Talk to the running daemon over its control socket: arm says the wearer "
                                   f"stands still in standby now, and the next {ARM_S:g} s take their stance and "
                                   "calibration and arm them (it answers once armed, or says why not); disarm "
                                   "holds every robot safe until the wearer is armed again; hover or land holds "
                                   "every robot until resume; stance is arm; status prints the daemon's state as "
                                   "JSON (version, model, posture, arming, robots, counters); ui-url prints the "
                                   "live view's URL with the token its override buttons need.",
                       epilog=examples("uwbposed ctl arm", "uwbposed ctl hover", "uwbposed ctl resume",
                                       "uwbposed ctl ui-url",
                                       "sudo -u uwbposed uwbposed ctl status --config /etc/uwbposed/config.yaml"))
    p.add_argument("action", choices=COMMANDS, help="what to do: " + ", ".join(COMMANDS))
    p.add_argument("--socket", type=Path, default=None, help="the daemon's control socket (default: found)")
    p.add_argument("--config", type=Path, default=None, help="read control.socket from this config")
    p.set_defaults(func=cmd_ctl)
