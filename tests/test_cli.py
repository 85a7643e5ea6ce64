"""The command line as a newcomer meets it: help with defaults and examples, --version, global
options after the command, replay with a robots-only config, the effective config, model info,
an extra that is not installed, a closed pipe, and record's live count."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import hashlib
import io
import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import structlog
import yaml
from structlog.testing import capture_logs

from tests.pty_helpers import FakeListener, tiers_lines
from uwbposed import __version__
from uwbposed.cli import build_parser, main
from uwbposed.cli.common import EX_PIPE
from uwbposed.commands.record import REDRAW_S, record
from uwbposed.config import load_config, parse_config
from uwbposed.exits import EX_CONFIG, EX_NOINPUT, EX_UNAVAILABLE
from uwbposed.model import DEFAULT_MODEL, PostureModel
from uwbposed.service import Service
from uwbposed.uwblog import open_uwblog

UWBPOSED = [sys.executable, "-m", "uwbposed"]


@pytest.fixture(autouse=True)
def _restore_logging() -> Iterator[None]:
    """Commands configure structlog for this process: put the defaults back after each test."""
    yield
    structlog.reset_defaults()


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    """The real CLI, in this process."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(list(args))
        except SystemExit as e:
            rc = int(e.code or 0)
    return subprocess.CompletedProcess(list(args), rc, out.getvalue(), err.getvalue())


def _parsers(parser: argparse.ArgumentParser, name: str = "uwbposed") -> Iterator[tuple[str, argparse.ArgumentParser]]:
    yield name, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub_name, sub in action.choices.items():
                yield from _parsers(sub, f"{name} {sub_name}")


def test_version() -> None:
    r = _run("--version")
    assert (r.returncode, r.stdout.strip()) == (0, f"uwbposed {__version__}")


def test_every_option_has_help_and_every_command_examples() -> None:
    for name, parser in _parsers(build_parser()):
        assert "examples:\n  uwbposed" in parser.format_help(), f"{name}: no examples in its help"
        formatter = parser._get_formatter()
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction | argparse._VersionAction | argparse._SubParsersAction):
                continue
            assert action.help, f"{name} {action.dest}: no help text"
            d = action.default
            if action.option_strings and not (d is None or d is False or d == "" or d is argparse.SUPPRESS):
                shown = formatter._get_help_string(action) or ""
                assert "default" in shown, f"{name} {action.dest}: its default is not said"
    help_text = dict(_parsers(build_parser()))["uwbposed record"].format_help()
    assert "(default: 115200)" in help_text and "(default: 7)" in help_text and "(default: O)" in help_text


def test_global_options_also_after_the_command(tmp_path: Path) -> None:
    cfg = str(tmp_path / "c.yaml")
    assert build_parser().parse_args(["run", "--config", cfg, "--log-level", "warning"]).log_level == "warning"
    assert build_parser().parse_args(["--log-level", "error", "run", "--config", cfg]).log_level == "error"
    args = build_parser().parse_args(["--log-format", "json", "run", "--config", cfg, "--log-level", "debug"])
    assert (args.log_format, args.log_level) == ("json", "debug")
    assert not hasattr(build_parser().parse_args(["run", "--config", cfg]), "log_level")


def _robots_only(tmp_path: Path, **root: Any) -> Path:
    cfg = tmp_path / "robots.yaml"
    cfg.write_text(yaml.safe_dump({"robots": [{"name": "c", "type": "console", "stream": "stderr"}], **root}))
    return cfg


def test_replay_with_a_config_of_robots_only(tmp_path: Path, demo_log: Path, tiny_model: Path) -> None:
    """The recording is the source: a config without ``source:`` does for a replay."""
    cfg = _robots_only(tmp_path, model=str(tiny_model))
    r = _run("replay", str(demo_log), "--config", str(cfg))
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stderr.strip().splitlines()[-1])["summary"]
    assert summary["frames"] > 0 and summary["commands"]["c"] > 0
    checked = _run("check-config", "--config", str(cfg), "--replay", str(demo_log))
    assert checked.returncode == 0, checked.stderr
    assert yaml.safe_load(checked.stdout)["source"]["replay"]["file"] == str(demo_log.resolve())
    # `run` still needs one, and is told what to do without it
    r = _run("check-config", "--config", str(cfg))
    assert r.returncode == 78 and r.stderr.count("\n") == 1, r.stderr
    assert r.stderr.startswith("config error: source: missing: say where the ranges come from")
    assert "--replay LOG" in r.stderr


