"""The daemon's YAML configuration: one root model, validated before anything is opened.

Every error is reported as ``path.to.field: message``; the CLI exits 78 (EX_CONFIG) on them.
Relative paths resolve against the config file's folder.
"""

from __future__ import annotations

import difflib
import ipaddress
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, get_args

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from uwbposed import plugins
from uwbposed.bus import BusSecurity, load_key, wearer_key
from uwbposed.exits import EX_CONFIG, EX_USAGE, UwbposedError
from uwbposed.frames import DEFAULT_RATE_HZ, DEFAULT_STALE_S
from uwbposed.posture import PostureConfig
from uwbposed.robots.base import Robot, RobotConfig
from uwbposed.sources.base import LineFormat, LineFormatConfig
from uwbposed.types import MAX_NODES, NODE_ID_MAX, check_wearer_name
from uwbposed.zenoh_session import ZenohConfig, check_chunk, load_zenoh_config, open_endpoints

if TYPE_CHECKING:
    from uwbposed.model import ModelInfo


class ConfigError(UwbposedError):
    """A config that cannot run, one line a mistake, each naming its field."""

    exit_code = EX_CONFIG
    prefix = "config error"

    def __init__(self, errors: list[str]) -> None:
        super().__init__("\n".join(errors))
        self.errors = errors

    def lines(self) -> list[str]:
        return list(self.errors)


class OptionsError(ConfigError):
    """Command line options (``--port``, ``--gate-port``, ...) that cannot run: a usage error."""

    exit_code = EX_USAGE
    prefix = "error"


