"""The wearer on Zenoh: a robot backend that reports rather than commands.

One session publishes, for the wearer (``wearer``, else the config's top-level one):

- the posture JSON on ``uwbposed/<wearer>/posture`` (``key`` overrides; ``uwbposed/posture``
  with no wearer), at once on each change and again at ``rate_hz`` (a heartbeat, 10 Hz: a
  daemon driving robots from it goes safe ``stall_s`` after the last message);
- every frame's ranges on ``uwbposed/<wearer>/ranges`` (``ranges: false`` turns them off);
- the liveliness token ``uwbposed/<wearer>/alive/<sid>`` while the session is up: a daemon that
  takes this wearer sees it go when this one dies or loses the network.

The formats are in :mod:`uwbposed.bus`. ``posture`` is null while the daemon is unsure, the
input is stale, or the operator holds the robots (the safe action ``unsure``); the operator's
hover or land also goes out as ``hold`` at once (:meth:`ZenohPostureRobot.relay_hold`), and
followers hold their robots the same way. With ``key_file`` every message is sealed under the
wearer's key (a fresh session id at each connect) and the token's key carries its tag. The same
session watches every wearer's token (``wearers_seen`` in the status, capped). Any process on
the Zenoh network can subscribe without a serial port of its own.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any, Literal

import structlog
from pydantic import Field, field_validator

from uwbposed.bus import (
    ALIVE_ANY,
    BusSecurity,
    Hold,
    RangesEncoder,
    Sealer,
    WearersSeen,
    encode_posture,
    load_key,
    wearer_key,
)
from uwbposed.robots.base import ActionKind, Robot, RobotConfig
from uwbposed.types import Frame, Posture
from uwbposed.zenoh_session import ZenohLink, ZenohRobotConfig, check_chunk, check_key

log = structlog.get_logger("uwbposed.robot")

UNSURE = "unsure"
LEGACY_KEY = "uwbposed/posture"  # the key without a wearer


class ZenohPostureConfig(ZenohRobotConfig, BusSecurity):
    type: Literal["zenoh"] = "zenoh"
    key: str | None = Field(None, description="the posture JSON's key (default uwbposed/<wearer>/posture)")
    wearer: str | None = Field(None, description="who wears the nodes (default: the config's wearer)")
    ranges: bool = Field(True, description="publish every frame's ranges on uwbposed/<wearer>/ranges")
    rate_hz: float = Field(10.0, gt=0.0, le=100.0, description="heartbeat rate (Hz); changes go out at once")

    @field_validator("key")
    @classmethod
    def _key(cls, v: str | None) -> str | None:
        return check_key(v, "key") if v is not None else None

    @field_validator("wearer")
    @classmethod
    def _wearer(cls, v: str | None) -> str | None:
        return check_chunk(v, "wearer") if v is not None else None

    @property
    def posture_key(self) -> str:
        if self.key is not None:
            return self.key
        return wearer_key(self.wearer, "posture") if self.wearer else LEGACY_KEY


class ZenohPostureRobot(Robot):
    Config = ZenohPostureConfig
    config: ZenohPostureConfig
    SAFE_ACTION = UNSURE
    LAND_ACTION = None
    REAL_RATE = True
    RELAYS_POSTURES = True

    # Its actions are the classes themselves (each published as it is), and unsure.
    @classmethod
    def actions(cls, classes: Sequence[str]) -> dict[str, ActionKind]:
        return {**{c: ActionKind.STREAM for c in classes}, UNSURE: ActionKind.STREAM}

    @classmethod
    def default_mapping(cls, classes: Sequence[str]) -> dict[str, str]:
        return {c: c for c in classes}

    @classmethod
    def configure(cls, config: RobotConfig, wearer: str | None) -> RobotConfig:
        # The posture stream names the daemon's wearer unless the robot names its own.
        if isinstance(config, ZenohPostureConfig) and config.wearer is None and wearer is not None:
            return config.model_copy(update={"wearer": wearer})
        return config

    @classmethod
    def publishes(cls, config: RobotConfig, wearer: str | None) -> set[str]:
        cfg = cls.configure(config, wearer)
        assert isinstance(cfg, ZenohPostureConfig)
        keys = {cfg.posture_key}
        if cfg.wearer:
            keys |= {wearer_key(cfg.wearer, "alive"), *([wearer_key(cfg.wearer, "ranges")] if cfg.ranges else [])}
        return keys

    def wearers(self) -> set[str]:
        return self.wearers_seen.wearers()

    def __init__(self, config: ZenohPostureConfig, emit: Callable[[str], None]) -> None:
        super().__init__(config, emit)
        self.link = ZenohLink(config, config.name)
        self.key = config.posture_key
        wearer = config.wearer
        self.ranges_key = wearer_key(wearer, "ranges") if wearer and config.ranges else None
        self.alive_key: str | None = None  # the session's token, once connected (with a wearer)
        self.sent = 0
        self.ranges_sent = 0
        self.ranges_dropped = 0  # frames while the session was down
        self.wearers_seen = WearersSeen()
        self.hold: Hold | None = None  # the operator's override, published with every posture
        self._sealer = Sealer(None)
        self._t = -math.inf  # the last t sent: t never goes backwards within a session

    def message(self, action: str, posture: Posture | None) -> str:
        clock = self.clock.now if self.clock is not None else time.time
        t = posture.t if posture is not None else clock()  # before the first posture: the time now
        self._t = max(self._t, t)
        return encode_posture(self._t, None if action == UNSURE else action,
                              posture.confidence if posture is not None else None, self.config.wearer,
                              self.hold)

    def relay_hold(self, hold: Hold | None) -> None:
        """The operator's hover or land on this daemon (None: resume), in every posture message
        from now: the runner, woken by the same override, sends one at once."""
        self.hold = hold

    async def connect(self) -> None:
        self.wearers_seen.clear()
        self._t = -math.inf
        cfg = self.config
        try:
            secret = load_key(cfg.key_file) if cfg.key_file is not None else None
        except ValueError as e:
            raise ConnectionError(str(e)) from None
        self._sealer = Sealer(secret)  # a new session id, its sequence numbers from 1
        self.alive_key = self._sealer.token_key(cfg.wearer) if cfg.wearer else None
        await self.link.open([self.key, *([self.ranges_key] if self.ranges_key else [])],
                             tokens=[self.alive_key] if self.alive_key else [],
                             watch={ALIVE_ANY: self.wearers_seen.update})

    async def perform(self, action: str, posture: Posture | None, repeat: bool) -> None:
        text = self.message(action, posture)
        payload = text.encode()
        self.link.put(self.key, payload, self._sealer.seal(self.key, payload))
        self.sent += 1
        self.emit(text)

    def frame_listener(self, pairs: tuple[tuple[int, int], ...]) -> Callable[[Frame], None] | None:
        key = self.ranges_key
        if key is None:
            return None
        try:
            encoder = RangesEncoder(pairs)
        except ValueError as e:
            log.warning("zenoh_ranges_off", robot=self.name, error=str(e))
            return None
        link = self.link

        def publish(frame: Frame) -> None:
            payload = encoder.encode(frame.t, frame.values)
            try:
                link.put(key, payload, self._sealer.seal(key, payload))
            except ConnectionError:  # the runner finds the link down at its next send and reconnects
                self.ranges_dropped += 1
            else:
                self.ranges_sent += 1

        return publish

    async def close(self) -> None:
        await self.link.close()

    def status(self) -> dict[str, Any]:
        return {"key": self.key, "sent": self.sent, "ranges_sent": self.ranges_sent,
                "ranges_dropped": self.ranges_dropped, "peers": self.link.peers(),
                "subscribed": self.link.matching(self.key), "hold": self.hold,
                "authenticated": self.config.key_file is not None, **self.wearers_seen.status()}
