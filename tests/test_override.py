"""Override requests: a repeat changes nothing, a stronger hold goes through at once, anything
else is rate-limited and coalesced, and the log says so once a second with the counts."""

from __future__ import annotations

import time

import pytest
from structlog.testing import capture_logs

from tests.helpers import eventually
from uwbposed.override import BURST, RATE_PER_S, OverrideLimiter


def _limiter() -> tuple[OverrideLimiter, list[str | None]]:
    applied: list[str | None] = []
    return OverrideLimiter(applied.append), applied


async def test_a_repeat_changes_nothing() -> None:
    limiter, applied = _limiter()
    for _ in range(100):
        limiter.request("hover")
    assert applied == ["hover"] and limiter.counts == {"applied": 1, "unchanged": 99}
    limiter.close()


async def test_a_flood_of_alternating_requests_moves_the_robots_a_few_times_a_second() -> None:
    limiter, applied = _limiter()
    t0 = time.monotonic()
    with capture_logs() as logs:
        for i in range(3000):
            limiter.request("hover" if i % 2 else "resume")
        elapsed = time.monotonic() - t0
        limiter.close()
    # Each resume takes a token (BURST, then RATE_PER_S); each hover after it goes through.
    assert len(applied) <= 2 * (BURST + RATE_PER_S * elapsed) + 2
    assert limiter.counts["applied"] == len(applied) and sum(limiter.counts.values()) == 3000
    lines = [e for e in logs if e["event"] in ("override", "overrides_coalesced")]
    assert len(lines) <= 2 + elapsed  # one at once, then the counts once an interval
    assert sum(e.get("requests", 1) for e in lines) == 3000


async def test_a_stronger_hold_never_waits() -> None:
    limiter, applied = _limiter()
    limiter._tokens = 0.0  # every token taken
    limiter.request("hover")
    limiter.request("land")
    assert applied == ["hover", "land"]
    limiter.request("hover")  # weaker: waits for a token
    assert applied == ["hover", "land"] and limiter.state == "land"
    limiter.request("land")  # what holds: the waiting change is dropped
    limiter._tokens = 5.0
    await eventually(lambda: limiter._timer is None)
    assert applied == ["hover", "land"]
    limiter.close()


async def test_a_waiting_resume_goes_through_when_a_token_is_due() -> None:
    limiter, applied = _limiter()
    limiter.request("land")
    limiter._tokens = 0.0
    assert limiter.request("resume") is None
    assert limiter.state == "land"  # waiting
    await eventually(lambda: applied == ["land", None], timeout_s=30)
    limiter.close()


def test_an_unknown_command_is_refused() -> None:
    limiter, _ = _limiter()
    with pytest.raises(ValueError, match="unknown override"):
        limiter.request("fly")