class RefusedRun(ConfigError):
    """A config and its run that must not go together (a faster than real time replay of a robot
    that takes its commands only at their real rate)."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


STOPBITS = (1, 1.5, 2)


DEFAULT_FORMAT = "tiers"
# Options of the tiers format that a source may give beside `format:` (source.serial.max_m); a
# format whose Config lacks one refuses it, naming the field.
FORMAT_SHORTHANDS = ("min_m", "max_m", "max_one_way_diff_m")


def format_spec(spec: str | dict[str, Any] | None, where: str,
                shorthands: dict[str, Any] | None = None) -> tuple[type[LineFormat], LineFormatConfig]:
    """A line format's class and its validated Config from ``spec``: a plugin name, or a mapping
    ``{name: NAME, option: value, ...}`` (None: the default format); ``shorthands``: options
    given beside the spec (``where``'s siblings). ConfigError names each mistake under ``where``."""
    spec = DEFAULT_FORMAT if spec is None else spec
    if isinstance(spec, str):
        name, options = spec, {}
    elif isinstance(spec, dict) and isinstance(spec.get("name"), str):
        name, options = spec["name"], {k: v for k, v in spec.items() if k != "name"}
    else:
        raise ConfigError([f"{where}: a line format is a name (e.g. {DEFAULT_FORMAT}) or a mapping with a 'name' "
                           "and the format's options"])
    try:
        cls = plugins.load(plugins.SOURCES, name, LineFormat)
    except plugins.PluginError as e:
        raise ConfigError([f"{where}: {e}"]) from None
    errors = []
    parent = where.rpartition(".")[0]
    given = shorthands or {}
    for key in given:
        if key not in cls.Config.model_fields:
            errors.append(f"{parent + '.' if parent else ''}{key}: the {name} format has no option {key} (its options: "
                          f"{', '.join(cls.Config.model_fields) or 'none'})")
        elif key in options:
            errors.append(f"{parent + '.' if parent else ''}{key}: given twice, here and in {where}")
    if errors:
        raise ConfigError(errors)
    try:
        return cls, cls.Config.model_validate({**given, **options})
    except ValidationError as e:
        # Options given beside the name only: the errors are where they were written.
        at = f"{parent}." if isinstance(spec, str) and parent else f"{where}."
        raise ConfigError(_errors(e, at)) from None


class _RangeSourceConfig(_Strict):
    """What every source of ranging lines shares: the line format, with its options."""

    format: str | dict[str, Any] = Field(
        DEFAULT_FORMAT, description="the line format: a uwbposed.sources plugin's name, or {name: NAME, "
        "option: value, ...} (docs/formats.md)")
    max_m: float | None = Field(None, gt=0, description="the tiers format's max_m (m)")
    min_m: float | None = Field(None, ge=0, description="the tiers format's min_m (m)")
    max_one_way_diff_m: float | None = Field(
        None, gt=0, description="the tiers format's max_one_way_diff_m: a pair's two one-way distances further "
        "apart than this are not averaged (m)")

    def format_spec(self, where: str = "format") -> tuple[type[LineFormat], LineFormatConfig]:
        """The line format's class and validated Config (:func:`format_spec`); ``where``: this
        source's ``format`` field, for the errors."""
        given = {k: getattr(self, k) for k in FORMAT_SHORTHANDS if getattr(self, k) is not None}
        return format_spec(self.format, where, given)

    def line_format(self) -> LineFormat:
        """A new parser of this source's lines (ConfigError if its format cannot be made)."""
        cls, cfg = self.format_spec()
        fmt: LineFormat = cls(cfg)
        return fmt


def _device_path(v: str) -> str:
    if not (v.startswith("/") or v.startswith("COM") or v.startswith("socket://") or v.startswith("rfc2217://")):
        raise ValueError(f"{v!r} is not a serial device path (e.g. /dev/ttyACM0 or /dev/uwb-listener)")
    return v


def _stopbits(v: float | None) -> float | None:
    if v is not None and v not in STOPBITS:
        raise ValueError("stopbits must be 1, 1.5 or 2")
    return v


class GateConfig(_Strict):
    """Node 1 of the TIERS ToF firmware, on its own USB port: it starts every ranging cycle only
    once it reads ``byte`` on its UART (printing ``-`` every 100 ms while it waits, ``S`` when
    released), and ``reset_byte`` restarts the sequence (``sources/gate.py``)."""

    port: str = Field(min_length=1, description="node 1's device path (not the listener's), ideally a udev symlink")
    baudrate: int | None = Field(None, gt=0, description="default: the source's")
    bytesize: Literal[5, 6, 7, 8] | None = Field(None, description="default: the source's")
    parity: Literal["N", "E", "O", "M", "S"] | None = Field(None, description="default: the source's")
    stopbits: float | None = Field(None, description="1, 1.5 or 2; default: the source's")
    byte: str = Field("s", min_length=1, max_length=1, description="releases one ranging cycle")
    reset_byte: str | None = Field("r", min_length=1, max_length=1,
                                   description="restarts the sequence; sent on every (re)open (null: never)")
    reset_line: str | None = Field(
        "8N1", pattern=r"^[5-8][NEOMS](1|1\.5|2)$",
        description="line settings the reset byte goes out with where the port's own would change it on the "
                    "wire (node 1's nRF52 UART is 8N1: under 7O2 'r' arrives as 0xF2); null: the port's own")
    reset_confirm_s: float = Field(
        0.5, gt=0.0, le=10.0,
        description="after the reset, wait this long for node 1's 'Transmission # : N' and '-' before the "
                    "first start byte (s)")

    _port = field_validator("port")(_device_path)
    _stop = field_validator("stopbits")(_stopbits)


class SerialConfig(_RangeSourceConfig):
    port: str = Field(min_length=1, description="device path, ideally a udev symlink")
    baudrate: int = Field(115200, gt=0)
    bytesize: Literal[5, 6, 7, 8] = 7
    parity: Literal["N", "E", "O", "M", "S"] = "O"
    stopbits: float = Field(2, description="1, 1.5 or 2")
    gate: GateConfig | None = Field(None, description="node 1's port, to keep the ranging cycles going")
    stall_timeout_s: float = Field(2.0, gt=0, le=60, description="no byte for this long: reopen the port (s)")
    reconnect_min_s: float = Field(0.5, gt=0, le=300)
    reconnect_max_s: float = Field(5.0, gt=0, le=300)

    _port = field_validator("port")(_device_path)
    _stop = field_validator("stopbits")(_stopbits)

    @model_validator(mode="before")
    @classmethod
    def _no_start_byte(cls, data: Any) -> Any:
        if isinstance(data, dict) and "start_byte" in data:
            # One byte per open on the listener's port released one cycle, then silence: node 1
            # (its own port) must be fed before every cycle.
            raise ValueError("start_byte is replaced by gate: {port: <node 1's port>} (node 1 waits for 's' "
                             "before every cycle, on its own USB port)")
        return data

    @model_validator(mode="after")
    def _backoff_order(self) -> SerialConfig:
        if self.reconnect_min_s > self.reconnect_max_s:
            raise ValueError(f"reconnect_min_s ({self.reconnect_min_s:g}) must not exceed "
                             f"reconnect_max_s ({self.reconnect_max_s:g})")
        return self

    @model_validator(mode="after")
    def _gate_apart(self) -> SerialConfig:
        if self.gate is not None and self.gate.port == self.port:
            raise ValueError(f"gate.port is the listener's port {self.port}: node 1 is a board of its own")
        return self

    def gate_serial(self) -> SerialConfig:
        """The gate's port as a SerialConfig: its own line settings where given, else the source's;
        the source's stall and reconnect times."""
        assert self.gate is not None
        g = self.gate
        settings = {k: v for k, v in (("baudrate", g.baudrate), ("bytesize", g.bytesize), ("parity", g.parity),
                                      ("stopbits", g.stopbits)) if v is not None}
        return self.model_copy(update={"port": g.port, "gate": None, **settings})


def serial_options(args: Any) -> SerialConfig:
    """The SerialConfig of a command line's serial options (``uwbposed.cli.common.add_serial_args``:
    ``--port``, ``--baudrate``, ``--bytesize``, ``--parity``, ``--stopbits``, ``--gate-port``);
    ConfigError naming the option of each mistake."""
    data = {"port": args.port, "baudrate": args.baudrate, "bytesize": args.bytesize, "parity": args.parity,
            "stopbits": args.stopbits, "gate": {"port": args.gate_port} if args.gate_port else None,
            "format": format_option(getattr(args, "format", None))}
    try:
        cfg = SerialConfig.model_validate(data)
        cfg.format_spec("--format")
        return cfg
    except ConfigError as e:
        raise OptionsError(e.errors) from None
    except ValidationError as e:
        errors = []
        for err in _errors(e):  # "gate.port: message" -> "--gate-port: message"
            path, sep, msg = err.partition(": ")
            errors.append(f"--{path.replace('.', '-').replace('_', '-')}{sep}{msg}" if sep else err)
        raise OptionsError(errors) from None


def format_option(text: str | None) -> str | dict[str, Any]:
    """A command line's ``--format``: a format's name, or a YAML mapping of its name and options
    (``--format '{name: csv, unit: cm}'``); the default format if None."""
    if text is None:
        return DEFAULT_FORMAT
    if not text.lstrip().startswith("{"):
        return text
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        value = None
    if not isinstance(value, dict):
        raise OptionsError([f"--format: {text!r} is neither a format's name nor a mapping {{name: NAME, ...}}"])
    return value


def recorded_format(fmt: str | None, header: dict[str, str], path: Path | str) -> LineFormat:
    """A parser of a recording's lines: in ``fmt`` (a command line's ``--format``; OptionsError
    if it cannot be), else in the format its header names (``# format:``; a UwblogError naming
    the file if it cannot be), else in the default format."""
    if fmt is not None or "format" not in header:
        return line_format_option(fmt)
    from uwbposed.uwblog import UwblogError

    try:
        return line_format_option(header["format"])
    except ConfigError as e:
        raise UwblogError(f"{path}: # format: {e.errors[0].removeprefix('--format: ')}") from None


def line_format_option(text: str | None) -> LineFormat:
    """A parser of the lines a command line's ``--format`` names; OptionsError if it cannot be."""
    try:
        cls, cfg = format_spec(format_option(text), "--format")
    except ConfigError as e:
        raise OptionsError(e.errors) from None
    fmt: LineFormat = cls(cfg)
    return fmt


class ReplaySourceConfig(_RangeSourceConfig):
    file: Path
    speed: float = Field(0.0, ge=0.0, le=1000.0, description="1 = real time, 0 = as fast as possible")


class ZenohSourceConfig(ZenohConfig, BusSecurity):
    """Another daemon's wearer, over Zenoh: its postures, or its ranges for our own model."""

    wearer: str | None = Field(None, description="the wearer to follow (default: the config's wearer)")
    take: Literal["posture", "ranges"] = Field("posture", description="their postures, or their ranges "
                                                "classified by this daemon's model")
    max_ahead_s: float = Field(5.0, gt=0.0, le=3600.0,
                               description="a posture or frame time this far ahead of our clock is refused (s)")
    max_skew_s: float = Field(1.0, gt=0.0, le=60.0,
                              description="with a key: a message sent further ahead of our clock, or longer "
                                          "ago, is refused; a time past ours by more than this locks no later "
                                          "message out (s; keep both machines on NTP)")
    lost_after_s: float = Field(1.0, gt=0.0, le=60.0,
                                description="with a key: the wearer is lost this long after their last "
                                            "authenticated message, whatever tokens are there (s)")
    reconnect_min_s: float = Field(0.5, gt=0, le=300)
    reconnect_max_s: float = Field(10.0, gt=0, le=300)

    @field_validator("wearer")
    @classmethod
    def _wearer(cls, v: str | None) -> str | None:
        return check_chunk(check_wearer_name(v), "wearer") if v is not None else None

    @model_validator(mode="after")
    def _backoff_order(self) -> ZenohSourceConfig:
        if self.reconnect_min_s > self.reconnect_max_s:
            raise ValueError(f"reconnect_min_s ({self.reconnect_min_s:g}) must not exceed "
                             f"reconnect_max_s ({self.reconnect_max_s:g})")
        return self


class SourceConfig(_Strict):
    serial: SerialConfig | None = None
    replay: ReplaySourceConfig | None = None
    zenoh: ZenohSourceConfig | None = None

    @field_validator("replay", mode="before")
    @classmethod
    def _replay_shorthand(cls, v: Any) -> Any:
        return {"file": v} if isinstance(v, str) else v

    @model_validator(mode="after")
    def _one(self) -> SourceConfig:
        if sum(s is not None for s in (self.serial, self.replay, self.zenoh)) != 1:
            raise ValueError("give exactly one of 'serial', 'replay' or 'zenoh'")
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
    stats_interval_s: float = Field(60.0, gt=0, le=86400)


class RootConfig(_Strict):
    source: SourceConfig
    model: Path | None = None
    wearer: str | None = Field(None, description="who wears the nodes: in logs and the Zenoh keys "
                               "uwbposed/<wearer>/...")
    nodes: list[Annotated[int, Field(ge=0, le=NODE_ID_MAX)]] | None = Field(
        None, min_length=2, max_length=MAX_NODES,
        description="the node ids worn; a model that needs others is refused (default: the model's)"
    )
    frames: FramesConfig = Field(default_factory=FramesConfig)
    posture: PostureConfig = Field(default_factory=PostureConfig)
    arming: Literal["auto", "operator"] = Field(
        "auto", description="how the wearer is armed on their standby before the robots follow them: auto (3 s "
        "standing still in standby, or `uwbposed ctl arm`) or operator (only `uwbposed ctl arm`)")
    robots: list[dict[str, Any]] = Field(default_factory=list)
    control: ControlConfig = Field(default_factory=ControlConfig)
    ui: UiConfig | None = None
    log: LogConfig = Field(default_factory=LogConfig)

    @field_validator("wearer")
    @classmethod
    def _wearer(cls, v: str | None) -> str | None:
        return check_chunk(check_wearer_name(v), "wearer") if v is not None else None

    @model_validator(mode="after")
    def _followed_wearer(self) -> RootConfig:
        """With a Zenoh source, the daemon's wearer is the one it follows: name them once."""
        remote = self.source.zenoh
        if remote is None:
            return self
        if remote.wearer is None:
            if self.wearer is None:
                raise ValueError("source.zenoh.wearer: name the wearer to follow (or set the top-level wearer)")
            remote.wearer = self.wearer
        elif self.wearer is None:
            self.wearer = remote.wearer
        elif self.wearer != remote.wearer:
            raise ValueError(f"source.zenoh.wearer: {remote.wearer!r} differs from the top-level wearer "
                             f"{self.wearer!r}; a daemon follows one wearer")
        return self


HIDDEN = "***"  # a secret in the effective config (too short to pass for a token if copied back)


class Config:
    """The validated configuration: the root, and each robot's own typed config."""

    def __init__(self, root: RootConfig, robots: list[tuple[type[Robot], RobotConfig]], path: Path | None) -> None:
        self.root = root
        self.robots = robots
        self.path = path

    def effective(self, model: ModelInfo | None = None, long_hold: Iterable[str] | None = None) -> dict[str, Any]:
        """The config as the daemon will run it: the model file it loads (and, given the loaded
        ``model``, the nodes it reads), each robot's mapping merged over its backend's defaults
        for the model's classes (and its confirmation holds), the classes given the long hold
        (``long_hold``: the debouncer's), and secrets masked (it is printed)."""
        from uwbposed.model import DEFAULT_MODEL

        d = self.root.model_dump(mode="json")
        for key in ("serial", "replay"):
            src = getattr(self.root.source, key)
            if src is not None:  # the format with every option, its own and its defaults
                _, fmt = src.format_spec(f"source.{key}.format")
                name = src.format if isinstance(src.format, str) else src.format["name"]
                d["source"][key]["format"] = {"name": name, **fmt.model_dump(mode="json")}
                for short in FORMAT_SHORTHANDS:
                    d["source"][key].pop(short, None)
        d["model"] = str(model.path if model is not None else self.root.model or DEFAULT_MODEL)
        if model is not None and self.root.nodes is None:
            d["nodes"] = list(model.nodes)
        if long_hold is not None:
            d["posture"]["long_hold"] = sorted(long_hold)
        classes = model.classes if model is not None else None
        d["robots"] = [cfg.model_dump(mode="json") | {"mapping": cls.validate_mapping(cfg, classes),
                                                      "confirm_s": cls.confirm_holds(cfg)}
                       for cls, cfg in self.robots]
        masked: dict[str, Any] = _masked(d)
        return masked


SECRET_WORDS = ("token", "password", "secret")


def _masked(value: Any) -> Any:
    """``value`` with every set field whose name says it is a secret (``ui.token``) as ``"***"``."""
    if isinstance(value, dict):
        return {k: HIDDEN if v is not None and any(w in str(k).lower() for w in SECRET_WORDS) else _masked(v)
                for k, v in value.items()}
    if isinstance(value, list):
        return [_masked(v) for v in value]
    return value


def _fmt(loc: tuple[int | str, ...], msg: str, prefix: str = "") -> str:
    # A model-level error of a robot has no field of its own: name the robot entry (robots.0).
    path = (prefix + ".".join(str(p) for p in loc)).rstrip(".")
    return f"{path}: {msg}" if path else msg


def _errors(e: ValidationError, prefix: str = "", model: type[BaseModel] | None = None) -> list[str]:
    """Each error of ``e`` as ``path: message``; an unknown key of ``model`` (the model ``e``
    validated) with the field it is closest to, if one is close."""
    out = []
    for err in e.errors():
        loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and p.startswith("function-")))
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "extra_forbidden" and model is not None and loc and isinstance(loc[-1], str):
            msg += _did_you_mean(loc[-1], _fields_at(model, loc[:-1]))
        out.append(_fmt(loc, msg, prefix).replace(": : ", ": "))
    return out


