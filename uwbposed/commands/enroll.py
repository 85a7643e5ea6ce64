"""``uwbposed enroll``: adapt a posture model to a new wearer; ``uwbposed evaluate-enrollment``.

Two ways in:

- from labelled recordings: ``uwbposed enroll --base MODEL --output MODEL RECORDING...``
  (one ``.uwblog`` per posture, as ``uwbposed record --label`` writes them);
- a guided session on the live port: ``uwbposed enroll --port DEV --wearer NAME --output MODEL``
  walks the wearer through every posture of the model (countdown, progress bar, a check that the
  link delivered complete frames, re-record on request), saves the recordings beside the model
  (``<output-stem>-recordings/<posture>.uwblog``), then enrolls from them.

Plain line-by-line terminal I/O (no curses), so it works over SSH on a Pi. The method itself is
in :mod:`uwbposed.training.enrollment`.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TextIO

from uwbposed.exits import EX_ABORTED, EX_DATAERR, EX_IOERR, EX_NOINPUT, EX_UNAVAILABLE, EX_USAGE

BAR_WIDTH = 30
MIN_COMPLETE_FRACTION = 0.8
LINK_TIMEOUT_S = 5.0
PROGRESS_PERIOD_S = 0.1


class LineInput(Protocol):
    """Where the answers come from: sys.stdin, or a test's scripted keyboard."""

    def readline(self) -> str: ...


class SessionAborted(Exception):
    """The wearer quit, or the input closed. The message says which."""


class LinkError(Exception):
    """The port failed or delivered no usable frames. The message says why."""


# ---- enrolling from recordings ------------------------------------------------------------------


def _read_recordings(paths: Sequence[Path]) -> tuple[list[Any], set[str]]:
    """The recordings and the wearer names their headers give. Raises UwblogError or OSError
    for a file that cannot be read, ValueError naming every file without a posture label."""
    from uwbposed.training.bags import read_uwblog_recording
    from uwbposed.uwblog import UwblogError, open_uwblog

    recordings, wearers, unlabelled = [], set(), []
    for p in paths:
        header = open_uwblog(p).header
        if header.get("wearer"):
            wearers.add(header["wearer"])
        try:
            recordings.append(read_uwblog_recording(p, wearer=header.get("wearer") or "wearer"))
        except UwblogError:
            raise
        except ValueError as e:  # no label, or a label that is not a posture
            unlabelled.append(str(e))
    if unlabelled:
        raise ValueError("cannot enroll:\n  " + "\n  ".join(unlabelled))
    return recordings, wearers


def enroll_from_files(base: Path | None, paths: Sequence[Path], output: Path, wearer: str | None, out: TextIO) -> int:
    from uwbposed.model import ModelError
    from uwbposed.training.enrollment import EnrollError, enroll
    from uwbposed.uwblog import UwblogError

    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        print(f"error: no such recording: {', '.join(missing)}", file=out)
        return EX_NOINPUT
    try:
        recordings, named = _read_recordings(paths)
    except UwblogError as e:
        print(f"error: {e}", file=out)
        return EX_DATAERR
    except ValueError as e:  # no label, or a label that is not a posture
        print(f"error: {e}", file=out)
        return EX_DATAERR
    except OSError as e:
        print(f"error: {e}", file=out)
        return EX_NOINPUT
    if wearer is None:
        if len(named) != 1:
            found = f"the recordings name {', '.join(sorted(named))}" if named else "the recordings name none"
            print(f"error: name the wearer with --wearer ({found})", file=out)
            return EX_USAGE
        wearer = named.pop()
    for r in recordings:
        r.wearer = wearer
    try:
        res = enroll(base, recordings, output, wearer)
    except ModelError as e:
        print(f"error: base model: {e}", file=out)
        return EX_NOINPUT
    except EnrollError as e:
        print(f"error: {e}", file=out)
        return EX_DATAERR
    f = res.figures
    frames = ", ".join(f"{k} {v}" for k, v in f["frames"].items())
    check = f.get("self_check_accuracy")
    print(f"enrolled {wearer}: {sum(f['frames'].values())} frames ({frames})", file=out)
    if check is not None:
        print(
            f"self-check (fit on the first 2/3 of each recording, tested on the last 1/3): accuracy {check:.3f}",
            file=out,
        )
    print(f"wrote {res.path} in {res.wall_s:.2f} s; run it with `model: {res.path}` in the config", file=out)
    return 0


# ---- the guided session ---------------------------------------------------------------------------


@dataclass
class SessionOptions:
    wearer: str
    output: Path
    seconds: float = 3.0
    countdown_s: float = 3.0
    min_fraction: float = MIN_COMPLETE_FRACTION
    link_timeout_s: float = LINK_TIMEOUT_S

    @property
    def recordings_dir(self) -> Path:
        return self.output.with_name(self.output.stem + "-recordings")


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

    threading.Thread(target=work, name="enroll-stdin", daemon=True).start()
    return await done


