"""Bad inputs against the real command line: can a model, a recording or a client freeze the
daemon, fill its memory, lock the operator out or overwrite a file?

Each case runs ``python -m uwbposed`` in a subprocess (from this checkout, or from
``--source-tree DIR``, another version's source, to measure it before a change) against real
stand-ins on 127.0.0.1: the stand-in Tello (its rc setpoints timed as they arrive), real ONNX
models built with onnx.helper, sparse files for gigabytes of NUL bytes.

- model: the bundled model with a Loop that runs 4e9 times where it predicts ``forward`` (0 times
  on the load check's zeros), and one whose Loop runs on every input: ``model info`` of each;
  and a replay of the first at real time to the drone with the graph check skipped (so the run
  deadline is what is measured): the longest setpoint gap, the rc last sent, SIGTERM to exit;
- hole: a flight, then ``--hole-gb`` of NUL bytes, replayed at real time to the drone: the
  longest setpoint gap, the replay's peak memory, SIGTERM to exit, a traceback;
- line: a 50 MB line of range-like text, replayed flat out: peak memory, exit;
- viewers: ``ui.max_connections`` viewers holding their event streams, then the operator's page
  (the token) and a token-bearing hover: their HTTP statuses;
- overrides: token-bearing hover/resume posts as fast as one client sends them for 3 s: the
  datagrams the drone got and the daemon's log lines meanwhile;
- outputs: ``simulate --output`` over an existing file and over a link to another file: exit
  code, and whether the file or the link's target changed;
- wearer: ``simulate --wearer $'w\\n...'``: exit code, a traceback;
- inference: what the run deadline costs, the bundled model's ``predict_features`` on one row
  (median of 5 x 2000 calls, in µs).

    .venv/bin/python benchmarks/bad_inputs.py                      # this checkout
    .venv/bin/python benchmarks/bad_inputs.py --source-tree ../old  # another version's source
    .venv/bin/python benchmarks/bad_inputs.py --only model,hole

Prints one line per case and a JSON summary as the last line.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import http.client
import itertools
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from tests.onnx_builders import loop_on_label, looping_model
from uwbposed.devtools.simulate import SimOptions, parse_script, simulate
from uwbposed.devtools.standins import StandInTello, free_port

CASES = ("model", "hole", "line", "viewers", "overrides", "outputs", "wearer", "inference")
MOVING = "rc 0 40 0 0"  # forward
SAFE = "rc 0 0 0 0"


def _env(tree: Path | None) -> dict[str, str]:
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = str(tree)
    return env


def _gap_ms(drone: StandInTello, since: float, until: float) -> float | None:
    """The longest time without an rc setpoint at the drone within [since, until], the silence
    from the last one to ``until`` included."""
    ts = [r.t for r in drone.received if r.text.startswith("rc ") and since <= r.t <= until]
    gaps = [b - a for a, b in itertools.pairwise([*ts, until])]
    return round(max(gaps) * 1000, 1) if ts else None


def _hwm_mb(pid: int) -> int | None:
    """The process's peak resident memory so far (VmHWM), MB."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return round(int(line.split()[1]) / 1024)
    return None


def _run(argv: list[str], tree: Path | None, cwd: Path, timeout: float = 120) -> tuple[int, str]:
    p = subprocess.run([sys.executable, "-m", "uwbposed", *argv], env=_env(tree), cwd=cwd, capture_output=True,
                       text=True, timeout=timeout, check=False)
    return p.returncode, p.stderr


def _drone_config(tmp: Path, drone: StandInTello) -> Path:
    cfg = {"robots": [{"name": "drone", "type": "tello", "host": "127.0.0.1", "port": drone.port,
                       "state_port": None}],
           "log": {"format": "json", "level": "info", "stats_interval_s": 3600.0}}
    path = tmp / "drone.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


