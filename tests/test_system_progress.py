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
