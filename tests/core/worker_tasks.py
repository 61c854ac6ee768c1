"""Task functions for the supervised-pool tests (imported by spawned workers)."""

import os
import signal
import time


def square(x):
    return x * x


def misbehave(kind, x):
    if kind == "crash":
        os.kill(os.getpid(), signal.SIGSEGV)  # what a native library bug looks like
    if kind == "hang":
        time.sleep(60)
    if kind == "raise":
        raise ValueError(f"bad input {x}")
    return x


def crash_once(marker, x):
    """Crash the worker the first time (no marker file yet), return ``x`` after."""
    if not os.path.exists(marker):
        open(marker, "w").close()
        os.kill(os.getpid(), signal.SIGSEGV)
    return x


def offset(base):
    """An init function: its value becomes every task's first argument."""
    return base


def add(base, x):
    return base + x
