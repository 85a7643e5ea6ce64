"""The live view in a real browser: headless Debian Chromium driven by Selenium, during a replay.

Chromium (``/usr/bin/chromium`` and ``/usr/bin/chromedriver``) is installed with apt where it is
missing and we are root (``scripts/install-test-deps.sh`` does the same up front); otherwise the
test is skipped. No browser is ever downloaded. Set ``UWBPOSED_UI_SCREENSHOT=docs/ui.png`` to keep
the screenshot.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import os
import shutil
import socket
import subprocess
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from uwbposed import plugins
from uwbposed.config import parse_config
from uwbposed.model import PostureModel
from uwbposed.service import Service
from uwbposed.simulate import SimOptions, parse_script, simulate
from uwbposed.ui.server import UiServer

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--window-size=1440,1300")
SCRIPT = "standby:3,takeoff:3,standby:2,left:3,right:3,up:12,standby:2"
SPEED = 3.0
WAIT_S = 15.0  # bound on each wait for the page or the drone; they take well under a second


def _ensure_chromium() -> None:
    if CHROMIUM.exists() and CHROMEDRIVER.exists():
        return
    if os.geteuid() != 0 or shutil.which("apt-get") is None:
        pytest.skip("needs Debian's chromium and chromium-driver (apt-get install chromium chromium-driver; "
                    "scripts/install-test-deps.sh) and installing them needs root")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    for cmd in (["apt-get", "update"], ["apt-get", "install", "-y", "chromium", "chromium-driver"]):
        r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900, check=False)
        if r.returncode != 0:
            pytest.skip(f"could not install chromium ({' '.join(cmd)}): {r.stderr.strip()[-400:]}")


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    _ensure_chromium()
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.chrome.service import Service as DriverService

    # Selenium Manager is never needed with both paths given; keep it offline regardless.
    os.environ.setdefault("SE_OFFLINE", "true")
    os.environ.setdefault("SE_AVOID_STATS", "true")
    profile = tempfile.mkdtemp(prefix="uwbposed-chromium-")
    opts = webdriver.ChromeOptions()
    opts.binary_location = str(CHROMIUM)
    for flag in (*CHROMIUM_FLAGS, f"--user-data-dir={profile}"):
        opts.add_argument(flag)
    driver = webdriver.Chrome(service=DriverService(str(CHROMEDRIVER)), options=opts)
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)


class StandInTello(threading.Thread):
    """A Tello on 127.0.0.1: answers ``ok`` (``87`` to ``battery?``), never answers ``rc`` (as the
    drone does not), records what it got, and sends the state stream to the backend's port."""

    def __init__(self, state_port: int) -> None:
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port: int = self.sock.getsockname()[1]
        self.state_port = state_port
        self.received: list[tuple[float, str]] = []
        self.height = 0  # cm; on the ground until told to take off
        self.stopping = threading.Event()

    def run(self) -> None:
        next_state = 0.0
        while not self.stopping.is_set():
            now = time.monotonic()
            if now >= next_state:
                state = (f"pitch:0;roll:0;yaw:0;vgx:0;vgy:0;vgz:0;templ:60;temph:62;tof:{self.height + 10};"
                         f"h:{self.height};bat:87;baro:1.5;time:12;agx:0;agy:0;agz:-1000;\r\n").encode()
                with contextlib.suppress(OSError):
                    self.sock.sendto(state, ("127.0.0.1", self.state_port))
                next_state = now + 0.2
            try:
                data, peer = self.sock.recvfrom(2048)
            except TimeoutError:
                continue
            text = data.decode(errors="replace").strip()
            self.received.append((time.monotonic(), text))
            if text in ("takeoff", "land"):
                self.height = 100 if text == "takeoff" else 0
            if not text.startswith("rc "):
                self.sock.sendto(b"87" if text == "battery?" else b"ok", peer)

    def stop(self) -> None:
        self.stopping.set()
        self.join(2)
        self.sock.close()


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class LiveReplay(threading.Thread):
    """The daemon replaying a log with its UI, in its own thread and event loop (Selenium blocks).
    The replay starts once the page is connected, so the page sees it from the first frame."""

    def __init__(self, service: Service) -> None:
        super().__init__(daemon=True)
        self.service = service
        self.url: str | None = None
        self.ready = threading.Event()
        self.finished = threading.Event()
        self.error: BaseException | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._quit: asyncio.Event | None = None

    def run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as e:  # noqa: BLE001 - reported to the test's thread
            self.error = e
            self.ready.set()
            self.finished.set()

    async def _main(self) -> None:
        self._loop, self._quit = asyncio.get_running_loop(), asyncio.Event()
        async with UiServer(self.service, "127.0.0.1:0", queue_events=100_000) as ui:
            self.url = ui.url
            self.ready.set()
            async with asyncio.timeout(WAIT_S):
                await ui.viewer_connected.wait()
            await self.service.run()
            ui.finished = True
            self.finished.set()
            await self._quit.wait()

    def stop(self) -> None:
        if self._loop is not None and self._quit is not None:
            self._loop.call_soon_threadsafe(self._quit.set)
        self.join(10)


