"""The posture stream on Zenoh: a robot backend that reports rather than commands.

Each posture change is published at once, and the current one again at ``rate_hz`` (a
heartbeat, default 1 Hz), as JSON on ``key`` (default ``uwbposed/posture``)::

    {"t": 1765689600.12, "posture": "forward", "confidence": 0.97, "wearer": "w1"}

``t`` is the time of the latest posture (log time in a replay), ``posture`` is null while the
daemon is unsure, the input is stale, or the operator holds the robots (the safe action
``unsure``); ``t`` is null before the first posture. Any process, anywhere on the Zenoh network,
can subscribe without a serial port of its own.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any, ClassVar, Literal

from pydantic import Field, field_validator

from uwbposed.robots.base import ActionKind, Robot
from uwbposed.types import POSTURES, Posture
from uwbposed.zenoh_session import ZenohLink, ZenohRobotConfig, check_key

UNSURE = "unsure"


class ZenohPostureConfig(ZenohRobotConfig):
    type: Literal["zenoh"] = "zenoh"
    key: str = Field("uwbposed/posture", description="the Zenoh key the posture JSON is published on")
    wearer: str | None = Field(None, description="who wears the nodes; goes into every message")
    rate_hz: float = Field(1.0, gt=0.0, le=100.0, description="heartbeat rate (Hz); changes go out at once")

    @field_validator("key")
    @classmethod
    def _key(cls, v: str) -> str:
        return check_key(v, "key")


class ZenohPostureRobot(Robot):
    Config = ZenohPostureConfig
    config: ZenohPostureConfig
    ACTIONS: ClassVar[dict[str, ActionKind]] = {**{p: ActionKind.STREAM for p in POSTURES},
                                                UNSURE: ActionKind.STREAM}
    DEFAULT_MAPPING: ClassVar[dict[str, str]] = {p: p for p in POSTURES}
    SAFE_ACTION = UNSURE
    LAND_ACTION = None
    REAL_RATE = True

    def __init__(self, config: ZenohPostureConfig, emit: Callable[[str], None]) -> None:
        super().__init__(config, emit)
        self.link = ZenohLink(config, config.name)
        self.sent = 0

    def message(self, action: str, posture: Posture | None) -> str:
        return json.dumps({
            "t": round(posture.t, 6) if posture is not None else None,
            "posture": None if action == UNSURE else action,
            "confidence": round(posture.confidence, 4) if posture is not None else None,
            "wearer": self.config.wearer,
        })

    async def connect(self) -> None:
        await self.link.open([self.config.key])

    async def perform(self, action: str, posture: Posture | None, repeat: bool) -> None:
        text = self.message(action, posture)
        self.link.put(self.config.key, text.encode())
        self.sent += 1
        self.emit(text)

    async def close(self) -> None:
        await self.link.close()

    def status(self) -> dict[str, Any]:
        return {"key": self.config.key, "sent": self.sent, "peers": self.link.peers(),
                "subscribed": self.link.matching(self.config.key)}
