"""The replay under a profiler: where a flat-out replay of a simulated log spends its time.

    .venv/bin/pip install pyinstrument   # not a dependency of the package
    .venv/bin/pyinstrument -o profile.txt benchmarks/profile_replay.py [--minutes 10]

Runs the same replay as ``uwbposed bench`` (console robot to /dev/null, the default model).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import sys
import time
from pathlib import Path

from uwbposed.config import parse_config
from uwbposed.devtools.bench import replay_script
from uwbposed.devtools.simulate import SimOptions, parse_script, simulate
from uwbposed.logs import setup_logging
from uwbposed.model import DEFAULT_MODEL, PostureModel
from uwbposed.service import Service


async def replay(log: Path, model: PostureModel) -> None:
    cfg = parse_config({"source": {"replay": str(log)}, "robots": [{"name": "console", "type": "console"}]})
    await Service(cfg, model=model).run()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    args = ap.parse_args()
    setup_logging("console", "error")
    log = Path(f"/tmp/uwbposed-bench-{args.minutes:g}min.uwblog")
    if not log.exists():
        simulate(parse_script(replay_script(args.minutes * 60)), log, SimOptions(seed=7))
    model = PostureModel.load(args.model)
    with open(os.devnull, "w") as null, contextlib.redirect_stdout(null):
        t0 = time.process_time()
        asyncio.run(replay(log, model))
    print(f"replay: {time.process_time() - t0:.3f} CPU s", file=sys.stderr)


if __name__ == "__main__":
    main()
