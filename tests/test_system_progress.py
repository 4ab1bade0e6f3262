"""The training run's live view: what the bar says and how operator text reaches the terminal."""

from __future__ import annotations

import io
import math

from rich.console import Console

from minitaur_hil.system.progress import TrainProgress, episode_info


def test_bar_shows_alpha_and_entropy_only_once_learning_made_them() -> None:
    before = {
        "episode": 0,
        "return": -1.5,
        "speed_m_s": 0.01,
        "alpha": 1.0,
        "entropy": math.nan,
        "updates": 0,
    }
    text = episode_info(before, 12.0)
    assert text.startswith("ep 0 | R -1.500 | v +0.010 m/s")
    assert "nan" not in text and "alpha" not in text and "H " not in text
    after = {**before, "episode": 7, "alpha": 0.25, "entropy": -3.5, "updates": 400}
    assert "ep 7" in episode_info(after, 12.0)
    assert "alpha 0.25" in episode_info(after, 12.0) and "H -3.50" in episode_info(after, 12.0)


def test_operator_text_is_printed_as_written() -> None:
    """rich markup used to swallow "[truncated]" and leave "time limit reached ; return"."""
    out = io.StringIO()
    progress = TrainProgress(Console(file=out, width=200), total_steps=10, done_steps=0)
    progress.say("Episode 0 ended [truncated] [bold]x[/bold]")
    assert "Episode 0 ended [truncated] [bold]x[/bold]" in out.getvalue()


def _row(episode: int) -> dict[str, object]:
    return {"episode": episode, "return": 2.0, "speed_m_s": 0.2, "alpha": 0.5, "entropy": -1.0, "updates": 10,
            "end_reason": "time_limit"}  # fmt: skip


def test_not_a_terminal_gets_one_plain_line_per_episode() -> None:
    """nohup, CI, a log file: the bar shows nothing there until the end (issue 24.6)."""
    out = io.StringIO()
    console = Console(file=out, width=60)  # narrower than a line: a log line is never wrapped
    assert not console.is_terminal
    progress = TrainProgress(console, total_steps=1000, done_steps=0)
    with progress:
        progress.rows([_row(0)], {"env_steps": 500})
        progress.rows([], {"env_steps": 500})  # nothing new: nothing printed
        progress.rows([_row(1)], {"env_steps": 1000})
    lines = out.getvalue().splitlines()
    assert len(lines) == 2, lines
    assert lines[0].startswith("ep 0 | R +2.000 | v +0.200 m/s | alpha 0.5 | H -1.00 |")
    assert "time_limit | steps 500/1000 | ETA " in lines[0]
    assert lines[1].endswith("steps 1000/1000 | ETA 00:00:00")
    assert "━" not in out.getvalue()  # no bar drawn


def test_a_terminal_gets_the_bar_and_no_lines() -> None:
    out = io.StringIO()
    console = Console(file=out, width=120, force_terminal=True)
    with TrainProgress(console, total_steps=1000, done_steps=0) as progress:
        progress.rows([_row(0)], {"env_steps": 500})
    assert "steps 500/1000" not in out.getvalue() and "ep 0" in out.getvalue()