async def _replay_to_drone(tmp: Path, tree: Path | None, log: Path, drone: StandInTello, *, until: str,
                           then_s: float, extra: list[str], prelude: str = "") -> dict[str, Any]:
    """Replay ``log`` at real time to the drone; ``then_s`` after the log line ``until``, SIGTERM.
    The longest setpoint gap, the rc last sent before it, SIGTERM to exit, peak memory."""
    cfg = _drone_config(tmp, drone)
    argv = ["--log-format", "json", "--log-level", "info", "replay", str(log), "--speed", "1", "--config", str(cfg),
            *extra]
    code = (f"{prelude}\nimport sys\nfrom uwbposed.cli import main\nsys.argv = ['uwbposed', *{argv!r}]\n"
            "raise SystemExit(main())\n")
    err_path = tmp / "replay.stderr"
    with err_path.open("wb") as err:
        proc = subprocess.Popen([sys.executable, "-c", code], env=_env(tree), cwd=tmp,  # noqa: ASYNC220 - polled
                                stdout=subprocess.DEVNULL, stderr=err)
    out: dict[str, Any] = {}
    peak: list[int] = [0]

    def look() -> None:
        peak[0] = max(peak[0], _hwm_mb(proc.pid) or 0)

    try:
        t0 = time.monotonic()
        while until not in err_path.read_text(errors="replace") and proc.poll() is None:
            if time.monotonic() - t0 > 120:
                break
            look()
            await asyncio.sleep(0.05)
        t_mark = time.monotonic()
        while time.monotonic() < t_mark + then_s and proc.poll() is None:
            look()
            await asyncio.sleep(0.05)
        out["exited_by_itself"] = proc.poll() is not None
        sent = time.monotonic()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        while proc.poll() is None and time.monotonic() < sent + 30:
            look()
            await asyncio.sleep(0.05)
        if proc.poll() is None:
            out["sigterm_to_exit_s"] = ">30 (killed)"
            proc.kill()
            proc.wait()
        else:
            out["sigterm_to_exit_s"] = None if out["exited_by_itself"] else round(time.monotonic() - sent, 2)
        out["setpoint_gap_max_ms"] = _gap_ms(drone, t_mark - 1.0, sent)
        rcs = [r for r in drone.received if r.text.startswith("rc ") and r.t <= sent]
        out["last_rc_before_sigterm"] = rcs[-1].text if rcs else None
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    text = err_path.read_text(errors="replace")
    out["exit_code"] = proc.returncode
    out["peak_rss_mb"] = peak[0]
    out["traceback"] = "Traceback" in text
    out["memory_error"] = "MemoryError" in text
    out["model_hung_logged"] = "model_hung" in text
    return out


async def case_model(tmp: Path, tree: Path | None) -> dict[str, Any]:
    from uwbposed.model import DEFAULT_MODEL

    model = loop_on_label(DEFAULT_MODEL, tmp / "forward-loop.onnx", "forward")
    on_zeros = looping_model(tmp / "zeros-loop.onnx", on_zeros=True)
    out: dict[str, Any] = {}
    t = time.monotonic()
    try:
        rc, err = _run(["model", "info", str(model)], tree, tmp, timeout=60)
        out["model_info"] = {"exit_code": rc, "s": round(time.monotonic() - t, 2),
                             "line": err.strip().splitlines()[-1][:160] if err.strip() else ""}
    except subprocess.TimeoutExpired:
        out["model_info"] = {"exit_code": None, "s": ">60 (killed)"}
    t = time.monotonic()
    try:
        rc, err = _run(["model", "info", str(on_zeros)], tree, tmp, timeout=60)
        out["model_info_loops_on_zeros"] = {"exit_code": rc, "s": round(time.monotonic() - t, 2)}
    except subprocess.TimeoutExpired:
        out["model_info_loops_on_zeros"] = {"exit_code": None, "s": ">60 (killed)"}
    log = tmp / "flight.uwblog"
    simulate(parse_script("standby:6,takeoff:3,forward:8"), log, SimOptions(seed=5))
    # The graph check skipped (where there is one), so what stops the run is the deadline.
    prelude = "import uwbposed.model as m\nif hasattr(m, 'check_graph'): m.check_graph = lambda *a: None"
    async with StandInTello() as drone:
        out["replay"] = await _replay_to_drone(tmp, tree, log, drone, until='"state": "takeoff"', then_s=8.0,
                                               extra=["--model", str(model)], prelude=prelude)
    return out


async def case_hole(tmp: Path, tree: Path | None, hole_gb: float) -> dict[str, Any]:
    log = tmp / "flight-and-hole.uwblog"
    simulate(parse_script("standby:6,takeoff:3,forward:4"), log, SimOptions(seed=6))
    with log.open("r+b") as f:
        f.truncate(log.stat().st_size + int(hole_gb * (1 << 30)))
    async with StandInTello() as drone:
        out = await _replay_to_drone(tmp, tree, log, drone, until='"state": "forward"', then_s=8.0, extra=[])
    out["hole_gb"] = hole_gb
    return out


