"""Does the daemon's stack run under MemoryDenyWriteExecute? (Linux >= 6.3, for the unit file.)

Turns on the kernel's own W^X rule for this process (``prctl(PR_SET_MDWE,
PR_MDWE_REFUSE_EXEC_GAIN)``, the policy systemd's ``MemoryDenyWriteExecute=yes`` enforces with
seccomp), checks that a W+X mapping is now refused, then loads the model and replays a simulated
log through it to a console robot, opens a Zenoh session and publishes, and imports the rest.

    .venv/bin/python benchmarks/mdwe_check.py [MODEL]
    strace -f -e trace=mmap,mprotect,pkey_mprotect,shmat .venv/bin/python benchmarks/mdwe_check.py

Exit 0 and "all ok" when everything ran.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import io
import mmap
import os
import sys
import tempfile
from pathlib import Path

PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN = 65, 1


def main() -> int:
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN, 0, 0, 0) != 0:
        print(f"PR_SET_MDWE not available: {os.strerror(ctypes.get_errno())} (needs Linux >= 6.3)")
        return 2
    try:
        mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
    except OSError as e:
        print(f"W+X mmap refused ({e.strerror}): the rule is on")
    else:
        print("W+X mmap allowed: the rule is NOT on")
        return 2

    from uwbposed.config import parse_config
    from uwbposed.devtools.simulate import SimOptions, parse_script, simulate
    from uwbposed.model import PostureModel
    from uwbposed.service import Service

    model = PostureModel.load(sys.argv[1] if len(sys.argv) > 1 else None)
    with tempfile.TemporaryDirectory() as d:
        log = Path(d) / "check.uwblog"
        simulate(parse_script("standby:2,takeoff:2,up:2,land:2"), log, SimOptions(seed=1))
        cfg = parse_config({"source": {"replay": str(log)}, "robots": [{"name": "c", "type": "console"}]})
        svc = Service(cfg, model=model)
        with contextlib.redirect_stdout(io.StringIO()):
            asyncio.run(svc.run())
    print(f"onnxruntime replay ok: {svc.pipeline.assembler.stats.frames} frames, {svc.commands['c']} commands")

    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    session = zenoh.open(conf)
    pub = session.declare_publisher("uwbposed/mdwe-check")
    pub.put(b"ok")
    pub.undeclare()
    session.close()
    print("zenoh ok")

    from uwbposed.ticker import Ticker  # the paced serial read's timerfd, through ctypes

    async def tick() -> bool:
        ticker = Ticker()
        try:
            await ticker.sleep(0.005)
            return ticker.precise
        finally:
            ticker.close()

    print(f"timerfd ticker ok (precise: {asyncio.run(tick())})")

    import aiohttp  # noqa: F401 - the web UI
    import rosbags.typesys  # noqa: F401 - the TurtleBot's CDR
    import serial_asyncio_fast  # noqa: F401

    print("all ok")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
