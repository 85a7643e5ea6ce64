"""Plugin discovery through entry points: the built-ins register in the package's own metadata
(pyproject.toml), the same way as anything installed beside it; nothing else lists them.

A plugin is checked when it is first asked for: its name (lower case letters, digits, ``-`` and
``_``; given by one distribution only), that it imports, and that it names a subclass of its
group's base class. Each failure is one line (:class:`PluginError`) and disables that plugin
alone; the answer is kept, so a broken plugin is tried once.
"""

from __future__ import annotations

import re
from functools import cache
from importlib.metadata import EntryPoint, entry_points
from typing import Any

from uwbposed.exits import EX_CONFIG, UwbposedError

ROBOTS = "uwbposed.robots"
SOURCES = "uwbposed.sources"
KIND = {ROBOTS: "robot", SOURCES: "line format"}  # what the errors call a plugin of each group

NAME = re.compile(r"[a-z][a-z0-9_-]{0,39}")


class PluginError(UwbposedError):
    """A plugin that is not installed, does not load, or is not the kind its group names."""

    exit_code = EX_CONFIG


@cache
def _scan(group: str) -> tuple[dict[str, EntryPoint], dict[str, str]]:
    """The group's entry points by name, and the names refused with why (a bad name, or a name
    two distributions give: which one would load is not ours to guess)."""
    found: dict[str, list[EntryPoint]] = {}
    for ep in entry_points(group=group):
        if ep.value not in {e.value for e in found.get(ep.name, [])}:  # a package seen twice on the path
            found.setdefault(ep.name, []).append(ep)
    eps: dict[str, EntryPoint] = {}
    refused: dict[str, str] = {}
    for name, those in found.items():
        if not NAME.fullmatch(name):
            refused[name] = (f"{KIND[group]} plugin {name!r} ({those[0].value}): not a plugin name (lower case "
                             "letters, digits, - and _, starting with a letter)")
        elif len(those) > 1:
            refused[name] = (f"{KIND[group]} plugin {name!r} is registered twice "
                             f"({', '.join(e.value for e in those)}): uninstall one")
        else:
            eps[name] = those[0]
    return eps, refused


def available(group: str) -> dict[str, EntryPoint]:
    """The group's usable entry points by name (not yet imported)."""
    return _scan(group)[0]


def refused(group: str) -> dict[str, str]:
    """The group's entry points that are refused by name, with the one line that says why."""
    return _scan(group)[1]


_loaded: dict[tuple[str, str, type[Any]], Any] = {}  # the class, or the PluginError it gave


def load(group: str, name: str, base: type[Any]) -> Any:
    """The plugin class ``name`` of ``group``, imported now, a subclass of ``base``; PluginError
    names the plugin and what is wrong with it in one line."""
    key = (group, name, base)
    if key not in _loaded:
        eps, bad = _scan(group)
        try:
            if name in bad:
                raise PluginError(bad[name])
            if name not in eps:
                kinds = ", ".join(sorted(eps)) or "none"
                raise PluginError(f"unknown {KIND[group]} type {name!r} (installed: {kinds})")
            _loaded[key] = check(eps[name], base)
        except PluginError as e:
            _loaded[key] = e
    found = _loaded[key]
    if isinstance(found, PluginError):
        raise PluginError(str(found))
    return found


def check(ep: EntryPoint, base: type[Any]) -> Any:
    """What ``ep`` names, imported, if it is a subclass of ``base``; else PluginError."""
    what = f"{KIND.get(ep.group, 'plugin')} plugin {ep.name!r} ({ep.value})"
    try:
        obj = ep.load()
    except Exception as e:  # noqa: BLE001 - whatever a plugin's import raises, it is one line
        text = " ".join(str(e).split())
        raise PluginError(f"{what} failed to load: {type(e).__name__}: {text}") from None
    if not isinstance(obj, type) or not issubclass(obj, base):
        it = f"the class {obj.__name__}" if isinstance(obj, type) else f"a {type(obj).__name__}"
        raise PluginError(f"{what} is not a {base.__module__}.{base.__qualname__} subclass (it names {it})")
    return obj
