"""The robot plugin API: what a backend is, and everything the core asks of it.

A backend (entry-point group ``uwbposed.robots``, naming a :class:`Robot` subclass) only turns
an action into its wire format: ``connect``, ``perform(action)``, ``close``. The core's runner
(:mod:`uwbposed.robots.runner`, not part of this API) owns everything shared: the
posture-to-action mapping, streaming at a fixed rate, fail-safe on stale or unsure input, the
operator override, timeouts, reconnects with backoff, and the safe state on shutdown.

Actions are of two kinds: ``STREAM`` actions are setpoints re-sent at ``rate_hz`` (a velocity),
``ONCE`` actions are sent once when entered and never re-sent blindly (takeoff, land); after a
``ONCE`` action the runner streams the safe action, which also keeps the link alive. A new action
is sent at once, and the safe action exactly ``stall_s`` after the last posture.

A robot's ``mapping`` maps any class of the model (``validate_mapping`` with the model's classes)
to one of the backend's actions; its defaults are for the paper's nine postures, and those the
model lacks are left out. An action with a confirmation hold (``confirm_s``: the Tello's
``emergency``) is sent only once its posture has been held, sure and unbroken, that long.

Every hook the core calls is a method of :class:`Robot` with a default: ``configure`` (the
config with the daemon's context), ``attach`` (the daemon's clock), ``frame_listener``,
``status``, ``wearers``, ``publishes`` and ``local_ports``. Errors: ``connect`` and ``perform`` raise
OSError/ConnectionError/TimeoutError when the link is gone (the runner reconnects with backoff)
and :class:`RobotError` when the robot refused a command (the link stays up); any other
exception is a bug, logged with its traceback, and handled as a lost link. ``close`` never
raises. :mod:`uwbposed.testkit` checks a backend against all of it.
"""

from __future__ import annotations

import enum
import re
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from typing import Annotated, Any, ClassVar

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from uwbposed.clock import Clock
from uwbposed.exits import UnavailableError
from uwbposed.types import POSTURES, Frame, Posture, check_class_name

__all__ = ["ActionKind", "Robot", "RobotConfig", "RobotError", "known_classes"]

# A robot's name is in logs, the status, the live view and `--jsonl`: a word, no path, no spaces.
ROBOT_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


class ActionKind(enum.Enum):
    STREAM = "stream"
    ONCE = "once"


class RobotError(UnavailableError):
    """The robot refused a command (it answered, but not ``ok``). The link is still up."""


class RobotConfig(BaseModel):
    # No float is ever inf or nan, and every time is bounded: an infinite stall_s would be no
    # fail-safe at all.
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    name: str = Field(min_length=1)
    type: str
    mapping: dict[str, str] = Field(
        default_factory=dict, description="posture (any class of the model) -> action; merged over the backend's "
        "defaults"
    )
    confirm_s: dict[str, Annotated[float, Field(gt=0.0, le=60.0)]] = Field(
        default_factory=dict, description="action -> how long its posture must be held, sure and unbroken, before "
        "it is sent (s); merged over the backend's defaults (tello: emergency 1.5)")
    rate_hz: float = Field(10.0, gt=0.0, le=100.0, description="stream rate of setpoints (Hz)")
    stall_s: float = Field(0.5, gt=0.0, le=10.0, description="no fresh posture for this long -> safe action (s)")
    unsure_s: float = Field(
        2.0, gt=0.0, le=60.0, description="posture unsure (fresh frames, no state) this long counts as a stall (s)")
    stall_action: str | None = Field(None, description="action after stall_action_after_s of stall, e.g. land")
    stall_action_after_s: float = Field(10.0, gt=0.0, le=600.0, description="stall this long -> stall_action (s)")
    shutdown_action: str | None = Field(None, description="action sent on shutdown (default: safe action)")
    command_timeout_s: float = Field(3.0, gt=0.0, le=120.0, description="wait this long for one command (s)")
    reconnect_min_s: float = Field(0.5, gt=0.0, le=300.0)
    reconnect_max_s: float = Field(10.0, gt=0.0, le=300.0)

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        if not ROBOT_NAME.fullmatch(v):
            raise ValueError(f"{v!r} is not a robot name: letters, digits, '_', '.' and '-', starting with a "
                             "letter or digit, at most 64 (no spaces, no '/')")
        return v

    @model_validator(mode="after")
    def _backoff_order(self) -> RobotConfig:
        if self.reconnect_min_s > self.reconnect_max_s:
            raise ValueError(f"reconnect_min_s ({self.reconnect_min_s}) must not exceed reconnect_max_s")
        return self


