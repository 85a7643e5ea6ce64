"""The udp-json backend against the plugin contract (uwbposed.testkit), with a peer on loopback."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from typing import Any, ClassVar

from uwbposed_udpjson import UdpJsonRobot

from uwbposed.testkit import RobotContract


class TestUdpJsonContract(RobotContract):
    robot_class = UdpJsonRobot
    config: ClassVar[dict[str, Any]] = {"name": "game", "type": "udp-json", "host": "127.0.0.1", "port": 9870}

    @contextlib.asynccontextmanager
    async def peer(self) -> AsyncIterator[dict[str, Any]]:
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, local_addr=("127.0.0.1", 0))
        try:
            yield {"port": transport.get_extra_info("sockname")[1]}
        finally:
            transport.close()
