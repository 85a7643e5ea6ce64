"""A newcomer's first hour: the README's quick start, run as it is written, in order, from a fresh
copy of the source tree with the wheel installed in a fresh ``.venv`` (offline, as
``tests/test_wheel.py`` installs it), on loopback only.

Each command line of the quick start's ``sh`` blocks is run by the rules below, so a line added
to the README is run too:

- ``. .venv/bin/activate`` is kept and runs before every later line (bash), as in the reader's
  shell; before it, ``uwbposed`` is not on the PATH;
- a line whose comment says "keep it running" (a stand-in) starts in the background, must print
  a first line, and is stopped with Ctrl-C at the end (exit 0);
- every other line must exit 0.

A stand-in's fixed port (the drone's 8889) is the one thing changed: a free one, in the command
and in the copy of the config it is used with, so the test runs beside anything on the machine.
``CHECKS`` holds what a command's output must show.

Then the live path without nodes, in the same shell: ``uwbposed standin listener`` (the TIERS
boards on two ptys, docs/enrollment.md) and the daemon reading it, driving the stand-in drone.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import yaml

from tests.test_wheel import REPO, wheel_venv
from uwbposed.devtools.standins import free_udp_port

README = REPO / "README.md"
RUN_S = 300  # a generous bound for one command on a loaded machine (the demo config replays 45 s in real time)


def quick_start() -> list[tuple[str, str]]:
    """(command, comment) of each line of the README's quick-start ``sh`` blocks, in order."""
    section = README.read_text(encoding="utf-8").split("\n## Quick start\n", 1)[1].split("\n## ", 1)[0]
    lines = []
    for block in re.findall(r"```sh\n(.*?)```", section, re.S):
        for line in block.splitlines():
            command, _, comment = line.partition(" #")
            if command.strip() and not command.lstrip().startswith("#"):
                lines.append((command.strip(), comment.strip()))
    return lines


def _background(comment: str) -> bool:
    return "keep it running" in comment


class Background:
    """A command running in the background, its output collected as it comes."""

    def __init__(self, argv: list[str], cwd: Path, env: dict[str, str]) -> None:
        # stdin kept open: a stand-in listener reads the wearer's postures from it
        self.proc = subprocess.Popen(argv, cwd=cwd, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, start_new_session=True)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)

    def wait_for(self, cond: Callable[[str], bool], what: str) -> None:
        for _ in range(RUN_S * 20):
            if cond("".join(self.lines)):
                return
            if self.proc.poll() is not None:
                self._reader.join(5)
                if cond("".join(self.lines)):
                    return
                break
            time.sleep(0.05)
        raise AssertionError(f"{what}; its output:\n{''.join(self.lines)}")

    def stop(self, sig: int = signal.SIGINT) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(RUN_S)
        finally:
            self._reader.join(5)


# What a command's output must show, given (stdout, stderr).
CHECKS: dict[str, Callable[[str, str], bool]] = {
    "make demo": lambda out, _: "stand-in Tello received" in out and ". .venv/bin/activate" in out,
    "uwbposed check-config --config etc/demo.yaml":
        lambda out, _: {r["name"] for r in yaml.safe_load(out)["robots"]} == {"console", "tello"},
}


