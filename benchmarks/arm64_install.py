"""The lean install on arm64 (a Raspberry Pi's 64-bit Debian), shown in an emulated Debian root.

    sudo .venv/bin/python benchmarks/arm64_install.py --root ROOT [--suite bookworm] [--run-s 30]

Outside CI (it needs root, debootstrap and qemu-user-static: ``apt-get install debootstrap
qemu-user-static proot``, and takes long under emulation). It:

1. builds an arm64 Debian root with ``debootstrap --foreign`` from the Debian mirror apt already
   uses (``/etc/apt/sources.list*``; ``--mirror`` to choose), then runs its second stage under
   ``qemu-aarch64-static``: by ``chroot`` where the kernel has a binfmt_misc entry for aarch64,
   else by ``proot -q`` (no kernel change needed);
2. builds this checkout's wheel (offline), and resolves it with its dependencies for
   ``manylinux aarch64`` / the root's Python from PyPI through pip (``pip download --platform``,
   binary wheels only: no compiler on the Pi), recording every wheel chosen;
3. installs them into a venv inside the root (``--no-index``), and under emulation runs
   ``uwbposed --version``, ``uwbposed model info``, the demo replay (``uwbposed demo``) and
   ``uwbposed run`` (console robot) reading a pseudo-terminal into which this script (natively,
   so the writer does not fall behind under emulation) writes a simulated recording in real time
   for ``--run-s`` (30 s) from the daemon's ``source_open`` on, taking its peak RSS (VmHWM).

The emulated CPU is a Raspberry Pi 4's (``QEMU_CPU=cortex-a72``), and the root sees a Pi 4's
``/proc/cpuinfo`` (bound over the host's under proot): user-mode emulation otherwise shows the
x86 host's, and onnxruntime's CPU probe (cpuinfo) crashes on it at import (SIGSEGV).

Prints the figures as JSON (wheel resolution, installed size per distribution, RSS); no timings,
which under emulation say nothing of a Pi. The RSS is the emulator's process (qemu-user keeps
the translated code in it too), so it is an upper bound of the Pi's.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import tty
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
QEMU = "/usr/bin/qemu-aarch64-static"
PY_TAGS = {"bookworm": "3.11", "trixie": "3.13"}

PI4_CPUINFO = "".join(
    f"processor\t: {i}\nBogoMIPS\t: 108.00\nFeatures\t: fp asimd evtstrm crc32 cpuid\nCPU implementer\t: 0x41\n"
    "CPU architecture: 8\nCPU variant\t: 0x0\nCPU part\t: 0xd08\nCPU revision\t: 3\n\n" for i in range(4)
) + "Hardware\t: BCM2835\nModel\t\t: Raspberry Pi 4 Model B\n"

def sh(*cmd: str | Path, check: bool = True, **kw: Any) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(c) for c in cmd], check=check, capture_output=True, text=True, **kw)


def apt_mirror() -> str:
    """The first Debian mirror of apt's own sources (deb822 URIs: or one-line deb)."""
    for path in sorted(Path("/etc/apt").glob("sources.list*")) + sorted(Path("/etc/apt/sources.list.d").glob("*")):
        if not path.is_file():
            continue
        text = path.read_text(errors="replace")
        for m in re.finditer(r"^\s*(?:URIs:\s*(\S+)|deb\s+(?:\[[^\]]*\]\s+)?(\S+))", text, re.M):
            uri = m.group(1) or m.group(2)
            if "debian" in uri and "security" not in uri:
                return uri
    return "http://deb.debian.org/debian"


def binfmt_aarch64() -> bool:
    return Path("/proc/sys/fs/binfmt_misc/qemu-aarch64").exists()


