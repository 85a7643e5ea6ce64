"""Where the replay's time goes: each stage of the pipeline timed on its own, per line and per frame.

    .venv/bin/python benchmarks/replay_stages.py [--minutes 10] [--model models/default.onnx]

The stages run one after the other on the same simulated log (made here, cached in /tmp), in
the chunks of a flat-out replay, by both paths: the line path ``Pipeline.feed`` takes (live, a
paced replay) and the block path of ``Pipeline.feed_block`` (a flat-out replay). The last row is
the whole ``Service`` replay with a console robot writing to /dev/null, as ``uwbposed bench``
measures it; "rest" is what is left of it after the block path's stages.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from uwbposed.config import parse_config
from uwbposed.devtools.bench import replay_script
from uwbposed.devtools.simulate import SimOptions, parse_script, simulate
from uwbposed.frames import FrameAssembler
from uwbposed.model import DEFAULT_MODEL, PostureModel
from uwbposed.posture import Debouncer
from uwbposed.replay import REPLAY_CHUNK_LINES
from uwbposed.service import Service
from uwbposed.sources.tiers import TiersFormat
from uwbposed.uwblog import open_uwblog


def best_of(n: int, fn: Callable[[], Any]) -> tuple[float, Any]:
    """The least CPU time of n runs (CPU time, not wall: the machine is shared with other work)."""
    best, out = float("inf"), None
    for _ in range(n):
        t0 = time.process_time()
        out = fn()
        best = min(best, time.process_time() - t0)
    return best, out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    log = Path(f"/tmp/uwbposed-bench-{args.minutes:g}min.uwblog")
    if not log.exists():
        simulate(parse_script(replay_script(args.minutes * 60)), log, SimOptions(seed=7))
    model = PostureModel.load(args.model)
    r = args.repeat

    n = REPLAY_CHUNK_LINES
    nodes = model.info.nodes
    # The line path (live reads, a paced replay): Line objects, parse_many, push_all, a chunk at a time.
    t_read, lines = best_of(r, lambda: list(open_uwblog(log).lines()))
    chunks = [lines[i : i + n] for i in range(0, len(lines), n)]

    def parse() -> list[list[Any]]:
        fmt = TiersFormat()
        return [fmt.parse_many(c) for c in chunks]

    t_parse, sample_chunks = best_of(r, parse)

    def assemble() -> list[Any]:
        asm = FrameAssembler(nodes)
        return [f for c in sample_chunks for f in asm.push_all(c)]

    t_asm, frames = best_of(r, assemble)
    # The block path (a flat-out replay): columns, parse_block, push_block, the same chunks.
    t_read_b, blocks = best_of(r, lambda: list(open_uwblog(log).blocks(n)))

    def parse_b() -> list[Any]:
        fmt = TiersFormat()
        return [fmt.parse_block(b) for b in blocks]

    t_parse_b, sample_blocks = best_of(r, parse_b)

    def assemble_b() -> list[Any]:
        asm = FrameAssembler(nodes)
        return [f for b in sample_blocks for f in asm.push_block(b)]

    t_asm_b, frames_b = best_of(r, assemble_b)
    assert [f.t for f in frames_b] == [f.t for f in frames]
    samples = [s for c in sample_chunks for s in c]

    def classify() -> list[Any]:
        stream = model.stream()
        out: list[Any] = []
        step = REPLAY_CHUNK_LINES // 16  # about the frames of one chunk of lines
        for i in range(0, len(frames), step):
            out.extend(stream.push_many(frames[i : i + step]))
        return out

    t_model, preds = best_of(r, classify)

    def debounce() -> None:
        d = Debouncer()
        for f, p in zip(frames, preds, strict=True):
            d.push(f.t, p)

    t_deb, _ = best_of(r, debounce)

    async def replay() -> None:
        cfg = parse_config({"source": {"replay": str(log)}, "robots": [{"name": "c", "type": "console"}]})
        await Service(cfg, model=model).run()

    with open(os.devnull, "w") as null, contextlib.redirect_stdout(null):
        t_all, _ = best_of(r, lambda: asyncio.run(replay()))

    n_lines, n_frames = len(lines), len(frames)
    print(f"log: {n_lines} lines, {len(samples)} samples, {n_frames} frames ({args.minutes:g} min); "
          f"CPU s, best of {r}; load average {os.getloadavg()[0]:.1f}")
    print(f"{'stage':<34} {'CPU s':>7} {'µs/line':>9} {'µs/frame':>9}")

    def row(name: str, t: float) -> None:
        print(f"{name:<34} {t:7.3f} {t / n_lines * 1e6:9.2f} {t / n_frames * 1e6:9.2f}")

    for name, t in [("read .uwblog: lines()", t_read), ("parse: parse_many", t_parse),
                    ("assemble: push_all", t_asm), ("  line path, read+parse+assemble", t_read + t_parse + t_asm),
                    ("read .uwblog: blocks()", t_read_b), ("parse: parse_block", t_parse_b),
                    ("assemble: push_block", t_asm_b),
                    ("  block path, read+parse+assemble", t_read_b + t_parse_b + t_asm_b)]:
        row(name, t)
    parts = [("classify (push_many)", t_model), ("debounce", t_deb)]
    for name, t in parts:
        row(name, t)
    # A flat-out Service replay takes the block path.
    rest = t_all - t_read_b - t_parse_b - t_asm_b - sum(t for _, t in parts)
    row("rest (clock, robots, loop)", rest)
    print(f"{'whole Service replay':<34} {t_all:7.3f} {t_all / n_lines * 1e6:9.2f} {t_all / n_frames * 1e6:9.2f}"
          f"   -> {n_frames / t_all:,.0f} frames per CPU s")


if __name__ == "__main__":
    main()
