"""Shared fixtures. Everything here is made by the tests themselves: no ../shared needed."""

from __future__ import annotations

import asyncio
from collections.abc import Iterator
from pathlib import Path

import pytest
import structlog

from tests.helpers import train_tiny_model
from uwbposed.devtools.simulate import SimOptions, parse_script, simulate

DEMO_SCRIPT = "standby:4,takeoff:3,standby:2,up:3,forward:3,left:3,right:3,backward:3,down:3,standby:2,land:3,standby:2"


@pytest.fixture(autouse=True)
def _logging_as_structlog_has_it() -> Iterator[None]:
    """A command run in the test process configures logging (a level filter, a renderer): put
    structlog's defaults back after every test, so no test's logs depend on the one before."""
    yield
    structlog.reset_defaults()


@pytest.fixture(autouse=True)
def _no_leftover_tasks() -> Iterator[None]:
    """Fail a test that leaves asyncio tasks running behind it."""
    yield
    try:
        loop = asyncio.get_event_loop_policy().get_event_loop()
    except RuntimeError:
        return
    if loop.is_closed():
        return
    left = [t for t in asyncio.all_tasks(loop) if not t.done()]
    assert not left, f"tasks left behind: {left}"


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real ONNX posture model trained on simulated frames (fast, deterministic)."""
    return train_tiny_model(tmp_path_factory.mktemp("model") / "tiny.onnx")


@pytest.fixture(scope="session")
def demo_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A simulated log of every posture, with garbage lines, outliers and dropouts."""
    path = tmp_path_factory.mktemp("logs") / "demo.uwblog"
    simulate(parse_script(DEMO_SCRIPT), path, SimOptions(seed=1), header={"wearer": "sim"})
    return path


# A Zenoh session that a failed test left open keeps non-daemon Rust/Python threads alive, and
# the interpreter then waits for them at exit forever, after every result is in: CI would hang
# instead of failing. Once pytest has reported, leave without waiting for such threads.
_exit_status = 0


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    global _exit_status
    _exit_status = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config: pytest.Config) -> None:
    import os
    import sys
    import threading

    stuck = any(t.is_alive() and not t.daemon for t in threading.enumerate() if t is not threading.main_thread())
    if stuck or "zenoh" in sys.modules:  # zenoh's runtime can also block in interpreter finalisation
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_exit_status)
