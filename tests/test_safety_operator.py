"""Operator stop: SIGINT and SIGTERM set the flag instead of raising; the old handlers come back."""

from __future__ import annotations

import os
import signal

from minitaur_hil.safety.operator import OperatorStop


def test_signals_set_the_flag_and_restore_handlers() -> None:
    before = signal.getsignal(signal.SIGTERM)
    stop = OperatorStop()
    with stop.signals():
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.wait(1.0)
        os.kill(os.getpid(), signal.SIGINT)  # no KeyboardInterrupt inside the block
        stop.wait(1.0)
    assert stop.reason == "sigterm" and stop.count == 2
    assert signal.getsignal(signal.SIGTERM) is before
    stop.clear()
    assert not stop.requested and stop.reason is None


def test_key_request() -> None:
    stop = OperatorStop()
    stop.request("key")
    stop.request("ctrl-c")
    assert stop.requested and stop.reason == "key"
