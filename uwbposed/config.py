"""The daemon's YAML configuration: one root model, validated before anything is opened.

Every error is reported as ``path.to.field: message``; the CLI exits 78 (EX_CONFIG) on them.
Relative paths resolve against the config file's folder.
"""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from uwbposed import plugins
from uwbposed.frames import DEFAULT_RATE_HZ, DEFAULT_STALE_S
from uwbposed.posture import PostureConfig
from uwbposed.robots.base import Robot, RobotConfig


class ConfigError(Exception):
    def __init__(self, errors: list[str]) -> None:
        super().__init__("\n".join(errors))
        self.errors = errors


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


STOPBITS = (1, 1.5, 2)


class _RangeSourceConfig(_Strict):
    """What every source of ranging lines shares: the line format and the plausible distances."""

    format: str = "tiers"
    max_m: float = Field(20.0, gt=0)
    min_m: float = Field(0.05, ge=0)

    @model_validator(mode="after")
    def _range_order(self) -> _RangeSourceConfig:
        if self.min_m >= self.max_m:
            raise ValueError(f"min_m ({self.min_m:g}) must be below max_m ({self.max_m:g})")
        return self


class SerialConfig(_RangeSourceConfig):
    port: str = Field(min_length=1, description="device path, ideally a udev symlink")
    baudrate: int = Field(115200, gt=0)
    bytesize: Literal[5, 6, 7, 8] = 7
    parity: Literal["N", "E", "O", "M", "S"] = "O"
    stopbits: float = Field(2, description="1, 1.5 or 2")
    start_byte: str | None = Field(None, max_length=1, description="written on open for a gate node, e.g. 's'")
    stall_timeout_s: float = Field(2.0, gt=0, description="no byte for this long: reopen the port (s)")
    reconnect_min_s: float = Field(0.5, gt=0)
    reconnect_max_s: float = Field(5.0, gt=0)

    @field_validator("stopbits")
    @classmethod
    def _stopbits(cls, v: float) -> float:
        if v not in STOPBITS:
            raise ValueError("stopbits must be 1, 1.5 or 2")
        return v

    @model_validator(mode="after")
    def _backoff_order(self) -> SerialConfig:
        if self.reconnect_min_s > self.reconnect_max_s:
            raise ValueError(f"reconnect_min_s ({self.reconnect_min_s:g}) must not exceed "
                             f"reconnect_max_s ({self.reconnect_max_s:g})")
        return self

    @field_validator("port")
    @classmethod
    def _device_path(cls, v: str) -> str:
        if not (v.startswith("/") or v.startswith("COM") or v.startswith("socket://") or v.startswith("rfc2217://")):
            raise ValueError(f"{v!r} is not a serial device path (e.g. /dev/ttyACM0 or /dev/uwb-listener)")
        return v


class ReplaySourceConfig(_RangeSourceConfig):
    file: Path
    speed: float = Field(0.0, ge=0.0, description="1 = real time, 0 = as fast as possible")


class SourceConfig(_Strict):
    serial: SerialConfig | None = None
    replay: ReplaySourceConfig | None = None

    @field_validator("replay", mode="before")
    @classmethod
    def _replay_shorthand(cls, v: Any) -> Any:
        return {"file": v} if isinstance(v, str) else v

    @model_validator(mode="after")
    def _one(self) -> SourceConfig:
        if (self.serial is None) == (self.replay is None):
            raise ValueError("give exactly one of 'serial' or 'replay'")
        return self


class FramesConfig(_Strict):
    rate_hz: float = Field(DEFAULT_RATE_HZ, gt=0, le=200)
    stale_s: float = Field(DEFAULT_STALE_S, gt=0)


class ControlConfig(_Strict):
    enabled: bool = Field(True, description="serve the operator override socket (`uwbposed ctl`)")
    socket: Path | None = Field(None, description="Unix socket for `uwbposed ctl` (owner-only); default: "
                                "$RUNTIME_DIRECTORY, /run/uwbposed or the user's runtime dir")


LOOPBACK_NAMES = ("localhost",)


