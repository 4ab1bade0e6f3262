"""Episodes at the bench: pre-flight before the first, a reset prompt between episodes.

The prompt says what ended the episode and asks the operator to reset the robot: Enter continues, ``s`` stops,
``r`` re-runs the pre-flight (and asks again). ``auto_reset`` (the emulator resets itself, no prompt) exists for
the emulator only and is refused on hardware. A SafeStop that could not confirm every motor disabled ends the run
at once: nobody should walk up to a robot whose motors may still be live.

In the emulator the robot is reset (``Emulator.reset``) before every episode and every pre-flight, prompt or
not: the prompt then only paces the run. The I/O is injected (``ask`` reads one answer, ``say`` prints), so the CLI uses the terminal and tests use lists.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from enum import Enum

from minitaur_hil.control.loop import ControlLoop, Policy
from minitaur_hil.control.preflight import PreflightReport, run_preflight
from minitaur_hil.control.records import EpisodeResult
from minitaur_hil.control.session import RobotSession
from minitaur_hil.safety.reasons import ReasonCode

__all__ = ["BenchError", "BenchRun", "ResetChoice", "parse_reset_answer", "reset_prompt", "run_bench"]


class BenchError(RuntimeError):
    """A bench workflow the configuration does not allow (e.g. --auto-reset on hardware)."""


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


def reset_prompt(result: EpisodeResult, next_index: int | None) -> str:
    """The text shown between episodes."""
    what = "time limit reached" if result.event is None else f"{result.reason.value}: {result.event.message}"
    kind = "terminal (fall)" if result.terminated else "truncated"
    lines = [
        (
            f"Episode {result.index} ended after {result.steps} steps — {what} [{kind}]; "
            f"return {result.episode_return:+.3f}, distance {result.distance_m:+.3f} m."
        ),
    ]
    if next_index is not None:
        lines.append(
            f"Reset the robot to its start pose, then press Enter for episode {next_index} "
            "(s = stop, r = re-run the pre-flight check): "
        )
    return "\n".join(lines)


@dataclass
class BenchRun:
    results: list[EpisodeResult] = field(default_factory=list)
    preflights: list[PreflightReport] = field(default_factory=list)
    stopped_by_operator: bool = False
    unsafe_stop: bool = False  # a SafeStop did not confirm every motor disabled
    preflight_failed: bool = False


def run_bench(
    session: RobotSession,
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
) -> BenchRun:
    """Run up to ``episodes`` episodes with the bench workflow; returns what happened.

    :param episode_context: entered around each episode (the CLI's live view), given the episode index.
    :raises BenchError: for ``auto_reset`` on hardware.
    """
    if auto_reset and not session.is_emulated:
        raise BenchError(
            "--auto-reset exists for the emulator only; on hardware the operator resets the robot"
        )
    run = BenchRun()
    shown = show_preflight or (lambda report: None)

    def preflight() -> bool:
        if session.is_emulated:
            session.reset_robot()  # an emulated robot cannot be put back by hand
        report = run_preflight(session)
        run.preflights.append(report)
        shown(report)
        return report.ok

    if not preflight():
        run.preflight_failed = True
        return run
    for k in range(episodes):
        index = first_index + k
        if session.is_emulated:
            session.reset_robot()  # the operator's reset, in the emulator (also after the pre-flight's cycles)
        with episode_context(index) if episode_context is not None else nullcontext():
            result = loop.run_episode(policy, episode_index=index)
        run.results.append(result)
        if result.safe_stop is None or not result.safe_stop.confirmed:
            run.unsafe_stop = True
            say("SafeStop could NOT confirm every motor disabled: cut motor power before touching the robot.")
            return run
        last = k == episodes - 1
        if result.reason is ReasonCode.OPERATOR_STOP and loop.operator.reason in {"ctrl-c", "sigterm"}:
            say(reset_prompt(result, None))
            run.stopped_by_operator = True
            return run
        if last:
            say(reset_prompt(result, None))
            break
        loop.operator.clear()  # a key stop ended this episode only; a Ctrl-C at the prompt sets it again
        if auto_reset:
            say(reset_prompt(result, None))
            continue
        while True:
            choice = parse_reset_answer(ask(reset_prompt(result, index + 1)))
            if loop.operator.reason in {"ctrl-c", "sigterm"}:
                choice = ResetChoice.STOP  # a Ctrl-C or SIGTERM at the prompt ends the run
            if choice is ResetChoice.STOP:
                run.stopped_by_operator = True
                return run
            if choice is ResetChoice.PREFLIGHT:
                if not preflight():
                    say("Pre-flight failed: fix the failing checks, then r to re-check or s to stop.")
                continue
            if choice is ResetChoice.CONTINUE:
                if run.preflights[-1].ok:
                    break
                say("The last pre-flight failed: r to re-check or s to stop.")
                continue
            say("Press Enter to continue, s to stop, r to re-run the pre-flight check.")
        loop.operator.clear()
    return run
