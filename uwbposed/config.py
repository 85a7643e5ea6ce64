"""The daemon's YAML configuration: one root model, validated before anything is opened.

Every error is reported as ``path.to.field: message``; the CLI exits 78 (EX_CONFIG) on them.
Relative paths resolve against the config file's folder.
"""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from uwbposed import plugins
from uwbposed.frames import DEFAULT_RATE_HZ, DEFAULT_STALE_S
from uwbposed.posture import PostureConfig
from uwbposed.robots.base import Robot, RobotConfig
from uwbposed.types import MAX_NODES, NODE_ID_MAX


class ConfigError(Exception):
    def __init__(self, errors: list[str]) -> None:
        super().__init__("\n".join(errors))
        self.errors = errors


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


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
    stall_timeout_s: float = Field(2.0, gt=0, le=60, description="no byte for this long: reopen the port (s)")
    reconnect_min_s: float = Field(0.5, gt=0, le=300)
    reconnect_max_s: float = Field(5.0, gt=0, le=300)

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


SERIAL_OPTIONS = ("port", "baudrate", "bytesize", "parity", "stopbits", "start_byte")
"""The SerialConfig fields a command line gives as options (``--start-byte`` for start_byte)."""


def serial_options(options: Any) -> SerialConfig:
    """The SerialConfig of a command line's serial options (attributes of ``options``), or
    ConfigError naming each bad one as its option: ``--port: '/x' is not a serial device path``."""
    try:
        return SerialConfig(**{k: getattr(options, k) for k in SERIAL_OPTIONS})
    except ValidationError as e:
        fields = (err.partition(": ") for err in _errors(e))
        raise ConfigError([f"--{field.replace('_', '-')}{sep}{msg}" for field, sep, msg in fields]) from None


class ReplaySourceConfig(_RangeSourceConfig):
    file: Path
    speed: float = Field(0.0, ge=0.0, le=1000.0, description="1 = real time, 0 = as fast as possible")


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
    stale_s: float = Field(DEFAULT_STALE_S, gt=0, le=5, description="a pair's range older than this is missing (s)")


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
    token: str | None = Field(None, min_length=8, description="required to bind a non-loopback address")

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
    stats_interval_s: float = Field(60.0, gt=0, le=86400)


class RootConfig(_Strict):
    source: SourceConfig
    model: Path | None = None
    wearer: str | None = Field(None, description="who wears the nodes: in logs and the posture stream")
    nodes: list[Annotated[int, Field(ge=0, le=NODE_ID_MAX)]] | None = Field(
        None, min_length=2, max_length=MAX_NODES,
        description="the node ids worn; a model that needs others is refused (default: the model's)"
    )
    frames: FramesConfig = Field(default_factory=FramesConfig)
    posture: PostureConfig = Field(default_factory=PostureConfig)
    robots: list[dict[str, Any]] = Field(default_factory=list)
    control: ControlConfig = Field(default_factory=ControlConfig)
    ui: UiConfig | None = None
    log: LogConfig = Field(default_factory=LogConfig)


HIDDEN = "***"  # a secret in the effective config (too short to pass for a token if copied back)


class Config:
    """The validated configuration: the root, and each robot's own typed config."""

    def __init__(self, root: RootConfig, robots: list[tuple[type[Robot], RobotConfig]], path: Path | None) -> None:
        self.root = root
        self.robots = robots
        self.path = path

    def effective(self) -> dict[str, Any]:
        """The whole config with every default, as plain data; ``ui.token`` masked (it is
        printed, and the live view's overrides need it)."""
        d = self.root.model_dump(mode="json")
        d["robots"] = [cfg.model_dump(mode="json") for _, cfg in self.robots]
        if d["ui"] is not None and d["ui"]["token"] is not None:
            d["ui"]["token"] = HIDDEN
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


def _nul_bytes(data: Any, where: str = "", seen: set[int] | None = None) -> list[str]:
    """An error for every key or string value that holds a NUL byte: no path, device, host or
    name has one (the OS refuses it in a path: an exception deep inside, not a config error).
    Each list or mapping is looked at once: YAML aliases share them, and a few lines of aliases
    of aliases make a document of billions of items."""
    if isinstance(data, str):
        return [f"{where or '(top level)'}: contains a NUL byte"] if "\0" in data else []
    seen = set() if seen is None else seen
    if not isinstance(data, dict | list) or id(data) in seen:
        return []
    seen.add(id(data))
    errors = []
    for key, value in data.items() if isinstance(data, dict) else enumerate(data):
        name = f"{where}.{key}" if where else str(key)
        if isinstance(key, str) and "\0" in key:
            errors.append(f"{name!r}: a key contains a NUL byte")
        errors += _nul_bytes(value, name, seen)
    return errors


MAX_ITEMS = 100_000
"""The most keys, values and items a config may hold, YAML aliases expanded (a few lines of
aliases of aliases make billions, which validating would take hours over)."""


def _items(data: Any, sizes: dict[int, int]) -> int:
    """How many keys, values and items ``data`` holds with every alias expanded; each shared list
    or mapping is sized once (``sizes``, by id)."""
    if not isinstance(data, dict | list):
        return 1
    if id(data) not in sizes:
        parts = [*data.keys(), *data.values()] if isinstance(data, dict) else data
        sizes[id(data)] = 1 + sum(_items(x, sizes) for x in parts)
    return sizes[id(data)]


def _is_file(path: Path) -> bool:
    """Path.is_file, False for a path the OS cannot even look up (too long, say)."""
    try:
        return path.is_file()
    except OSError:
        return False


def parse_config(data: Any, base_dir: Path | None = None, path: Path | None = None) -> Config:
    if not isinstance(data, dict):
        raise ConfigError(["(top level): the config must be a mapping of keys to values"])
    if _items(data, {}) > MAX_ITEMS:
        raise ConfigError([f"(top level): the config holds over {MAX_ITEMS} items (YAML aliases of aliases?)"])
    errors = _nul_bytes(data)
    if errors:
        raise ConfigError(errors)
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
    if root.model is not None and not _is_file(root.model):
        errors.append(f"model: no such model file {root.model}")
    if root.source.replay is not None and not _is_file(root.source.replay.file):
        errors.append(f"source.replay.file: no such file {root.source.replay.file}")
    if errors:
        raise ConfigError(errors)
    return Config(root, robots, path)


class _UniqueKeyLoader(yaml.SafeLoader):
    """yaml.safe_load's loader, but a key given twice in one mapping is an error (YAML says keys
    are unique; PyYAML keeps the last one, so a second ``source:`` silently replaced the first)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        first: dict[Any, int] = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":  # `<<: *anchor`: its keys may be given again
                continue
            key = self.construct_object(key_node, deep=deep)
            try:
                seen = key in first
            except TypeError:  # an unhashable key: the constructor's own error names it
                continue
            if seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"duplicate key {key!r} (first on line {first[key] + 1})", key_node.start_mark)
            first[key] = key_node.start_mark.line
        mapping: dict[Any, Any] = super().construct_mapping(node, deep)
        return mapping


def load_config(path: str | Path) -> Config:
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise ConfigError([f"{p}: cannot read the config: {e.strerror or e}"]) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        raise ConfigError([f"{p}: not UTF-8 text (line {line}: byte 0x{raw[e.start]:02x})"]) from None
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)  # a SafeLoader
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        raise ConfigError([f"{p}: not valid YAML{where}: {getattr(e, 'problem', e)}"]) from None
    except RecursionError:
        raise ConfigError([f"{p}: not a config: lists or mappings nested too deeply to read"]) from None
    return parse_config(data, p.resolve().parent, p)
