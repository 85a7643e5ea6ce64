"""Device paths: check-config says when one is not there, and the udev rule makes every one the
examples name."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

from tests.test_config import _run

ROOT = Path(__file__).resolve().parent.parent


def test_check_config_warns_of_a_port_that_is_not_there(tmp_path: Path) -> None:
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump({"source": {"serial": {"port": str(tmp_path / "ttyACM7"),
                                                         "gate": {"port": str(tmp_path / "node1")}}}}))
    r = _run("check-config", "--config", str(cfg))
    assert r.returncode == 0, r.stderr  # a warning: the daemon waits for it
    warnings = [line for line in r.stderr.splitlines() if line.startswith("warning: ")]
    assert any(w.startswith(f"warning: source.serial.port: {tmp_path / 'ttyACM7'} is not present") for w in warnings)
    assert any(w.startswith(f"warning: source.serial.gate.port: {tmp_path / 'node1'} is not present")
               for w in warnings)


def _ports(data: object) -> list[str]:
    if isinstance(data, dict):
        return [v for k, v in data.items() if k == "port" and isinstance(v, str)] + [
            p for v in data.values() for p in _ports(v)]
    if isinstance(data, list):
        return [p for v in data for p in _ports(v)]
    return []


@pytest.mark.parametrize("example", sorted((ROOT / "etc").rglob("*.yaml")), ids=lambda p: p.name)
def test_the_udev_rule_makes_every_device_an_example_names(example: Path) -> None:
    rule = (ROOT / "systemd" / "99-uwb-listener.rules").read_text()
    made = {f"/dev/{name}" for line in rule.splitlines() if not line.startswith("#")
            for name in re.findall(r'SYMLINK\+="([^"]+)"', line)}
    serial = (yaml.safe_load(example.read_text()).get("source") or {}).get("serial") or {}
    for port in _ports(serial):
        assert port in made, f"{example.name} names {port}, which systemd/99-uwb-listener.rules does not make"
