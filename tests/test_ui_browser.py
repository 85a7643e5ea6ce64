"""The live view in a real browser: headless Debian Chromium driven by Selenium, during a replay.

Chromium (``/usr/bin/chromium`` and ``/usr/bin/chromedriver``) comes from Debian via
``scripts/install-test-deps.sh`` (``.ci/run`` runs it first); where it is absent the test is
skipped. No browser is ever downloaded. Set ``UWBPOSED_UI_SCREENSHOT=docs/ui.png`` to keep
the screenshot.
"""

from __future__ import annotations

import asyncio
import io
import json
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from uwbposed import __version__
from uwbposed.components.ui.server import UiServer
from uwbposed.config import parse_config
from uwbposed.devtools.simulate import SimOptions, parse_script, simulate
from uwbposed.devtools.standins import Received, StandInTello, free_udp_port
from uwbposed.model import PostureModel
from uwbposed.service import Service

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--window-size=1440,1300")
SCRIPT = "standby:3,takeoff:3,standby:2,left:3,right:3,up:12,standby:2"
SPEED = 3.0
WAIT_S = 15.0  # bound on each wait for the page or the drone; they take well under a second


def _ensure_chromium() -> None:
    # Installing is not the test's job (it would need the network and outlast pytest-timeout):
    # .ci/run runs scripts/install-test-deps.sh before `make test`.
    missing = [str(p) for p in (CHROMIUM, CHROMEDRIVER) if not p.exists()]
    if missing:
        pytest.skip(f"needs Debian's chromium and chromium-driver ({', '.join(missing)} absent); "
                    "run scripts/install-test-deps.sh (as root) or apt-get install chromium chromium-driver")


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


class LiveReplay(threading.Thread):
    """The daemon replaying a log with its UI and a stand-in Tello on 127.0.0.1, in its own thread
    and event loop (Selenium blocks). The replay starts once the page is connected, so the page
    sees it from the first frame."""

    def __init__(self, log: Path, model: Path) -> None:
        super().__init__(daemon=True)
        self.log, self.model = log, model
        self.service: Service | None = None
        self.drone: StandInTello | None = None
        self.jsonl = io.StringIO()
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
        state_port = free_udp_port()
        async with StandInTello(state_port=state_port) as drone:
            robot = {"name": "drone", "type": "tello", "local_port": 0, "host": drone.host, "port": drone.port,
                     "state_port": state_port, "answer_timeout_s": 1.0, "takeoff_timeout_s": 2.0,
                     "land_timeout_s": 2.0, "command_timeout_s": 4.0}
            svc = Service(parse_config({"source": {"replay": str(self.log)}, "robots": [robot]}),
                          model=PostureModel.load(self.model), speed=SPEED, jsonl=self.jsonl)
            self.service, self.drone = svc, drone
            async with UiServer(svc, "127.0.0.1:0", queue_events=100_000) as ui:
                self.url = ui.operator_url  # what `uwbposed ctl ui-url` prints: the buttons need its token
                self.ready.set()
                async with asyncio.timeout(WAIT_S):
                    await ui.viewer_connected.wait()
                await svc.run()
                ui.finished = True
                self.finished.set()
                await self._quit.wait()

    def received(self) -> list[Received]:
        return list(self.drone.received) if self.drone is not None else []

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
    live = LiveReplay(log, tiny_model)
    live.start()
    try:
        assert live.ready.wait(WAIT_S) and live.error is None and live.url is not None
        svc = live.service
        assert svc is not None
        browser.get(live.url)
        shown: list[str] = []

        def page_text(selector: str) -> str:
            # Read in one script: the page re-renders the robot cards, an element handle could go stale.
            text: str = browser.execute_script(
                "const el = document.querySelector(arguments[0]); return el ? el.innerText : '';", selector)
            return text

        def posture_shown() -> str:
            p: str = browser.execute_script("return document.getElementById('posture').dataset.posture")
            if p and (not shown or shown[-1] != p):
                shown.append(p)
            return p

        _wait("the page to show 'up'", lambda: posture_shown() == "up")
        _wait("the drone to climb", lambda: any((r := _rc(x.text)) is not None and r[2] > 0 for x in live.received()))
        _wait("the robot's action and battery on the page",
              lambda: page_text("[data-robot=drone] .robot-action") == "up"
              and "battery 87 %" in page_text("[data-robot=drone]"))
        model = svc.model_status()
        assert model is not None
        _wait("the model and the version in the header", lambda: page_text("#model")
              == f"model {tiny_model.name} {model['sha256'][:12]} · uwbposed {__version__}")
        screenshot = Path(os.environ.get("UWBPOSED_UI_SCREENSHOT") or tmp_path / "ui.png")
        browser.save_screenshot(str(screenshot))

        clicked_at = time.monotonic()
        browser.find_element(By.ID, "btn-hover").click()
        _wait("the override on the page", lambda: "HOVER" in page_text("#override"))
        assert svc.runners[0].mailbox.override == "hover"
        held_at = time.monotonic()  # the page shows the override: the service has held the robots since
        _wait("rc 0 0 0 0 at the drone",
              lambda: any(x.text == "rc 0 0 0 0" for x in live.received() if x.t > clicked_at))

        assert live.finished.wait(WAIT_S * 2) and live.error is None
        _wait("the page to see the end", lambda: "finished" in page_text("#source"))
        page_changes = browser.execute_script("return window.uwbposedUi.postureChanges")
        page_frames = browser.execute_script("return window.uwbposedUi.frames")
        # The server drops the oldest frames for a lagging client (bounded queue): count them too.
        dropped = browser.execute_script(
            "return fetch('/api/status').then(r => r.json()).then(s => s.ui.dropped_frames)")
        final_shown = posture_shown()
        errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
        assert not errors, errors  # no script error, no failed request
    finally:
        live.stop()
    assert live.error is None

    frames = [json.loads(x) for x in live.jsonl.getvalue().splitlines() if '"label"' in x]
    changes = [[round(f["t"], 3), f["posture"]] for i, f in enumerate(frames)
               if i == 0 or f["posture"] != frames[i - 1]["posture"]]
    assert page_frames + dropped == len(frames)  # every frame reached the page or was counted dropped
    if dropped == 0:
        assert page_changes == changes  # every posture change the daemon made, at the same frame
    else:  # a dropped frame may hide a change; those shown are still the daemon's, in order
        assert all(c in changes for c in page_changes) and page_changes == sorted(page_changes)
    assert "up" in shown and final_shown == (changes[-1][1] or "")
    sent = live.received()
    assert sent[0].text == "command" and [x.text for x in sent].count("takeoff") == 1
    # After the click the drone was never told to move again (the override holds until resume).
    assert all(_rc(x.text) in (None, (0, 0, 0, 0)) for x in sent if x.t > held_at)
