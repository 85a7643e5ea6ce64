"""A model file cannot freeze the daemon: control flow and ops the exporters never write are
refused at load (naming the op and its node), and every run of the model has a deadline, past
which it is stopped and the robots go safe. Real ONNX models, built here with onnx.helper."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

import uwbposed.model as model_mod
from tests.onnx_builders import NODES, function_loop_model, looping_model, scan_of_input_model
from uwbposed.clock import VirtualClock
from uwbposed.model import DEFAULT_MODEL, ModelError, ModelTimeout, PostureModel, parse_metadata
from uwbposed.onnxgraph import nodes, refusal
from uwbposed.pipeline import Pipeline
from uwbposed.posture import Debouncer
from uwbposed.robots.runner import PostureMailbox
from uwbposed.sources.tiers import TiersFormat
from uwbposed.types import RangeSample, pairs_of


def _unchecked(path: Path) -> PostureModel:
    """The model as load() makes it, without the graph check: to reach the deadline itself."""
    session = ort.InferenceSession(path.read_bytes(), model_mod._session_options(),
                                   providers=["CPUExecutionProvider"])
    return PostureModel(session, parse_metadata(path, dict(session.get_modelmeta().custom_metadata_map)))


def test_the_bundled_and_a_trained_model_pass(tiny_model: Path) -> None:
    for path in (DEFAULT_MODEL, tiny_model):
        assert refusal(path.read_bytes()) is None
        PostureModel.load(path)


def test_a_loop_is_refused_naming_it_and_its_node(tmp_path: Path) -> None:
    path = looping_model(tmp_path / "forward.onnx")
    with pytest.raises(ModelError, match=r"op Loop \(control flow\) in node 'forever' of the main graph") as e:
        PostureModel.load(path)
    assert "\n" not in str(e.value)


def test_control_flow_in_a_subgraph_or_a_function_is_found(tmp_path: Path) -> None:
    found, _, _ = nodes(looping_model(tmp_path / "if.onnx", nested="choose").read_bytes())
    assert [(n.op_type, n.where) for n in found if n.op_type in ("If", "Loop")] == [
        ("If", "graph"), ("Loop", "subgraph of node 'choose'"), ("Loop", "subgraph of node 'choose'")]
    with pytest.raises(ModelError, match=r"op Loop \(control flow\) in node 'inner_loop' of the function 'spin'"):
        PostureModel.load(function_loop_model(tmp_path / "fn.onnx"))


def test_a_scan_over_the_input_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match=r"op Scan in node 'per_row'.*scans 'features'"):
        PostureModel.load(scan_of_input_model(tmp_path / "scan.onnx"))


def test_a_truncated_or_garbled_file_is_one_line(tmp_path: Path) -> None:
    data = DEFAULT_MODEL.read_bytes()
    for i, cut in enumerate((data[: len(data) // 2], b"\x0a\xff\xff\xff\xff\x0f" + data, b"\x0b" * 40)):
        bad = tmp_path / f"bad{i}.onnx"
        bad.write_bytes(cut)
        with pytest.raises(ModelError) as e:
            PostureModel.load(bad)
        assert "\n" not in str(e.value) and str(bad) in str(e.value)


def test_a_model_file_that_is_too_large_is_refused_unread(tmp_path: Path) -> None:
    big = tmp_path / "big.onnx"
    with big.open("wb") as f:
        f.truncate(model_mod.MAX_MODEL_BYTES + 1)  # sparse: no disk, and never read
    with pytest.raises(ModelError, match="a model file may have at most"):
        PostureModel.load(big)


def test_a_run_past_its_deadline_is_stopped_and_not_run_again(tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(model_mod, "RUN_DEADLINE_S", 0.2)
    model = _unchecked(looping_model(tmp_path / "forward.onnx"))  # 0 steps on the load check's zeros
    zeros = np.zeros((1, model.n_features), np.float32)
    model.predict_features(zeros)
    with pytest.raises(ModelTimeout, match=r"forward\.onnx: a run of the model took over"):
        model.predict_features(zeros + 1)  # 4e9 steps: stopped by RunOptions.terminate
    with pytest.raises(ModelTimeout):
        model.predict_features(zeros)  # not run again


def test_a_model_that_loops_on_the_load_check_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(model_mod, "CHECK_DEADLINE_S", 0.2)
    with pytest.raises(ModelTimeout, match=r"took over 0\.2 s on a test input"):
        _unchecked(looping_model(tmp_path / "zeros.onnx", on_zeros=True))


async def test_a_hung_model_sends_the_robots_safe_and_is_named(tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(model_mod, "RUN_DEADLINE_S", 0.2)
    path = looping_model(tmp_path / "forward.onnx")
    model = _unchecked(path)
    clock = VirtualClock(1000.0)
    pipeline = Pipeline(TiersFormat(), model, NODES, 15.0, 0.5, Debouncer(), clock)
    mailbox = PostureMailbox()
    mailbox.received = clock.now()
    pipeline.mailboxes.append(mailbox)
    t = 1000.0
    for _ in range(60):  # 4 s of frames: the window fills, and the first prediction hangs
        t += 1 / 15
        await pipeline.feed_samples([RangeSample(t, a, b, 1.0) for a, b in pairs_of(NODES)], t + 1e-3)
    assert pipeline.model is None and pipeline.stream is None
    assert pipeline.hung is not None and "forward.onnx" in pipeline.hung  # the watchdog is told (health)
    assert mailbox.received == float("-inf")  # expired: every runner goes to its safe state now
    assert "model_hung" in capsys.readouterr().out
    await asyncio.sleep(0)