class Root:
    """Runs commands inside the arm64 root: chroot (binfmt) or proot -q qemu."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.how = "chroot" if binfmt_aarch64() else "proot"
        self.cpuinfo = path.parent / (path.name + ".cpuinfo")
        self.cpuinfo.write_text(PI4_CPUINFO)
        self.env = {"PATH": "/usr/local/bin:/usr/bin:/bin:/usr/sbin:/sbin", "HOME": "/root", "LANG": "C.UTF-8",
                    "DEBOOTSTRAP_DIR": "/debootstrap", "QEMU_CPU": "cortex-a72"}

    def argv(self, *cmd: str) -> list[str]:
        if self.how == "chroot":
            return ["chroot", str(self.path), *cmd]
        return ["proot", "-q", QEMU, "-0", "-r", str(self.path), "-b", "/dev", "-b", "/proc", "-b", "/sys",
                "-b", f"{self.cpuinfo}:/proc/cpuinfo", "-w", "/", *cmd]

    def popen(self, *cmd: str, stderr: Any) -> subprocess.Popen[str]:
        return subprocess.Popen(self.argv(*cmd), stdout=subprocess.DEVNULL, stderr=stderr, text=True, env=self.env)

    def run(self, *cmd: str, check: bool = True, timeout: float | None = None) -> subprocess.CompletedProcess[str]:
        done = subprocess.run(self.argv(*cmd), check=False, capture_output=True, text=True, env=self.env,
                              timeout=timeout)
        if check and done.returncode:
            tail = "\n".join((done.stdout + done.stderr).strip().splitlines()[-15:])
            raise SystemExit(f"error: {' '.join(cmd)} failed in the arm64 root (exit {done.returncode}):\n{tail}")
        return done


def descendants(pid: int) -> list[int]:
    """Every process under ``pid`` (proot's tracees: the emulated programs)."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    out, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def peak_rss_kb(pids: list[int]) -> int:
    """The largest VmHWM among ``pids`` (the emulated daemon is the largest process)."""
    best = 0
    for pid in pids:
        with contextlib.suppress(OSError, ValueError):
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmHWM:"):
                    best = max(best, int(line.split()[1]))
    return best


def run_on_pty(root: Root, venv: str, seconds: float) -> dict[str, Any]:
    """``uwbposed run`` in the root, reading a pty this (native) process writes a simulated
    recording into in real time, from the daemon's ``source_open`` on for ``seconds``."""
    from uwbposed.devtools.simulate import SimOptions, parse_script, simulate
    from uwbposed.uwblog import open_uwblog

    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "run.uwblog"
        simulate(parse_script("standby:8,up:6,down:6,left:6,right:6,standby:60"), rec, SimOptions(seed=1))
        lines = [(ln.t, ln.text) for ln in open_uwblog(rec).lines()]
    master, slave = os.openpty()
    tty.setraw(slave)
    (root.path / "tmp/arm64-run.yaml").write_text(
        f"source:\n  serial: {{port: {os.ttyname(slave)}, bytesize: 8, parity: N, stopbits: 1}}\n"
        "robots:\n  - {name: console, type: console}\ncontrol: {enabled: false}\n")
    log_path = root.path / "tmp/arm64-run.log"
    with open(log_path, "w+") as log:
        proc = root.popen(f"{venv}/bin/uwbposed", "run", "--config", "/tmp/arm64-run.yaml", "--log-format", "json",
                          stderr=log)
        try:
            deadline = time.monotonic() + 600
            while '"source_open"' not in log_path.read_text() and proc.poll() is None:
                if time.monotonic() > deadline:
                    raise SystemExit("error: the emulated daemon did not open the pty within 600 s")
                time.sleep(0.2)
            t0, first = time.monotonic(), lines[0][0]
            for t, text in lines:
                wait = t0 + (t - first) - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                os.write(master, text.encode() + b"\r\n")
                if time.monotonic() - t0 >= seconds or proc.poll() is not None:
                    break
            read_s = time.monotonic() - t0
            tracees = descendants(proc.pid)
            hwm = peak_rss_kb([proc.pid, *tracees])
            for pid in tracees or [proc.pid]:  # the daemon itself: proot does not pass SIGTERM on
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGTERM)
            proc.wait(timeout=300)
        finally:
            if proc.poll() is None:
                proc.kill()
            os.close(master)
            os.close(slave)
    events = []
    for line in log_path.read_text().splitlines():
        with contextlib.suppress(ValueError):
            events.append(json.loads(line))
    stopped = next((e for e in events if e.get("event") == "stopped"), {})
    return {"exit": proc.returncode, "read_s": round(read_s, 1),
            "postures_seen": [e["state"] for e in events if e.get("event") == "posture" and e.get("state")],
            "lines": stopped.get("lines"), "frames": stopped.get("frames"), "peak_rss_mb": round(hwm / 1024, 1)}


