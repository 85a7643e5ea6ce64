"""The console backend: prints each new command. The demo's robot, and a template for plugins."""

from __future__ import annotations

import sys
from typing import ClassVar, Literal

from uwbposed.robots.base import ActionKind, Robot, RobotConfig
from uwbposed.types import POSTURES, Posture


class ConsoleConfig(RobotConfig):
    type: Literal["console"] = "console"
    stream: Literal["stdout", "stderr"] = "stdout"
    print_repeats: bool = False


class ConsoleRobot(Robot):
    Config = ConsoleConfig
    config: ConsoleConfig
    ACTIONS: ClassVar[dict[str, ActionKind]] = {
        "hold": ActionKind.STREAM,
        "takeoff": ActionKind.ONCE,
        "land": ActionKind.ONCE,
        **{p: ActionKind.STREAM for p in POSTURES if p not in ("standby", "takeoff", "land")},
    }
    DEFAULT_MAPPING: ClassVar[dict[str, str]] = {
        "standby": "hold",
        **{p: p for p in POSTURES if p != "standby"},
    }
    SAFE_ACTION = "hold"
    LAND_ACTION = "land"

    async def connect(self) -> None:
        return None

    async def perform(self, action: str, posture: Posture | None, repeat: bool) -> None:
        self.emit(action)
        if repeat and not self.config.print_repeats:
            return
        out = sys.stdout if self.config.stream == "stdout" else sys.stderr
        conf = f" ({posture.confidence:.2f})" if posture is not None and posture.state else ""
        print(f"[{self.name}] {action}{conf}", file=out, flush=True)
