"""``uwbposed ctl hover|land|resume|stance|status|ui-url``: the operator override, through the
daemon's control socket (:mod:`uwbposed.components.control`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from uwbposed.cli.common import examples, load_config
from uwbposed.components.control import COMMANDS, ControlError, UntrustedSocket, client_path, request
from uwbposed.exits import EX_NOPERM, EX_UNAVAILABLE, exit_code, report


def cmd_ctl(args: argparse.Namespace) -> int:
    socket_path = args.socket
    if socket_path is None and args.config is not None:
        socket_path = load_config(args.config).root.control.socket
    try:
        path = client_path(socket_path)
        answer = request(path, args.action)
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
    elif args.action == "stance":
        print(f"stance: taken anew from the next {answer['stance']['anchor_s']:g} s: stand in standby, "
              "feet together, until then")
    else:
        print(f"override: {answer['override'] or 'none (robots follow the wearer)'}")
    return 0


def add_commands(sub: Any) -> None:
    p = sub.add_parser("ctl", help="operator override: hover, land or resume every robot; stance; status; "
                                   "ui-url (the live view's URL with its token)",
                       description="Talk to the running daemon over its control socket: hover or land holds "
                                   "every robot until resume; stance takes the wearer's stance anew from the next "
                                   "seconds (the model's stance baseline: the wearer stands in standby, feet "
                                   "together); status prints the daemon's state as JSON (version, model, posture, "
                                   "stance, robots, counters); ui-url prints the live view's URL with the token "
                                   "its override buttons need.",
                       epilog=examples("uwbposed ctl hover", "uwbposed ctl resume", "uwbposed ctl stance",
                                       "uwbposed ctl ui-url",
                                       "sudo -u uwbposed uwbposed ctl status --config /etc/uwbposed/config.yaml"))
    p.add_argument("action", choices=COMMANDS, help="what to do: " + ", ".join(COMMANDS))
    p.add_argument("--socket", type=Path, default=None, help="the daemon's control socket (default: found)")
    p.add_argument("--config", type=Path, default=None, help="read control.socket from this config")
    p.set_defaults(func=cmd_ctl)
