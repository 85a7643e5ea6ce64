"""Wearer enrollment: from recordings, refusals, and the guided session through a pty.

The "new wearer" is the simulator with one measured wearer's geometry, scaled: a body the tiny
base model (pooled geometry, scales 0.95-1.05) never saw.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import functools
import io
import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

from uwbposed.cli import build_parser, main
from uwbposed.commands.enroll import EX_DATAERR, guided
from uwbposed.devtools.simulate import SimOptions, simulate_enrollment
from uwbposed.features import FeaturePipeline
from uwbposed.model import PostureModel
from uwbposed.training.bags import read_uwblog_recording
from uwbposed.training.dataset import frames_dataset
from uwbposed.types import POSTURES
from uwbposed.uwblog import UwblogWriter, open_uwblog

NEW_WEARER = SimOptions(body="person4", body_scale=1.12)
# This kernel's ptys refuse the listener's 7O2 (tcsetattr: EINVAL); a pty needs no framing anyway.
PTY_SERIAL = ("--bytesize", "8", "--parity", "N", "--stopbits", "1")


def _record(folder: Path, seconds: float, seed: int, wearer: str = "zoe", **opts: object) -> list[Path]:
    options = dataclasses.replace(NEW_WEARER, seed=seed * 100, **opts)  # type: ignore[arg-type]
    return simulate_enrollment(folder, seconds, options, wearer)


@pytest.fixture(scope="module")
def enroll_logs(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    return _record(tmp_path_factory.mktemp("enroll"), 4.0, seed=1)


@pytest.fixture(scope="module")
def held_out_logs(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    return _record(tmp_path_factory.mktemp("held-out"), 6.0, seed=2)


def _accuracy(model_path: Path, logs: list[Path]) -> float:
    model = PostureModel.load(model_path)
    ds = frames_dataset([read_uwblog_recording(p) for p in logs], model.info.nodes, classes=model.info.classes)
    F, keep = FeaturePipeline(model.info.spec).transform(ds.X, ds.t, ds.segment)
    labels, _ = model.predict_features(F)
    return float(np.mean(labels == ds.y[keep]))


def test_enroll_from_recordings(
    tmp_path: Path, tiny_model: Path, enroll_logs: list[Path], held_out_logs: list[Path],
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = tmp_path / "zoe.onnx"
    rc = main(["enroll", "--base", str(tiny_model), "--output", str(out), *map(str, enroll_logs)])
    assert rc == 0, capsys.readouterr().err
    model = PostureModel.load(out)
    meta = model.info.metadata
    assert meta["uwbposed.wearer"] == "zoe"  # from the recordings' header
    enrollment = json.loads(meta["uwbposed.enrollment"])
    assert enrollment["method"] == "wearer-trees"
    assert set(enrollment["frames"]) == set(POSTURES)
    assert min(enrollment["frames"].values()) >= 40
    assert enrollment["base_model"]["file"] == tiny_model.name
    assert model.info.classes == PostureModel.load(tiny_model).info.classes
    base_acc, enrolled_acc = _accuracy(tiny_model, held_out_logs), _accuracy(out, held_out_logs)
    assert enrolled_acc >= base_acc
    assert enrolled_acc > 0.95


def test_wearer_option_overrides_the_header(tmp_path: Path, tiny_model: Path, enroll_logs: list[Path]) -> None:
    out = tmp_path / "ann.onnx"
    assert main(["enroll", "--base", str(tiny_model), "--output", str(out), "--wearer", "ann",
                 *map(str, enroll_logs)]) == 0
    assert PostureModel.load(out).info.metadata["uwbposed.wearer"] == "ann"


def test_the_recordings_labels_are_the_enrolled_classes(
    tmp_path: Path, tiny_model: Path, enroll_logs: list[Path], capsys: pytest.CaptureFixture[str]
) -> None:
    """Fewer postures than the base model (for a child, a patient) and one of the wearer's own
    (``jump``, the project never heard of): the enrolled model knows exactly the recordings' labels,
    the base model's in its order first; both differences are told."""
    some = [p for p in enroll_logs if p.stem not in ("takeoff", "left")]
    jump = tmp_path / "jump.uwblog"
    # a posture none of the others is (a copy of one of them would be refused: not told apart)
    takeoff = next(p for p in enroll_logs if p.stem == "takeoff")
    with UwblogWriter(jump, {"label": "jump", "wearer": "zoe"}) as w:
        for ln in open_uwblog(takeoff).lines():
            w.write(ln.t, ln.text)
    out = tmp_path / "x.onnx"
    assert main(["enroll", "--base", str(tiny_model), "--output", str(out), *map(str, some), str(jump)]) == 0
    err = capsys.readouterr().err
    assert "note: no recording of the base model's takeoff, left: the enrolled model does not know them" in err
    assert "note: jump (not the base model's) is a class of the enrolled model" in err
    want = (*(c for c in POSTURES if c not in ("takeoff", "left")), "jump")
    assert PostureModel.load(out).info.classes == want


