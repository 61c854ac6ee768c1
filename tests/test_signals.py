"""SIGTERM as Ctrl-C (packbench._signals), the handler every command installs."""

import os
import signal
import time

import pytest

from packbench._signals import sigterm_interrupts


def test_sigterm_raises_keyboard_interrupt_until_undone():
    before = signal.getsignal(signal.SIGTERM)
    undo = sigterm_interrupts()
    try:
        with pytest.raises(KeyboardInterrupt, match="signal 15"):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler runs at the next bytecode; never reached
    finally:
        undo()
    assert signal.getsignal(signal.SIGTERM) is before