def _tello_only(tmp_path: Path) -> Path:
    cfg = tmp_path / "robots.yaml"
    cfg.write_text(yaml.safe_dump({"robots": [{"name": "tello", "type": "tello", "host": "127.0.0.1", "port": 9,
                                               "state_port": None}]}))
    return cfg


def test_check_config_replays_a_network_robot_in_real_time_unless_told(tmp_path: Path, demo_log: Path) -> None:
    """The help's own example: a robots-only config of a drone, checked against a recording, as
    `replay` would run it (real time, since a drone takes commands only at their real rate)."""
    cfg = _tello_only(tmp_path)
    r = _run("check-config", "--config", str(cfg), "--replay", str(demo_log))
    assert r.returncode == 0, r.stderr
    assert yaml.safe_load(r.stdout)["source"]["replay"]["speed"] == 1.0
    r = _run("check-config", "--config", str(cfg), "--replay", str(demo_log), "--speed", "0.5")
    assert r.returncode == 0 and yaml.safe_load(r.stdout)["source"]["replay"]["speed"] == 0.5
    r = _run("check-config", "--config", str(cfg), "--replay", str(demo_log), "--speed", "0")
    assert r.returncode == 78 and "flat out (speed 0) would send robot 'tello' (tello)" in r.stderr
    # a console only replays flat out, as `replay` does
    r = _run("check-config", "--config", str(_robots_only(tmp_path)), "--replay", str(demo_log))
    assert r.returncode == 0 and yaml.safe_load(r.stdout)["source"]["replay"]["speed"] == 0.0
    # --speed is about a replay
    live = tmp_path / "live.yaml"
    live.write_text(yaml.safe_dump({"source": {"serial": {"port": "/dev/uwb-listener"}}}))
    r = _run("check-config", "--config", str(live), "--speed", "1")
    assert r.returncode == 64 and "--speed" in r.stderr and "--replay" in r.stderr


def test_replay_to_a_network_robot_defaults_to_real_time(tmp_path: Path, demo_log: Path) -> None:
    """Without --speed, `replay` with a drone in the config runs in real time (and says so)
    rather than refusing; asked for flat out, it refuses."""
    from uwbposed.cli.common import replay_speed

    cfg = load_config(_tello_only(tmp_path), replay=demo_log)
    assert replay_speed(None, cfg) == 1.0 and replay_speed(0.0, cfg) == 0.0
    console = load_config(_robots_only(tmp_path), replay=demo_log)
    assert replay_speed(None, console) == 0.0 and replay_speed(None, console, ui=True) == 1.0
    r = _run("replay", str(demo_log), "--config", str(_tello_only(tmp_path)), "--no-model", "--speed", "0")
    assert r.returncode == EX_CONFIG and "in bursts" in r.stderr


@pytest.mark.parametrize("command", [("replay",), ("demo", "--log")])
def test_replay_of_a_missing_file_is_one_clear_line(tmp_path: Path, command: tuple[str, ...]) -> None:
    r = _run(*command, str(tmp_path / "nosuch.uwblog"))
    assert r.returncode == EX_NOINPUT
    assert r.stderr == f"error: {tmp_path / 'nosuch.uwblog'}: cannot read the recording: No such file or directory\n"
    assert "Errno" not in r.stderr


def test_a_commands_own_option_is_not_taken_for_an_abbreviated_global_one(demo_log: Path) -> None:
    """`demo --log F` is demo's --log, not an ambiguous --log-format/--log-level."""
    args = build_parser().parse_args(["demo", "--log", str(demo_log)])
    assert args.log == demo_log


