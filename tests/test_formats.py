"""A second line format, end to end: the out-of-tree ``csv`` plugin (plugins/uwbposed-csvranges)
through check-config, record (a pty), replay, train and run (a pty), and its contract through
the test kit."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import io
import json
from pathlib import Path
from typing import Any, ClassVar

import pytest
import structlog
from uwbposed_csvranges import CsvRanges

from tests.helpers import eventually
from tests.pty_helpers import FakeListener, feed, tiers_lines
from uwbposed.cli import main
from uwbposed.commands.record import record
from uwbposed.config import ConfigError, parse_config
from uwbposed.model import PostureModel
from uwbposed.service import Service
from uwbposed.sources.tiers import TiersFormat
from uwbposed.testkit import LineFormatContract
from uwbposed.uwblog import open_uwblog


@pytest.fixture(autouse=True)
def _logging_restored() -> Any:
    """Commands run here configure structlog for this process: put the defaults back after each."""
    yield
    structlog.reset_defaults()


PTY = {"bytesize": 8, "parity": "N", "stopbits": 1}
CSV_CM = {"name": "csv", "unit": "cm"}
CSV_OPTION = json.dumps(CSV_CM)


def csv_lines(script: str, seed: int = 0) -> list[tuple[float, str]]:
    """The simulated listener's ranges of ``script``, one ``a,b,centimetres`` line each."""
    tiers = TiersFormat()
    out = []
    for t, text in tiers_lines(script, seed):
        s = tiers.parse(t, text)
        out.append((t, f"{s.a},{s.b},{round(s.metres * 100)}" if s is not None else "a,b,cm"))
    return out


class TestCsvContract(LineFormatContract):
    format_class = CsvRanges
    good_lines = ("2,3,155", "6,5,90,-71", " 4,2,120 ")
    options: ClassVar[dict[str, Any]] = {"unit": "cm"}


def test_check_config_validates_the_formats_own_options(tmp_path: Path) -> None:
    base = {"port": "/dev/uwb-listener"}

    def errors(serial: dict[str, Any]) -> list[str]:
        try:
            parse_config({"source": {"serial": {**base, **serial}}})
        except ConfigError as e:
            return e.errors
        return []

    assert errors({"format": CSV_CM}) == []
    assert errors({"format": {"name": "csv", "unit": "furlong"}})[0].startswith("source.serial.format.unit: ")
    assert errors({"format": {"name": "csv", "colour": 1}})[0].startswith("source.serial.format.colour: ")
    # The tiers format's options beside the name are refused for a format without them.
    assert errors({"format": "csv", "max_one_way_diff_m": 1.0}) == [
        "source.serial.max_one_way_diff_m: the csv format has no option max_one_way_diff_m "
        "(its options: delimiter, unit, min_m, max_m)"]
    assert errors({"format": "csv", "max_m": 5.0}) == []  # one it has
    assert errors({"format": {"name": "nope"}})[0].startswith("source.serial.format: unknown line format type 'nope'")
    effective = parse_config({"source": {"serial": {**base, "format": CSV_CM}}}).effective()
    assert effective["source"]["serial"]["format"] == {"name": "csv", "delimiter": ",", "unit": "cm",
                                                       "min_m": 0.05, "max_m": 20.0}


async def _record(tmp_path: Path, logs: Path) -> None:
    for posture in ("standby", "up", "left"):
        lis = FakeListener(tmp_path / f"uwb-{posture}")
        out = logs / f"{posture}.uwblog"
        args = argparse.Namespace(port=str(lis.link), baudrate=115200, **PTY, gate_port=None, label=posture,
                                  wearer="zoe", duration=1.5, output=out, format=CSV_OPTION)  # < stall_timeout_s
        task = asyncio.create_task(record(args, io.StringIO()))
        try:
            await asyncio.sleep(0.3)  # the port opened
            await feed(lis, csv_lines(f"{posture}:6"), speed=20.0)
            async with asyncio.timeout(60):
                assert await task == 0
        finally:
            lis.unplug()
        assert open_uwblog(out).header["format"] == CSV_OPTION


def test_record_replay_and_train_read_the_recorded_format(tmp_path: Path) -> None:
    logs = tmp_path / "recs"
    logs.mkdir()
    asyncio.run(_record(tmp_path, logs))
    # replay: the header's format, or --format; the TIERS format reads none of these lines.
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        assert main(["replay", str(logs / "up.uwblog"), "--no-model"]) == 0
        assert main(["replay", str(logs / "up.uwblog"), "--no-model", "--format", "tiers"]) == 0
    first, second = (json.loads(x)["summary"] for x in err.getvalue().splitlines() if x.startswith("{"))
    assert first["samples"] > 0 and first["frames"] > 0 and first["skipped"].get("header", 0) >= 0
    assert second["samples"] == 0
    # train: the recordings' own format; a model of their three classes comes out.
    model = tmp_path / "csv.onnx"
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert main(["train", "--data", str(logs), "--output", str(model), "--model", "mlp-paper", "--no-lowo",
                     "--quick"]) == 0
    assert sorted(PostureModel.load(model).info.classes) == ["left", "standby", "up"]


async def test_run_reads_a_csv_listener(tmp_path: Path, tiny_model: Path) -> None:
    lis = FakeListener(tmp_path / "uwb")
    cfg = parse_config({
        "source": {"serial": {"port": str(lis.link), **PTY, "format": CSV_CM, "reconnect_min_s": 0.05,
                              "reconnect_max_s": 0.2}},
        "model": str(tiny_model),
        "robots": [{"name": "c", "type": "console"}],
    })
    out = io.StringIO()
    svc = Service(cfg, jsonl=out, model=PostureModel.load(tiny_model))
    task = asyncio.create_task(svc.run())
    try:
        await asyncio.sleep(0.2)
        await feed(lis, csv_lines("standby:4,up:3"), speed=3.0)
        await eventually(lambda: svc.pipeline.posture is not None and svc.pipeline.posture.state == "up")
    finally:
        svc.stop_event.set()
        async with asyncio.timeout(30):
            assert await task == 0
        lis.unplug()
    assert svc.pipeline.fmt.samples > 0 and isinstance(svc.pipeline.fmt, CsvRanges)
    assert any(json.loads(x).get("command") for x in out.getvalue().splitlines())


@pytest.mark.parametrize("bad", ["{name: csv, unit: furlong}", "nope", "{not: closed"])
def test_a_bad_format_option_is_one_line_and_a_usage_error(tmp_path: Path, bad: str) -> None:
    log = tmp_path / "r.uwblog"
    log.write_text("# uwbposed-log 1\n1.000000\t2,3,155\n")
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        assert main(["replay", str(log), "--no-model", "--format", bad]) == 64
    assert err.getvalue().startswith("error: --format") and len(err.getvalue().strip().splitlines()) == 1


def test_a_recording_whose_format_is_not_installed_is_one_line_and_a_data_error(tmp_path: Path) -> None:
    log = tmp_path / "r.uwblog"
    log.write_text("# uwbposed-log 1\n# label: up\n# format: hovercraft\n1.000000\t2,3,155\n")
    npz = str(tmp_path / "d.npz")
    for argv in (["replay", str(log), "--no-model"], ["dataset", "import", str(log), "--output", npz]):
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            assert main(argv) == 65, err.getvalue()
        lines = err.getvalue().strip().splitlines()
        assert len(lines) == 1 and f"{log}: # format: unknown line format type 'hovercraft'" in lines[0], lines
