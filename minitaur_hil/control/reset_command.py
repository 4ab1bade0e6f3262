"""An operator's reset command: what puts the robot back in its start pose between episodes when a person need
not (a gantry, a stand-up routine of the lab's own, ``minitaur-hil emulate reset`` for a separate emulator).

Its exit status decides: 0 is "the robot is back", and the pre-flight then checks that it is (every motor
replies, joint angles within limits, upright, mocap live) before the next episode; anything else, a time-out
or a pre-flight that fails hands the decision back to the operator's prompt. It is the operator's own command,
run through the shell as they wrote it, never a way around ``--auto-reset``'s refusal on hardware: nothing
resets a real robot unless the operator wrote the command that does.
"""

from __future__ import annotations

import subprocess
from dataclasses import dataclass

__all__ = ["DEFAULT_RESET_TIMEOUT_S", "ResetCommand", "ResetOutcome"]

#: How long a reset may take before the prompt takes over, seconds.
DEFAULT_RESET_TIMEOUT_S = 120.0
_TAIL_LINES = 5


@dataclass(frozen=True)
class ResetOutcome:
    ok: bool
    message: str


@dataclass(frozen=True)
class ResetCommand:
    """``command`` runs through ``/bin/sh -c`` with no standard input (a prompt of its own would hang it)."""

    command: str
    timeout_s: float = DEFAULT_RESET_TIMEOUT_S

    def __post_init__(self) -> None:
        if not self.command.strip():
            raise ValueError("the reset command is empty")
        if not 0.0 < self.timeout_s <= 3600.0:
            raise ValueError(f"the reset timeout must be within (0, 3600] s, got {self.timeout_s}")

    def run(self) -> ResetOutcome:
        try:
            done = subprocess.run(
                self.command, shell=True, stdin=subprocess.DEVNULL, capture_output=True, text=True,
                errors="replace", timeout=self.timeout_s, check=False,
            )  # fmt: skip
        except subprocess.TimeoutExpired:
            return ResetOutcome(False, f"reset command timed out after {self.timeout_s:g} s: {self.command}")
        except OSError as exc:
            return ResetOutcome(False, f"reset command could not run ({exc.strerror or exc}): {self.command}")
        if done.returncode != 0:
            tail = "\n".join((done.stderr or done.stdout).strip().splitlines()[-_TAIL_LINES:])
            status = f"signal {-done.returncode}" if done.returncode < 0 else f"exit {done.returncode}"
            return ResetOutcome(
                False, f"reset command failed ({status}): {self.command}" + (f"\n{tail}" if tail else "")
            )
        return ResetOutcome(True, f"reset command done: {self.command}")