@pytest.mark.parametrize(("entry", "said"), [
    ({"robots": [{"name": "c", "type": "console", "maping": {}}]}, "robots.0.maping: Extra inputs are not "
                                                                    "permitted; did you mean `mapping`?"),
    ({"robots": [{"name": "t", "type": "tello", "hots": "1.2.3.4"}]}, "robots.0.hots: Extra inputs are not "
                                                                       "permitted; did you mean `host`?"),
    ({"robot": []}, "robot: Extra inputs are not permitted; did you mean `robots`?"),
    ({"posture": {"long_hold_ss": 1}}, "posture.long_hold_ss: Extra inputs are not permitted; did you mean "
                                       "`long_hold_s`?"),
    ({"source": {"serail": {"port": "/dev/x"}}}, "source.serail: Extra inputs are not permitted; did you mean "
                                                 "`serial`?"),
    ({"ui": {"xyzzy": 1}}, "ui.xyzzy: Extra inputs are not permitted\n"),  # nothing close: no guess
])
def test_a_typo_in_a_key_gets_the_field_it_is_closest_to(tmp_path: Path, demo_log: Path, entry: dict[str, Any],
                                                          said: str) -> None:
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump({"source": {"replay": str(demo_log)}} | entry))
    r = _run("check-config", "--config", str(cfg))
    assert r.returncode == 78 and f"config error: {said}" in r.stderr, r.stderr


def _with_metadata(src: Path, dst: Path, meta: dict[str, str]) -> Path:
    import onnx

    m = onnx.load(str(src))
    for key, value in meta.items():
        prop = m.metadata_props.add()
        prop.key, prop.value = key, value
    onnx.save(m, str(dst))
    return dst


def test_model_info_says_why_a_model_has_no_lowo_figures(tmp_path: Path, tiny_model: Path) -> None:
    def said(meta: dict[str, str]) -> str:
        path = _with_metadata(tiny_model, tmp_path / "m.onnx", meta)
        r = _run("model", "info", str(path))
        assert r.returncode == 0, r.stderr
        (line,) = [x for x in r.stdout.splitlines() if x.startswith("accuracy (LOWO)")]
        return line

    assert "trained on one wearer; it takes two or more" in said({"uwbposed.training_wearers": '["zoe"]'})
    assert "trained with --no-lowo" in said({"uwbposed.training_wearers": '["a", "b"]'})
    assert "an enrolled model" in said({"uwbposed.wearer": "zoe", "uwbposed.training_wearers": '["zoe"]'})
    assert "--no-lowo" not in said({})


def test_a_wearer_other_than_the_models_is_warned_about(tmp_path: Path, demo_log: Path, tiny_model: Path) -> None:
    """check-config says it in a line of its own on stderr (its stdout stays the YAML); run logs it."""
    zoe = _with_metadata(tiny_model, tmp_path / "zoe.onnx", {"uwbposed.wearer": "zoe"})
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump({"source": {"replay": {"file": str(demo_log), "speed": 1}}, "model": str(zoe),
                                   "wearer": "ann", "robots": [{"name": "c", "type": "console"}]}))
    r = _run("check-config", "--config", str(cfg))
    assert r.returncode == 0, r.stderr
    assert "warning: wearer: config wearer 'ann' but model zoe.onnx is enrolled for 'zoe'" in r.stderr
    assert yaml.safe_load(r.stdout)["wearer"] == "ann"  # the warning is not in the YAML
    structlog.reset_defaults()  # check-config logged errors only
    with capture_logs() as logs:
        Service(load_config(cfg))  # as `run` makes it
    assert [e for e in logs if e["event"] == "wearer_mismatch"]
    cfg.write_text(yaml.safe_dump({"source": {"replay": str(demo_log)}, "model": str(zoe), "wearer": "zoe"}))
    assert "warning" not in _run("check-config", "--config", str(cfg)).stderr


def test_a_turtlebot_is_not_warned_about_the_drones_postures(tmp_path: Path, demo_log: Path) -> None:
    cfg = tmp_path / "c.yaml"
    robots = [{"name": "bot", "type": "turtlebot4", "connect": ["tcp/127.0.0.1:9"]}]
    cfg.write_text(yaml.safe_dump({"source": {"replay": {"file": str(demo_log), "speed": 1}}, "robots": robots}))
    r = _run("check-config", "--config", str(cfg))
    assert r.returncode == 0 and "warning" not in r.stderr, r.stderr
    assert Service(load_config(cfg)).unmapped_classes() == []


