"""The Tello backend against the stand-in drone: real UDP on 127.0.0.1, a real ONNX model."""

from __future__ import annotations

import asyncio
import io
import itertools
import json
import socket
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from structlog.testing import capture_logs

from tests.helpers import eventually
from uwbposed.config import ConfigError, load_config, parse_config
from uwbposed.devtools.simulate import SimOptions, parse_script, simulate, truth_from_header
from uwbposed.devtools.standins import StandInTello, free_udp_port
from uwbposed.model import PostureModel
from uwbposed.robots.base import RobotError
from uwbposed.robots.tello import TelloConfig, TelloRobot, is_ok, parse_state, rc_command
from uwbposed.service import Service
from uwbposed.uwblog import open_uwblog

SPEED = 20.0  # replay at 20x: robots run on the log's clock, the UDP link on the wall clock
FAST = {"answer_timeout_s": 0.2, "reconnect_min_s": 0.05, "reconnect_max_s": 0.2}


def tello(drone: StandInTello, name: str = "t", **extra: Any) -> dict[str, Any]:
    return {"name": name, "type": "tello", "local_port": 0, "host": drone.host, "port": drone.port, "state_port": None,
            **extra}


async def replay(log: Path, model: Path, robots: list[dict[str, Any]],
                 speed: float = SPEED) -> tuple[Service, list[dict[str, Any]]]:
    cfg = parse_config({"source": {"replay": str(log)}, "robots": robots})
    out = io.StringIO()
    svc = Service(cfg, jsonl=out, model=PostureModel.load(model), speed=speed)
    assert await svc.run() == 0
    return svc, [json.loads(x) for x in out.getvalue().splitlines()]


def commands(rows: list[dict[str, Any]], robot: str) -> list[dict[str, Any]]:
    return [r for r in rows if r.get("robot") == robot]


def segment(log: Path, posture: str) -> dict[str, Any]:
    (seg,) = [s for s in truth_from_header(open_uwblog(log).header) if s["posture"] == posture]
    return seg


def rc_values(text: str) -> tuple[int, ...]:
    word, *vals = text.split()
    assert word == "rc" and len(vals) == 4, text
    return tuple(int(v) for v in vals)


@pytest.fixture(scope="module")
def short_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("tello") / "short.uwblog"
    simulate(parse_script("standby:3,takeoff:3,standby:2,up:2,standby:2,land:3,standby:2"), path, SimOptions(seed=5))
    return path


# -- the full replay -------------------------------------------------------------------------
async def test_full_replay_flies_the_script(demo_log: Path, tiny_model: Path) -> None:
    async with StandInTello() as drone:
        svc, rows = await replay(demo_log, tiny_model, [tello(drone)])
    sent = commands(rows, "t")
    # What the jsonl says was sent is exactly what the drone received, in order.
    assert [r["command"] for r in sent] == drone.commands()
    assert drone.commands()[0] == "command"
    assert drone.commands("takeoff") == ["takeoff"]
    assert drone.commands("land") == ["land"]
    (takeoff_t,) = [r["t"] for r in sent if r["command"] == "takeoff"]
    (land_t,) = [r["t"] for r in sent if r["command"] == "land"]
    for t, posture in ((takeoff_t, "takeoff"), (land_t, "land")):
        seg = segment(demo_log, posture)
        assert seg["start"] <= t < seg["end"]
    # Climbing rc during up, and only then.
    up = segment(demo_log, "up")
    climbs = [r["t"] for r in sent if r["command"].startswith("rc") and rc_values(r["command"])[2] > 0]
    # The exit lags the segment end by the transition and the hysteresis (k_exit of n frames).
    assert climbs and all(up["start"] <= t <= up["end"] + 1.5 for t in climbs)
    assert any(rc_values(r["command"]) == (0, 0, 40, 0) for r in sent if up["start"] <= r["t"] < up["end"])
    # Every rc value in range; every datagram is a known SDK command.
    for text in drone.commands():
        if text.startswith("rc"):
            assert all(-100 <= v <= 100 for v in rc_values(text))
        else:
            assert text in ("command", "takeoff", "land")
    # Keepalive: never 5 s of log time without a datagram, takeoff and land included.
    times = [r["t"] for r in sent]
    assert max(b - a for a, b in itertools.pairwise(times)) < 5.0
    assert times[-1] - times[0] > 30.0
    st = svc.status()["robots"]["t"]
    assert st["errors"] == 0 and st["flight"] == "landed"


