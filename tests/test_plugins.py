"""Third-party plugins are first-class: the out-of-tree udp-json backend, through the daemon."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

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


def test_the_builtins_are_registered_once_in_pyproject_and_installed_so() -> None:
    """pyproject.toml's entry points are the one list of built-ins: the installed metadata has
    every one, each loads as its group's kind, and every backend module of the package is listed."""
    import ast
    import tomllib

    from uwbposed.robots.base import Robot
    from uwbposed.sources.base import LineFormat

    root = Path(__file__).resolve().parent.parent
    eps = tomllib.loads((root / "pyproject.toml").read_text())["project"]["entry-points"]
    for group, base in ((plugins.ROBOTS, Robot), (plugins.SOURCES, LineFormat)):
        installed = {n: ep.value for n, ep in plugins.available(group).items()}
        assert eps[group].items() <= installed.items(), f"{group}: reinstall (pip install -e .)"
        for name in eps[group]:
            assert issubclass(plugins.load(group, name, base), base)
    listed = {v.partition(":")[0] for v in eps[plugins.ROBOTS].values()}
    for path in (root / "uwbposed" / "robots").glob("*.py"):
        tree = ast.parse(path.read_text())
        backends = [n.name for n in tree.body if isinstance(n, ast.ClassDef)
                    and any(isinstance(b, ast.Name) and b.id == "Robot" for b in n.bases)]
        if backends:
            assert f"uwbposed.robots.{path.stem}" in listed, f"{path.name} defines {backends}: register it"


def test_a_plugin_of_the_wrong_kind_is_one_line_and_disables_it_alone(monkeypatch: Any) -> None:
    from importlib.metadata import EntryPoint

    fake = {**plugins.available(plugins.ROBOTS),
            "notarobot": EntryPoint("notarobot", "uwbposed.types:Frame", plugins.ROBOTS),
            "broken": EntryPoint("broken", "uwbposed_no_such_module:Robot", plugins.ROBOTS)}
    real = plugins._scan
    monkeypatch.setattr(plugins, "_scan", lambda group: (fake, {}) if group == plugins.ROBOTS else real(group))
    monkeypatch.setattr(plugins, "_loaded", {})
    try:
        parse_config({"source": {"replay": __file__}, "robots": [
            {"name": "a", "type": "notarobot"}, {"name": "b", "type": "broken"}, {"name": "c", "type": "console"}]})
    except ConfigError as e:
        errors = e.errors
    else:
        raise AssertionError("accepted a plugin that is no Robot")
    assert errors == [
        "robots.0.type: robot plugin 'notarobot' (uwbposed.types:Frame) is not a uwbposed.robots.base.Robot "
        "subclass (it names the class Frame)",
        "robots.1.type: robot plugin 'broken' (uwbposed_no_such_module:Robot) failed to load: "
        "ModuleNotFoundError: No module named 'uwbposed_no_such_module'",
    ]  # one line each, and the console robot beside them is fine


def test_robot_names_are_words() -> None:
    for bad in (" a/b ", "a/b", " a", "a b", ""):
        try:
            parse_config({"source": {"replay": __file__}, "robots": [{"name": bad, "type": "console"}]})
        except ConfigError as e:
            assert e.errors[0].startswith("robots.0.name: "), e.errors
        else:
            raise AssertionError(f"accepted the robot name {bad!r}")
