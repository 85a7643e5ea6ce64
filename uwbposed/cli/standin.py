"""``uwbposed standin tello|turtlebot4``: a stand-in robot to try a config without hardware
(:mod:`uwbposed.devtools.standins`). Each prints what it receives until Ctrl-C."""

from __future__ import annotations

import argparse
import asyncio
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from uwbposed.cli.common import examples
from uwbposed.exits import EX_CANTCREAT, EX_NOINPUT, EX_UNAVAILABLE, EX_USAGE
from uwbposed.signals import on_stop_signals


def add_commands(sub: Any) -> None:
    p = sub.add_parser("standin", help="a stand-in Tello, TurtleBot 4, or UWB listener with a simulated wearer",
                       description="Stand-ins on this machine, to try a config or a guided session with no "
                                   "hardware: the robots print every message they receive, the listener ranges "
                                   "a simulated wearer on pseudo-terminals; until Ctrl-C.",
                       epilog=examples("uwbposed standin tello", "uwbposed standin turtlebot4",
                                       "uwbposed standin listener"))
    kinds = p.add_subparsers(dest="standin", required=True, metavar="DEVICE")

    t = kinds.add_parser(
        "tello", help="a UDP server that answers like a Tello (SDK 1.3) and streams its state",
        description="Answers `ok` to `command`, takeoff, land and the moves, a value to the read commands "
                    "(battery?), nothing to rc, like the drone; once it gets `command` it streams state "
                    "datagrams to the sender's --state-port. Point a robot at it with\n"
                    "  robots: [{name: tello, type: tello, host: 127.0.0.1, port: 8889}]",
        epilog=examples("uwbposed standin tello",
                        "uwbposed standin tello --port 9889   # and port: 9889 in the robot's config",
                        "uwbposed replay rec.uwblog --config etc/demo.yaml --speed 1   # in another terminal"))
    t.add_argument("--host", default="127.0.0.1", help="address to listen on")
    t.add_argument("--port", type=int, default=8889, help="UDP port of the SDK commands (the drone's is 8889)")
    t.add_argument("--state-port", type=int, default=8890,
                   help="the sender's port the state stream goes to (the robot's state_port)")
    t.add_argument("--no-state", action="store_true", help="send no state stream (a drone without one)")
    t.add_argument("--battery", type=int, default=87, help="battery percentage it reports")
    t.add_argument("--first-port-only", action="store_true",
                   help="answer only the port the first datagram came from, as a Tello EDU does (a client "
                        "that reconnects from a new port gets no answers)")
    t.set_defaults(func=cmd_standin_tello)

    b = kinds.add_parser(
        "turtlebot4", help="a Zenoh peer that decodes cmd_vel (Twist, TwistStamped) and the posture stream",
        description="A listening Zenoh peer (scouting off), as zenoh-bridge-ros2dds is on the robot: it "
                    "prints every sample on --key, cmd_vel decoded from CDR (Twist or TwistStamped), posture "
                    "stream messages as JSON. Point robots at it with\n"
                    "  robots: [{name: tb4, type: turtlebot4, connect: [tcp/127.0.0.1:7447], namespace: robot1},\n"
                    "           {name: bus, type: zenoh, connect: [tcp/127.0.0.1:7447]}]",
        epilog=examples("uwbposed standin turtlebot4",
                        "uwbposed standin turtlebot4 --listen tcp/0.0.0.0:7447 --key 'robot1/**'"))
    b.add_argument("--listen", default="tcp/127.0.0.1:7447", metavar="ENDPOINT", help="Zenoh endpoint to listen on")
    b.add_argument("--key", default="**", help="key expression to print (** is everything)")
    b.set_defaults(func=cmd_standin_turtlebot4)

    w = kinds.add_parser(
        "listener", help="the TIERS listener and node 1 on pseudo-terminals, ranging a simulated wearer",
        description="Two pseudo-terminals that behave as the TIERS ToF boards: the listener prints the pair "
                    "lines of a simulated wearer (body geometry measured on real recordings) holding whichever "
                    "posture you type, or a recording's lines; node 1 gates every cycle as the firmware does "
                    "(an 's' before each, 'r' resets, each byte read as its 8N1 UART would). It prints the "
                    "device paths to give `uwbposed enroll`, `collect`, `record` or a config; ptys take 8N1 "
                    "only (--bytesize 8 --parity N --stopbits 1).",
        epilog=examples("uwbposed standin listener",
                        "uwbposed standin listener --cycle standby:5,up:5,down:5",
                        "uwbposed standin listener --no-gate --recording session.uwblog"))
    w.add_argument("--dir", type=Path, default=None,
                   help="where to put the two device links, uwb-listener and uwb-node1 (default: a new "
                        "temporary folder)")
    w.add_argument("--posture", default="standby", help="the posture the wearer holds at the start")
    w.add_argument("--cycle", default=None, metavar="SCRIPT",
                   help="hold each posture of SCRIPT (posture:seconds,...) in turn, over and over")
    w.add_argument("--recording", type=Path, default=None, help="play this .uwblog's lines (looped) instead")
    w.add_argument("--no-gate", action="store_true",
                   help="no node 1: the listener ranges on its own (a cycle every 76 ms)")
    w.add_argument("--body", default=None, help="the simulated wearer's body (person1 to person4; default: the "
                   "median of all)")
    w.add_argument("--seed", type=int, default=0, help="random seed of the simulation")
    w.set_defaults(func=cmd_standin_listener)


def _now() -> str:
    t = time.time()
    return time.strftime("%H:%M:%S", time.localtime(t)) + f".{int(t % 1 * 1000):03d}"


async def _until_stopped() -> None:
    stop = asyncio.Event()
    with on_stop_signals(stop.set):
        await stop.wait()


