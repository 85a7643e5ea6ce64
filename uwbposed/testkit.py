"""Contract tests for plugins: subclass one in your plugin's tests and pytest runs its checks.

    from uwbposed.testkit import RobotContract

    class TestMyRobot(RobotContract):
        robot_class = MyRobot
        config = {"name": "r", "type": "my-robot", "host": "127.0.0.1"}

:class:`RobotContract` checks a backend against the plugin API (:mod:`uwbposed.robots.base`):
its config, actions and default mapping; that the core's runner sends its safe action once no
fresh posture came for ``stall_s`` and keeps it; that shutdown sends the safe action and closes;
that ``close`` never raises; and that a link that is not there fails ``connect`` with one of the
errors the runner retries. :class:`LineFormatContract` checks a line format
(:mod:`uwbposed.sources.base`): its good lines parse, hostile input is counted and skipped,
never raised, and ``parse``, ``parse_many`` and ``parse_block`` agree.

The checks are plain methods (each runs its own event loop where it needs one), so they need
nothing but pytest's discovery. A backend whose ``connect`` needs a peer overrides
:meth:`RobotContract.peer` to start one on loopback.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import re
from collections.abc import AsyncIterator, Sequence
from typing import Any, ClassVar

import numpy as np

from uwbposed.clock import VirtualClock, settle
from uwbposed.robots.base import ActionKind, Robot, RobotConfig
from uwbposed.robots.runner import PostureMailbox, RobotRunner
from uwbposed.sources.base import LineFormat, LineFormatConfig
from uwbposed.types import POSTURES, Line, LineBlock, Posture

__all__ = ["LineFormatContract", "RobotContract"]

REASON = re.compile(r"[a-z][a-z0-9_]*")
HOSTILE_LINES = (
    "", " ", "\x00\xff garbage ;;;", "nan", "inf", "-1", "1,2", "1;2", "2,3,nan", "2,3,inf", "2,3,-1e308",
    "2,2,1.0", "3;3;1.0;1.0;0;0", "99999999999999999999,2,1", "a,b,c", "é,ü,ß", "\\x00", "2,3," + "9" * 400,
    ",".join(["1"] * 300), "RESET 1 2", "-", "S", "\t\t", "2\t3\t1.5", "1e999;2;1;1;0;0",
)


class LineFormatContract:
    """The checks every line format passes. Set ``format_class``, ``good_lines`` (texts that are
    samples) and ``options`` (its Config's, if the good lines need any)."""

    format_class: ClassVar[type[LineFormat]]
    good_lines: ClassVar[Sequence[str]] = ()
    options: ClassVar[dict[str, Any]] = {}

    def make(self) -> LineFormat:
        return self.format_class(self.format_class.Config.model_validate(self.options))

    def test_config_is_strict(self) -> None:
        cfg = self.format_class.Config
        assert issubclass(cfg, LineFormatConfig), f"{cfg} is not a LineFormatConfig"
        try:
            cfg.model_validate({**self.options, "no_such_option_anywhere": 1})
        except ValueError:
            pass
        else:
            raise AssertionError(f"{cfg.__name__} takes an unknown option: a typo in a config would pass")

    def test_good_lines_are_samples(self) -> None:
        assert self.good_lines, "give good_lines: texts of your listener that are samples"
        fmt = self.make()
        for i, text in enumerate(self.good_lines):
            s = fmt.parse(float(i), text)
            assert s is not None, f"{text!r} was skipped as {dict(fmt.skipped)}"
            assert s.t == float(i) and s.a < s.b and math.isfinite(s.metres) and s.metres >= 0, s

    def test_hostile_input_is_counted_never_raised(self) -> None:
        fmt = self.make()
        for i, text in enumerate(HOSTILE_LINES):
            s = fmt.parse(float(i), text)  # raising here is the bug this check is for
            if s is not None:
                assert s.a < s.b and math.isfinite(s.metres) and s.metres >= 0, (text, s)
        assert fmt.lines == len(HOSTILE_LINES)
        assert fmt.samples + sum(fmt.skipped.values()) == fmt.lines, fmt.stats()
        bad = [r for r in fmt.skipped if not REASON.fullmatch(r)]
        assert not bad, f"skip reasons are short snake_case words, not {bad}"

    def test_parse_many_and_parse_block_agree_with_parse(self) -> None:
        texts = [*self.good_lines, *HOSTILE_LINES, *self.good_lines]
        lines = [Line(float(i), t) for i, t in enumerate(texts)]
        one, many, block = self.make(), self.make(), self.make()
        by_line = [s for ln in lines if (s := one.parse(ln.t, ln.text)) is not None]
        assert many.parse_many(lines) == by_line
        cols = block.parse_block(LineBlock(np.array([ln.t for ln in lines]), [ln.text for ln in lines]))
        assert cols.samples() == by_line
        assert one.stats() == many.stats() == block.stats()


class RobotContract:
    """The checks every robot backend passes. Set ``robot_class`` and ``config`` (a mapping, as
    in a config's ``robots:`` entry, with a peer on loopback or none needed)."""

    robot_class: ClassVar[type[Robot]]
    config: ClassVar[dict[str, Any]]

    def make_config(self, **changes: Any) -> RobotConfig:
        return self.robot_class.Config.model_validate({**self.config, **changes})

    @contextlib.asynccontextmanager
    async def peer(self) -> AsyncIterator[dict[str, Any]]:
        """What the robot talks to, running for the check's length; yields config changes that
        point the robot at it. Default: nothing to start."""
        yield {}

    def test_config_is_a_robot_config(self) -> None:
        cfg = self.robot_class.Config
        assert issubclass(cfg, RobotConfig), f"{cfg} is not a RobotConfig"
        for bad in ("", " a", "a/b", "a b"):
            try:
                self.make_config(name=bad)
            except ValueError:
                continue
            raise AssertionError(f"the robot name {bad!r} was taken")

    def test_actions_mapping_and_safe_action(self) -> None:
        cls = self.robot_class
        kinds = cls.actions(POSTURES)
        assert kinds.get(cls.SAFE_ACTION) is ActionKind.STREAM, "the safe action must be a streamed setpoint"
        assert cls.LAND_ACTION is None or cls.LAND_ACTION in kinds
        mapping = cls.validate_mapping(self.make_config(), POSTURES)
        assert set(mapping.values()) <= set(kinds)
        assert not ({cls.SAFE_ACTION} & set(cls.confirm_holds(self.make_config()))), "the safe action waits for nobody"

    def test_close_never_raises(self) -> None:
        async def check() -> None:
            robot = self.robot_class(self.make_config(), lambda _: None)
            await robot.close()  # never connected
            async with self.peer() as changes:
                robot = self.robot_class(self.make_config(**changes), lambda _: None)
                await robot.connect()
                await robot.close()
                await robot.close()  # twice

        asyncio.run(check())

    def test_every_action_goes_through_on_a_live_link(self) -> None:
        """Each action of the backend's (for the nine postures), once and repeated: none raises on
        a link that is up (RobotError is for a robot that answered no, not for the backend's own
        actions)."""
        async def check() -> None:
            async with self.peer() as changes:
                robot = self.robot_class(self.make_config(**changes), lambda _: None)
                robot.attach(VirtualClock(1000.0))
                await robot.connect()
                try:
                    for action in self.robot_class.actions(POSTURES):
                        if action in self.manoeuvres():
                            continue
                        posture = Posture(1000.0, action, action, 0.99)
                        await robot.perform(action, posture, False)
                        await robot.perform(action, posture, True)
                finally:
                    await robot.close()

        asyncio.run(check())

    def manoeuvres(self) -> set[str]:
        """Actions the live-link check leaves out (a manoeuvre the peer must answer, like a
        Tello's takeoff). Default: none."""
        return set()

    def test_stale_input_gets_the_safe_action_and_keeps_it(self) -> None:
        asyncio.run(self._fail_safe())

    async def _fail_safe(self) -> None:
        cls = self.robot_class
        mapping = cls.validate_mapping(self.make_config(), POSTURES)
        moving = next((p for p, a in mapping.items()
                       if a != cls.SAFE_ACTION and cls.actions(POSTURES)[a] is ActionKind.STREAM), None)
        assert moving is not None, "no posture maps to a streamed action other than the safe one"
        async with self.peer() as changes:
            cfg = self.make_config(**changes)
            clock = VirtualClock(1000.0)
            robot = cls(cfg, lambda _: None)
            actions = _spy(robot, clock)
            mailbox = PostureMailbox()
            runner = RobotRunner(robot, clock, mailbox)
            task = asyncio.create_task(runner.run())
            try:
                async with asyncio.timeout(30):
                    await runner.first_attempt.wait()
                assert runner.stats.connected, f"connect failed: {runner.stats.last_error}"
                t = 1000.0
                for _ in range(15):
                    t += 1 / 15
                    await clock.advance(t)
                    mailbox.put(Posture(t, moving, moving, 0.99), t)
                    await settle()
                last = t
                for _ in range(60):  # 2 s with no posture
                    t += 1 / 30
                    await clock.advance(t)
                    await settle()
            finally:
                mailbox.stop()
                async with asyncio.timeout(30):
                    await task
                await runner.shutdown(asyncio.get_running_loop().time() + 2.0)
            sent = [a for tt, a in actions if tt <= last]
            after = [(tt, a) for tt, a in actions if tt > last]
            assert mapping[moving] in sent, f"{moving} never sent {mapping[moving]}: {actions[:10]}"
            assert after, "nothing sent once the input went stale"
            stall = [a for tt, a in after if tt < last + cfg.stall_s - 1e-6]
            safe = [a for tt, a in after if tt >= last + cfg.stall_s + 1e-3]
            assert safe and set(safe) == {cls.SAFE_ACTION}, f"after stall_s: {safe[:10]}"
            assert set(stall) <= {mapping[moving], cls.SAFE_ACTION}
            # shutdown: the safe action (the config's shutdown_action if any) went out last
            want = cfg.shutdown_action or cls.SAFE_ACTION
            assert actions[-1][1] == want, actions[-3:]

    def test_a_missing_peer_fails_connect_with_a_retried_error(self) -> None:
        """Override ``absent`` with config changes that point at nothing (a closed loopback
        port); None: the backend needs no peer, and the check is skipped."""
        changes = self.absent()
        if changes is None:
            return

        async def check() -> None:
            robot = self.robot_class(self.make_config(**changes), lambda _: None)
            try:
                async with asyncio.timeout(10):
                    await robot.connect()
                    await robot.perform(self.robot_class.SAFE_ACTION, None, False)
            except (OSError, ConnectionError, TimeoutError):
                pass
            else:
                raise AssertionError("connect and a command to nothing went through")
            finally:
                await robot.close()

        asyncio.run(check())

    def absent(self) -> dict[str, Any] | None:
        return None


def _spy(robot: Robot, clock: VirtualClock) -> list[tuple[float, str]]:
    """Every action ``robot.perform`` is asked for, with the clock's time, in order."""
    seen: list[tuple[float, str]] = []
    perform = robot.perform

    async def spied(action: str, posture: Posture | None, repeat: bool) -> None:
        seen.append((clock.now(), action))
        await perform(action, posture, repeat)

    robot.perform = spied  # type: ignore[method-assign]
    return seen