# -- a drone that refuses or is not there ----------------------------------------------------
async def test_takeoff_refused_is_reported_and_never_resent(short_log: Path, tiny_model: Path) -> None:
    async with StandInTello(answers={"takeoff": "error No valid imu"}) as drone:
        with capture_logs() as logs:
            svc, rows = await replay(short_log, tiny_model, [tello(drone)])
    assert drone.commands("takeoff") == ["takeoff"]
    st = svc.status()["robots"]["t"]
    assert st["errors"] == 1 and st["connected"]
    assert "'error No valid imu'" in st["last_error"] and "'takeoff'" in st["last_error"]
    refused = [e for e in logs if e["event"] == "robot_refused"]
    assert len(refused) == 1 and refused[0]["log_level"] == "warning"
    # Still landed, so land was not sent; the daemon kept streaming to the end.
    assert st["flight"] == "landed" and drone.commands("land") == []
    times = [r["t"] for r in commands(rows, "t")]
    assert times[-1] - times[0] > 12.0


async def test_mute_drone_is_retried_and_others_still_run(short_log: Path, tiny_model: Path) -> None:
    async with StandInTello(respond=False) as drone:
        svc, rows = await replay(short_log, tiny_model, [tello(drone, **FAST), {"name": "c", "type": "console"}])
    # connect() was retried with backoff, never got further than `command`.
    assert len(drone.commands("command")) >= 2
    assert set(drone.commands()) == {"command"}
    st = svc.status()["robots"]["t"]
    assert not st["connected"] and "TimeoutError" in st["last_error"]
    console = [r["command"] for r in commands(rows, "c")]
    assert console.count("takeoff") == 1 and console.count("land") == 1


async def test_drone_not_listening_is_refused_fast() -> None:
    async with StandInTello() as drone:
        port = drone.port
    robot = TelloRobot(TelloConfig(name="t", host="127.0.0.1", port=port, state_port=None), lambda _: None)
    # 127.0.0.1 answers with ICMP port unreachable: reported as a refused link, not a long wait.
    with pytest.raises(ConnectionError):
        await robot.connect()
    await robot.close()


async def test_a_mute_second_tello_does_not_slow_the_first(short_log: Path, tiny_model: Path) -> None:
    async with StandInTello() as drone:
        _, alone = await replay(short_log, tiny_model, [tello(drone)])
    async with StandInTello() as drone, StandInTello(respond=False) as mute:
        svc, paired = await replay(short_log, tiny_model, [tello(drone), tello(mute, "mute", **FAST)])
    assert len(mute.commands("command")) >= 2 and not svc.status()["robots"]["mute"]["connected"]
    a, b = commands(alone, "t"), commands(paired, "t")

    def runs(rows: list[dict[str, Any]]) -> list[str]:
        texts = [r["command"] for r in rows]
        return [x for i, x in enumerate(texts) if i == 0 or texts[i - 1] != x]

    assert runs(a) == runs(b)
    assert abs(len(a) - len(b)) <= 0.05 * len(a)
    for cmd in ("takeoff", "land"):
        (ta,) = [r["t"] for r in a if r["command"] == cmd]
        (tb,) = [r["t"] for r in b if r["command"] == cmd]
        assert abs(ta - tb) < 0.5  # log time; the frame that entered the posture is the same


# -- state stream ----------------------------------------------------------------------------
async def test_state_stream_shows_in_the_status(short_log: Path, tiny_model: Path) -> None:
    port = free_udp_port()
    async with StandInTello(state_port=port, battery=64) as drone:
        svc, _ = await replay(short_log, tiny_model, [tello(drone, state_port=port)], speed=16.0)
    st = svc.status()["robots"]["t"]
    assert st["battery"] == 64 and st["height_cm"] in (0, 80) and st["tof_cm"] in (10, 90)
    assert st["state_packets"] >= 5 and st["state_age_s"] is not None


async def test_silent_state_stream_means_the_link_is_lost() -> None:
    port = free_udp_port()
    async with StandInTello(state_port=port, state_rate_hz=50) as drone:
        cfg = TelloConfig(name="t", host=drone.host, port=drone.port, state_port=port, state_timeout_s=1.0)
        robot = TelloRobot(cfg, lambda _: None)
        await robot.connect()
        await eventually(lambda: robot.state_packets >= 2)  # the stand-in streams at 50 Hz
        await robot.perform("hover", None, True)
        drone.send_state = False
        await asyncio.sleep(1.5)  # longer than state_timeout_s, however loaded the machine
        # rc gets no answer: only the silence of the state stream tells the drone is gone.
        with pytest.raises(ConnectionError, match="no state from the drone"):
            await robot.perform("hover", None, True)
        await robot.close()


