"""The replay pipeline end to end with a real ONNX model and the console robot."""

from __future__ import annotations

import io
import json
from pathlib import Path

from uwbposed.config import parse_config
from uwbposed.devtools.simulate import truth_at, truth_from_header
from uwbposed.model import PostureModel
from uwbposed.service import Service
from uwbposed.uwblog import open_uwblog


async def _replay(log: Path, model: Path, speed: float = 0.0) -> list[dict[str, object]]:
    cfg = parse_config({"source": {"replay": str(log)}, "robots": [{"name": "c", "type": "console"}]})
    out = io.StringIO()
    svc = Service(cfg, jsonl=out, model=PostureModel.load(model), speed=speed)
    assert await svc.run() == 0
    return [json.loads(x) for x in out.getvalue().splitlines()]


async def test_replay_recognises_the_script(demo_log: Path, tiny_model: Path) -> None:
    rows = await _replay(demo_log, tiny_model)
    frames = [r for r in rows if "label" in r]
    truth = truth_from_header(open_uwblog(demo_log).header)
    settled = [r for r in frames if _settled(truth, float(r["t"]))]
    right = sum(r["posture"] == truth_at(truth, float(r["t"])) for r in settled)
    assert len(settled) > 0.25 * len(frames)
    assert right / len(settled) > 0.95
    cmds = [r["command"] for r in rows if "robot" in r]
    assert cmds.count("takeoff") == 1 and cmds.count("land") == 1


def _settled(truth: list[dict[str, object]], t: float) -> bool:
    return any(float(s["start"]) + 2.0 <= t < float(s["end"]) for s in truth)  # type: ignore[arg-type]


async def test_replay_is_deterministic_across_speeds(tmp_path: Path, tiny_model: Path) -> None:
    from uwbposed.devtools.simulate import SimOptions, parse_script, simulate

    log = tmp_path / "short.uwblog"
    simulate(parse_script("standby:1,up:1.5,left:1.5"), log, SimOptions(seed=3, garbage_rate=0.05))
    fast = await _replay(log, tiny_model, speed=0.0)
    slow = await _replay(log, tiny_model, speed=10.0)
    assert fast == slow


def test_a_model_needing_nodes_the_config_lacks_is_refused(demo_log: Path, tiny_model: Path) -> None:
    import pytest

    from uwbposed.model import ModelError

    cfg = parse_config({"source": {"replay": str(demo_log)}, "nodes": [2, 3, 4, 5]})
    with pytest.raises(ModelError, match="6"):
        Service(cfg, model=PostureModel.load(tiny_model))


async def test_lines_at_13_hz_per_pair_give_15_frames_per_second_of_log_time(tmp_path: Path) -> None:
    """A log at the firmware's ~13 Hz per pair, garbage mixed in."""
    from uwbposed.devtools.simulate import SimOptions, parse_script, simulate

    log = tmp_path / "rate.uwblog"
    info = simulate(parse_script("standby:30"), log, SimOptions(seed=9, garbage_rate=0.02, banner=False))
    cfg = parse_config({"source": {"replay": str(log)}})
    out = io.StringIO()
    svc = Service(cfg, jsonl=out, use_model=False)
    assert await svc.run() == 0
    frames = [json.loads(x)["t"] for x in out.getvalue().splitlines()]
    rate = (len(frames) - 1) / (frames[-1] - frames[0])
    assert 14.5 <= rate <= 15.5
    assert sum(svc.pipeline.fmt.skipped.values()) > 0.01 * info["lines"]  # garbage was there, and skipped
