"""A user's own postures: labelled recordings the tests make (simulated bodies, a new class made
by relabelling another posture's geometry), trained, carried in the ONNX metadata, mapped in a
config, and flown on the stand-in Tello over real UDP; mappings checked against the model."""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
from pathlib import Path
from typing import Any, ClassVar

import pytest
import yaml

from tests.test_config import _run, _write
from uwbposed.cli import main
from uwbposed.clock import VirtualClock, settle
from uwbposed.config import ConfigError, parse_config
from uwbposed.devtools.simulate import SimOptions, parse_script, simulate, truth_from_header
from uwbposed.devtools.standins import StandInTello
from uwbposed.model import PostureModel
from uwbposed.robots.base import ActionKind
from uwbposed.robots.console import ConsoleConfig, ConsoleRobot
from uwbposed.robots.runner import PostureMailbox, RobotRunner
from uwbposed.robots.tello import TelloRobot
from uwbposed.robots.zenoh_posture import ZenohPostureConfig, ZenohPostureRobot
from uwbposed.service import Service
from uwbposed.types import Posture, check_class_name
from uwbposed.uwblog import open_uwblog

# The vocabulary: five classes, two the project never heard of, each recorded with the simulated
# geometry of one of the nine (the simulator knows only those bodies).
VOCABULARY = {"standby": "standby", "takeoff": "takeoff", "climb": "up", "spin": "left", "land": "land"}
CLASSES = ("standby", "takeoff", "land", "climb", "spin")  # the paper's in its order, then the rest by name
MAPPING = {"climb": "up", "spin": "flip_left"}


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two wearers' labelled recordings, <root>/<wearer>/<label>.uwblog, as `collect` lays them out."""
    root = tmp_path_factory.mktemp("vocabulary") / "rec"
    for w, (wearer, body) in enumerate((("ann", "person1"), ("ben", "person3"))):
        for p, (label, geometry) in enumerate(VOCABULARY.items()):
            argv = ["simulate", f"{geometry}:6", "--label", label, "--wearer", wearer, "--body", body,
                    "--seed", str(10 * w + p), "--output", str(root / wearer / f"{label}.uwblog")]
            assert main(argv) == 0
    return root


@pytest.fixture(scope="module")
def model(recordings: Path) -> Path:
    out = recordings.parent / "mine.onnx"
    assert main(["train", "--data", str(recordings), "--model", "svm-paper", "--output", str(out)]) == 0
    return out


def tello_config(tmp_path: Path, model: Path, mapping: dict[str, str], **extra: Any) -> Path:
    robot = {"name": "t", "type": "tello", "local_port": 0, "host": "127.0.0.1", "port": 8889, "state_port": None,
             "mapping": mapping, **extra}
    log = tmp_path / "x.uwblog"
    log.write_text("# uwbposed-log 1\n")
    source = {"replay": {"file": str(log), "speed": 1}}  # a real-time replay: a Tello may be driven
    return _write(tmp_path, {"source": source, "model": str(model), "robots": [robot]})