def case_line(tmp: Path, tree: Path | None) -> dict[str, Any]:
    log = tmp / "long-line.uwblog"
    with log.open("w") as f:
        f.write("# uwbposed-log 1\n1750000000.000000\t3;2;1.55;1.55;0.00;0.00\n")
        f.write("3;2;1.55;1.55;0.00;0.00;" * (50 * 2**20 // 24))
        f.write("\n1750000001.000000\t3;2;1.55;1.55;0.00;0.00\n")
    code = ("import resource, subprocess, sys\n"
            f"p = subprocess.run([sys.executable, '-m', 'uwbposed', 'replay', {str(log)!r}, '--no-model', "
            "'--speed', '0'], capture_output=True, text=True)\n"
            "print(p.returncode, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, "
            "int('Traceback' in p.stderr))\n")
    p = subprocess.run([sys.executable, "-c", code], env=_env(tree), cwd=tmp, capture_output=True, text=True,
                       timeout=300, check=False)
    rc, rss, tb = p.stdout.split()
    return {"line_mb": 50, "exit_code": int(rc), "peak_rss_mb": round(int(rss) / 1024), "traceback": tb == "1"}


async def _daemon(tmp: Path, tree: Path | None, drone: StandInTello, port: int,
                  ui: dict[str, Any]) -> tuple[asyncio.subprocess.Process, Path, Path]:
    from service_latency import PTY, Pty

    link = tmp / "uwb"
    pty = Pty(link)
    sock = tmp / "ctl" / "control.sock"
    cfg = {"source": {"serial": {"port": str(link), **PTY}}, "control": {"socket": str(sock)},
           "ui": {"listen": f"127.0.0.1:{port}", **ui},
           "robots": [{"name": "drone", "type": "tello", "host": "127.0.0.1", "port": drone.port,
                       "state_port": None}],
           "log": {"format": "json", "level": "info", "stats_interval_s": 3600.0}}
    (tmp / "d.yaml").write_text(yaml.safe_dump(cfg))
    err_path = tmp / "daemon.stderr"
    with err_path.open("wb") as err:
        proc = await asyncio.create_subprocess_exec(sys.executable, "-m", "uwbposed", "run", "--config",
                                                    str(tmp / "d.yaml"), env=_env(tree), cwd=tmp,
                                                    stdout=asyncio.subprocess.DEVNULL, stderr=err)
    proc.pty = pty  # type: ignore[attr-defined]
    t0 = time.monotonic()
    while not sock.exists() and time.monotonic() - t0 < 60:  # noqa: ASYNC110 - a file another process makes
        await asyncio.sleep(0.1)
    return proc, sock, err_path


async def _stop(proc: asyncio.subprocess.Process) -> int | None:
    if proc.returncode is None:
        proc.terminate()
        try:
            await asyncio.wait_for(proc.wait(), 15)
        except TimeoutError:
            proc.kill()
            await proc.wait()
    proc.pty.close()  # type: ignore[attr-defined]
    return proc.returncode


def _token_url(sock: Path) -> str:
    from uwbposed.components.control import request

    return str(request(sock, "ui-url")["url"])


def _http(port: int, method: str, path: str, headers: dict[str, str] | None = None) -> int:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        conn.request(method, path, headers=headers or {})
        return conn.getresponse().status
    except OSError:
        return -1
    finally:
        conn.close()


async def case_viewers(tmp: Path, tree: Path | None, viewers: int) -> dict[str, Any]:
    port = free_port()
    held: list[socket.socket] = []
    async with StandInTello() as drone:
        proc, sock, _ = await _daemon(tmp, tree, drone, port, {"max_connections": viewers})
        try:
            url = await asyncio.to_thread(_token_url, sock)
            token = url.split("token=", 1)[1]
            for _ in range(viewers):
                s = socket.create_connection(("127.0.0.1", port), timeout=5)
                s.sendall(f"GET /api/events HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode())
                held.append(s)
            await asyncio.sleep(1.0)
            extra_viewer = await asyncio.to_thread(_http, port, "GET", "/api/status")
            page = await asyncio.to_thread(_http, port, "GET", f"/?token={token}")
            hover = await asyncio.to_thread(_http, port, "POST", "/api/override/hover",
                                            {"Authorization": f"Bearer {token}"})
        finally:
            for s in held:
                s.close()
            rc = await _stop(proc)
    return {"viewers": viewers, "one_viewer_more": extra_viewer, "operator_page": page, "operator_hover": hover,
            "exit_code": rc}


async def case_overrides(tmp: Path, tree: Path | None, seconds: float) -> dict[str, Any]:
    from service_latency import feed, script_lines

    port = free_port()
    stop_feed = asyncio.Event()
    async with StandInTello() as drone:
        proc, sock, err_path = await _daemon(tmp, tree, drone, port, {})
        feeder = asyncio.create_task(feed(proc.pty, script_lines("standby:6,takeoff:3,up:900"),  # type: ignore[attr-defined]
                                          stop_feed))
        try:
            url = await asyncio.to_thread(_token_url, sock)
            token = url.split("token=", 1)[1]
            t0 = time.monotonic()
            flying = False
            while not flying and time.monotonic() - t0 < 60:  # the drone flies up
                flying = "rc 0 0 40 0" in [r.text for r in drone.received[-5:]]
                await asyncio.sleep(0.1)
            n0, lines0 = len(drone.received), err_path.read_bytes().count(b"\n")

            def flood() -> int:
                conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
                sent, end = 0, time.monotonic() + seconds
                try:
                    for command in itertools.cycle(("hover", "resume")):
                        if time.monotonic() >= end:
                            break
                        conn.request("POST", f"/api/override/{command}", headers={"Authorization": f"Bearer {token}"})
                        conn.getresponse().read()
                        sent += 1
                finally:
                    conn.close()
                return sent

            sent = await asyncio.to_thread(flood)
            await asyncio.sleep(0.5)
            datagrams = len(drone.received) - n0
            text = err_path.read_text(errors="replace")
            lines = text.count("\n") - lines0
            warnings = sum(1 for x in text.splitlines()[lines0:] if '"level": "warning"' in x)
        finally:
            stop_feed.set()
            feeder.cancel()
            await asyncio.gather(feeder, return_exceptions=True)
            rc = await _stop(proc)
    return {"seconds": seconds, "overrides_sent": sent, "overrides_per_s": round(sent / seconds),
            "datagrams_at_drone": datagrams, "datagrams_per_s": round(datagrams / seconds),
            "daemon_log_lines": lines, "warnings": warnings, "exit_code": rc}


def case_outputs(tmp: Path, tree: Path | None) -> dict[str, Any]:
    existing = tmp / "existing.uwblog"
    existing.write_text("my recording\n")
    rc1, _ = _run(["simulate", "up:1", "--output", str(existing)], tree, tmp)
    victim = tmp / "victim.txt"
    victim.write_text("precious\n")
    link = tmp / "linked.uwblog"
    link.symlink_to(victim)
    rc2, _ = _run(["simulate", "up:1", "--output", str(link)], tree, tmp)
    return {"over_a_file": {"exit_code": rc1, "file_overwritten": existing.read_text() != "my recording\n"},
            "through_a_link": {"exit_code": rc2, "target_overwritten": victim.read_text() != "precious\n"}}


def case_wearer(tmp: Path, tree: Path | None) -> dict[str, Any]:
    rc, err = _run(["simulate", "up:1", "--wearer", "w\n# label: land", "--output", str(tmp / "w.uwblog")], tree, tmp)
    return {"exit_code": rc, "traceback": "Traceback" in err, "stderr_lines": len(err.strip().splitlines())}


def case_inference(tmp: Path, tree: Path | None) -> dict[str, Any]:
    code = ("import statistics, time\nimport numpy as np\nfrom uwbposed.model import PostureModel\n"
            "m = PostureModel.load()\nrow = np.zeros((1, m.n_features), np.float32)\nruns = []\n"
            "for _ in range(5):\n    t = time.perf_counter_ns()\n    for _ in range(2000):\n"
            "        m.predict_features(row)\n    runs.append((time.perf_counter_ns() - t) / 2000 / 1e3)\n"
            "print(round(statistics.median(runs), 1))\n")
    p = subprocess.run([sys.executable, "-c", code], env=_env(tree), cwd=tmp, capture_output=True, text=True,
                       timeout=300, check=False)
    return {"predict_features_one_row_us": float(p.stdout.strip() or "nan")}


async def run(args: argparse.Namespace) -> dict[str, Any]:
    only = args.only.split(",") if args.only else CASES
    out: dict[str, Any] = {"source_tree": str(args.source_tree) if args.source_tree else "this checkout"}
    for case in only:
        with tempfile.TemporaryDirectory() as d:
            tmp = Path(d)
            if case == "model":
                out[case] = await case_model(tmp, args.source_tree)
            elif case == "hole":
                out[case] = await case_hole(tmp, args.source_tree, args.hole_gb)
            elif case == "line":
                out[case] = case_line(tmp, args.source_tree)
            elif case == "viewers":
                out[case] = await case_viewers(tmp, args.source_tree, args.viewers)
            elif case == "overrides":
                out[case] = await case_overrides(tmp, args.source_tree, args.seconds)
            elif case == "outputs":
                out[case] = case_outputs(tmp, args.source_tree)
            elif case == "wearer":
                out[case] = case_wearer(tmp, args.source_tree)
            elif case == "inference":
                out[case] = case_inference(tmp, args.source_tree)
        print(f"{case}: {json.dumps(out[case])}", flush=True)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--source-tree", type=Path, default=None, help="run this version's source instead")
    ap.add_argument("--only", default="", help=f"comma-separated cases of {', '.join(CASES)} (default: all)")
    ap.add_argument("--hole-gb", type=float, default=3.0, help="NUL bytes after the flight (sparse)")
    ap.add_argument("--viewers", type=int, default=64, help="viewers holding event streams (ui.max_connections)")
    ap.add_argument("--seconds", type=float, default=3.0, help="the override flood's length")
    args = ap.parse_args(argv)
    if args.source_tree is not None:
        args.source_tree = args.source_tree.resolve()
    print(json.dumps(asyncio.run(run(args))))
    return 0


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        raise SystemExit(main())