def parse_listen(listen: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT`` for IPv6; port 0 picks a free one) -> (host, port)."""
    host, sep, port_text = listen.rpartition(":")
    if not sep or not host:
        raise ValueError(f"{listen!r} is not HOST:PORT (e.g. 127.0.0.1:8080)")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"{listen!r}: port {port_text!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"{listen!r}: port must be 0..65535")
    return host, port


def is_loopback(host: str) -> bool:
    if host.lower() in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to anything


class UiConfig(_Strict):
    listen: str = Field("127.0.0.1:8080", description="HOST:PORT of the web UI; loopback unless a token is set")
    token: str | None = Field(None, min_length=8, description="needed by every request; required to bind a "
                              "non-loopback address (without it, overrides need the generated one: "
                              "`uwbposed ctl ui-url`)")
    max_connections: int = Field(64, ge=1, le=1024, description="open connections at once (viewers, page loads); "
                                 "one more is answered 503 and closed")

    @field_validator("listen")
    @classmethod
    def _listen(cls, v: str) -> str:
        parse_listen(v)
        return v

    @model_validator(mode="after")
    def _token_off_loopback(self) -> UiConfig:
        host, _ = parse_listen(self.listen)
        if not is_loopback(host) and not self.token:
            # Anyone on the robot's Wi-Fi could otherwise land or resume the robots.
            raise ValueError(f"listening on {host} (not loopback) needs a ui.token")
        return self


class LogConfig(_Strict):
    format: Literal["auto", "json", "console"] = "auto"
    level: Literal["debug", "info", "warning", "error"] = "info"
    stats_interval_s: float = Field(60.0, gt=0)


class RootConfig(_Strict):
    source: SourceConfig
    model: Path | None = None
    wearer: str | None = Field(None, description="who wears the nodes: in logs and the posture stream")
    nodes: list[int] | None = Field(
        None, min_length=2, description="the node ids worn; a model that needs others is refused (default: the model's)"
    )
    frames: FramesConfig = Field(default_factory=FramesConfig)
    posture: PostureConfig = Field(default_factory=PostureConfig)
    robots: list[dict[str, Any]] = Field(default_factory=list)
    control: ControlConfig = Field(default_factory=ControlConfig)
    ui: UiConfig | None = None
    log: LogConfig = Field(default_factory=LogConfig)


class Config:
    """The validated configuration: the root, and each robot's own typed config."""

    def __init__(self, root: RootConfig, robots: list[tuple[type[Robot], RobotConfig]], path: Path | None) -> None:
        self.root = root
        self.robots = robots
        self.path = path

    def effective(self) -> dict[str, Any]:
        d = self.root.model_dump(mode="json")
        d["robots"] = [cfg.model_dump(mode="json") for _, cfg in self.robots]
        return d


def _fmt(loc: tuple[int | str, ...], msg: str, prefix: str = "") -> str:
    # A model-level error of a robot has no field of its own: name the robot entry (robots.0).
    path = (prefix + ".".join(str(p) for p in loc)).rstrip(".")
    return f"{path}: {msg}" if path else msg


def _errors(e: ValidationError, prefix: str = "") -> list[str]:
    out = []
    for err in e.errors():
        loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and p.startswith("function-")))
        msg = err["msg"].removeprefix("Value error, ")
        out.append(_fmt(loc, msg, prefix).replace(": : ", ": "))
    return out


def parse_config(data: Any, base_dir: Path | None = None, path: Path | None = None) -> Config:
    if not isinstance(data, dict):
        raise ConfigError(["(top level): the config must be a mapping of keys to values"])
    errors: list[str] = []
    root: RootConfig | None = None
    try:
        root = RootConfig.model_validate(data)
    except ValidationError as e:
        errors.extend(_errors(e))
    # Robots are checked even when the root has errors, so one run reports every mistake.
    entries = data.get("robots") or []
    robots: list[tuple[type[Robot], RobotConfig]] = []
    names: set[str] = set()
    for i, entry in enumerate(entries if isinstance(entries, list) else []):
        prefix = f"robots.{i}."
        if not isinstance(entry, dict):
            errors.append(f"robots.{i}: a robot is a mapping with at least 'name' and 'type'")
            continue
        if not isinstance(entry.get("type"), str):
            errors.append(f"robots.{i}.type: a robot needs a 'type' (e.g. console, tello, turtlebot4, zenoh)")
            continue
        try:
            cls = plugins.load(plugins.ROBOTS, entry["type"])
        except plugins.PluginError as e:
            errors.append(f"robots.{i}.type: {e}")
            continue
        try:
            cfg = cls.Config.model_validate(entry)
        except ValidationError as e:
            errors.extend(_errors(e, prefix))
            continue
        try:
            cls.validate_mapping(cfg)
        except ValueError as e:
            errors.append(f"robots.{i}.mapping: {e}")
        if cfg.name in names:
            errors.append(f"robots.{i}.name: duplicate robot name {cfg.name!r}")
        names.add(cfg.name)
        if root is not None and cfg.stall_s < root.posture.gap_s:
            # Else a gap between the two would end the fail-safe on the debouncer's old votes.
            errors.append(f"robots.{i}.stall_s: must be at least posture.gap_s ({root.posture.gap_s} s)")
        robots.append((cls, cfg))
    if root is None:
        raise ConfigError(errors)
    base = base_dir or Path.cwd()
    if root.model is not None and not root.model.is_absolute():
        root.model = base / root.model
    if root.source.replay is not None and not root.source.replay.file.is_absolute():
        root.source.replay.file = base / root.source.replay.file
    if root.control.socket is not None and not root.control.socket.is_absolute():
        root.control.socket = base / root.control.socket
    for key in ("serial", "replay"):
        src = getattr(root.source, key)
        if src is not None:
            try:
                plugins.load(plugins.SOURCES, src.format)
            except plugins.PluginError as e:
                errors.append(f"source.{key}.format: {e}")
    if root.model is not None and not root.model.is_file():
        errors.append(f"model: no such model file {root.model}")
    if root.source.replay is not None and not root.source.replay.file.is_file():
        errors.append(f"source.replay.file: no such file {root.source.replay.file}")
    if errors:
        raise ConfigError(errors)
    return Config(root, robots, path)


def load_config(path: str | Path) -> Config:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError([f"{p}: cannot read the config: {e.strerror or e}"]) from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        raise ConfigError([f"{p}: not valid YAML{where}: {getattr(e, 'problem', e)}"]) from None
    return parse_config(data, p.resolve().parent, p)