def test_parse_state_sdk13_and_edu() -> None:
    sdk13 = ("pitch:0;roll:-1;yaw:12;vgx:0;vgy:0;vgz:0;templ:60;temph:62;tof:95;h:80;bat:71;baro:121.34;"
             "time:9;agx:-3.00;agy:1.00;agz:-999.00;\r\n")
    s = parse_state(sdk13)
    assert s["bat"] == 71 and s["h"] == 80 and s["tof"] == 95 and s["time"] == 9 and s["baro"] == 121.34
    edu = parse_state("mid:-1;x:0;y:0;z:0;mpry:0,0,0;" + sdk13)
    assert edu["mid"] == -1 and edu["mpry"] == "0,0,0" and edu["bat"] == 71
    assert parse_state("garbage\r\n") == {} and parse_state("") == {}


# -- the backend on its own ------------------------------------------------------------------
async def connected(drone: StandInTello, sent: list[str], **extra: Any) -> TelloRobot:
    extra.setdefault("local_port", 0)  # not 8889: tests run side by side on one host
    cfg = TelloConfig(name="t", host=drone.host, port=drone.port, state_port=None, **extra)
    robot = TelloRobot(cfg, sent.append)
    await robot.connect()
    return robot


async def test_flight_state_guards_takeoff_and_land() -> None:
    sent: list[str] = []
    async with StandInTello() as drone:
        robot = await connected(drone, sent)
        # At start "landed" is only assumed: a land is still sent (land is the safe manoeuvre;
        # after a restart mid-flight the drone may be up).
        await robot.perform("land", None, False)
        await robot.perform("takeoff", None, False)
        await robot.perform("takeoff", None, False)  # flying: skipped
        await robot.perform("forward", None, True)
        await robot.perform("land", None, False)
        await robot.perform("land", None, False)  # seen landed (its own land's ok): skipped
        await robot.close()
    assert sent == drone.commands() == ["command", "land", "takeoff", "rc 0 40 0 0", "land"]
    assert robot.flight == "landed"


async def test_late_answer_is_never_taken_for_the_next_command() -> None:
    sent: list[str] = []
    async with StandInTello(answers={"takeoff": "error Motor stop"}) as drone:
        robot = await connected(drone, sent, takeoff_timeout_s=0.05)
        drone.delay_s = 0.2
        with pytest.raises(TimeoutError, match="takeoff"):
            await robot.perform("takeoff", None, False)
        assert robot.flight == "unknown"  # sent, unanswered: no second takeoff, land allowed
        await robot.perform("takeoff", None, False)
        assert drone.commands("takeoff") == ["takeoff"]
        await asyncio.sleep(0.3)  # the late "error Motor stop" arrives while nothing is outstanding
        drone.delay_s = 0.0
        await robot.perform("land", None, False)  # gets its own "ok", not the stale error
        assert robot.flight == "landed" and robot.stale_answers == 1
        # After a timeout the runner reconnects: a fresh socket on the same port (an EDU answers
        # only there); what waited on it meanwhile is dropped before the next command.
        first_port = drone.received[0].addr[1]
        await robot.close()
        await robot.connect()
        assert drone.received[-1].text == "command" and drone.received[-1].addr[1] == first_port
        await robot.close()


async def test_refusals_raise_robot_error_with_command_and_answer() -> None:
    async with StandInTello(answers={"land": "error Auto land"}) as drone:
        robot = await connected(drone, [])
        await robot.perform("takeoff", None, False)
        with pytest.raises(RobotError, match=r"'error Auto land' to 'land'"):
            await robot.perform("land", None, False)
        assert robot.flight == "flying"  # so land can be tried again on the next land posture
        await robot.close()
    async with StandInTello(answers={"command": "error"}) as drone:
        with pytest.raises(ConnectionError, match="'error' to 'command'"):
            await connected(drone, [])


def test_rc_speeds_and_limits() -> None:
    assert rc_command(150, -150, 3, 0) == "rc 100 -100 3 0"
    robot = TelloRobot(TelloConfig(name="t", speed=30, speed_ud=60), lambda _: None)
    assert robot._rc["up"] == "rc 0 0 60 0" and robot._rc["left"] == "rc -30 0 0 0"
    assert robot._rc["backward"] == "rc 0 -30 0 0" and robot._rc["hover"] == "rc 0 0 0 0"


