"""The operator's side of a training run: pre-flight before the first episode, the reset prompt between
episodes, and the rules that end a run (the same as ``minitaur-hil walk``'s, from ``control.bench``).

* Before the first episode the pre-flight must pass (all motors reply, IMU and mocap live, calibration
  loaded, bus load acceptable), in the emulator too.
* After every episode: a SafeStop that did not confirm every motor disabled ends the run at once; a Ctrl-C or
  SIGTERM ends it after the episode's safe stop.
* Between episodes on hardware the prompt says what ended the episode and waits: Enter continues, ``s`` stops,
  ``r`` re-runs the pre-flight. With ``auto_reset`` (emulator only) the emulator resets itself.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from minitaur_hil.control.bench import ResetChoice, parse_reset_answer, reset_prompt
from minitaur_hil.control.preflight import PreflightReport, run_preflight
from minitaur_hil.control.records import EpisodeResult
from minitaur_hil.control.session import RobotSession
from minitaur_hil.safety.operator import OperatorStop


class RunStopError(Exception):
    """The run must end now; ``exit_code`` 3 = a safety condition or the operator, 1 = a failed pre-flight."""

    def __init__(self, message: str, exit_code: int) -> None:
        super().__init__(message)
        self.exit_code = exit_code


@dataclass
class BenchFlow:
    session: RobotSession
    operator: OperatorStop
    auto_reset: bool
    ask: Callable[[str], str] = input
    say: Callable[[str], None] = print
    show_preflight: Callable[[PreflightReport], None] | None = None

    def preflight(self) -> PreflightReport:
        if self.session.is_emulated:
            self.session.reset_robot()
        report = run_preflight(self.session)
        if self.show_preflight is not None:
            self.show_preflight(report)
        return report

    def before_first(self) -> None:
        report = self.preflight()
        if not report.ok:
            failed = "; ".join(f"{row.name}: {row.detail}" for row in report.failures)
            raise RunStopError(f"pre-flight failed: {failed}", 1)

    def reset_before_episode(self) -> None:
        if self.session.is_emulated:
            self.session.reset_robot()

    def after_episode(self, result: EpisodeResult, next_index: int, more: bool) -> bool:
        """Apply the end-of-episode rules; returns False when the run should stop (operator's choice)."""
        if result.safe_stop is None or not result.safe_stop.confirmed:
            raise RunStopError(
                "SafeStop could NOT confirm every motor disabled: cut motor power before touching the robot",
                3,
            )
        if self.operator.requested and self.operator.reason in {"ctrl-c", "sigterm"}:
            self.say(reset_prompt(result, None))
            return False
        self.operator.clear()
        if not more or self.auto_reset:
            return more
        last_ok = True
        while True:
            choice = parse_reset_answer(self.ask(reset_prompt(result, next_index)))
            if self.operator.requested and self.operator.reason in {"ctrl-c", "sigterm"}:
                return False
            if choice is ResetChoice.STOP:
                return False
            if choice is ResetChoice.PREFLIGHT:
                last_ok = self.preflight().ok
                if not last_ok:
                    self.say("Pre-flight failed: fix the failing checks, then r to re-check or s to stop.")
                continue
            if choice is ResetChoice.CONTINUE:
                if last_ok:
                    return True
                self.say("The last pre-flight failed: r to re-check or s to stop.")
                continue
            self.say("Press Enter to continue, s to stop, r to re-run the pre-flight check.")


def print_preflight(console: Any) -> Callable[[PreflightReport], None]:
    from rich.table import Table

    def show(report: PreflightReport) -> None:
        table = Table(title="pre-flight check", title_justify="left")
        table.add_column("check")
        table.add_column("")
        table.add_column("detail")
        for row in report.rows:
            table.add_row(row.name, "[green]ok[/green]" if row.ok else "[red]FAIL[/red]", row.detail)
        console.print(table)

    return show
