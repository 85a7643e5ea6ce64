"""Bad configs: every error names its field path, and the CLI exits 78 (EX_CONFIG)."""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import structlog
import yaml

from uwbposed.cli import main
from uwbposed.config import ConfigError, parse_config

UWBPOSED = [sys.executable, "-m", "uwbposed"]


@pytest.fixture(autouse=True)
def _restore_logging() -> Iterator[None]:
    """`run` configures structlog for this process: put the defaults back after each test."""
    yield
    structlog.reset_defaults()


def _base(tmp_path: Path, **root: Any) -> dict[str, Any]:
    log = tmp_path / "x.uwblog"
    log.write_text("# uwbposed-log 1\n")
    d: dict[str, Any] = {"source": {"replay": str(log)}, "robots": [{"name": "c", "type": "console"}]}
    d.update(root)
    return d


def _errors(data: Any, base: Path) -> list[str]:
    with pytest.raises(ConfigError) as e:
        parse_config(data, base)
    return e.value.errors


@pytest.mark.parametrize(("patch", "field"), [
    ({"source": {"serial": {"port": "not-a-port"}}}, "source.serial.port: "),
    ({"source": {"serial": {"port": "/dev/ttyACM0", "baudrate": "fast"}}}, "source.serial.baudrate: "),
    ({"source": {"serial": {"port": "/dev/ttyACM0", "stopbits": 3}}}, "source.serial.stopbits: "),
    ({"source": {"serial": {"port": "/dev/ttyACM0", "parity": "X"}}}, "source.serial.parity: "),
    ({"source": {"serial": {"port": "/dev/ttyACM0", "format": "nmea"}}}, "source.serial.format: "),
    ({"source": {"serial": {"port": "/dev/ttyACM0", "colour": "red"}}}, "source.serial.colour: "),
    ({"source": {"serial": {"port": "/dev/ttyACM0", "min_m": 3, "max_m": 2}}},
     "source.serial: min_m (3) must be below max_m (2)"),
    ({"source": {"serial": {"port": "/dev/ttyACM0", "reconnect_min_s": 9}}},
     "source.serial: reconnect_min_s (9) must not exceed reconnect_max_s (5)"),
    ({"source": {"replay": {"file": "x.uwblog", "min_m": 1, "max_m": 1}}}, "source.replay: min_m (1) must be below"),
    ({"source": {}}, "source: "),
    ({"frames": {"rate_hz": -1}}, "frames.rate_hz: "),
    ({"posture": {"k": 9, "n": 8}}, "posture: "),
    ({"log": {"level": "loud"}}, "log.level: "),
    ({"control": {"socket": 5}}, "control.socket: "),
    ({"nodes": [1]}, "nodes: "),
    ({"unknown_key": 1}, "unknown_key: "),
    ({"model": "nope.onnx"}, "model: "),
    ({"source": {"replay": "missing.uwblog"}}, "source.replay.file: "),
    ({"robots": [{"name": "c", "type": "warpdrive"}]}, "robots.0.type: "),
    ({"robots": [{"name": "c"}]}, "robots.0.type: "),
    ({"robots": [{"name": "c", "type": "console", "rate_hz": "often"}]}, "robots.0.rate_hz: "),
    ({"robots": [{"name": "c", "type": "console", "wheels": 4}]}, "robots.0.wheels: "),
    ({"robots": [{"name": "c", "type": "console", "mapping": {"up": "fly"}}]}, "robots.0.mapping: "),
    ({"robots": [{"name": "c", "type": "console", "stall_action": "explode"}]}, "robots.0.mapping: "),
    ({"robots": [{"name": "c", "type": "console"}, {"name": "c", "type": "console"}]}, "robots.1.name: "),
])
def test_each_error_names_its_field(tmp_path: Path, patch: dict[str, Any], field: str) -> None:
    errors = _errors(_base(tmp_path, **patch), tmp_path)
    assert any(e.startswith(field) for e in errors), errors


