"""The operator's side of a run of episodes, for every command that runs them (walk, evaluate, train, collect).

* Before the first episode the pre-flight must pass (all motors reply, IMU and mocap live, calibration loaded,
  bus load acceptable), in the emulator too.
* After every episode: a SafeStop that could not confirm every motor disabled ends the run at once (nobody
  should walk up to a robot whose motors may still be live); a Ctrl-C or SIGTERM ends it after the episode's
  safe stop; a key stop ends only that episode.
* Between episodes the prompt says what ended the episode and asks the operator to reset the robot: Enter
  continues, ``s`` stops, ``r`` re-runs the pre-flight (and asks again). ``auto_reset`` (the emulator resets
  itself, no prompt) exists for the emulator only and is refused on hardware. A ``reset_command``
  (``control/reset_command.py``, the operator's own) runs instead of the prompt; when it succeeds and the
  pre-flight then passes, the next episode starts; otherwise the prompt comes back.

In the emulator the robot is reset (``Emulator.reset``) before every episode and every pre-flight, prompt or not:
the prompt then only paces the run. The I/O is injected (``ask`` reads one answer, ``say`` prints plain text), so
the CLI uses the terminal and tests use lists. Episodes are counted from 0 everywhere (prompts, logs, metrics).
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from enum import Enum
from typing import TYPE_CHECKING, Any

from minitaur_hil.control.preflight import PreflightReport, run_preflight
from minitaur_hil.control.records import EpisodeResult
from minitaur_hil.control.reset_command import ResetCommand
from minitaur_hil.exit_codes import ExitCode
from minitaur_hil.safety.operator import OperatorStop
from minitaur_hil.safety.reasons import ReasonCode

if TYPE_CHECKING:
    from minitaur_hil.control.loop import ControlLoop, Policy
    from minitaur_hil.control.opened_robot import OpenedRobot

__all__ = [
    "AUTO_RESET_REFUSED",
    "EpisodeRun",
    "OperatorFlow",
    "ResetChoice",
    "RunStopError",
    "check_auto_reset",
    "parse_reset_answer",
    "preflight_table",
    "reset_prompt",
    "run_episodes",
]

AUTO_RESET_REFUSED = "--auto-reset is for the emulator only: on the robot the operator resets it"
UNSAFE_STOP = "SafeStop could NOT confirm every motor disabled: cut motor power before touching the robot"


class RunStopError(Exception):
    """The run must end now. ``exit_code``: 3 = a safety condition, 1 = a failed pre-flight, 2 = a workflow the
    configuration does not allow (``--auto-reset`` on hardware)."""

    def __init__(self, message: str, exit_code: int) -> None:
        super().__init__(message)
        self.exit_code = exit_code


def check_auto_reset(auto_reset: bool, is_emulated: bool) -> None:
    """The one place that refuses ``--auto-reset`` on hardware.

    :raises RunStopError: (exit code 2) for ``auto_reset`` on a robot that is not emulated.
    """
    if auto_reset and not is_emulated:
        raise RunStopError(AUTO_RESET_REFUSED, ExitCode.USAGE)


class ResetChoice(Enum):
    CONTINUE = "continue"
    STOP = "stop"
    PREFLIGHT = "preflight"


def parse_reset_answer(answer: str) -> ResetChoice | None:
    """Enter → continue, ``s`` → stop, ``r`` → pre-flight; anything else → None (ask again)."""
    text = answer.strip().lower()
    if text == "":
        return ResetChoice.CONTINUE
    if text in {"s", "stop", "q", "quit"}:
        return ResetChoice.STOP
    if text in {"r", "preflight", "pre-flight"}:
        return ResetChoice.PREFLIGHT
    return None


def reset_prompt(result: EpisodeResult, next_index: int | None, index: int | None = None) -> str:
    """The text shown after an episode: what ended it and, with ``next_index``, the reset request.

    ``index`` is the number the operator knows the episode by (default ``result.index``).
    """
    what = "time limit reached" if result.event is None else f"{result.reason.value}: {result.event.message}"
    kind = "terminal: a fall" if result.terminated else "truncated"
    number = result.index if index is None else index
    lines = [
        (
            f"Episode {number} ended after {result.steps} steps, {what} ({kind}); "
            f"return {result.episode_return:+.3f}, distance {result.distance_m:+.3f} m."
        )
    ]
    if next_index is not None:
        lines.append(
            f"Reset the robot to its start pose, then press Enter for episode {next_index} "
            "(s = stop, r = re-run the pre-flight check): "
        )
    return "\n".join(lines)


def preflight_table(report: PreflightReport) -> Any:
    """The pre-flight report as a rich table (one rendering for every command)."""
    from rich.table import Table

    table = Table(title="pre-flight check", title_justify="left")
    table.add_column("check")
    table.add_column("result")
    table.add_column("detail")
    for row in report.rows:
        table.add_row(row.name, "[green]ok[/green]" if row.ok else "[red]FAIL[/red]", row.detail)
    return table


def _signalled(operator: OperatorStop) -> bool:
    return operator.requested and operator.by_signal


@dataclass
class OperatorFlow:
    """Pre-flight, reset between episodes and the rules that end a run.

    ``announce``: say each episode's end line when no prompt shows it (with ``auto_reset``, and after the last
    episode); a caller with a live view of its own (``train``'s progress rows) turns it off.

    :raises RunStopError: (exit code 2) for ``auto_reset`` on hardware.
    """

    session: OpenedRobot
    operator: OperatorStop
    auto_reset: bool
    ask: Callable[[str], str] = input
    say: Callable[[str], None] = print
    show_preflight: Callable[[PreflightReport], None] | None = None
    announce: bool = True
    reset_command: ResetCommand | None = None
    preflights: list[PreflightReport] = field(default_factory=list)

    def __post_init__(self) -> None:
        check_auto_reset(self.auto_reset, self.session.is_emulated)
        if self.auto_reset and self.reset_command is not None:
            raise RunStopError("--reset-command and --auto-reset: choose one", ExitCode.USAGE)

    def preflight(self) -> PreflightReport:
        if self.session.is_emulated:
            self.session.reset_robot()  # an emulated robot cannot be put back by hand
        report = run_preflight(self.session)
        self.preflights.append(report)
        if self.show_preflight is not None:
            self.show_preflight(report)
        return report

    def before_first(self) -> None:
        """:raises RunStopError: (exit code 1) when the pre-flight fails."""
        report = self.preflight()
        if not report.ok:
            failed = "; ".join(f"{row.name}: {row.detail}" for row in report.failures)
            raise RunStopError(f"pre-flight failed: {failed}", ExitCode.FAILURE)

    def reset_before_episode(self) -> None:
        if self.session.is_emulated:
            self.session.reset_robot()  # the operator's reset (also after the pre-flight's cycles)

    def after_episode(
        self, result: EpisodeResult, next_index: int, more: bool, index: int | None = None
    ) -> bool:
        """Apply the end-of-episode rules; returns whether the next episode runs (False: the run ends).

        ``more``: the caller wants another episode. ``index``/``next_index``: the numbers the prompt shows.

        :raises RunStopError: (exit code 3) when SafeStop did not confirm every motor disabled.
        """
        if result.safe_stop is None or not result.safe_stop.confirmed:
            raise RunStopError(UNSAFE_STOP, ExitCode.STOPPED)
        if _signalled(self.operator):
            self.say(reset_prompt(result, None, index))
            return False
        self.operator.clear()  # a key stop ended this episode only; a Ctrl-C at the prompt sets it again
        if not more or self.auto_reset:
            if self.announce:
                self.say(reset_prompt(result, None, index))
            return more
        if self.reset_command is not None:
            self.say(reset_prompt(result, None, index))
            if self._reset_by_command():
                return True
            if _signalled(self.operator):
                return False  # a Ctrl-C or SIGTERM during the reset command ends the run
        while True:
            choice = parse_reset_answer(self.ask(reset_prompt(result, next_index, index)))
            if _signalled(self.operator):
                return False  # a Ctrl-C or SIGTERM at the prompt ends the run
            if choice is ResetChoice.STOP:
                return False
            if choice is ResetChoice.PREFLIGHT:
                if not self.preflight().ok:
                    self.say("Pre-flight failed: fix the failing checks, then r to re-check or s to stop.")
                continue
            if choice is ResetChoice.CONTINUE:
                if self.preflights[-1].ok:
                    self.operator.clear()
                    return True
                self.say("The last pre-flight failed: r to re-check or s to stop.")
                continue
            self.say("Press Enter to continue, s to stop, r to re-run the pre-flight check.")

    def _reset_by_command(self) -> bool:
        """Run the reset command, then the pre-flight; True when both say the robot is back."""
        assert self.reset_command is not None
        outcome = self.reset_command.run()
        self.say(outcome.message)
        if not outcome.ok or _signalled(self.operator):
            return False
        report = self.preflight()
        if report.ok:
            self.operator.clear()
            return True
        failed = "; ".join(f"{row.name}: {row.detail}" for row in report.failures)
        self.say(f"After the reset command the pre-flight failed ({failed}): over to you.")
        return False


@dataclass
class EpisodeRun:
    """What :func:`run_episodes` did."""

    results: list[EpisodeResult] = field(default_factory=list)
    preflights: list[PreflightReport] = field(default_factory=list)
    stopped_by_operator: bool = False
    unsafe_stop: bool = False  # a SafeStop did not confirm every motor disabled
    preflight_failed: bool = False


def run_episodes(
    session: OpenedRobot,
    loop: ControlLoop,
    policy: Policy,
    episodes: int,
    *,
    auto_reset: bool = False,
    first_index: int = 0,
    ask: Callable[[str], str] = input,
    say: Callable[[str], None] = print,
    show_preflight: Callable[[PreflightReport], None] | None = None,
    episode_context: Callable[[int], AbstractContextManager[object]] | None = None,
    reset_command: ResetCommand | None = None,
) -> EpisodeRun:
    """Run up to ``episodes`` episodes of one fixed policy through :class:`OperatorFlow` (walk, evaluate).

    ``first_index`` is the index the loop gets for the first episode (the action-smoothing schedule); the
    prompts count this run's episodes from 0.

    :param episode_context: entered around each episode (the CLI's live view), given the episode's number.
    :raises RunStopError: (exit code 2) for ``auto_reset`` on hardware.
    """
    flow = OperatorFlow(
        session, loop.operator, auto_reset, ask, say, show_preflight, reset_command=reset_command
    )
    run = EpisodeRun(preflights=flow.preflights)
    try:
        flow.before_first()
    except RunStopError:
        run.preflight_failed = True
        return run
    for k in range(episodes):
        flow.reset_before_episode()
        with episode_context(k) if episode_context is not None else nullcontext():
            result = loop.run_episode(policy, episode_index=first_index + k)
        run.results.append(result)
        more = k < episodes - 1
        try:
            go_on = flow.after_episode(result, k + 1, more, index=k)
        except RunStopError as exc:
            say(str(exc))
            run.unsafe_stop = True
            return run
        if not go_on:
            run.stopped_by_operator = more or (
                result.reason is ReasonCode.OPERATOR_STOP and loop.operator.by_signal
            )
            return run
    return run
