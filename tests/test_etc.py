"""Every example config in etc/ passes ``uwbposed check-config``, and the multi-machine ones fit
together (the base station follows the Pi's wearer; each robot daemon its own operator).

The examples name their wearers' keys next to them (``key_file: w1.key``), which no repository
holds: :func:`etc_with_keys` copies etc/ and makes each key as the docs say (``uwbposed bus-key``)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import yaml

from uwbposed.cli import main
from uwbposed.config import load_config

ETC = Path(__file__).resolve().parents[1] / "etc"
FILES = sorted(ETC.rglob("*.yaml"))


def _key_files(data: object) -> list[str]:
    if isinstance(data, dict):
        return [v for k, v in data.items() if k == "key_file" and isinstance(v, str)] + \
            [f for v in data.values() for f in _key_files(v)]
    return [f for v in data for f in _key_files(v)] if isinstance(data, list) else []


def etc_with_keys(tmp: Path) -> Path:
    """A copy of etc/ in ``tmp`` with every key its examples name made by ``uwbposed bus-key``."""
    out = tmp / "etc"
    shutil.copytree(ETC, out)
    for name in ("uwbposed", "models"):  # what the examples name relative to the repository
        (tmp / name).symlink_to(ETC.parent / name)
    for path in out.rglob("*.yaml"):
        for name in _key_files(yaml.safe_load(path.read_text(encoding="utf-8"))):
            key = path.parent / name
            if not key.exists():
                assert main(["bus-key", str(key)]) == 0
    return out


def test_there_are_examples() -> None:
    assert len(FILES) >= 10


@pytest.mark.parametrize("path", FILES, ids=lambda p: str(p.relative_to(ETC)))
def test_check_config_accepts_it(path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    copy = etc_with_keys(tmp_path) / path.relative_to(ETC)
    capsys.readouterr()
    assert main(["check-config", "--config", str(copy)]) == 0, capsys.readouterr().err
    assert "robots:" in capsys.readouterr().out  # the effective config


def test_the_base_station_follows_the_pis_wearer(tmp_path: Path) -> None:
    etc = etc_with_keys(tmp_path)
    pi, base = load_config(etc / "pi-listener.yaml"), load_config(etc / "base-station.yaml")
    (_, bus), = pi.robots
    assert bus.type == "zenoh" and pi.root.wearer == "w1"
    remote = base.root.source.zenoh
    assert remote is not None and remote.wearer == pi.root.wearer and base.root.wearer == "w1"
    port = bus.listen[0].rsplit(":", 1)[1]  # type: ignore[attr-defined]
    assert all(e.endswith(f":{port}") for e in remote.connect)
    assert bus.key_file.name == remote.key_file.name == "w1.key"  # type: ignore[attr-defined]


def test_two_operators_each_robot_follows_its_own(tmp_path: Path) -> None:
    d = etc_with_keys(tmp_path) / "two-operators"
    wearers = {load_config(d / f"pi-{w}.yaml").root.wearer for w in ("alice", "bob")}
    assert wearers == {"alice", "bob"}
    robots = [load_config(d / f"robot-{w}.yaml") for w in ("alice", "bob")]
    followed = [r.root.source.zenoh.wearer for r in robots if r.root.source.zenoh is not None]
    assert followed == ["alice", "bob"]
    sockets = {r.root.control.socket for r in robots}
    uis = {r.root.ui.listen for r in robots if r.root.ui is not None}
    assert len(sockets) == 2 and len(uis) == 2  # two daemons on one host
