"""A guided recording session on the live port: the wearer is prompted for each posture in turn.

For each take: a countdown, a recording of ``seconds`` with a progress bar of the complete frames
it got, a check of that count (too few: re-record, naming the weak pairs), and one prompt: Enter
keeps the take and starts the next (r + Enter records it again), so a posture costs one Enter
and nine postures of 3 s with the 2 s countdown take under a minute. A kept take is written as a labelled ``.uwblog``
(``# label:``, ``# wearer:``), as ``uwbposed record --label`` writes one. Before the first, a
check that the link delivers complete frames of every pair. ``uwbposed enroll --port`` walks the
wearer through a model's classes with it, ``uwbposed collect`` through a new vocabulary.

Plain line-by-line terminal I/O (no curses), so it works over SSH on a Pi; the port is read in
the background for the whole session, so prompts never make it overflow.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TextIO

from uwbposed.config import DEFAULT_FORMAT
from uwbposed.exits import UnavailableError
from uwbposed.types import pairs_of

BAR_WIDTH = 30
MIN_COMPLETE_FRACTION = 0.8
LINK_TIMEOUT_S = 5.0
PROGRESS_PERIOD_S = 0.1


class LineInput(Protocol):
    """Where the answers come from: sys.stdin, or a test's scripted keyboard."""

    def readline(self) -> str: ...


class SessionAborted(Exception):
    """The wearer quit, or the input closed. The message says which."""


class LinkError(UnavailableError):
    """The port failed or delivered no usable frames. The message says why."""


@dataclass
class SessionOptions:
    wearer: str
    seconds: float = 3.0
    countdown_s: float = 2.0
    min_fraction: float = MIN_COMPLETE_FRACTION
    link_timeout_s: float = LINK_TIMEOUT_S


@dataclass(frozen=True)
class Take:
    """One recording to make: a posture, the file it goes to, and which of ``of`` takes it is
    (shown as "take 2 of 3" when there are several)."""

    posture: str
    path: Path
    number: int = 1
    of: int = 1


class _PortBuffer:
    """Reads the port in the background for the whole session, so prompts never make it
    overflow; a recording is the lines received in its time window."""

    def __init__(self, port: Any) -> None:
        self.port = port
        self.lines: list[Any] = []
        self.error: Exception | None = None
        self._task: asyncio.Task[None] | None = None

    async def __aenter__(self) -> _PortBuffer:
        self._task = asyncio.create_task(self._pump())
        return self

    async def __aexit__(self, *exc: object) -> None:
        assert self._task is not None
        self._task.cancel()
        await asyncio.gather(self._task, return_exceptions=True)
        await self.port.close()

    async def _pump(self) -> None:
        try:
            async for lines in self.port.chunks():
                self.lines.extend(lines)
        except ConnectionError as e:  # SourceLost
            self.error = e

    def check(self) -> None:
        if self.error is not None:
            raise LinkError(str(self.error))


async def _readline(inp: LineInput) -> str:
    """One line from ``inp`` without blocking the event loop (the port keeps being read).

    A daemon thread per answer rather than the default executor: on Ctrl-C, ``asyncio.run``
    waits for executor threads, and one blocked in ``stdin.readline`` would hang the exit until
    the next Enter."""
    loop = asyncio.get_running_loop()
    done: asyncio.Future[str] = loop.create_future()

    def deliver(line: str | None, error: BaseException | None) -> None:
        if done.done():
            return
        if error is not None:
            done.set_exception(error)
        else:
            done.set_result(line or "")

    def work() -> None:
        try:
            line, error = inp.readline(), None
        except (OSError, ValueError) as e:  # a closed or broken stdin
            line, error = None, e
        with contextlib.suppress(RuntimeError):  # the loop has closed meanwhile
            loop.call_soon_threadsafe(deliver, line, error)

    threading.Thread(target=work, name="session-stdin", daemon=True).start()
    return await done


