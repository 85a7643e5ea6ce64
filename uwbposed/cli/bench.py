"""``uwbposed bench``: speed and memory figures on this machine (:mod:`uwbposed.devtools.bench`)."""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from uwbposed.cli.common import examples, require_extra, setup_logs


def add_commands(sub: Any) -> None:
    p = sub.add_parser("bench", help="measure inference, replay throughput and live latency on this machine",
                       description="Speed and memory figures of the daemon on this machine, side by side: "
                                   "onnxruntime against scikit-learn, a flat-out replay, and a live daemon on a "
                                   "pty driving a stand-in Tello (docs/performance.md). Needs the train extra.",
                       epilog=examples("uwbposed bench", "uwbposed bench --quick --json"))
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object on the last line")
    p.add_argument("--model", type=Path, default=None, help="ONNX model (default: the bundled one)")
    p.add_argument("--quick", action="store_true", help="fewer repetitions (a smoke test; figures are noisier)")
    p.set_defaults(func=cmd_bench)


def cmd_bench(args: argparse.Namespace) -> int:
    require_extra("train", "bench")
    from uwbposed.devtools.bench import format_table, run_bench

    # The pipeline logs every posture change at INFO; the benchmark is not about the logger.
    setup_logs(args, "console", "error")
    with tempfile.TemporaryDirectory(prefix="uwbposed-bench-") as tmp:
        t0 = time.perf_counter()
        result = run_bench(args.model, quick=args.quick, workdir=Path(tmp),
                           progress=lambda msg: print(f"bench [{time.perf_counter() - t0:4.1f} s]: {msg}",
                                                      file=sys.stderr, flush=True))
    print(format_table(result))
    if args.json:
        print(json.dumps(result, sort_keys=True))
    return 0