class Session:
    """One guided enrollment: prompts on ``out``, answers from ``inp`` (one line each)."""

    def __init__(
        self, port: Any, info: Any, options: SessionOptions, inp: LineInput, out: TextIO, clock: Any, port_name: str
    ) -> None:
        from uwbposed.sources.tiers import TiersFormat

        self.port = port
        self.info = info
        self.o = options
        self.inp = inp
        self.out = out
        self.clock = clock
        self.port_name = port_name
        self.fmt = TiersFormat()

    def say(self, text: str = "", end: str = "\n") -> None:
        print(text, end=end, file=self.out, flush=True)

    async def ask(self, prompt: str) -> str:
        self.say(prompt, end="")
        answer = await _readline(self.inp)
        if answer == "":
            raise SessionAborted("input closed; enrollment aborted")
        answer = answer.strip().lower()
        if answer == "q":
            raise SessionAborted("quit; enrollment aborted (recordings kept so far stay on disk)")
        return answer

    def _frames(self, lines: Sequence[Any]) -> tuple[int, dict[tuple[int, int], int]]:
        from uwbposed.frames import FrameAssembler

        asm = FrameAssembler(self.info.nodes, self.info.spec.rate_hz)
        per_pair: dict[tuple[int, int], int] = dict.fromkeys(self.info.pairs, 0)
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
                self.say(f"link ok: all {len(per_pair)} pairs of nodes {_ids(self.info.nodes)} ranging")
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
        expected = round(self.o.seconds * self.info.spec.rate_hz)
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

    def save(self, posture: str, lines: Sequence[Any]) -> Path:
        from uwbposed.uwblog import UwblogWriter

        folder = self.o.recordings_dir
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"{posture}.uwblog"
        header = {
            "label": posture,
            "wearer": self.o.wearer,
            "port": self.port_name,
            "seconds": f"{self.o.seconds:g}",
            "recorded_by": "uwbposed enroll",
        }
        with UwblogWriter(path, header) as w:
            for ln in lines:
                w.write(ln.t, ln.text)
        return path

    async def run(self) -> list[Path]:
        classes = self.info.classes
        self.say(
            f"enrolling {self.o.wearer}: {len(classes)} postures, {self.o.seconds:g} s each "
            f"(model {self.info.path.name}, nodes {_ids(self.info.nodes)})"
        )
        self.say("answer each prompt with Enter; q + Enter quits")
        saved: list[Path] = []
        async with _PortBuffer(self.port) as buf:
            await self.check_link(buf)
            for i, posture in enumerate(classes, 1):
                self.say(f"\n[{i}/{len(classes)}] {posture}")
                await self.ask(f"  take the '{posture}' posture, then press Enter: ")
                while True:
                    lines, frames = await self.record(buf, posture)
                    expected = round(self.o.seconds * self.info.spec.rate_hz)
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
                    else:
                        answer = await self.ask(
                            f"  {frames} of {expected} expected frames ({share:.0%}). "
                            "Enter to accept, r + Enter to re-record: "
                        )
                        if answer == "r":
                            self.say("  again:")
                            continue
                    saved.append(self.save(posture, lines))
                    break
        return saved


async def guided(args: argparse.Namespace, inp: LineInput, out: TextIO) -> int:
    from uwbposed.clock import WallClock
    from uwbposed.config import ConfigError, serial_options
    from uwbposed.model import ModelError, PostureModel
    from uwbposed.sources.serial import SerialSource, SourceLost

    try:
        info = PostureModel.load(args.base).info
    except ModelError as e:
        print(f"error: base model: {e}", file=out)
        return EX_NOINPUT
    try:
        cfg = serial_options(args)
    except ConfigError as e:
        print("\n".join(f"error: {err}" for err in e.errors), file=out)
        return EX_USAGE
    opts = SessionOptions(args.wearer, args.output, args.seconds, args.countdown)
    clock = WallClock()
    port = SerialSource(cfg, clock, settings_from="cli")
    try:
        await port.open()
    except SourceLost as e:
        print(f"error: {e}", file=out)
        return EX_UNAVAILABLE
    session = Session(port, info, opts, inp, out, clock, args.port)
    try:
        saved = await session.run()
    except SessionAborted as e:
        print(f"\n{e}", file=out)
        return EX_ABORTED
    except LinkError as e:
        print(f"\nerror: {e}", file=out)
        return EX_IOERR
    print(f"\nsaved {len(saved)} recordings in {opts.recordings_dir}/", file=out)
    return enroll_from_files(args.base, saved, args.output, args.wearer, out)


def _ids(xs: Sequence[int]) -> str:
    return ",".join(str(x) for x in sorted(xs))
