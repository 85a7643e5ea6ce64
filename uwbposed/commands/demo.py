"""``uwbposed demo`` (``make demo``): the bundled simulated recording, through the bundled model, to robots.

It replays ``uwbposed/data/demo.uwblog`` (made by ``uwbposed simulate``) through the same
pipeline the daemon runs, to the console robot and to a stand-in Tello on 127.0.0.1 that this
demo starts, and prints a line per posture change and per new command, then a summary.
"""

from __future__ import annotations

import contextlib
from collections import Counter
from importlib import resources
from pathlib import Path
from typing import Any

from uwbposed.config import parse_config
from uwbposed.devtools.simulate import truth_at, truth_from_header
from uwbposed.model import DEFAULT_MODEL, PostureModel
from uwbposed.service import Service
from uwbposed.uwblog import open_uwblog


def demo_log() -> Path:
    return Path(str(resources.files("uwbposed").joinpath("data/demo.uwblog")))


async def run_demo(speed: float, log: Path) -> int:
    header = open_uwblog(log).header
    truth = truth_from_header(header) if "script" in header else []
    t0 = float(header.get("start", "0"))
    robots: list[dict[str, Any]] = [{"name": "console", "type": "console"}]
    tello_cm: Any = contextlib.nullcontext(None)
    try:
        from uwbposed.devtools.standins import StandInTello

        tello_cm = StandInTello()
    except ImportError:
        pass
    async with tello_cm as drone:
        if drone is not None:
            robots.append({"name": "tello", "type": "tello", "local_port": 0, "host": "127.0.0.1", "port": drone.port,
                           "state_port": None})
        cfg = parse_config({"source": {"replay": str(log)}, "wearer": "simulated", "robots": robots})
        model = PostureModel.load(DEFAULT_MODEL)
        service = Service(cfg, replay=log, speed=speed, model=model)
        last_cmd: dict[str, str] = {}
        shown_state: list[str | None] = ["(start)"]

        def on_frame(frame: Any, pred: Any, posture: Any) -> None:
            if posture is not None and posture.state != shown_state[0]:
                shown_state[0] = posture.state
                want = truth_at(truth, frame.t) if truth else None
                mark = "" if want is None else (" ✓" if want == posture.state else f"  (truth: {want})")
                shown = posture.state or "— unsure, robots hold"
                print(f"{frame.t - t0:6.2f} s  posture  {shown}{mark if posture.state else ''}", flush=True)

        def on_command(t: float, robot: str, command: str) -> None:
            if last_cmd.get(robot) != command and robot != "console":
                last_cmd[robot] = command
                print(f"{t - t0:6.2f} s  {robot:8s} → {command}", flush=True)

        service.pipeline.listeners.append(on_frame)
        service.command_listeners.append(on_command)
        print(f"uwbposed demo: replaying {log.name} ({header.get('script', '')})")
        print(f"model: {model.info.path.name}, nodes {','.join(map(str, model.info.nodes))}, "
              f"robots: {', '.join(r['name'] for r in robots)}\n")
        rc = await service.run()
        s = service.status()
        print("\nsummary")
        print(f"  lines {s['lines']}  samples {s['samples']}  frames {s['frames']}  "
              f"incomplete frames {s['incomplete_frames']}  skipped {sum(s['skipped'].values())} {s['skipped']}")
        print(f"  postures entered: {dict(service.pipeline.postures)}")
        print(f"  commands sent: {s['commands']}")
        if drone is not None:
            kinds = Counter(d.split(" ")[0] for d in drone.commands())
            print(f"  stand-in Tello received: {dict(kinds)}")
    return rc