def test_example_config_is_valid() -> None:
    cfg = load_config(Path(__file__).resolve().parent.parent / "etc" / "tello.yaml")
    ((cls, robot),) = cfg.robots
    assert cls is TelloRobot and isinstance(robot, TelloConfig)
    assert cls.validate_mapping(robot) == {p: ("hover" if p == "standby" else p) for p in TelloRobot.DEFAULT_MAPPING}
    assert cfg.root.source.serial is not None and cfg.root.source.serial.port == "/dev/uwb-listener"


def test_config_defaults_and_errors() -> None:
    cfg = TelloConfig(name="t")
    assert (cfg.host, cfg.port, cfg.local_port, cfg.state_port) == ("192.168.10.1", 8889, 8889, 8890)
    mapping = TelloRobot.validate_mapping(cfg)
    assert mapping == {p: ("hover" if p == "standby" else p) for p in TelloRobot.DEFAULT_MAPPING}
    for bad, msg in (({"speed": 101}, "robots.0.speed: Input should be less than or equal to 100"),
                     ({"command_timeout_s": 5}, "command_timeout_s (5) must exceed"),
                     ({"mapping": {"up": "flip"}}, "robots.0.mapping: unknown action(s) flip")):
        with pytest.raises(ConfigError) as e:
            parse_config({"source": {"serial": {"port": "/dev/uwb"}},
                          "robots": [{"name": "t", "type": "tello", **bad}]})
        assert msg in str(e.value)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SIOCGSTAMPNS is Linux's")
async def test_stand_in_stamps_each_datagram_with_the_kernels_arrival_time() -> None:
    """The bench's latency ends at the datagram's arrival: the kernel's receive stamp of each
    datagram, not when the stand-in's loop got round to it, the first one included.

    Loopback delivers a datagram inside sendto, so its arrival lies between the clock read just
    before the send and the one just after; the stand-in's loop handles them all only later."""
    async with StandInTello() as drone:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            sent = []
            for i in range(3):
                before = time.time()
                s.sendto(f"rc 0 0 0 {i}".encode(), (drone.host, drone.port))
                sent.append((before, time.time()))
                time.sleep(0.01)  # noqa: ASYNC251 - the loop is held on purpose: none is handled yet
            held_until = time.time()
        await eventually(lambda: len(drone.received) == 3)
    for (before, after), r in zip(sent, drone.received, strict=True):
        assert r.t_kernel is not None
        assert before <= r.t_kernel <= after < held_until  # stamped at arrival, not when handled


# -- no bursts at a real robot: a replay faster than real time refuses network backends ----------
@pytest.mark.parametrize(("speed", "refused"), [(0.0, True), (4.0, True), (1.0, False), (0.5, False)])
def test_a_replay_faster_than_real_time_refuses_a_network_robot(demo_log: Path, speed: float, refused: bool) -> None:
    robots = [{"name": "console", "type": "console"},
              {"name": "t", "type": "tello", "local_port": 0, "host": "127.0.0.1", "port": 9, "state_port": None}]
    cfg = parse_config({"source": {"replay": str(demo_log)}, "robots": robots})
    why = Service(cfg, use_model=False, speed=speed).replay_refusal()
    assert (why is not None) == refused, why
    if why is not None:
        assert "robot 't' (tello)" in why and "--speed 1" in why and "console" not in why
    # The console (REAL_RATE false) replays at any speed.
    console = parse_config({"source": {"replay": str(demo_log)}, "robots": robots[:1]})
    assert Service(console, use_model=False, speed=speed).replay_refusal() is None


async def test_replay_command_refuses_a_flat_out_replay_to_a_tello(demo_log: Path, tmp_path: Path) -> None:
    async with StandInTello() as drone:
        config = tmp_path / "t.yaml"
        config.write_text(json.dumps({"source": {"replay": str(demo_log)}, "robots": [tello(drone)]}))
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "uwbposed", "replay", str(demo_log), "--config", str(config), "--no-model",
            "--speed", "0", stderr=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.DEVNULL)
        async with asyncio.timeout(60):
            _, err = await proc.communicate()
    assert proc.returncode == 78, err.decode()  # EX_CONFIG, as from `run` (uwbposed.exits)
    assert "flat out" in err.decode() and "--speed 1" in err.decode()
    assert drone.received == []  # refused before anything was opened


