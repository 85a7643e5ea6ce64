"""A recording cannot freeze the daemon: a run of NUL bytes, a sparse file's hole or an endless
line costs one counted bad record, memory within a read and MAX_RECORD_BYTES, and reads that
give way to the loop; a stop signal ends a replay in the middle of gigabytes of nothing.

The long runs are sparse files (``truncate``): no disk, and fast to read."""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
import tracemalloc
from pathlib import Path

import pytest

from tests.helpers import eventually
from uwbposed import replay, uwblog
from uwbposed.devtools.simulate import SimOptions, parse_script, simulate
from uwbposed.uwblog import MAX_RECORD_BYTES, UwblogError, open_uwblog

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("logs") / "flight.uwblog"
    simulate(parse_script("standby:3,forward:3"), path, SimOptions(seed=2, garbage_rate=0.0))
    return path


def _records(path: Path) -> list[str]:
    return [line for line in path.read_text().splitlines() if not line.startswith("#")]


def _with_hole(src: Path, dst: Path, hole: int, tail: list[str]) -> Path:
    """``src``, then ``hole`` NUL bytes (a sparse hole, as a power cut leaves), then ``tail``."""
    dst.write_bytes(src.read_bytes())
    with dst.open("r+b") as f:
        f.truncate(dst.stat().st_size + hole)
    with dst.open("a") as f:
        f.write("".join(line + "\n" for line in tail))
    return dst


@pytest.mark.parametrize("how", ["lines", "blocks"])
def test_a_run_of_nul_bytes_costs_one_bad_record_and_bounded_memory(flight: Path, tmp_path: Path,
                                                                    how: str) -> None:
    records = _records(flight)
    later = [f"{float(r.split(chr(9))[0]) + 10:.6f}\t{r.split(chr(9))[1]}" for r in records[-5:]]
    path = _with_hole(flight, tmp_path / "cut.uwblog", 256 << 20, ["garbage glued to the hole", *later])
    log = open_uwblog(path)
    tracemalloc.start()
    try:
        got = list(log.lines()) if how == "lines" else [ln for b in log.blocks(4096) for ln in zip(b.t, b.texts,
                                                                                                     strict=True)]
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert len(got) == len(records) + len(later)  # the records before and after the hole are kept
    assert log.bad_records == 1  # the hole and the line glued to its end: one line, one bad record
    assert peak < 16 * uwblog.READ_BYTES  # a few reads' worth: nothing of the hole is held


