"""Operator stop: one thread-safe flag set by Ctrl-C, SIGTERM, SIGHUP or a key, read by the loop every cycle.

SIGHUP is what a dropped ssh session or a closed terminal sends: the robot must be parked as for SIGTERM, not left
to go limp on its watchdog with the episode in progress lost.

Signals never raise into the control loop: the handler only sets the flag, the loop sees it at its next check and
ends the episode through SafeStop. A second Ctrl-C does not skip SafeStop either (a robot must not be left enabled
because someone pressed Ctrl-C twice); use SIGKILL to abandon the process, the motors' own watchdog then goes limp.
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType
from typing import Any

__all__ = ["STOP_SIGNALS", "OperatorStop", "ignore_stop_signals", "signal_reason"]

#: The signals that ask a run to stop: through SafeStop, storing the episode in progress.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
_REASONS = {signal.SIGINT: "ctrl-c", signal.SIGTERM: "sigterm", signal.SIGHUP: "sighup"}


def signal_reason(signum: int) -> str:
    """The operator-stop reason a stop signal gives ("ctrl-c", "sigterm", "sighup")."""
    return _REASONS.get(signal.Signals(signum), signal.Signals(signum).name.lower())


def ignore_stop_signals() -> None:
    """For a child process whose parent owns the stop (a learner, a log writer): a hangup or Ctrl-C reaches the
    whole process group, and the child must outlive it until the parent has parked the robot and says close."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)


def _leave_the_hung_up_terminal() -> None:
    """Point stdout and stderr that were the terminal at /dev/null: after a hangup every write to it fails (EIO),
    and the safe stop and the storing of the episode must not trip over a progress line."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd in (1, 2):
            try:
                if os.isatty(fd):
                    os.dup2(devnull, fd)
            except OSError:
                pass
    finally:
        os.close(devnull)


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
    def by_signal(self) -> bool:
        """Whether the stop came from a signal (Ctrl-C, SIGTERM, SIGHUP), which ends the whole run, not only the
        episode (a key or the operator flow's own stop asks for one episode)."""
        with self._lock:
            return self._reason in _REASONS.values()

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
        """Route SIGINT, SIGTERM and SIGHUP to this flag while the block runs (main thread only; elsewhere a
        no-op)."""
        if threading.current_thread() is not threading.main_thread():
            yield self
            return
        previous: dict[int, Any] = {}

        def handler(signum: int, _frame: FrameType | None) -> None:
            if signum == signal.SIGHUP:
                _leave_the_hung_up_terminal()
            self.request(signal_reason(signum))

        for sig in (s.value for s in STOP_SIGNALS):
            if sig == signal.SIGHUP and signal.getsignal(sig) is signal.SIG_IGN:
                continue  # started under nohup: the user asked for the run to outlive the terminal
            previous[sig] = signal.signal(sig, handler)
        try:
            yield self
        finally:
            for sig, old in previous.items():
                signal.signal(sig, old)
