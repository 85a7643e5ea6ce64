"""The daemon: one pipeline (:mod:`uwbposed.pipeline`) and one supervisor, live (``run``) or
from a recording (``replay``: :mod:`uwbposed.replay`).

    lines -> RangeSample -> Frame -> Prediction -> Posture -> one mailbox per robot -> runner

The pipeline is synchronous and runs on the samples' time; each robot's runner is its own task
that reads the latest posture from its mailbox, so a slow or dead robot never delays the
classifier or another robot. A Zenoh source (another daemon's wearer) brings range samples in
place of lines, or postures straight to the mailboxes.
"""

from __future__ import annotations

import asyncio
import time
from collections import Counter
from collections.abc import AsyncIterator, Callable, Coroutine, Sequence
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import structlog

from uwbposed import __version__
from uwbposed.bus import listed
from uwbposed.clock import Clock, VirtualClock, WallClock, settle
from uwbposed.config import Config, ConfigError, line_format_option
from uwbposed.model import PostureModel, check_nodes, resolve_wearer
from uwbposed.override import OverrideLimiter
from uwbposed.pipeline import JsonlSink, Pipeline
from uwbposed.posture import Debouncer
from uwbposed.replay import first_time, replay_blocks, replay_lines
from uwbposed.robots.base import Robot, RobotConfig, known_classes
from uwbposed.robots.runner import PostureMailbox, RobotRunner, manoeuvre_classes
from uwbposed.robots.zenoh_posture import ZenohPostureRobot
from uwbposed.signals import exit_now, on_stop_signals
from uwbposed.sources.zenoh import HoldChanged, Lost, ZenohSource
from uwbposed.stance import ARM_S, HOW_TO_ARM
from uwbposed.types import POSTURES, Line, Posture

if TYPE_CHECKING:  # imported when live only: a replay never loads the serial stack
    from uwbposed.sources.serial import SourceState

log = structlog.get_logger("uwbposed.service")

# The whole shutdown, from the stop to the last cleanup: the runners finishing, every robot's
# safe state and close, the other tasks' cleanups (port, control socket, web server). One deadline
# that all of them share, so the exit (the interpreter's own teardown after it) stays within
# systemd's and the daemon's promised 2 s of the signal however the robots fail.
SHUTDOWN_BUDGET_S = 1.6
RUNNER_STOP_S = 0.3  # a runner finishing the command it is in, before the shutdown action
REPLAY_TAIL_S = 1.0  # after the last line, let robots see the stall and go safe
REPLAY_CONNECT_WAIT_S = 5.0  # a replay waits this long at most for every robot's first connect
ARM_WAIT_S = 3.0  # ctl arm: past its seconds, how long to wait for the frames to come
LIVE_FINAL_PAST_STAMP_S = 2e-5  # past a live chunk's last stamp (> the paced read's 1e-5 s lead)


Component = Callable[["Service"], Coroutine[Any, Any, None]]
"""A long-running part started with the service (notify, control socket, web UI): it runs until
cancelled at shutdown, after the robots were sent their safe state."""


