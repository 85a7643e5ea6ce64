"""SIGINT and SIGTERM that are never lost, for the daemon and the tools.

asyncio's ``loop.add_signal_handler`` learns which signal came from a byte the C handler writes
to the loop's self-pipe, the pipe ``call_soon_threadsafe`` also writes to. A loop held up (a
``print`` blocked on a full stdout pipe, a slow journal) while other threads keep calling in
(Zenoh's callbacks) fills that pipe; the signal's byte is then dropped, and the signal with it:
Ctrl-C or systemd's stop does nothing. A Python handler (``signal.signal``) runs whatever
happened to that byte (the interpreter flags the signal itself), at the main thread's next step,
and hands the callback to the loop with ``call_soon_threadsafe``, which queues it even when the
pipe is full. The kernel may hand the signal to any thread (onnxruntime's, Zenoh's) while the
main one sleeps in the selector: a wakeup fd of our own (a socket pair the loop reads) wakes it,
so the handler runs at once. A byte dropped there is harmless: a full socket is readable.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import select
import signal
import socket
from collections.abc import Callable, Iterator
from types import FrameType
from typing import Any

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def on_stop_signals(callback: Callable[[], None], loop: asyncio.AbstractEventLoop | None = None,
                    on_second: Callable[[], None] | None = None) -> Iterator[bool]:
    """Call ``callback`` in the loop on each SIGINT or SIGTERM while the block runs, then put the
    former handlers back. ``on_second``: called in the handler itself on the second signal, so
    it runs however stuck the loop is (it should exit the process). Yields False where signals
    cannot be handled here (not the main thread, no such signals): the block runs without them."""
    loop = loop or asyncio.get_running_loop()
    seen = 0

    def handler(signum: int, frame: FrameType | None) -> None:
        nonlocal seen
        seen += 1
        if seen > 1 and on_second is not None:
            on_second()
            return
        with contextlib.suppress(RuntimeError):  # the loop is closed: nobody left to stop
            loop.call_soon_threadsafe(callback)

    before: dict[signal.Signals, Any] = {}
    handled = True
    try:
        for sig in STOP_SIGNALS:
            before[sig] = signal.signal(sig, handler)
    except (ValueError, OSError, AttributeError):  # not the main thread, or no such signal here
        handled = False
        _restore(before)
        before = {}
    wake = _Wakeup(loop) if handled else None
    try:
        yield handled
    finally:
        if wake is not None:
            wake.close()
        _restore(before)


class _Wakeup:
    """The process's signal wakeup fd, a socket the loop drains, while the block runs."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._r, self._w = socket.socketpair()
        self._r.setblocking(False)
        self._w.setblocking(False)
        self._reading = False
        self._before: int | None = None  # the wakeup fd ours replaced, once ours is set
        try:
            loop.add_reader(self._r.fileno(), self._drain)
            self._reading = True
            self._before = signal.set_wakeup_fd(self._w.fileno(), warn_on_full_buffer=False)
        except (ValueError, OSError, NotImplementedError, RuntimeError):  # a loop without readers
            self.close()

    def _drain(self) -> None:
        with contextlib.suppress(OSError):
            while self._r.recv(4096):
                pass

    def close(self) -> None:
        if self._before is not None:
            with contextlib.suppress(ValueError, OSError):
                now = signal.set_wakeup_fd(self._before)
                if now != self._w.fileno():  # another one set since ours: it stays
                    signal.set_wakeup_fd(now)
            self._before = None
        if self._reading:
            with contextlib.suppress(RuntimeError, ValueError, OSError):  # the loop is closed
                self._loop.remove_reader(self._r.fileno())
            self._reading = False
        self._r.close()
        self._w.close()


def _restore(handlers: dict[signal.Signals, Any]) -> None:
    for sig, old in handlers.items():
        if old is not None:  # None: a handler not set from Python, which cannot be put back
            signal.signal(sig, old)


def exit_now(event: str) -> None:
    """Leave the process at once with status 1 (a second signal), saying ``event`` on stderr if
    it can without waiting: the stuck thing may well be that very pipe."""
    with contextlib.suppress(OSError, ValueError):
        # Only if stderr takes it now; its flags are left alone (the terminal shares them).
        if select.select([], [2], [], 0)[1]:
            os.write(2, f"{event}: a second signal, exiting at once\n".encode())
    os._exit(1)