def test_one_posture_is_not_a_model(tmp_path: Path, tiny_model: Path, enroll_logs: list[Path],
                                    capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["enroll", "--base", str(tiny_model), "--output", str(tmp_path / "x.onnx"), str(enroll_logs[0])])
    assert rc == EX_DATAERR
    assert "recordings of one posture only" in capsys.readouterr().err


def test_every_unlabelled_recording_is_named(
    tmp_path: Path, tiny_model: Path, enroll_logs: list[Path], capsys: pytest.CaptureFixture[str]
) -> None:
    lines = list(open_uwblog(enroll_logs[0]).lines())
    bad = {"a.uwblog": {"wearer": "zoe"}, "b.uwblog": {}, "c.uwblog": {"label": "Jump!", "wearer": "zoe"}}
    for name, header in bad.items():
        with UwblogWriter(tmp_path / name, header) as w:
            for ln in lines:
                w.write(ln.t, ln.text)
    rc = main(["enroll", "--base", str(tiny_model), "--output", str(tmp_path / "x.onnx"),
               *map(str, enroll_logs), *(str(tmp_path / n) for n in bad)])
    assert rc == EX_DATAERR
    err = capsys.readouterr().err
    assert f"{tmp_path / 'a.uwblog'}: no '# label:' header" in err
    assert f"{tmp_path / 'b.uwblog'}: no '# label:' header" in err
    assert f"{tmp_path / 'c.uwblog'}: posture name 'Jump!' must be lower-case letters" in err
    assert not (tmp_path / "x.onnx").exists()


