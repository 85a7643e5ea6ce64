"""The systemd notify protocol, spoken by hand (no libsystemd binding needed).

Protocol facts (sd_notify(3)): a ``Type=notify`` service sends newline-separated ``KEY=value``
assignments as one datagram to the Unix socket named in ``$NOTIFY_SOCKET``; a leading ``@``
names a socket in the abstract namespace (the ``@`` stands for a NUL byte). ``READY=1`` once
started, ``WATCHDOG=1`` at least every ``$WATCHDOG_USEC``/2 when ``WatchdogSec=`` is set (only
if ``$WATCHDOG_PID`` is unset or ours), ``STOPPING=1`` when shutting down, ``STATUS=<text>``
for ``systemctl status``.

The component sends WATCHDOG=1 only while the service is healthy (the source and every robot
task alive, the loop turning), so a wedged daemon is restarted by systemd.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
from collections.abc import Mapping
from typing import TYPE_CHECKING

import structlog

if TYPE_CHECKING:
    from uwbposed.service import Service

log = structlog.get_logger("uwbposed.components.notify")

# Without a watchdog, STATUS= is still refreshed this often so `systemctl status` is current.
STATUS_INTERVAL_S = 5.0
NO_FRAMES_S = 1.0  # no complete frame for this long: STATUS says so instead of the last posture


class Notifier:
    """One datagram socket to ``$NOTIFY_SOCKET``; ``send`` never raises (notify is best effort)."""

    def __init__(self, address: str) -> None:
        # '@' is the documented spelling of a leading NUL: the abstract namespace.
        self.address = "\0" + address[1:] if address.startswith("@") else address
        self._sock: socket.socket | None = None
        self.sent = 0
        self.failed = 0

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None) -> Notifier | None:
        env = os.environ if env is None else env
        address = env.get("NOTIFY_SOCKET")
        return cls(address) if address else None

    def send(self, **fields: str | int) -> bool:
        """Send ``KEY=value`` lines in one datagram, e.g. ``send(READY=1, STATUS="up")``."""
        payload = "\n".join(f"{k}={_one_line(str(v))}" for k, v in fields.items()).encode("utf-8")
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)  # a datagram to a local socket; never stall the loop
            self._sock.sendto(payload, self.address)
        except OSError as e:
            self.failed += 1
            # Report the first failure; repeats are noise (systemd may be gone during shutdown).
            (log.warning if self.failed == 1 else log.debug)("notify_failed", error=f"{type(e).__name__}: {e}")
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _one_line(text: str) -> str:
    # A newline would start a new assignment: keep every value on one line.
    return text.replace("\n", " ")


def watchdog_interval(env: Mapping[str, str] | None = None) -> float | None:
    """Seconds between WATCHDOG=1 pings (half of WatchdogSec=), or None if no watchdog is ours."""
    env = os.environ if env is None else env
    usec = env.get("WATCHDOG_USEC")
    pid = env.get("WATCHDOG_PID")
    if not usec:
        return None
    if pid and pid != str(os.getpid()):
        return None  # the watchdog belongs to another process (we were forked or exec'd from it)
    try:
        seconds = int(usec) / 1e6
    except ValueError:
        return None
    return seconds / 2 if seconds > 0 else None


def status_text(service: Service) -> str:
    """``posture up (0.93), 15.0 frames/s, robots 2/2 connected`` for ``systemctl status``."""
    s = service.status()
    posture = s["posture"] or "unsure"
    last = service.pipeline.last_frame_t
    if last is None or service.clock.now() - last > NO_FRAMES_S:
        posture = "none (no frames)"  # the last posture is stale: do not show it as current
    if s["override"]:
        posture = f"OVERRIDE {s['override']}"
    arming = s.get("arming")
    if arming is not None and not arming["armed"]:
        posture = f"NOT ARMED ({'arming' if arming['pending'] else 'ctl arm, or stand still in standby'})"
    robots = s["robots"]
    connected = sum(1 for r in robots.values() if r["connected"])
    failed = len(s["failed_robots"])
    text = f"posture {posture}, {s['frames_per_s']:.1f} frames/s, robots {connected}/{len(robots)} connected"
    if failed:
        text += f", {failed} failed to start"
    return text


async def notify_component(service: Service) -> None:
    """A Service component: READY, WATCHDOG while healthy, STATUS, and STOPPING on shutdown."""
    notifier = Notifier.from_env()
    if notifier is None:
        return  # not started by systemd (or not Type=notify): nothing to do
    wd = watchdog_interval()
    interval = min(wd, STATUS_INTERVAL_S) if wd is not None else STATUS_INTERVAL_S
    notifier.send(READY=1, STATUS=status_text(service))
    log.info("notify_ready", watchdog_s=None if wd is None else round(wd * 2, 3))
    unhealthy_reported: str | None = None
    try:
        while not service.stopping.is_set():
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(interval):
                    await service.stopping.wait()
            if service.stopping.is_set():
                break
            fields: dict[str, str | int] = {"STATUS": status_text(service)}
            problem = service.health()
            if problem is None:
                if wd is not None:
                    fields["WATCHDOG"] = 1
                unhealthy_reported = None
            elif problem != unhealthy_reported:
                # No ping: systemd restarts us after WatchdogSec= (Restart=on-failure).
                log.error("unhealthy", reason=problem)
                unhealthy_reported = problem
            notifier.send(**fields)
        notifier.send(STOPPING=1, STATUS="stopping: robots sent their safe state")
        # Stay until cancelled, so the component ends with the service like the others.
        await asyncio.Event().wait()
    finally:
        notifier.close()