class Session:
    """One guided session: prompts on ``out``, answers from ``inp`` (one line each); frames over
    ``nodes`` at ``rate_hz`` (a model's, for enrollment). ``what`` names the session in its
    messages (``enrollment``); ``recorded_by`` goes in each file's header."""

    def __init__(self, port: Any, nodes: Sequence[int], rate_hz: float, options: SessionOptions, inp: LineInput,
                 out: TextIO, clock: Any, port_name: str, *, what: str, recorded_by: str) -> None:
        self.port = port
        self.nodes = tuple(sorted(nodes))
        self.pairs = pairs_of(self.nodes)
        self.rate_hz = rate_hz
        self.o = options
        self.inp = inp
        self.out = out
        self.clock = clock
        self.port_name = port_name
        self.what = what
        self.recorded_by = recorded_by
        self.fmt = port.config.line_format()  # the port's SerialConfig: the command line's --format

    def say(self, text: str = "", end: str = "\n") -> None:
        print(text, end=end, file=self.out, flush=True)

    async def ask(self, prompt: str) -> str:
        self.say(prompt, end="")
        answer = await _readline(self.inp)
        if answer == "":
            raise SessionAborted(f"input closed; {self.what} aborted")
        answer = answer.strip().lower()
        if answer == "q":
            raise SessionAborted(f"quit; {self.what} aborted (recordings kept so far stay on disk)")
        return answer

    def _frames(self, lines: Sequence[Any]) -> tuple[int, dict[tuple[int, int], int]]:
        from uwbposed.frames import FrameAssembler

        asm = FrameAssembler(self.nodes, self.rate_hz)
        per_pair: dict[tuple[int, int], int] = dict.fromkeys(self.pairs, 0)
        frames = 0
        for line in lines:
            s = self.fmt.parse(line.t, line.text)
            if s is None:
                continue
            if (s.a, s.b) in per_pair:
                per_pair[(s.a, s.b)] += 1
            frames += len(asm.push(s))
        return frames, per_pair

    async def check_link(self, buf: _PortBuffer) -> None:
        start = self.clock.now()
        self.say(f"checking the link on {self.port_name} ...")
        while True:
            await asyncio.sleep(0.25)
            buf.check()
            lines = [ln for ln in buf.lines if ln.t >= start]
            frames, per_pair = self._frames(lines)
            if frames >= 2:
                self.say(f"link ok: all {len(per_pair)} pairs of nodes {ids(self.nodes)} ranging")
                return
            if self.clock.now() - start > self.o.link_timeout_s:
                silent = [f"{a}-{b}" for (a, b), n in per_pair.items() if n == 0]
                if not lines:
                    fed = "" if getattr(self.port, "gate", None) else (
                        " (the TIERS ToF firmware's node 1 ranges only when fed: --gate-port)")
                    raise LinkError(
                        f"no lines from {self.port_name} in {self.o.link_timeout_s:g} s; "
                        f"is the listener node connected and ranging?{fed}"
                    )
                raise LinkError(
                    f"no complete frames from {self.port_name} in {self.o.link_timeout_s:g} s; "
                    f"pairs never seen: {' '.join(silent) or 'none'} (are all nodes on and worn?)"
                )

    async def record(self, buf: _PortBuffer, posture: str) -> tuple[list[Any], int]:
        """Count down, record ``seconds`` with a progress bar; the lines and complete frames."""
        steps = math.ceil(self.o.countdown_s) if self.o.countdown_s > 0 else 0
        for n in range(steps, 0, -1):
            self.say(f"  {n} ...", end="")
            await asyncio.sleep(self.o.countdown_s / steps)
        self.say(f"  hold {posture}!")
        start = self.clock.now()
        end = start + self.o.seconds
        expected = round(self.o.seconds * self.rate_hz)
        while True:
            now = self.clock.now()
            buf.check()
            lines = [ln for ln in buf.lines if start <= ln.t < end]
            frames, _ = self._frames(lines)
            done = min(1.0, (now - start) / self.o.seconds)
            bar = "#" * int(done * BAR_WIDTH) + "-" * (BAR_WIDTH - int(done * BAR_WIDTH))
            self.say(
                f"\r  [{bar}] {min(now - start, self.o.seconds):4.1f}/{self.o.seconds:g} s  "
                f"{frames:3d}/{expected} frames",
                end="",
            )
            if now >= end:
                break
            await asyncio.sleep(min(PROGRESS_PERIOD_S, end - now))
        await asyncio.sleep(0.05)  # the last read of the window may still be on its way
        lines = [ln for ln in buf.lines if start <= ln.t < end]
        del buf.lines[:]  # nothing before this point is needed again
        frames, _ = self._frames(lines)
        self.say("")
        return lines, frames

    def save(self, take: Take, lines: Sequence[Any]) -> Path:
        from uwbposed.uwblog import UwblogWriter

        take.path.parent.mkdir(parents=True, exist_ok=True)
        header = {
            "label": take.posture,
            "wearer": self.o.wearer,
            "port": self.port_name,
            "seconds": f"{self.o.seconds:g}",
            "recorded_by": self.recorded_by,
        }
        spec = self.port.config.format
        if spec != DEFAULT_FORMAT:  # how train and enroll read the lines again
            header["format"] = spec if isinstance(spec, str) else json.dumps(spec)
        if take.of > 1:
            header["take"] = f"{take.number}/{take.of}"
        with UwblogWriter(take.path, header, force=True) as w:  # (this session's folder: a take again replaces it)
            for ln in lines:
                w.write(ln.t, ln.text)
        return take.path

    async def _take(self, buf: _PortBuffer, take: Take, asked: bool, then: str | None) -> tuple[Path, bool]:
        """Record one take until it is kept (enough frames and accepted, or kept anyway). ``asked``:
        the wearer has already said they are ready (the Enter that accepted the take before).
        ``then``: the next take's posture, which the Enter that accepts this one also starts, so
        a posture costs one Enter. Returns the file and whether that Enter started the next."""
        posture = take.posture
        if not asked:
            await self.ask(f"  take the '{posture}' posture, then press Enter: ")
        expected = round(self.o.seconds * self.rate_hz)
        while True:
            lines, frames = await self.record(buf, posture)
            share = frames / expected if expected else 0.0
            if share < self.o.min_fraction:
                _, per_pair = self._frames(lines)
                low = [f"{a}-{b}" for (a, b), n in per_pair.items() if n < 0.5 * self.o.seconds * 13]
                hint = f"; weak pairs: {' '.join(low)}" if low else ""
                answer = await self.ask(
                    f"  only {frames} of {expected} expected frames ({share:.0%}){hint}.\n"
                    "  Enter to re-record, a + Enter to keep it anyway: "
                )
                if answer != "a":
                    self.say("  again:")
                    continue
                return self.save(take, lines), False
            accept = "Enter to accept" if then is None else f"Enter to accept and take the '{then}' posture"
            answer = await self.ask(
                f"  {frames} of {expected} expected frames ({share:.0%}). {accept}, r + Enter to re-record: ")
            if answer == "r":
                self.say("  again:")
                continue
            return self.save(take, lines), then is not None

    async def run(self, takes: Sequence[Take], intro: str) -> list[Path]:
        """Every take in turn, after ``intro`` and the link check; the files written."""
        self.say(intro)
        self.say("answer each prompt with Enter; q + Enter quits")
        saved: list[Path] = []
        async with _PortBuffer(self.port) as buf:
            await self.check_link(buf)
            asked = False
            for i, take in enumerate(takes, 1):
                which = f" (take {take.number} of {take.of})" if take.of > 1 else ""
                self.say(f"\n[{i}/{len(takes)}] {take.posture}{which}")
                then = takes[i].posture if i < len(takes) else None
                path, asked = await self._take(buf, take, asked, then)
                saved.append(path)
        return saved


async def run_session(session: Session, takes: Sequence[Take], intro: str) -> list[Path] | int:
    """``session.run``, or the exit code of how it ended (the message printed)."""
    from uwbposed.exits import EX_ABORTED, EX_IOERR

    try:
        return await session.run(takes, intro)
    except SessionAborted as e:
        session.say(f"\n{e}")
        return EX_ABORTED
    except LinkError as e:
        session.say(f"\nerror: {e}")
        return EX_IOERR


def ids(xs: Sequence[int]) -> str:
    return ",".join(str(x) for x in sorted(xs))
