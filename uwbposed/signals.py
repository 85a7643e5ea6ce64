"""SIGINT and SIGTERM that are never lost, for the daemon and the tools.

asyncio's ``loop.add_signal_handler`` learns which signal came from a byte the C handler writes
to the loop's self-pipe, the pipe ``call_soon_threadsafe`` also writes to. A loop held up (a
``print`` blocked on a full stdout pipe, a slow journal) while other threads keep calling in
(Zenoh's callbacks) fills that pipe; the signal's byte is then dropped, and the signal with it:
Ctrl-C or systemd's stop does nothing. A Python handler (``signal.signal``) runs whatever
happened to that byte (the interpreter flags the signal itself), at the main thread's next step,
and hands the callback to the loop with ``call_soon_threadsafe``, which queues it even when the
pipe is full.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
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
    try:
        yield handled
    finally:
        _restore(before)


def _restore(handlers: dict[signal.Signals, Any]) -> None:
    for sig, old in handlers.items():
        if old is not None:  # None: a handler not set from Python, which cannot be put back
            signal.signal(sig, old)


def exit_now(event: str) -> None:
    """Leave the process at once with status 1 (a second signal), saying ``event`` on stderr if
    it can without waiting: the stuck thing may well be that very pipe."""
    with contextlib.suppress(OSError):
        os.set_blocking(2, False)
        os.write(2, f"{event}: a second signal, exiting at once\n".encode())
    os._exit(1)
