"""``uwbposed standin tello|turtlebot4``: a stand-in robot to try a config without hardware
(:mod:`uwbposed.devtools.standins`). Each prints what it receives until Ctrl-C."""

from __future__ import annotations

import argparse
import asyncio
import sys
import time
from typing import Any

from uwbposed.cli.common import examples
from uwbposed.exits import EX_UNAVAILABLE
from uwbposed.signals import on_stop_signals


def add_commands(sub: Any) -> None:
    p = sub.add_parser("standin", help="a stand-in Tello or TurtleBot 4 that prints what the daemon sends",
                       description="Stand-in robots on this machine, to try a config with no drone or robot: "
                                   "each prints every message it receives until Ctrl-C.",
                       epilog=examples("uwbposed standin tello", "uwbposed standin turtlebot4"))
    kinds = p.add_subparsers(dest="standin", required=True, metavar="ROBOT")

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
