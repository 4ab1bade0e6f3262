"""Why a calibration procedure refused: one ``Problem`` per motor (or the IMU) and reason."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from minitaur_hil.calibration.model import CalibrationError

Reason = Literal[
    "no-reply",
    "fault",
    "noisy",
    "moving",
    "out-of-range",
    "did-not-follow",
    "direction-not-observed",
    "aborted",
]


@dataclass(frozen=True)
class Problem:
    """One reason to refuse, for one motor."""

    motor: str
    reason: Reason
    detail: str

    def __str__(self) -> str:
        return f"{self.motor}: {self.reason}: {self.detail}"


class CalibrationRefusedError(CalibrationError):
    """The procedure refused to produce a calibration; ``problems`` says why, motor by motor."""

    def __init__(self, what: str, problems: Sequence[Problem]) -> None:
        self.problems = list(problems)
        super().__init__(f"{what} refused:\n  " + "\n  ".join(str(p) for p in self.problems))