# -- answers to rc: never taken for a manoeuvre's ---------------------------------------------
async def flying_with_state(drone: StandInTello, port: int, **extra: Any) -> TelloRobot:
    robot = TelloRobot(TelloConfig(name="t", host=drone.host, port=drone.port, state_port=port, **extra),
                       lambda _: None)
    await robot.connect()
    await eventually(lambda: robot.state_packets > 0)  # the state stream runs
    return robot


async def test_an_rc_s_answer_is_not_taken_for_takeoff_s_or_land_s() -> None:
    """A drone (or emulator) that answers every rc, with a delay, and takes 500 ms to take off and
    to land: the rc stream pauses before each manoeuvre and the rc's answer still in flight is
    dropped, so the flight state follows the drone's."""
    port = free_udp_port()
    delays = {"rc": 0.05, "takeoff": 0.5, "land": 0.5}
    async with StandInTello(answers={"rc": "ok"}, delays=delays, state_port=port, state_rate_hz=20) as drone:
        robot = await flying_with_state(drone, port)
        await robot.perform("up", None, False)
        await robot.perform("takeoff", None, False)
        assert drone.flying and robot.flight == "flying"  # believed only once the drone had taken off
        assert robot.stale_answers >= 1  # the rc's "ok", dropped
        await robot.perform("hover", None, False)
        await robot.perform("land", None, False)
        assert not drone.flying and robot.flight == "landed"
        await robot.close()
    assert drone.commands() == ["command", "rc 0 0 40 0", "takeoff", "rc 0 0 0 0", "land"]


async def test_an_rc_answer_later_than_the_drain_is_caught_by_the_height() -> None:
    """An rc's answer that comes after the drain, while takeoff (or land) waits, is taken for its
    answer; the state stream's height must then bear it out before the flight state changes."""
    port = free_udp_port()
    delays = {"rc": 0.2, "takeoff": 0.6, "land": 0.6}
    async with StandInTello(answers={"rc": "ok"}, delays=delays, state_port=port, state_rate_hz=20) as drone:
        robot = await flying_with_state(drone, port, rc_drain_s=0.0)
        await robot.perform("up", None, False)
        await robot.perform("takeoff", None, False)
        assert drone.flying and robot.flight == "flying"
        await robot.perform("hover", None, False)
        await robot.perform("land", None, False)
        assert not drone.flying and robot.flight == "landed"
        await robot.close()


async def test_an_ok_the_height_does_not_bear_out_leaves_the_flight_unknown() -> None:
    port = free_udp_port()
    async with StandInTello(state_port=port, state_rate_hz=20, flying_height_cm=0) as drone:
        robot = await flying_with_state(drone, port, takeoff_timeout_s=1.0)
        with pytest.raises(RobotError, match=r"answered ok to 'takeoff' but its height is 0 cm"):
            await robot.perform("takeoff", None, False)
        assert robot.flight == "unknown"  # no second takeoff; land allowed
        await robot.close()


@pytest.mark.parametrize(("answer", "ok"), [("ok", True), ("OK", True), ("Ok\r\n", True), ("error", False),
                                            ("error Not joystick", False), ("unknown command: rc", False),
                                            ("forced stop", False), ("87", False)])
def test_ok_is_any_answer_containing_ok_in_any_case(answer: str, ok: bool) -> None:
    assert is_ok(answer) is ok


async def test_an_upper_case_ok_is_accepted() -> None:
    async with StandInTello(answers={"command": "OK", "takeoff": "OK"}) as drone:
        robot = await connected(drone, [])
        await robot.perform("takeoff", None, False)
        assert robot.flight == "flying" and drone.flying
        await robot.close()


async def test_a_reconnect_and_a_restart_keep_the_port_an_edu_answers() -> None:
    """A Tello EDU answers only the first port it heard from (djitellopy's PRs #163 and #168): the
    stand-in in that mode gets answers through a reconnect and a daemon restart on a fixed
    local_port, and none to a new ephemeral port."""
    port = free_udp_port()
    async with StandInTello(first_port_only=True) as drone:
        robot = await connected(drone, [], local_port=port)
        await robot.close()
        await robot.connect()  # the runner's reconnect
        await robot.perform("takeoff", None, False)
        await robot.close()
        restarted = await connected(drone, [], local_port=port)  # a new daemon, same config
        await restarted.perform("land", None, False)
        await restarted.close()
        assert {r.addr[1] for r in drone.received} == {port}
        with pytest.raises(TimeoutError, match="'command'"):
            await connected(drone, [], local_port=0)  # a new port: the EDU keeps quiet
        assert drone.ignored == 1
    async with StandInTello(first_port_only=True) as drone:  # 0: the first ephemeral port, then kept
        robot = await connected(drone, [], local_port=0)
        first = robot.local_port
        await robot.close()
        await robot.connect()
        await robot.perform("takeoff", None, False)
        await robot.close()
        assert robot.local_port == first and drone.ignored == 0


