"""``uwbposed bench`` runs and reports every figure; batch inference equals frame-by-frame.

No timing assertions: the figures are the benchmark's output, not something a test can hold.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
import structlog

from uwbposed import cli
from uwbposed.devtools import bench
from uwbposed.frames import FrameAssembler
from uwbposed.model import PostureModel
from uwbposed.sources.tiers import TiersFormat
from uwbposed.uwblog import open_uwblog


def _frames(log: Path, model: PostureModel) -> list[object]:
    fmt = TiersFormat()
    asm = FrameAssembler(model.info.nodes)
    samples = (s for ln in open_uwblog(log).lines() if (s := fmt.parse(ln.t, ln.text)) is not None)
    return list(asm.push_many(samples))


def test_batch_and_frame_by_frame_inference_agree(tiny_model: Path, demo_log: Path) -> None:
    model = PostureModel.load(tiny_model)
    frames = _frames(demo_log, model)
    assert len(frames) > 500
    batch = model.stream().push_many(frames)  # type: ignore[arg-type]
    single = model.stream()
    one_by_one = [single.push(f) for f in frames]  # type: ignore[arg-type]
    assert [p.label if p else None for p in batch] == [p.label if p else None for p in one_by_one]
    assert batch == one_by_one  # times and confidences too
    # Chunked as the replay chunks it: the stream's state carries over between calls.
    chunked = model.stream()
    pieces = [chunked.push_many(frames[i : i + 97]) for i in range(0, len(frames), 97)]  # type: ignore[arg-type]
    assert [p for piece in pieces for p in piece] == one_by_one


def test_family_is_read_off_the_graph(tiny_model: Path) -> None:
    family = bench.family_of(tiny_model)
    assert (family.kind, family.hidden, family.activation, family.scaled) == ("mlp", (32,), "relu", True)


def test_the_bundled_models_folded_scaler_still_counts_for_sklearn() -> None:
    """The default model's StandardScaler is folded into its one LinearClassifier node; the
    scikit-learn side of the comparison is still the trained pipeline, scaler included."""
    from uwbposed.model import DEFAULT_MODEL

    family = bench.family_of(DEFAULT_MODEL)
    assert (family.kind, family.scaled) == ("linear", True)


@pytest.fixture
def _keep_logging() -> Iterator[None]:
    """The command sets up logging for the process, as every command does; undo it after."""
    saved = structlog.get_config()
    yield
    structlog.configure(**saved)


@pytest.mark.usefixtures("_keep_logging")
def test_bench_quick_reports_every_key(tiny_model: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["bench", "--quick", "--json", "--model", str(tiny_model)]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    result = json.loads(out[-1])
    missing = [k for k in bench.REQUIRED_KEYS if k not in result]
    assert not missing
    for key in ("inference_us_p50", "inference_us_p99", "sklearn_us_p50", "onnx_vs_sklearn_speedup", "frames_per_s",
                "line_to_command_ms_p50", "line_to_command_ms_p99", "rss_mb", "cpu_percent"):
        assert isinstance(result[key], int | float) and result[key] > 0, key
    assert result["batch_equals_single"] is True
    assert result["live_trials"] > 0
    assert set(result["targets"]) == set(bench.TARGETS)
    assert "replay pipeline" in "\n".join(out[:-1])  # the table is printed above the JSON
