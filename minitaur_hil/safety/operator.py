"""Operator stop: one thread-safe flag set by Ctrl-C, SIGTERM or a key, read by the loop every cycle.

Signals never raise into the control loop: the handler only sets the flag, the loop sees it at its next check and
ends the episode through SafeStop. A second Ctrl-C does not skip SafeStop either (a robot must not be left enabled
because someone pressed Ctrl-C twice); use SIGKILL to abandon the process, the motors' own watchdog then goes limp.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType
from typing import Any

__all__ = ["OperatorStop"]


class OperatorStop:
    """A latched stop request with the reason it was made ("ctrl-c", "sigterm", "key", ...)."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self._lock = threading.Lock()
        self._reason: str | None = None
        #: Number of requests since the last clear (e.g. Ctrl-C pressed twice).
        self.count = 0

    def request(self, reason: str) -> None:
        with self._lock:
            if self._reason is None:
                self._reason = reason
            self.count += 1
        self._event.set()

    @property
    def requested(self) -> bool:
        return self._event.is_set()

    @property
    def reason(self) -> str | None:
        with self._lock:
            return self._reason

    def clear(self) -> None:
        with self._lock:
            self._reason = None
            self.count = 0
        self._event.clear()

    def wait(self, timeout_s: float) -> bool:
        return self._event.wait(timeout_s)

    @contextmanager
    def signals(self) -> Iterator[OperatorStop]:
        """Route SIGINT and SIGTERM to this flag while the block runs (main thread only; elsewhere a no-op)."""
        if threading.current_thread() is not threading.main_thread():
            yield self
            return
        previous: dict[int, Any] = {}

        def handler(signum: int, _frame: FrameType | None) -> None:
            self.request("ctrl-c" if signum == signal.SIGINT else "sigterm")

        for sig in (signal.SIGINT.value, signal.SIGTERM.value):
            previous[sig] = signal.signal(sig, handler)
        try:
            yield self
        finally:
            for sig, old in previous.items():
                signal.signal(sig, old)