class Service:
    """Builds the pipeline and robots from a Config and runs them under one supervisor."""

    def __init__(self, config: Config, *, replay: Path | None = None, speed: float | None = None,
                 jsonl: IO[str] | None = None, model: PostureModel | None = None,
                 use_model: bool = True) -> None:
        self.config = config
        root = config.root
        if replay is None and root.source.replay is not None:
            replay = root.source.replay.file
            speed = root.source.replay.speed if speed is None else speed
        self.replay = replay
        self.speed = speed or 0.0
        self.clock: Clock = VirtualClock(first_time(replay)) if replay is not None else WallClock()
        self.jsonl = JsonlSink(jsonl, lambda: self.stop_event.set()) if jsonl is not None else None
        remote = root.source.zenoh if replay is None else None  # `replay LOG --config` replays LOG
        # A remote wearer's postures need no model here; their ranges are classified by ours.
        self.remote = ZenohSource(remote, self.clock) if remote is not None else None
        if model is None and use_model and (remote is None or remote.take == "ranges"):
            model = PostureModel.load(root.model)
        self.model = model
        if model is not None and root.nodes is not None:
            check_nodes(model.info, root.nodes)  # refuse a model the worn radios cannot feed
        nodes = model.info.nodes if model else tuple(root.nodes or (2, 3, 4, 5, 6))
        src = root.source.serial or root.source.replay
        # A Zenoh source brings no lines: the default format stands in, its counters left at 0.
        fmt = src.line_format() if src is not None else line_format_option(None)
        self.pipeline = Pipeline(fmt, model, nodes, root.frames.rate_hz, root.frames.stale_s,
                                 Debouncer(root.posture, model.info.min_confidence if model else None), self.clock,
                                 auto_arm=root.arming == "auto")
        # config wearer:, else the name a per-wearer model was enrolled for (uwbposed enroll)
        self.pipeline.wearer, mismatch = resolve_wearer(root.wearer, model.info if model else None)
        if mismatch:
            log.warning("wearer_mismatch", detail=mismatch)
        if self.jsonl is not None:
            sink, pairs = self.jsonl, self.pipeline.assembler.pairs
            self.pipeline.listeners.append(
                lambda f, p, s: sink.frame(f, pairs, p, s, self.model is not None))
        self.runners: list[RobotRunner] = []
        self.failed_robots: dict[str, str] = {}
        self.commands: Counter[str] = Counter()
        # Called for every command a robot puts on the wire: (clock time, robot name, command).
        self.command_listeners: list[Callable[[float, str, str], None]] = []
        if model is not None:
            self._check_classes(model)
        for cls, rcfg in config.robots:
            self._add_robot(cls, rcfg)
        if config.robots and model is not None and "long_hold" not in root.posture.model_fields_set:
            # The long hold follows what a class does: the classes a robot maps to a manoeuvre.
            self.pipeline.debouncer.long_hold = frozenset(self.long_hold_classes())
        self.stop_event = asyncio.Event()  # a stop was asked for (signal, UI, tests)
        self.stopping = asyncio.Event()  # the shutdown has begun, for whatever reason
        self.started = time.monotonic()
        self.components: list[Component] = []
        self.override_state: str | None = None  # the operator's hover/land, until resume
        self.remote_hold: str | None = None  # the followed wearer's operator's, as their daemon says
        self.overrides = OverrideLimiter(self._set_override)  # coalesced, rate-limited requests
        self.control_socket: Path | None = None  # set by the control component once listening
        self.ui_url: str | None = None  # the live view's URL with its token, set by the ui component (ctl ui-url)
        self._source_task: asyncio.Task[None] | None = None
        # The live source's state (its fault, the gate's counters); None in a replay.
        self.source_state: SourceState | None = None
        if replay is None and root.source.serial is not None:
            from uwbposed.sources.serial import SourceState

            self.source_state = SourceState(root.source.serial.port)
        self._runner_tasks: list[asyncio.Task[None]] = []
        self._rate_mark = (time.monotonic(), 0)
        self._frame_rate = 0.0

    def _check_classes(self, model: PostureModel) -> None:
        """ConfigError naming every field that names a class the model lacks (a robot's mapping,
        posture.long_hold)."""
        classes, name = model.info.classes, model.info.path.name
        errors = []
        for i, (cls, rcfg) in enumerate(self.config.robots):
            try:
                cls.validate_mapping(rcfg, classes)
            except ValueError as e:
                errors.append(f"robots.{i}.mapping: {e}; model {name}")
        posture = self.config.root.posture
        if "long_hold" in posture.model_fields_set and (missing := [c for c in posture.long_hold if c not in classes]):
            errors.append(f"posture.long_hold: names posture(s) {', '.join(missing)} the model {name} cannot "
                          f"recognise (it knows {', '.join(classes)})")
        if errors:
            raise ConfigError(errors)

    def vocabulary(self) -> tuple[str, ...]:
        """The posture classes here: the model's; following a remote wearer's postures (no model
        here), the classes the robots' mappings name."""
        if self.model is not None:
            return self.model.info.classes
        return tuple(dict.fromkeys(c for _, rcfg in self.config.robots for c in known_classes(rcfg, None)))

    def long_hold_classes(self) -> set[str]:
        """The classes that need the debouncer's long hold (config ``posture.long_hold`` unset):
        those a robot maps to a manoeuvre (a ONCE action), and for a posture relay (the
        ``zenoh`` robot), the default long_hold ones it passes on."""
        classes = self.vocabulary()
        relayed = [c for c in self.config.root.posture.long_hold if c in classes]
        return manoeuvre_classes(self.config.robots, classes, relayed)

    def unmapped_classes(self) -> list[str]:
        """The model's classes that no robot maps to an action: they hold every robot still. Not
        those of the nine (POSTURES) that backends with default mappings all leave out (a
        TurtleBot's takeoff): they chose what of the nine they act on."""
        if self.model is None or not self.config.robots:
            return []
        classes = self.model.info.classes
        mapped = {c for cls, rcfg in self.config.robots for c in cls.validate_mapping(rcfg, classes)}
        chose = any(cls.DEFAULT_MAPPING for cls, _ in self.config.robots)
        return [c for c in classes if c not in mapped and not (chose and c in POSTURES)]

    def _add_robot(self, cls: type[Robot], rcfg: RobotConfig) -> None:
        name = rcfg.name

        def emit(command: str, name: str = name) -> None:
            self.commands[name] += 1
            now = self.clock.now()
            if self.jsonl is not None:
                self.jsonl.command(now, name, command)
            for listener in self.command_listeners:
                listener(now, name, command)

        try:
            robot = cls(cls.configure(rcfg, self.pipeline.wearer), emit)
        except Exception as e:  # noqa: BLE001 - one bad plugin is reported, the rest run
            self.failed_robots[name] = f"{type(e).__name__}: {e}"
            log.error("robot_failed_to_start", robot=name, error=self.failed_robots[name])
            return
        mb = PostureMailbox()
        self.pipeline.mailboxes.append(mb)
        runner = RobotRunner(robot, self.clock, mb, self.model.info.classes if self.model is not None else None)
        if self.replay is None and self.remote is None:
            runner.grid_hz = self.config.root.frames.rate_hz  # re-sends ride the paced read's wakes
        self.runners.append(runner)
        try:
            on_frame = robot.frame_listener(self.pipeline.assembler.pairs)
        except Exception as e:  # noqa: BLE001 - a plugin's bug costs its frames, not the robot
            log.error("robot_frame_listener_failed", robot=name, error=f"{type(e).__name__}: {e}")
        else:
            if on_frame is not None:
                self.pipeline.listeners.append(lambda frame, _pred, _posture: on_frame(frame))

    def replay_refusal(self) -> str | None:
        """Why this replay must not run, or None: faster than real time (flat out, or a speed
        above 1), it would send a robot that takes commands only at their real rate (REAL_RATE:
        the network backends) its stream of commands in bursts. The console and test doubles
        may replay at any speed."""
        if self.replay is None or 0 < self.speed <= 1:
            return None
        real = [f"{r.robot.name!r} ({r.config.type})" for r in self.runners if type(r.robot).REAL_RATE]
        if not real:
            return None
        how = "flat out (speed 0)" if self.speed <= 0 else f"at {self.speed:g}x real time"
        which = f"robot {real[0]}" if len(real) == 1 else f"robots {', '.join(real)}"
        return (f"a replay {how} would send {which} its commands in bursts; replay at --speed 1 (real time) "
                "to drive a real robot, or replay without it")

    # -- operator override ------------------------------------------------------------------
    def override(self, command: str, via: str = "") -> None:
        """``hover`` or ``land`` hold every robot until ``resume`` (uwbposed/override.py: a
        repeat changes nothing, a weaker hold or a resume is rate-limited)."""
        self.overrides.request(command, via)

    def _set_override(self, value: str | None) -> None:
        self.override_state = value
        for r in self.runners:  # a wearer's daemon tells its followers (before the runner sends)
            if isinstance(r.robot, ZenohPostureRobot):
                r.robot.relay_hold("land" if value == "land" else "hover" if value else None)
        self._hold_robots()

    def _hold_robots(self) -> None:
        """Every robot held by the operator's override here, or the followed wearer's (land wins)."""
        holds = (self.override_state, self.remote_hold)
        value = "land" if "land" in holds else "hover" if "hover" in holds else None
        for r in self.runners:
            r.mailbox.set_override(value)

    async def arm(self) -> dict[str, Any]:
        """The operator: the wearer stands in standby now. The next ARM_S seconds take the stance
        anchor and the calibration, and arm the wearer; the reply says which, or why not."""
        stream = self.pipeline.stream
        if stream is None or stream.arming is None:
            return {"ok": False, "error": "this model has no arming (no standby class with a stance anchor): "
                                          "nothing gates the robots, there is nothing to arm"}
        fut: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        self.pipeline.arm_waiters.append(fut)
        stream.arm()
        log.warning("arm_requested", seconds=ARM_S, wearer=self.pipeline.wearer,
                    detail=f"the wearer stands still in standby for the next {ARM_S:g} s")
        try:
            return await asyncio.wait_for(asyncio.shield(fut), ARM_S + ARM_WAIT_S)
        except TimeoutError:
            return {"ok": False, "error": f"not armed: no frames came in {ARM_S + ARM_WAIT_S:g} s; is the listener "
                                          "connected and are the nodes ranging? (`uwbposed ctl status`)"}

    def disarm(self) -> dict[str, Any]:
        """The operator takes the arming back: the robots go to their safe state."""
        stream = self.pipeline.stream
        t = self.pipeline.last_frame_t or 0.0
        if stream is None or not stream.disarm(t, "the operator disarmed"):
            return {"ok": False, "error": "this model has no arming (no standby class with a stance anchor): "
                                          "nothing gates the robots"}
        if stream.arming is not None and stream.arming.events:
            self.pipeline.arming_events(stream.arming.events)
            stream.arming.events.clear()
        log.warning("disarm", wearer=self.pipeline.wearer)
        return {"ok": True, "armed": False}

    def waiting(self) -> str | None:
        """Why every robot holds its safe state now, in words an operator acts on; None: the
        robots follow the wearer."""
        if self.override_state is not None:
            return f"held by the operator ({self.override_state}): `uwbposed ctl resume` lets them go"
        if self.pipeline.hung is not None:
            return "the model ran past its deadline and is not run again: restart the daemon (another model?)"
        stream = self.pipeline.stream
        arming = stream.arming if stream is not None else None
        if arming is None or arming.armed:
            return None
        if self.source_state is not None and not self.source_state.status().get("connected", True):
            return f"no listener: waiting for {self.source_state.status().get('port')}"
        if stream is not None and stream.body is not None and not stream.body.on_body:
            return "the nodes are not on a body: put them on, then arm the wearer"
        if arming.pending:
            return f"arming: the wearer stands still in standby for {ARM_S:g} s"
        refused = f" (last arming refused: {arming.refusal})" if arming.refusal else ""
        how = HOW_TO_ARM if arming.auto else "arm by hand while the wearer stands in standby (`uwbposed ctl arm`)"
        return f"the wearer is not armed: {how}{refused}"

    def frame_rate(self) -> float:
        """Complete frames per second of wall time, over the last second or more."""
        now, frames = time.monotonic(), self.pipeline.assembler.stats.frames
        t0, f0 = self._rate_mark
        if now - t0 >= 1.0:
            self._frame_rate = (frames - f0) / (now - t0)
            self._rate_mark = (now, frames)
        return self._frame_rate

    def health(self) -> str | None:
        """None when healthy, else why not (the systemd watchdog stops being fed).

        A lost serial port is not unhealthy: the source is retrying by itself and a restart
        would not bring the radio back. A task that died is: only a restart recovers it."""
        src = self._source_task
        if src is not None and src.done() and not self.stopping.is_set():
            return "the source task ended"
        dead = [t.get_name() for t in self._runner_tasks if t.done()]
        if dead and not self.stopping.is_set():
            return "robot task(s) ended: " + ", ".join(dead)
        if self.pipeline.hung is not None:
            return f"the model hung: {self.pipeline.hung}"
        return None

    def model_status(self) -> dict[str, Any] | None:
        """The loaded model, as the daemon logs it at start and reports it in its status."""
        if self.model is None:
            return None
        info = self.model.info
        return {"path": str(info.path), "sha256": info.sha256, "classes": list(info.classes)}

    def status(self) -> dict[str, Any]:
        p = self.pipeline
        waiting = self.waiting()
        robots = {
            r.robot.name: {
                "connected": r.stats.connected, "action": r.stats.last_action, "errors": r.stats.errors,
                "fail_safe": r.stats.fail_safe, "last_error": r.stats.last_error,
                "waiting": _robot_waiting(r, waiting), **r.robot.status(),
            }
            for r in self.runners
        }
        # Every wearer whose liveliness token a Zenoh session of this daemon sees (capped).
        seen = {w for r in self.runners for w in r.robot.wearers()}
        unlisted = sum(r.get("wearers_unlisted", 0) for r in robots.values())
        if self.remote is not None:
            seen |= self.remote.wearers_seen.wearers()
            unlisted += self.remote.wearers_seen.untracked
        return {
            "version": __version__,
            "model": self.model_status(),
            "wearer": p.wearer,
            "posture": p.posture.state if p.posture else None,
            "override": self.override_state,
            "uptime_s": round(time.monotonic() - self.started, 1),
            "frames_per_s": round(self.frame_rate(), 2),
            "label": p.posture.label if p.posture else None,
            "confidence": p.posture.confidence if p.posture else None,
            "stance": p.stream.stance() if p.stream is not None else None,
            "arming": p.stream.arming_state() if p.stream is not None else None,
            "waiting": waiting,
            "body": p.stream.body_state() if p.stream is not None else None,
            "lines": p.fmt.lines,
            "samples": p.fmt.samples,
            "skipped": dict(p.fmt.skipped),
            "frames": p.assembler.stats.frames,
            "incomplete_frames": p.assembler.stats.incomplete,
            "commands": dict(self.commands),
            "robots": robots,
            "failed_robots": dict(self.failed_robots),
            "remote": self.remote.status() if self.remote is not None else None,
            **listed(seen, unlisted),
        } | ({"source": self.source_state.status()} if self.source_state is not None else {})

    # -- the supervisor -------------------------------------------------------------------
    async def run(self) -> int:
        loop = asyncio.get_running_loop()

        def on_signal() -> None:
            log.info("stopping")
            self.stop_event.set()

        def on_second() -> None:
            # Exit at once: not even the safe-state sends get to finish (Home Assistant does the
            # same). os._exit, because SystemExit would wait on the tasks' cleanups; from the
            # signal handler itself, because the loop may be what is stuck.
            exit_now("second_signal_exit")

        log.info("starting", version=__version__, model=self.model_status(), wearer=self.pipeline.wearer,
                 robots=[r.robot.name for r in self.runners], replay=str(self.replay) if self.replay else None)
        if unmapped := self.unmapped_classes():
            log.warning("unmapped_classes", classes=unmapped, detail="no robot maps them: they hold every robot still")
        if self.waiting() is not None and self.replay is None:
            log.info("not_armed", detail="the robots hold their safe state until the wearer is armed: " + (
                HOW_TO_ARM if self.config.root.arming == "auto" else "`uwbposed ctl arm` while the wearer stands "
                "in standby"))
        with on_stop_signals(on_signal, loop, on_second):
            return await self._supervise()

    async def _supervise(self) -> int:
        runner_tasks = [asyncio.create_task(r.run(), name=f"robot:{r.robot.name}") for r in self.runners]
        stopper = asyncio.create_task(self.stop_event.wait(), name="stop")
        stats = asyncio.create_task(self._stats_loop(), name="stats")
        parts = [asyncio.create_task(c(self), name=getattr(c, "__name__", "component")) for c in self.components]
        for t in (*runner_tasks, *parts):
            t.add_done_callback(_report_task_death)
        others: list[asyncio.Task[Any]] = [stopper, stats, *parts]
        try:
            if self.replay is not None and self.runners:
                await self._first_connects()
            source = asyncio.create_task(self._source(), name="source")
            others.append(source)
            self._source_task, self._runner_tasks = source, runner_tasks
            await asyncio.wait([source, stopper], return_when=asyncio.FIRST_COMPLETED)
            if source.done() and not source.cancelled() and source.exception() is not None:
                raise source.exception()  # type: ignore[misc]
        finally:
            # Stopping however we got here (signal, end of a replay, a failed source): the
            # components see it (notify sends STOPPING=1) while the robots are made safe.
            # stop_event stays as it was: it tells whether a stop was asked for (`replay --ui`
            # keeps serving after a recording ends by itself).
            loop = asyncio.get_running_loop()
            deadline = loop.time() + SHUTDOWN_BUDGET_S
            self.stopping.set()
            await settle()
            for t in others:
                t.cancel()
            # The robots' safe state, and meanwhile every other cleanup (closing the port, the
            # control socket, the web server), all under the one shutdown deadline.
            await self._shutdown(runner_tasks, deadline)
            _, late = await asyncio.wait(others, timeout=max(0.0, deadline - loop.time()))
            for t in late:
                log.warning("shutdown_cleanup_late", task=t.get_name(), budget_s=SHUTDOWN_BUDGET_S)
        return 0

    async def _first_connects(self) -> None:
        """A replay starts once every robot has tried its first connect (bounded), so the first
        seconds of a flat-out replay do not pass while a link is still opening."""
        waits = [asyncio.create_task(r.first_attempt.wait()) for r in self.runners]
        try:
            await asyncio.wait(waits, timeout=REPLAY_CONNECT_WAIT_S)
        finally:
            for w in waits:
                w.cancel()
            await asyncio.gather(*waits, return_exceptions=True)

    async def _shutdown(self, runner_tasks: list[asyncio.Task[None]], deadline: float) -> None:
        loop = asyncio.get_running_loop()
        for r in self.runners:
            r.mailbox.stop()
        if runner_tasks:
            _, pending = await asyncio.wait(runner_tasks, timeout=max(0.0, min(RUNNER_STOP_S, deadline - loop.time())))
            for t in pending:
                t.cancel()
            await asyncio.gather(*runner_tasks, return_exceptions=True)
        if self.runners:
            # All robots at once, each within the one deadline: a dead link must not keep the
            # others waiting. A runner keeps to the deadline itself; this wait is the backstop.
            tasks = {asyncio.create_task(r.shutdown(deadline), name=f"shutdown:{r.robot.name}"): r
                     for r in self.runners}
            _, late = await asyncio.wait(tasks, timeout=max(0.0, deadline - loop.time()))
            for t in late:
                log.warning("robot_shutdown_timeout", robot=tasks[t].robot.name, budget_s=SHUTDOWN_BUDGET_S)
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
        log.info("stopped", **self.counters())

    def counters(self) -> dict[str, Any]:
        s = self.status()
        return {k: s[k] for k in ("lines", "skipped", "frames", "incomplete_frames", "commands")} | {
            "robot_errors": {n: r["errors"] for n, r in s["robots"].items()},
            "robot_connect_failures": {r.robot.name: r.stats.connect_failures for r in self.runners},
        }

    async def _stats_loop(self) -> None:
        interval = self.config.root.log.stats_interval_s
        while True:
            await asyncio.sleep(interval)
            log.info("stats", **self.counters())

    async def _source(self) -> None:
        live = not isinstance(self.clock, VirtualClock)
        if self.remote is not None:
            await self._follow(self.remote)
        elif self.replay is not None and self.speed <= 0:
            async for block in replay_blocks(self.replay):
                await self.pipeline.feed_block(block)
        else:
            async for lines in self._lines():
                # Live, every line up to the read that stamped these was read: the frames up to
                # their stamp are final (a paced read stamps just before its tick, sources/serial.py).
                await self.pipeline.feed(lines, lines[-1].t + LIVE_FINAL_PAST_STAMP_S if live and lines else None)
        if isinstance(self.clock, VirtualClock):
            # The recording ended: let time run on a little so robots see the stall and go safe.
            end = self.clock.now() + REPLAY_TAIL_S
            step = 1.0 / max(r.config.rate_hz for r in self.runners) if self.runners else REPLAY_TAIL_S
            t = self.clock.now()
            while t < end:
                t = min(end, t + step)
                await self.clock.advance(t)

    async def _follow(self, remote: ZenohSource) -> None:
        """A remote wearer's postures, or their ranges for our model, in place of lines."""
        async for event in remote.events(self.stop_event):
            if isinstance(event, Posture):
                self.pipeline.take(event)
            elif isinstance(event, HoldChanged):
                self.remote_hold = event.hold
                self._hold_robots()
            elif isinstance(event, Lost):
                self.pipeline.reset()  # no frame mixes ranges from before and after the gap
                if self.remote_hold is not None:  # the stall's fail-safe governs from here
                    self.remote_hold = None
                    self._hold_robots()
                for r in self.runners:
                    r.mailbox.expire()
            else:  # one frame's ranges, stamped at its tick: that frame is final now
                await self.pipeline.feed_samples(event, event[0].t + LIVE_FINAL_PAST_STAMP_S)

    async def _replay_idle(self, t: float) -> None:
        """A paced replay reads on without a record (a run of NUL bytes): its time passes as the
        wall's, as it would live, so frames go out stale and the robots' fail-safe sees the silence."""
        if t > self.clock.now():
            await self.pipeline.feed([], read_until=t)
            if isinstance(self.clock, VirtualClock):
                await self.clock.advance(t)

    async def _lines(self) -> AsyncIterator[Sequence[Line]]:
        if self.replay is not None:
            async for chunk in replay_lines(self.replay, self.speed, self._replay_idle):
                yield chunk
            return
        from uwbposed.sources.serial import serial_forever

        serial = self.config.root.source.serial
        assert serial is not None
        # Paced at the frame rate: one read per frame, just after its tick (sources/serial.py).
        async for chunk in serial_forever(serial, self.clock, self.stop_event, on_open=self.pipeline.reset,
                                          pace_hz=self.config.root.frames.rate_hz, state=self.source_state):
            yield chunk


def _robot_waiting(runner: RobotRunner, waiting: str | None) -> str | None:
    """Why this robot holds its safe state now (None: it follows the wearer)."""
    if not runner.stats.connected:
        error = f": {runner.stats.last_error}" if runner.stats.last_error else ""
        return f"not connected{error}; retrying"
    if waiting is not None:
        return waiting
    if runner.stats.fail_safe:
        return "fail-safe: no fresh, sure posture (the frames are late or the model is unsure)"
    return None


def _report_task_death(task: asyncio.Task[None]) -> None:
    """A robot runner or a component that ended by an exception is a bug: say so loudly (the
    watchdog stops being fed; the service's health() names the task)."""
    if not task.cancelled() and task.exception() is not None:
        log.error("task_died", task=task.get_name(), error=repr(task.exception()))
