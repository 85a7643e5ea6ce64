"""A robot backend as a separate package: each posture as a JSON datagram over UDP.

    robots:
      - name: unity
        type: udp-json
        host: 127.0.0.1
        port: 9870

Datagram: ``{"robot": name, "action": "up", "posture": "up", "confidence": 0.97}``. Sent on
every posture change and re-sent at ``rate_hz`` (the core runner does the timing, the fail-safe
and the reconnects; this class only writes the wire format).
"""

from __future__ import annotations

import asyncio
import json
from typing import ClassVar, Literal

from pydantic import Field

from uwbposed.robots.base import ActionKind, Robot, RobotConfig
from uwbposed.types import POSTURES, Posture


class UdpJsonConfig(RobotConfig):
    type: Literal["udp-json"] = "udp-json"
    host: str = "127.0.0.1"
    port: int = Field(9870, ge=1, le=65535)
    rate_hz: float = Field(5.0, gt=0.0, le=100.0)


class UdpJsonRobot(Robot):
    Config = UdpJsonConfig
    config: UdpJsonConfig
    ACTIONS: ClassVar[dict[str, ActionKind]] = {"unsure": ActionKind.STREAM, **{p: ActionKind.STREAM for p in POSTURES}}
    DEFAULT_MAPPING: ClassVar[dict[str, str]] = {p: p for p in POSTURES}
    SAFE_ACTION = "unsure"

    _transport: asyncio.DatagramTransport | None = None

    async def connect(self) -> None:
        loop = asyncio.get_running_loop()
        self._transport, _ = await loop.create_datagram_endpoint(
            asyncio.DatagramProtocol, remote_addr=(self.config.host, self.config.port)
        )

    async def perform(self, action: str, posture: Posture | None, repeat: bool) -> None:
        if self._transport is None:
            raise ConnectionError("not connected")
        msg = {
            "robot": self.name,
            "action": action,
            "posture": posture.state if posture is not None and action != "unsure" else None,
            "confidence": round(posture.confidence, 4) if posture is not None else None,
        }
        text = json.dumps(msg)
        self._transport.sendto(text.encode())
        self.emit(text)

    async def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None
