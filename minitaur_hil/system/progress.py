"""The view of a training run: in a terminal, a rich progress bar with the last episode's figures; elsewhere (nohup,
CI, a log file) one plain line per episode, as SB3 and CleanRL print, since a bar there shows nothing until the
end."""

from __future__ import annotations

import math
import sys
import time
from typing import Any, Self

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn


class TrainProgress:
    """Episode, steps, return, forward speed, alpha, entropy, time per episode and ETA; a no-op without a console.

    ``lines``: one plain line per episode instead of the bar (default: when the console is not a terminal).
    """

    def __init__(
        self, console: Console | None, total_steps: int, done_steps: int, *, lines: bool | None = None
    ) -> None:
        self.console = console
        self._progress: Progress | None = None
        self._task: Any = None
        self._total = total_steps
        self._done = done_steps
        self._t_last = self._t_start = time.monotonic()
        self._lines = console is not None and (not console.is_terminal if lines is None else lines)
        if console is not None and not self._lines:
            self._progress = Progress(
                TextColumn("[bold]train"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("{task.fields[info]}"),
                TimeRemainingColumn(),
                console=console,
                transient=False,
            )
            self._task = self._progress.add_task("train", total=total_steps, completed=done_steps, info="")

    def __enter__(self) -> Self:
        if self._progress is not None:
            self._progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.stop()

    def ask(self, prompt: str) -> str:
        """Ask the operator, with the live bar paused so the prompt stays readable."""
        if self._progress is not None:
            self._progress.stop()
        try:
            return self.console.input(prompt) if self.console is not None else input(prompt)
        finally:
            if self._progress is not None:
                self._progress.start()

    def say(self, text: str) -> None:
        """Print plain text: no rich markup, so a message's "[...]" shows as written."""
        if self.console is not None:
            self.console.print(text, markup=False, highlight=False)
        else:
            sys.stdout.write(text + "\n")

    def rows(self, rows: list[dict[str, Any]], counters: dict[str, int]) -> None:
        """Show the latest of the metrics rows that became ready (none: nothing to show)."""
        if rows:
            self.episode(rows[-1], counters)

    def episode(self, row: dict[str, Any], counters: dict[str, int]) -> None:
        now = time.monotonic()
        per_episode = now - self._t_last
        self._t_last = now
        if self._lines:
            steps = counters["env_steps"]
            line = episode_line(row, per_episode, steps, self._total, self._eta(steps, now))
            if self.console is not None:  # one line per episode, however long: a log is read with grep
                self.console.print(line, markup=False, highlight=False, soft_wrap=True)
            return
        if self._progress is None:
            return
        self._progress.update(
            self._task, completed=min(counters["env_steps"], self._total), info=episode_info(row, per_episode)
        )

    def _eta(self, steps: int, now: float) -> float | None:
        """Seconds left at this run's own pace (steps collected since it started, or resumed)."""
        made = steps - self._done
        if made <= 0 or steps >= self._total:
            return None if made <= 0 else 0.0
        return (now - self._t_start) / made * (self._total - steps)


def episode_line(
    row: dict[str, Any], per_episode_s: float, steps: int, total_steps: int, eta_s: float | None
) -> str:
    """One plain log line for an episode: steps of the run, the episode's figures, its end and the ETA."""
    eta = "?" if eta_s is None else time.strftime("%H:%M:%S", time.gmtime(eta_s))
    if eta_s is not None and eta_s >= 86_400:
        eta = f"{eta_s / 86_400:.1f} d"
    return f"{episode_info(row, per_episode_s)} | steps {steps}/{total_steps} | ETA {eta}"


def episode_info(row: dict[str, Any], per_episode_s: float) -> str:
    """The bar's text for one metrics row: the episode's index (from 0, as the prompts and metrics.csv count),
    return, speed, and alpha and entropy once learning has produced them (nothing shown before that)."""
    parts = [
        f"ep {int(row.get('episode', 0))}",
        f"R {float(row.get('return', 0.0)):+.3f}",
        f"v {float(row.get('speed_m_s', 0.0)):+.3f} m/s",
    ]
    for label, key, spec in (("alpha", "alpha", ".3g"), ("H", "entropy", "+.2f")):
        value = float(row.get(key, math.nan))
        if math.isfinite(value) and int(row.get("updates", 0)) > 0:
            parts.append(f"{label} {value:{spec}}")
    parts += [f"{per_episode_s:.1f} s/ep", str(row.get("end_reason", ""))]
    return " | ".join(parts)
