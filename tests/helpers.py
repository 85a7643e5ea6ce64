"""Test helpers: a tiny real model made from simulated data, and misbehaving robot backends."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np

from uwbposed.robots.base import ActionKind, Robot, RobotConfig
from uwbposed.types import Posture


async def eventually(cond: Callable[[], bool], timeout_s: float = 10.0, step_s: float = 0.02) -> None:
    """Poll ``cond`` until true; fail after ``timeout_s`` (a generous bound for a loaded CI machine,
    not a measurement)."""
    for _ in range(int(timeout_s / step_s) + 1):
        if cond():
            return
        await asyncio.sleep(step_s)
    raise AssertionError(f"not true after {timeout_s} s")


class DyingConfig(RobotConfig):
    type: Literal["dying"] = "dying"


class DyingRobot(Robot):
    """A backend with a bug: its runner task dies, which only a restart can cure."""

    Config = DyingConfig
    ACTIONS: ClassVar[dict[str, ActionKind]] = {"stop": ActionKind.STREAM}
    SAFE_ACTION = "stop"

    async def connect(self) -> None:
        return None

    async def perform(self, action: str, posture: Posture | None, repeat: bool) -> None:
        raise ZeroDivisionError("a bug")


class StuckConfig(RobotConfig):
    type: Literal["stuck"] = "stuck"


class StuckRobot(Robot):
    """A link that stops answering (every command hangs) once ``stuck`` is set: the service must
    still exit in time."""

    Config = StuckConfig
    ACTIONS: ClassVar[dict[str, ActionKind]] = {"stop": ActionKind.STREAM}
    SAFE_ACTION = "stop"
    stuck = False

    async def connect(self) -> None:
        return None

    async def perform(self, action: str, posture: Posture | None, repeat: bool) -> None:
        if self.stuck:
            await asyncio.sleep(3600)


def train_tiny_model(path: Path, seed: int = 0) -> Path:
    """Train a small MLP on simulated frames of every posture and export it to ONNX with the
    metadata contract the daemon reads (classes, nodes, feature spec)."""
    import onnx
    from skl2onnx import to_onnx
    from sklearn.neural_network import MLPClassifier
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    from uwbposed.devtools.simulate import Segment, SimOptions, simulate
    from uwbposed.features import FeatureSpec
    from uwbposed.sources.tiers import TiersFormat
    from uwbposed.training.dataset import BODY_NODES, Recording, frames_dataset
    from uwbposed.types import POSTURES
    from uwbposed.uwblog import open_uwblog

    recs = []
    for i, posture in enumerate(POSTURES):
        for scale in (0.96, 1.04):
            log = path.parent / f"train-{posture}-{scale}.uwblog"
            simulate([Segment(posture, 5.0)], log, SimOptions(seed=seed * 100 + i, body_scale=scale, banner=False))
            fmt = TiersFormat()
            samples = [s for ln in open_uwblog(log).lines() if (s := fmt.parse(ln.t, ln.text)) is not None]
            recs.append(Recording("sim", posture, samples, str(log)))
            log.unlink()
    ds = frames_dataset(recs, BODY_NODES)
    est = make_pipeline(StandardScaler(), MLPClassifier((32,), max_iter=400, random_state=seed))
    est.fit(ds.X, ds.y)
    model = to_onnx(est, ds.X[:1].astype(np.float32), options={id(est.steps[-1][1]): {"zipmap": False}})
    meta = {
        "uwbposed.classes": json.dumps(list(ds.classes)),
        "uwbposed.nodes": json.dumps(list(ds.nodes)),
        "uwbposed.pairs": json.dumps([list(p) for p in ds.pairs]),
        "uwbposed.feature_spec": FeatureSpec(n_pairs=len(ds.pairs)).to_json(),
        "uwbposed.feature_version": "1",
        "uwbposed.source": "tests: simulated",
    }
    for k, v in meta.items():
        prop = model.metadata_props.add()
        prop.key, prop.value = k, v
    onnx.save(model, str(path))
    return path