def test_an_endless_line_of_range_like_text_is_skipped_as_it_is_read(tmp_path: Path) -> None:
    path = tmp_path / "long.uwblog"
    one = "1750000000.000000\t3;2;1.55;1.55;0.00;0.00"
    with path.open("w") as f:
        f.write(f"{uwblog.MAGIC}\n{one}\n")
        f.write("3;2;1.55;1.55;0.00;0.00;" * (50 * 2**20 // 24))  # 50 MB, no newline
        f.write(f"\n{one.replace('00.0', '01.0', 1)}\n")
    log = open_uwblog(path)
    tracemalloc.start()
    try:
        got = [ln.text for ln in log.lines()]
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert got == ["3;2;1.55;1.55;0.00;0.00"] * 2 and log.bad_records == 1
    assert peak < 16 * uwblog.READ_BYTES


def test_a_long_line_within_one_read_is_bad_in_both_readers(tmp_path: Path) -> None:
    path = tmp_path / "one-read.uwblog"
    path.write_text(f"{uwblog.MAGIC}\n1.0\ta\n2.0\t{'x' * (MAX_RECORD_BYTES + 1)}\n3.0\tb\n4.0\t{'y' * 100}\n")
    by_lines, by_blocks = open_uwblog(path), open_uwblog(path)
    assert [ln.text for ln in by_lines.lines()] == ["a", "b", "y" * 100] and by_lines.bad_records == 1
    assert [x for b in by_blocks.blocks(2) for x in b.texts] == ["a", "b", "y" * 100] and by_blocks.bad_records == 1


def test_a_file_of_nothing_but_a_hole_is_refused_at_its_first_line(tmp_path: Path) -> None:
    path = tmp_path / "hole.uwblog"
    with path.open("wb") as f:
        f.truncate(8 << 30)  # 8 GB of NUL bytes, no newline anywhere
    with pytest.raises(UwblogError, match=r"not a \.uwblog file"):
        open_uwblog(path)
    header = tmp_path / "header.uwblog"
    header.write_text(f"{uwblog.MAGIC}\n# label: up\n# ")
    with header.open("r+b") as f:
        f.truncate(4 << 30)  # a header line that never ends
    log = open_uwblog(header)
    assert log.header == {"label": "up"} and list(log.lines()) == [] and log.bad_records == 1


async def test_a_replay_gives_way_to_the_loop_across_a_hole(flight: Path, tmp_path: Path) -> None:
    """Reading 1 GB of nothing, the loop runs other tasks between reads (it ran none before the
    next record)."""
    path = _with_hole(flight, tmp_path / "cut.uwblog", 1 << 30, [])
    turns = 0
    done = asyncio.Event()

    async def other_task() -> None:
        nonlocal turns
        while not done.is_set():
            turns += 1
            await asyncio.sleep(0)

    for reader in ("lines", "blocks"):
        turns = 0
        done.clear()
        task = asyncio.create_task(other_task())
        chunks = replay.replay_lines(path, 0) if reader == "lines" else replay.replay_blocks(path)
        seen = 0
        async for chunk in chunks:
            seen += len(chunk)
        done.set()
        await task
        assert seen == len(_records(flight))
        assert turns >= (1 << 30) // uwblog.READ_BYTES // 2, reader  # a turn for (about) every read


def test_sigterm_ends_a_replay_in_the_middle_of_a_huge_hole(flight: Path, tmp_path: Path) -> None:
    """A recording with a 100 GB hole after it, replayed at real time: the flight ends, the
    replay reads on through the hole, and SIGTERM stops it at once (exit 0, the summary, no
    traceback, no MemoryError)."""
    path = _with_hole(flight, tmp_path / "huge.uwblog", 100 << 30, [])
    proc = subprocess.Popen([sys.executable, "-m", "uwbposed", "--log-level", "info", "replay", str(path),
                             "--no-model", "--speed", "50"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, cwd=REPO)
    assert proc.stderr is not None
    try:
        lines = []
        for line in proc.stderr:  # wait for the replay to be under way
            lines.append(line)
            if '"starting"' in line or "starting" in line:
                break
        # The 6 s flight at 50x takes 0.12 s; then the reader is in the hole.
        with pytest.raises(subprocess.TimeoutExpired):
            proc.wait(1.0)
        proc.send_signal(signal.SIGTERM)
        _, rest = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    err = "".join(lines) + rest
    assert proc.returncode == 0, err[-2000:]
    assert "Traceback" not in err and "MemoryError" not in err
    summary = json.loads(err.strip().splitlines()[-1])["summary"]
    # Every record of the flight but the last, which waits for the next record to be decided.
    assert summary["lines"] == len(_records(flight)) - 1


async def test_a_paced_replay_s_time_passes_in_a_hole_so_the_robots_go_safe(flight: Path, tmp_path: Path) -> None:
    """Reading 20 GB of nothing after a flight at 20x real time: the replay's clock goes on with
    the wall's, frames go out stale, and the robot's fail-safe holds it (a replay's clock used to
    stand still there, the robot left in its last action)."""
    from uwbposed.config import parse_config
    from uwbposed.model import PostureModel
    from uwbposed.service import Service

    path = _with_hole(flight, tmp_path / "cut.uwblog", 20 << 30, [])
    svc = Service(parse_config({"source": {"replay": str(path)}, "robots": [{"name": "c", "type": "console"}]}),
                  speed=20.0, model=PostureModel.load())
    runner = svc.runners[0]
    task = asyncio.create_task(svc.run())
    try:
        await eventually(lambda: runner.stats.last_action == "forward", 60)  # the flight
        await eventually(lambda: runner.stats.fail_safe, 60)  # the hole: no posture, the fail-safe
        assert not task.done()  # still reading the hole
        assert runner.stats.last_action == "hold"
    finally:
        svc.stop_event.set()
        await asyncio.wait_for(task, 60)