def cmd_standin_tello(args: argparse.Namespace) -> int:
    from uwbposed.devtools.standins import Received, StandInTello

    first: list[tuple[str, int]] = []

    def show(r: Received, answer: str | None) -> None:
        first[:] = first or [r.addr]
        reply = f"  -> {answer}" if answer is not None else ""
        if args.first_port_only and r.addr != first[0]:
            reply = f"  (not answered: the first datagram came from port {first[0][1]})"
        print(f"{_now()}  {r.addr[0]}:{r.addr[1]}  {r.text}{reply}", flush=True)

    async def main() -> int:
        drone = StandInTello(host=args.host, port=args.port, battery=args.battery, on_datagram=show,
                             first_port_only=args.first_port_only,
                             state_port=None if args.no_state else args.state_port)
        try:
            await drone.start()
        except OSError as e:
            print(f"error: cannot listen on {args.host}:{args.port}: {e.strerror or e}", file=sys.stderr)
            return EX_UNAVAILABLE
        state = "no state stream" if args.no_state else f"state to the sender's port {args.state_port}"
        print(f"stand-in Tello on {drone.host}:{drone.port} ({state}); Ctrl-C stops it", flush=True)
        try:
            await _until_stopped()
        finally:
            await drone.stop()
        return 0

    return asyncio.run(main())


def cmd_standin_turtlebot4(args: argparse.Namespace) -> int:
    from uwbposed.devtools.standins import StandInZenohPeer, describe_sample

    def show(key: str, payload: bytes) -> None:
        print(f"{_now()}  {key}  {describe_sample(payload)}", flush=True)

    async def main() -> int:
        peer = StandInZenohPeer(args.listen, [args.key], on_sample=show)
        try:
            await peer.open()
        except Exception as e:  # noqa: BLE001 - zenoh raises its own ZError for a bad or busy endpoint
            print(f"error: cannot listen on {args.listen}: {str(e).splitlines()[0] if str(e) else e!r}",
                  file=sys.stderr)
            return EX_UNAVAILABLE
        print(f"stand-in TurtleBot 4: a Zenoh peer listening on {args.listen}, printing {args.key}; "
              "Ctrl-C stops it", flush=True)
        try:
            await _until_stopped()
        finally:
            await peer.close()
        return 0

    return asyncio.run(main())


def cmd_standin_listener(args: argparse.Namespace) -> int:
    from uwbposed.devtools.simulate import SimOptions, bodies, parse_script
    from uwbposed.devtools.standins import StandInWearer
    from uwbposed.uwblog import UwblogError

    if args.body is not None and args.body not in bodies():
        print(f"error: --body: unknown body {args.body!r}; one of {', '.join(bodies())}", file=sys.stderr)
        return EX_USAGE
    script = None
    if args.cycle is not None:
        try:
            script = parse_script(args.cycle)
        except ValueError as e:
            print(f"error: --cycle: {e}", file=sys.stderr)
            return EX_USAGE
    folder = args.dir
    try:
        if folder is None:
            folder = Path(tempfile.mkdtemp(prefix="uwbposed-standin-"))
        folder = folder.expanduser().absolute()  # the serial options take absolute device paths
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"error: cannot make {folder}: {e.strerror or e}", file=sys.stderr)
        return EX_CANTCREAT
    listener, node1 = folder / "uwb-listener", None if args.no_gate else folder / "uwb-node1"
    try:
        wearer = StandInWearer(listener, node1, posture=args.posture, recording=args.recording,
                               options=SimOptions(seed=args.seed, body=args.body, banner=False))
        if script is not None and args.recording is None:
            for seg in script:
                wearer.hold(seg.posture)  # every posture of the script known before the first
            wearer.hold(script[0].posture)
    except (OSError, UwblogError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EX_NOINPUT
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return EX_USAGE

    def say(text: str) -> None:
        print(f"{_now()}  {text}", flush=True)

    def typed(text: str) -> None:
        try:
            wearer.hold(text)
        except ValueError as e:
            say(f"error: {e}")
            return
        say(f"holding {wearer.posture}")

    async def main() -> int:
        loop = asyncio.get_running_loop()
        what = f"the lines of {args.recording}, looped" if args.recording else (
            f"a simulated wearer ({args.body or 'the median body'}) holding {wearer.posture}")
        print(f"stand-in TIERS boards: {what}", flush=True)
        print(f"  listener: {listener}", flush=True)
        gate = ""
        if node1 is not None:
            print(f"  node 1:   {node1}   (it gates every cycle: --gate-port, or source.serial.gate.port)", flush=True)
            gate = f" --gate-port {node1}"
        print("ptys take 8N1 only; for example:", flush=True)
        print(f"  uwbposed collect --postures standby,up,left --wearer me --output my-postures --port {listener}"
              f"{gate} --bytesize 8 --parity N --stopbits 1", flush=True)
        if args.recording is None and script is None:
            print(f"type a posture ({', '.join(wearer.postures)}) and Enter to hold it; Ctrl-C stops", flush=True)

            def read_stdin() -> None:
                for line in sys.stdin:
                    if line.strip():
                        loop.call_soon_threadsafe(typed, line.strip())

            threading.Thread(target=read_stdin, name="standin-stdin", daemon=True).start()
        tasks = [asyncio.create_task(wearer.run())]
        if script is not None and args.recording is None:
            async def cycle() -> None:
                while True:
                    for seg in script:
                        typed(seg.posture)
                        await asyncio.sleep(seg.seconds)

            tasks.append(asyncio.create_task(cycle()))
        try:
            await _until_stopped()
        finally:
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            wearer.close()
        return 0

    return asyncio.run(main())
