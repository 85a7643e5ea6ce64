"""The daemon on a lean install (no ``[train]`` extra): installed size, ``uwbposed run``'s start-up
time and RSS, next to this checkout's full venv.

    .venv/bin/python benchmarks/lean_install.py [--runs 5] [--with-train]

It builds the wheel of this checkout (offline, no build isolation), installs it with its
dependencies into a fresh venv (pip, from the configured index), checks that a command of the
extra says what to install, then starts ``uwbposed run`` on a simulated recording replayed in real
time (console robot) ``--runs`` times in each venv: the time from exec to the daemon's
``starting`` log line (imports, config, model loaded, pipeline built), and its RSS 3 s in.
``--with-train`` also installs ``uwbposed[train]`` into a second venv, for its size. Sizes are
per distribution, from each one's RECORD, without pip and setuptools (every venv has them).
Prints the figures as JSON; ``--markdown`` prints docs/install.md's table instead.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
RSS_AFTER_S = 3.0


def sh(*cmd: str | Path, **kw: object) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(c) for c in cmd], check=True, capture_output=True, text=True, **kw)  # type: ignore[call-overload, no-any-return]


def tree_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file() and not p.is_symlink())


def purelib(python: Path) -> Path:
    return Path(sh(python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))").stdout.strip())


def make_venv(where: Path, requirement: str) -> tuple[Path, float]:
    sh(sys.executable, "-m", "venv", where)
    t0 = time.perf_counter()
    sh(where / "bin" / "pip", "install", "-q", requirement)
    return where / "bin", time.perf_counter() - t0


SIZES = """
import json, importlib.metadata as md
sizes = {}
for d in md.distributions():
    sizes[d.metadata["Name"]] = sum((d.locate_file(f).stat().st_size for f in d.files or ()
                                     if d.locate_file(f).is_file()), 0)