def test_the_classes_come_from_the_labels_into_the_metadata(model: Path, capsys: pytest.CaptureFixture[str]) -> None:
    info = PostureModel.load(model).info
    assert info.classes == CLASSES
    assert json.loads(info.metadata["uwbposed.classes"]) == list(CLASSES)
    assert main(["model", "info", str(model), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["classes"] == list(CLASSES)


def test_check_config_maps_the_new_classes_and_gives_manoeuvres_the_long_hold(tmp_path: Path, model: Path) -> None:
    r = _run("check-config", "--config", str(tello_config(tmp_path, model, MAPPING)))
    assert r.returncode == 0, r.stderr
    assert "warning" not in r.stderr  # every class is mapped
    eff = yaml.safe_load(r.stdout)
    # The Tello's defaults for the classes the model has, and ours on top; none for up, left...
    assert eff["robots"][0]["mapping"] == {"standby": "hover", "takeoff": "takeoff", "land": "land",
                                           "climb": "up", "spin": "flip_left"}
    # The long hold follows the action: takeoff, land and the flip are manoeuvres (ONCE).
    assert eff["posture"]["long_hold"] == ["land", "spin", "takeoff"]
    assert eff["robots"][0]["confirm_s"] == {"emergency": 1.5}

    explicit = yaml.safe_load(tello_config(tmp_path, model, MAPPING).read_text()) | {"posture": {"long_hold": ["land"]}}
    r = _run("check-config", "--config", str(_write(tmp_path, explicit)))
    assert r.returncode == 0, r.stderr
    assert yaml.safe_load(r.stdout)["posture"]["long_hold"] == ["land"]  # the config's own, when given
    r = _run("check-config", "--config", str(_write(tmp_path, explicit | {"posture": {"long_hold": ["up"]}})))
    assert r.returncode == 78
    assert r.stderr.startswith("config error: posture.long_hold: names posture(s) up the model mine.onnx cannot "
                               "recognise"), r.stderr


def test_a_mapping_of_a_class_the_model_lacks_is_refused(tmp_path: Path, model: Path) -> None:
    r = _run("check-config", "--config", str(tello_config(tmp_path, model, {"climb": "up", "up": "up"})))
    assert r.returncode == 78
    assert r.stderr == ("config error: robots.0.mapping: names posture(s) up the model cannot recognise "
                        "(it knows standby, takeoff, land, climb, spin); model mine.onnx\n")


def test_an_unmapped_class_is_warned_about(tmp_path: Path, model: Path) -> None:
    r = _run("check-config", "--config", str(tello_config(tmp_path, model, {"climb": "up"})))
    assert r.returncode == 0, r.stderr
    assert "warning: no robot maps the model's class(es) spin: they hold every robot still" in r.stderr


async def test_the_new_classes_fly_the_stand_in_tello(tmp_path: Path, model: Path) -> None:
    """A session of the wearer's, through the trained model and the mapping to a stand-in Tello on
    real UDP: climb climbs (rc up), spin flips left once (a manoeuvre: after the long hold)."""
    log = tmp_path / "session.uwblog"
    script = "standby:3,takeoff:3,standby:2,up:3,standby:2,left:3,standby:2,land:3,standby:2"
    simulate(parse_script(script), log, SimOptions(seed=99, body="person1"))
    truth = {s["posture"]: s for s in truth_from_header(open_uwblog(log).header)}
    async with StandInTello() as drone:
        robot = {"name": "t", "type": "tello", "local_port": 0, "host": drone.host, "port": drone.port,
                 "state_port": None, "mapping": MAPPING}
        cfg = parse_config({"source": {"replay": str(log)}, "model": str(model), "robots": [robot]})
        out = io.StringIO()
        svc = Service(cfg, jsonl=out, speed=20.0)
        assert await svc.run() == 0
    rows = [json.loads(x) for x in out.getvalue().splitlines()]
    assert {r["posture"] for r in rows if "posture" in r} >= {"climb", "spin", "takeoff", "land"}
    sent = [r for r in rows if r.get("robot") == "t"]
    assert [r["command"] for r in sent] == drone.commands()
    manoeuvres = [c for c in drone.commands() if not c.startswith("rc")]
    assert manoeuvres == ["command", "takeoff", "flip l", "land"]
    (flip_t,) = [r["t"] for r in sent if r["command"] == "flip l"]
    assert truth["left"]["start"] + 0.8 <= flip_t < truth["left"]["end"]  # the long hold first
    climbs = [r["t"] for r in sent if r["command"].startswith("rc") and int(r["command"].split()[3]) > 0]
    assert climbs and all(truth["up"]["start"] <= t <= truth["up"]["end"] + 1.5 for t in climbs)
    assert not [c for c in drone.commands("rc") if c.split()[1] != "0"]  # no left/right rc: spin is not left
    assert svc.status()["robots"]["t"]["errors"] == 0


def test_default_mappings_take_what_a_smaller_model_has(tmp_path: Path, model: Path) -> None:
    """The built-in mappings on a model of five classes: the defaults it lacks are left out, its
    classes no robot maps hold every robot still."""
    (tmp_path / "x.uwblog").write_text("# uwbposed-log 1\n")
    cfg = parse_config({"source": {"replay": "x.uwblog"}, "model": str(model),
                        "robots": [{"name": "t", "type": "tello"}, {"name": "c", "type": "console"}]}, tmp_path)
    svc = Service(cfg)
    assert svc.runners[0].mapping == {"standby": "hover", "takeoff": "takeoff", "land": "land"}
    assert svc.unmapped_classes() == ["climb", "spin"]
    assert svc.pipeline.debouncer.long_hold == {"takeoff", "land"}
    assert svc.runners[0].desired(0.0) == "hover"  # before any posture


# -- the mechanisms, on their own -----------------------------------------------------------------

@pytest.mark.parametrize(("name", "ok"), [
    ("climb", True), ("yaw_left", True), ("a" * 32, True), ("a1", True),
    ("Climb", False), ("1up", False), ("", False), ("a" * 33, False), ("yaw-left", False), ("unsure", False),
    ("sp ace", False), ("../x", False),
])
def test_class_names(name: str, ok: bool) -> None:
    if ok:
        assert check_class_name(name) == name
    else:
        with pytest.raises(ValueError, match="posture name"):
            check_class_name(name)


def test_a_follower_maps_a_remote_wearers_own_classes() -> None:
    """No model here (the postures come from another daemon): a class name of any valid shape can
    be mapped, and the posture stream relays whatever classes it is mapped."""
    cfg = parse_config({"source": {"zenoh": {"connect": ["tcp/127.0.0.1:7447"], "wearer": "ann"}},
                        "robots": [{"name": "c", "type": "console", "mapping": {"climb": "up"}}]})
    svc = Service(cfg)
    assert svc.model is None and svc.runners[0].mapping["climb"] == "up"
    assert "climb" in svc.vocabulary()
    endpoint = {"connect": ["tcp/127.0.0.1:7447"]}
    relay = ZenohPostureConfig(name="z", mapping={"climb": "climb"}, **endpoint)
    assert ZenohPostureRobot.validate_mapping(relay)["climb"] == "climb"
    assert ZenohPostureRobot.validate_mapping(ZenohPostureConfig(name="z", **endpoint), ("standby", "climb")) == {
        "standby": "standby", "climb": "climb"}


class _Panicky(ConsoleRobot):
    """The console with an emergency stop that needs a confirmation hold, like the Tello's."""

    ACTIONS: ClassVar[dict[str, ActionKind]] = {**ConsoleRobot.ACTIONS, "emergency": ActionKind.ONCE}
    CONFIRM_S: ClassVar[dict[str, float]] = {"emergency": 1.5}


async def test_an_emergency_needs_its_confirmation_hold_unbroken() -> None:
    """``panic`` maps to emergency: held 1.2 s, then a moment unsure, then held again: it goes out
    1.5 s after the posture came back, not before, and once."""
    clock = VirtualClock(1000.0)
    sent: list[tuple[float, str]] = []
    robot = _Panicky(ConsoleConfig(name="c", mapping={"panic": "emergency"}, stream="stderr"),
                     lambda c: sent.append((clock.now(), c)))
    mailbox = PostureMailbox()
    runner = RobotRunner(robot, clock, mailbox, ("standby", "panic"))
    task = asyncio.create_task(runner.run())
    back = 1000.0 + 21 / 15  # the posture is back at frame 21
    try:
        for k in range(1, 80):  # 5.2 s of frames at 15 Hz
            t = 1000.0 + k / 15
            state = "panic" if k <= 18 or k >= 21 else None  # 1.2 s, 2 frames unsure, then on
            await clock.advance(t)
            mailbox.put(Posture(t, state, "panic", 0.95), t)
            await settle()
    finally:
        mailbox.stop()
        with contextlib.suppress(asyncio.CancelledError):
            await asyncio.wait_for(task, 1.0)
    emergencies = [tt for tt, c in sent if c == "emergency"]
    assert len(emergencies) == 1
    assert back + 1.5 - 1e-6 <= emergencies[0] <= back + 1.5 + 1 / 15 + 1e-6
    assert all(c == "hold" for tt, c in sent if tt < emergencies[0])


def test_an_emergency_is_never_a_fail_safe_nor_confirmed_less() -> None:
    base = {"source": {"replay": "x.uwblog"}}
    tello = {"name": "t", "type": "tello"}
    with pytest.raises(ConfigError) as e:
        parse_config(base | {"robots": [tello | {"stall_action": "emergency"}]})
    assert "robots.0.mapping: emergency needs a confirmation hold, so it cannot be a stall_action or " \
        "shutdown_action" in e.value.errors
    with pytest.raises(ConfigError) as e:
        parse_config(base | {"robots": [tello | {"confirm_s": {"emergency": 0.5}}]})
    assert "robots.0.confirm_s: emergency (0.5 s) below the backend's least (emergency 1.5 s)" in e.value.errors
    assert TelloRobot.confirm_holds(TelloRobot.Config(name="t", confirm_s={"emergency": 3.0})) == {"emergency": 3.0}


async def test_a_flip_waits_for_the_air_and_pauses_the_rc_stream() -> None:
    from uwbposed.robots.tello import TelloConfig

    async with StandInTello() as drone:
        robot = TelloRobot(TelloConfig(name="t", host=drone.host, port=drone.port, state_port=None,
                                       rc_drain_s=0.05), lambda _c: None)
        await robot.connect()
        try:
            await robot.perform("flip_left", None, False)  # on the ground: not sent
            assert drone.commands("flip") == []
            await robot.perform("takeoff", None, False)
            await robot.perform("up", None, False)
            await robot.perform("flip_back", None, False)
            assert drone.commands()[-2:] == ["rc 0 0 40 0", "flip b"]
            gap = drone.received[-1].t - drone.received[-2].t
            assert gap >= 0.05 - 1e-3  # the rc drain before the manoeuvre
            assert robot.flight == "flying"
        finally:
            await robot.close()


@pytest.mark.parametrize(("classes", "words"), [
    (["standby", "Climb"], "uwbposed.classes: posture name 'Climb' must be lower-case"),
    (["standby", "climb", "climb"], "uwbposed.classes names a class twice"),
])
def test_a_model_whose_classes_are_no_class_names_is_refused(tmp_path: Path, model: Path, classes: list[str],
                                                             words: str) -> None:
    from tests.test_config import _relabelled
    from uwbposed.model import ModelError

    bad = _relabelled(model, tmp_path / "bad.onnx", "uwbposed.classes", classes)
    with pytest.raises(ModelError, match=words):
        PostureModel.load(bad)
