"""Damaged .uwblog files: truncated, garbage, binary, empty. Counted, never a crash."""

from __future__ import annotations

import contextlib
import io
import json
import os
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import structlog

from uwbposed.cli import main
from uwbposed.devtools.simulate import SimOptions, parse_script, simulate
from uwbposed.sources.tiers import TiersFormat
from uwbposed.uwblog import MAGIC, UwblogError, UwblogWriter, open_uwblog, read_text


@pytest.fixture(autouse=True)
def _restore_logging() -> Iterator[None]:
    """`replay` configures structlog for this process: put the defaults back after each test."""
    yield
    structlog.reset_defaults()


def _count(path: Path) -> tuple[int, int, int]:
    """(lines read, range samples, bad records) of a file, the way the replay reads it."""
    log = open_uwblog(path)
    fmt = TiersFormat()
    n = sum(1 for ln in log.lines() if fmt.parse(ln.t, ln.text) is not None or True)
    return n, fmt.samples, log.bad_records


@pytest.fixture
def good(tmp_path: Path) -> Path:
    path = tmp_path / "good.uwblog"
    simulate(parse_script("standby:2"), path, SimOptions(seed=1))
    return path


def test_round_trip_escapes_newlines(tmp_path: Path) -> None:
    p = tmp_path / "w.uwblog"
    with UwblogWriter(p, {"label": "up"}) as w:
        w.write(1.5, "3;2;1.55;1.55;0.00;0.00")
        w.write(1.6, "evil\nline\rhere")
    log = open_uwblog(p)
    assert log.header == {"label": "up"}
    assert [ln.text for ln in log.lines()] == ["3;2;1.55;1.55;0.00;0.00", "evil\\nline\\rhere"]
    with pytest.raises(ValueError, match="bad header"):
        UwblogWriter(tmp_path / "x.uwblog", {"a:b": "c"})


@pytest.mark.parametrize("cut", [1, 7, 0.5, -3])
def test_truncated_file_loses_only_its_last_line(good: Path, tmp_path: Path, cut: float) -> None:
    data = good.read_bytes()
    at = int(len(data) * cut) if isinstance(cut, float) else (len(data) + cut if cut < 0 else len(MAGIC) + cut)
    p = tmp_path / "cut.uwblog"
    p.write_bytes(data[:at])
    if at < len(MAGIC) + 1:
        with pytest.raises(UwblogError):
            open_uwblog(p)
        return
    n, _, bad = _count(p)
    full_n, _, _ = _count(good)
    assert n <= full_n and bad <= 1


def test_garbage_records_are_counted(good: Path, tmp_path: Path) -> None:
    lines = good.read_text().splitlines()
    junk = ["no tab here", "abc\tdef", "\t3;2;1.55;1.55;0.00;0.00", "1.2.3\tx", "-5\tnegative time", ""]
    p = tmp_path / "junk.uwblog"
    p.write_text("\n".join(lines[:20] + junk + lines[20:]) + "\n")
    n, _, bad = _count(p)
    assert bad == len(junk)
    assert n == _count(good)[0]


def test_binary_and_invalid_utf8_never_crash(good: Path, tmp_path: Path) -> None:
    rng_bytes = os.urandom(20000)
    p = tmp_path / "bin.uwblog"
    p.write_bytes(good.read_bytes()[:3000] + rng_bytes + b"\n1.0\t\xff\xfe\x00\n")
    n, _, bad = _count(p)
    assert n > 0 and bad > 0


@pytest.mark.parametrize("content", [b"", b"\x00\x01\x02", b"not a log\n", b"# uwbposed-log 2\n"])
def test_not_a_uwblog_is_a_clear_error(tmp_path: Path, content: bytes) -> None:
    p = tmp_path / "x.uwblog"
    p.write_bytes(content)
    with pytest.raises(UwblogError, match=r"not a \.uwblog"):
        open_uwblog(p)


