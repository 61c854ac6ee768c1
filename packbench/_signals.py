"""SIGTERM as Ctrl-C: long commands stop through their KeyboardInterrupt path, saving their work.

A command started in the background ignores SIGINT (shells start ``&`` jobs so), and ``kill``
or a job scheduler's time limit sends SIGTERM; without a handler the process would die on the
spot, skipping the final checkpoint of ``train`` and the shutdown of worker pools.
"""

from __future__ import annotations

from typing import Callable

__all__ = ["sigterm_interrupts"]


def sigterm_interrupts() -> Callable[[], None]:
    """Make SIGTERM raise KeyboardInterrupt in this process; returns the undo.

    Outside the main thread (where no signal handler can be set) it does nothing.
    """
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def interrupt(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, interrupt)
    return lambda: signal.signal(signal.SIGTERM, previous)
