"""SafeStop: damp (kp = 0, kd > 0) for a set time, then disable every motor, confirmed by the replies.

Why damping first: disabling a standing robot drops it; a damped joint lets it sink slowly. Why confirm: a
motor that did not answer its exit frame may still be in motor mode, so disabling is retried
``disable_attempts`` times and the report says which motors never confirmed.

It runs on every exit path. :meth:`SafeStop.armed` is the guard the control loop wraps around everything that may
leave motors enabled: a normal end, a trip, an exception anywhere, ``KeyboardInterrupt`` (Ctrl-C with Python's
default handler) or ``SystemExit`` all leave through it; with ``OperatorStop.signals()`` installed, Ctrl-C and
SIGTERM end the episode at the next cycle instead and the same path runs. A second Ctrl-C during the stop
shortens the damping but never skips the disable. Errors during the stop (a dead bus, a failing clock) are
recorded, not raised, and the disable runs in a ``finally``: it is attempted whatever happened while damping.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from minitaur_hil.config import SafeStopConfig
from minitaur_hil.control.clock import LoopClock
from minitaur_hil.robot.io import MotorIO
from minitaur_hil.safety.reasons import ReasonCode

__all__ = ["SafeStop", "SafeStopReport"]

LOG = logging.getLogger("minitaur_hil.safety")

_MAX_CONSECUTIVE_ERRORS = 3


@dataclass(frozen=True, slots=True)
class SafeStopReport:
    """What a stop did. ``confirmed`` is True only when every motor confirmed its disable."""

    reason: ReasonCode
    detail: str
    damping_cycles: int
    attempts: int
    disabled: tuple[bool, ...]
    errors: tuple[str, ...] = field(default=())
    duration_s: float = 0.0

    @property
    def confirmed(self) -> bool:
        return bool(self.disabled) and all(self.disabled)

    def to_message(self) -> dict[str, Any]:
        return {
            "reason": self.reason.value,
            "detail": self.detail,
            "damping_cycles": self.damping_cycles,
            "attempts": self.attempts,
            "disabled": list(self.disabled),
            "confirmed": self.confirmed,
            "errors": list(self.errors),
            "duration_s": self.duration_s,
        }


class SafeStop:
    """Stops one robot's motors. ``bus_period_s`` paces the damping cycles on ``clock``."""

    def __init__(
        self, motors: MotorIO, config: SafeStopConfig, clock: LoopClock, bus_period_s: float
    ) -> None:
        self.motors = motors
        self.config = config
        self.clock = clock
        self.bus_period_s = bus_period_s
        self.pending = False
        self.reports: list[SafeStopReport] = []
        #: The last measured motor angles, used as q_des while damping (kp = 0 makes it irrelevant to torque).
        self.last_q = np.full(8, np.nan)
        self._damped = 0

    @property
    def last_report(self) -> SafeStopReport | None:
        return self.reports[-1] if self.reports else None

    @contextmanager
    def armed(self) -> Iterator[SafeStop]:
        """Guard a block that enables motors: on any exit without a stop having run, run one."""
        self.pending = True
        try:
            yield self
        except BaseException as exc:
            if self.pending:
                reason = (
                    ReasonCode.OPERATOR_STOP if isinstance(exc, KeyboardInterrupt) else ReasonCode.EXCEPTION
                )
                self.run(reason, f"{type(exc).__name__}: {exc}")
            raise
        finally:
            if self.pending:
                self.run(ReasonCode.EXCEPTION, "left the guarded block without a safe stop")

    def run(self, reason: ReasonCode, detail: str = "") -> SafeStopReport:
        """Damp, then disable with retries. Never raises for bus or clock errors; returns (and keeps) the report.

        Whatever fails while damping (the bus, the clock, a second Ctrl-C) ends the damping early and is
        recorded; the disable attempts always run (``finally``). A ``SystemExit`` or other non-``Exception``
        raised while damping or disabling still propagates, after every disable attempt has been made."""
        start = time.monotonic()
        self.pending = False
        errors: list[str] = []
        self._damped = 0
        try:
            try:
                self._damp(errors)
            except KeyboardInterrupt:
                errors.append("damping cut short by KeyboardInterrupt")
            except Exception as exc:  # noqa: BLE001 - a failing clock or bus must not skip the disable
                errors.append(f"damping abandoned: {type(exc).__name__}: {exc}")
            except BaseException as exc:
                errors.append(f"damping cut short by {type(exc).__name__}")
                raise
        finally:
            disabled, attempts, deferred = self._disable(errors)
            report = SafeStopReport(
                reason, detail, self._damped, attempts, disabled, tuple(errors), time.monotonic() - start
            )
            self.reports.append(report)
            self._log(report)
            if deferred is not None:
                raise deferred
        return report

    def _disable(self, errors: list[str]) -> tuple[tuple[bool, ...], int, BaseException | None]:
        """Every disable attempt, whatever an attempt raises. Returns (confirmations, attempts, the first
        non-``Exception`` an attempt raised, for the caller to re-raise once the report is kept)."""
        disabled: tuple[bool, ...] = ()
        attempts = 0
        deferred: BaseException | None = None
        for attempts in range(1, self.config.disable_attempts + 1):
            try:
                disabled = tuple(self.motors.disable())
            except KeyboardInterrupt:
                errors.append(f"disable attempt {attempts} interrupted")
                continue
            except Exception as exc:  # noqa: BLE001 - a dead bus must not stop the remaining attempts
                errors.append(f"disable attempt {attempts}: {type(exc).__name__}: {exc}")
                continue
            except BaseException as exc:  # noqa: BLE001 - SystemExit and the like: finish the attempts first
                errors.append(f"disable attempt {attempts}: {type(exc).__name__}")
                deferred = deferred or exc
                continue
            if disabled and all(disabled):
                break
        return disabled, attempts, deferred

    def _log(self, report: SafeStopReport) -> None:
        log = LOG.info if report.confirmed else LOG.error
        log(
            "safe stop (%s%s): %d damping cycles, disable %s after %d attempt(s)%s",
            report.reason.value,
            f": {report.detail}" if report.detail else "",
            report.damping_cycles,
            "confirmed" if report.confirmed else f"NOT confirmed {report.disabled}",
            report.attempts,
            f"; errors: {list(report.errors)}" if report.errors else "",
        )

    def _damp(self, errors: list[str]) -> None:
        """Damping cycles, counted in ``_damped`` as they complete (so a failure midway keeps the count)."""
        n = math.ceil(self.config.damping_s / self.bus_period_s - 1e-9) if self.config.damping_s > 0 else 0
        if n == 0:
            return
        self.clock.start(self.bus_period_s)
        consecutive = 0
        for _ in range(n):
            self.clock.wait_next()
            q = np.where(np.isfinite(self.last_q), self.last_q, 0.0)
            try:
                readings = self.motors.cycle(q, 0.0, self.config.damping_kd)
            except Exception as exc:  # noqa: BLE001 - keep damping/disabling whatever the bus does
                errors.append(f"damping cycle: {type(exc).__name__}: {exc}")
                consecutive += 1
                if consecutive >= _MAX_CONSECUTIVE_ERRORS:
                    errors.append("damping abandoned after repeated bus errors")
                    break
                continue
            consecutive = 0
            self._damped += 1
            self.last_q = np.where(np.isfinite(readings.q), readings.q, self.last_q)
