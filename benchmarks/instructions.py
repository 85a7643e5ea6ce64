"""Instructions a unit of work costs, counted by valgrind (callgrind): a figure that does not
move with the machine's speed, for comparing two versions of a hot path.

    .venv/bin/python benchmarks/instructions.py [wake|floor|replay ...]

This VM's speed drifts by a third over the hours (docs/performance.md), so a timed A/B of a
small change is noise. Callgrind counts the instructions the CPU runs instead; only the
workload itself is counted (it runs inside a ``sorted()`` key: ``--toggle-collect=builtin_sorted``),
and a unit's cost is the difference of two runs of different lengths, so start-up cancels out.
``PYTHONHASHSEED=0``: the same dict layouts in both runs.

- ``wake``: a console robot's streamed re-send on a replay's virtual clock (frames at 15 Hz, a
  10 Hz stream: one wake-up of the runner's task per re-send), per re-send.
- ``floor``: asyncio's own part of such a wake-up (a future resolved, a task woken, one turn of
  the loop), per wake-up.
- ``replay``: a whole flat-out ``Service`` replay with a console robot, per frame (slow: every
  import runs under valgrind, ~3 min).

Needs valgrind on the PATH (not a dependency of the package).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import re
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

SIZES = {"wake": (300, 3300), "floor": (1000, 5000), "replay": (130, 390)}


def _counted(fn: Callable[[], object]) -> None:
    """Run ``fn`` inside sorted(): the one call callgrind counts (--toggle-collect=builtin_sorted)."""
    sorted([0], key=lambda _: (fn(), 0)[1])


def _wake(n: int) -> None:
    from uwbposed.clock import VirtualClock, settle
    from uwbposed.robots.console import ConsoleConfig, ConsoleRobot
    from uwbposed.robots.runner import PostureMailbox, RobotRunner
    from uwbposed.types import Posture

    async def main() -> None:
        clock, mailbox = VirtualClock(0.0), PostureMailbox()
        runner = RobotRunner(ConsoleRobot(ConsoleConfig(name="c", type="console"), lambda c: None), clock, mailbox)
        task = asyncio.create_task(runner.run())
        await runner.first_attempt.wait()
        posture = Posture(0.0, "up", "up", 0.9)
        for i in range(n):
            t = i / 15
            mailbox.put(posture, t)
            if i == 0:
                await settle()
            if not clock.advance_nowait(t):
                await clock.advance(t)
        mailbox.stop()
        await task

    with open(os.devnull, "w") as null, contextlib.redirect_stdout(null):
        _counted(lambda: asyncio.run(main()))


def _floor(n: int) -> None:
    async def waiter(futures: list[asyncio.Future[None]]) -> None:
        loop = asyncio.get_running_loop()
        while True:
            fut = loop.create_future()
            futures.append(fut)
            await fut

    async def main() -> None:
        futures: list[asyncio.Future[None]] = []
        task = asyncio.create_task(waiter(futures))
        await asyncio.sleep(0)
        for _ in range(n):
            futures.pop().set_result(None)
            await asyncio.sleep(0)
        task.cancel()

    _counted(lambda: asyncio.run(main()))


def _replay(seconds: int) -> None:
    from uwbposed.config import parse_config
    from uwbposed.devtools.bench import replay_script
    from uwbposed.devtools.simulate import SimOptions, parse_script, simulate
    from uwbposed.logs import setup_logging
    from uwbposed.model import DEFAULT_MODEL, PostureModel
    from uwbposed.service import Service

    setup_logging("console", "error")
    model = PostureModel.load(DEFAULT_MODEL)
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "replay.uwblog"
        simulate(parse_script(replay_script(seconds)), log, SimOptions(seed=7))
        cfg = parse_config({"source": {"replay": str(log)}, "robots": [{"name": "c", "type": "console"}]})
        service = Service(cfg, model=model)
        with open(os.devnull, "w") as null, contextlib.redirect_stdout(null):
            _counted(lambda: asyncio.run(service.run()))
        print(f"frames {service.status()['frames']}", file=sys.stderr)


def _count(workload: str, n: int) -> tuple[int, int]:
    """(instructions, units) of one run."""
    out = subprocess.run(
        ["valgrind", "--tool=callgrind", "--collect-atstart=no", "--toggle-collect=builtin_sorted",
         "--callgrind-out-file=/dev/null", sys.executable, __file__, "--child", workload, str(n)],
        env={**os.environ, "PYTHONHASHSEED": "0"}, capture_output=True, text=True, check=True).stderr
    refs = re.search(r"refs:\s*([\d,]+)", out)
    assert refs is not None, out[-2000:]
    frames = re.search(r"^frames (\d+)", out, re.MULTILINE)
    units = int(frames.group(1)) if frames else (n * 2 // 3 if workload == "wake" else n)
    return int(refs.group(1).replace(",", "")), units


def main() -> None:
    if sys.argv[1:2] == ["--child"]:  # the run under valgrind
        {"wake": _wake, "floor": _floor, "replay": _replay}[sys.argv[2]](int(sys.argv[3]))
        return
    ap = argparse.ArgumentParser()
    ap.add_argument("workloads", nargs="*", help=f"any of {', '.join(SIZES)} (default: wake floor)")
    args = ap.parse_args()
    if bad := set(args.workloads) - set(SIZES):
        ap.error(f"unknown workload(s) {', '.join(sorted(bad))}")
    unit = {"wake": "re-send", "floor": "wake-up", "replay": "frame"}
    for w in args.workloads or ["wake", "floor"]:
        (i1, u1), (i2, u2) = (_count(w, n) for n in SIZES[w])
        print(f"{w:7s} {(i2 - i1) / (u2 - u1):10,.0f} instructions a {unit[w]}")


if __name__ == "__main__":
    main()