async def test_a_taken_local_port_is_one_clear_line() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as holder:
        holder.bind(("0.0.0.0", 0))
        taken = holder.getsockname()[1]
        async with StandInTello() as drone:
            with pytest.raises(ConnectionError) as e:
                await connected(drone, [], local_port=taken)
    assert str(e.value) == (f"UDP port {taken} (local_port) is taken: another program, a stand-in drone or another "
                            "tello robot holds it; give each tello its own local_port (0: any)")


def test_two_tellos_on_one_host_need_their_own_ports() -> None:
    base = {"source": {"serial": {"port": "/dev/uwb"}}}
    with pytest.raises(ConfigError) as e:
        parse_config(base | {"robots": [{"name": "a", "type": "tello", "host": "192.168.1.41"},
                                        {"name": "b", "type": "tello", "host": "192.168.1.42"}]})
    assert e.value.errors == ["robots.1.local_port: 'b' and 'a' both use local UDP port 8889; give each its own "
                              "local_port"]
    parse_config(base | {"robots": [{"name": "a", "type": "tello", "host": "192.168.1.41"},
                                    {"name": "b", "type": "tello", "host": "192.168.1.42", "local_port": 8888},
                                    {"name": "c", "type": "tello", "host": "192.168.1.43", "local_port": 0},
                                    {"name": "d", "type": "tello", "host": "192.168.1.44", "local_port": 0}]})


async def test_emergency_goes_out_at_once_and_its_silence_is_no_lost_link() -> None:
    """djitellopy sends emergency without waiting for an answer; the EDU may give none."""
    sent: list[str] = []
    async with StandInTello(answers={"emergency": None}) as drone:
        robot = await connected(drone, sent, rc_drain_s=5.0, command_timeout_s=30.0)
        await robot.perform("takeoff", None, False)
        await robot.perform("up", None, True)
        loop = asyncio.get_running_loop()
        before = loop.time()
        await robot.perform("emergency", None, False)  # no rc drain (5 s), no wait for an answer
        assert loop.time() - before < 5.0
        assert robot.flight == "landed"
        await robot.perform("hover", None, True)  # the link is still up
        await eventually(lambda: drone.commands()[-1:] == ["rc 0 0 0 0"])
        await robot.close()
    assert sent == ["command", "takeoff", "rc 0 0 40 0", "emergency", "rc 0 0 0 0"]


# -- a drone that is not there is counted -----------------------------------------------------------
async def test_an_unreachable_drone_counts_every_failed_connect() -> None:
    """Every failed connect is counted (the stop line's robot_connect_failures), not only the first
    one logged; the reminders while it stays unreachable are backoff.Reconnect's."""
    from uwbposed.clock import WallClock
    from uwbposed.robots.runner import PostureMailbox, RobotRunner

    cfg = TelloConfig(name="t", host="127.0.0.1", port=free_udp_port(), state_port=None, local_port=0,
                      reconnect_min_s=0.001, reconnect_max_s=0.002)  # nothing listens there
    runner = RobotRunner(TelloRobot(cfg, lambda _: None), WallClock(), PostureMailbox())
    with capture_logs() as logs:
        task = asyncio.create_task(runner.run())
        try:
            await eventually(lambda: runner.stats.connect_failures >= 5, timeout_s=60)
        finally:
            runner.mailbox.stop()
            await asyncio.wait_for(task, 30)
    failed = [e for e in logs if e["event"] in ("robot_connect_failed", "robot_still_unreachable")]
    assert runner.stats.connect_failures == len(failed) >= 5 and not runner.stats.connected
    assert failed[0]["log_level"] == "warning"


def test_the_stop_line_counts_a_robots_failed_connects(demo_log: Path) -> None:
    robots = [{"name": "t", "type": "tello", "host": "127.0.0.1", "port": 9, "state_port": None}]
    svc = Service(parse_config({"source": {"replay": str(demo_log)}, "robots": robots}), use_model=False)
    svc.runners[0].stats.connect_failures = 3
    assert svc.counters()["robot_connect_failures"] == {"t": 3}
