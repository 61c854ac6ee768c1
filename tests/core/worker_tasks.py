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
