"""Third-party plugins are first-class: the out-of-tree udp-json backend, through the daemon."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

from uwbposed import plugins
from uwbposed.config import ConfigError, parse_config
from uwbposed.model import PostureModel
from uwbposed.service import Service


def test_builtins_and_installed_plugins_are_listed() -> None:
    robots = plugins.available(plugins.ROBOTS)
    assert {"console", "tello", "turtlebot4", "zenoh", "udp-json"} <= set(robots)
    assert "tiers" in plugins.available(plugins.SOURCES)


def test_unknown_robot_type_names_the_field() -> None:
    try:
        parse_config({"source": {"replay": __file__}, "robots": [{"name": "x", "type": "hovercraft"}]})
    except ConfigError as e:
        assert any(err.startswith("robots.0.type: unknown robot type 'hovercraft'") for err in e.errors), e.errors
    else:
        raise AssertionError("accepted an unknown robot type")


class _Collect(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.got: list[dict[str, object]] = []

    def datagram_received(self, data: bytes, addr: object) -> None:
        self.got.append(json.loads(data))


async def test_out_of_tree_plugin_drives_a_udp_peer(demo_log: Path, tiny_model: Path) -> None:
    loop = asyncio.get_running_loop()
    transport, peer = await loop.create_datagram_endpoint(_Collect, local_addr=("127.0.0.1", 0))
    port = transport.get_extra_info("sockname")[1]
    try:
        cfg = parse_config({
            "source": {"replay": str(demo_log)},
            "robots": [{"name": "game", "type": "udp-json", "port": port, "rate_hz": 2}],
        })
        svc = Service(cfg, model=PostureModel.load(tiny_model), speed=0)
        assert await svc.run() == 0
        for _ in range(50):  # datagrams sent during a flat-out replay are still in flight
            if len(peer.got) >= svc.commands["game"]:
                break
            await asyncio.sleep(0.01)
    finally:
        transport.close()
    postures = {d["posture"] for d in peer.got}
    assert {"takeoff", "up", "land"} <= postures
    assert peer.got[-1]["action"] == "unsure"  # the log ended: the stall made it go safe