def _did_you_mean(key: str, fields: Iterable[str]) -> str:
    close = difflib.get_close_matches(key, list(fields), n=1, cutoff=0.6)
    return f"; did you mean `{close[0]}`?" if close else ""


def _fields_at(model: type[BaseModel], loc: tuple[int | str, ...]) -> list[str]:
    """The field names of the model found at ``loc`` below ``model`` (list indices and the
    optional's None skipped); none if the path leads to no model."""
    current: Any = model
    for part in loc:
        if isinstance(part, int):
            continue
        fields = getattr(current, "model_fields", None)
        if fields is None or part not in fields:
            return []
        current = _model_in(fields[part].annotation)
        if current is None:
            return []
    return list(getattr(current, "model_fields", {}))


def _model_in(annotation: Any) -> type[BaseModel] | None:
    """The pydantic model an annotation holds (``X``, ``X | None``, ``list[X]``), if any."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in get_args(annotation):
        if (found := _model_in(arg)) is not None:
            return found
    return None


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


def parse_config(data: Any, base_dir: Path | None = None, path: Path | None = None,
                 replay: Path | None = None) -> Config:
    """``replay``: a recording to be replayed through this config; it is the source when the
    config names none (a config of robots only)."""
    if not isinstance(data, dict):
        raise ConfigError(["(top level): the config must be a mapping of keys to values"])
    if _items(data, {}) > MAX_ITEMS:
        raise ConfigError([f"(top level): the config holds over {MAX_ITEMS} items (YAML aliases of aliases?)"])
    errors = _nul_bytes(data)
    if errors:
        raise ConfigError(errors)
    if replay is not None and data.get("source") is None:
        data = {**data, "source": {"replay": str(replay.resolve())}}
    root: RootConfig | None = None
    try:
        root = RootConfig.model_validate(data)
    except ValidationError as e:
        errors.extend(NO_SOURCE if err == "source: Field required" else err for err in _errors(e, model=RootConfig))
    # Robots are checked even when the root has errors, so one run reports every mistake.
    entries = data.get("robots") or []
    robots: list[tuple[type[Robot], RobotConfig]] = []
    names: set[str] = set()
    local_ports: dict[int, str] = {}  # a robot's own fixed UDP port (a tello's local_port) -> its name
    for i, entry in enumerate(entries if isinstance(entries, list) else []):
        prefix = f"robots.{i}."
        if not isinstance(entry, dict):
            errors.append(f"robots.{i}: a robot is a mapping with at least 'name' and 'type'")
            continue
        if not isinstance(entry.get("type"), str):
            errors.append(f"robots.{i}.type: a robot needs a 'type' (e.g. console, tello, turtlebot4, zenoh)")
            continue
        try:
            cls = plugins.load(plugins.ROBOTS, entry["type"], Robot)
        except plugins.PluginError as e:
            errors.append(f"robots.{i}.type: {e}")
            continue
        try:
            cfg = cls.Config.model_validate(entry)
        except ValidationError as e:
            errors.extend(_errors(e, prefix, model=cls.Config))
            continue
        try:
            cls.validate_mapping(cfg)
        except ValueError as e:
            errors.append(f"robots.{i}.mapping: {e}")
        try:
            cls.confirm_holds(cfg)
        except ValueError as e:
            errors.append(f"robots.{i}.confirm_s: {e}")
        if cfg.name in names:
            errors.append(f"robots.{i}.name: duplicate robot name {cfg.name!r}")
        names.add(cfg.name)
        for port in sorted(cls.local_ports(cfg)):
            if port in local_ports:
                # One socket per port: the second robot could never bind it (a drone answers only there).
                errors.append(f"robots.{i}.local_port: {cfg.name!r} and {local_ports[port]!r} both use local "
                              f"UDP port {port}; give each its own local_port")
            local_ports.setdefault(port, cfg.name)
        if root is not None and cfg.stall_s < root.posture.gap_s:
            # Else a gap between the two would end the fail-safe on the debouncer's old votes.
            errors.append(f"robots.{i}.stall_s: must be at least posture.gap_s ({root.posture.gap_s} s)")
        if root is not None and root.source.zenoh is not None and _republishes(cls, cfg, root.source.zenoh):
            errors.append(f"robots.{i}: would publish as {root.source.zenoh.wearer!r}, whom source.zenoh "
                          "follows (a loop); give it a wearer: of its own")
        robots.append((cls, cfg))
    if root is None:
        raise ConfigError(errors)
    base = base_dir or Path.cwd()
    if root.model is not None and not root.model.is_absolute():
        root.model = base / root.model
    if root.source.replay is not None and not root.source.replay.file.is_absolute():
        root.source.replay.file = base / root.source.replay.file
    sessions: list[tuple[str, BaseModel]] = [(f"robots.{i}", cfg) for i, (_, cfg) in enumerate(robots)]
    if root.source.zenoh is not None:
        sessions.append(("source.zenoh", root.source.zenoh))
    for where, session in sessions:
        errors += _session_files(where, session, base)
    if root.control.socket is not None and not root.control.socket.is_absolute():
        root.control.socket = base / root.control.socket
    for key in ("serial", "replay"):
        src = getattr(root.source, key)
        if src is not None:
            try:
                src.format_spec(f"source.{key}.format")
            except ConfigError as e:
                errors.extend(e.errors)
    if root.model is not None and not _is_file(root.model):
        errors.append(f"model: no such model file {root.model}")
    if root.source.replay is not None and not _is_file(root.source.replay.file):
        errors.append(f"source.replay.file: no such file {root.source.replay.file}")
    if errors:
        raise ConfigError(errors)
    return Config(root, robots, path)


NO_SOURCE = ("source: missing: say where the ranges come from (source: {serial: {port: /dev/uwb-listener}}, "
             "or replay:, zenoh:); a config of robots only is for `uwbposed replay LOG --config F`: check it "
             "with `uwbposed check-config --config F --replay LOG`")


def _session_files(where: str, cfg: BaseModel, base: Path) -> list[str]:
    """A Zenoh session's files resolved against ``base`` and checked (a zenoh config zenoh takes,
    a key only its owner reads); and a posture bus beyond loopback needs a key or ``insecure``."""
    errors = []
    if isinstance(cfg, ZenohConfig) and cfg.zenoh_config is not None:
        if not cfg.zenoh_config.is_absolute():
            cfg.zenoh_config = base / cfg.zenoh_config
        try:
            load_zenoh_config(cfg.zenoh_config)
        except ValueError as e:
            errors.append(f"{where}.zenoh_config: {e}")
    if not isinstance(cfg, BusSecurity):
        return errors
    if cfg.key_file is not None:
        if not cfg.key_file.is_absolute():
            cfg.key_file = base / cfg.key_file
        try:
            load_key(cfg.key_file)
        except ValueError as e:
            errors.append(f"{where}.key_file: {e}")
    elif isinstance(cfg, ZenohConfig) and not cfg.insecure and (beyond := open_endpoints(cfg)):
        errors.append(f"{where}.insecure: an unauthenticated posture bus beyond loopback ({', '.join(beyond)}) "
                      "lets anyone there drive the robots: give key_file (the wearer's key, made by "
                      "uwbposed bus-key FILE), or insecure: true")
    return errors


def _republishes(cls: type[Robot], cfg: RobotConfig, remote: ZenohSourceConfig) -> bool:
    """Whether a robot would publish on a key of the wearer the source follows (Robot.publishes;
    the daemon's wearer is the one it follows)."""
    if remote.wearer is None:
        return False
    theirs = {wearer_key(remote.wearer, kind) for kind in ("posture", "ranges", "alive")}
    return bool(cls.publishes(cfg, remote.wearer) & theirs)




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


def load_config(path: str | Path, replay: Path | None = None) -> Config:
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
    return parse_config(data, p.resolve().parent, p, replay)