@pytest.fixture(scope="module")
def fresh(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of the source tree with the wheel in its own ``.venv``, as a newcomer's clone after
    its venv is made (the stamp: `make` takes it as made)."""
    tmp = tmp_path_factory.mktemp("newcomer")
    wheel_venv(tmp, tmp / "src" / ".venv")
    src = tmp / "src"
    (src / ".venv" / ".installed").touch()
    return src


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_the_readme_quick_start_runs_as_written(fresh: Path) -> None:
    steps = quick_start()
    assert [c for c, _ in steps][:3] == ["make demo", ". .venv/bin/activate", "uwbposed standin tello"], steps
    assert any(c.startswith("uwbposed run ") for c, _ in steps)
    drone, state = free_udp_port(), free_udp_port()
    config = fresh / "etc" / "demo.yaml"
    config.write_text(config.read_text().replace("port: 8889", f"port: {drone}\n    state_port: {state}"))
    isolated = {"uwbposed standin tello": f"uwbposed standin tello --port {drone} --state-port {state}"}
    # A newcomer's shell: no venv active, none with a uwbposed on the PATH (this test's own).
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH")}
    env["PATH"] = os.pathsep.join(p for p in os.environ.get("PATH", "").split(os.pathsep)
                                  if p and not (Path(p) / "uwbposed").exists()) or "/usr/bin:/bin"
    assert shutil.which("bash") and shutil.which("make")
    prelude: list[str] = []
    running: dict[str, Background] = {}
    try:
        for command, comment in steps:
            if command.startswith(". "):
                missing = subprocess.run(["bash", "-c", "; ".join([*prelude, "command -v uwbposed"])], cwd=fresh,
                                         env=env, capture_output=True, text=True)
                assert missing.returncode != 0, f"uwbposed on the PATH before `{command}`: {missing.stdout}"
                prelude.append(command)
                found = subprocess.run(["bash", "-c", "; ".join([*prelude, "command -v uwbposed"])], cwd=fresh,
                                       env=env, capture_output=True, text=True)
                assert found.stdout.strip() == str(fresh / ".venv" / "bin" / "uwbposed"), found
                continue
            line = isolated.get(command, command)
            argv = ["bash", "-c", " && ".join([*prelude, f"exec {line}"])]
            if _background(comment):
                bg = running[command] = Background(argv, fresh, env)
                bg.wait_for(lambda out: bool(out.strip()), f"`{command}` printed nothing")
                continue
            r = subprocess.run(argv, cwd=fresh, env=env, capture_output=True, text=True, timeout=RUN_S)
            out = r.stdout + r.stderr
            assert r.returncode == 0, f"`{command}` exited {r.returncode}:\n{out}"
            assert "Traceback" not in out, out
            if (check := CHECKS.get(command)) is not None:
                assert check(r.stdout, r.stderr), f"`{command}`:\n{out}"
            if command.startswith("uwbposed run --config etc/demo.yaml"):
                # The stand-in drone was driven: it got the SDK's `command`, then the demo's takeoff.
                tello = running["uwbposed standin tello"]
                assert "  command  -> ok" in "".join(tello.lines) and " takeoff" in "".join(tello.lines), tello.lines
        live_path(fresh, env, prelude, running, drone, state)
    finally:
        codes = {command: bg.stop() for command, bg in running.items()}
    assert codes == dict.fromkeys(running, 0), {c: running[c].lines[-5:] for c in codes}


def live_path(fresh: Path, env: dict[str, str], prelude: list[str], running: dict[str, Background],
              drone: int, state: int) -> None:
    """The stand-in listener in the background, a config of its two ptys (8N1, as ptys take) and
    the stand-in drone, checked, then the daemon on it until it reads the wearer's standby and
    streams to the drone; SIGTERM ends it, exit 0."""
    dev = fresh / "dev"

    def shell(line: str) -> list[str]:
        return ["bash", "-c", " && ".join([*prelude, f"exec {line}"])]

    listener = running["uwbposed standin listener"] = Background(
        shell(f"uwbposed standin listener --dir {dev} --seed 3"), fresh, env)
    listener.wait_for(lambda out: "type a posture" in out, "the stand-in listener did not start")
    pty = {"bytesize": 8, "parity": "N", "stopbits": 1}
    (fresh / "live.yaml").write_text(yaml.safe_dump({
        "source": {"serial": {"port": str(dev / "uwb-listener"), **pty, "gate": {"port": str(dev / "uwb-node1")}}},
        "robots": [{"name": "tello", "type": "tello", "host": "127.0.0.1", "port": drone, "state_port": state,
                    "local_port": 0}],
        "control": {"socket": str(fresh / "run" / "control.sock")},  # not another daemon's default one
    }))
    r = subprocess.run(shell("uwbposed check-config --config live.yaml"), cwd=fresh, env=env, capture_output=True,
                       text=True, timeout=RUN_S)
    assert r.returncode == 0 and yaml.safe_load(r.stdout)["source"]["serial"]["bytesize"] == 8, r.stderr
    (fresh / "run").mkdir(mode=0o700)
    daemon = Background(shell("uwbposed run --config live.yaml --log-level info"), fresh, env)
    tello = running["uwbposed standin tello"]
    try:
        daemon.wait_for(lambda out: re.search(r"\bposture\b.*state=.?standby", out) is not None,
                        "the daemon never read the stand-in wearer's standby")
        seen = len(tello.lines)
        tello.wait_for(lambda _: any(" rc " in x for x in tello.lines[seen:]), "no setpoint reached the drone")
    finally:
        rc = daemon.stop(signal.SIGTERM)
    assert rc == 0, daemon.lines[-10:]
    assert "Traceback" not in "".join(daemon.lines), daemon.lines


def test_the_service_runs_the_lean_install_it_documents() -> None:
    """docs/service.md installs the daemon alone in a venv of its own at /opt/uwbposed, and the
    unit starts that venv's uwbposed (not a checkout's `.venv` with the dev tools)."""
    unit = (REPO / "systemd" / "uwbposed.service").read_text()
    (exec_start,) = re.findall(r"^ExecStart=(.*)$", unit, re.M)
    assert exec_start.split()[:2] == ["/opt/uwbposed/bin/uwbposed", "run"]
    doc = (REPO / "docs" / "service.md").read_text()
    install = doc[doc.index("## Install"):doc.index("### What the unit does")]
    assert "python3 -m venv /opt/uwbposed" in install and "/opt/uwbposed/bin/pip install " in install
    assert "[dev]" not in install and "make " not in install and ".venv" not in install
    assert exec_start in install  # the steps say what the unit runs
    for path in sorted((REPO / "systemd").glob("*.service")):
        for line in re.findall(r"^Exec\w*=(.*)$", path.read_text(), re.M):
            assert ".venv" not in line, (path.name, line)