def dist_sizes(root: Root, venv: str) -> dict[str, int]:
    code = ("import json, importlib.metadata as md\n"
            "s = {}\n"
            "for d in md.distributions():\n"
            "    s[d.metadata['Name']] = sum((d.locate_file(f).stat().st_size for f in d.files or ()\n"
            "                                 if d.locate_file(f).is_file()), 0)\n"
            "print(json.dumps(s))\n")
    out: dict[str, int] = json.loads(root.run(f"{venv}/bin/python", "-c", code).stdout)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", type=Path, required=True, help="where to build the arm64 root (made if missing)")
    ap.add_argument("--suite", default="bookworm", choices=sorted(PY_TAGS))
    ap.add_argument("--mirror", default=None, help="Debian mirror (default: the one apt uses here)")
    ap.add_argument("--run-s", type=float, default=30.0, help="how long `uwbposed run` reads the pty (s)")
    ap.add_argument("--keep", action="store_true", help="keep a root that is already built")
    args = ap.parse_args()

    for tool in ("debootstrap", QEMU):
        if shutil.which(tool) is None:
            print(f"error: {tool} not found: apt-get install debootstrap qemu-user-static proot", file=sys.stderr)
            return 69
    if not binfmt_aarch64() and shutil.which("proot") is None:
        print("error: no binfmt_misc entry for aarch64 and no proot: apt-get install proot", file=sys.stderr)
        return 69
    mirror = args.mirror or apt_mirror()
    report: dict[str, Any] = {"suite": args.suite, "mirror": mirror}
    root = Root(args.root)
    report["runner"] = f"{root.how} + qemu-aarch64-static"

    if not (args.keep and (args.root / "usr/bin/python3").exists()):
        if args.root.exists() and not (args.root / "debootstrap").exists():
            shutil.rmtree(args.root)
        if not (args.root / "debootstrap").exists():
            print(f"debootstrap arm64 {args.suite} from {mirror} (first stage)", file=sys.stderr)
            sh("debootstrap", "--arch=arm64", "--foreign", "--variant=minbase",
               "--include=python3,python3-venv,ca-certificates", args.suite, args.root, mirror)
        shutil.copy(QEMU, args.root / "usr/bin")
        print("debootstrap second stage under emulation", file=sys.stderr)
        root.run("/debootstrap/debootstrap", "--second-stage")
    py = root.run("python3", "-c", "import platform, sys; print(platform.machine(), sys.version.split()[0])").stdout
    report["root_python"] = py.strip()

    with tempfile.TemporaryDirectory() as tmp:
        wheels = Path(tmp) / "wheels"
        sh(sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-w", wheels, REPO)
        ours = next(wheels.glob("uwbposed-*.whl"))
        print("resolving the aarch64 wheels", file=sys.stderr)
        sh(sys.executable, "-m", "pip", "download", "-q", "--only-binary=:all:", "--platform", "manylinux2014_aarch64",
           "--platform", "manylinux_2_28_aarch64", "--platform", "manylinux_2_17_aarch64", "--implementation", "cp",
           "--python-version", PY_TAGS[args.suite], "-d", wheels, ours)
        report["wheels"] = sorted(p.name for p in wheels.glob("*.whl"))
        report["wheels_not_aarch64"] = [w for w in report["wheels"]
                                        if not (w.endswith("-none-any.whl") or "aarch64" in w)]
        inside = args.root / "opt/wheels"
        if inside.exists():
            shutil.rmtree(inside)
        shutil.copytree(wheels, inside)

    venv = "/opt/uwbposed"
    print("installing into a venv in the root", file=sys.stderr)
    root.run("rm", "-rf", venv)
    root.run("python3", "-m", "venv", venv)
    root.run(f"{venv}/bin/pip", "install", "-q", "--no-index", "--find-links", "/opt/wheels", "uwbposed")
    sizes = dist_sizes(root, venv)
    for skip in ("pip", "setuptools"):
        sizes.pop(skip, None)
    report["installed_mb"] = round(sum(sizes.values()) / 1e6, 1)
    report["distributions"] = len(sizes)
    report["largest_mb"] = {k: round(v / 1e6, 1) for k, v in sorted(sizes.items(), key=lambda kv: -kv[1])[:6]}

    report["version"] = root.run(f"{venv}/bin/uwbposed", "--version").stdout.strip()
    info = root.run(f"{venv}/bin/uwbposed", "model", "info", check=False)
    report["model_info"] = {"exit": info.returncode, "first_lines": info.stdout.splitlines()[:3],
                            "stderr": info.stderr.strip().splitlines()[-2:] if info.returncode else []}
    demo = root.run(f"{venv}/bin/uwbposed", "demo", check=False, timeout=1800)
    report["demo"] = {"exit": demo.returncode, "last_lines": demo.stdout.splitlines()[-3:],
                      "stderr": demo.stderr.strip().splitlines()[-2:] if demo.returncode else []}

    report["run_on_pty"] = run_on_pty(root, venv, args.run_s)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    if os.geteuid() != 0:
        print("error: debootstrap needs root (sudo)", file=sys.stderr)
        raise SystemExit(77)
    raise SystemExit(main())