def test_check_config_prints_what_the_daemon_will_run(tmp_path: Path, demo_log: Path) -> None:
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump({
        "source": {"replay": {"file": str(demo_log), "speed": 1}},
            "ui": {"listen": "0.0.0.0:8080", "token": "s3cret-token"},
        "robots": [{"name": "t", "type": "tello", "mapping": {"up": "down"}}]}))
    r = _run("check-config", "--config", str(cfg))
    assert r.returncode == 0, r.stderr
    eff = yaml.safe_load(r.stdout)
    info = PostureModel.load(DEFAULT_MODEL).info
    assert eff["model"] == str(DEFAULT_MODEL) and eff["nodes"] == list(info.nodes)
    assert eff["robots"][0]["mapping"]["up"] == "down"  # the config's, over the backend's defaults ...
    assert eff["robots"][0]["mapping"]["standby"] == "hover" and eff["robots"][0]["mapping"]["land"] == "land"
    assert eff["ui"]["token"] == "***" and "s3cret" not in r.stdout


def test_model_info_of_the_bundled_model() -> None:
    r = _run("model", "info")
    assert r.returncode == 0, r.stderr
    sha = hashlib.sha256(DEFAULT_MODEL.read_bytes()).hexdigest()
    info = PostureModel.load(DEFAULT_MODEL).info
    assert sha in r.stdout and str(DEFAULT_MODEL) in r.stdout and f"{DEFAULT_MODEL.stat().st_size:,} bytes" in r.stdout
    assert ", ".join(info.classes) in r.stdout and " ".join(f"{a}-{b}" for a, b in info.pairs) in r.stdout
    lowo = json.loads(info.metadata["uwbposed.lowo"])
    assert ", ".join(json.loads(info.metadata["uwbposed.training_wearers"])) in r.stdout
    assert f"mean {lowo['mean_accuracy']:.3f}" in r.stdout
    d = json.loads(_run("model", "info", "--json").stdout)
    assert d["sha256"] == sha and d["classes"] == list(info.classes)
    assert d["features"]["window_frames"] == info.spec.window
    assert d["leave_one_wearer_out"]["mean_accuracy"] > 0.5


def test_model_info_of_a_bad_file_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not onnx")
    # The one mapping of uwbposed.exits: a model that cannot run 78, one that is not there 66.
    for path, code in ((bad, EX_CONFIG), (tmp_path / "missing.onnx", EX_NOINPUT)):
        r = _run("model", "info", str(path))
        assert r.returncode == code and len(r.stderr.strip().splitlines()) == 1 and str(path) in r.stderr


def test_train_needs_an_output() -> None:
    r = _run("train", "--data", "x")
    assert r.returncode == 2 and "--output" in r.stderr


def test_a_missing_extra_is_named(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "sklearn" else real(name, *a))
    for argv in (["train", "--data", "x", "--output", "m.onnx"], ["enroll", "--output", "m.onnx", "r.uwblog"],
                 ["evaluate", "--data", "x"], ["bench"]):
        r = _run(*argv)
        assert r.returncode == EX_UNAVAILABLE, argv
        assert r.stderr == (f"error: `uwbposed {argv[0]}` needs the train extra (sklearn not installed): "
                            "pip install 'uwbposed[train]'\n")


