"""A rogue process on the Zenoh posture bus against real daemons: does any of its actions move a robot?

The documented two-machine layout on 127.0.0.1: the wearer's daemon (a ``uwbposed run`` reading a
pseudo-terminal fed with a simulated wearer, its ``zenoh`` robot a listening peer, as
etc/pi-listener.yaml) and the base station's daemon (``source: zenoh`` connected to it, flying
the stand-in Tello over UDP, its control socket and live view). The rogue is a Zenoh session in
this process, without the wearer's key. With ``--key`` (the default) both daemons seal and check
with the wearer's key; ``--no-key`` runs them unauthenticated (what a tree without keys can run:
``--source-tree``). Scenarios, each with fresh daemons:

- ``alone``: the wearer's daemon is off and the rogue listens in its place: its token and
  postures (standby, takeoff, forward at 10 Hz for 6 s). What reached the drone.
- ``ahead``: with the wearer standing in standby, the rogue connects to the wearer's daemon (it is
  relayed to the base station) and sends one ``forward`` 4.5 s ahead of the clock and one whose
  ``t`` has 400 digits. What reached the drone, and the real wearer's messages the base refused
  in the 3 s after (``time_backwards``), the base's ERROR lines, its refusals.
- ``hover``: the wearer flies the drone forward; the operator's ``ctl hover`` on the wearer's
  daemon (five times): from the request to the first hover at the drone, and the moving
  setpoints after it.
- ``token``: both daemons are clients of a router (the rogue's session), which holds
  ``uwbposed/w1/alive`` and a copy of every token it sees of w1; the wearer's daemon is killed
  (SIGKILL): whether the base logs ``remote_wearer_lost``, and how long the drone flew on.
- ``flood``: the rogue declares ``--tokens`` liveliness tokens (20,000) on the wearer's daemon:
  the base's ``ctl status`` size, one live-view event stream's bytes per second, the longest gap
  between the drone's setpoints, then SIGTERM to both daemons: their exit codes and exit times.

    .venv/bin/python benchmarks/hostile_bus.py
    .venv/bin/python benchmarks/hostile_bus.py --no-key --source-tree ../before   # a tree without keys
    .venv/bin/python benchmarks/hostile_bus.py --only flood --repeat 5

Prints one line per scenario and a JSON summary as the last line.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import itertools
import json
import os
import signal
import statistics
import sys
import tempfile
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from service_latency import HOVER, PTY, Pty, eventually, feed, script_lines

from uwbposed.bus import make_key
from uwbposed.components.control import request
from uwbposed.devtools.standins import StandInTello, free_port

FORWARD = "rc 0 40 0 0"
POSTURE = "uwbposed/w1/posture"
SCENARIOS = ("alone", "ahead", "hover", "token", "flood")


class Daemon:
    """A ``uwbposed run`` subprocess and its JSON log."""

    def __init__(self, name: str, cfg: dict[str, Any], tmp: Path, source_tree: Path | None) -> None:
        self.name, self.tmp = name, tmp
        self.config = tmp / f"{name}.yaml"
        self.config.write_text(yaml.safe_dump(cfg))
        self.log = tmp / f"{name}.stderr"
        self.env = dict(os.environ)
        if source_tree is not None:
            self.env["PYTHONPATH"] = str(source_tree)
        self.proc: asyncio.subprocess.Process | None = None

    async def start(self) -> Daemon:
        with self.log.open("wb") as err:
            self.proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "uwbposed", "run", "--config", str(self.config), env=self.env, cwd=self.tmp,
                stdout=asyncio.subprocess.DEVNULL, stderr=err)
        return self

    def events(self) -> list[dict[str, Any]]:
        out = []
        for line in self.log.read_text(errors="replace").splitlines():
            with contextlib.suppress(ValueError):
                d = json.loads(line)
                if isinstance(d, dict):
                    out.append(d)
        return out

    async def stop(self, sig: int = signal.SIGTERM) -> tuple[int | None, float]:
        """Send ``sig``; the exit code and how long the exit took (s)."""
        assert self.proc is not None
        if self.proc.returncode is not None:
            return self.proc.returncode, 0.0
        t0 = time.monotonic()
        self.proc.send_signal(sig)
        try:
            await asyncio.wait_for(self.proc.wait(), 30)
        except TimeoutError:
            self.proc.kill()
            await self.proc.wait()
        return self.proc.returncode, round(time.monotonic() - t0, 2)


class Rogue:
    """A Zenoh session without the wearer's key: listening in the wearer's place, or a client of it."""

    def __init__(self) -> None:
        self.session: Any = None
        self.tokens: list[Any] = []

    async def open(self, *, listen: str | None = None, connect: str | None = None) -> Rogue:
        import zenoh

        def open_blocking() -> Any:
            cfg = zenoh.Config()
            cfg.insert_json5("mode", '"peer"' if listen else '"client"')
            cfg.insert_json5("scouting/multicast/enabled", "false")
            cfg.insert_json5("listen/endpoints", json.dumps([listen] if listen else []))
            cfg.insert_json5("connect/endpoints", json.dumps([connect] if connect else []))
            return zenoh.open(cfg)

        self.session = await asyncio.to_thread(open_blocking)
        return self

    def posture(self, posture: str | None, t: float | None = None, raw_t: str | None = None) -> None:
        text = json.dumps({"t": time.time() if t is None else t, "posture": posture, "confidence": 0.99,
                           "wearer": "w1"})
        if raw_t is not None:
            text = json.dumps({"t": 0, "posture": posture}).replace('"t": 0', f'"t": {raw_t}')
        self.session.put(POSTURE, text.encode())

    def token(self, key: str) -> None:
        self.tokens.append(self.session.liveliness().declare_token(key))

    def copy_tokens(self, pattern: str) -> list[str]:
        """Declare a token of our own on every key of ``pattern`` the bus has."""
        keys = [str(r.ok.key_expr) for r in self.session.liveliness().get(pattern, timeout=2.0) if r.ok is not None]
        for key in keys:
            self.token(key)
        return keys

    async def close(self) -> None:
        def close_blocking() -> None:
            for t in self.tokens:
                with contextlib.suppress(Exception):
                    t.undeclare()
            self.session.close()

        await asyncio.to_thread(close_blocking)


@contextlib.asynccontextmanager
async def rogue(**where: str) -> AsyncIterator[Rogue]:
    r = await Rogue().open(**where)
    try:
        yield r
    finally:
        await r.close()


class Layout:
    """The wearer's daemon (``pi``) and the base station's (``base``) on 127.0.0.1."""

    def __init__(self, args: argparse.Namespace, tmp: Path, drone: StandInTello, hub: bool = False) -> None:
        """``hub``: both daemons are clients of a router at ``endpoint`` (the rogue's own session)."""
        self.args, self.tmp, self.drone = args, tmp, drone
        self.port, self.ui_port = free_port(), free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        where = {"mode": "client", "connect": [self.endpoint]} if hub else \
            {"mode": "peer", "listen": [self.endpoint], "require_peer": False}
        self.key = tmp / "w1.key"
        if args.key and not self.key.exists():
            fd = os.open(self.key, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            with os.fdopen(fd, "w") as f:
                f.write(make_key())
        auth = {"key_file": str(self.key)} if args.key else {}
        self.pi_sock, self.base_sock = tmp / "pi" / "control.sock", tmp / "base" / "control.sock"
        self.link = tmp / "uwb"
        log = {"format": "json", "level": "info", "stats_interval_s": 3600.0}
        self.pi_cfg = {
            "source": {"serial": {"port": str(self.link), **PTY}}, "wearer": "w1",
            "control": {"socket": str(self.pi_sock)}, "log": log,
            "robots": [{"name": "bus", "type": "zenoh", **where, "reconnect_min_s": 0.05, "reconnect_max_s": 0.2,
                        "connect_timeout_s": 0.5, **auth}]}
        self.base_cfg = {
            "source": {"zenoh": {"wearer": "w1", "connect": [self.endpoint], "reconnect_min_s": 0.05,
                                 "reconnect_max_s": 0.2, "connect_timeout_s": 0.5, **auth}},
            "control": {"socket": str(self.base_sock)}, "ui": {"listen": f"127.0.0.1:{self.ui_port}"}, "log": log,
            "robots": [{"name": "drone", "type": "tello", "host": "127.0.0.1", "port": drone.port,
                        "state_port": None, "stall_s": 0.5,
                        # 8889 may be another's on a shared machine (a tree without local_port: its own port)
                        **({} if args.source_tree else {"local_port": 0})}]}
        self.pi: Daemon | None = None
        self.base: Daemon | None = None
        self.pty: Pty | None = None
        self._feeder: asyncio.Task[None] | None = None
        self._stop_feed = asyncio.Event()

    async def start(self, script: str | None) -> None:
        """The base station; and the wearer's daemon fed ``script`` (None: no wearer's daemon)."""
        tree = self.args.source_tree
        if script is not None:
            self.pty = Pty(self.link)
            self.pi = await Daemon("pi", self.pi_cfg, self.tmp, tree).start()
        self.base = await Daemon("base", self.base_cfg, self.tmp, tree).start()
        await eventually(lambda: self.drone.commands("command") and self.base_sock.exists(), 30)
        if script is not None:
            assert self.pty is not None
            await eventually(lambda: self.pi_sock.exists(), 30)
            self._feeder = asyncio.create_task(feed(self.pty, script_lines(script), self._stop_feed))

    def dump(self) -> None:
        for d in (self.pi, self.base):
            if d is not None:
                print(d.name, d.log.read_text(errors="replace")[-3000:], file=sys.stderr)

    def status(self, sock: Path) -> dict[str, Any]:
        answer: dict[str, Any] = request(sock, "status", 10.0)["status"]
        return answer

    async def close(self) -> dict[str, Any]:
        self._stop_feed.set()
        if self._feeder is not None:
            self._feeder.cancel()
            await asyncio.gather(self._feeder, return_exceptions=True)
            self._feeder = None
        out = {}
        for d in (self.base, self.pi):
            if d is not None:
                out[d.name] = await d.stop()
        if self.pty is not None:
            self.pty.close()
            self.pty = None
            self.link.unlink(missing_ok=True)
        for sock in (self.pi_sock, self.base_sock):
            sock.unlink(missing_ok=True)
        return out


def moved(drone: StandInTello, since: int) -> dict[str, int]:
    """The moves the drone got from datagram ``since`` on: takeoffs and non-zero setpoints."""
    cmds = [r.text for r in drone.received[since:]]
    return {"takeoff": sum(c == "takeoff" for c in cmds),
            "moving_setpoints": sum(c.startswith("rc ") and c != HOVER for c in cmds)}


def gap_ms(drone: StandInTello, since: float, until: float) -> float:
    ts = [r.t for r in drone.received if r.text.startswith("rc ") and since <= r.t <= until]
    return round(max((b - a for a, b in itertools.pairwise(ts)), default=float("nan")) * 1000, 1)


def refused(layout: Layout) -> dict[str, int]:
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
        return dict(layout.status(layout.base_sock)["remote"]["refused"])
    return {}


async def alone(layout: Layout) -> dict[str, Any]:
    async with rogue(listen=layout.endpoint) as r:
        await layout.start(None)
        r.token("uwbposed/w1/alive")
        n = len(layout.drone.received)
        for posture, seconds in (("standby", 3.0), ("takeoff", 2.0), ("forward", 2.0)):
            for _ in range(int(seconds * 10)):
                r.posture(posture)
                await asyncio.sleep(0.1)
        return {"rogue_moved": moved(layout.drone, n), "refused": refused(layout)}


async def ahead(layout: Layout) -> dict[str, Any]:
    await layout.start("standby:600")
    await asyncio.to_thread(eventually_sync, lambda: layout.status(layout.base_sock)["remote"]["alive"], 30)
    async with rogue(connect=layout.endpoint) as r:
        await asyncio.sleep(1.0)  # the rogue's session known at the base station
        before = refused(layout)
        received0 = layout.status(layout.base_sock)["remote"]["received"]
        n, t0 = len(layout.drone.received), time.monotonic()
        r.posture("forward", t=time.time() + 4.5)
        r.posture("forward", raw_t="9" * 400)
        await asyncio.sleep(3.0)
        after = refused(layout)
        status = layout.status(layout.base_sock)
    assert layout.base is not None
    errors = [e for e in layout.base.events() if e.get("level") in ("error", "critical")]
    return {"rogue_moved": moved(layout.drone, n),
            "refused_in_3s": {k: v - before.get(k, 0) for k, v in after.items() if v - before.get(k, 0)},
            "wearer_messages_taken_in_3s": status["remote"]["received"] - received0,
            "base_error_lines": len(errors), "setpoint_gap_max_ms": gap_ms(layout.drone, t0, time.monotonic()),
            "fail_safe_events": sum(e.get("event") == "fail_safe" for e in layout.base.events())}


def eventually_sync(cond: Any, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
            if cond():
                return
        time.sleep(0.05)
    raise TimeoutError(f"not true after {timeout_s} s")


async def hover(layout: Layout, repeats: int = 5) -> dict[str, Any]:
    await layout.start("standby:6,takeoff:3,forward:600")
    drone = layout.drone
    await eventually(lambda: FORWARD in drone.commands("rc"), 60)
    latencies, moving_after = [], []
    for _ in range(repeats):
        await eventually(lambda: drone.received[-1].text == FORWARD, 20)
        n, t0 = len(drone.received), time.monotonic()
        await asyncio.to_thread(request, layout.pi_sock, "hover", 10.0)
        with contextlib.suppress(TimeoutError):
            await eventually(lambda n=n: any(r.text == HOVER for r in drone.received[n:]), 10)
        first = next((r for r in drone.received[n:] if r.text == HOVER), None)
        await asyncio.sleep(1.0)
        latencies.append(round((first.t - t0) * 1000, 1) if first else None)
        moving_after.append(sum(r.text == FORWARD for r in drone.received[n:] if r.t > (first.t if first else t0)))
        await asyncio.to_thread(request, layout.pi_sock, "resume", 10.0)
    measured = [x for x in latencies if x is not None]
    return {"hover_at_drone_ms": latencies, "p50_ms": statistics.median(measured) if measured else None,
            "max_ms": max(measured) if measured else None, "forward_after_first_hover": moving_after}


async def token(layout: Layout) -> dict[str, Any]:
    async with rogue(listen=layout.endpoint) as r:  # the router both daemons are clients of
        await layout.start("standby:6,takeoff:3,forward:600")
        drone = layout.drone
        await eventually(lambda: drone.received[-1].text == FORWARD, 60)
        r.token("uwbposed/w1/alive")
        copied = await asyncio.to_thread(r.copy_tokens, "uwbposed/w1/alive/**")
        await asyncio.sleep(1.0)
        assert layout.pi is not None and layout.base is not None
        n, t0 = len(drone.received), time.monotonic()
        await layout.pi.stop(signal.SIGKILL)
        with contextlib.suppress(TimeoutError):
            await eventually(lambda: any(x.text == HOVER for x in drone.received[n:]), 10)
        first = next((x for x in drone.received[n:] if x.text == HOVER), None)
        await asyncio.sleep(2.0)
        lost = [e for e in layout.base.events() if e.get("event") == "remote_wearer_lost"]
    return {"tokens_copied": copied, "remote_wearer_lost": [e.get("reason", "") for e in lost],
            "hover_after_kill_ms": round((first.t - t0) * 1000, 1) if first else None,
            "forward_after_kill": sum(x.text == FORWARD for x in drone.received[n:])}


async def viewer_bytes(port: int, seconds: float) -> int:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write(f"GET /api/events HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode())
    n, end = 0, time.monotonic() + seconds
    try:
        while (left := end - time.monotonic()) > 0:
            try:
                chunk = await asyncio.wait_for(reader.read(65536), left)
            except TimeoutError:
                break
            if not chunk:
                break
            n += len(chunk)
    finally:
        writer.close()
    return n


async def flood(layout: Layout, tokens: int) -> dict[str, Any]:
    await layout.start("standby:600")
    await asyncio.to_thread(eventually_sync, lambda: layout.status(layout.base_sock)["remote"]["alive"], 30)
    async with rogue(connect=layout.endpoint) as r:
        t0 = time.monotonic()
        await asyncio.to_thread(lambda: [r.token(f"uwbposed/r{i}/alive") for i in range(tokens)])
        declared_s = round(time.monotonic() - t0, 1)
        await asyncio.sleep(3.0)
        base_status = len(json.dumps(request(layout.base_sock, "status", 10.0)))  # the answer ctl prints
        pi_status = len(json.dumps(request(layout.pi_sock, "status", 10.0)))
        sse = await viewer_bytes(layout.ui_port, 5.0)
        gap = gap_ms(layout.drone, t0, time.monotonic())
        exits = await layout.close()  # SIGTERM while the rogue's tokens are all there
    assert layout.base is not None and layout.pi is not None
    aborts = [d.name for d in (layout.base, layout.pi) if "FATAL" in d.log.read_text(errors="replace")]
    stops = {d.name: stop_s(d) for d in (layout.base, layout.pi)}
    return {"tokens": tokens, "declare_s": declared_s, "base_status_bytes": base_status,
            "pi_status_bytes": pi_status, "sse_bytes_per_s": round(sse / 5.0), "setpoint_gap_max_ms": gap,
            "exit": {k: {"code": v[0], "s": v[1], "stopping_to_stopped_s": stops[k]} for k, v in exits.items()},
            "fatal_in_log": aborts}


def stop_s(daemon: Daemon) -> float | None:
    """From the daemon's ``stopping`` log line to its ``stopped``: its own shutdown, in its log."""
    from datetime import datetime

    ts = {e["event"]: datetime.fromisoformat(e["timestamp"]) for e in daemon.events()
          if e.get("event") in ("stopping", "stopped") and "timestamp" in e}
    if len(ts) < 2:
        return None
    return round((ts["stopped"] - ts["stopping"]).total_seconds(), 2)


async def run(args: argparse.Namespace, name: str, tmp: Path) -> dict[str, Any]:
    async with StandInTello() as drone:
        layout = Layout(args, tmp, drone, hub=name == "token")
        try:
            if name == "alone":
                return await alone(layout)
            if name == "ahead":
                return await ahead(layout)
            if name == "hover":
                return await hover(layout)
            if name == "token":
                return await token(layout)
            return await flood(layout, args.tokens)
        except Exception:
            layout.dump()
            raise
        finally:
            await layout.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--key", action=argparse.BooleanOptionalAction, default=True,
                    help="both daemons seal and check with the wearer's key (--no-key: an unauthenticated bus)")
    ap.add_argument("--only", choices=SCENARIOS, action="append", help="run these scenarios (default: all)")
    ap.add_argument("--tokens", type=int, default=20_000, help="the rogue's tokens in the flood")
    ap.add_argument("--repeat", type=int, default=1, help="run each scenario this many times")
    ap.add_argument("--source-tree", type=Path, default=None, help="run the daemons from this source tree")
    args = ap.parse_args(argv)
    summary: dict[str, Any] = {"key": args.key}
    for name in args.only or SCENARIOS:
        results = []
        for _ in range(args.repeat):
            with tempfile.TemporaryDirectory() as d:
                results.append(asyncio.run(run(args, name, Path(d))))
            print(f"{name}: {json.dumps(results[-1])}", flush=True)
        summary[name] = results if args.repeat > 1 else results[0]
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
