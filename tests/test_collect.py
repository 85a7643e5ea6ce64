"""``uwbposed collect`` driven through a pty with a scripted keyboard, as the enroll session is:
a vocabulary of the wearer's own, round by round, one labelled file per posture and take; then
trained on."""

from __future__ import annotations

import asyncio
import contextlib
import functools
import io
import os
import re
from pathlib import Path

import pytest

from tests.test_enroll import PTY_SERIAL, _Keyboard, _Wearer
from uwbposed.cli import build_parser, main
from uwbposed.commands.collect import collect, parse_postures, plan
from uwbposed.devtools.simulate import Segment, SimOptions, simulate
from uwbposed.model import PostureModel
from uwbposed.uwblog import open_uwblog

GEOMETRY = {"standby": "standby", "climb": "up", "wave": "left"}  # climb and wave: names of the wearer's own


def _feed(folder: Path) -> dict[str, Path]:
    """What the wearer's nodes print while holding each posture (the simulator's geometry)."""
    folder.mkdir()
    out = {}
    for i, (name, geometry) in enumerate(GEOMETRY.items()):
        out[name] = folder / f"{name}.uwblog"
        simulate([Segment(geometry, 8.0)], out[name], SimOptions(seed=40 + i, dropout_rate=0.0, banner=False))
    return out


async def _session(argv: list[str], feed: dict[str, Path], rerecord: str = "") -> tuple[int, str]:
    master, slave = os.openpty()
    screen = io.StringIO()
    args = build_parser().parse_args([*argv, "--port", os.ttyname(slave), "--countdown", "0", *PTY_SERIAL])
    wearer = asyncio.create_task(_Wearer(master, screen, feed, drop_node_for="").run())
    try:
        rc = await collect(args, _Keyboard(screen, rerecord=rerecord), screen)
    finally:
        wearer.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await wearer
        os.close(master)
        os.close(slave)
    return rc, screen.getvalue()


async def test_collect_records_each_posture_and_take_then_trains(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    import uwbposed.commands.collect

    # As in the enroll session's test: the feeder shares the loop, so a low bar for "complete".
    monkeypatch.setattr(uwbposed.commands.collect, "SessionOptions",
                        functools.partial(uwbposed.commands.collect.SessionOptions, min_fraction=0.3))
    feed = _feed(tmp_path / "feed")
    out = tmp_path / "rec"
    argv = ["collect", "--postures", "standby,climb,wave", "--seconds", "1.2", "--takes", "2",
            "--wearer", "ann", "--output", str(out)]
    rc, text = await _session(argv, feed, rerecord="climb")
    assert rc == 0, text
    assert "link ok" in text
    # Round by round, each posture in the order given, the take named.
    prompts = re.findall(r"\[(\d+)/6\] (\w+) \(take (\d) of 2\)", text)
    assert prompts == [("1", "standby", "1"), ("2", "climb", "1"), ("3", "wave", "1"),
                       ("4", "standby", "2"), ("5", "climb", "2"), ("6", "wave", "2")], text
    assert text.count("hold climb!") == 3  # re-recorded once on request
    files = sorted(p.name for p in (out / "ann").glob("*.uwblog"))
    assert files == ["climb-1.uwblog", "climb-2.uwblog", "standby-1.uwblog", "standby-2.uwblog",
                     "wave-1.uwblog", "wave-2.uwblog"]
    for p in (out / "ann").glob("*.uwblog"):
        header = open_uwblog(p).header
        posture, take = p.stem.split("-")
        assert (header["label"], header["wearer"], header["take"]) == (posture, "ann", f"{take}/2")
        assert header["recorded_by"] == "uwbposed collect"
    assert f"uwbposed train --data {out}" in text

    # Collecting again adds takes after those there.
    rc, text = await _session([*argv[:-6], "--takes", "1", "--wearer", "ann", "--output", str(out)], feed)
    assert rc == 0, text
    assert sorted(p.name for p in (out / "ann").glob("standby-*.uwblog")) == [
        "standby-1.uwblog", "standby-2.uwblog", "standby-3.uwblog"]

    # train --data on the folder: a model of exactly these three classes.
    model = tmp_path / "mine.onnx"
    assert main(["train", "--data", str(out), "--model", "svm-paper", "--no-lowo", "--output", str(model)]) == 0, \
        capsys.readouterr().err
    assert PostureModel.load(model).info.classes == ("standby", "climb", "wave")


async def test_collect_stops_when_input_closes(tmp_path: Path) -> None:
    class Closed:
        def readline(self) -> str:
            return ""

    feed = _feed(tmp_path / "feed")
    master, slave = os.openpty()
    screen = io.StringIO()
    args = build_parser().parse_args(["collect", "--postures", "standby,climb", "--seconds", "1", "--wearer", "ann",
                                      "--output", str(tmp_path / "rec"), "--port", os.ttyname(slave),
                                      "--countdown", "0", *PTY_SERIAL])
    wearer = asyncio.create_task(_Wearer(master, screen, feed, drop_node_for="").run())
    try:
        rc = await collect(args, Closed(), screen)
    finally:
        wearer.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await wearer
        os.close(master)
        os.close(slave)
    assert rc == 1
    assert "input closed; collection aborted" in screen.getvalue()
    assert not list((tmp_path / "rec").rglob("*.uwblog"))


def test_postures_and_wearer_are_checked(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert parse_postures(" standby, climb ,") == ("standby", "climb")
    for bad, words in (("standby,standby", "named twice"), ("Climb", "lower-case"), (",", "at least one")):
        with pytest.raises(ValueError, match=words):
            parse_postures(bad)
    common = ["--seconds", "1", "--output", str(tmp_path), "--port", "/dev/null"]
    assert main(["collect", "--postures", "a,B", "--wearer", "ann", *common]) == 64
    assert "posture name 'B'" in capsys.readouterr().out
    assert main(["collect", "--postures", "a,b", "--wearer", "../ann", *common]) == 64
    assert "wearer '../ann'" in capsys.readouterr().out
    assert main(["collect", "--postures", "a,b", "--wearer", "ann", "--takes", "0", *common]) == 64


def test_plan_goes_round_by_round_after_the_takes_there(tmp_path: Path) -> None:
    (tmp_path / "climb-4.uwblog").write_text("")
    (tmp_path / "climbing-9.uwblog").write_text("")  # another posture's
    takes = plan(tmp_path, ("standby", "climb"), 2)
    assert [(t.posture, t.path.name, t.number, t.of) for t in takes] == [
        ("standby", "standby-1.uwblog", 1, 2), ("climb", "climb-5.uwblog", 1, 2),
        ("standby", "standby-2.uwblog", 2, 2), ("climb", "climb-6.uwblog", 2, 2)]