def test_replay_into_a_closed_pipe_stops_quietly(demo_log: Path) -> None:
    """``uwbposed replay LOG --jsonl - | head -1``: no BrokenPipeError, the shell's SIGPIPE code."""
    proc = subprocess.Popen([*UWBPOSED, "replay", str(demo_log), "--jsonl", "-"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stderr is not None
    first = proc.stdout.readline()
    proc.stdout.close()  # what head does after its line
    err = proc.stderr.read()
    assert proc.wait(timeout=120) == EX_PIPE
    assert "t" in json.loads(first)
    assert "Traceback" not in err and "BrokenPipe" not in err and '"summary"' not in err


def test_the_daemon_says_which_model_it_runs(demo_log: Path) -> None:
    cfg = parse_config({"source": {"replay": str(demo_log)}})
    service = Service(cfg)
    sha = hashlib.sha256(DEFAULT_MODEL.read_bytes()).hexdigest()
    want = {"path": str(DEFAULT_MODEL), "sha256": sha, "classes": list(service.model.info.classes)}  # type: ignore[union-attr]
    with capture_logs() as logs:
        assert asyncio.run(service.run()) == 0
    start = [e for e in logs if e["event"] == "starting"]
    assert len(start) == 1 and start[0]["model"] == want and start[0]["version"] == __version__
    status = service.status()
    assert status["model"] == want and status["version"] == __version__


async def test_records_live_count_redraws_a_few_times_a_second(tmp_path: Path) -> None:
    """At the firmware's ~230 lines/s the count is redrawn every REDRAW_S, not at every read."""
    lis = FakeListener(tmp_path / "uwb")
    out_path = tmp_path / "rec.uwblog"
    args = argparse.Namespace(port=str(lis.link), baudrate=115200, bytesize=8, parity="N", stopbits=1,
                              gate_port=None, label="up", wearer="zoe", duration=1.5, output=out_path)
    screen = io.StringIO()
    lines = [text for _, text in tiers_lines("up:3")]

    async def feed() -> None:
        for i in range(0, len(lines), 2):
            lis.write("".join(f"{t}\r\n" for t in lines[i:i + 2]).encode())
            await asyncio.sleep(0.005)  # reads of a line or two, as a live port gives them

    started = time.monotonic()
    feeder = asyncio.create_task(feed())
    try:
        assert await record(args, screen) == 0
    finally:
        feeder.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await feeder
        lis.unplug()
    elapsed = time.monotonic() - started
    written = len(list(open_uwblog(out_path).lines()))
    draws = screen.getvalue().count("\r")
    assert written > 50  # many reads happened ...
    assert 1 <= draws <= elapsed / REDRAW_S + 2  # ... and the count was drawn a few times a second
    assert f"lines {written}" in screen.getvalue()  # the last draw is the final count



def test_the_daemon_imports_nothing_of_the_train_extra(demo_log: Path, tmp_path: Path) -> None:
    """What a lean install (no ``[train]``) runs: replay, run, check-config, model info, simulate."""
    cfg = _robots_only(tmp_path)
    code = ("import sys; from uwbposed.cli import main; "
            f"assert main(['replay', {str(demo_log)!r}, '--config', {str(cfg)!r}]) == 0; "
            f"assert main(['check-config', '--config', {str(cfg)!r}, '--replay', {str(demo_log)!r}]) == 0; "
            f"assert main(['model', 'info']) == 0; "
            f"assert main(['simulate', 'up:1', '--output', {str(tmp_path / 's.uwblog')!r}]) == 0; "
            "print(sorted(m for m in ('sklearn', 'skl2onnx', 'onnx', 'matplotlib', 'tqdm', 'scipy') "
            "if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "[]"


def test_no_help_or_card_names_a_folder_of_the_machine_that_made_them() -> None:
    """The recordings are named by where a user gets them; a card records `--data DATA`."""
    from uwbposed.cli.common import recorded_command

    for name, parser in _parsers(build_parser()):
        assert "shared/datasets" not in parser.format_help(), name
    for name in ("train", "evaluate", "evaluate-enrollment"):
        assert "UWB-based-posture-recognition" in dict(_parsers(build_parser()))[f"uwbposed {name}"].format_help()
    assert recorded_command(["train", "--data", "../x/uwb-posture", "--output", "m.onnx"]) == \
        "uwbposed train --data DATA --output m.onnx"
    assert recorded_command(["evaluate", "--data=/home/me/d", "--quick"]) == "uwbposed evaluate --data=DATA --quick"
    repo = Path(__file__).resolve().parent.parent
    for card in (repo / "models").rglob("*"):
        if card.suffix in (".md", ".json"):
            assert "shared/datasets" not in card.read_text(), card