class Robot(ABC):
    Config: ClassVar[type[RobotConfig]] = RobotConfig
    ACTIONS: ClassVar[dict[str, ActionKind]] = {}
    DEFAULT_MAPPING: ClassVar[dict[str, str]] = {}
    SAFE_ACTION: ClassVar[str] = "stop"
    LAND_ACTION: ClassVar[str | None] = None  # what `ctl land` sends, if the robot can land
    # Actions sent only once their posture was held this long (s), on top of the debouncer's hold
    # (config confirm_s may lengthen, not drop them); never a fail-safe (stall or shutdown action).
    CONFIRM_S: ClassVar[dict[str, float]] = {}
    # True: a backend that passes postures on (the Zenoh posture stream) rather than acting on
    # them; what they cost is for the robots at the other end (Service.long_hold_classes).
    RELAYS_POSTURES: ClassVar[bool] = False
    clock: Clock | None = None  # the daemon's clock (log time in a replay): attach()
    # True: a device (or an emulator of one) that takes commands at their real rate only, over a
    # network: a replay faster than real time would send it bursts (a Tello emulator missed
    # `land` in one), so `replay` refuses it (Service.replay_refusal).
    REAL_RATE: ClassVar[bool] = False

    def __init__(self, config: RobotConfig, emit: Callable[[str], None]) -> None:
        self.config = config
        self.name = config.name
        self._emit = emit

    def emit(self, command: str) -> None:
        """Record one command as sent on the wire (exact text where there is one)."""
        self._emit(command)

    @abstractmethod
    async def connect(self) -> None:
        """Open the link; raise OSError/ConnectionError/TimeoutError if the robot is not there."""

    @abstractmethod
    async def perform(self, action: str, posture: Posture | None, repeat: bool) -> None:
        """Send ``action``. Raise RobotError if refused, OSError/ConnectionError if the link is gone."""

    async def close(self) -> None:  # noqa: B027 - optional hook
        """Release the link. Never raises."""

    @classmethod
    def configure(cls, config: RobotConfig, wearer: str | None) -> RobotConfig:
        """The config this robot runs with in a daemon whose wearer is ``wearer`` (None: not
        named): a backend that publishes for a wearer fills in its own default here. Default:
        ``config`` itself."""
        return config

    @classmethod
    def publishes(cls, config: RobotConfig, wearer: str | None) -> set[str]:
        """The Zenoh keys this robot would publish a wearer's postures, ranges or liveliness on,
        in a daemon whose wearer is ``wearer``: a daemon that follows a wearer over Zenoh refuses a
        robot that would publish on that wearer's keys (a loop). Default: none."""
        return set()

    @classmethod
    def local_ports(cls, config: RobotConfig) -> set[int]:
        """The local UDP ports this robot binds (0, an ephemeral port, is none): the config
        refuses two robots on one. Default: none."""
        return set()

    def attach(self, clock: Clock) -> None:
        """The daemon's clock (log time in a replay), given once before the first connect."""
        self.clock = clock

    def status(self) -> dict[str, Any]:
        """What the backend adds to the robot's entry in ``uwbposed ctl status`` (JSON values)."""
        return {}

    def wearers(self) -> set[str]:
        """The wearers whose daemons this robot's link sees now (their liveliness on Zenoh), for
        the status. Default: none."""
        return set()

    def frame_listener(self, pairs: tuple[tuple[int, int], ...]) -> Callable[[Frame], None] | None:
        """For a backend that reports every frame (the ``zenoh`` stream's ranges): a callable the
        pipeline hands each frame to, on the loop and synchronously, so it must be cheap and
        never raise; ``pairs`` is the order of a frame's values. None (the default): no frames."""
        return None

    @classmethod
    def actions(cls, classes: Sequence[str]) -> dict[str, ActionKind]:
        """The backend's actions and their kinds, for a model of these classes (most: ACTIONS)."""
        return cls.ACTIONS

    @classmethod
    def default_mapping(cls, classes: Sequence[str]) -> dict[str, str]:
        """The backend's default mapping of these classes (DEFAULT_MAPPING's entries for them)."""
        return {c: a for c, a in cls.DEFAULT_MAPPING.items() if c in classes}

    @classmethod
    def validate_mapping(cls, config: RobotConfig, classes: Sequence[str] | None = None) -> dict[str, str]:
        """The effective mapping for a model of ``classes`` (None: no model here, a daemon that
        follows a remote wearer's postures, whose classes are the mapping's own and the nine).
        Raises ValueError naming a posture that is no class name or that the model lacks, an
        unknown action, or an action needing confirmation as a fail-safe."""
        for posture in config.mapping:
            check_class_name(posture)
        if classes is not None:
            missing = [p for p in config.mapping if p not in classes]
            if missing:
                raise ValueError(f"names posture(s) {', '.join(missing)} the model cannot recognise "
                                 f"(it knows {', '.join(classes)})")
        known = known_classes(config, classes)
        mapping = {**cls.default_mapping(known), **config.mapping}
        kinds = cls.actions(known)
        safeties = {a for a in (config.stall_action, config.shutdown_action) if a}
        bad = sorted((set(mapping.values()) | safeties | set(config.confirm_s)) - set(kinds))
        if bad:
            raise ValueError(f"unknown action(s) {', '.join(bad)}; {config.type} knows {', '.join(kinds)}")
        confirmed = {*cls.CONFIRM_S, *config.confirm_s}
        if safeties & confirmed:
            raise ValueError(f"{', '.join(sorted(safeties & confirmed))} needs a confirmation hold, so it "
                             "cannot be a stall_action or shutdown_action")
        return mapping

    @classmethod
    def confirm_holds(cls, config: RobotConfig) -> dict[str, float]:
        """action -> its confirmation hold (s): the backend's, with the config's on top; ValueError
        if the config would shorten one the backend asks for."""
        holds = {**cls.CONFIRM_S, **config.confirm_s}
        short = [f"{a} ({config.confirm_s[a]:g} s)" for a in config.confirm_s
                 if a in cls.CONFIRM_S and config.confirm_s[a] < cls.CONFIRM_S[a]]
        if short:
            raise ValueError(f"{', '.join(short)} below the backend's least "
                             f"({', '.join(f'{a} {s:g} s' for a, s in cls.CONFIRM_S.items())})")
        if any(v < 0 for v in holds.values()):
            raise ValueError("a confirmation hold is seconds >= 0")
        return holds


def known_classes(config: RobotConfig, classes: Sequence[str] | None) -> tuple[str, ...]:
    """The classes a robot's mapping is for: the model's; with no model here (a daemon that
    follows a remote wearer's postures), the nine of the built-in mappings and the mapping's own."""
    if classes is not None:
        return tuple(classes)
    return tuple(dict.fromkeys((*POSTURES, *config.mapping)))
