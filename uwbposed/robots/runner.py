"""The one runner that drives every robot, and its mailbox: the core, not the plugin API.

A :class:`RobotRunner` drives one :class:`~uwbposed.robots.base.Robot` from its
:class:`PostureMailbox`, on the daemon's clock, in a task of its own: the mapping, streaming at
``rate_hz`` (live, each re-send waits for the next frame tick, so the daemon wakes once per
frame: the same rate on average), the fail-safe on stale or unsure input, the operator override,
confirmation holds, timeouts, reconnects with backoff (:class:`uwbposed.backoff.Reconnect`) and
the safe state on shutdown.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import math
import types
from collections.abc import Callable, Coroutine, Generator, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import structlog

from uwbposed.backoff import Backoff, Reconnect
from uwbposed.clock import Clock, Wakeup
from uwbposed.robots.base import ActionKind, Robot, RobotConfig, RobotError, known_classes
from uwbposed.types import Posture

log = structlog.get_logger("uwbposed.robot")

SHUTDOWN_CONNECT_S = 0.5  # at shutdown, how long a lost robot gets to answer once more
STALL_MARGIN_S = 0.001  # a posture is stale once older than stall_s: wake just past it


async def bounded(coro: Coroutine[Any, Any, None], seconds: float,
                  waiting: Callable[[], contextlib.AbstractContextManager[None]] = contextlib.nullcontext) -> None:
    """``await coro`` within ``seconds`` (TimeoutError after), arming the timer only if ``coro``
    has to wait, and only then entering ``waiting()`` (a replay clock's ``working``: time stops
    while a command waits on the wire; a command that never waits is over before time can move).

    Most commands never wait (a UDP setpoint, a print): they finish at the first step, and no
    timer is made (``asyncio.timeout`` costs ~15 µs a command, a quarter of a flat-out replay's
    robot wake-up). A command that waits (a Tello ``takeoff`` awaiting its ``ok``) goes on under
    ``asyncio.timeout`` from where it stopped.
    """
    if not isinstance(coro, types.CoroutineType):  # a plugin's awaitable of another kind
        with waiting():
            async with asyncio.timeout(seconds):
                await coro
        return
    try:
        waiting_on = coro.send(None)
    except StopIteration:
        return
    with waiting():
        async with asyncio.timeout(seconds):
            await _Resumed(coro, waiting_on)


class _Resumed:
    """Awaiting it goes on with a coroutine already started, which waits on ``waiting_on``:
    what that coroutine yields goes to the task, what the task sends or throws (its wake-up,
    a cancellation) goes back into it; ``yield from`` for a coroutine stepped by hand."""

    def __init__(self, coro: Coroutine[Any, Any, None], waiting_on: Any) -> None:
        self._coro = coro
        self._waiting_on = waiting_on

    def __await__(self) -> Generator[Any, Any, None]:
        coro, value = self._coro, self._waiting_on
        while True:
            try:
                sent = yield value
            except GeneratorExit:
                coro.close()
                raise
            except BaseException as e:  # noqa: BLE001 - every throw (CancelledError above all) goes on in
                try:
                    value = coro.throw(e)
                except StopIteration:
                    return
            else:
                try:
                    value = coro.send(sent)
                except StopIteration:
                    return


_STREAM = ActionKind.STREAM


def manoeuvre_classes(robots: Iterable[tuple[type[Robot], RobotConfig]], classes: Sequence[str],
                      relayed: Iterable[str]) -> set[str]:
    """The classes that are costly to get wrong: those a robot maps to a ``ONCE`` action (a
    manoeuvre: takeoff, land, flip, dock), and ``relayed`` ones a posture relay passes on (the
    robots at the other end decide; RELAYS_POSTURES)."""
    out: set[str] = set()
    relay = set(relayed)
    for cls, cfg in robots:
        kinds = cls.actions(known_classes(cfg, classes))
        for posture, action in cls.validate_mapping(cfg, classes).items():
            if kinds[action] is ActionKind.ONCE or (cls.RELAYS_POSTURES and posture in relay):
                out.add(posture)
    return out


class PostureMailbox:
    """The latest posture, a latest-value slot: a slow robot never queues stale postures."""

    def __init__(self) -> None:
        self.posture: Posture | None = None
        self.received = float("-inf")  # clock time of the last frame's posture
        self.since = float("-inf")  # clock time the posture's state last changed (to unsure too)
        self.override: str | None = None  # "hover" | "land" from the operator, until "resume"
        self.changed = Wakeup()
        self.stopping = False

    def put(self, posture: Posture, now: float) -> None:
        old = self.posture
        self.posture, self.received = posture, now
        if old is None or old.state != posture.state:
            self.since = now
            self.changed.set()

    def set_override(self, override: str | None) -> None:
        self.override = override
        self.changed.set()

    def expire(self) -> None:
        """The input is gone (a remote wearer lost): the posture in hand is stale from now, and
        the runner goes to the safe state at once rather than stall_s after it arrived."""
        self.received = float("-inf")
        self.changed.set()

    def stop(self) -> None:
        self.stopping = True
        self.changed.set()


@dataclass
class RunnerStats:
    commands: int = 0
    errors: int = 0
    connect_failures: int = 0  # every connect that failed, the first included
    reconnects: int = 0
    connected: bool = False
    last_action: str | None = None
    last_error: str | None = None
    fail_safe: bool = False
    extra: dict[str, Any] = field(default_factory=dict)


class RobotRunner:
    """Drives one robot from its mailbox, on the given clock. One task per robot."""

    def __init__(self, robot: Robot, clock: Clock, mailbox: PostureMailbox,
                 classes: Sequence[str] | None = None) -> None:
        """``classes``: the model's (None: no model here, see Robot.validate_mapping)."""
        self.robot = robot
        self.clock = clock
        robot.attach(clock)
        self.mailbox = mailbox
        self.config = robot.config
        cls = type(robot)
        self.mapping = cls.validate_mapping(robot.config, classes)
        self._kinds = cls.actions(known_classes(robot.config, classes))
        self._confirm = cls.confirm_holds(robot.config)
        # A confirmation hold counts from the later of the state's start and the end of the last
        # fail-safe, unsure spell or override: never across one of them.
        self._confirm_from = float("-inf")
        self._confirm_due = math.inf  # when the action being confirmed is due
        self._safe = cls.SAFE_ACTION
        self._working = clock.working  # what a command that waits is under (bounded)
        self.stats = RunnerStats()
        self._reconnect = Reconnect(log, "robot", Backoff(self.config.reconnect_min_s, self.config.reconnect_max_s),
                                    fields={"robot": robot.name},
                                    names={"lost": "robot_connect_failed", "retry": "robot_connect_failed",
                                           "still_lost": "robot_still_unreachable", "back": None})
        self._period = 1.0 / self.config.rate_hz
        self._action: str | None = None  # the action last entered
        self._stall_since: float | None = None
        self._unsure_since: float | None = None
        # Whether the robot moved since the last stall action: a robot that never took off
        # (or already landed in this stall) is not sent the stall action (say, land) again.
        self._moved = False
        self._log = log.bind(robot=robot.name)
        # Set once the first connect has succeeded or failed: a replay starts after it, so the
        # first seconds of a flat-out replay do not pass while a robot's link is still opening.
        self.first_attempt = asyncio.Event()
        # Live, the daemon wakes at every frame tick (the paced serial read). Re-sends of a
        # streamed setpoint are put on those ticks too, the first tick at or after when each is
        # due: the same rate on average (10 Hz as 67/133 ms steps on a 15 Hz grid), and no
        # wake-up of its own. None: re-send exactly at rate_hz (replay, tests).
        self.grid_hz: float | None = None

    def desired(self, now: float) -> str:
        """The action the robot should be doing now."""
        mb = self.mailbox
        posture = mb.posture
        # The common case first (and what the rest gives for it): no override, a fresh, sure
        # posture, not in fail-safe.
        if (mb.override is None and posture is not None and posture.state is not None
                and self._stall_since is None and now - mb.received <= self.config.stall_s):
            self._unsure_since = None
            action = self.mapping.get(posture.state, self._safe)
            return action if action not in self._confirm else self._confirmed(action, now)
        self._confirm_from = now
        return self._desired(now)

    def _confirmed(self, action: str, now: float) -> str:
        """``action`` once its posture has been held for its confirmation hold, else the safe
        action (and the time it is due, for the runner to wake)."""
        due = max(self.mailbox.since, self._confirm_from) + self._confirm[action]
        if now >= due - 1e-9:
            self._confirm_due = math.inf
            return action
        self._confirm_due = due
        return self._safe

    def _desired(self, now: float) -> str:
        """desired(), every case but a confirmation hold (tested against it on the common one)."""
        robot = type(self.robot)
        mb = self.mailbox
        self._confirm_due = math.inf
        if mb.override == "land" and robot.LAND_ACTION:
            return robot.LAND_ACTION
        if mb.override is not None:
            return robot.SAFE_ACTION
        fresh = mb.posture is not None and now - mb.received <= self.config.stall_s
        # Unsure (frames arrive but no posture wins) is held still at once; when it lasts, it
        # is treated as a stall, so the per-robot stall_action (land after N s) covers it too.
        unsure = fresh and mb.posture is not None and mb.posture.state is None
        if not unsure:
            self._unsure_since = None
        elif self._unsure_since is None:
            self._unsure_since = now
        unsure_too_long = self._unsure_since is not None and now - self._unsure_since >= self.config.unsure_s
        # Once in fail-safe, only a fresh *confident* posture ends it: unsure frames do not.
        if not fresh or unsure_too_long or (unsure and self._stall_since is not None):
            if self._stall_since is None:
                self._stall_since = now
                self.stats.fail_safe = True
                if mb.posture is not None:  # before the first posture, holding still is normal
                    reason = "no fresh posture" if not fresh else "posture unsure"
                    self._log.warning("fail_safe", reason=reason, stall_s=self.config.stall_s,
                                      unsure_s=self.config.unsure_s)
            if (self.config.stall_action and self._moved
                    and now - self._stall_since >= self.config.stall_action_after_s):
                return self.config.stall_action
            return robot.SAFE_ACTION
        if self._stall_since is not None:
            self._stall_since = None
            self.stats.fail_safe = False
            self._log.info("fail_safe_cleared")
        assert mb.posture is not None
        state = mb.posture.state
        if state is None:
            return robot.SAFE_ACTION
        # A fresh, sure posture again, after the spell: a confirmation hold starts now.
        action = self.mapping.get(state, robot.SAFE_ACTION)
        return action if action not in self._confirm else self._confirmed(action, now)

    async def run(self) -> None:
        clock, mb, stats, kinds = self.clock, self.mailbox, self.stats, self._kinds
        next_tick = clock.now()
        while not mb.stopping:
            if not stats.connected and not await self._connect():
                continue
            now = clock.now()
            action = self.desired(now)
            kind = kinds[action]
            if action != self._action:
                landing = action == type(self.robot).LAND_ACTION or (
                    action == self.config.stall_action and kind is ActionKind.ONCE
                )
                if not landing and action != type(self.robot).SAFE_ACTION:
                    self._moved = True  # before sending: a failed move may still have moved it
                if await self._perform(action, repeat=False) and landing:
                    # Landed (posture, operator or stall): a stall need not land it again. Only
                    # once the land went through: a land that failed is tried again.
                    self._moved = False
                next_tick = self.clock.now() + self._period
            elif now >= (next_tick if self.grid_hz is None else self._on_grid(next_tick)):
                # ONCE actions are not re-sent: stream the safe setpoint after them instead.
                await self._perform(action if kind is _STREAM else self._safe, repeat=True)
                next_tick = max(next_tick + self._period, clock.now())
            mb.changed.clear()
            wake = next_tick if self.grid_hz is None else self._on_grid(next_tick)
            await clock.wait_event(mb.changed, min(wake, self._stall_deadline(), self._confirm_due))

    def _on_grid(self, t: float) -> float:
        """The first frame tick at or after ``t`` (see grid_hz); ``t`` itself without a grid, or
        for a stream faster than the frames (one send per tick would cap its rate)."""
        if self.grid_hz is None or self.config.rate_hz > self.grid_hz:
            return t
        # The tolerance (in ticks) is above the float error of t * 15 at unix times (~4e-6): a
        # due time on a tick stays on it.
        return math.ceil(t * self.grid_hz - 1e-4) / self.grid_hz

    def _stall_deadline(self) -> float:
        """When the posture in hand goes stale: the runner wakes then, so the safe action goes
        out at stall_s after the last frame, not at the next streaming tick after it."""
        mb = self.mailbox
        # Under an operator override the robot is held whatever the posture, and desired() does
        # not look at staleness (no stall is entered): once passed, this deadline would spin the
        # loop. The override's end wakes the runner (set_override), which looks again.
        if self._stall_since is not None or mb.posture is None or mb.override is not None:
            return math.inf
        return mb.received + self.config.stall_s + STALL_MARGIN_S

    async def _perform(self, action: str, repeat: bool) -> bool:
        """Send one action; True if it went through. Never raises (but CancelledError)."""
        if not repeat:
            self._action = action
            self.stats.last_action = action
            # At the loop's next turn: the command goes on the wire first.
            asyncio.get_running_loop().call_soon(functools.partial(self._log.info, "robot_action", action=action))
        try:
            await bounded(self.robot.perform(action, self.mailbox.posture, repeat), self.config.command_timeout_s,
                          self._working)
        except RobotError as e:
            self.stats.errors += 1
            self.stats.last_error = str(e)
            self._log.warning("robot_refused", action=action, error=str(e))
            return False
        except (OSError, TimeoutError, ConnectionError) as e:
            self._lost(action, self._describe(e, action, self.config.command_timeout_s))
            self._log.warning("robot_lost", action=action, error=self.stats.last_error)
            await self._close()
            return False
        except Exception as e:  # noqa: BLE001 - a backend bug must not end the runner: it keeps the fail-safe
            self._lost(action, self._describe(e, action, self.config.command_timeout_s))
            self._log.exception("robot_error", action=action, error=self.stats.last_error)
            await self._close()
            return False
        return True

    def _lost(self, action: str, error: str) -> None:
        self.stats.errors += 1
        self.stats.last_error = error
        self.stats.connected = False
        # Once the link is back, re-enter a setpoint or a land (harmless if already landed:
        # the robot refuses it); never re-send another ONCE action (takeoff) blindly.
        if self._kinds[action] is ActionKind.STREAM or action == type(self.robot).LAND_ACTION:
            self._action = None

    async def _close(self) -> None:
        try:
            await self.robot.close()
        except Exception as e:  # noqa: BLE001 - close() must not raise; a plugin that does is logged
            self._log.warning("robot_close_failed", error=f"{type(e).__name__}: {e}")

    async def _connect(self) -> bool:
        try:
            with self.clock.working():
                async with asyncio.timeout(self.config.command_timeout_s):
                    await self.robot.connect()
        except Exception as e:  # noqa: BLE001 - whatever a backend raises, it is retried with backoff
            msg = self._describe(e, "connect", self.config.command_timeout_s)
            # Anything but a link that is not there is a backend's bug: logged with its traceback.
            delay = self._reconnect.failed(msg, exc_info=not isinstance(e, (OSError, TimeoutError, ConnectionError)))
            self.stats.connect_failures += 1
            self.stats.last_error = msg
            await self._close()
            self.first_attempt.set()
            await self._sleep_or_stop(delay)
            return False
        if self._reconnect.succeeded():
            self.stats.reconnects += 1
        self.stats.connected = True
        self._log.info("robot_connected")
        self.first_attempt.set()
        return True

    async def _sleep_or_stop(self, delay: float) -> None:
        # Reconnect delays are wall time: the robot is a real device even during a replay.
        end = asyncio.get_running_loop().time() + delay
        while not self.mailbox.stopping:
            left = end - asyncio.get_running_loop().time()
            if left <= 0:
                return
            self.mailbox.changed.clear()
            await self.mailbox.changed.wait(left)

    def _describe(self, e: BaseException, what: str, seconds: float) -> str:
        """An error as one line of text; an ``asyncio.timeout``'s own TimeoutError has none, so
        it is named: the robot, what it was doing, and the bound it ran past."""
        if isinstance(e, TimeoutError) and not str(e):
            return f"TimeoutError: {self.robot.name}: {what} took longer than {seconds:.3g} s"
        return f"{type(e).__name__}: {e}"

    async def shutdown(self, deadline: float) -> None:
        """Send the safe (or configured shutdown) action once, then close, all before
        ``deadline`` (the loop's time: the daemon's one shutdown budget, shared by every robot).
        Never raises."""
        loop = asyncio.get_running_loop()
        land = type(self.robot).LAND_ACTION
        action = self.config.shutdown_action or type(self.robot).SAFE_ACTION
        if self.mailbox.override == "land" and land:
            action = land
        step, bound = "connect", 0.0
        try:
            if not self.stats.connected:
                # "Not connected" may only mean an answer was missed: the robot may still hear
                # us, so try once more within the shutdown budget.
                bound = max(0.0, min(self.config.command_timeout_s, SHUTDOWN_CONNECT_S, deadline - loop.time()))
                async with asyncio.timeout(bound):
                    await self.robot.connect()
                self.stats.connected = True
            step, bound = action, max(0.0, min(self.config.command_timeout_s, deadline - loop.time()))
            async with asyncio.timeout(bound):
                await self.robot.perform(action, self.mailbox.posture, False)
            self._log.info("robot_shutdown_action", action=action)
        except Exception as e:  # noqa: BLE001 - shutdown goes on to the next robot whatever happens
            self._log.warning("robot_shutdown_failed", action=action, error=self._describe(e, step, bound))
        bound = max(0.0, deadline - loop.time())
        try:
            async with asyncio.timeout(bound):
                await self._close()
        except TimeoutError as e:
            self._log.warning("robot_close_late", error=self._describe(e, "close", bound))
