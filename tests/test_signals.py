"""Stop signals reach the loop even when its self-pipe is full (uwbposed.signals)."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import threading
import time

from uwbposed.signals import on_stop_signals


async def test_a_signal_is_not_lost_while_the_loop_is_held_and_other_threads_call_in() -> None:
    """The loop is held up (a blocking call on its thread) while another thread calls into it
    thousands of times, as Zenoh's callbacks do: the self-pipe fills and asyncio's own signal
    handling would drop the signal. Ours still stops, and the former handler is back after."""
    loop = asyncio.get_running_loop()
    stopped = asyncio.Event()
    before = signal.getsignal(signal.SIGTERM)
    with on_stop_signals(stopped.set) as handled:
        assert handled

        def flood() -> None:
            for _ in range(20_000):
                loop.call_soon_threadsafe(lambda: None)

        def held() -> None:  # runs on the loop's thread, holding it
            t = threading.Thread(target=flood)
            t.start()
            t.join()  # the pipe is full by now: nobody read it
            os.kill(os.getpid(), signal.SIGTERM)

        loop.call_soon(held)
        await asyncio.wait_for(stopped.wait(), 60)  # a hang guard, not a timing
    assert signal.getsignal(signal.SIGTERM) is before


def test_off_the_main_thread_it_runs_without_signals() -> None:
    """Signals can only be handled on the main thread: elsewhere the block runs, told so."""
    seen: list[bool] = []

    def run() -> None:
        async def main() -> None:
            with on_stop_signals(lambda: None) as handled:
                seen.append(handled)

        asyncio.run(main())

    t = threading.Thread(target=run)
    t.start()
    t.join()
    assert seen == [False]


async def test_the_second_signal_is_handled_even_while_the_loop_is_stuck() -> None:
    """The daemon's second Ctrl-C must end it however stuck its loop is: ``on_second`` runs in
    the handler itself, while the loop's own callback (the first signal's) still waits."""
    stopped = asyncio.Event()
    during: list[tuple[bool, int]] = []
    seconds: list[int] = []
    with on_stop_signals(stopped.set, on_second=lambda: seconds.append(1)):

        def stuck() -> None:  # on the loop's thread: nothing the loop queued runs meanwhile
            os.kill(os.getpid(), signal.SIGINT)
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):  # the handlers run between these steps
                if seconds:
                    break
                os.sched_yield()
            during.append((stopped.is_set(), len(seconds)))

        asyncio.get_running_loop().call_soon(stuck)
        await asyncio.wait_for(stopped.wait(), 60)  # a hang guard, not a timing
    assert during == [(False, 1)]


async def test_a_signal_taken_by_another_thread_wakes_the_sleeping_loop() -> None:
    """The kernel may give a process's signal to any of its threads (onnxruntime's, Zenoh's).
    The loop, asleep with nothing due, must wake for it and stop: the only timer here is the
    hang guard's, and without a wakeup the stop would wait for it and fail."""
    stopped = asyncio.Event()
    before = signal.set_wakeup_fd(-1)
    signal.set_wakeup_fd(before)
    with on_stop_signals(stopped.set):
        ready = threading.Event()
        worker = threading.Thread(target=ready.wait)
        worker.start()
        loop = asyncio.get_running_loop()

        def kick() -> None:  # a moment after, so that the loop is asleep by then (most likely)
            time.sleep(0.2)
            signal.pthread_kill(worker.ident or 0, signal.SIGTERM)

        loop.call_soon(lambda: threading.Thread(target=kick).start())
        guard: list[bool] = []
        woken = loop.call_later(60, guard.append, True)  # the only timer: what wakes a deaf loop
        try:
            await asyncio.wait_for(stopped.wait(), 120)
            assert not guard, "the loop slept through the signal until its next timer"
        finally:
            woken.cancel()
            ready.set()
            worker.join()
    assert signal.set_wakeup_fd(before) == before  # the former wakeup fd is back


def test_the_second_signal_leaves_the_terminal_as_it_was() -> None:
    """The message of a second signal must not set the terminal's stderr non-blocking: the
    shell and the programs after the daemon share it."""
    r, w = os.pipe()
    try:
        code = "from uwbposed.signals import exit_now; exit_now('second_signal_exit')"
        proc = subprocess.run([sys.executable, "-c", code], stderr=w, check=False)
        assert proc.returncode == 1
        assert os.get_blocking(w)
        assert b"second_signal_exit: a second signal" in os.read(r, 4096)
    finally:
        os.close(r)
        os.close(w)
