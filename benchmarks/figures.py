"""Run ``uwbposed bench --json`` a few times and write the figures, with the machine they ran on;
and put the whole-chain recognition figures of ``uwbposed evaluate`` in the README.

    .venv/bin/python benchmarks/figures.py --runs 3            # writes docs/figures.md and README's table
    .venv/bin/python benchmarks/figures.py --from runs.jsonl   # the same from saved runs (one JSON a line)
    .venv/bin/python benchmarks/figures.py --chain-only        # README's recognition table from
                                                               # models/evaluation/results.json (make evaluate)

Runs are sequential, each a fresh ``uwbposed bench`` process. The table gives each figure's range
over the runs and in how many runs it met its target; the README's table (between its
``<!-- bench:begin -->`` and ``<!-- bench:end -->`` markers) gives the medians.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent

# (key, what it is, unit): the figures that have a target first, as the README shows them.
FIGURES = (
    ("cpu_percent", "daemon CPU at the live rate (237 lines/s, Tello streaming)", "% of a core"),
    ("line_to_command_ms_p50", "frame complete → setpoint datagram at a stand-in Tello, p50", "ms"),
    ("line_to_command_ms_p99", "frame complete → setpoint datagram at a stand-in Tello, p99", "ms"),
    ("zenoh_line_to_command_ms_p50", "over Zenoh: daemon A's frame complete → daemon B's datagram, p50", "ms"),
    ("zenoh_line_to_command_ms_p99", "over Zenoh: daemon A's frame complete → daemon B's datagram, p99", "ms"),
    ("inference_us_p50", "onnxruntime, one frame, p50", "µs"),
    ("ort_floor_us_p50", "onnxruntime's own floor (an Identity graph), p50", "µs"),
    ("sklearn_us_p50", "scikit-learn `predict`, one frame, same model, p50", "µs"),
    ("onnx_vs_sklearn_speedup", "onnxruntime's speed-up over scikit-learn", "×"),
    ("frames_per_s", "whole replay pipeline flat out, console robot", "frames/s"),
    ("rss_mb", "daemon RSS while running", "MB"),
)


def machine() -> dict[str, Any]:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cpus": os.cpu_count(), "arch": platform.machine(), "kernel": platform.release(),
            "python": platform.python_version(), "date": time.strftime("%Y-%m-%d")}


def run_bench(extra: list[str]) -> dict[str, Any]:
    exe = Path(sys.executable).with_name("uwbposed")
    out = subprocess.run([str(exe), "bench", "--json", *extra], check=True, capture_output=True, text=True).stdout
    result: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
    return result


def fmt(x: float) -> str:
    if abs(x) >= 1000:
        return f"{x:,.0f}"
    return f"{x:.2f}" if abs(x) < 10 else f"{x:.1f}"


def span(values: list[float]) -> str:
    lo, hi = min(values), max(values)
    return fmt(lo) if fmt(lo) == fmt(hi) else f"{fmt(lo)}–{fmt(hi)}"


def target_text(runs: list[dict[str, Any]], key: str) -> tuple[str, str]:
    target = runs[0].get("targets", {}).get(key)
    if not target:
        return "", ""
    limit, kind = target if isinstance(target, list | tuple) else (target["limit"], target["kind"])
    met = sum(1 for r in runs if (r[key] <= limit if kind == "max" else r[key] >= limit))
    return f"{'≤' if kind == 'max' else '≥'} {fmt(limit)}", f"{met} of {len(runs)}"


def figures_md(runs: list[dict[str, Any]], host: dict[str, Any]) -> str:
    lines = [
        "# Figures",
        "",
        f"Written by `.venv/bin/python benchmarks/figures.py --runs {len(runs)}`: {len(runs)} "
        f"run{'s' if len(runs) != 1 else ''} of `uwbposed bench --json`, one after the other.",
        "What each figure is: [`performance.md`](performance.md).",
        "",
        f"Machine: {host['cpu']}, {host['cpus']} CPUs ({host['arch']}), Linux {host['kernel']}, "
        f"Python {host['python']}, onnxruntime {runs[0].get('onnxruntime')}; {host['date']}; "
        f"load average {min(r.get('load_average_start', 0) or 0 for r in runs):.1f}–"
        f"{max(r.get('load_average_end', 0) or 0 for r in runs):.1f}.",
        "",
        "| figure | unit | runs | median | target | met |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for key, what, unit in FIGURES:
        values = [float(r[key]) for r in runs if r.get(key) is not None]
        if not values:
            continue
        target, met = target_text(runs, key)
        lines.append(f"| {what} | {unit} | {span(values)} | {fmt(statistics.median(values))} | {target} | {met} |")
    return "\n".join(lines) + "\n"


def readme_table(runs: list[dict[str, Any]], host: dict[str, Any]) -> str:
    rows = ["| figure | median of runs | target |", "|---|---:|---:|"]
    for key, what, unit in FIGURES:
        values = [float(r[key]) for r in runs if r.get(key) is not None]
        if not values or not runs[0].get("targets", {}).get(key):
            continue
        target, _ = target_text(runs, key)
        rows.append(f"| {what} | {fmt(statistics.median(values))} {unit} | {target} {unit} |")
    rows.append("")
    rows.append(f"`uwbposed bench --json`, median of {len(runs)} runs on {host['cpu']} ({host['cpus']} CPUs), "
                f"Python {host['python']}, {host['date']}; ranges in [`docs/figures.md`](docs/figures.md).")
    return "\n".join(rows)


CHAIN_ROWS = (  # (results.json's chain row, what the README calls it)
    ("knn-paper, defaults", "KNN k=2 Manhattan (the paper's), zero-shot"),
    ("mlp-paper, defaults", "MLP (100,) (the paper's), zero-shot"),
    ("ours, nested", "**ours**, zero-shot (nested selection)"),
    ("enrolled, defaults", "**ours enrolled**, 3 s a posture"),
)


def _median_of(values: Any) -> str:
    known = [v for v in values if v is not None]
    return f"{statistics.median(known):.2f}" if known else "–"


def chain_table(results: dict[str, Any]) -> str:
    """Per held-out wearer, through the whole chain: posture state = truth >= 1.5 s into each
    posture; and over the wearers the spurious takeoffs and lands, the postures never entered,
    and the median latency from a change to the right state."""
    chain = results["chain"]
    rows = {**{k: v["runs"] for k, v in chain["models"].items()},
            "enrolled, defaults": {w: e["defaults"] for w, e in chain["enrolled"].items()}}
    wearers = sorted(next(iter(rows.values())))
    head = ("| model | " + " | ".join(wearers) + " | mean / worst | spurious takeoff/land | postures never entered "
            "| change → state, median: moves / takeoff, land |")
    out = [head, "|---|" + "---:|" * (len(wearers) + 4)]
    for key, name in CHAIN_ROWS:
        runs = rows.get(key)
        if runs is None:
            continue
        acc = [runs[w]["state_accuracy"] for w in wearers]
        spurious = sum(runs[w]["spurious_costly"] for w in wearers)
        never = sum(len(runs[w]["never_entered"]) for w in wearers)
        # A wearer who never entered a takeoff or land has no latency for it: the others' median.
        moves = _median_of(runs[w]["move_latency_median_s"] for w in wearers)
        costly = _median_of(runs[w]["costly_latency_median_s"] for w in wearers)
        cells = [*(f"{a:.3f}" for a in acc), f"{statistics.mean(acc):.3f} / {min(acc):.3f}", str(spurious), str(never),
                 f"{moves} / {costly} s"]
        out.append(f"| {name} | " + " | ".join(cells) + " |")
    setup = chain["setup"]
    out.append("")
    out.append(f"Posture state = truth from {setup['settle_s']:g} s into each posture: each held-out wearer's "
               f"recordings as {setup['orders']} shuffled logs of {9 * setup['repeats']} postures of "
               f"{setup['seconds']:g} s through the daemon's `Service`. `make evaluate` writes it, with every "
               "model and latency, in [`models/evaluation/report.md`](models/evaluation/report.md).")
    return "\n".join(out)


def replace_between(text: str, begin: str, end: str, body: str) -> str:
    i, j = text.index(begin) + len(begin), text.index(end)
    return text[:i] + "\n" + body + "\n" + text[j:]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3, help="bench runs (default 3)")
    ap.add_argument("--from", dest="source", type=Path, default=None, help="saved runs, one JSON object a line")
    ap.add_argument("--save", type=Path, default=None, help="also save the runs here (one JSON a line)")
    ap.add_argument("--quick", action="store_true", help="bench --quick (a smoke run; do not publish)")
    ap.add_argument("--output", type=Path, default=ROOT / "docs" / "figures.md")
    ap.add_argument("--readme", type=Path, default=ROOT / "README.md")
    ap.add_argument("--results", type=Path, default=ROOT / "models" / "evaluation" / "results.json",
                    help="uwbposed evaluate's results.json, for the README's recognition table")
    ap.add_argument("--chain-only", action="store_true", help="only the recognition table; no bench runs")
    args = ap.parse_args()
    if args.results.is_file() and args.readme.is_file() and "<!-- chain:begin -->" in args.readme.read_text():
        table = chain_table(json.loads(args.results.read_text()))
        args.readme.write_text(replace_between(args.readme.read_text(), "<!-- chain:begin -->", "<!-- chain:end -->",
                                               table))
        print(f"updated {args.readme}'s recognition table from {args.results}", file=sys.stderr)
    if args.chain_only:
        return 0
    if args.source:
        runs = [json.loads(line) for line in args.source.read_text().splitlines() if line.strip()]
    else:
        runs = []
        for i in range(args.runs):
            print(f"figures: bench run {i + 1} of {args.runs}", file=sys.stderr, flush=True)
            runs.append(run_bench(["--quick"] if args.quick else []))
    if args.save:
        args.save.write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in runs))
    host = machine()
    args.output.write_text(figures_md(runs, host))
    print(f"wrote {args.output}", file=sys.stderr)
    if args.readme.is_file() and "<!-- bench:begin -->" in args.readme.read_text():
        args.readme.write_text(replace_between(args.readme.read_text(), "<!-- bench:begin -->", "<!-- bench:end -->",
                                               readme_table(runs, host)))
        print(f"updated {args.readme}", file=sys.stderr)
    print(figures_md(runs, host))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
