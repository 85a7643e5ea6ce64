"""Records a .uwblog reader loses to one damaged time, on both paths, and what the reader costs.

    .venv/bin/python benchmarks/damaged_times.py [--repeat N]

A simulated recording (``standby:4,up:4``, seed 1) with one record's time damaged in each way
that cost whole files before (moved ahead in the middle, the first moved back or ahead, the first
written in other digits; and the second moved ahead): the records kept by ``Uwblog.lines()`` and
``Uwblog.blocks()`` and the bad records counted. Then the best time of ``blocks(4096)`` and
``lines()`` over the bench's 60-second replay log (30,448 records). glibc's dynamic mmap
threshold makes a fresh process's first reads slower or faster by up to a fifth depending on
what else is alive; ``MALLOC_MMAP_THRESHOLD_=4000000 MALLOC_TRIM_THRESHOLD_=100000000`` in the
environment takes that out.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from uwbposed.devtools.bench import replay_script
from uwbposed.devtools.simulate import SimOptions, parse_script, simulate
from uwbposed.uwblog import open_uwblog


def _moved(record: str, by: float) -> str:
    ts, _, text = record.partition("\t")
    return f"{float(ts) + by:.6f}\t{text}"


DAMAGE: dict[str, tuple[int | None, Callable[[str], str]]] = {  # (which record, None: a third in), what is done
    "one record +3000 s": (None, lambda r: _moved(r, 3000.0)),
    "the first record -7200 s": (0, lambda r: _moved(r, -7200.0)),
    "the first record +9000 s": (0, lambda r: _moved(r, 9000.0)),
    "the first time in Arabic-Indic digits": (0, lambda r: "١٢.٥\t" + r.partition("\t")[2]),
    "the second record +7200 s": (1, lambda r: _moved(r, 7200.0)),
}


def losses(folder: Path) -> None:
    good = folder / "good.uwblog"
    simulate(parse_script("standby:4,up:4"), good, SimOptions(seed=1))
    lines = good.read_text(encoding="utf-8").splitlines()
    header = [ln for ln in lines if ln.startswith("#")]
    records = lines[len(header):]
    print(f"{len(records)} records; lost by each path (bad records counted):")
    for name, (at, damage) in DAMAGE.items():
        i = len(records) // 3 if at is None else at
        path = folder / "damaged.uwblog"
        path.write_text("\n".join([*header, *records[:i], damage(records[i]), *records[i + 1:]]) + "\n",
                        encoding="utf-8")
        by_lines, by_blocks = open_uwblog(path), open_uwblog(path)
        n_lines = sum(1 for _ in by_lines.lines())
        n_blocks = sum(len(b) for b in by_blocks.blocks(4096))
        print(f"  {name:40s} lines() {len(records) - n_lines} ({by_lines.bad_records}), "
              f"blocks() {len(records) - n_blocks} ({by_blocks.bad_records})")


def _best_ms(f: Callable[[], object], repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


def speed(folder: Path, repeat: int) -> None:
    log = folder / "replay.uwblog"
    simulate(parse_script(replay_script(60.0)), log, SimOptions(seed=7))
    n = sum(len(b) for b in open_uwblog(log).blocks(4096))
    blocks = _best_ms(lambda: [len(b) for b in open_uwblog(log).blocks(4096)], repeat)
    lines = _best_ms(lambda: sum(1 for _ in open_uwblog(log).lines()), max(1, repeat // 3))
    print(f"reader over {n} records (best of {repeat}): blocks(4096) {blocks:.2f} ms "
          f"({blocks * 1e6 / n:.0f} ns a record), lines() {lines:.2f} ms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=30)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="uwbposed-damaged-") as d:
        losses(Path(d))
        speed(Path(d), args.repeat)


if __name__ == "__main__":
    main()
