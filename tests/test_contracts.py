"""The built-in robots pass the plugin contract a third-party backend is held to (uwbposed.testkit):
the console with no peer, the Tello against the stand-in drone on loopback."""

from __future__ import annotations

import contextlib
from collections.abc import AsyncIterator
from typing import Any, ClassVar

from uwbposed.devtools.standins import StandInTello, free_port
from uwbposed.robots.console import ConsoleRobot
from uwbposed.robots.tello import TelloRobot
from uwbposed.testkit import RobotContract


class TestConsoleContract(RobotContract):
    robot_class = ConsoleRobot
    config: ClassVar[dict[str, Any]] = {"name": "c", "type": "console"}


class TestTelloContract(RobotContract):
    robot_class = TelloRobot
    # local_port 0: an ephemeral command port, so the check never waits on another program's 8889
    config: ClassVar[dict[str, Any]] = {"name": "t", "type": "tello", "host": "127.0.0.1", "port": 8889,
                                        "state_port": None, "local_port": 0}

    @contextlib.asynccontextmanager
    async def peer(self) -> AsyncIterator[dict[str, Any]]:
        async with StandInTello() as drone:
            yield {"host": drone.host, "port": drone.port}

    def absent(self) -> dict[str, Any] | None:
        return {"port": free_port(udp=True), "answer_timeout_s": 0.5}