def _wait(what: str, cond: Any, timeout: float = WAIT_S) -> Any:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = cond()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def _rc(text: str) -> tuple[int, ...] | None:
    return tuple(int(x) for x in text.split()[1:]) if text.startswith("rc ") else None


def test_page_follows_the_replay_and_hover_reaches_the_drone(browser: Any, tmp_path: Path, tiny_model: Path) -> None:
    from selenium.webdriver.common.by import By

    log = tmp_path / "flight.uwblog"
    simulate(parse_script(SCRIPT), log, SimOptions(seed=5))
    try:
        plugins.load(plugins.ROBOTS, "tello")
        have_tello = True
    except plugins.PluginError:
        have_tello = False  # the backend is not in this tree yet: a console robot stands in
    drone = StandInTello(_free_udp_port()) if have_tello else None
    robot: dict[str, Any] = (
        {"name": "drone", "type": "tello", "host": "127.0.0.1", "port": drone.port, "state_port": drone.state_port,
         "answer_timeout_s": 1.0, "takeoff_timeout_s": 2.0, "land_timeout_s": 2.0, "command_timeout_s": 3.0}
        if drone is not None else {"name": "drone", "type": "console"}
    )
    out = io.StringIO()
    svc = Service(parse_config({"source": {"replay": str(log)}, "robots": [robot]}),
                  model=PostureModel.load(tiny_model), speed=SPEED, jsonl=out)
    live = LiveReplay(svc)
    if drone is not None:
        drone.start()
    live.start()
    try:
        assert live.ready.wait(WAIT_S) and live.error is None and live.url is not None
        browser.get(live.url)
        shown: list[str] = []

        def posture_shown() -> str:
            p: str = browser.find_element(By.ID, "posture").get_attribute("data-posture") or ""
            if p and (not shown or shown[-1] != p):
                shown.append(p)
            return p

        _wait("the page to show 'up'", lambda: posture_shown() == "up")
        if drone is not None:
            _wait("the drone to climb", lambda: any((r := _rc(t)) is not None and r[2] > 0 for _, t in drone.received))
            _wait("the battery on the page", lambda: "battery 87 %" in browser.find_element(By.ID, "robots").text)
        _wait("the robot's action on the page",
              lambda: browser.find_element(By.CSS_SELECTOR, "[data-robot=drone] .robot-action").text == "up")
        screenshot = Path(os.environ.get("UWBPOSED_UI_SCREENSHOT") or tmp_path / "ui.png")
        browser.save_screenshot(str(screenshot))

        clicked_at = time.monotonic()
        browser.find_element(By.ID, "btn-hover").click()
        _wait("the override on the page", lambda: "HOVER" in browser.find_element(By.ID, "override").text)
        assert svc.runners[0].mailbox.override == "hover"
        if drone is not None:
            _wait("rc 0 0 0 0 at the drone",
                  lambda: any(t == "rc 0 0 0 0" for at, t in drone.received if at > clicked_at))
        else:
            _wait("the robot to hold", lambda: svc.runners[0].stats.last_action == "hold")
        assert live.finished.wait(WAIT_S * 2) and live.error is None
        _wait("the page to see the end", lambda: "finished" in browser.find_element(By.ID, "source").text)
        page_changes = browser.execute_script("return window.uwbposedUi.postureChanges")
        page_frames = browser.execute_script("return window.uwbposedUi.frames")
        final_shown = posture_shown()
        errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
        assert not errors, errors  # no script error, no failed request
    finally:
        live.stop()
        if drone is not None:
            drone.stop()
    assert live.error is None

    frames = [json.loads(x) for x in out.getvalue().splitlines() if '"label"' in x]
    changes = [[round(f["t"], 3), f["posture"]] for i, f in enumerate(frames)
               if i == 0 or f["posture"] != frames[i - 1]["posture"]]
    assert page_frames == len(frames)
    assert page_changes == changes  # every posture change the daemon made, at the same frame
    assert "up" in shown and final_shown == (changes[-1][1] or "")
    if drone is not None:
        cmds = [t for _, t in drone.received]
        assert cmds[0] == "command" and cmds.count("takeoff") == 1
        # After the click, the drone was never told to move again.
        assert all(_rc(t) in (None, (0, 0, 0, 0)) for at, t in drone.received if at > clicked_at + 0.5)
