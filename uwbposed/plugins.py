"""Plugin discovery through entry points; built-ins register through the same groups."""

from __future__ import annotations

from functools import cache
from importlib.metadata import EntryPoint, entry_points
from typing import Any

from uwbposed.exits import EX_CONFIG, UwbposedError

ROBOTS = "uwbposed.robots"
SOURCES = "uwbposed.sources"

# Used when the package metadata is not installed (running from a source tree).
_BUILTIN: dict[str, dict[str, str]] = {
    SOURCES: {"tiers": "uwbposed.sources.tiers:TiersFormat"},
    ROBOTS: {
        "console": "uwbposed.robots.console:ConsoleRobot",
        "tello": "uwbposed.robots.tello:TelloRobot",
        "turtlebot4": "uwbposed.robots.turtlebot4:TurtleBot4Robot",
        "zenoh": "uwbposed.robots.zenoh_posture:ZenohPostureRobot",
    },
}


class PluginError(UwbposedError):
    """A plugin that is not installed, does not load, or is not the kind its group names."""

    exit_code = EX_CONFIG


@cache
def available(group: str) -> dict[str, EntryPoint]:
    eps = {ep.name: ep for ep in entry_points(group=group)}
    for name, value in _BUILTIN.get(group, {}).items():
        eps.setdefault(name, EntryPoint(name, value, group))
    return eps


def load(group: str, name: str) -> Any:
    """The plugin class, imported lazily; PluginError names the plugin if it cannot load."""
    eps = available(group)
    if name not in eps:
        kinds = ", ".join(sorted(eps)) or "none"
        raise PluginError(f"unknown {group.rsplit('.', 1)[-1][:-1]} type {name!r} (installed: {kinds})")
    try:
        return eps[name].load()
    except Exception as e:
        raise PluginError(f"plugin {name!r} ({eps[name].value}) failed to load: {type(e).__name__}: {e}") from e