print(json.dumps(sizes))
"""
VENV_TOOLS = ("pip", "setuptools")  # in every venv, not the project's


def installed_mb(python: Path) -> dict[str, object]:
    """Installed size per distribution (its RECORD's files), without pip and setuptools."""
    sizes: dict[str, int] = json.loads(sh(python, "-c", SIZES).stdout)
    mine = {k: v for k, v in sizes.items() if k not in VENV_TOOLS}
    top = sorted(mine.items(), key=lambda kv: -kv[1])
    return {"total_mb": round(sum(mine.values()) / 1e6, 1), "distributions": len(mine),
            "largest_mb": {k: round(v / 1e6, 1) for k, v in top[:8]}}


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def run_once(uwbposed: Path, config: Path) -> tuple[float, float]:
    """(seconds from exec to the `starting` log line, RSS in MB RSS_AFTER_S later)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen([str(uwbposed), "run", "--config", str(config), "--log-format", "json"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    try:
        for line in proc.stderr:
            if json.loads(line).get("event") == "starting":
                started = time.perf_counter() - t0
                break
        else:
            raise RuntimeError(f"{uwbposed} run ended before starting (exit {proc.wait()})")
        time.sleep(RSS_AFTER_S)
        return started, rss_mb(proc.pid)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)


def figures(uwbposed: Path, config: Path, runs: int) -> dict[str, object]:
    starts, rss = zip(*(run_once(uwbposed, config) for _ in range(runs)), strict=True)
    version = []
    for _ in range(runs):
        t0 = time.perf_counter()
        sh(uwbposed, "--version")
        version.append(time.perf_counter() - t0)
    return {"start_s_median": round(statistics.median(starts), 3), "start_s_range": [round(min(starts), 3),
            round(max(starts), 3)], "rss_mb_median": round(statistics.median(rss), 1),
            "rss_mb_range": [round(min(rss), 1), round(max(rss), 1)],
            "version_s_median": round(statistics.median(version), 3)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=5, help="start-ups per venv (default 5)")
    ap.add_argument("--with-train", action="store_true", help="also install uwbposed[train], for its size")
    ap.add_argument("--markdown", action="store_true", help="print docs/install.md's table instead of the JSON")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="uwbposed-lean-") as tmp_name:
        tmp = Path(tmp_name)
        sh(sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", tmp / "dist", REPO,
           cwd=tmp)
        (wheel,) = (tmp / "dist").glob("uwbposed-*.whl")
        lean, install_s = make_venv(tmp / "lean", str(wheel))
        result: dict[str, object] = {
            "wheel_bytes": wheel.stat().st_size, "lean_install_s": round(install_s, 1),
            "lean_site_packages_mb": round(tree_bytes(purelib(lean / "python")) / 1e6, 1),
            "lean_installed": installed_mb(lean / "python"),
            "full_venv_installed": installed_mb(REPO / ".venv" / "bin" / "python"),
        }
        r = subprocess.run([str(lean / "uwbposed"), "train", "--data", "x", "--output", str(tmp / "m.onnx")],
                           capture_output=True, text=True)
        result["train_on_lean"] = {"exit": r.returncode, "stderr": r.stderr.strip()}
        if args.with_train:
            train, _ = make_venv(tmp / "train", f"uwbposed[train] @ {wheel.as_uri()}")
            result["train_installed"] = installed_mb(train / "python")

        log = tmp / "sim.uwblog"
        sh(lean / "uwbposed", "simulate", "standby:20,up:20,standby:20", "--output", log)
        config = tmp / "daemon.yaml"
        config.write_text(f"source:\n  replay: {{file: {log}, speed: 1}}\nrobots:\n"
                          "  - {name: console, type: console, stream: stderr}\ncontrol: {enabled: false}\n")
        result["lean"] = figures(lean / "uwbposed", config, args.runs)
        result["full"] = figures(REPO / ".venv" / "bin" / "uwbposed", config, args.runs)
        result["runs"] = args.runs
    result["machine"] = {"cpus": os.cpu_count(), "load_average": round(os.getloadavg()[0], 2),
                         "python": sys.version.split()[0]}
    print(markdown(result) if args.markdown else json.dumps(result, indent=2))
    return 0


def markdown(result: dict[str, Any]) -> str:
    """The figures as docs/install.md's table: lean, with [train] (if measured), this checkout's venv."""
    lean, full, train = result["lean_installed"], result["full_venv_installed"], result.get("train_installed")

    def installed(d: dict[str, Any], bold: bool = False) -> str:
        size = f"{d['total_mb']} MB"
        return f"{f'**{size}**' if bold else size}, {d['distributions']} distributions"

    def largest(d: dict[str, Any], shown: dict[str, Any] | None = None) -> str:
        names = [(k, v) for k, v in d["largest_mb"].items() if shown is None or k not in shown["largest_mb"]]
        return ("+ " if shown is not None else "") + ", ".join(f"{k} {v}" for k, v in names[:5]) + " MB"

    def start(f: dict[str, Any]) -> str:
        lo, hi = f["start_s_range"]
        return f"{f['start_s_median']} s (range {lo}–{hi})"

    def rss(f: dict[str, Any]) -> str:
        lo, hi = f["rss_mb_range"]
        return f"{lo}–{hi} MB" if lo != hi else f"{lo} MB"

    runs = "median" if result.get("runs") is None else f"median of {result['runs']}"
    rows = [
        ("figure", "lean (`pip install uwbposed`)", "with `[train]`", "this checkout's `.venv` (`[dev]`)"),
        ("installed", installed(lean, bold=True), installed(train) if train else "", installed(full)),
        ("largest", largest(lean), largest(train, lean) if train else "", largest(full, train or lean)),
        (f"`uwbposed run` start-up, exec → the `starting` log line, {runs}", start(result["lean"]), "",
         start(result["full"])),
        (f"`uwbposed run` RSS, {RSS_AFTER_S:g} s in (replaying in real time, console robot)",
         f"**{rss(result['lean'])}**", "", rss(result["full"])),
    ]
    lines = [f"| {' | '.join(r)} |" for r in rows]
    lines.insert(1, "|---|---:|---:|---:|")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