def test_tello_port_not_a_port_names_robots_0_port(tmp_path: Path) -> None:
    pytest.importorskip("uwbposed.robots.tello")  # the Tello backend lands from its own branch
    errors = _errors(_base(tmp_path, robots=[{"name": "d", "type": "tello", "port": "not-a-port"}]), tmp_path)
    assert any(e.startswith("robots.0.port: ") for e in errors), errors


def test_all_errors_at_once(tmp_path: Path) -> None:
    data = _base(tmp_path, frames={"rate_hz": 0}, log={"level": "loud"})
    errors = _errors(data, tmp_path)
    assert len(errors) == 2


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    """The real CLI, in this process (fast); ``check-config`` on not-a-port runs as a subprocess."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(list(args))
        except SystemExit as e:
            rc = int(e.code or 0)
    return subprocess.CompletedProcess(list(args), rc, out.getvalue(), err.getvalue())


def _write(tmp_path: Path, data: Any, name: str = "config.yaml") -> Path:
    p = tmp_path / name
    p.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    return p


def test_check_config_not_a_port_exits_78_naming_port(tmp_path: Path) -> None:
    cfg = _write(tmp_path, {"source": {"serial": {"port": "not-a-port"}}, "robots": [{"name": "c", "type": "console"}]})
    r = subprocess.run([*UWBPOSED, "check-config", "--config", str(cfg)], capture_output=True, text=True,
                       timeout=60, check=False)
    assert r.returncode == 78
    assert "source.serial.port: 'not-a-port' is not a serial device path" in r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize(("text", "needle"), [
    ("source: [1, 2", "not valid YAML"),
    ("- just\n- a list\n", "(top level)"),
    ("source: {replay: x.uwblog}\nrobots: [{name: c, type: submarine}]\n", "robots.0.type: unknown robot type"),
])
def test_check_config_garbage_files(tmp_path: Path, text: str, needle: str) -> None:
    r = _run("check-config", "--config", str(_write(tmp_path, text)))
    assert r.returncode == 78
    assert needle in r.stderr and "Traceback" not in r.stderr


def test_missing_config_file(tmp_path: Path) -> None:
    r = _run("check-config", "--config", str(tmp_path / "nope.yaml"))
    assert r.returncode == 78
    assert "cannot read the config" in r.stderr


def test_corrupt_model_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x08\x01garbage, not a protobuf" * 10)
    cfg = _write(tmp_path, _base(tmp_path, model=str(bad)))
    for cmd in ("check-config", "run"):
        r = _run(cmd, "--config", str(cfg))
        assert r.returncode == 78, r.stderr
        assert "model: " in r.stderr and "bad.onnx" in r.stderr
        assert "Traceback" not in r.stderr


def _relabelled(tiny_model: Path, out: Path, key: str, value: Any) -> Path:
    import onnx

    m = onnx.load(str(tiny_model))
    for p in m.metadata_props:
        if p.key == key:
            p.value = json.dumps(value)
    onnx.save(m, str(out))
    return out


def test_a_mapping_follows_the_models_classes(tmp_path: Path, tiny_model: Path) -> None:
    """The defaults map what the model has (a class it lacks is left out, silently); a class it
    has and no robot maps is warned about; a mapping naming a class it lacks is refused (78)."""
    from uwbposed.types import POSTURES

    classes = [("wave" if p == "left" else p) for p in POSTURES]  # a model that cannot see "left"
    model = _relabelled(tiny_model, tmp_path / "m.onnx", "uwbposed.classes", classes)
    r = _run("check-config", "--config", str(_write(tmp_path, _base(tmp_path, model=str(model)))))
    assert r.returncode == 0, r.stderr
    assert "warning: no robot maps the model's class(es) wave: they hold every robot still" in r.stderr
    mapping = yaml.safe_load(r.stdout)["robots"][0]["mapping"]
    assert "left" not in mapping and "wave" not in mapping and mapping["right"] == "right"

    data = _base(tmp_path, model=str(model))
    data["robots"][0]["mapping"] = {"wave": "left", "left": "right"}
    r = _run("check-config", "--config", str(_write(tmp_path, data)))
    assert r.returncode == 78
    assert r.stderr.startswith("config error: robots.0.mapping: names posture(s) left the model cannot recognise "
                               "(it knows standby, up, down, takeoff, land, wave, right, forward, backward); "
                               "model m.onnx"), r.stderr
    assert "Traceback" not in r.stderr


def test_a_mapping_key_must_be_a_class_name(tmp_path: Path) -> None:
    data = _base(tmp_path)
    data["robots"][0]["mapping"] = {"Wave!": "left"}
    assert _errors(data, tmp_path) == [
        "robots.0.mapping: posture name 'Wave!' must be lower-case letters, digits and _, starting with a letter "
        "(e.g. climb, yaw_left)"]


def test_model_nodes_not_worn_are_named(tmp_path: Path, tiny_model: Path) -> None:
    cfg = _write(tmp_path, _base(tmp_path, model=str(tiny_model), nodes=[2, 3, 4, 5]))
    r = _run("check-config", "--config", str(cfg))
    assert r.returncode == 78
    assert "node(s) 6" in r.stderr and "tiny.onnx" in r.stderr


def test_good_config_prints_the_effective_one(tmp_path: Path, tiny_model: Path) -> None:
    cfg = _write(tmp_path, _base(tmp_path, model=str(tiny_model)))
    r = _run("check-config", "--config", str(cfg))
    assert r.returncode == 0, r.stderr
    eff = yaml.safe_load(r.stdout)
    assert eff["robots"][0]["stall_s"] == 0.5 and eff["robots"][0]["unsure_s"] == 2.0
    assert eff["control"]["enabled"] is True


def test_serial_command_line_defaults_are_the_configs() -> None:
    from uwbposed.cli import build_parser
    from uwbposed.config import SerialConfig, serial_options

    want = SerialConfig(port="/dev/ttyACM0")
    for argv in (["record", "--port", "/dev/ttyACM0", "--output", "o.uwblog"],
                 ["enroll", "--port", "/dev/ttyACM0", "--output", "o.onnx"]):
        assert serial_options(build_parser().parse_args(argv)) == want, argv
    gated = serial_options(build_parser().parse_args(["record", "--port", "/dev/a", "--gate-port", "/dev/b",
                                                      "--output", "o.uwblog"]))
    assert gated.gate is not None and gated.gate.port == "/dev/b" and gated.gate_serial().bytesize == 7


def _models_in(annotation: object) -> list[type]:
    """The pydantic models an annotation names (``X | None``, ``list[X]``, ``dict[str, X]``)."""
    import typing

    from pydantic import BaseModel

    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    return [m for arg in typing.get_args(annotation) for m in _models_in(arg)]


def test_every_float_in_the_config_is_finite_and_every_time_bounded() -> None:
    """No config float may be inf or nan, and every time (``*_s``) has an upper bound:
    `stall_s: .inf` would turn the fail-safe off, and `reconnect_max_s: .inf` would stop a source
    retrying. Every model the config can hold is walked, the built-in robots' too."""
    import typing

    import annotated_types

    from uwbposed import plugins
    from uwbposed.config import RootConfig
    from uwbposed.robots.base import Robot

    robots = [plugins.load(plugins.ROBOTS, n, Robot).Config for n in plugins.available(plugins.ROBOTS)]
    todo: list[type] = [RootConfig, *robots]
    seen: set[type] = set()
    unbounded = []
    while todo:
        model = todo.pop()
        if model in seen:
            continue
        seen.add(model)
        assert model.model_config.get("allow_inf_nan") is False, f"{model.__name__} allows inf/nan"
        for name, field in model.model_fields.items():
            todo += _models_in(field.annotation)
            floats = field.annotation is float or float in typing.get_args(field.annotation)
            # the field's own bounds, or those of its values (dict[str, Annotated[float, Field(le=…)]])
            inner = [m for a in typing.get_args(field.annotation) for m in getattr(a, "__metadata__", ())]
            inner += [m for i in inner for m in getattr(i, "metadata", ())]
            bounded = any(isinstance(m, annotated_types.Le | annotated_types.Lt) for m in [*field.metadata, *inner])
            if floats and name.endswith("_s") and not bounded:
                unbounded.append(f"{model.__name__}.{name}")
    assert not unbounded, f"times with no upper bound: {unbounded}"
