"""``uwbposed standin listener``: the TIERS boards on two ptys with a simulated wearer, as a user
walking through a guided session without hardware would run it (a process of its own, its
posture typed on its stdin), and the guided ``collect`` through the real serial stack and gate."""

from __future__ import annotations

import asyncio
import contextlib
import functools
import io
import re
import signal
import sys
from pathlib import Path

import pytest

from tests.helpers import eventually
from tests.test_enroll import PTY_SERIAL, _Keyboard
from uwbposed.cli import build_parser
from uwbposed.commands.collect import collect
from uwbposed.devtools.standins import StandInWearer
from uwbposed.uwblog import open_uwblog

WAIT_S = 60.0  # hang guards only


async def _started(proc: asyncio.subprocess.Process) -> dict[str, str]:
    """Read the stand-in's banner up to its prompt: the device paths it printed."""
    assert proc.stdout is not None
    paths: dict[str, str] = {}
    text = ""
    async with asyncio.timeout(WAIT_S):
        while "type a posture" not in text:
            line = (await proc.stdout.readline()).decode()
            assert line, text
            text += line
            if m := re.match(r"\s+(listener|node 1):\s+(\S+)", line):
                paths[m.group(1)] = m.group(2)
    return paths


async def test_a_guided_collect_walks_through_the_stand_in_listener(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    import uwbposed.commands.collect

    # The stand-in runs in its own process; still, on a loaded machine a low bar for "complete".
    monkeypatch.setattr(uwbposed.commands.collect, "SessionOptions",
                        functools.partial(uwbposed.commands.collect.SessionOptions, min_fraction=0.3))
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "uwbposed", "standin", "listener", "--dir", str(tmp_path / "dev"), "--seed", "5",
        stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    assert proc.stdin is not None and proc.stdout is not None
    screen = io.StringIO()

    async def wearer_follows_the_prompts() -> None:
        """The wearer moves into each posture the session asks for: typed on the stand-in's stdin."""
        held = "standby"
        while True:
            await asyncio.sleep(0.05)
            asked = re.findall(r"\[\d+/\d+\] (\w+)", screen.getvalue())
            if asked and asked[-1] != held:
                held = asked[-1]
                proc.stdin.write(f"{held}\n".encode())  # type: ignore[union-attr]
                await proc.stdin.drain()  # type: ignore[union-attr]

    follower: asyncio.Task[None] | None = None
    try:
        paths = await _started(proc)
        assert set(paths) == {"listener", "node 1"}
        follower = asyncio.create_task(wearer_follows_the_prompts())
        out = tmp_path / "rec"
        args = build_parser().parse_args([
            "collect", "--postures", "standby,up,left", "--seconds", "1.5", "--countdown", "0", "--wearer", "ann",
            "--output", str(out), "--port", paths["listener"], "--gate-port", paths["node 1"], *PTY_SERIAL])
        async with asyncio.timeout(WAIT_S * 3):
            rc = await collect(args, _Keyboard(screen, rerecord=""), screen)
    finally:
        if follower is not None:
            follower.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await follower
        proc.send_signal(signal.SIGINT)
        async with asyncio.timeout(WAIT_S):
            said, err = await proc.communicate()
    text = screen.getvalue()
    assert rc == 0, text
    assert proc.returncode == 0, err.decode()
    assert "link ok" in text
    held = re.findall(r"holding (\w+)", said.decode())
    assert held[:2] == ["up", "left"], said.decode()
    for posture in ("standby", "up", "left"):
        log = open_uwblog(out / "ann" / f"{posture}-1.uwblog")
        assert log.header["label"] == posture and log.header["wearer"] == "ann"
        pairs = [ln.text for ln in log.lines() if ln.text.count(";") == 5]
        assert len(pairs) > 50, posture  # well over a cycle's worth: node 1 kept releasing them


async def test_the_stand_in_wearer_changes_posture_between_cycles(tmp_path: Path) -> None:
    """Each released cycle is the posture held now; without node 1 the listener ranges alone."""
    wearer = StandInWearer(tmp_path / "uwb", None, posture="standby")
    task = asyncio.create_task(wearer.run())
    try:
        await eventually(lambda: wearer.cycles_written >= 3)
        wearer.hold("up")
        before = wearer.cycles_written
        await eventually(lambda: wearer.cycles_written >= before + 3)
        assert wearer.posture == "up"
        with pytest.raises(ValueError, match="unknown posture 'fly'"):
            wearer.hold("fly")
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        wearer.close()


def test_bad_options_are_one_line(tmp_path: Path) -> None:
    import subprocess

    for extra, words in ((["--posture", "fly"], "error: unknown posture 'fly'; one of standby, up"),
                         (["--cycle", "up:x"], "error: --cycle:"),
                         (["--body", "nobody"], "error: --body: unknown body 'nobody'"),
                         (["--recording", str(tmp_path / "none.uwblog")], "error: ")):
        r = subprocess.run([sys.executable, "-m", "uwbposed", "standin", "listener", "--dir", str(tmp_path / "d"),
                            *extra], capture_output=True, text=True, timeout=WAIT_S, check=False)
        assert r.returncode in (64, 66) and r.stderr.startswith(words) and len(r.stderr.splitlines()) == 1, r.stderr
