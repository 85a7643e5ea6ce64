"""A flat-out replay stamps a robot's commands at the log times a real-time one would, even when
the robot takes wall time to answer (a Tello's takeoff): the replay's clock waits for it."""

from __future__ import annotations

import io
import json
from pathlib import Path

from uwbposed.config import parse_config
from uwbposed.devtools.simulate import SimOptions, parse_script, simulate
from uwbposed.devtools.standins import StandInTello
from uwbposed.model import PostureModel
from uwbposed.service import Service


async def _commands(log: Path, model: Path, speed: float) -> list[tuple[float, str]]:
    async with StandInTello(delay_s=0.15) as drone:  # every answer takes 150 ms of wall time
        cfg = parse_config({
            "source": {"replay": str(log)},
            # Pinned: which frames change the state must not move with the debouncer's defaults.
            # With n 6, k 4, hold 0 one change of this log is stamped 0.2 us apart in the two
            # replays (8.1333332 flat out, 8.1333334 paced), the re-sends after it with it.
            "posture": {"n": 8, "k": 6, "k_exit": 3, "hold_s": 0.2, "long_hold_s": 1.0},
            "robots": [{"name": "t", "type": "tello", "local_port": 0, "host": "127.0.0.1", "port": drone.port,
                        "state_port": None}],
        })
        out = io.StringIO()
        svc = Service(cfg, jsonl=out, model=PostureModel.load(model), speed=speed)
        assert await svc.run() == 0
    rows = [json.loads(x) for x in out.getvalue().splitlines()]
    return [(r["t"], r["command"]) for r in rows if "robot" in r]


async def test_a_slow_answer_does_not_shift_later_commands_in_log_time(tmp_path: Path, tiny_model: Path) -> None:
    log = tmp_path / "flight.uwblog"
    simulate(parse_script("standby:2,takeoff:3,up:2,land:3,standby:1"), log, SimOptions(seed=4))
    flat = await _commands(log, tiny_model, speed=0.0)
    kinds = [c for _, c in flat]
    assert kinds.count("takeoff") == 1 and kinds.count("land") == 1
    real = await _commands(log, tiny_model, speed=4.0)
    assert flat == real
