"""Every example config in etc/ passes ``uwbposed check-config``, and the multi-machine ones fit
together (the base station follows the Pi's wearer; each robot daemon its own operator)."""

from __future__ import annotations

from pathlib import Path

import pytest

from uwbposed.cli import main
from uwbposed.config import load_config

ETC = Path(__file__).resolve().parents[1] / "etc"
FILES = sorted(ETC.rglob("*.yaml"))


def test_there_are_examples() -> None:
    assert len(FILES) >= 10


@pytest.mark.parametrize("path", FILES, ids=lambda p: str(p.relative_to(ETC)))
def test_check_config_accepts_it(path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check-config", "--config", str(path)]) == 0, capsys.readouterr().err
    assert "robots:" in capsys.readouterr().out  # the effective config


def test_the_base_station_follows_the_pis_wearer() -> None:
    pi, base = load_config(ETC / "pi-listener.yaml"), load_config(ETC / "base-station.yaml")
    (_, bus), = pi.robots
    assert bus.type == "zenoh" and pi.root.wearer == "w1"
    remote = base.root.source.zenoh
    assert remote is not None and remote.wearer == pi.root.wearer and base.root.wearer == "w1"
    port = bus.listen[0].rsplit(":", 1)[1]  # type: ignore[attr-defined]
    assert all(e.endswith(f":{port}") for e in remote.connect)


def test_two_operators_each_robot_follows_its_own() -> None:
    d = ETC / "two-operators"
    wearers = {load_config(d / f"pi-{w}.yaml").root.wearer for w in ("alice", "bob")}
    assert wearers == {"alice", "bob"}
    robots = [load_config(d / f"robot-{w}.yaml") for w in ("alice", "bob")]
    followed = [r.root.source.zenoh.wearer for r in robots if r.root.source.zenoh is not None]
    assert followed == ["alice", "bob"]
    sockets = {r.root.control.socket for r in robots}
    uis = {r.root.ui.listen for r in robots if r.root.ui is not None}
    assert len(sockets) == 2 and len(uis) == 2  # two daemons on one host