def test_a_simulated_enrollment_set_enrolls(tmp_path: Path, tiny_model: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    """``simulate --enrollment`` writes what ``record --label`` would, one file per posture, into a
    folder it makes; ``--wearer`` is the name in the headers, ``--body`` the geometry."""
    folder = tmp_path / "new" / "rec"
    assert main(["simulate", "--enrollment", "2", "--wearer", "zoe", "--body", "person2",
                 "--output", str(folder)]) == 0
    files = sorted(folder.glob("*.uwblog"))
    assert sorted(p.stem for p in files) == sorted(POSTURES)
    for p in files:
        header = open_uwblog(p).header
        assert header["label"] == p.stem and header["wearer"] == "zoe"
    out = tmp_path / "zoe.onnx"
    assert main(["enroll", "--base", str(tiny_model), "--output", str(out), *map(str, files)]) == 0
    assert PostureModel.load(out).info.metadata["uwbposed.wearer"] == "zoe"
    assert "enrolled zoe" in capsys.readouterr().err


def test_simulate_writes_one_labelled_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "missing" / "up.uwblog"
    assert main(["simulate", "up:2", "--label", "up", "--wearer", "zoe", "--output", str(out)]) == 0
    rec = read_uwblog_recording(out)
    assert (rec.label, rec.wearer) == ("up", "zoe") and rec.samples
    assert main(["simulate", "up:2,down:2", "--label", "up", "--output", str(out)]) == 64
    assert "a labelled recording holds one posture; the script has down, up" in capsys.readouterr().err
    assert main(["simulate", "up:2", "--label", "climb", "--output", str(out)]) == 73  # it is there
    assert "a file is already there; add --force" in capsys.readouterr().err
    assert main(["simulate", "up:2", "--label", "climb", "--output", str(out), "--force"]) == 0  # up's geometry
    assert read_uwblog_recording(out).label == "climb"
    assert main(["simulate", "up:2", "--label", "Climb", "--output", str(out)]) == 64
    assert "--label: posture name 'Climb' must be lower-case" in capsys.readouterr().err
    assert main(["simulate", "up:2", "--body", "nobody", "--output", str(out)]) == 64
    assert "the measured bodies are person1, person2, person3, person4" in capsys.readouterr().err


def test_missing_node_is_refused(
    tmp_path: Path, tiny_model: Path, enroll_logs: list[Path], capsys: pytest.CaptureFixture[str]
) -> None:
    # The belly node (6) was off while "up" was recorded: none of its pairs ever ranged.
    up = next(p for p in enroll_logs if p.stem == "up")
    no6 = tmp_path / "up.uwblog"
    with UwblogWriter(no6, open_uwblog(up).header) as w:
        for ln in open_uwblog(up).lines():
            if not re.match(r"^(6;\d|\d;6);", ln.text):
                w.write(ln.t, ln.text)
    logs = [no6 if p.stem == "up" else p for p in enroll_logs]
    rc = main(["enroll", "--base", str(tiny_model), "--output", str(tmp_path / "x.onnx"), *map(str, logs)])
    assert rc == EX_DATAERR
    err = capsys.readouterr().err
    assert "up.uwblog: node(s) 6 never ranged; the model needs nodes 2,3,4,5,6" in err


def test_a_recording_whose_first_time_is_damaged_enrolls(
    tmp_path: Path, tiny_model: Path, enroll_logs: list[Path], capsys: pytest.CaptureFixture[str]
) -> None:
    """A first time written in other digits (١٢.٥, which str.isdigit and float() take) lost the
    whole recording, and enroll blamed the radios ("node(s) 2,3,4,5,6 never ranged"): it is one
    bad record now."""
    up = next(p for p in enroll_logs if p.stem == "up")
    lines = up.read_text(encoding="utf-8").splitlines()
    first = next(i for i, ln in enumerate(lines) if not ln.startswith("#"))
    lines[first] = "١٢.٥\t" + lines[first].partition("\t")[2]
    damaged = tmp_path / "up.uwblog"
    damaged.write_text("\n".join(lines) + "\n", encoding="utf-8")
    logs = [damaged if p.stem == "up" else p for p in enroll_logs]
    rc = main(["enroll", "--base", str(tiny_model), "--output", str(tmp_path / "zoe.onnx"), *map(str, logs)])
    assert rc == 0, capsys.readouterr().err
    log = open_uwblog(damaged)
    assert len(list(log.lines())) == len(list(open_uwblog(up).lines())) - 1 and log.bad_records == 1


def test_recordings_of_two_wearers_need_a_name(
    tmp_path: Path, tiny_model: Path, enroll_logs: list[Path], capsys: pytest.CaptureFixture[str]
) -> None:
    other = _record(tmp_path / "bob", 1.0, seed=5, wearer="bob")[:1]
    rc = main(["enroll", "--base", str(tiny_model), "--output", str(tmp_path / "x.onnx"),
               *map(str, enroll_logs[1:]), *map(str, other)])
    assert rc == 64
    assert "name the wearer with --wearer (the recordings name bob, zoe)" in capsys.readouterr().err


# ---- the guided session ----------------------------------------------------------------------------


class _Wearer:
    """Plays the wearer on the other end of a pty: streams the TIERS lines of the posture the
    session's screen currently asks for, in real time. In the first attempt at ``drop_node_for``
    the lines of node 6 are all left out (a node whose battery died), so that recording is
    incomplete however fast or slow the feeding is; it is back for the second attempt."""

    def __init__(self, master: int, screen: io.StringIO, logs: dict[str, Path], drop_node_for: str) -> None:
        self.master = master
        self.screen = screen
        self.lines = {
            name: [(ln.t, ln.text) for ln in open_uwblog(p).lines()] for name, p in logs.items()
        }
        self.drop_node_for = drop_node_for
        os.set_blocking(master, False)

    def posture(self) -> str:
        found = re.findall(r"\[\d+/\d+\] (\w+)", self.screen.getvalue())
        return found[-1] if found else "standby"

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        start = loop.time()
        pos = dict.fromkeys(self.lines, 0)
        while True:
            await asyncio.sleep(0.02)
            name = self.posture()
            lines = self.lines[name]
            t0 = lines[0][0]
            elapsed = (loop.time() - start) % (lines[-1][0] - t0)
            i = pos[name]
            out = []
            if i >= len(lines) or lines[i][0] - t0 > elapsed + 0.1:
                i = 0  # wrapped round to the start of the recording
            while i < len(lines) and lines[i][0] - t0 <= elapsed:
                out.append(lines[i][1])
                i += 1
            pos[name] = i
            dropping = name == self.drop_node_for and self.screen.getvalue().count(f"hold {name}!") <= 1
            if dropping:
                out = [x for x in out if not re.match(r"^(6;\d|\d;6);", x)]
            with contextlib.suppress(BlockingIOError):
                os.read(self.master, 65536)  # the pty's echo until the port is opened raw
            if out:
                # A full pty buffer drops the lines, as a listener's USB link would; a blocking
                # write would stall the event loop the session runs on.
                with contextlib.suppress(BlockingIOError):
                    os.write(self.master, ("\n".join(out) + "\n").encode())


class _Keyboard:
    """The wearer at the keyboard: reads the last prompt on the screen and answers it. Enter
    everywhere (ready, accept, re-record an incomplete one), except one ``r`` the first time
    ``rerecord`` is offered for acceptance."""

    def __init__(self, screen: io.StringIO, rerecord: str) -> None:
        self.screen = screen
        self.rerecord = rerecord
        self.done = False

    def readline(self) -> str:
        text = self.screen.getvalue()
        posture = re.findall(r"\[\d+/\d+\] (\w+)", text)[-1]
        if posture == self.rerecord and not self.done and text.endswith("r + Enter to re-record: "):
            self.done = True
            return "r\n"
        return "\n"


async def test_guided_session_through_a_pty(tmp_path: Path, tiny_model: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import uwbposed.commands.enroll

    logs = {
        p.stem: p for p in _record(tmp_path / "feed", 8.0, seed=7, dropout_rate=0.0, banner=False)
    }
    # The feeder shares the session's event loop: on a loaded machine it falls behind and a
    # complete recording can come out at well under the 80 % the session asks for. A low bar keeps
    # re-records to the one recording made incomplete on purpose (node 6 gone: 0 frames).
    monkeypatch.setattr(uwbposed.commands.enroll, "SessionOptions",
                        functools.partial(uwbposed.commands.enroll.SessionOptions, min_fraction=0.3))
    master, slave = os.openpty()
    screen = io.StringIO()
    keyboard = _Keyboard(screen, rerecord="up")
    output = tmp_path / "models" / "zoe.onnx"
    args = build_parser().parse_args([
        "enroll", "--port", os.ttyname(slave), "--wearer", "zoe", "--output", str(output),
        "--seconds", "1.2", "--countdown", "0", "--base", str(tiny_model), *PTY_SERIAL,
    ])
    wearer = asyncio.create_task(_Wearer(master, screen, logs, drop_node_for="down").run())
    try:
        rc = await guided(args, keyboard, screen)
    finally:
        wearer.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await wearer
        os.close(master)
        os.close(slave)
    text = screen.getvalue()
    assert rc == 0, text
    assert "link ok" in text
    # Each posture's part of the screen: one "hold" per attempt, and each attempt but the last
    # was either incomplete (re-recorded on Enter) or re-recorded on request.
    parts = dict(re.findall(r"\[\d+/\d+\] (\w+)\n(.*?)(?=\n\[\d+/\d+\] |\Z)", text, re.S))
    assert sorted(parts) == sorted(POSTURES), text
    for posture, part in parts.items():
        incomplete = part.count("  only ")
        holds = part.count(f"hold {posture}!")
        assert holds == incomplete + (2 if posture == "up" else 1), (posture, part)
    assert parts["up"].count("r + Enter to re-record") == 2  # re-recorded once on request, then accepted
    # One Enter a posture: the first is asked for, after that the Enter that keeps a take starts
    # the next posture (so nine postures fit in a minute).
    assert text.count("then press Enter") == 1
    assert "Enter to accept and take the 'up' posture" in parts["standby"]
    # The dead node: nothing complete, and the hint names its pairs.
    m = re.search(r"only 0 of 18 expected frames \(0%\); weak pairs: ([\d\- ]+)\.", parts["down"])
    assert m and {"2-6", "3-6", "4-6", "5-6"} <= set(m.group(1).split()), parts["down"]
    assert text.count("hold up!") >= 2 and text.count("hold down!") >= 2
    folder = tmp_path / "models" / "zoe-recordings"
    assert sorted(p.stem for p in folder.glob("*.uwblog")) == sorted(POSTURES)
    for p in folder.glob("*.uwblog"):
        header = open_uwblog(p).header
        assert header["label"] == p.stem and header["wearer"] == "zoe"
    model = PostureModel.load(output)
    assert model.info.metadata["uwbposed.wearer"] == "zoe"
    assert json.loads(model.info.metadata["uwbposed.enrollment"])["recordings"] == [
        f"{p}.uwblog" for p in POSTURES
    ]


async def test_guided_session_stops_when_input_closes(tmp_path: Path, tiny_model: Path) -> None:
    logs = {p.stem: p for p in _record(tmp_path / "feed", 3.0, seed=8, banner=False)}
    master, slave = os.openpty()
    screen = io.StringIO()
    args = build_parser().parse_args([
        "enroll", "--port", os.ttyname(slave), "--wearer", "zoe", "--output", str(tmp_path / "z.onnx"),
        "--seconds", "1", "--countdown", "0.2", "--base", str(tiny_model), *PTY_SERIAL,
    ])
    wearer = asyncio.create_task(_Wearer(master, screen, logs, drop_node_for="").run())
    try:
        rc = await guided(args, io.StringIO("\nq\n"), screen)
    finally:
        wearer.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await wearer
        os.close(master)
        os.close(slave)
    assert rc == 1
    assert "enrollment aborted" in screen.getvalue()
    assert not (tmp_path / "z.onnx").exists()


def test_resolve_wearer(tiny_model: Path, tmp_path: Path, enroll_logs: list[Path]) -> None:
    from uwbposed.model import resolve_wearer

    base = PostureModel.load(tiny_model).info
    assert resolve_wearer(None, base) == (None, None)
    assert resolve_wearer("ann", base) == ("ann", None)
    out = tmp_path / "zoe.onnx"
    assert main(["enroll", "--base", str(tiny_model), "--output", str(out), *map(str, enroll_logs)]) == 0
    zoe = PostureModel.load(out).info
    assert resolve_wearer(None, zoe) == ("zoe", None)
    assert resolve_wearer("zoe", zoe) == ("zoe", None)
    wearer, warning = resolve_wearer("ann", zoe)
    assert wearer == "ann" and warning is not None and "enrolled for 'zoe'" in warning


def test_service_reports_the_enrolled_wearer(tmp_path: Path, tiny_model: Path, enroll_logs: list[Path],
                                             demo_log: Path) -> None:
    from uwbposed.config import parse_config
    from uwbposed.service import Service

    out = tmp_path / "zoe.onnx"
    assert main(["enroll", "--base", str(tiny_model), "--output", str(out), *map(str, enroll_logs)]) == 0
    model = PostureModel.load(out)
    plain = parse_config({"source": {"replay": str(demo_log)}})
    assert Service(plain, model=model).pipeline.wearer == "zoe"  # from the model's metadata
    named = parse_config({"source": {"replay": str(demo_log)}, "wearer": "ann"})
    assert Service(named, model=model).pipeline.wearer == "ann"  # the config wins (and it warns)
    assert Service(plain, model=PostureModel.load(tiny_model)).pipeline.wearer is None


def test_base_with_a_long_feature_window(tmp_path: Path, tiny_model: Path) -> None:
    """The enrolled model has its own one-frame features: recordings shorter than the base
    model's window (here 2 s) still enroll."""
    import onnx

    from uwbposed.features import FeatureSpec

    base = onnx.load(str(tiny_model))
    for prop in base.metadata_props:
        if prop.key == "uwbposed.feature_spec":
            prop.value = FeatureSpec(name="median", n_pairs=10, window=30).to_json()
    windowed = tmp_path / "windowed.onnx"
    onnx.save(base, str(windowed))
    assert PostureModel.load(windowed).info.spec.window == 30
    logs = _record(tmp_path / "short", 1.5, seed=3)
    out = tmp_path / "zoe.onnx"
    assert main(["enroll", "--base", str(windowed), "--output", str(out), *map(str, logs)]) == 0
    spec = PostureModel.load(out).info.spec
    assert (spec.name, spec.window) == ("raw", 1)


# -- a poor enrollment is refused, naming what to redo -------------------------------------------
def _all_standby(folder: Path, seconds: float = 4.0) -> list[Path]:
    """Nine "postures" that are all the wearer standing in standby, each under another label."""
    from uwbposed.devtools.simulate import Segment, simulate

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, label in enumerate(POSTURES):
        path = folder / f"{label}.uwblog"
        options = dataclasses.replace(NEW_WEARER, seed=700 + i, start=1000.0 + 10 * i)
        simulate([Segment("standby", seconds)], path, options, {"label": label, "wearer": "ann"})
        paths.append(path)
    return paths


def test_nine_standbys_are_refused_and_the_wearer_told_what_to_redo(
    tmp_path: Path, tiny_model: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    logs = _all_standby(tmp_path / "rec")
    out = tmp_path / "ann.onnx"
    rc = main(["enroll", "--base", str(tiny_model), "--output", str(out), *map(str, logs)])
    err = capsys.readouterr().err
    assert rc == EX_DATAERR and not out.exists(), err
    first, *rest = err.splitlines()
    assert first.startswith("error: the enrolled model mistakes the wearer's postures (self-check accuracy 0.")
    assert "model not written" in first
    assert any(re.match(r"  \w+ and \w+ cannot be told apart \(\d+% of \w+'s frames taken for \w+\)", x) for x in rest)
    redo = rest[-1]
    assert redo.startswith("redo: ") and "uwbposed record --port DEV --label " in redo and "--accept-poor" in redo
    assert str(tmp_path / "rec") in redo  # the file to record again
    # Asked for, it is written, and its card says how poor it is.
    rc = main(["enroll", "--base", str(tiny_model), "--output", str(out), "--accept-poor", *map(str, logs)])
    assert rc == 0 and out.exists()
    enrollment = json.loads(PostureModel.load(out).info.metadata["uwbposed.enrollment"])
    assert enrollment["self_check_accuracy"] < 0.85 and enrollment["self_check_confused"]


def test_poor_self_check_rules() -> None:
    from uwbposed.training.enrollment import MIN_SELF_CHECK, poor_self_check

    assert poor_self_check({"self_check_accuracy": None}) is None  # too short to check: not refused
    assert poor_self_check({"self_check_accuracy": 0.97, "self_check_confused": [],
                            "self_check_recall": {"up": 0.9, "down": 1.0}}) is None
    low = poor_self_check({"self_check_accuracy": MIN_SELF_CHECK - 0.01, "self_check_confused": [],
                           "self_check_recall": {"up": 0.5, "down": 1.0, "left": 0.8}})
    assert low is not None and low.redo == ("up", "left")
    confused = [["up", "down", 0.4], ["down", "up", 0.3]]
    pair = poor_self_check({"self_check_accuracy": 0.9, "self_check_confused": confused,
                            "self_check_recall": {"up": 0.6, "down": 0.7}})
    assert pair is not None and str(pair).count("cannot be told apart") == 1  # the pair once
    assert "up and down cannot be told apart (40% of up's frames taken for down)" in str(pair)
    assert pair.redo == ("up", "down")
    sub = next(a for a in build_parser()._actions if a.dest == "command").choices["enroll"]  # type: ignore[attr-defined]
    assert f"below {MIN_SELF_CHECK:g}" in sub.format_help().replace("\n", " ").replace("  ", " ")