def test_read_text_header_only() -> None:
    assert read_text(MAGIC + "\n# label: up\n") == []


def _replay(*args: str) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main(["replay", *args])
    return rc, err.getvalue()


def test_replay_of_a_damaged_file_counts_and_exits_0(good: Path, tmp_path: Path) -> None:
    p = tmp_path / "damaged.uwblog"
    data = good.read_bytes()
    p.write_bytes(data[: len(data) // 2] + b"\n\x00\x00garbage\ttext\nmore junk\n" + os.urandom(500) + b"\n"
                  + data[len(data) // 2 :][:-17])
    rc, err = _replay(str(p), "--no-model")
    assert rc == 0
    summary = json.loads(err.strip().splitlines()[-1])["summary"]
    assert summary["frames"] > 0 and summary["lines"] > 0
    assert sum(summary["skipped"].values()) > 0


def test_replay_of_a_non_log_exits_65(tmp_path: Path) -> None:
    p = tmp_path / "n.uwblog"
    p.write_bytes(b"\x89PNG\r\n")
    rc, err = _replay(str(p), "--no-model")
    assert rc == 65 and "not a .uwblog" in err  # EX_DATAERR, as from enroll (uwbposed.exits)


def test_times_going_back_or_jumping_far_ahead_are_damage() -> None:
    from uwbposed.uwblog import Uwblog

    text = "# uwbposed-log 1\n10.0\ta\n11.0\tb\n5.0\tback\n99999999999.0\tfuture\n12.0\tc\n²\tnot-a-time\n"
    import io

    f = io.StringIO(text)
    f.readline()
    log = Uwblog(Path("<memory>"))
    assert [ln.text for ln in log._records(f)] == ["a", "b", "c"]
    assert log.bad_records == 3


def _moved(record: str, by: float) -> str:
    ts, _, text = record.partition("\t")
    return f"{float(ts) + by:.6f}\t{text}"


def _other_digits(record: str) -> str:
    """The record with a time of 12.5 s written in Arabic-Indic digits (str.isdigit and float()
    take them)."""
    return "١٢.٥\t" + record.partition("\t")[2]


@pytest.mark.parametrize(("first", "damage"), [
    pytest.param(False, lambda r: _moved(r, 3000.0), id="one-moved-ahead-3000s"),
    pytest.param(False, lambda r: _moved(r, -3000.0), id="one-moved-back-3000s"),
    pytest.param(True, lambda r: _moved(r, -7200.0), id="first-moved-back-7200s"),
    pytest.param(True, lambda r: _moved(r, 9000.0), id="first-moved-ahead-9000s"),
    pytest.param(True, _other_digits, id="first-in-other-digits"),
])
def test_a_damaged_time_costs_its_own_record_only(good: Path, tmp_path: Path, first: bool,
                                                   damage: Callable[[str], str]) -> None:
    """Each reader path, and a replay, drop the one damaged record and keep every other (a time
    moved 3000 s ahead dropped every record after it, 1,064 of 1,419; a first one moved 7200 s
    back, all but itself)."""
    lines = good.read_text().splitlines()
    header = [ln for ln in lines if ln.startswith("#")]
    records = lines[len(header):]
    at = 0 if first else len(records) // 3
    records[at] = damage(records[at])
    p = tmp_path / "damaged.uwblog"
    p.write_text("\n".join(header + records) + "\n")
    want = list(open_uwblog(good).lines())
    del want[at]
    by_lines, by_blocks = open_uwblog(p), open_uwblog(p)
    assert list(by_lines.lines()) == want and by_lines.bad_records == 1
    blocks = list(by_blocks.blocks(256))
    assert [(t, x) for b in blocks for t, x in zip(b.t.tolist(), b.texts, strict=True)] == want
    assert by_blocks.bad_records == 1
    rc, err = _replay(str(p), "--no-model")
    assert rc == 0 and json.loads(err.strip().splitlines()[-1])["summary"]["lines"] == len(want)
