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
import signal
from collections.abc import Callable, Iterator
from types import FrameType
from typing import Any

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def on_stop_signals(callback: Callable[[], None], loop: asyncio.AbstractEventLoop | None = None) -> Iterator[bool]:
    """Call ``callback`` in the loop on each SIGINT or SIGTERM while the block runs, then put the
    former handlers back. Yields False where signals cannot be handled here (not the main thread,
    no such signals): the block runs without them."""
    loop = loop or asyncio.get_running_loop()

    def handler(signum: int, frame: FrameType | None) -> None:
        with contextlib.suppress(RuntimeError):  # the loop is closed: nobody left to stop
            loop.call_soon_threadsafe(callback)

    before: dict[signal.Signals, Any] = {}
    try:
        for sig in STOP_SIGNALS:
            before[sig] = signal.signal(sig, handler)
    except (ValueError, OSError, AttributeError):  # not the main thread, or no such signal here
        for sig, old in before.items():
            signal.signal(sig, old)
        yield False
        return
    try:
        yield True
    finally:
        for sig, old in before.items():
            signal.signal(sig, old)
